"""The one normalizer of low-dim inputs: training data and serving both call it.

OpenVLA's BOUNDS_Q99 convention over one group of the dataset stats
(data/stats.py layout): `y = 2 (x - q01) / (q99 - q01) - 1` clipped to [-1, 1];
a dim whose `mask` is False passes through unchanged, a constant dim
(q99 == q01) gets a unit range. Actions are not normalized here: the action
tokenizer bins them (and binarizes the gripper), see tokenizer.py.
"""
from __future__ import annotations

import dataclasses
from typing import Tuple

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Normalizer:
  """Bounds normalization of `[..., D]` values.

  Attributes:
    low, high: `[D]` q01 / q99 of the training data.
    mask: `[D]` True where a dim is normalized, False where it passes through.
  """
  low: Tuple[float, ...]
  high: Tuple[float, ...]
  mask: Tuple[bool, ...]

  def __post_init__(self):
    object.__setattr__(self, "low", tuple(float(v) for v in self.low))
    object.__setattr__(self, "high", tuple(float(v) for v in self.high))
    object.__setattr__(self, "mask", tuple(bool(v) for v in self.mask))
    if not len(self.low) == len(self.high) == len(self.mask):
      raise ValueError(f"Normalizer: low, high and mask must have one entry per dim; got lengths "
                       f"{len(self.low)}, {len(self.high)}, {len(self.mask)}")
    if not all(np.isfinite(self.low + self.high)):
      raise ValueError("Normalizer: low/high contain NaN or Inf")

  @classmethod
  def from_stats(cls, group: dict) -> "Normalizer":
    """From one stats group (`stats["proprio"]`): its q01, q99 and mask."""
    missing = [k for k in ("q01", "q99", "mask") if k not in group]
    if missing:
      raise ValueError(f"normalization stats lack {missing}; have {sorted(group)}")
    return cls(low=group["q01"], high=group["q99"], mask=group["mask"])

  @property
  def dim(self) -> int:
    return len(self.low)

  def __call__(self, x):
    """`[..., D]` -> normalized `[..., D]` float32; numpy in, numpy out (the host-side data
    pipeline), anything else (jax arrays, tracers inside a jitted policy) through jnp."""
    xp = np if isinstance(x, (np.ndarray, list, tuple, float, int)) else jnp
    x = xp.asarray(x, xp.float32)
    if x.shape[-1:] != (self.dim,):
      raise ValueError(f"values must be [..., {self.dim}] to match the normalization stats; got shape {x.shape}")
    lo, hi = np.asarray(self.low, np.float32), np.asarray(self.high, np.float32)
    hi = np.where(hi - lo > 1e-8, hi, lo + 1.0)
    y = xp.clip(2.0 * (x - lo) / (hi - lo) - 1.0, -1.0, 1.0)
    return xp.where(np.asarray(self.mask), y, x).astype(xp.float32)

  def to_dict(self) -> dict:
    return {"low": list(self.low), "high": list(self.high), "mask": list(self.mask)}

  @classmethod
  def from_dict(cls, d: dict) -> "Normalizer":
    return cls(low=d["low"], high=d["high"], mask=d["mask"])
