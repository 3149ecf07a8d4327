"""Full-policy latency per action chunk at OpenVLA-7B shapes (random bf16 weights).

What is timed: one jitted function per variant, uint8 images + proprio + prompt
ids -> action tokens [B, L], through `ddvla_jax.policy.generate` (the function
`Policy.infer` and the MJX rollouts call), so the towers, projector, prefix
pass and every decoding step are in the number. Shapes (default): SigLIP
so400m/14 + DINOv2 ViT-L/14-reg at 224 (256 patches each, fused), V in {1, 2}
views, a proprio token, 20 prompt tokens, H = 8 x 7 dims -> L = 56 action
tokens; prefix P = 1 + 256 V + 1 + 20 (278 or 534 tokens); Llama-2-7B; B in {1, 8}.

Variants:
  dd_cache   discrete diffusion, T = 12, exact prefix cache (1 prefix pass + T action passes)
  dd_full    discrete diffusion, T = 12, attention='full_bidirectional': every step recomputes
             the whole sequence (the released PyTorch code's semantics; no exact cache)
  parallel   one-shot parallel decoding (T = 1) with the prefix cache
  ar         left-to-right AR over L tokens with the KV cache (1 + L passes)

Weights are random (N(0, 0.02), norm gains 1, biases 0), drawn directly on
the device in bf16 by one jitted function (`random_weights.random_params`;
param_dtype = dtype = bfloat16, a 7B tree is ~15 GB of HBM, never fp32 on the
host). The param tree does not depend on the number of views, so one tree
serves V = 1 and 2. Timing: compile (several variants concurrently,
--compile-threads), `--warmup` untimed calls, then the median and p90 of
`--repeats` calls each ended by `block_until_ready`. Beside every number:

  weight_read_floor_ms   bytes every pass must read / HBM bandwidth: towers + projector once, plus
                         the LLM blocks + action head once per LLM pass (embedding table and the
                         unused LM head excluded); a lower bound for small B
  roofline_floor_ms      sum over passes of max(bytes / bandwidth, model FLOPs / peak)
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

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax import benchmarking as bench
from ddvla_jax import decoding, flops, hardware, policy
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.weights import random as random_weights

VARIANTS = ("dd_cache", "dd_full", "parallel", "ar")
DESCRIPTIONS = {
    "dd_cache": "discrete diffusion T={T}, prefix KV cache",
    "dd_full": "discrete diffusion T={T}, full recompute (full_bidirectional)",
    "parallel": "parallel decoding T=1, prefix KV cache",
    "ar": "autoregressive, KV cache",
}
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


def init_params(cfg: vla_lib.VLAConfig, seed: int = 0, host: bool | None = None):
  """Random params of `cfg` in its param dtype (bf16), on the default device (`random_weights.random_params`)."""
  abstract = jax.eval_shape(lambda r: nn.unbox(vla_lib.init_params(cfg, r)), jax.random.key(seed))
  return random_weights.random_params(abstract, seed, host=host)


def param_bytes_by_part(params) -> dict:
  """Bytes of the param tree split into what a pass reads (see the module docstring)."""
  llm = dict(params["llm"])
  table = random_weights.tree_bytes(llm.pop("embed_tokens", {}))
  lm_head = random_weights.tree_bytes(llm.pop("lm_head", {}))
  vision = sum(random_weights.tree_bytes(v) for k, v in params.items()
               if k.startswith("tower_") or k in ("projector", "proprio_in", "proprio_out", "film_proj"))
  per_pass = random_weights.tree_bytes(llm) + random_weights.tree_bytes(params.get("action_head", {}))
  return dict(total=random_weights.tree_bytes(params), vision_once=int(vision), llm_per_pass=int(per_pass),
              embedding_table=int(table), unused_lm_head=int(lm_head))


def llm_passes(variant: str, cfg: vla_lib.VLAConfig, steps: int):
  """[(query tokens per row, key length, action-head tokens per row)] of every LLM pass."""
  p, l = cfg.prefix_len, cfg.action_len
  if variant == "dd_full":
    return [(p + l, p + l, l)] * steps
  # Key lengths as the kernels compute them: the prefix pass attends over the whole (P + L)
  # cache buffer; a read-only diffusion pass (VLA.actions(write_cache=False)) over that buffer
  # plus its own L tokens; an AR pass over the buffer.
  prefix = [(p, p + l, 0)]
  if variant == "dd_cache":
    return prefix + [(l, p + 2 * l, l)] * steps
  if variant == "parallel":
    return prefix + [(l, p + 2 * l, l)]
  if variant == "ar":
    return prefix + [(1, p + l, 1)] * l
  raise ValueError(f"variant={variant!r} is not one of {VARIANTS}")


def floors(variant: str, cfg: vla_lib.VLAConfig, batch: int, steps: int, part_bytes: dict,
           bandwidth: float | None, peak: float | None) -> dict:
  """Weight-read and roofline floors (ms) and model FLOPs of one chunk (towers counted once)."""
  passes = llm_passes(variant, cfg, steps)
  vis_flops = flops.vla_vision_flops(cfg, batch)
  pass_flops = [flops.llama_forward_flops(cfg.llm, batch, q, kv) + flops.vla_head_flops(cfg, batch * h)
                for q, kv, h in passes]
  total_flops = vis_flops + sum(pass_flops)
  out = dict(llm_passes=len(passes), model_gflops=round(total_flops / 1e9, 3),
             weight_read_floor_ms=None, roofline_floor_ms=None)
  if bandwidth:
    read = part_bytes["vision_once"] + len(passes) * part_bytes["llm_per_pass"]
    out["weight_read_floor_ms"] = round(read / bandwidth * 1e3, 3)
    if peak:
      t = max(part_bytes["vision_once"] / bandwidth, vis_flops / peak)
      t += sum(max(part_bytes["llm_per_pass"] / bandwidth, f / peak) for f in pass_flops)
      out["roofline_floor_ms"] = round(t * 1e3, 3)
  return out


def make_policy_fn(cfg: vla_lib.VLAConfig, variant: str, steps: int):
  """Jitted `(params, images, proprio, prompt_ids, prompt_valid, rng) -> tokens [B, L]` for a variant."""
  model = vla_lib.VLA(cfg)
  decoder = "ar" if variant == "ar" else "diffusion"
  attention = "full_bidirectional" if variant == "dd_full" else None
  dcfg = decoding.DecodeConfig(steps=1 if variant == "parallel" else steps)

  def fn(params, images, proprio, prompt_ids, prompt_valid, rng):
    b, v = images.shape[:2]
    inputs = dict(images=images, view_valid=jnp.ones((b, v), bool), proprio=proprio, prompt_ids=prompt_ids,
                  prompt_valid=prompt_valid)
    tokens, _ = policy.generate(model, params, inputs, rng, decode_config=dcfg, decoder=decoder,
                                attention=attention)
    return tokens

  return jax.jit(fn)


def random_inputs(cfg: vla_lib.VLAConfig, batch: int, seed: int = 1):
  """Device-resident uint8 images, proprio, prompt ids/valid of the config's shapes."""
  k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
  s = cfg.image_size
  images = jax.random.randint(k1, (batch, cfg.num_views, s, s, 3), 0, 256, jnp.int32).astype(jnp.uint8)
  proprio = jax.random.uniform(k2, (batch, cfg.proprio_dim), jnp.float32, -1.0, 1.0)
  prompt_ids = jax.random.randint(k3, (batch, cfg.max_prompt_len), 2, cfg.llm.vocab_size, jnp.int32)
  prompt_valid = jnp.ones((batch, cfg.max_prompt_len), bool)
  return images, proprio, prompt_ids, prompt_valid


def markdown(report: dict) -> str:
  s = report["shapes"]
  head = (f"Full-policy latency per action chunk on **{report['device_kind']}** x{report['num_devices']} "
          f"(jax {report['jax_version']}, {report['date']}). {report['model_name']} shapes, random bf16 weights "
          f"({report['param_bytes']['total'] / 1e9:.3g} GB); {s['image_size']}px, proprio, {s['prompt_len']} prompt "
          f"tokens, L={s['action_len']} action tokens, K={s['num_bins']}; median / p90 of {report['repeats']} runs. "
          f"Floors at {bench.sci(report['hbm_bandwidth'])} B/s and {bench.sci(report['peak_flops'])} FLOP/s. "
          "Paper: 1x H800, 2 views.")
  rows = []
  for r in report["results"]:
    if "error" in r:
      rows.append([r["variant"], r["views"], r["batch"], "-", "error: " + r["error"][:60], "-", "-", "-", "-", "-"])
      continue
    rows.append([DESCRIPTIONS[r["variant"]].format(T=report["steps"]), r["views"], r["batch"], r["llm_passes"],
                 r["ms_median"], r["ms_p90"], r["ms_per_sample"], r["weight_read_floor_ms"],
                 r["roofline_floor_ms"], r["paper_ms"]])
  table = bench.markdown_table(
      ["variant", "views", "B", "LLM passes", "ms median", "ms p90", "ms / sample", "weight-read floor ms",
       "roofline floor ms", "paper ms (H800)"], rows)
  return head + "\n\n" + table


def parse_args(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  bench.add_common_args(ap)
  ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {VARIANTS}")
  ap.add_argument("--views", default=None, help="comma list of view counts, run in this order (default 2,1; tiny 2)")
  ap.add_argument("--batches", default=None, help="comma list of batch sizes (default 1,8; tiny 2)")
  ap.add_argument("--steps", type=int, default=12, help="T of the discrete diffusion variants")
  ap.add_argument("--prompt-len", type=int, default=20, help="prompt tokens (all valid)")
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
  bandwidth, peak = hardware.device_specs(info["device_kind"], args.hbm_bandwidth, args.peak_flops)
  cfgs = {v: model_config(tiny=args.tiny, num_views=v, prompt_len=args.prompt_len, scan_layers=args.scan_layers,
                          vit_attention=args.vit_attention) for v in args.views}
  cfg0 = cfgs[args.views[0]]
  bench.log(f"{info['device_kind']} x{info['num_devices']}: init {'tiny' if args.tiny else 'openvla_7b'} params "
             "(bf16, on device)")
  params = init_params(cfg0, args.seed)
  part_bytes = param_bytes_by_part(params)
  bench.log(f"params: {vla_lib.param_count(params) / 1e9:.3f} B, {part_bytes['total'] / 1e9:.2f} GB")

  report = dict(
      benchmark="policy_latency", **info, hbm_bandwidth=bandwidth, peak_flops=peak, tiny=args.tiny,
      model_name="tiny" if args.tiny else "openvla_7b", param_count=vla_lib.param_count(params),
      param_bytes=part_bytes, steps=args.steps, repeats=args.repeats, warmup=args.warmup,
      compile_threads=args.compile_threads, compiler_options=bench.smoke_compiler_options(args.tiny),
      scan_layers=args.scan_layers, vit_attention=args.vit_attention,
      shapes=dict(image_size=cfg0.image_size, num_patches_per_view=cfg0.num_patches, prompt_len=args.prompt_len,
                  proprio_dim=cfg0.proprio_dim, horizon=cfg0.horizon, action_dim=cfg0.action_dim,
                  action_len=cfg0.action_len, num_bins=cfg0.num_bins,
                  prefix_len={str(v): c.prefix_len for v, c in cfgs.items()}),
      model={str(v): c.to_dict() for v, c in cfgs.items()}, paper=PAPER, results=[])

  rng = jax.random.key(args.seed + 1)
  for views in args.views:
    cfg = cfgs[views]
    inputs = {b: random_inputs(cfg, b) for b in args.batches}
    jobs = {}
    for b in args.batches:
      for variant in args.variants:
        jobs[(variant, b)] = (make_policy_fn(cfg, variant, args.steps), (params,) + inputs[b] + (rng,))
    bench.log(f"views={views}: compiling {len(jobs)} variants ({args.compile_threads} threads)")
    compiled = bench.compile_all(jobs, threads=args.compile_threads, log=bench.log,
                                  compiler_options=bench.smoke_compiler_options(args.tiny))
    for (variant, b), (exe, compile_s, err) in compiled.items():
      row = dict(variant=variant, views=views, batch=b, prefix_len=cfg.prefix_len, compile_s=round(compile_s, 2))
      row.update(floors(variant, cfg, b, args.steps, part_bytes, bandwidth, peak))
      row["paper_ms"] = PAPER_MS[variant]
      if err is None:
        try:
          times, tokens = bench.time_calls(exe, params, *inputs[b], rng, repeats=args.repeats, warmup=args.warmup)
          tokens = np.asarray(tokens)
          if tokens.shape != (b, cfg.action_len) or tokens.min() < 0 or tokens.max() >= cfg.num_bins:
            raise AssertionError(f"tokens of shape {tokens.shape} range [{tokens.min()}, {tokens.max()}]; "
                                 f"expected ({b}, {cfg.action_len}) in [0, {cfg.num_bins})")
          stats = bench.summarize_ms(times)
          row.update(stats, ms_per_sample=round(stats["ms_median"] / b, 3), hz=round(1e3 / stats["ms_median"], 2))
        except Exception as e:  # noqa: BLE001  (e.g. OOM at a large batch: keep the other rows)
          err = e
      if err is not None:
        row["error"] = bench.error_text(err)
      report["results"].append(row)
      compiled[(variant, b)] = None  # free the executable
      bench.log(" ".join(f"{k}={v}" for k, v in row.items()))
      bench.write_report(report, args.out, args.md, markdown(report))
  print(markdown(report))
  return report


if __name__ == "__main__":
  main()
