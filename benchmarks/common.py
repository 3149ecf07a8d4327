"""Shared helpers for the benchmark scripts: device facts, timing, params on device, output.

Every script in benchmarks/ writes one JSON report (plus an optional markdown
table) that names the card and the software, so numbers from different
machines are never compared by accident. The helpers here are generic (no
model code) so any script can use them:

  device_info()                  device kind/platform/count, jax/jaxlib/python versions, UTC date
  device_specs(kind, ...)        (HBM bytes/s, dense bf16 FLOP/s) from a table, overridable
  add_common_args(parser)        --out --md --tiny --repeats --warmup --hbm-bandwidth --peak-flops
                                 --compile-cache
  time_calls(fn, *args)          per-call wall times (each call ended by block_until_ready) + stats
  time_windows(step, carry, ...) throughput of a carried step (one sync per window, not per step)
  summarize_ms(times)            median / p90 / min / max / mean of a list of ms
  init_on_device(fn, rng)        jit an init so params are created on the device (never on host)
  tree_bytes(tree)               total bytes of the array leaves (works on abstract trees)
  compiled_flops(compiled)       XLA's cost_analysis()['flops'] or None
  compile_all(jobs, threads)     lower+compile several jitted functions concurrently
  smoke_compiler_options(tiny)   cheaper XLA compile for --tiny CPU runs
  markdown_table(headers, rows)  a GitHub markdown table
  write_report(report, out, md)  JSON (and markdown) writer, safe to call after every row
"""
from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import json
import math
import os
import platform
import statistics
import sys
import time
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO_ROOT not in sys.path:  # scripts run as `python benchmarks/x.py` import ddvla_jax from the checkout
  sys.path.insert(0, REPO_ROOT)

import ddvla_jax  # noqa: E402,F401  (XLA flag fix-ups before jax starts a backend)
import jax  # noqa: E402
import numpy as np  # noqa: E402

# Device-kind substring -> (HBM bytes/s, dense bf16 FLOP/s without sparsity). First match wins,
# so more specific names come first. H100 SXM and H200 are the same compute die.
DEVICE_SPECS: Tuple[Tuple[str, Tuple[float, float]], ...] = (
    ("H200", (4.8e12, 989e12)),
    ("H100 PCIe", (2.0e12, 756e12)),
    ("H100", (3.35e12, 989e12)),
    ("H800", (3.35e12, 989e12)),
    ("A100", (2.0e12, 312e12)),
)


def jaxlib_version() -> Optional[str]:
  try:
    import jaxlib
    return jaxlib.__version__
  except Exception:  # noqa: BLE001
    return None


def device_info() -> Dict[str, Any]:
  """What ran the benchmark: first device's kind, platform, device count, versions, UTC date."""
  dev = jax.devices()[0]
  return dict(device=str(dev), device_kind=getattr(dev, "device_kind", str(dev)), platform=dev.platform,
              num_devices=jax.device_count(), num_processes=jax.process_count(),
              jax_version=jax.__version__, jaxlib_version=jaxlib_version(),
              python=platform.python_version(), hostname=platform.node(),
              date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))


def device_specs(kind: Optional[str] = None, hbm_bandwidth: Optional[float] = None,
                 peak_flops: Optional[float] = None) -> Tuple[Optional[float], Optional[float]]:
  """(HBM bytes/s, peak dense bf16 FLOP/s) for `kind` (default: the first device's).

  Explicit values win; unknown devices (CPU) give None for what was not given.
  """
  kind = kind if kind is not None else getattr(jax.devices()[0], "device_kind", "")
  spec = next((s for key, s in DEVICE_SPECS if key.lower() in kind.lower()), (None, None))
  return (hbm_bandwidth or spec[0], peak_flops or spec[1])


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


# ----------------------------------------------------------------------------- params and XLA

_HOST_INIT_LIMIT = 1 << 30  # bytes; larger trees are never built on the host


def random_params(abstract: Any, seed: int = 0, *, std: float = 0.02, out_shardings: Any = None,
                  host: Optional[bool] = None) -> Any:
  """Random values for a param tree of known shapes/dtypes, fast to build at any size.

  Timing benchmarks need weights of the right shapes, not a faithful init, and
  a jitted flax init of a 7B model compiles one RNG kernel per leaf (minutes on
  some backends). Here: every leaf of rank >= 2 is N(0, std^2), rank-<2 leaves
  named `*scale*` (norm gains) are 1, all other rank-<2 leaves (biases) are 0.

  `abstract`: a tree of `jax.ShapeDtypeStruct` (e.g. `jax.eval_shape` of an
  unboxed init). Default (`host=None`): trees under 1 GiB are drawn with numpy
  and `device_put` (no compile at all: CPU smoke runs), larger ones on the
  device, leaf by leaf, by one compiled draw per distinct leaf shape (the L
  layers of a transformer share it), in the leaf's own dtype, so a 7B bf16
  tree never exists on the host. `out_shardings` places the result.
  """
  flat, treedef = jax.tree_util.tree_flatten_with_path(abstract)
  if host is None:
    host = tree_bytes(abstract) <= _HOST_INIT_LIMIT
  if host and tree_bytes(abstract) > _HOST_INIT_LIMIT:
    raise ValueError(f"random_params(host=True): {tree_bytes(abstract) / 1e9:.1f} GB is too large to build on "
                     f"the host (limit {_HOST_INIT_LIMIT / 1e9:.1f} GB); use host=False")

  def is_gain(path) -> bool:
    last = path[-1] if path else None
    return "scale" in str(getattr(last, "key", getattr(last, "name", last)))

  if host:
    gen = np.random.default_rng(seed)
    leaves = []
    for path, x in flat:
      if len(x.shape) >= 2:
        v = (std * gen.standard_normal(x.shape, np.float32))
      else:
        v = np.full(x.shape, 1.0 if is_gain(path) else 0.0, np.float32)
      leaves.append(v.astype(x.dtype))
    tree = jax.tree_util.tree_unflatten(treedef, leaves)
    return jax.block_until_ready(jax.device_put(tree, out_shardings) if out_shardings is not None
                                 else jax.device_put(tree))

  # One small jitted draw per distinct (shape, dtype, sharding), called once per leaf with
  # its own folded key. A single jit that drew the whole 7B tree (stacked same-shape
  # groups sliced into ~300 outputs) sat in XLA's GPU compiler for over 2 minutes on an
  # H200; a handful of one-output programs compile in about a second each.
  if out_shardings is None or isinstance(out_shardings, jax.sharding.Sharding):
    shard_leaves = [out_shardings] * len(flat)
  else:
    shard_leaves = jax.tree_util.tree_leaves(out_shardings, is_leaf=lambda x: isinstance(x, jax.sharding.Sharding))
  if len(shard_leaves) != len(flat):
    raise ValueError(f"random_params: out_shardings has {len(shard_leaves)} leaves, the param tree {len(flat)}")
  draws: Dict[Tuple[Any, ...], Any] = {}

  def draw_fn(shape, dtype, sh, fill):
    """fill: None draws N(0, std^2); a number gives a constant leaf."""
    key_ = (shape, np.dtype(dtype).name, sh, fill)
    if key_ not in draws:
      kw = {} if sh is None else {"out_shardings": sh}
      if fill is None:
        f = lambda k: std * jax.random.normal(k, shape, dtype)
      else:
        f = lambda k: jax.numpy.full(shape, fill, dtype)
      draws[key_] = jax.jit(f, **kw)
    return draws[key_]

  # The rbg generator is one XLA op per draw: quick to compile on every backend.
  key = jax.random.key(seed, impl="rbg")
  fill = lambda path, x: None if len(x.shape) >= 2 else (1.0 if is_gain(path) else 0.0)
  leaves = [draw_fn(tuple(x.shape), x.dtype, sh, fill(path, x))(jax.random.fold_in(key, i))
            for i, ((path, x), sh) in enumerate(zip(flat, shard_leaves))]
  return jax.block_until_ready(jax.tree_util.tree_unflatten(treedef, leaves))


def tree_bytes(tree: Any) -> int:
  """Bytes of all array leaves (concrete or `jax.ShapeDtypeStruct`)."""
  return int(sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree)
                 if hasattr(x, "shape") and hasattr(x, "dtype")))


def tree_size(tree: Any) -> int:
  """Number of elements of all array leaves."""
  return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "shape")))


def compiled_flops(compiled: Any) -> Optional[float]:
  """XLA's FLOP count of a compiled executable (per device for SPMD programs), or None."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # noqa: BLE001  (not every backend implements it)
    return None
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  if not cost or "flops" not in cost:
    return None
  flops = float(cost["flops"])
  return flops if flops > 0 and math.isfinite(flops) else None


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


# ----------------------------------------------------------------------------- analytic FLOPs
#
# Model FLOPs count only matrix multiplies, 2 FLOPs per multiply-add:
#   dense layers     2 * (params in matmuls) * tokens               (forward)
#   attention        4 * q_len * kv_len * (heads * head_dim)        (forward, per layer: QK^T and PV)
#   training         3 x forward (the backward costs two forwards: grads of inputs and of weights),
#                    i.e. 6 * N * tokens + 12 * layers * seq^2 * width per sample.
# Masked attention is counted in full (the kernels compute every score); rematerialization is
# NOT counted (model FLOPs, not hardware FLOPs), embedding gathers and elementwise ops are free.
# Configs are duck-typed: a Llama config needs hidden_size, intermediate_size, num_layers,
# num_heads, num_kv_heads, head_dim; a ViT config hidden_size, intermediate_size, num_heads,
# patch_size, num_patches, num_prefix_tokens and num_blocks (blocks actually run).

def llama_layer_matmul_params(llm) -> int:
  """Params in the matmuls of one Llama block (q, k, v, o projections and the SwiGLU MLP)."""
  d, dh = llm.hidden_size, llm.head_dim
  return d * (llm.num_heads + 2 * llm.num_kv_heads) * dh + llm.num_heads * dh * d + 3 * d * llm.intermediate_size


def llama_forward_flops(llm, batch: int, q_len: int, kv_len: Optional[int] = None) -> float:
  """One forward pass of the decoder blocks: `batch` rows of `q_len` new tokens over `kv_len` keys."""
  kv_len = q_len if kv_len is None else kv_len
  width = llm.num_heads * llm.head_dim
  per_layer = 2 * llama_layer_matmul_params(llm) * q_len + 4 * q_len * kv_len * width
  return float(batch * llm.num_layers * per_layer)


def vit_matmul_params(vit) -> int:
  """Params in the matmuls of the blocks a ViT runs, plus the patch embedding (a matmul per patch)."""
  d = vit.hidden_size
  return vit.num_blocks * (4 * d * d + 2 * d * vit.intermediate_size) + vit.patch_size ** 2 * 3 * d


def vit_forward_flops(vit, images: int) -> float:
  """One forward pass of a ViT over `images` images (prefix tokens included in the blocks)."""
  d, t = vit.hidden_size, vit.num_patches + vit.num_prefix_tokens
  blocks = vit.num_blocks * (2 * (4 * d * d + 2 * d * vit.intermediate_size) * t + 4 * t * t * d)
  patch = 2 * vit.patch_size ** 2 * 3 * d * vit.num_patches
  return float(images * (blocks + patch))


def vla_vision_flops(cfg, batch: int) -> float:
  """Forward FLOPs of a VLA's non-LLM prefix work: towers on every view, projector, proprio MLP.

  `cfg` is a `models.vla.VLAConfig` (vision towers, num_views, llm, proprio_dim).
  """
  d = cfg.llm.hidden_size
  flops = 0.0
  if cfg.vision:
    images = batch * cfg.num_views
    flops += sum(vit_forward_flops(v, images) for v in cfg.vision)
    dv = sum(v.hidden_size for v in cfg.vision)
    flops += 2.0 * (dv * 4 * dv + 4 * dv * d + d * d) * images * cfg.num_patches
  if cfg.proprio_dim:
    flops += 2.0 * (cfg.proprio_dim * d + d * d) * batch
  return flops


def vla_head_flops(cfg, tokens: int) -> float:
  """Forward FLOPs of the K-way action head on `tokens` hidden states."""
  return 2.0 * cfg.llm.hidden_size * cfg.num_bins * tokens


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
    _atomic_write(out, json.dumps(report, indent=1, default=_json_default) + "\n")
  if md and md_text is not None:
    _atomic_write(md, md_text.rstrip("\n") + "\n")


def _atomic_write(path: str, text: str) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "w") as f:
    f.write(text)
  os.replace(tmp, path)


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
