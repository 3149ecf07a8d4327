"""Why random weights overstate the logit error of int8 / fp8 serving: the error over depth and layer gain.

    python benchmarks/quant_logits_depth.py --out benchmarks/results/quant_logits_depth_cpu.json --md ...md

Towerless VLAs of the tiny preset's LLM at width d and L layers, float32, random weights N(0, std^2)
(`weights.random`, what the 7B timing runs use), through `benchmarking.logits_error` for each format.
A matmul's output std over its input's is about std * sqrt(d) (the "gain"): the timing runs' std 0.02 is
a gain of 0.64 at d = 1024 and 1.28 at d = 4096 (Llama-2-7B). Where the gain passes 1 the random layers
amplify any perturbation, so the logit error grows with depth far faster than a trained model's would.
"""
from __future__ import annotations

import argparse
import sys

from ddvla_jax import benchmarking as bench

# (width, layers, std): the timing runs' std 0.02 over depth at two widths, and the gain of 7B's 0.02 (1.28)
# reproduced at d = 1024 (std 0.04).
GRID = ((256, 2, 0.02), (256, 8, 0.02), (256, 32, 0.02), (1024, 2, 0.02), (1024, 8, 0.02), (1024, 32, 0.02),
        (1024, 8, 0.04), (1024, 32, 0.04))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--out", required=True)
  p.add_argument("--md", default=None)
  p.add_argument("--weights", default="bf16,int8,fp8")
  args = p.parse_args(argv)
  import flax.linen as nn
  import jax
  from ddvla_jax import hardware
  from ddvla_jax.models import vla as vla_lib
  from ddvla_jax.weights import random as random_weights
  formats = bench.parse_list(args.weights, str, "weights")
  base = vla_lib.preset("tiny")
  base = base.replace(vision=(), num_views=1, proprio_dim=0, horizon=2, max_prompt_len=31)
  report = dict(benchmark="quant_logits_depth", **hardware.device_info(), prompt_tokens=31,
                action_len=base.action_len, rows=[])
  for d, layers, std in GRID:
    llm = base.llm.replace(hidden_size=d, intermediate_size=int(d * 2.6875), num_layers=layers, num_heads=d // 64,
                           num_kv_heads=d // 64, head_dim=64, param_dtype="float32", dtype="float32")
    cfg = base.replace(llm=llm)
    abstract = jax.eval_shape(lambda r, c=cfg: nn.unbox(vla_lib.init_params(c, r)), jax.random.key(0))
    params = random_weights.random_params(abstract, 0, std=std)
    errs = {w: bench.logits_error(cfg, params, w, seed=2) for w in formats}
    row = dict(width=d, layers=layers, std=std, gain=round(std * d ** 0.5, 3), errors=errs)
    report["rows"].append(row)
    bench.log(f"d={d} L={layers} std={std} gain={row['gain']}: " +
              ", ".join(f"{w} rel RMS {e['rel_rms']:.4f}" for w, e in errs.items()))
    md = (f"Action-logit error of the serving formats on random towerless VLAs ({report['device_kind']}, float32, "
          "one forward, 31 prompt tokens, all-[MASK] actions): relative RMS (argmax agreement)\n\n"
          + bench.markdown_table(["width", "layers", "std", "gain std*sqrt(d)", *formats],
                                 [[r["width"], r["layers"], r["std"], r["gain"],
                                   *[f"{e['rel_rms']:.4f} ({e['argmax_agreement']:.2f})" for e in r["errors"].values()]]
                                  for r in report["rows"]]) + "\n")
    bench.write_report(report, args.out, args.md, md)
  print(md)
  return 0


if __name__ == "__main__":
  sys.exit(main())
