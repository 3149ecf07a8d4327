"""Benchmark toolkit: shared CLI flags, latency/throughput timing, compiling, errors, reports.

The scripts in benchmarks/ are thin: they build a workload from the public
model/policy APIs and use these helpers, `ddvla_jax.flops` (model FLOPs),
`ddvla_jax.hardware` (device table and facts) and `ddvla_jax.weights.random`
(random params). Every script writes one JSON report (plus an optional
markdown table) through `write_report`, crash-safe after every row.

  add_common_args(parser)        --out --md --tiny --repeats --warmup --hbm-bandwidth --peak-flops
                                 --compile-cache (resolve with apply_common_args)
  time_calls(fn, *args)          per-call wall times (each call ended by block_until_ready)
  time_windows(step, carry, ...) throughput of a carried step (one sync per window, not per step)
  summarize_ms(times)            median / p90 / min / max / mean of a list of ms
  compile_all(jobs, threads)     lower+compile several jitted functions concurrently
  smoke_compiler_options(tiny)   cheaper XLA compile for --tiny CPU runs
  markdown_table(headers, rows)  a GitHub markdown table
  write_report(report, out, md)  JSON (and markdown) writer, safe to call after every row
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import statistics
import sys
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import jax
import numpy as np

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
    jax.config.update("jax_compilation_cache_dir", args.compile_cache)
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


def compile_all(jobs: Dict[Any, Tuple[Callable[..., Any], Sequence[Any]]], threads: int = 1,
                log: Callable[[str], None] = print, compiler_options: Optional[Dict[str, Any]] = None
                ) -> Dict[Any, Tuple[Any, float, Optional[BaseException]]]:
  """Lowers and compiles `{name: (jitted_fn, example_args)}`, `threads` at a time.

  XLA compiles outside the GIL, so threads overlap the compiles of several
  large variants (tracing stays serial). Returns {name: (compiled or None,
  seconds, exception or None)} in the order of `jobs`; a failed compile does
  not stop the others.
  """
  def one(name):
    t0 = time.perf_counter()
    fn, args = jobs[name]
    try:
      compiled = fn.lower(*args).compile(compiler_options)
      err = None
    except Exception as e:  # noqa: BLE001  (reported per variant)
      compiled, err = None, e
    dt = time.perf_counter() - t0
    log(f"compiled {name} in {dt:.1f}s" + (f" FAILED: {type(err).__name__}: {str(err)[:300]}" if err else ""))
    return name, (compiled, dt, err)

  if threads <= 1 or len(jobs) <= 1:
    return dict(one(n) for n in jobs)
  with concurrent.futures.ThreadPoolExecutor(max_workers=threads) as pool:
    return dict(pool.map(one, list(jobs)))


def is_oom(err: BaseException) -> bool:
  text = f"{type(err).__name__}: {err}"
  return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def error_text(err: BaseException, limit: int = 500) -> str:
  return f"{type(err).__name__}: {str(err)[:limit]}"


# ----------------------------------------------------------------------------- output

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
