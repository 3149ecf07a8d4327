"""Action heads on one backbone (issue 16, part 1: the paper's "no robot pretraining" table).

    python experiments/action_heads.py --out=experiments/results/heads_small            # small, joint, 3 seeds
    python experiments/action_heads.py --preset=tiny --suite=spatial --seeds=0 --out=/tmp/h -- --config.train.steps=20
    python experiments/action_heads.py --table --out=experiments/results/heads_small    # rebuild heads.md only

For every head (`configs/mjx.py:PRESET,HEAD`) and training seed: train into OUT/runs/HEAD_seedS
(`--config.seed=S`; a rerun resumes the workdir, or returns at once when it is finished), then
evaluate each suite on the seed-0 tables into OUT/results/HEAD/seedS/SUITE.json. A results
file that passes the schema is not produced again, so a cut GPU job resumes. The table
(OUT/heads.md) is built from those files only: per suite and over the suites, mean ± std over
the training seeds found, beside the paper's LIBERO number.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import Dict, List, Sequence

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _runs import Progress, call, load_valid, module_cmd, write_markdown  # noqa: E402
from ddvla_jax.evaluation.table import format_mean_spread, seed_summary, spread  # noqa: E402

HEADS = ("diffusion", "parallel", "ar", "fast", "flow")
# The paper's Table ("no robot pretraining", LIBERO average, %): single runs, context only.
PAPER = {"ar": 81.2, "parallel": 94.2, "fast": 91.1, "flow": 94.9, "diffusion": 95.1}


def suites_of(spec: str) -> List[str]:
  from ddvla_jax.envs.tasks import SUITES
  names = list(SUITES) if spec == "all" else [s for s in spec.split(",") if s]
  bad = [s for s in names if s not in SUITES]
  if bad or not names:
    raise SystemExit(f"error: unknown suite(s) {bad or [spec]}; use {', '.join(SUITES)} or all")
  return names


def result_path(out: str, head: str, seed: int, suite: str) -> str:
  return os.path.join(out, "results", head, f"seed{seed}", f"{suite}.json")


def run_all(args) -> int:
  suites = suites_of(args.suite)
  jobs = [(h, s) for h in args.heads for s in args.seeds]
  progress, failed = Progress(len(jobs)), 0
  for head, seed in jobs:
    wd = os.path.join(args.out, "runs", f"{head}_seed{seed}")
    todo = [s for s in suites if load_valid(result_path(args.out, head, seed, s)) is None]
    progress.start(f"{head} seed {seed}: " + (f"train + eval {','.join(todo)}" if todo else "done"))
    if todo:
      rc = call(module_cmd("ddvla_jax.train", f"--config=configs/mjx.py:{args.preset},{head}", f"--workdir={wd}",
                           f"--config.seed={seed}", f"--config.data.suite={args.suite}", *args.train_args))
      if rc != 0:
        print(f"  training exited with {rc}; evaluating its latest checkpoint if there is one", flush=True)
      for suite in todo:
        path = result_path(args.out, head, seed, suite)
        rc = call(module_cmd("ddvla_jax.eval", f"--workdir={wd}", f"--suite={suite}", f"--out={path}",
                             f"--episodes_per_task={args.episodes_per_task}", "--nofigure", *args.eval_args))
        if rc != 0 or load_valid(path) is None:
          failed += 1
          print(f"  eval of {suite} failed (exit {rc}); rerun the script to retry it", flush=True)
    progress.finish()
  write_table(args.out, args.heads, suites)
  return 1 if failed else 0


def head_rows(out: str, heads: Sequence[str], suites: Sequence[str]) -> Dict[str, Dict[str, object]]:
  """{head: {suite: seed_summary or None, "mean": summary of the per-seed suite means or None}}.

  The over-suites row uses only the seeds that have every suite (a seed with a missing suite
  would bias the mean toward the suites it has)."""
  rows = {}
  for head in heads:
    per = {}
    seeds_dir = os.path.join(out, "results", head)
    seeds = sorted(d for d in os.listdir(seeds_dir) if d.startswith("seed")) if os.path.isdir(seeds_dir) else []
    by_seed = {sd: {s: load_valid(os.path.join(seeds_dir, sd, f"{s}.json")) for s in suites} for sd in seeds}
    for s in suites:
      found = [r[s] for r in by_seed.values() if r[s] is not None]
      per[s] = seed_summary(found) if found else None
    complete = [r for r in by_seed.values() if all(r[s] is not None for s in suites)]
    per["mean"] = spread([sum(r[s]["success_rate"] for s in suites) / len(suites) for r in complete]) \
        if complete else None
    rows[head] = per
  return rows


def write_table(out: str, heads: Sequence[str], suites: Sequence[str]) -> str:
  rows = head_rows(out, heads, suites)
  cards = sorted({s["device"] for per in rows.values() for k, s in per.items() if k != "mean" and s})
  lines = ["# Action heads on one backbone", "",
           "Built by `experiments/action_heads.py --table` from the results files under `results/`: success "
           "in %, mean ± std over training seeds (n = seeds), each seed evaluated on the seed-0 tables. "
           f"Card(s): {', '.join(cards) or 'none yet'}.", "",
           "| head | " + " | ".join(suites) + " | mean over suites | min-max | paper (LIBERO avg) |",
           "| --- | " + " | ".join("---" for _ in suites) + " | --- | --- | --- |"]
  for head in heads:
    per = rows[head]
    cells = [f"{format_mean_spread(per[s])} (n={per[s]['n']}, {per[s]['episodes']} ep)" if per[s] else "not run"
             for s in suites]
    m = per["mean"]
    mean = f"{format_mean_spread(m)} (n={m['n']})" if m else "not run"
    spread = f"{100 * m['min']:.1f}-{100 * m['max']:.1f}" if m else ""
    lines.append(f"| {head} | " + " | ".join(cells) + f" | {mean} | {spread} | {PAPER.get(head, '')} |")
  return write_markdown(out, "heads.md", lines)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--out", required=True)
  p.add_argument("--preset", default="small")
  p.add_argument("--suite", default="all", help="training data and evaluation: a suite, a comma list or all (joint)")
  p.add_argument("--heads", default=",".join(HEADS), type=lambda s: [h for h in s.split(",") if h])
  p.add_argument("--seeds", default="0,1,2", type=lambda s: [int(x) for x in s.split(",")])
  p.add_argument("--episodes_per_task", type=int, default=50)
  p.add_argument("--eval_args", default="", type=lambda s: s.split(), help="extra eval flags, space-separated")
  p.add_argument("--table", action="store_true", help="only rebuild heads.md from the files")
  p.add_argument("train_args", nargs="*", help="extra train flags (after --), e.g. --config.train.steps=3000")
  args = p.parse_args(argv)
  bad = [h for h in args.heads if h not in HEADS]
  if bad:
    p.error(f"unknown head(s) {bad}; known: {', '.join(HEADS)}")
  if args.table:
    write_table(args.out, args.heads, suites_of(args.suite))
    return 0
  return run_all(args)


if __name__ == "__main__":
  sys.exit(main())
