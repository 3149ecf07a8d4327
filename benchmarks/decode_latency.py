"""Action-chunk decode latency of a Llama-2-7B-shaped backbone (random bf16 weights).

Variants (prefix P = 290 tokens, L = 56 action tokens, K = 256 action bins):
  a        discrete diffusion, T = 12, exact prefix cache: 1 prefix pass + T
           action-only passes over the read-only cache (`write_cache=False`)
  a_write  the same with the write-mode cache (each pass writes slots
           [P, P+L) of a loop-invariant buffer; XLA copies the cache per step)
  b        discrete diffusion, T = 12, full recompute over P + L tokens
           (`full_bidirectional`, the released PyTorch code's semantics)
  c        autoregressive over L tokens with the KV cache (1 + L passes)
  d        parallel decoding (T = 1): 1 prefix pass + 1 action pass

Each variant is one jitted function (decode steps inside `lax.fori_loop`, via
`ddvla_jax.decoding`); timing is the median of >= 10 calls after warm-up,
each ended by `block_until_ready`. Beside each number: the weight-read floor
(passes x non-embedding param bytes / HBM bandwidth) and a per-pass roofline
floor (max of weight read and FLOPs / peak). Results are written to --out
after every measurement, so a run cut short keeps what it measured.

  python benchmarks/decode_latency.py --out benchmarks/results/decode_latency_h100.json \\
      --md benchmarks/results/decode_latency_h100.md
  python benchmarks/decode_latency.py --tiny --out /tmp/tiny.json   # CPU smoke run, seconds

A full sweep is 15 compiles of a 32-layer model (~0.5-1 min each on a GPU);
to stay under a per-command limit run it per batch size with --append and a
shared --compile-cache, e.g. `--batch-sizes 1 --append`, then 8, then 32.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax import benchmarking as bench
from ddvla_jax import decoding, hardware
from ddvla_jax.models import llama as llama_lib
from ddvla_jax.weights.random import tree_bytes

VARIANTS = ("a", "a_write", "b", "c", "d")
LAYOUTS = ("separate", "fused")


# ----------------------------------------------------------------------------- decode loops

def _decode(logits_fn, rng, *, batch_size, length, num_classes, steps):
  return decoding.decode(logits_fn, rng, batch_size=batch_size, length=length,
                         num_classes=num_classes, config=decoding.DecodeConfig(steps=steps))


# ----------------------------------------------------------------------------- variants

def build_variant(name, cfg, *, batch, prefix_len, action_len, num_classes, steps):
  """Returns (fn(params, head, prefix_ids, rng) -> tokens [B, L], number of backbone passes)."""
  model = llama_lib.Llama(cfg)
  b, p, l, k = batch, prefix_len, action_len, num_classes
  offset = cfg.vocab_size - k - 1  # action token t (K = [MASK]) -> vocab id offset + t

  def pos(start, n):
    return jnp.broadcast_to(jnp.arange(start, start + n, dtype=jnp.int32), (b, n))

  def head_logits(hidden, head):
    return llama_lib.einsum_f32("bsd,dk->bsk", hidden, head)

  def prefix_pass(params, prefix_ids, max_len):
    cache = llama_lib.init_cache(cfg, b, max_len)
    mask = (jnp.arange(max_len)[None, :] <= jnp.arange(p)[:, None])[None]  # causal, [1, P, max_len]
    _, _, cache = model.apply(params, prefix_ids, positions=pos(0, p), attn_mask=mask, cache=cache,
                              cache_index=jnp.int32(0), return_logits=False)
    return cache

  if name in ("a", "d", "a_write"):
    t = 1 if name == "d" else steps
    write = name == "a_write"

    def fn(params, head, prefix_ids, rng):
      cache = prefix_pass(params, prefix_ids, p + l if write else p)
      mask = jnp.ones((1, l, p + l), bool)  # action queries see the prefix and every action slot

      def logits_fn(tokens):
        if write:
          hidden, _, _ = model.apply(params, tokens + offset, positions=pos(p, l), attn_mask=mask,
                                     cache=cache, cache_index=jnp.int32(p), return_logits=False)
        else:
          hidden, _, _ = model.apply(params, tokens + offset, positions=pos(p, l), attn_mask=mask,
                                     cache=cache, write_cache=False, return_logits=False)
        return head_logits(hidden, head)

      return _decode(logits_fn, rng, batch_size=b, length=l, num_classes=k, steps=t)[0]

    return fn, 1 + t

  if name == "b":
    def fn(params, head, prefix_ids, rng):
      mask = jnp.ones((1, p + l, p + l), bool)  # full_bidirectional

      def logits_fn(tokens):
        ids = jnp.concatenate([prefix_ids, tokens + offset], axis=1)
        hidden, _, _ = model.apply(params, ids, positions=pos(0, p + l), attn_mask=mask,
                                   return_logits=False)
        return head_logits(hidden[:, p:], head)

      return _decode(logits_fn, rng, batch_size=b, length=l, num_classes=k, steps=steps)[0]

    return fn, steps

  if name == "c":
    def fn(params, head, prefix_ids, rng):
      cache = prefix_pass(params, prefix_ids, p + l)

      def step_fn(cache, prev, i):
        slot = p + i
        mask = (jnp.arange(p + l) <= slot)[None, None, :]  # [1, 1, P + L], causal
        hidden, _, cache = model.apply(
            params, (prev + offset)[:, None], positions=jnp.full((b, 1), slot, jnp.int32),
            attn_mask=mask, cache=cache, cache_index=slot, return_logits=False)
        return head_logits(hidden, head)[:, 0], cache

      return decoding.decode_autoregressive(step_fn, rng, cache, batch_size=b, length=l, num_classes=k)[0]

    return fn, 1 + l

  raise ValueError(f"variant={name!r} is not one of {VARIANTS}")


def pass_tokens(name, *, batch, prefix_len, action_len, steps):
  """[(query tokens per row, key length)] of every backbone pass of a variant."""
  p, l = prefix_len, action_len
  if name in ("a", "a_write", "d"):
    return [(p, p)] + [(l, p + l)] * (1 if name == "d" else steps)
  if name == "b":
    return [(p + l, p + l)] * steps
  return [(p, p)] + [(1, p + i + 1) for i in range(l)]


# ----------------------------------------------------------------------------- main

def init_params(cfg, num_classes, seed=0):
  """Random params in cfg.param_dtype, created on the default device inside jit (no host copy)."""
  model = llama_lib.Llama(cfg)
  ids = jnp.zeros((1, 1), jnp.int32)

  def init(key):
    k1, k2 = jax.random.split(key)
    params = nn.meta.unbox(model.init(k1, ids, positions=ids, attn_mask=jnp.ones((1, 1, 1), bool)))
    head = 0.02 * jax.random.normal(k2, (cfg.hidden_size, num_classes), cfg.param_dtype)
    return params, head

  # rbg keys: XLA's RngBitGenerator compiles much faster than threefry for ~300 params.
  return jax.jit(init)(jax.random.key(seed, impl="rbg"))


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  bench.add_common_args(ap)  # --out --md --tiny --repeats --warmup --hbm-bandwidth --peak-flops --compile-cache
  ap.add_argument("--variants", default=",".join(VARIANTS))
  ap.add_argument("--batch-sizes", default=None, help="default 1,8,32 (tiny: 2)")
  ap.add_argument("--prefix-len", type=int, default=None, help="default 290 (tiny: 12)")
  ap.add_argument("--action-len", type=int, default=None, help="default 56 (tiny: 14)")
  ap.add_argument("--steps", type=int, default=12)
  ap.add_argument("--num-classes", type=int, default=256)
  ap.add_argument("--layouts", default="separate",
                  help="comma list of param layouts: separate (HF-like q/k/v, gate/up) and/or "
                       "fused (one QKV and one gate/up matmul per layer)")
  ap.add_argument("--append", action="store_true",
                  help="keep the results already in --out (same device kind and shapes) and add "
                       "these; lets a long sweep run as several shorter commands")
  args = ap.parse_args(argv)
  if not args.out:
    ap.error("--out is required")
  bench.apply_common_args(args, tiny_warmup=2)
  if args.tiny:
    cfg = llama_lib.LlamaConfig.tiny(param_dtype=jnp.bfloat16, dtype=jnp.bfloat16, vocab_size=512)
  else:
    cfg = llama_lib.LlamaConfig.llama2_7b(param_dtype=jnp.bfloat16, dtype=jnp.bfloat16)
  batches = [int(x) for x in (args.batch_sizes or ("2" if args.tiny else "1,8,32")).split(",")]
  p = args.prefix_len or (12 if args.tiny else 290)
  l = args.action_len or (14 if args.tiny else 56)
  repeats = args.repeats
  variants = [v.strip() for v in args.variants.split(",") if v.strip()]
  for v in variants:
    if v not in VARIANTS:
      raise SystemExit(f"--variants: {v!r} is not one of {VARIANTS}")
  layouts = [x.strip() for x in args.layouts.split(",") if x.strip()]
  for x in layouts:
    if x not in LAYOUTS:
      raise SystemExit(f"--layouts: {x!r} is not one of {LAYOUTS}")

  info = hardware.device_info()
  bw, peak = hardware.device_specs(info["device_kind"], args.hbm_bandwidth, args.peak_flops)

  report = dict(
      benchmark="decode_latency", **info, decoder="ddvla_jax.decoding", model=cfg.to_dict(),
      tiny=args.tiny, prefix_len=p, action_len=l, steps=args.steps,
      num_classes=args.num_classes, repeats=repeats, warmup=args.warmup, hbm_bandwidth=bw,
      peak_flops=peak, layouts={}, results=[])

  if args.append and os.path.exists(args.out):
    with open(args.out) as f:
      old = json.load(f)
    same = ("device_kind", "prefix_len", "action_len", "steps", "num_classes", "model")
    diff = [k for k in same if old.get(k) != report[k]]
    if diff:
      raise SystemExit(f"--append: {args.out} differs in {diff}; write a new file instead")
    report["layouts"].update(old.get("layouts", {}))
    report["results"] = old.get("results", [])

  rng = jax.random.key(1)
  for layout in layouts:
    lcfg = cfg.replace(fused_projections=layout == "fused")
    t0 = time.perf_counter()
    params, head = init_params(lcfg, args.num_classes)
    jax.block_until_ready((params, head))
    init_s = time.perf_counter() - t0
    param_bytes = tree_bytes(params)
    # Bytes a pass reads: every weight except the embedding table (only rows are gathered)
    # and the LM head (unused: the K-way action head replaces it), plus the action head.
    read_bytes = (param_bytes - tree_bytes(params["params"]["embed_tokens"])
                  - tree_bytes(params["params"].get("lm_head", {})) + tree_bytes(head))
    n_matmul_params = read_bytes // jnp.dtype(cfg.param_dtype).itemsize
    attn_width = cfg.num_heads * cfg.head_dim
    report["layouts"][layout] = dict(param_bytes=int(param_bytes),
                                     bytes_read_per_pass=int(read_bytes), init_s=round(init_s, 3))

    for b in batches:
      prefix_ids = jax.random.randint(jax.random.key(b), (b, p), 0,
                                      cfg.vocab_size - args.num_classes - 1)
      for v in variants:
        fn, passes = build_variant(v, lcfg, batch=b, prefix_len=p, action_len=l,
                                   num_classes=args.num_classes, steps=args.steps)
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(params, head, prefix_ids, rng).compile()
        compile_s = time.perf_counter() - t0
        times, out = bench.time_calls(compiled, params, head, prefix_ids, rng, repeats=repeats,
                                      warmup=args.warmup)
        tokens = np.asarray(out)
        assert tokens.shape == (b, l) and (tokens >= 0).all() and \
            (tokens < args.num_classes).all(), v

        shapes = pass_tokens(v, batch=b, prefix_len=p, action_len=l, steps=args.steps)
        assert len(shapes) == passes
        flops = [2 * b * sq * n_matmul_params + 4 * b * cfg.num_layers * attn_width * sq * skv
                 for sq, skv in shapes]
        floor_w = passes * read_bytes / bw * 1e3 if bw else None
        floor_r = sum(max(read_bytes / bw, f / peak) for f in flops) * 1e3 if bw and peak else None
        st = bench.summarize_ms(times)
        row = dict(variant=v, layout=layout, batch=b, passes=passes, ms_median=st["ms_median"],
                   ms_per_sample=round(float(np.median(times)) / b, 3), ms_min=st["ms_min"],
                   ms_max=st["ms_max"], runs=st["runs"], compile_s=round(compile_s, 2),
                   weight_read_floor_ms=None if floor_w is None else round(floor_w, 3),
                   roofline_floor_ms=None if floor_r is None else round(floor_r, 3),
                   tflops=round(float(sum(flops)) / 1e12, 3))
        report["results"] = [r for r in report["results"] if
                             (r["variant"], r["layout"], r["batch"]) != (v, layout, b)] + [row]
        print(json.dumps(row), flush=True)
        bench.write_report(report, args.out, args.md, markdown_table(report))
        del compiled
    del params, head
  bench.write_report(report, args.out, args.md, markdown_table(report))
  print(markdown_table(report))
  return report


def markdown_table(report) -> str:
  names = {"a": "(a) diffusion T={T}, exact prefix cache (read-only)",
           "a_write": "(a') diffusion T={T}, prefix cache written each step",
           "b": "(b) diffusion T={T}, full recompute",
           "c": "(c) autoregressive, KV cache", "d": "(d) parallel, T=1"}
  lines = [f"Decode latency per action chunk on **{report['device_kind']}** (jax "
           f"{report['jax_version']}), Llama shape d={report['model']['hidden_size']} x "
           f"{report['model']['num_layers']} layers, {report['model']['dtype']}, prefix "
           f"{report['prefix_len']} + {report['action_len']} action tokens; median of "
           f"{report['repeats']} runs. Floors: weight read at {report['hbm_bandwidth']} B/s, "
           f"roofline with {report['peak_flops']} FLOP/s.", "",
           "| variant | layout | B | passes | ms / chunk | ms / sample | weight-read floor ms | "
           "roofline floor ms |", "|---|---|---|---|---|---|---|---|"]
  for r in report["results"]:
    lines.append(f"| {names[r['variant']].format(T=report['steps'])} | {r['layout']} | "
                 f"{r['batch']} | {r['passes']} | "
                 f"{r['ms_median']:.1f} | {r['ms_per_sample']:.2f} | {_f(r['weight_read_floor_ms'])} | "
                 f"{_f(r['roofline_floor_ms'])} |")
  return "\n".join(lines)


def _f(x):
  return "-" if x is None else f"{x:.1f}"


if __name__ == "__main__":
  main()
