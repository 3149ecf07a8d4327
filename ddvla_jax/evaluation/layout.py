"""Does success depend on where the objects were? Success per init state against the init layout.

    python -m ddvla_jax.evaluation.layout RESULTS.json [RESULTS.json ...] --out=DIR

Every MJX init state moves each placed body by uniform noise (+-1-2 cm, `tasks.Task.noise`).
A policy that localizes the objects succeeds wherever they are; one that has learned a mean
trajectory succeeds only when the object it must grasp happens to sit near where that trajectory
goes. This module reads MJX results files of one suite and perturbation (runs that differ in a
seed, or in the params evaluated), counts per (task, init) how many of them succeeded, and
correlates that count with each body's displacement along x and y (`envs.suite.init_layout`, the
same positions the env's tables hold); bodies shuffled over several spots (object) are also counted
per spot. Writes DIR/by_position.json (per task: the body and axis
whose displacement best predicts success, Pearson r, and every body's r) and DIR/by_position.png
(per task: success against that displacement), and DIR/by_spot.png where bodies are shuffled.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, Sequence

import numpy as np

from ddvla_jax import figures
from ddvla_jax.evaluation import results as results_lib
from ddvla_jax.evaluation.flags import EvalError

AXES = ("x", "y")


def successes_by_init(runs: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
  """Runs (MJX results dicts of one suite, perturbation and init-id list) -> {"suite", "perturbation",
  "init_ids" [N], "task_ids" [T], "count" [T, N] int: runs that succeeded at (task, init), "runs"}."""
  if not runs:
    raise EvalError("no results files given")
  first = runs[0]
  setup = lambda r: (r["suite"], r.get("perturbation"), r["seeds"]["init_ids"], [t["task_id"] for t in r["tasks"]])
  for r in runs:
    if r.get("benchmark") != "mjx":
      raise EvalError(f"success by position needs MJX results; got benchmark {r.get('benchmark')!r}")
    if setup(r) != setup(first):
      raise EvalError("results differ in suite, perturbation, tasks or init ids; compare runs of one eval set-up")
  count = np.sum([[t["success_by_init"] for t in r["tasks"]] for r in runs], axis=0).astype(int)
  return {"suite": first["suite"], "perturbation": first.get("perturbation"),
          "init_ids": list(first["seeds"]["init_ids"]), "task_ids": [t["task_id"] for t in first["tasks"]],
          "names": [t["name"] for t in first["tasks"]], "count": count, "runs": len(runs)}


def init_positions(s: Dict[str, Any]) -> Dict[int, list]:
  """task id -> [N] init layouts (body name -> world position [3]) of `successes_by_init`'s dict, as the
  eval tables (env seed 0) place them: computed once for `displacements` and `by_spot`."""
  from ddvla_jax.envs.suite import init_layout
  return {t: [init_layout(s["suite"], t, i, seed=0, perturbation=s["perturbation"]) for i in s["init_ids"]]
          for t in s["task_ids"]}


def displacements(pos: Sequence[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
  """'body.axis' -> [N] displacement (m) of that body from its mean over one task's init layouts `pos`
  (`init_positions`), for the bodies whose position varies between inits."""
  out = {}
  for name in sorted(pos[0]):
    for k, ax in enumerate(AXES):
      v = np.array([p[name][k] for p in pos])
      if np.ptp(v) > 1e-6:
        out[f"{name}.{ax}"] = v - v.mean()
  return out


SPOT_RADIUS = 0.05  # m: init noise is +-1-2 cm, distinct base spots (object's four boxes) are >= 13 cm apart


def by_spot(s: Dict[str, Any], pos: Dict[int, list]) -> Dict[str, list]:
  """Success per base spot of every body that some task places at more than one spot (object: the target
  and its distractors are shuffled over four box spots per init; correlating with a displacement cannot
  show that), from `successes_by_init`'s dict and its `init_positions`. -> {body: [{"xy" [2] mean position, "episodes", "successes",
  "rate"}, ...] by x, then y}, over all its tasks and runs; bodies that keep one spot per task are left out."""
  out = {}
  for body in sorted(pos[s["task_ids"][0]][0]):
    spots: list = []  # [sum xy, n positions, episodes, successes]
    shuffled = False
    for t, row in zip(s["task_ids"], s["count"]):
      seen = set()
      for p, c in zip(pos[t], row):
        xy = np.asarray(p[body][:2], float)
        k = next((j for j, sp in enumerate(spots) if np.linalg.norm(sp[0] / sp[1] - xy) < SPOT_RADIUS), None)
        if k is None:
          spots.append([np.zeros(2), 0, 0, 0])
          k = len(spots) - 1
        sp = spots[k]
        sp[0] = sp[0] + xy
        sp[1] += 1
        sp[2] += s["runs"]
        sp[3] += int(c)
        seen.add(k)
      shuffled |= len(seen) > 1
    if shuffled:
      rows = [{"xy": (sp[0] / sp[1]).round(3).tolist(), "episodes": sp[2], "successes": sp[3],
               "rate": sp[3] / sp[2]} for sp in spots]
      out[body] = sorted(rows, key=lambda r: tuple(r["xy"]))
  return out


def analyse(runs: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
  """Per task: Pearson r between the success count and each body's displacement, the best one first;
  and `by_spot` for bodies shuffled over several spots."""
  s = successes_by_init(runs)
  pos = init_positions(s)
  tasks = []
  for row, tid, name in zip(s["count"], s["task_ids"], s["names"]):
    disp = displacements(pos[tid])
    # An all-success or all-failure task has no variance to explain: r is undefined, not 0.
    rs = {k: (float(np.corrcoef(v, row)[0, 1]) if row.std() > 0 else None) for k, v in disp.items()}
    ranked = sorted((k for k in rs if rs[k] is not None), key=lambda k: -abs(rs[k]))
    best = ranked[0] if ranked else None
    tasks.append({"task_id": tid, "name": name, "success_rate": float(row.mean() / s["runs"]),
                  "best": best, "r": rs[best] if best else None, "r_by_body_axis": rs,
                  "count_by_init": row.tolist(),
                  "best_displacement_cm": (100 * disp[best]).round(3).tolist() if best else None})
  # The cards the runs were evaluated on: the figures name them (a number without its card is half a number).
  devices = sorted({str(r.get("device", "unknown device")) for r in runs})
  return {"suite": s["suite"], "perturbation": s["perturbation"], "runs": s["runs"], "init_ids": s["init_ids"],
          "devices": devices, "tasks": tasks, "by_spot": by_spot(s, pos)}


def _card(analysis: Dict[str, Any]) -> str:
  """' (gpu:NVIDIA H200)': the figures' default title's suffix; '' for an analysis without devices."""
  devices = analysis.get("devices") or []
  return f" ({', '.join(devices)})" if devices else ""


def figure(analysis: Dict[str, Any], path: str, title: str = "") -> None:
  """One panel per task: the fraction of runs that succeeded at each init (dots) against the
  displacement of the best-correlated body along its axis, with the mean in 4 equal-count bins."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  tasks = analysis["tasks"]
  cols = min(5, len(tasks))
  rows = -(-len(tasks) // cols)
  fig, axes = plt.subplots(rows, cols, figsize=(3.1 * cols, 2.7 * rows), squeeze=False, sharey=True)
  n = analysis["runs"]
  for ax, t in zip(axes.flat, tasks):
    frac = np.asarray(t["count_by_init"]) / n
    if t["best"] is None:
      ax.text(0.5, 0.5, f"success {100 * t['success_rate']:.0f}% at every init", ha="center", transform=ax.transAxes)
    else:
      x = np.asarray(t["best_displacement_cm"])
      jitter = (np.random.default_rng(t["task_id"]).random(len(frac)) - 0.5) * (0.6 / max(n, 1))
      ax.scatter(x, frac + jitter, s=12, alpha=0.6)
      order = np.argsort(x)
      bins = np.array_split(order, 4)
      ax.plot([x[b].mean() for b in bins], [frac[b].mean() for b in bins], "k-o", ms=3, lw=1.2)
      ax.set_xlabel(f"{t['best']} displacement, cm  (r = {t['r']:+.2f})", fontsize=8)
    ax.set_title(f"{t['task_id']} {t['name'][:28]}  {100 * t['success_rate']:.0f}%", fontsize=8)
    ax.set_ylim(-0.1, 1.1)
    ax.grid(alpha=0.3)
  for ax in axes.flat[len(tasks):]:
    ax.axis("off")
  for ax in axes[:, 0]:
    ax.set_ylabel(f"success, fraction of {n} runs", fontsize=8)
  fig.suptitle(title or f"MJX {analysis['suite']}: success per init against the displaced body{_card(analysis)}",
               fontsize=10)
  figures.save(fig, path)


def spot_figure(analysis: Dict[str, Any], path: str, title: str = "") -> None:
  """One panel per shuffled body: its spots at their table positions (x, y m), each a disc sized by
  the episodes that put the body there and labelled with the success rate there."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  bodies = analysis["by_spot"]
  fig, axes = plt.subplots(1, len(bodies), figsize=(3.2 * len(bodies), 3.2), squeeze=False)
  top = max(max(sp["rate"] for sp in spots) for spots in bodies.values()) or 1.0  # one colour scale for all panels
  for ax, (body, spots) in zip(axes[0], bodies.items()):
    xy = np.array([sp["xy"] for sp in spots])
    rate = np.array([sp["rate"] for sp in spots])
    ax.scatter(xy[:, 1], xy[:, 0], s=[6 * sp["episodes"] for sp in spots], c=rate, cmap="viridis",
               vmin=0, vmax=top, edgecolors="k")
    for (x, y), sp in zip(xy, spots):
      ax.annotate(f"{100 * sp['rate']:.0f}%\n{sp['successes']}/{sp['episodes']}", (y, x), ha="center",
                  va="center", fontsize=7, xytext=(0, -22), textcoords="offset points")
    pad = 0.08
    ax.set_xlim(xy[:, 1].min() - pad, xy[:, 1].max() + pad)
    ax.set_ylim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
    ax.set_xlabel("y (m)", fontsize=8)
    ax.set_ylabel("x (m)", fontsize=8)
    ax.set_title(f"{body}: success by its spot", fontsize=9)
    ax.grid(alpha=0.3)
  fig.suptitle(title or f"MJX {analysis['suite']}: success by where each shuffled body stood{_card(analysis)}",
               fontsize=10)
  figures.save(fig, path)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("results", nargs="+", help="MJX results.json files of one suite and perturbation")
  p.add_argument("--out", required=True, help="folder for by_position.json and by_position.png")
  p.add_argument("--title", default="", help="figure title (name the runs and the card)")
  args = p.parse_args(argv)
  try:
    analysis = analyse([results_lib.read_results(f) for f in args.results])
  except (EvalError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  analysis["files"] = list(args.results)
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "by_position.json"), "w") as f:
    json.dump(analysis, f, indent=1)
  figure(analysis, os.path.join(args.out, "by_position.png"), args.title)
  if analysis["by_spot"]:
    spot_figure(analysis, os.path.join(args.out, "by_spot.png"), args.title)
  for t in analysis["tasks"]:
    r = "n/a" if t["r"] is None else f"{t['r']:+.2f}"
    print(f"task {t['task_id']:>2} {100 * t['success_rate']:5.1f}%  best {t['best'] or '-':<14} r {r}  {t['name']}")
  for body, spots in analysis["by_spot"].items():
    cells = ", ".join(f"({sp['xy'][0]:.2f}, {sp['xy'][1]:.2f}) {sp['successes']}/{sp['episodes']}" for sp in spots)
    print(f"{body} by spot (x, y m): {cells}")
  print(f"wrote {args.out}/by_position.json and by_position.png")
  return 0


if __name__ == "__main__":
  sys.exit(main())
