"""Decoding ablations on one trained discrete-diffusion checkpoint (issue 16, part 2): no retraining.

    python experiments/decode_ablations.py --workdir=DIR --suite=goal --out=experiments/results/decode_goal
    python experiments/decode_ablations.py --workdir=DIR --groups=order,steps --seeds=0,1,2 --out=...
    python experiments/decode_ablations.py --table --out=...      # rebuild ablations.md from the files only
    python experiments/decode_ablations.py --workdir=DIR ... -- --weights=params   # extra eval flags after --

A checkpoint trained with an EMA is evaluated through its EMA params unless `-- --weights=params`;
the seeds of a row must agree (`evaluation.table.seed_summary` refuses a mix), and `--table` refuses
files of different checkpoints (the results' `params_digest`; files from before 2026-12-22 have none).

Every (group, setting, seed) is one `python -m ddvla_jax.eval` run with the setting's decoder
flags and `--seed` (the decoding and rollout seed; the init states are always the seed-0
tables), written to OUT/GROUP/SETTING/seedS.json. A file that exists and passes the results
schema is not run again, so a job cut short (a 10-minute GPU call) resumes where it stopped.
The table (OUT/ablations.md) is built from those files only: mean ± std over the seeds found,
min-max, the episode count, the tokens re-masked per chunk (the remask group, measured on each
episode's first chunk), and the paper's LIBERO number beside each row where it has one.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Sequence, Tuple

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _runs import Progress, call, load_valid, module_cmd, write_markdown  # noqa: E402
from ddvla_jax import figures  # noqa: E402
from ddvla_jax.evaluation.table import seed_summary, format_mean_spread  # noqa: E402

# group -> [(setting name, eval flags, the paper's number or None)]. The paper's figures are
# LIBERO-Goal (order, temperature) success in %, single runs; they are context, not targets.
GROUPS: Dict[str, List[Tuple[str, Tuple[str, ...], float | None]]] = {
    "order": [("parallel_T1", ("--steps=1",), 95.6), ("random", ("--ranking=random",), 95.8),
              ("confidence_gap", ("--ranking=confidence_gap",), 96.6),
              ("max_confidence", ("--ranking=max_confidence",), 96.8)],
    "temperature": [("argmax", ("--tau0=0",), 96.2), ("fixed_1.0", ("--temperature=fixed", "--tau0=1"), 96.4),
                    ("linear_decay", ("--temperature=linear", "--tau0=1"), 96.8)],
    "steps": [(f"T{t}", (f"--steps={t}",), None) for t in (1, 2, 4, 8, 12, 16, 24)],
    # --decode_stats: each results file also counts the tokens re-masked per chunk
    "remask": [("off", ("--noremask", "--decode_stats"), None)] +
              [(f"eta{e}_{scope}", ("--remask", f"--eta_max={e}", f"--remask_scope={scope}", "--decode_stats"), None)
               for scope in ("earlier", "kept") for e in (0.25, 0.5, 0.75)],
    "candidates": [("tempered", ("--candidates=tempered",), None),
                   ("noisy_ranking", ("--candidates=noisy_ranking",), None)],
}
# The OOD rows: the order and temperature settings again under an MJX perturbation.
OOD_GROUPS = ("order", "temperature")


def plan(groups: Sequence[str], perturbations: Sequence[str]) -> List[Tuple[str, str, Tuple[str, ...], float | None]]:
  """[(group label, setting, eval flags, paper)] in run order; OOD groups are labelled GROUP@PERTURBATION."""
  unknown = [g for g in groups if g not in GROUPS]
  if unknown:
    raise SystemExit(f"error: unknown group(s) {unknown}; known: {', '.join(GROUPS)}")
  rows = [(g, name, fl, paper) for g in groups for name, fl, paper in GROUPS[g]]
  for p in perturbations:
    rows += [(f"{g}@{p}", name, fl + (f"--perturbation={p}",), None)
             for g in OOD_GROUPS if g in groups for name, fl, _ in GROUPS[g]]
  return rows


def result_path(out: str, group: str, setting: str, seed: int) -> str:
  return os.path.join(out, group, setting, f"seed{seed}.json")


def run_all(args) -> int:
  todo = [(g, s, fl, seed) for g, s, fl, _ in plan(args.groups, args.perturbations) for seed in args.seeds]
  pending = [t for t in todo if load_valid(result_path(args.out, t[0], t[1], t[3])) is None]
  print(f"{len(todo)} runs, {len(todo) - len(pending)} already done, {len(pending)} to go", flush=True)
  failed = 0
  progress = Progress(len(pending))
  for group, setting, fl, seed in pending:
    path = result_path(args.out, group, setting, seed)
    cmd = module_cmd("ddvla_jax.eval", f"--workdir={args.workdir}", f"--suite={args.suite}", f"--seed={seed}",
                     f"--out={path}", f"--episodes_per_task={args.episodes_per_task}", *fl, *args.eval_args)
    if args.step is not None:
      cmd.append(f"--step={args.step}")
    progress.start(f"{group}/{setting} seed {seed}")
    rc = call(cmd)
    progress.finish()
    if rc != 0 or load_valid(path) is None:
      failed += 1
      print(f"  failed (exit {rc}); rerun the script to retry it", flush=True)
  write_table(args.out, list(GROUPS), folder_perturbations(args.out, args.perturbations))
  return 1 if failed else 0


def folder_perturbations(out: str, perturbations: Sequence[str]) -> List[str]:
  """`perturbations` plus those of the OOD groups already under `out` (folders GROUP@PERTURBATION):
  the table a run writes is the whole folder's, so a run of one group keeps the others' rows."""
  found = sorted({d.split("@", 1)[1] for d in (os.listdir(out) if os.path.isdir(out) else []) if "@" in d})
  return list(perturbations) + [p for p in found if p not in perturbations]


def setting_results(out: str, group: str, setting: str) -> List[Tuple[str, dict]]:
  """[(file name, results)] of OUT/GROUP/SETTING/seed*.json that pass the schema, in name order."""
  d = os.path.join(out, group, setting)
  found = sorted(f for f in os.listdir(d) if f.startswith("seed") and f.endswith(".json")) if os.path.isdir(d) else []
  return [(f, r) for f in found for r in [load_valid(os.path.join(d, f))] if r is not None]


def table_rows(out: str, groups: Sequence[str], perturbations: Sequence[str]):
  """[(group, setting, paper, summary or None)] from the files under `out`."""
  rows, digests = [], {}  # params digest -> the first file that has it
  for group, setting, _, paper in plan(groups, perturbations):
    res = setting_results(out, group, setting)
    for f, r in res:
      if r.get("params_digest"):  # files from before 2026-12-22 have none
        digests.setdefault(r["params_digest"], os.path.join(group, setting, f))
    res = [r for _, r in res]
    if len(digests) > 1:
      raise ValueError(f"the results under {out} come from different checkpoints (params digests: "
                       + ", ".join(f"{k} in {v}" for k, v in digests.items()) + "): a decoding ablation compares "
                       "decoders on one checkpoint; move the other checkpoint's files to their own --out")
    summary = seed_summary(res) if res else None
    stats = [r["decode_stats"]["remasked_per_chunk"] for r in res if r.get("decode_stats")]
    if summary is not None and stats:
      summary["remasked_per_chunk"] = sum(stats) / len(stats)
    rows.append((group, setting, paper, summary))
  return rows


def write_table(out: str, groups: Sequence[str], perturbations: Sequence[str]) -> str:
  lines = ["# Decoding ablations", "", "Built by `experiments/decode_ablations.py --table` from the results files "
           "beside this one: success in %, mean ± std over decoding seeds (min-max), episodes per seed.", ""]
  current = None
  for group, setting, paper, s in table_rows(out, groups, perturbations):
    if group != current:
      lines += ["", f"## {group}", "", "| setting | success % | min-max | seeds | episodes/seed | re-masked/chunk | "
                "suite | card | paper (LIBERO) |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
      current = group
    paper_s = f"{paper:.1f}" if paper is not None else ""
    if s is None:
      lines.append(f"| {setting} | not run | | 0 | | | | | {paper_s} |")
    else:
      remasked = f"{s['remasked_per_chunk']:.2f}" if "remasked_per_chunk" in s else ""
      lines.append(f"| {setting} | {format_mean_spread(s)} | {100 * s['min']:.1f}-{100 * s['max']:.1f} | {s['n']} | "
                   f"{s['episodes']} | {remasked} | {s['suite']} | {s['device']} | {paper_s} |")
  steps_figure(out)
  return write_markdown(out, "ablations.md", lines)


def steps_figure(out: str):
  """OUT/steps.png from the steps group's files: success against T (each seed a dot, mean ± std), the
  quality half of issue 16's speed-quality figure (the paper fixes T = 12 and shows no sweep). The
  speed half (chunks/s) is not drawn from these files: an eval's wall time includes the environment
  and whatever else shares the machine, so it comes from `benchmarks/decode_latency.py` on the card.
  Returns the path, or None (no file written) when no steps row has a results file."""
  points = []  # (T, [rates %], device, episodes per seed)
  for setting, _, _ in GROUPS["steps"]:
    res = [r for _, r in setting_results(out, "steps", setting)]
    if res:
      points.append((int(setting[1:]), [100 * r["success_rate"] for r in res], res[0]["device"], res[0]["episodes"]))
  if not points:
    return None
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import numpy as np
  fig, ax = plt.subplots(figsize=(6.4, 4))
  ts = [p[0] for p in points]
  for t, rates, *_ in points:
    ax.scatter([t] * len(rates), rates, color="tab:blue", alpha=0.5, s=14)
  seeds = sorted({len(p[1]) for p in points})
  means = np.array([np.mean(p[1]) for p in points])
  ax.errorbar(ts, means, yerr=[np.std(p[1]) for p in points], color="tab:blue", marker="o", capsize=3,
              label="mean ± std over seeds")
  # The episodes' own noise: one binomial standard error of each mean (all its seeds' episodes together).
  se = np.array([100 * np.sqrt(m / 100 * (1 - m / 100) / (p[3] * len(p[1]))) for m, p in zip(means, points)])
  ax.fill_between(ts, means - se, means + se, color="tab:blue", alpha=0.15, label="± 1 binomial standard error")
  ax.legend(fontsize=8, loc="lower right")
  ax.set_xscale("log", base=2)
  ax.set_xticks(ts, [str(t) for t in ts])
  ax.set_xlabel("decoding steps T (LLM passes over the action block per chunk)")
  ax.set_ylabel(f"success, % ({points[0][3]} episodes per seed)")
  devices = ", ".join(sorted({p[2] for p in points}))
  ax.set_title(f"decoding steps: success, mean ± std over {'/'.join(map(str, seeds))} seed(s); {devices}", fontsize=9)
  return figures.save(fig, os.path.join(out, "steps.png"), dpi=120)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--workdir", help="trained discrete-diffusion workdir")
  p.add_argument("--suite", default="goal", help="MJX suite (the paper's order/temperature rows are LIBERO-Goal)")
  p.add_argument("--out", required=True)
  p.add_argument("--groups", default="order,temperature,steps,remask,candidates", type=lambda s: s.split(","))
  p.add_argument("--perturbations", default="", type=lambda s: [x for x in s.split(",") if x],
                 help="e.g. lang,vision: the order and temperature rows again under each")
  p.add_argument("--seeds", default="0,1,2", type=lambda s: [int(x) for x in s.split(",")])
  p.add_argument("--episodes_per_task", type=int, default=50)
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--table", action="store_true", help="only rebuild ablations.md from the files")
  p.add_argument("eval_args", nargs="*", help="extra flags for ddvla_jax.eval (after --)")
  args = p.parse_args(argv)
  try:
    if args.table:
      write_table(args.out, args.groups, folder_perturbations(args.out, args.perturbations))
      return 0
    if not args.workdir:
      p.error("--workdir is required unless --table")
    return run_all(args)
  except ValueError as e:  # a folder that cannot make one table (mixed checkpoints or runs): one line, no traceback
    raise SystemExit(f"error: {e}") from e


if __name__ == "__main__":
  sys.exit(main())
