"""Do int8 / fp8 / bf16 serving weights decode what a trained checkpoint's own weights decode?

    python benchmarks/quant_agreement.py --workdir=DIR --suite=goal --out=quant_agreement.json [--md=...]

Observations are held-out expert windows (`diagnose.heldout_rows`: fresh demos of init seed
`--demo_seed`, every `--stride`-th step), decoded by the checkpoint's `Policy` and by the same
policy serving each `--weights` format, with the same key per batch
(`benchmarking.decode_agreement`). Issue 17's bar: >= 99% of the action tokens equal.
Random weights cannot answer this: at 7B shape their logits move by tens of percent under
int8 (`benchmarks/results/quant_logits_h200.md`) because random layers amplify any
perturbation (docs/performance.md), which trained layers do not.
"""
from __future__ import annotations

import argparse
import os
import sys

from ddvla_jax import benchmarking as bench


def parse_args(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--workdir", required=True, help="training workdir (meta/ + checkpoints/)")
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--suite", default="goal", help="MJX suite of the held-out demos")
  p.add_argument("--episodes_per_task", type=int, default=2)
  p.add_argument("--demo_seed", type=int, default=2, help="init seed of the held-out demos (not 0 or 1)")
  p.add_argument("--stride", type=int, default=10)
  p.add_argument("--batch", type=int, default=32)
  p.add_argument("--weights", default="bf16,int8,fp8")
  p.add_argument("--params", default="auto", choices=("auto", "ema", "params"), help="which params of the checkpoint")
  p.add_argument("--out", required=True)
  p.add_argument("--md", default=None)
  args = p.parse_args(argv)
  from ddvla_jax import quantize
  args.weights = bench.parse_list(args.weights, str, "weights")
  bad = [w for w in args.weights if w not in quantize.WEIGHT_FORMATS or w == "native"]
  if bad or not args.weights:
    p.error(f"--weights: {bad or 'none'}; use a comma list of {', '.join(quantize.WEIGHT_FORMATS[1:])}")
  if args.demo_seed in (0, 1):
    p.error(f"--demo_seed={args.demo_seed} is not held out (0: evaluation tables, 1: training demos)")
  return args


def main(argv=None) -> int:
  args = parse_args(argv)
  import numpy as np
  from ddvla_jax import checkpoints, diagnose, hardware
  from ddvla_jax.envs import generate
  from ddvla_jax.policy import Policy
  try:
    generate.suite_names(args.suite)
    policy = Policy.from_checkpoint(args.workdir, step=args.step, weights=args.params)
  except (ValueError, FileNotFoundError, checkpoints.CheckpointError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  bench.log(f"{policy.config.llm.num_layers}-layer d={policy.config.llm.hidden_size} policy, step {policy.step}; "
            f"demos of {args.suite}, {args.episodes_per_task} per task, seed {args.demo_seed}")
  episodes = generate.generate_episodes(args.suite, args.episodes_per_task, args.demo_seed,
                                        policy.source_image_size or 128, progress=True)
  images, proprio, instructions, _, _, prev = diagnose.heldout_rows(episodes, policy.horizon, args.stride)
  batches = [{"images": images[s:s + args.batch], "proprio": proprio[s:s + args.batch],
              "prev_action": prev[s:s + args.batch], "instruction": instructions[s:s + args.batch]}
             for s in range(0, len(images), args.batch)]
  bench.log(f"{len(images)} observations in {len(batches)} batches; decoding native + {', '.join(args.weights)}")
  result = bench.decode_agreement(policy, batches, args.weights)
  report = dict(benchmark="quant_agreement", **hardware.device_info(), workdir=os.path.abspath(args.workdir), checkpoint_step=policy.step,
                params=policy.weights, suite=args.suite, demo_seed=args.demo_seed, episodes=len(episodes),
                stride=args.stride, decoder=policy.decoder, decode=policy.decode_config.to_dict(),
                model=dict(layers=policy.config.llm.num_layers, hidden=policy.config.llm.hidden_size,
                           param_dtype=str(np.dtype(policy.config.llm.param_dtype))),
                agreement=result)
  rows = [[fmt, f"{100 * r['token_agreement']:.2f}%", f"{100 * r['within_one_bin']:.2f}%",
           f"{100 * r['first_action_agreement']:.2f}%",
           f"{100 * r['chunk_agreement']:.1f}%", f"{r['action_mean_abs']:.2e}", f"{r['action_max_abs']:.3f}", r["rows"]]
          for fmt, r in result.items()]
  md = (f"Serving formats against the checkpoint's own weights ({report.get('device_kind', '?')}, step {policy.step}, "
        f"{policy.weights} params; {len(images)} held-out {args.suite} windows, same key per batch):\n\n"
        + bench.markdown_table(["weights", "tokens equal", "within one bin", "first action's tokens equal", "whole chunks", "mean |action diff|",
                                "max |action diff|", "rows"], rows) + "\n")
  bench.write_report(report, args.out, args.md, md)
  print(md)
  return 0


if __name__ == "__main__":
  sys.exit(main())
