"""Benchmark toolkit: shared CLI flags, latency/throughput timing, compiling, errors, reports.

The scripts in benchmarks/ are thin: they build a workload from the public
model/policy APIs and use these helpers, `ddvla_jax.perf` (floors), `ddvla_jax.flops` (model FLOPs),
`ddvla_jax.hardware` (device table and facts) and `ddvla_jax.weights.random`
(random params). Every script writes one JSON report (plus an optional
markdown table) through `write_report`, crash-safe after every row.

  add_common_args(parser)        --out --md --tiny --repeats --warmup --hbm-bandwidth --peak-flops
                                 --compile-cache (resolve with apply_common_args)
  time_calls(fn, *args)          per-call wall times (each call ended by block_until_ready)
  time_windows(step, carry, ...) throughput of a carried step (one sync per window, not per step)
  summarize_ms(times)            median / p90 / min / max / mean of a list of ms
  run_all(jobs, threads)         run several zero-arg callables concurrently (compiles overlap)
  compile_all(jobs, threads)     lower+compile several jitted functions concurrently
  random_vla_params(cfg)         random params of the library's own init shapes (weights.random)
  latency_policy(cfg, params, v) the shipped `Policy` of a decode variant (perf.VARIANTS), random text
  measure_variants(...)          latency rows of every variant of one batch: `Policy.infer` end to end
                                 and/or its jitted device function, each with its floors (perf.py)
  logits_error(cfg, params, w)   action-logit error of a serving weight format (int8 / fp8 / bf16)
  smoke_compiler_options(tiny)   cheaper XLA compile for --tiny CPU runs
  load_by_phase(path, phases)    a run's sampled 1-min load average per phase (was the machine shared?)
  markdown_table(headers, rows)  a GitHub markdown table
  write_report(report, out, md)  JSON (and markdown) writer, safe to call after every row
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import statistics
import sys
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import jax
import numpy as np

from ddvla_jax import compile_cache
from ddvla_jax.fileio import atomic_write

def add_common_args(parser: argparse.ArgumentParser) -> None:
  """The flags every benchmark script shares (resolve --repeats/--warmup with `apply_common_args`)."""
  parser.add_argument("--out", default=None, help="JSON results path")
  parser.add_argument("--md", default=None, help="also write a markdown table here")
  parser.add_argument("--tiny", action="store_true", help="tiny shapes: CPU smoke run in seconds")
  parser.add_argument("--repeats", type=int, default=None, help="timed runs (default 10; tiny 3)")
  parser.add_argument("--warmup", type=int, default=None, help="untimed runs after compile (default 2; tiny 1)")
  parser.add_argument("--hbm-bandwidth", type=float, default=None,
                      help="HBM bytes/s for floors (default by device kind: H100 SXM 3.35e12, H200 4.8e12)")
  parser.add_argument("--peak-flops", type=float, default=None,
                      help="peak dense bf16 FLOP/s per device (default by device kind: H100/H200 989e12)")
  parser.add_argument("--compile-cache", default=None, help="jax persistent compilation cache directory")


def apply_common_args(args: argparse.Namespace, *, repeats: int = 10, warmup: int = 2, tiny_repeats: int = 3,
                      tiny_warmup: int = 1) -> None:
  """Fills --repeats/--warmup defaults (smaller with --tiny) and enables the compilation cache."""
  if args.repeats is None:
    args.repeats = tiny_repeats if args.tiny else repeats
  if args.warmup is None:
    args.warmup = tiny_warmup if args.tiny else warmup
  if args.repeats < 1 or args.warmup < 0:
    raise ValueError(f"--repeats must be >= 1 and --warmup >= 0; got {args.repeats}, {args.warmup}")
  if getattr(args, "compile_cache", None):
    compile_cache.use(args.compile_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def parse_list(text: Optional[str], cast: Callable[[str], Any] = str, name: str = "list") -> List[Any]:
  """'1,8' -> [1, 8]; raises ValueError naming the flag on a bad entry."""
  if text is None:
    return []
  out = []
  for item in text.split(","):
    item = item.strip()
    if not item:
      continue
    try:
      out.append(cast(item))
    except ValueError as e:
      raise ValueError(f"--{name}: bad entry {item!r} ({e})") from e
  return out


# ----------------------------------------------------------------------------- timing

def percentile(values: Sequence[float], q: float) -> float:
  """Linear-interpolated percentile, q in [0, 100]."""
  return float(np.percentile(np.asarray(values, np.float64), q))


def summarize_ms(times_ms: Sequence[float]) -> Dict[str, float]:
  """Median / p90 / min / max / mean (ms, 3 decimals) and the number of runs."""
  if not times_ms:
    raise ValueError("summarize_ms: no times")
  r = lambda x: round(float(x), 3)
  return dict(ms_median=r(statistics.median(times_ms)), ms_p90=r(percentile(times_ms, 90)),
              ms_min=r(min(times_ms)), ms_max=r(max(times_ms)), ms_mean=r(statistics.fmean(times_ms)),
              runs=len(times_ms))


def time_calls(fn: Callable[..., Any], *args, repeats: int = 10, warmup: int = 2) -> Tuple[List[float], Any]:
  """Latency of `fn(*args)`: `warmup` untimed calls, then `repeats` timed ones.

  Each timed call is ended by `jax.block_until_ready`, so a time covers the
  dispatch and the whole device computation of that one call. Returns (wall
  times in ms, the last output).
  """
  if repeats < 1:
    raise ValueError(f"repeats must be >= 1; got {repeats}")
  out = None
  for _ in range(max(warmup, 0)):
    out = jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    times.append((time.perf_counter() - t0) * 1e3)
  return times, out


def time_windows(step: Callable[[Any], Any], carry: Any, *, steps: int, windows: int = 1,
                 warmup: int = 1) -> Tuple[List[float], Any]:
  """Per-step ms of a carried step `carry -> carry`, one sync per window.

  The `warmup` steps run (and are synced) first; then `steps` steps are split
  into `windows` back-to-back windows and each window is synced once at its
  end, so the host never waits on the device inside a window and dispatch
  overlaps compute as in a real loop. Returns (ms per step of each window,
  the final carry).
  """
  if steps < 1 or windows < 1:
    raise ValueError(f"steps and windows must be >= 1; got steps={steps}, windows={windows}")
  windows = min(windows, steps)
  for _ in range(max(warmup, 0)):
    carry = step(carry)
  carry = jax.block_until_ready(carry)
  sizes = [steps // windows + (1 if i < steps % windows else 0) for i in range(windows)]
  per_step = []
  for n in sizes:
    t0 = time.perf_counter()
    for _ in range(n):
      carry = step(carry)
    carry = jax.block_until_ready(carry)
    per_step.append((time.perf_counter() - t0) * 1e3 / n)
  return per_step, carry


# ----------------------------------------------------------------------------- compiling

def compiled_memory(compiled: Any) -> Optional[Dict[str, int]]:
  """Argument / output / temp bytes of a compiled executable, or None."""
  try:
    m = compiled.memory_analysis()
  except Exception:  # noqa: BLE001
    return None
  if m is None:
    return None
  keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes")
  return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


def smoke_compiler_options(tiny: bool) -> Optional[Dict[str, Any]]:
  """XLA options for `--tiny` runs on CPU: backend optimization off (halves compile time; the
  numbers of a smoke run are not benchmarks). None (XLA defaults) everywhere else."""
  if tiny and jax.devices()[0].platform == "cpu":
    return {"xla_backend_optimization_level": 0}
  return None


def run_all(jobs: Dict[Any, Callable[[], Any]], threads: int = 1, log: Callable[[str], None] = print,
            what: str = "ran") -> Dict[Any, Tuple[Any, float, Optional[BaseException]]]:
  """Runs `{name: zero-arg callable}`, `threads` at a time; {name: (result or None, seconds, exception or None)}.

  XLA compiles outside the GIL, so threads overlap the compiles of several
  large programs (tracing stays serial). A failure does not stop the others.
  """
  def one(name):
    t0 = time.perf_counter()
    try:
      result, err = jobs[name](), None
    except Exception as e:  # noqa: BLE001  (reported per job)
      result, err = None, e
    dt = time.perf_counter() - t0
    log(f"{what} {name} in {dt:.1f}s" + (f" FAILED: {type(err).__name__}: {str(err)[:300]}" if err else ""))
    return name, (result, dt, err)

  if threads <= 1 or len(jobs) <= 1:
    return dict(one(n) for n in jobs)
  with concurrent.futures.ThreadPoolExecutor(max_workers=threads) as pool:
    return dict(pool.map(one, list(jobs)))


def compile_all(jobs: Dict[Any, Tuple[Callable[..., Any], Sequence[Any]]], threads: int = 1,
                log: Callable[[str], None] = print, compiler_options: Optional[Dict[str, Any]] = None
                ) -> Dict[Any, Tuple[Any, float, Optional[BaseException]]]:
  """Lowers and compiles `{name: (jitted_fn, example_args)}`, `threads` at a time (`run_all`).

  Returns {name: (compiled or None, seconds, exception or None)} in the order of `jobs`.
  """
  calls = {name: (lambda fn=fn, args=args: fn.lower(*args).compile(compiler_options))
           for name, (fn, args) in jobs.items()}
  return run_all(calls, threads, log, what="compiled")


def is_oom(err: BaseException) -> bool:
  text = f"{type(err).__name__}: {err}"
  return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def error_text(err: BaseException, limit: int = 500) -> str:
  return f"{type(err).__name__}: {str(err)[:limit]}"


def profile_fields(fn, args, calls: int) -> dict:
  """{"profile": `profiling.profile(fn, args, calls)`} for a benchmark row, or {"profile_error": ...} when
  tracing fails (no profiler on this install): the row's timing stands either way."""
  from ddvla_jax import profiling
  try:
    return {"profile": profiling.profile(fn, args, calls)}
  except Exception as e:  # noqa: BLE001
    return {"profile_error": error_text(e)}


# ----------------------------------------------------------------------------- output

def load_by_phase(path: str, phases: Dict[str, Tuple[float, float]]) -> Dict[str, Dict[str, float]]:
  """{phase: {"median", "max", "samples"}} of the 1-min load averages sampled into `path` (lines
  "EPOCH_S LOAD", as benchmarks/mjx_train_eval.sh writes them) between each phase's (start, end) epoch
  seconds; phases without a sample are left out, and a missing file gives {}. Beside os.cpu_count() it
  says whether other work shared the cores, which a wall time needs."""
  if not os.path.exists(path):
    return {}
  rows = []
  with open(path) as f:
    for line in f:
      parts = line.split()
      if len(parts) == 2:
        try:
          rows.append((float(parts[0]), float(parts[1])))
        except ValueError:
          continue  # a line cut by the run's end
  out = {}
  for name, (lo, hi) in phases.items():
    v = [x for t, x in rows if lo <= t <= hi]
    if v:
      out[name] = {"median": statistics.median(v), "max": max(v), "samples": len(v)}
  return out


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
  """GitHub markdown table; floats get 2 decimals (1 if >= 100), None is '-'."""
  def fmt(x):
    if x is None:
      return "-"
    if isinstance(x, float):
      return f"{x:.1f}" if abs(x) >= 100 else f"{x:.2f}"
    return str(x)
  lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
  lines += ["| " + " | ".join(fmt(x) for x in row) + " |" for row in rows]
  return "\n".join(lines)


def sci(x: Optional[float]) -> str:
  """3.35e12 -> '3.35e+12'; None -> '-' (for table headers)."""
  return "-" if x is None else f"{x:.3g}"


def write_report(report: Dict[str, Any], out: Optional[str], md: Optional[str] = None,
                 md_text: Optional[str] = None) -> None:
  """Writes the JSON report to `out` and `md_text` to `md` (each if given); creates parent dirs.

  Each file is written to a temp file and renamed, so a run killed mid-write
  keeps the previous complete file; safe to call after every result row.
  """
  if out:
    atomic_write(out, json.dumps(report, indent=1, default=_json_default) + "\n")
  if md and md_text is not None:
    atomic_write(md, md_text.rstrip("\n") + "\n")


def _json_default(x):
  if isinstance(x, (np.integer,)):
    return int(x)
  if isinstance(x, (np.floating,)):
    return float(x)
  if isinstance(x, np.ndarray):
    return x.tolist()
  return str(x)


def log(msg: str) -> None:
  """Progress line on stderr with elapsed seconds since import (device runs have a time limit)."""
  print(f"[{time.perf_counter() - _T0:7.1f}s] {msg}", file=sys.stderr, flush=True)


_T0 = time.perf_counter()


# ----------------------------------------------------------------------------- policy latency
#
# The latency benchmarks time the shipped path only: a `Policy` built from a `VLAConfig` and
# random params of `vla.init_params`'s shapes, timed through `Policy.infer` (end to end: host
# validation, tokenization, transfers, the jitted function, numpy out) and through the jitted
# function `Policy.infer` calls (`Policy._infer`: preprocessing + `policy.generate` +
# detokenization) on device-resident inputs. There is no benchmark-only model code to drift.

def random_vla_params(cfg, seed: int = 0, host: Optional[bool] = None):
  """Random plain params of `vla.init_params(cfg)`'s tree (shapes from `jax.eval_shape`, values from
  `weights.random.random_params`: seconds at 7B, drawn on the device in the config's param dtype)."""
  import flax.linen as nn
  from ddvla_jax.models import vla as vla_lib
  from ddvla_jax.weights import random as random_weights
  abstract = jax.eval_shape(lambda r: nn.unbox(vla_lib.init_params(cfg, r)), jax.random.key(seed))
  return random_weights.random_params(abstract, seed, host=host)


FILLER_TEMPLATE = "{instruction}"  # the latency policies' prompt template: the instruction alone


def filler_prompt(max_prompt_len: int):
  """(builtin word tokenizer, instruction) whose prompt (`FILLER_TEMPLATE`) is exactly
  `max_prompt_len` words: every prompt slot valid, as in the shapes being timed."""
  from ddvla_jax import text
  instruction = " ".join(f"w{i}" for i in range(max_prompt_len))
  return text.BuiltinTextTokenizer.build([instruction]), instruction


def latency_policy(cfg, params, variant: str, steps: int, **decode_changes):
  """The `Policy` that serves `variant` (perf.VARIANTS) with T = `steps`; `decode_changes` are further
  `DecodeConfig` fields. Action stats are +-1 (the timing does not depend on them)."""
  from ddvla_jax import decoding, perf
  from ddvla_jax.policy import Policy
  from ddvla_jax.tokenizer import ActionTokenizer
  d = perf.variant_decoding(variant, steps)
  tok, _ = filler_prompt(cfg.max_prompt_len)
  return Policy(params=params, config=cfg, text_tokenizer=tok,
                action_tokenizer=ActionTokenizer.from_stats(-np.ones(cfg.action_dim), np.ones(cfg.action_dim),
                                                            num_bins=cfg.num_bins),
                decode_config=decoding.DecodeConfig(steps=d["steps"], **decode_changes), decoder=d["decoder"],
                attention=d["attention"], prompt_template=FILLER_TEMPLATE, on_bad_prompt="error")


def random_observation(cfg, batch: int, seed: int = 1) -> Dict[str, Any]:
  """`Policy.infer` observation of `batch` rows (numpy): uint8 images at the model's size
  (1x1 for a model without towers), proprio in [-1, 1], the filler instruction."""
  gen = np.random.default_rng(seed)
  s = max(cfg.image_size, 1)
  obs = {"images": gen.integers(0, 256, (batch, cfg.num_views, s, s, 3), dtype=np.uint8),
         "instruction": [filler_prompt(cfg.max_prompt_len)[1]] * batch}
  if cfg.proprio_dim:
    obs["proprio"] = gen.uniform(-1.0, 1.0, (batch, cfg.state_dim)).astype(np.float32)
  if cfg.prev_action:
    obs["prev_action"] = gen.uniform(-1.0, 1.0, (batch, cfg.action_dim)).astype(np.float32)
  return obs


def device_call(policy, obs: Dict[str, Any], rng):
  """(the jitted function `Policy.infer` calls, its device-resident arguments for `obs`)."""
  import jax.numpy as jnp
  ids, valid = policy.encode_instructions(obs["instruction"])
  from ddvla_jax.policy import proprio_input
  proprio = proprio_input(policy.config, obs.get("proprio"), obs.get("prev_action"))
  proprio = None if proprio is None else jnp.asarray(proprio)
  return policy._infer, (policy.params, jnp.asarray(obs["images"]), proprio, jnp.asarray(ids),
                         jnp.asarray(valid), rng)


def measure_variants(cfg, params, variants: Sequence[str], batch: int, steps: int, *, repeats: int, warmup: int,
                     bandwidth: Optional[float], peak: Optional[float], end_to_end: bool = True,
                     weights: Sequence[str] = ("native",), threads: int = 1, seed: int = 1,
                     log: Callable[[str], None] = print, decode_changes: Optional[Dict[str, Any]] = None,
                     profile_calls: int = 0):
  """Yields one row per (serving weight format, variant) for `batch` rows: timings, floors
  (`perf.chunk_floors` on the served params) and ratios, or `error` (e.g. OOM) without stopping the others.

  `weights`: `DecodeConfig.weights` formats (each tree converted once, shared by its variants);
  `decode_changes`: other `DecodeConfig` fields. Every policy is compiled first, `threads` at a
  time (its first call). Then per policy: `device_ms_*`, the jitted function on device-resident
  inputs; with `end_to_end`, `ms_*`, the whole `Policy.infer` (otherwise `ms_*` are the device
  numbers). Ratios are of `ms_median`; `tokens` holds row 0's tokens (formats can be compared).
  `profile_calls` > 0: also `profile`, where the device time of that many calls of the jitted
  function goes (`ddvla_jax.profiling.profile`: busy and idle ms, kernels per call, by category).
  """
  from ddvla_jax import perf, quantize
  obs = random_observation(cfg, batch, seed)
  rng = jax.random.key(seed)
  served = {w: quantize.serving_params(params, w) for w in weights}
  jobs = [(w, v) for w in weights for v in variants]
  policies = {(w, v): latency_policy(cfg, served[w], v, steps, weights=w, **(decode_changes or {})) for w, v in jobs}
  del served
  calls = {job: device_call(p, obs, rng) for job, p in policies.items()}
  warm = run_all({job: (lambda fn=fn, args=args: jax.block_until_ready(fn(*args))) for job, (fn, args) in calls.items()},
                 threads, log, what="compiled + first call")
  for job in jobs:
    policy = policies[job]
    fn, args = calls[job]
    row = dict(variant=job[1], batch=batch, weights=job[0],
               dequant=quantize.dequant_mode() if job[0] in quantize.QUANTIZED else None,
               prefix_len=cfg.prefix_len, first_call_s=round(warm[job][1], 2))
    row.update(perf.chunk_floors(cfg, job[1], batch, steps, perf.read_bytes(policy.params), bandwidth, peak))
    err = warm[job][2]
    if err is None:
      try:
        times, (_, _, tokens, _) = time_calls(fn, *args, repeats=repeats, warmup=warmup)
        tokens = np.asarray(tokens)
        if tokens.shape != (batch, cfg.action_len) or tokens.min() < 0 or tokens.max() >= cfg.num_bins:
          raise AssertionError(f"tokens of shape {tokens.shape} range [{tokens.min()}, {tokens.max()}]; "
                               f"expected ({batch}, {cfg.action_len}) in [0, {cfg.num_bins})")
        device = summarize_ms(times)
        row.update({"device_" + k: x for k, x in device.items() if k != "runs"})
        stats = device
        if end_to_end:
          stats = summarize_ms(time_calls(lambda: policy.infer(obs, rng), repeats=repeats, warmup=1)[0])
        row.update(stats, ms_per_sample=round(stats["ms_median"] / batch, 3), **perf.ratios(stats["ms_median"], row))
        row["tokens"] = tokens[0].tolist()
      except Exception as e:  # noqa: BLE001  (e.g. OOM at a large batch: keep the other rows)
        err = e
      if profile_calls and err is None:
        row.update(profile_fields(fn, args, profile_calls))
    if err is not None:
      row["error"] = error_text(err)
    del calls[job], policies[job], policy, fn, args  # free the executable before the next timing
    yield row


def logits_error(cfg, params, weights: str, batch: int = 1, seed: int = 0) -> Dict[str, float]:
  """How far the action logits of `weights` (`quantize.WEIGHT_FORMATS`) are from the params as given:
  one `VLA` forward (random prompt, all-[MASK] actions: the first diffusion pass) on both trees in one
  jitted call. Returns max_abs, rel_rms (RMS error / RMS logit) and argmax_agreement over B x L."""
  import jax.numpy as jnp
  from ddvla_jax import quantize
  from ddvla_jax.models import vla as vla_lib
  model = vla_lib.VLA(cfg)
  images, view_valid, proprio, prompt_ids, prompt_valid, _ = vla_lib.dummy_inputs(cfg, batch)
  prompt_ids = jax.random.randint(jax.random.key(seed), prompt_ids.shape, 4, cfg.llm.vocab_size, jnp.int32)
  actions = jnp.full((batch, cfg.action_len), cfg.num_bins, jnp.int32)
  served = quantize.serving_params(params, weights)

  @jax.jit
  def both(ref_params, new_params):
    f = lambda p: model.apply({"params": p}, images, view_valid, proprio, prompt_ids, prompt_valid, actions)
    ref, new = f(ref_params), f(new_params)
    err = new - ref
    return dict(max_abs=jnp.max(jnp.abs(err)), rel_rms=jnp.sqrt(jnp.mean(err ** 2) / jnp.mean(ref ** 2)),
                argmax_agreement=jnp.mean(jnp.argmax(new, -1) == jnp.argmax(ref, -1)))

  return {k: round(float(x), 6) for k, x in both(params, served).items()}


def decode_agreement(policy, batches: Sequence[Dict[str, Any]], weights: Sequence[str] = ("bf16", "int8", "fp8"),
                     seed: int = 0) -> Dict[str, Dict[str, float]]:
  """How often each serving format decodes the tokens `policy` itself decodes, on real observations.

  `batches`: `Policy.infer` observation dicts; batch i is decoded with the key `seed + i` by `policy`
  and by `policy.with_decoding(weights=fmt)` for each format of `weights` (`quantize.WEIGHT_FORMATS`), so
  the Gumbel noise is the same and a token differs only where the format's logits flip a choice.
  Returns per format: token_agreement (over B x L), within_one_bin (equal or the neighbouring bin: a
  difference of one bin width in the action), first_action_agreement (the chunk's first action,
  the one a rollout executes first), chunk_agreement (all L tokens equal), action_max_abs and
  action_mean_abs (de-normalized actions against `policy`'s), rows. K-bin decoders only (diffusion, ar).
  """
  if not batches:
    raise ValueError("decode_agreement needs at least one observation batch")
  if policy.decoder not in ("diffusion", "ar"):
    raise ValueError(f"decode_agreement compares K-bin tokens; the {policy.decoder!r} decoder has none")
  d = policy.config.action_dim

  def run(p):
    acts, toks = [], []
    for i, obs in enumerate(batches):
      a, t, _ = p.infer(obs, jax.random.key(seed + i), return_trace=True)
      acts.append(a)
      toks.append(t)
    return np.concatenate(acts), np.concatenate(toks)  # [N, H, D], [N, L]

  ref_actions, ref_tokens = run(policy)
  out = {}
  for fmt in weights:
    actions, tokens = run(policy.with_decoding(weights=fmt))
    same = tokens == ref_tokens                                  # [N, L], L = H * D, action-major
    err = np.abs(actions - ref_actions)
    near = np.abs(tokens.astype(np.int64) - ref_tokens) <= 1    # the neighbouring bin: a step of 2 / K
    out[fmt] = {"token_agreement": float(same.mean()), "within_one_bin": float(near.mean()),
                "first_action_agreement": float(same[:, :d].mean()),
                "chunk_agreement": float(same.all(-1).mean()), "action_max_abs": float(err.max()),
                "action_mean_abs": float(err.mean()), "rows": int(len(tokens))}
  return out
