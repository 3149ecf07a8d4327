"""Measures scripted-expert success per task over the 50 init states.

  python -m ddvla_jax.envs.expert_eval --suites=spatial,object,goal,long --out=docs/expert_success.json

All (task, init) episodes of a suite run batched (no rendering). Writes JSON and prints
a markdown table. `--action-noise=S` adds Gaussian noise of std S to the executed arm actions
(`expert.run_expert`; `--noise-burst=L` holds each draw over pushes of L steps): how precisely a task must be executed, i.e. how far a policy may stray
from the expert's actions before it fails (docs/expert_success.md).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from ddvla_jax.hardware import device_name


def evaluate(suite: str, perturbation: str | None = None, inits: int = 50, tasks=None,
             batch: int | None = None, first_init: int = 0, action_noise: float = 0.0,
             noise_seed: int = 0, noise_burst: int = 0) -> dict:
  """Expert success per task over init states first_init..first_init+inits-1.

  All (task, init) episodes of the suite run in batches of `batch` (default:
  everything at once), one `run_expert` call per batch (batch k draws its noise from
  noise_seed + k).
  """
  import jax
  from ddvla_jax.envs import expert as expert_lib
  from ddvla_jax.envs import suite as suite_lib
  env = suite_lib.make_env(suite, perturbation, render=False)
  ex = expert_lib.Expert(env)
  tasks = list(range(env.num_tasks)) if tasks is None else list(tasks)
  tids = np.repeat(np.asarray(tasks, np.int32), inits)
  iids = np.tile(np.arange(first_init, first_init + inits, dtype=np.int32), len(tasks))
  batch = len(tids) if batch is None else int(batch)
  succ, steps = np.zeros(len(tids), bool), np.zeros(len(tids), np.int32)
  t0 = time.time()
  for lo in range(0, len(tids), batch):
    sl = slice(lo, lo + batch)
    t, i = tids[sl], iids[sl]
    pad = batch - len(t)  # keep one compiled shape
    state, _ = expert_lib.run_expert(env, np.pad(t, (0, pad), mode="edge"),
                                     np.pad(i, (0, pad), mode="edge"), expert=ex, action_noise=action_noise,
                                     noise_seed=noise_seed + lo // batch, noise_burst=noise_burst)
    n = len(t)
    succ[sl] = np.asarray(jax.device_get(state.success))[:n]
    steps[sl] = np.asarray(state.steps)[:n]
    print(f"{suite}: {min(lo + batch, len(tids))}/{len(tids)} episodes, {time.time() - t0:.0f}s",
          flush=True)
  out = {}
  for t in tasks:
    m = tids == t
    s_, st = succ[m], steps[m]
    out[env.task_names[t]] = dict(success=float(s_.mean()), n=int(m.sum()),
                                  failed_inits=iids[m][~s_].tolist(),
                                  mean_steps=float(st[s_].mean()) if s_.any() else None)
  out["_seconds"] = time.time() - t0
  return out


def markdown(results: dict) -> str:
  lines = ["| suite | task | success | mean steps (successes) |", "|---|---|---|---|"]
  for suite, tasks in results.items():
    for name, r in tasks.items():
      if name.startswith("_"):
        continue
      ms = "-" if r["mean_steps"] is None else f"{r['mean_steps']:.0f}"
      lines.append(f"| {suite} | {name} | {100 * r['success']:.0f}% ({round(r['success'] * r['n'])}/{r['n']}) | {ms} |")
  return "\n".join(lines)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__)
  p.add_argument("--suites", default="spatial,object,goal,long")
  p.add_argument("--perturbation", default=None, help="OOD perturbation: lang | vision | layout ('+'-joinable)")
  p.add_argument("--inits", type=int, default=50)
  p.add_argument("--first-init", type=int, default=0)
  p.add_argument("--tasks", default=None, help="comma-separated task ids (default all)")
  p.add_argument("--batch", type=int, default=None, help="episodes per batch (default all)")
  p.add_argument("--action-noise", type=float, default=0.0,
                 help="std of Gaussian noise on the executed arm actions (action units, [0, 1])")
  p.add_argument("--noise-seed", type=int, default=0)
  p.add_argument("--noise-burst", type=int, default=0, help="0: fresh noise each step; L: pushes of L steps")
  p.add_argument("--out", default=None, help="JSON file (merged with an existing one of the same noise)")
  p.add_argument("--cache-dir", default=None, help="jax persistent compilation cache")
  args = p.parse_args(argv)
  from ddvla_jax.envs.expert import check_action_noise, check_noise_burst
  try:
    check_action_noise(args.action_noise, "--action-noise")
    check_noise_burst(args.noise_burst, "--noise-burst")
  except ValueError as e:
    p.error(str(e))
  import jax
  if args.cache_dir:
    jax.config.update("jax_compilation_cache_dir", args.cache_dir)
  results = {}
  if args.out and os.path.exists(args.out):
    with open(args.out) as f:
      prev = json.load(f)
    have = (float(prev.get("action_noise", 0.0)), int(prev.get("noise_burst", 0)))
    if have != (args.action_noise, args.noise_burst):
      p.error(f"{args.out} holds results at action noise {have[0]}, burst {have[1]}, not "
              f"{args.action_noise}, burst {args.noise_burst}: name another --out")
    results = prev.get("results", {})
  tasks = None if args.tasks is None else [int(x) for x in args.tasks.split(",")]
  for s in args.suites.split(","):
    results.setdefault(s, {}).update(evaluate(s, args.perturbation, args.inits, tasks, args.batch,
                                               args.first_init, args.action_noise, args.noise_seed,
                                               args.noise_burst))
    if args.out:
      with open(args.out, "w") as f:
        json.dump(dict(device=f"{device_name()}, jax {jax.__version__}", perturbation=args.perturbation,
                       action_noise=args.action_noise, noise_burst=args.noise_burst, noise_seed=args.noise_seed,
                       results=results), f, indent=1)
  print(markdown(results))


if __name__ == "__main__":
  main()
