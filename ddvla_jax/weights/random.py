"""Random param trees of known shapes, fast to build at any size (timing runs, shape tests).

Not a model init: every leaf of rank >= 2 is N(0, std^2), norm gains
(`*scale*` leaves of rank < 2) are 1, other rank < 2 leaves (biases) 0.
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional, Tuple

import jax
import numpy as np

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
