"""Writes docs/images/spatial_success.png: every committed MJX spatial-suite run, from its results.json.

  python docs/make_results_figure.py            # -> docs/images/spatial_success.png + docs/spatial_per_task.md
                                                #    + docs/images/suites_success.png (SUITES: the four suites)

One row per recipe (the runs of `RECIPES`, which differ only in their training seed): a dot per
run, and for two or more seeds their mean with a bar of +- one population std
(`evaluation.table.seed_summary`, the same numbers as the README). Left panel: the suite's
success rate, with the laptop (70%) and GPU (90%) targets of issues 13 and 12. Right panel: the
per-task success of each recipe (mean over its runs), since the weak tasks are the same ones
across recipes. The card (or "CPU") of each run comes from its results.json. The same per-task
numbers, with their spread and the gap to the scripted experts (100% on every task,
docs/expert_success.md), go to a markdown table.
"""
from __future__ import annotations

import argparse
import os
from typing import Dict, List, Sequence, Tuple

import numpy as np

from ddvla_jax import figures
from ddvla_jax.evaluation import results as results_lib
from ddvla_jax.evaluation import table

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "benchmarks", "results")

# (label, result dirs under benchmarks/results/ whose runs differ only in the training seed; DIR:EVAL names
# an eval folder other than eval_spatial, e.g. the EMA params' eval_spatial_ema)
RECIPES: Tuple[Tuple[str, Tuple[str, ...]], ...] = (
    ("mini 5k (recipe until 12-24)", ("mjx_spatial_mini_5k_cpu", "mjx_spatial_mini_5k_seed1_cpu", "mjx_spatial_mini_5k_seed2_cpu")),
    ("mini 10k steps", ("mjx_spatial_mini_10k_cpu", "mjx_spatial_mini_10k_seed1_cpu",
                        "mjx_spatial_mini_10k_seed2_ema_cpu:eval_spatial_params")),
    ("mini 10k + EMA 0.999 (its EMA)", ("mjx_spatial_mini_10k_seed2_ema_cpu:eval_spatial_ema",)),
    ("mini 5k + augmentation", ("mjx_spatial_mini_5k_aug_cpu",)),
    ("mini 5k + EMA 0.999 (its EMA)", ("mjx_spatial_mini_5k_seed0_ema_cpu:eval_spatial_ema",
                                       "mjx_spatial_mini_5k_seed1_ema_cpu:eval_spatial_ema",
                                       "mjx_spatial_mini_5k_seed2_ema0_cpu:eval_spatial_ema")),
    ("mini 5k + EMA 0.999 (trained params)", ("mjx_spatial_mini_5k_seed0_ema_cpu:eval_spatial_params",
                                             "mjx_spatial_mini_5k_seed1_ema_cpu:eval_spatial_params",
                                             "mjx_spatial_mini_5k_seed2_ema_cpu:eval_spatial_params")),
    ("mini 5k, 1000 demos (trained params)", ("mjx_spatial_mini_5k_ep100_seed2_cpu:eval_spatial_params",)),
    ("mini 5k, lr 1.5e-3", ("mjx_spatial_mini_5k_lr15_cpu",)),
    ("mini 5k, conv stem (its EMA)", ("mjx_spatial_mini_5k_conv_seed2_cpu:eval_spatial_ema",)),
    ("mini 5k, patch 8 (its EMA)", ("mjx_spatial_mini_p8_5k_seed2_cpu:eval_spatial_ema",)),
    ("mini 5k + previous action (its EMA)", ("mjx_spatial_mini_prevaction_5k_seed0_cpu:eval_spatial_ema",
                                             "mjx_spatial_mini_prevaction_5k_seed1_cpu:eval_spatial_ema",
                                             "mjx_spatial_mini_prevaction_5k_seed2_cpu:eval_spatial_ema")),
    ("mini, the README command (demos made fresh)", ("mjx_spatial_mini_cpu",)),
    ("mini d192, 3k (same wall)", ("mjx_spatial_mini_w192_3k_cpu",)),
    ("small 3k, step 3000", ("mjx_spatial_small_3k_h200", "mjx_spatial_small_3k_seed1_h100:eval_spatial_params",
                             "mjx_spatial_small_3k_seed2_h100:eval_spatial_params")),
    ("small 3k + previous action", ("mjx_spatial_small_prevaction_3k_seed0_h200:eval_spatial_params",
                                    "mjx_spatial_small_prevaction_3k_seed1_h200:eval_spatial_params",
                                    "mjx_spatial_small_prevaction_3k_seed2_h200:eval_spatial_params")),
    ("small 3k + EMA 0.999 (its EMA)", ("mjx_spatial_small_3k_seed1_h100:eval_spatial_ema",
                                        "mjx_spatial_small_3k_seed2_h100:eval_spatial_ema")),
    ("small 3k, 1500 demos", ("mjx_spatial_small_3k_ep150_seed0_h100:eval_spatial_params",
                              "mjx_spatial_small_3k_ep150_seed1_h100:eval_spatial_params",
                              "mjx_spatial_small_3k_ep150_seed2_h100:eval_spatial_params")),
    ("small 3k, 1500 demos, step 2000 (cut)", ("mjx_spatial_small_3k_ep150_seed0_h100:step2000",
                                               "mjx_spatial_small_3k_ep150_seed2_h100:step2000")),
    ("small 3k, step 2000 (cut)", ("mjx_spatial_small_3k_seed1_h200_step2000",)),
    ("small 6k, step 6000", ("mjx_spatial_small_6k_seed1_h200:eval_spatial_params",)),
    ("small, step 500 (cut)", ("mjx_spatial_small_h200_step500",)),
)


def load(dirs: Sequence[str], root: str = RESULTS) -> List[dict]:
  """The spatial results.json of each run dir (`DIR` or `DIR:EVAL_FOLDER`; a missing file is an error
  naming it)."""
  out = []
  for d in dirs:
    run, _, sub = d.partition(":")
    path = os.path.join(root, run, sub or "eval_spatial", "results.json")
    if not os.path.isfile(path):
      raise FileNotFoundError(f"{path}: no spatial results for recipe run {d!r}")
    out.append(results_lib.read_results(path))  # validated, as every results reader does
  return out


def _card(result: dict) -> str:
  dev = result.get("device", "")
  return "CPU" if dev.startswith("cpu") else dev.split(":", 1)[-1].replace("NVIDIA ", "").split(" ")[0]


def summarize(recipes=RECIPES, root: str = RESULTS) -> List[Dict]:
  """Per recipe: label, the runs' rates, seed_summary, cards, per-task mean rates [T]."""
  rows = []
  for label, dirs in recipes:
    runs = load(dirs, root)
    by_task = np.array([[t["success_rate"] for t in r["tasks"]] for r in runs])  # [runs, tasks]
    rows.append({"label": label, "rates": [float(r["success_rate"]) for r in runs],
                 "summary": table.seed_summary(runs), "cards": sorted({_card(r) for r in runs}),
                 "per_task": by_task.mean(0), "per_task_std": by_task.std(0),
                 "task_names": [t["name"] for t in runs[0]["tasks"]]})
  return rows


# The four suites (issue 12's targets: every suite >= 80%, their mean >= 90%): per suite, the `small` recipe
# and its variants on the GPU beside the laptop's `mini` (DIR:EVAL as in RECIPES).
SUITES: Tuple[Tuple[str, Tuple[str, ...]], ...] = (
    ("spatial: small 3k", RECIPES[[r[0] for r in RECIPES].index("small 3k, step 3000")][1]),
    ("spatial: small 3k + previous action", RECIPES[[r[0] for r in RECIPES].index("small 3k + previous action")][1]),
    ("spatial: mini 5k + previous action (EMA)", RECIPES[[r[0] for r in RECIPES].index("mini 5k + previous action (its EMA)")][1]),
    ("object: small 3k", ("mjx_object_small_3k_seeds01_h200/seed0:eval_object_params",
                          "mjx_object_small_3k_seeds01_h200/seed1:eval_object_params")),
    ("object: small 1000 demos, 5k (step 4500)", ("mjx_object_small_5k_ep100_seed0_h100:eval_object_step4500_params",)),
    ("goal: small 3k", ("mjx_goal_small_3k_seed0_h200:eval_goal_params", "mjx_goal_small_3k_seed1_h200:eval_goal_params")),
    ("goal: small 3k + previous action", ("mjx_goal_small_prevaction_3k_seed0_h100:eval_goal_params",
                                          "mjx_goal_small_prevaction_3k_seed1_h200:eval_goal_params",
                                          "mjx_goal_small_prevaction_3k_seed2_h200:eval_goal_params")),
    ("goal: small 3k + previous action (EMA)", ("mjx_goal_small_prevaction_3k_seed0_h100:eval_goal_ema",
                                                "mjx_goal_small_prevaction_3k_seed1_h200:eval_goal_ema",
                                                "mjx_goal_small_prevaction_3k_seed2_h200:eval_goal_ema")),
    ("goal: mini 5k + previous action (EMA)", ("mjx_goal_mini_prevaction_5k_cpu:eval_goal",)),
    ("long: small 3k", ("mjx_long_small_3k_seed0_h100:eval_long_params",)),
)


def figure(rows: List[Dict], path: str, xlabel: str = "MJX spatial success, % (10 tasks x 50 seed-0 inits, T = 12)",
           title: str = "Every committed MJX spatial run (blue: 2-core CPU, green: GPU, card named per row)",
           task_xlabel: str = "task id (4, 9: the wooden-cabinet tasks)", targets=((70, "laptop target 70%"),
                                                                              (90, "GPU target 90%"))) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, (ax, ax2) = plt.subplots(1, 2, figsize=(14, 0.55 * len(rows) + 1.8), gridspec_kw={"width_ratios": [1.5, 1]})
  ys = np.arange(len(rows))[::-1]
  for y, row in zip(ys, rows):
    s = row["summary"]
    gpu = row["cards"] != ["CPU"]
    color = "tab:green" if gpu else "tab:blue"
    ax.scatter([100 * r for r in row["rates"]], [y] * len(row["rates"]), color=color, zorder=3, s=28)
    if s["n"] > 1:
      ax.errorbar(100 * s["mean"], y, xerr=100 * s["std"], fmt="|", color="k", ms=14, capsize=4, zorder=4)
    ax.text(102, y, f"{table.format_mean_spread(s)}  (n={s['n']}, {s['episodes']} ep. each; {', '.join(row['cards'])})",
            va="center", fontsize=8)
  for (x, label), color, ha, dx in zip(targets, ("tab:blue", "tab:green"), ("right", "left"), (-1, 1)):
    ax.axvline(x, color=color, ls="--", lw=1)
    ax.text(x + dx, ys[0] + 0.7, label, color=color, fontsize=8, ha=ha)
  ax.axvline(100, color="0.6", lw=0.8)
  ax.set_yticks(ys, [r["label"] for r in rows], fontsize=9)
  ax.set_xlim(0, 160)  # right of 100: each row's mean +- std, seeds, episodes, card
  ax.set_xticks(range(0, 101, 20))
  ax.set_ylim(ys[-1] - 0.7, ys[0] + 1.2)
  ax.set_xlabel(xlabel)
  ax.grid(axis="x", alpha=0.3)
  grid = np.stack([r["per_task"] for r in rows])
  # The heatmap's rows sit at the left panel's y values and share its limits, so each row lines up
  # with its label (the left panel has headroom above the first row for the target labels).
  im = ax2.imshow(100 * grid, cmap="viridis", vmin=0, vmax=100, aspect="auto", origin="upper",
                  extent=(-0.5, grid.shape[1] - 0.5, ys[-1] - 0.5, ys[0] + 0.5))
  ax2.set_ylim(ax.get_ylim())
  ax2.set_yticks([])  # the same rows, in the same order, as the left panel
  ax2.set_xticks(np.arange(grid.shape[1]))
  ax2.set_xlabel(task_xlabel)
  for (i, j), v in np.ndenumerate(grid):
    ax2.text(j, ys[i], f"{100 * v:.0f}", ha="center", va="center", fontsize=7, color="w" if v < 0.6 else "k")
  fig.colorbar(im, ax=ax2, label="success %, mean over the recipe's runs")
  fig.suptitle(title, fontsize=10)
  figures.save(fig, path)


def per_task_table(rows: List[Dict]) -> str:
  """Markdown: a row per recipe, a column per task (mean % over the recipe's runs, +- population std
  for two or more), then the suite's mean and the largest gap to the experts' 100%."""
  names = rows[0]["task_names"]
  head = ["recipe", "runs", *[f"{i} {n}" for i, n in enumerate(names)], "suite", "largest gap to the experts"]
  lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
  for r in rows:
    cells = [f"{round(100 * m)}" + (f" ± {round(100 * s)}" if r["summary"]["n"] > 1 else "")
             for m, s in zip(r["per_task"], r["per_task_std"])]
    worst = int(np.argmin(r["per_task"]))
    lines.append("| " + " | ".join([r["label"], f"{r['summary']['n']} ({', '.join(r['cards'])})", *cells,
                                    table.format_mean_spread(r["summary"]),
                                    f"{100 - round(100 * r['per_task'][worst])} points (task {worst})"]) + " |")
  lines.append("| scripted experts | 50 inits | " + " | ".join(["100"] * len(names)) + " | 100% | 0 |")
  return "\n".join(lines) + "\n"


def main(argv=None) -> None:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--out", default=os.path.join(REPO, "docs", "images", "spatial_success.png"))
  p.add_argument("--md", default=os.path.join(REPO, "docs", "spatial_per_task.md"))
  p.add_argument("--suites_out", default=os.path.join(REPO, "docs", "images", "suites_success.png"))
  args = p.parse_args(argv)
  figure(summarize(SUITES), args.suites_out, xlabel="MJX success, % (per suite: 10 tasks x 50 seed-0 inits, T = 12)",
         title="Where the policies stand on the four MJX suites (blue: 2-core CPU, green: GPU, card named per row; "
               "expert 100% on every task)", task_xlabel="task id of the row's suite (docs/mjx_envs.md)",
         targets=((80, "every suite >= 80%"), (90, "mean >= 90%")))
  print(f"wrote {args.suites_out}")
  rows = summarize()
  figure(rows, args.out)
  with open(args.md, "w") as f:
    f.write("# MJX spatial success per task, every committed recipe\n\n"
            "Written by `python docs/make_results_figure.py` from the results files of `RECIPES` (the rows of\n"
            "`docs/images/spatial_success.png`): success % per task, the mean over the recipe's runs (training\n"
            "seeds), +- the population std where there are two or more; 50 seed-0 inits per task and run.\n"
            "The scripted experts that made the demos succeed on every init of every task.\n\n"
            + per_task_table(rows))
  print(f"wrote {args.md}")
  for r in rows:
    print(f"{r['label']:<28} {table.format_mean_spread(r['summary']):>14}  n={r['summary']['n']}  {', '.join(r['cards'])}")
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
