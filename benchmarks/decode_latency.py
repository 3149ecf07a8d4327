"""Decode-only latency per action chunk at Llama-2-7B shape, through the shipped policy path.

What is timed: the jitted function `Policy.infer` calls (`Policy._infer`:
input preprocessing, `policy.generate` with `VLA.prefix` / `VLA.actions` and
the `ddvla_jax.decoding` loop, detokenization) on device-resident inputs, of
a `Policy` whose `VLAConfig` is `openvla_7b`'s Llama-2-7B without towers or
proprio: the prefix is BOS + P - 1 prompt tokens (default P = 290), then
L = 8 x 7 = 56 action tokens, K = 256 bins. "Decode only" = no vision
towers; everything else is the library's code (`benchmarking.measure_variants`).
Variants (`perf.VARIANTS`):

  dd_cache   discrete diffusion, T = 12, exact prefix cache (1 prefix pass + T read-only action passes)
  dd_full    discrete diffusion, T = 12, attention='full_bidirectional' (T passes over P + L)
  parallel   T = 1 with the prefix cache (1 + 1 passes)
  ar         autoregressive with the KV cache (1 + L passes)

Weights: random N(0, 0.02) bf16 of the library init's shapes
(`benchmarking.random_vla_params`), `--layouts fused` for the fused QKV and
gate/up layout, served as `--weights native,int8,fp8,bf16` (`DecodeConfig.weights`,
ddvla_jax/quantize.py: weight-only int8 / fp8 with per-channel scales; the
floors use the served bytes). `--logits-error` adds the action-logit error of
each non-native format (`benchmarking.logits_error`). Every row carries its floors (`ddvla_jax.perf`: weight read,
compute, roofline = `floor_ms`) and the ratios `x_floor`, `x_weight_read`;
the report header has the floors of H100 and H200 for every measured
variant. Timing: the median of `--repeats` calls after `--warmup`, each ended
by `block_until_ready`; compile (the first call) is threaded over variants.
Rows are written after every measurement, so a run cut short keeps them.

  python benchmarks/decode_latency.py --batch-sizes 1 --out benchmarks/results/decode_latency_h100.json \\
      --md benchmarks/results/decode_latency_h100.md
  python benchmarks/decode_latency.py --batch-sizes 8 --append --out ... --md ...   # same file, more rows
  python benchmarks/decode_latency.py --tiny --out /tmp/tiny.json                   # CPU smoke run
"""
from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp

from ddvla_jax import benchmarking as bench
from ddvla_jax import hardware, perf, profiling, quantize
from ddvla_jax.models import vla as vla_lib

LAYOUTS = ("separate", "fused")
DEFAULT_VARIANTS = ("dd_cache", "parallel", "ar", "dd_full")


def model_config(*, tiny: bool, prefix_len: int, horizon: int = 8, fused: bool = False) -> vla_lib.VLAConfig:
  """`openvla_7b`'s (or `tiny`'s) LLM in bf16, no towers, no proprio, prompt slots = prefix_len - 1 (BOS first)."""
  base = vla_lib.preset("tiny" if tiny else "openvla_7b")
  llm = base.llm.replace(param_dtype=jnp.bfloat16, dtype=jnp.bfloat16, fused_projections=fused)
  return base.replace(llm=llm, vision=(), num_views=1, proprio_dim=0, horizon=horizon,
                      max_prompt_len=prefix_len - 1)


def parse_args(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  bench.add_common_args(ap)  # --out --md --tiny --repeats --warmup --hbm-bandwidth --peak-flops --compile-cache
  ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma list of {perf.VARIANTS}")
  ap.add_argument("--batch-sizes", default=None, help="default 1,8,32 (tiny: 2)")
  ap.add_argument("--prefix-len", type=int, default=None, help="P, default 290 (tiny: 12)")
  ap.add_argument("--horizon", type=int, default=None, help="action chunk H (L = 7 H), default 8 (tiny: 2)")
  ap.add_argument("--steps", type=int, default=12)
  ap.add_argument("--layouts", default="separate", help=f"comma list of {LAYOUTS}")
  ap.add_argument("--weights", default="native",
                  help=f"comma list of serving weight formats {quantize.WEIGHT_FORMATS} (DecodeConfig.weights)")
  ap.add_argument("--logits-error", action="store_true",
                  help="also report the action-logit error of every non-native --weights format against "
                       "the native params (one VLA forward at B=1; --variants may then be empty)")
  ap.add_argument("--compile-threads", type=int, default=3, help="variants compiled concurrently")
  ap.add_argument("--profile-calls", type=int, default=0,
                  help="also trace this many calls of each variant with jax.profiler and add where the device "
                       "time goes to its row (`profile`: busy / idle ms, kernels per call, by category)")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--append", action="store_true",
                  help="keep the rows already in --out (same device and shapes) and add these")
  args = ap.parse_args(argv)
  if not args.out:
    ap.error("--out is required")
  if args.profile_calls < 0:
    ap.error(f"--profile-calls must be >= 0; got {args.profile_calls}")
  args.variants = bench.parse_list(args.variants, str, "variants")
  bad = [v for v in args.variants if v not in perf.VARIANTS]
  if bad or not (args.variants or args.logits_error):
    ap.error(f"--variants: {bad or 'none'} not in {perf.VARIANTS}")
  args.weights = bench.parse_list(args.weights, str, "weights")
  if not args.weights or any(w not in quantize.WEIGHT_FORMATS for w in args.weights):
    ap.error(f"--weights must list {quantize.WEIGHT_FORMATS}; got {args.weights}")
  args.layouts = bench.parse_list(args.layouts, str, "layouts")
  if not args.layouts or any(x not in LAYOUTS for x in args.layouts):
    ap.error(f"--layouts must list {LAYOUTS}; got {args.layouts}")
  args.batch_sizes = bench.parse_list(args.batch_sizes or ("2" if args.tiny else "1,8,32"), int, "batch-sizes")
  args.prefix_len = args.prefix_len or (12 if args.tiny else 290)
  args.horizon = args.horizon or (2 if args.tiny else 8)
  if args.prefix_len < 2 or args.steps < 1 or min(args.batch_sizes, default=0) < 1:
    ap.error("--prefix-len must be >= 2, --steps >= 1, --batch-sizes positive")
  bench.apply_common_args(args, tiny_warmup=1)
  return args


def main(argv=None) -> dict:
  args = parse_args(argv)
  info = hardware.device_info()
  bandwidth, peak = perf.card_specs(info["device_kind"], args.hbm_bandwidth, args.peak_flops)
  cfg = model_config(tiny=args.tiny, prefix_len=args.prefix_len, horizon=args.horizon)
  report = dict(
      benchmark="decode_latency", **info, timed="Policy._infer (the jitted function of Policy.infer: "
      "policy.generate + pre/post-processing), device-resident inputs, no vision towers",
      model=cfg.to_dict(), tiny=args.tiny, prefix_len=cfg.prefix_len, action_len=cfg.action_len,
      steps=args.steps, num_classes=cfg.num_bins, repeats=args.repeats, warmup=args.warmup,
      hbm_bandwidth=bandwidth, peak_flops=peak, compile_threads=args.compile_threads, layouts={},
      card_floors=[], logits_error={}, results=[])
  if args.append and os.path.exists(args.out):
    with open(args.out) as f:
      old = json.load(f)
    diff = [k for k in ("benchmark", "device_kind", "prefix_len", "action_len", "steps", "num_classes")
            if old.get(k) != report[k]]
    if diff:
      raise SystemExit(f"--append: {args.out} differs in {diff}; write a new file instead")
    for key in ("layouts", "logits_error", "card_floors", "results"):
      report[key] = old.get(key, report[key])

  for layout in args.layouts:
    lcfg = cfg.replace(llm=cfg.llm.replace(fused_projections=layout == "fused"))
    bench.log(f"{info['device_kind']}: random {layout} params ({'tiny' if args.tiny else 'Llama-2-7B'}, bf16)")
    params = bench.random_vla_params(lcfg, args.seed)
    report["layouts"][layout] = dict(param_bytes=perf.read_bytes(params), param_count=vla_lib.param_count(params))
    for weights in args.weights:  # the floors of H100 / H200 for what this run measures, by served bytes
      served = jax.eval_shape(lambda p, w=weights: quantize.serving_params(p, w), params)
      new = [dict(r, layout=layout, weights=weights, dequant=None) for r in perf.card_floor_table(
          lcfg, args.variants, args.batch_sizes, args.steps, perf.read_bytes(served))]
      keys = {_floor_key(r) for r in new}
      report["card_floors"] = [r for r in report["card_floors"] if _floor_key(r) not in keys] + new
    for b in args.batch_sizes if args.variants else ():
      for row in bench.measure_variants(lcfg, params, args.variants, b, args.steps, repeats=args.repeats,
                                        warmup=args.warmup, bandwidth=bandwidth, peak=peak, end_to_end=False,
                                        weights=args.weights, threads=args.compile_threads, seed=args.seed + 1,
                                        log=bench.log, profile_calls=args.profile_calls):
        row["layout"] = layout
        report["results"] = [r for r in report["results"] if _key(r) != _key(row)] + [row]
        bench.log(" ".join(f"{k}={v}" for k, v in row.items() if k not in ("tokens", "profile")))
        bench.write_report(report, args.out, args.md, markdown(report))
    for weights in args.weights if args.logits_error else ():
      if weights != "native":
        err = bench.logits_error(lcfg, params, weights, batch=1, seed=args.seed + 2)
        report["logits_error"][f"{layout}/{weights}"] = err
        bench.log(f"logits error {layout}/{weights}: {err}")
        bench.write_report(report, args.out, args.md, markdown(report))
    del params
  print(markdown(report))
  return report


def _key(row: dict):
  return row["variant"], row.get("layout"), row["batch"], row.get("weights", "native"), row.get("dequant")


def _floor_key(row: dict):
  return (row["card"],) + _key(row)


def markdown(report: dict) -> str:
  m = report["model"]["llm"]
  head = (f"Decode-only latency per action chunk on **{report['device_kind']}** (jax {report['jax_version']}, "
          f"{report['date']}): `Policy._infer` of a towerless VLA, Llama d={m['hidden_size']} x {m['num_layers']} "
          f"layers, {m['dtype']}, random weights; prefix {report['prefix_len']} + {report['action_len']} action "
          f"tokens, K={report['num_classes']}; median of {report['repeats']} runs. Floors (`ddvla_jax.perf`) at "
          f"{bench.sci(report['hbm_bandwidth'])} B/s and {bench.sci(report['peak_flops'])} FLOP/s; x floor = "
          "ms / roofline floor.")
  rows = []
  for r in report["results"]:
    name = perf.DESCRIPTIONS[r["variant"]].format(T=report["steps"])
    weights = r.get("weights", "native") + (f" ({r['dequant']})" if r.get("dequant") else "")
    cols = [name, r.get("layout"), weights, r["batch"], r["llm_passes"]]
    if "error" in r:
      rows.append(cols + ["error: " + r["error"][:60]] + ["-"] * 5)
      continue
    rows.append(cols + [r["ms_median"], r["ms_per_sample"], r["weight_read_floor_ms"], r["roofline_floor_ms"],
                        r["x_floor"], r["x_weight_read"]])
  text = head + "\n\n" + bench.markdown_table(
      ["variant", "layout", "weights", "B", "LLM passes", "ms / chunk", "ms / sample", "weight-read floor ms",
       "roofline floor ms", "x floor", "x weight read"], rows)
  prof = profiling.markdown(report["results"], ["variant", "layout", "weights", "B"],
                            lambda r: (r["variant"], r.get("layout"), r.get("weights", "native"), r["batch"]))
  if prof:
    text += "\n\n" + prof
  if report.get("logits_error"):
    text += "\n\nAction-logit error against the native weights (one VLA forward, B=1, random weights):\n\n"
    text += bench.markdown_table(["layout/weights", "max abs", "rel RMS", "argmax agreement"],
                                 [[k] + [f"{e[c]:.4g}" for c in ("max_abs", "rel_rms", "argmax_agreement")]
                                  for k, e in report["logits_error"].items()])
  return text


if __name__ == "__main__":
  main()
