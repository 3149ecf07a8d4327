"""Full-policy latency per action chunk at OpenVLA-7B shapes, `Policy.infer` end to end (random bf16 weights).

What is timed: `Policy.infer` of a `Policy` built from the `openvla_7b`
`VLAConfig` (numpy uint8 images + proprio + instruction strings -> numpy
actions [B, H, 7]: validation, tokenization, host-to-device transfers, the
jitted preprocessing + `policy.generate` + detokenization, the copy back),
so the towers, projector, prefix pass and every decoding step are in the
number (`ms_*`); beside it `device_ms_*`, the same jitted function on
device-resident inputs. Shapes (default): SigLIP so400m/14 + DINOv2
ViT-L/14-reg at 224 (256 patches each, fused), V in {1, 2} views, a proprio
token, 20 prompt slots (filled by a filler instruction), H = 8 x 7 dims ->
L = 56 action tokens; prefix P = 1 + 256 V + 1 + 20 (278 or 534 tokens);
Llama-2-7B; B in {1, 8}. The library builds and runs everything
(`benchmarking.measure_variants`); this script only picks shapes.

Variants (`perf.VARIANTS`):
  dd_cache   discrete diffusion, T = 12, exact prefix cache (1 prefix pass + T action passes)
  dd_full    discrete diffusion, T = 12, attention='full_bidirectional': every step recomputes
             the whole sequence (the released PyTorch code's semantics; no exact cache)
  parallel   one-shot parallel decoding (T = 1) with the prefix cache
  ar         left-to-right AR over L tokens with the KV cache (1 + L passes)

Weights are random (N(0, 0.02), norm gains 1, biases 0) of the library
init's shapes, drawn on the device in bf16 (`benchmarking.random_vla_params`;
a 7B tree is ~15 GB of HBM, never fp32 on the host). The param tree does not
depend on the number of views, so one tree serves V = 1 and 2. Timing: the
first call of every variant (compile) threaded over variants
(--compile-threads), `--warmup` untimed calls, then the median and p90 of
`--repeats` calls. Beside every number (`ddvla_jax.perf`):

  weight_read_floor_ms   bytes read / HBM bandwidth: towers + projector once, plus the LLM
                         blocks + action head once per LLM pass (embedding table and the unused
                         LM head excluded)
  roofline_floor_ms      towers, then every pass: max(bytes / bandwidth, model FLOPs / peak), summed
  x_floor, x_weight_read ms_median over the roofline and the weight-read floor
  paper_ms               the paper's Table (inference speed, LIBERO-Goal, 1x H800)

Results are written after every measurement, so a run cut short keeps what it
measured.

  python benchmarks/policy_latency.py --out benchmarks/results/policy_latency_h100.json \\
      --md benchmarks/results/policy_latency_h100.md
  python benchmarks/policy_latency.py --variants dd_cache,ar --views 2 --batches 1 --out /tmp/p.json
  python benchmarks/policy_latency.py --tiny --out /tmp/tiny.json          # CPU smoke run
"""
from __future__ import annotations

import argparse

import argparse

import jax.numpy as jnp

from ddvla_jax import benchmarking as bench
from ddvla_jax import hardware, perf
from ddvla_jax.models import vla as vla_lib

VARIANTS = perf.VARIANTS
# The paper's Table "Inference speed comparison on LIBERO-Goal", measured on 1x NVIDIA H800.
PAPER = {
    "source": "Discrete Diffusion VLA, Table 'Inference speed comparison on LIBERO-Goal' (1x NVIDIA H800); "
              "LIBERO setting with 2 views (third-person + wrist)",
    "device": "NVIDIA H800",
    "discrete_diffusion_vla_T12_ms": 68.8,
    "openvla_ar_kv_cache_ms": 136.2,
    "openvla_ar_no_kv_cache_ms": 209.5,
    "openvla_oft_parallel_ms": 31.1,
    "openvla_oft_continuous_diffusion_T12_ms": 67.1,
}
PAPER_MS = {"dd_cache": 68.8, "dd_full": 68.8, "parallel": 31.1, "ar": 136.2}


def model_config(*, tiny: bool, num_views: int, prompt_len: int, horizon: int = 8, scan_layers: bool = False,
                 vit_attention: str | None = None) -> vla_lib.VLAConfig:
  """openvla_7b (or tiny) shapes, bf16 params and compute, proprio, `num_views` views."""
  base = vla_lib.preset("tiny" if tiny else "openvla_7b")
  llm = base.llm.replace(param_dtype=jnp.bfloat16, dtype=jnp.bfloat16, scan_layers=scan_layers)
  vision = tuple(v.replace(param_dtype="bfloat16", dtype="bfloat16", scan_layers=scan_layers,
                           attention_impl=vit_attention) for v in base.vision)
  return base.replace(llm=llm, vision=vision, num_views=num_views, proprio_dim=8, horizon=horizon,
                      max_prompt_len=prompt_len)


def markdown(report: dict) -> str:
  s = report["shapes"]
  head = (f"Full-policy latency per action chunk on **{report['device_kind']}** x{report['num_devices']} "
          f"(jax {report['jax_version']}, {report['date']}): `Policy.infer` end to end (device-only: the jitted "
          f"function on device inputs). {report['model_name']} shapes, random bf16 weights "
          f"({report['param_bytes']['total'] / 1e9:.3g} GB); {s['image_size']}px, proprio, {s['prompt_len']} prompt "
          f"tokens, L={s['action_len']} action tokens, K={s['num_bins']}; median / p90 of {report['repeats']} runs. "
          f"Floors (`ddvla_jax.perf`) at {bench.sci(report['hbm_bandwidth'])} B/s and "
          f"{bench.sci(report['peak_flops'])} FLOP/s; x floor = ms / roofline floor. Paper: 1x H800, 2 views.")
  rows = []
  for r in report["results"]:
    name = perf.DESCRIPTIONS[r["variant"]].format(T=report["steps"])
    if "error" in r:
      rows.append([name, r["views"], r["batch"], r["llm_passes"], "error: " + r["error"][:60]] + ["-"] * 7)
      continue
    rows.append([name, r["views"], r["batch"], r["llm_passes"], r["ms_median"], r["ms_p90"], r["device_ms_median"],
                 r["ms_per_sample"], r["weight_read_floor_ms"], r["roofline_floor_ms"], r["x_floor"], r["paper_ms"]])
  table = bench.markdown_table(
      ["variant", "views", "B", "LLM passes", "ms median", "ms p90", "device ms", "ms / sample",
       "weight-read floor ms", "roofline floor ms", "x floor", "paper ms (H800)"], rows)
  return head + "\n\n" + table


def parse_args(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  bench.add_common_args(ap)
  ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {VARIANTS}")
  ap.add_argument("--views", default=None, help="comma list of view counts, run in this order (default 2,1; tiny 2)")
  ap.add_argument("--batches", default=None, help="comma list of batch sizes (default 1,8; tiny 2)")
  ap.add_argument("--steps", type=int, default=12, help="T of the discrete diffusion variants")
  ap.add_argument("--prompt-len", type=int, default=20, help="prompt slots (filled by the filler instruction)")
  ap.add_argument("--compile-threads", type=int, default=4, help="variants compiled concurrently")
  ap.add_argument("--scan-layers", action="store_true", help="nn.scan the LLM and ViT blocks (faster compile)")
  ap.add_argument("--vit-attention", default=None, choices=("xla", "cudnn"),
                  help="jax.nn.dot_product_attention implementation of the towers (default: jax's choice)")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  args.variants = bench.parse_list(args.variants, str, "variants")
  for v in args.variants:
    if v not in VARIANTS:
      ap.error(f"--variants: {v!r} is not one of {VARIANTS}")
  args.views = bench.parse_list(args.views or ("2" if args.tiny else "2,1"), int, "views")
  args.batches = bench.parse_list(args.batches or ("2" if args.tiny else "1,8"), int, "batches")
  for name in ("views", "batches"):
    if not getattr(args, name) or min(getattr(args, name)) < 1:
      ap.error(f"--{name} must list positive ints; got {getattr(args, name)}")
  if args.steps < 1:
    ap.error(f"--steps must be >= 1; got {args.steps}")
  bench.apply_common_args(args)
  return args


def main(argv=None) -> dict:
  args = parse_args(argv)
  info = hardware.device_info()
  bandwidth, peak = perf.card_specs(info["device_kind"], args.hbm_bandwidth, args.peak_flops)
  cfgs = {v: model_config(tiny=args.tiny, num_views=v, prompt_len=args.prompt_len, scan_layers=args.scan_layers,
                          vit_attention=args.vit_attention) for v in args.views}
  cfg0 = cfgs[args.views[0]]
  bench.log(f"{info['device_kind']} x{info['num_devices']}: init {'tiny' if args.tiny else 'openvla_7b'} params "
            "(bf16, on device)")
  params = bench.random_vla_params(cfg0, args.seed)
  part_bytes = perf.read_bytes(params)
  bench.log(f"params: {vla_lib.param_count(params) / 1e9:.3f} B, {part_bytes['total'] / 1e9:.2f} GB")

  report = dict(
      benchmark="policy_latency", **info, timed="Policy.infer end to end (ms_*) and its jitted function on "
      "device-resident inputs (device_ms_*)", hbm_bandwidth=bandwidth, peak_flops=peak, tiny=args.tiny,
      model_name="tiny" if args.tiny else "openvla_7b", param_count=vla_lib.param_count(params),
      param_bytes=part_bytes, steps=args.steps, repeats=args.repeats, warmup=args.warmup,
      compile_threads=args.compile_threads, scan_layers=args.scan_layers, vit_attention=args.vit_attention,
      shapes=dict(image_size=cfg0.image_size, num_patches_per_view=cfg0.num_patches, prompt_len=args.prompt_len,
                  proprio_dim=cfg0.proprio_dim, horizon=cfg0.horizon, action_dim=cfg0.action_dim,
                  action_len=cfg0.action_len, num_bins=cfg0.num_bins,
                  prefix_len={str(v): c.prefix_len for v, c in cfgs.items()}),
      model={str(v): c.to_dict() for v, c in cfgs.items()}, paper=PAPER,
      card_floors={str(v): perf.card_floor_table(c, args.variants, args.batches, args.steps, part_bytes)
                   for v, c in cfgs.items()}, results=[])

  for views in args.views:
    for b in args.batches:
      for row in bench.measure_variants(cfgs[views], params, args.variants, b, args.steps, repeats=args.repeats,
                                        warmup=args.warmup, bandwidth=bandwidth, peak=peak, end_to_end=True,
                                        threads=args.compile_threads, seed=args.seed + 1, log=bench.log):
        row.update(views=views, paper_ms=PAPER_MS[row["variant"]])
        report["results"].append(row)
        bench.log(" ".join(f"{k}={v}" for k, v in row.items() if k != "tokens"))
        bench.write_report(report, args.out, args.md, markdown(report))
  print(markdown(report))
  return report


if __name__ == "__main__":
  main()
