"""Where a jitted call spends its device time: a `jax.profiler` trace reduced to a few numbers.

`profile(fn, args, calls)` runs `fn(*args)` `calls` times under `jax.profiler.trace` (the Perfetto
JSON that the profiler writes beside its xplane file), and `summarize` reads the trace back:

  - the op events: on an accelerator the kernels of the device's streams (the process named
    `/device:GPU:0`, `/device:TPU:0`, ...); on a CPU the XLA thunks (host events carrying an
    `hlo_op`), so the same code is exercised by a CPU test;
  - per call: the device's busy time (the union of its op intervals, so overlapping streams are not
    counted twice), the number of ops (kernel launches), and the idle time = wall time - busy time
    (launch and host overhead: what CUDA graphs / command buffers could remove);
  - the busy time by category (`category`: matmul, attention, reduction, fusion, copy, other) and
    the top ops by total time.

The trace itself is large (tens of MB at 7B) and is not kept; the summary is a small dict that
benchmarks attach to their rows (`benchmarks/decode_latency.py --profile-calls`).
"""
from __future__ import annotations

import glob
import gzip
import json
import os
import tempfile
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import jax

# Substrings of a kernel's or op's name (lower case) and the category they put it in; the first match
# wins, so attention (often a custom call that also contains "gemm") is tested before matmul.
CATEGORIES = (
    ("attention", ("fmha", "flash", "attention", "cudnn")),
    # nvjet_sm90_*: cuBLASLt's Hopper GEMM kernels (the H100 trace of 2026-12-25 named a quarter of the
    # 7B decode's kernel time so, filed under 'other' before this rule).
    ("matmul", ("gemm", "matmul", "dot", "cublas", "xmma", "cutlass", "wgmma", "nvjet")),
    ("copy", ("memcpy", "memset", "copy", "transpose", "dynamic-update-slice", "dynamic_update_slice",
              "concatenate")),
    ("reduction", ("reduce", "reduction", "softmax", "argmax", "sort", "topk", "top_k")),
    ("fusion", ("fusion", "loop_", "elementwise")),
)


def category(name: str, hlo_op: str = "") -> str:
  """The category of an op from its kernel name and HLO op name (`CATEGORIES`), else 'other'."""
  text = f"{name} {hlo_op}".lower()
  for cat, keys in CATEGORIES:
    if any(k in text for k in keys):
      return cat
  return "other"


def _names(events: Sequence[dict], kind: str) -> Dict[Any, str]:
  """{pid: name} (kind 'process_name') or {(pid, tid): name} ('thread_name') from the metadata events."""
  key = (lambda e: e["pid"]) if kind == "process_name" else (lambda e: (e["pid"], e.get("tid")))
  return {key(e): e.get("args", {}).get("name", "") for e in events if e.get("ph") == "M" and e.get("name") == kind}


def _device_pids(events: Sequence[dict]) -> set:
  """The pids of the accelerator processes (`/device:GPU:0`, `/device:TPU:0`, ...; not `/device:CPU`)."""
  return {pid for pid, n in _names(events, "process_name").items()
          if n.startswith("/device:") and "CPU" not in n.upper()}


def op_source(trace: dict) -> str:
  """'device' when the trace has an accelerator process (its kernels are the ops), else 'host'
  (a CPU run, or an accelerator trace without device activity, e.g. CUPTI missing: say so)."""
  return "device" if _device_pids(trace.get("traceEvents", [])) else "host"


def op_events(trace: dict) -> List[dict]:
  """The op events of a Perfetto trace dict (complete events, 'X', of positive duration):
  - accelerator processes (`/device:GPU:0`, ..., not `/device:CPU`): the kernels of their stream
    threads ("Stream #..."), or where there are none (TPU) the "XLA Ops" line; never the derived
    "XLA Modules" line, whose spans cover the idle gaps between kernels;
  - a CPU-only trace: the host events that carry an `hlo_op`, but not the control-flow thunks
    (`while`, `conditional`), whose spans contain their bodies' ops."""
  events = trace.get("traceEvents", [])
  device = _device_pids(events)
  if device:
    threads = {k: n for k, n in _names(events, "thread_name").items() if k[0] in device}
    keep = ({k for k, n in threads.items() if n.startswith("Stream")}
            or {k for k, n in threads.items() if n == "XLA Ops"}
            or {k for k, n in threads.items() if n != "XLA Modules"})
    return [e for e in events if e.get("ph") == "X" and e.get("pid") in device and e.get("dur", 0) > 0
            and ((e["pid"], e.get("tid")) in keep or not threads)]
  return [e for e in events if e.get("ph") == "X" and "hlo_op" in e.get("args", {}) and e.get("dur", 0) > 0
          and not str(e.get("name", "")).startswith("end: ")
          and not str(e["args"]["hlo_op"]).startswith(("while", "conditional"))]


def busy_us(events: Sequence[dict]) -> float:
  """Microseconds covered by the union of the events' [ts, ts + dur) intervals."""
  total, end = 0.0, float("-inf")
  for s, d in sorted((float(e["ts"]), float(e["dur"])) for e in events):
    total += max(s + d - max(s, end), 0.0)   # only the part past what earlier intervals covered
    end = max(end, s + d)
  return total


def summarize(trace: dict, calls: int, wall_ms_per_call: Optional[float] = None, top: int = 12) -> Dict[str, Any]:
  """Per-call device time of a trace of `calls` identical calls (module docstring). `wall_ms_per_call`:
  the calls' own timing (then `idle_ms_per_call` and `busy_share` are given)."""
  if calls < 1:
    raise ValueError(f"calls must be >= 1, got {calls}")
  ops = op_events(trace)
  if not ops:
    raise ValueError("the trace has no op events (no device kernels and no host events with an hlo_op)")
  busy_ms = busy_us(ops) / 1e3 / calls
  by_cat: Dict[str, float] = {}
  by_op: Dict[tuple, List[float]] = {}
  for e in ops:
    args = e.get("args", {})
    name, hlo = str(e.get("name", "")), str(args.get("hlo_op", ""))
    cat = category(name, hlo)
    by_cat[cat] = by_cat.get(cat, 0.0) + e["dur"]
    acc = by_op.setdefault((name, hlo, cat), [0.0, 0])
    acc[0] += e["dur"]
    acc[1] += 1
  summed = sum(by_cat.values())
  out = {
      "calls": calls,
      "source": op_source(trace),   # device kernels, or host thunks (module docstring)
      "ops_per_call": round(len(ops) / calls, 1),
      "busy_ms_per_call": round(busy_ms, 4),
      "mean_op_us": round(summed / len(ops), 2),
      # Shares of the summed op time (overlapping streams counted each), per category.
      "by_category": {c: {"ms_per_call": round(t / 1e3 / calls, 4), "share": round(t / summed, 4)}
                      for c, t in sorted(by_cat.items(), key=lambda kv: -kv[1])},
      "top_ops": [{"name": n[:120], "hlo_op": h, "category": c, "ms_per_call": round(t / 1e3 / calls, 4),
                   "count_per_call": round(k / calls, 2), "share": round(t / summed, 4)}
                  for (n, h, c), (t, k) in sorted(by_op.items(), key=lambda kv: -kv[1][0])[:top]],
  }
  if wall_ms_per_call is not None:
    out["wall_ms_per_call"] = round(wall_ms_per_call, 4)
    out["idle_ms_per_call"] = round(max(wall_ms_per_call - busy_ms, 0.0), 4)
    out["busy_share"] = round(min(busy_ms / wall_ms_per_call, 1.0), 4) if wall_ms_per_call > 0 else None
  return out


def read_trace(logdir: str) -> dict:
  """The Perfetto trace that `jax.profiler.trace(logdir, create_perfetto_trace=True)` wrote."""
  paths = sorted(glob.glob(os.path.join(logdir, "**", "perfetto_trace.json.gz"), recursive=True))
  if not paths:
    raise FileNotFoundError(f"no perfetto_trace.json.gz under {logdir}")
  with gzip.open(paths[-1], "rt") as f:
    return json.load(f)


def profile(fn: Callable[..., Any], args: Sequence[Any], calls: int = 5, logdir: Optional[str] = None,
            top: int = 12) -> Dict[str, Any]:
  """`summarize` of `calls` back-to-back calls of `fn(*args)` (already compiled and warm: the first
  call is made before the trace starts). The wall time per call is measured around the traced
  calls, each ended by `block_until_ready`, so it includes the profiler's own small overhead."""
  jax.block_until_ready(fn(*args))
  with tempfile.TemporaryDirectory() as tmp:
    d = logdir or tmp
    with jax.profiler.trace(d, create_perfetto_trace=True):
      t0 = time.perf_counter()
      for _ in range(calls):
        jax.block_until_ready(fn(*args))
      wall_ms = (time.perf_counter() - t0) * 1e3 / calls
    return summarize(read_trace(d), calls, wall_ms, top=top)


PROFILE_HEADERS = ("wall ms", "busy ms", "idle ms", "kernels / call", "mean kernel us", "by category")


def markdown(rows: Sequence[dict], key_headers: Sequence[str], key: Callable[[dict], Sequence[Any]]) -> str:
  """A benchmark's "where the device time goes" paragraph and table for its `rows` that carry a
  `profile` (others are skipped; '' when none does). `key(row)`: the row's identifying columns."""
  from ddvla_jax import benchmarking as bench
  prof = [r for r in rows if r.get("profile")]
  if not prof:
    return ""
  p0 = prof[0]["profile"]
  text = (f"Where the device time goes (`ddvla_jax.profiling`: a `jax.profiler` trace of {p0['calls']} calls per "
          f"row, {p0['source']} ops): busy = the union of the kernels' intervals, idle = wall - busy (launch and "
          "host overhead); the largest categories' shares of the summed kernel time.\n\n")
  return text + bench.markdown_table(
      list(key_headers) + list(PROFILE_HEADERS),
      [list(key(r)) + [p.get("wall_ms_per_call"), p["busy_ms_per_call"], p.get("idle_ms_per_call"), p["ops_per_call"],
                       p["mean_op_us"], ", ".join(f"{c} {100 * v['share']:.0f}%" for c, v in list(p["by_category"].items())[:4])]
       for r in prof for p in [r["profile"]]])
