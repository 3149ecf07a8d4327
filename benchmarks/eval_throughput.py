"""The MJX eval with the policy in the loop: rollout wall time and env-steps/s per suite and card, from the
committed GPU evaluations (issue 17, item 4), and the four suites' sum as the 2000-episode figure.

  python benchmarks/eval_throughput.py --out benchmarks/results/eval_throughput_gpu.json \\
      --md benchmarks/results/eval_throughput_gpu.md [--glob 'benchmarks/results/mjx_*_small_*']

Every row is read from a `results.json` that `python -m ddvla_jax.eval` wrote on the GPU (`wall_time_s`: the
batched rollout after compile, policy included; `compile_time_s` apart): 500 episodes (10 tasks x 50
inits) in one batch, discrete diffusion T = 12, in-distribution. Env-steps/s counts every env of the batch
for every control step of the suite's limit (`tasks.MAX_STEPS`): the batch steps until its limit, done
episodes frozen. The "all four" row adds the medians of suites measured in separate runs; one
`--suite=all` run would pay one compile per suite, as these did.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
from collections import defaultdict

import numpy as np

from ddvla_jax.benchmarking import markdown_table, write_report
from ddvla_jax.envs.tasks import MAX_STEPS, SUITES


def rows_of(paths):
  """[{suite, card, wall_s, compile_s, episodes, env_steps_per_s, file}] of the GPU in-distribution 500-episode
  diffusion evaluations among `paths` (others are skipped)."""
  out = []
  for p in sorted(paths):
    with open(p) as f:
      r = json.load(f)
    dev = str(r.get("device", ""))
    if (not dev.startswith("gpu:") or r.get("perturbation") or r.get("episodes") != 500 or r.get("benchmark") != "mjx"
        or (r.get("decoder") or {}).get("decoder") != "diffusion" or (r.get("decoder") or {}).get("steps") != 12):
      continue
    wall = float(r["wall_time_s"])
    out.append({"suite": r["suite"], "card": dev[4:], "wall_s": wall, "compile_s": float(r["compile_time_s"]),
                "compile_cache_hit": bool(r.get("compile_cache_hit")), "episodes": 500,
                "env_steps_per_s": 500 * MAX_STEPS[r["suite"]] / wall, "file": p})
  return out


def summarize(rows):
  """Per (card, suite): the median rollout wall, its min-max, env-steps/s and the run count; per card the
  sum over the four suites when all four were measured."""
  by = defaultdict(list)
  for r in rows:
    by[(r["card"], r["suite"])].append(r)
  table = []
  for (card, suite), rs in sorted(by.items(), key=lambda kv: (kv[0][0], SUITES.index(kv[0][1]))):
    walls = np.array([r["wall_s"] for r in rs])
    med = float(np.median(walls))
    table.append({"card": card, "suite": suite, "runs": len(rs), "wall_s_median": med, "wall_s_min": float(walls.min()),
                  "wall_s_max": float(walls.max()), "control_steps": MAX_STEPS[suite],
                  "env_steps_per_s": 500 * MAX_STEPS[suite] / med,
                  "compile_s_median_cache_hit": float(np.median([r["compile_s"] for r in rs if r["compile_cache_hit"]]))
                  if any(r["compile_cache_hit"] for r in rs) else None})
  totals = []
  for card in sorted({t["card"] for t in table}):
    mine = {t["suite"]: t for t in table if t["card"] == card}
    if all(s in mine for s in SUITES):
      wall = sum(mine[s]["wall_s_median"] for s in SUITES)
      steps = sum(500 * MAX_STEPS[s] for s in SUITES)
      totals.append({"card": card, "episodes": 2000, "wall_s": wall, "env_steps_per_s": steps / wall})
  return table, totals


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--glob", default="benchmarks/results/mjx_*_small_*", help="result folders to search (recursively)")
  p.add_argument("--out", required=True)
  p.add_argument("--md", default=None)
  a = p.parse_args(argv)
  paths = [f for d in glob.glob(a.glob) for f in glob.glob(os.path.join(d, "**", "results.json"), recursive=True)]
  rows = rows_of(paths)
  if not rows:
    raise SystemExit(f"error: no GPU 500-episode diffusion evaluation under {a.glob!r}")
  table, totals = summarize(rows)
  md = ["# MJX eval throughput with the policy in the loop (`small`, 500 episodes a batch, T = 12)", "",
        "From the committed GPU evaluations (`benchmarks/eval_throughput.py`): rollout wall after compile, the",
        "median over runs with its min-max; env-steps/s = 500 x the suite's control-step limit / wall.", "",
        markdown_table(["card", "suite", "runs", "rollout s (median)", "min-max", "control steps", "env-steps/s",
                        "compile s (cache hit)"],
                       [[t["card"], t["suite"], t["runs"], f"{t['wall_s_median']:.1f}",
                         f"{t['wall_s_min']:.1f}-{t['wall_s_max']:.1f}", t["control_steps"], f"{t['env_steps_per_s']:.0f}",
                         "" if t["compile_s_median_cache_hit"] is None else f"{t['compile_s_median_cache_hit']:.1f}"]
                        for t in table]), ""]
  if totals:
    md += ["All four suites (the sum of the suites' medians; separate runs):", "",
           markdown_table(["card", "episodes", "rollout s", "env-steps/s"],
                          [[t["card"], t["episodes"], f"{t['wall_s']:.1f}", f"{t['env_steps_per_s']:.0f}"] for t in totals]), ""]
  report = {"rows": rows, "table": table, "all_four": totals}
  write_report(report, a.out, None)
  if a.md:
    with open(a.md, "w") as f:
      f.write("\n".join(md))
  print("\n".join(md))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
