"""Action tokenizer: continuous actions <-> K-bin token ids (paper Sec. "Tokenization").

Each action dim is normalized with the dataset's q01/q99 to [-1, 1] (clipped)
and cut into K equal bins; the token is the bin index. Gripper dims are
binary: normalized values < 0 map to token 0 ("open" after normalization)
and >= 0 to token K-1, so they use two of the K ids and decode to -1 / +1 in
normalized space. A chunk of H steps x D dims is ordered time-major:
token index l = h * D + d.

The tokenizer is a frozen pytree of arrays (so it can be closed over or
passed into jitted functions) and serializes to JSON so it travels with every
checkpoint.

Every action head has an action codec of this interface (its `kind` is saved
with it; `from_dict` is the one dispatch on it):

  kind               "bins" (this K-bin tokenizer), "continuous" (`ContinuousActions`,
                     the flow head) or "fast" (`ddvla_jax.fast.FastTokenizer`)
  bins               the K-bin tokenizer holding the action q01/q99 (itself here): the
                     normalization, and the token view figures and diagnostics use
  model_fields()     the `VLAConfig` fields the codec fixes (vocabulary, block length, head)
  host_targets(a)    batch entries the jitted step cannot compute, from raw actions
                     `[B, H, D]` numpy ({} here; FAST's BPE runs on the host)
  targets(batch, w)  in jit: the training targets and their per-slot weights
  detokenize_chunk   the decoder's output -> raw actions `[B, H, D]`
  decode_status      the same and `[B]` bool: which rows decoded (False: the codec's fallback)
"""
from __future__ import annotations

import dataclasses
import json
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import erf


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ActionTokenizer:
  """Per-dim quantile bins.

  Attributes:
    low: `[D]` float32 q01 per dim (the value mapped to normalized -1).
    high: `[D]` float32 q99 per dim (mapped to +1).
    binary: `[D]` bool, True for gripper-like dims.
    num_bins: K (static).
  """
  low: jax.Array
  high: jax.Array
  binary: jax.Array
  num_bins: int = dataclasses.field(default=256, metadata=dict(static=True))

  # ---------------------------------------------------------------- building
  @classmethod
  def fit(cls, actions, binary_dims: Sequence[int] = (6,), num_bins: int = 256,
          quantiles=(0.01, 0.99)) -> "ActionTokenizer":
    """Fits q01/q99 per dim from `actions: [..., D]` (any leading shape)."""
    a = np.asarray(actions, np.float64)
    if a.ndim < 1 or a.shape[-1] == 0 or a.size == 0:
      raise ValueError(f"actions must be a non-empty [..., D] array; got shape {a.shape}")
    if not np.all(np.isfinite(a)):
      raise ValueError("actions contain NaN or Inf; clean the dataset before fitting the tokenizer")
    a = a.reshape(-1, a.shape[-1])
    low, high = np.quantile(a, quantiles[0], axis=0), np.quantile(a, quantiles[1], axis=0)
    return cls.from_stats(low, high, binary_dims=binary_dims, num_bins=num_bins)

  @classmethod
  def from_stats(cls, low, high, binary_dims: Sequence[int] = (6,),
                 num_bins: int = 256) -> "ActionTokenizer":
    """Builds from per-dim q01 (`low`) and q99 (`high`) arrays `[D]`."""
    low = np.asarray(low, np.float32).reshape(-1)
    high = np.asarray(high, np.float32).reshape(-1)
    d = low.shape[0]
    if high.shape != (d,):
      raise ValueError(f"low and high must have the same shape [D]; got {low.shape} and {high.shape}")
    if num_bins < 2:
      raise ValueError(f"num_bins must be >= 2; got {num_bins}")
    binary = np.zeros(d, bool)
    for i in binary_dims:
      if not -d <= i < d:
        raise ValueError(f"binary_dims entry {i} is out of range for D={d}")
      binary[i] = True
    # Degenerate dims (constant in the data) get a unit range so that
    # normalization never divides by zero.
    span = high - low
    high = np.where(span > 1e-8, high, low + 1.0).astype(np.float32)
    binary_low = np.where(binary, -1.0, low).astype(np.float32)
    binary_high = np.where(binary, 1.0, high).astype(np.float32)
    # Gripper dims are normalized with a fixed [-1, 1] range: LIBERO-style
    # gripper commands are already -1 (open) / +1 (close).
    return cls(low=jnp.asarray(binary_low), high=jnp.asarray(binary_high),
               binary=jnp.asarray(binary), num_bins=int(num_bins))

  kind = "bins"  # the codec interface (module docstring); a class constant, not a field

  # ------------------------------------------------------------- properties
  @property
  def bins(self) -> "ActionTokenizer":
    return self

  @property
  def action_dim(self) -> int:
    return int(self.low.shape[0])

  @property
  def mask_id(self) -> int:
    """Id of the [MASK] input token (one past the K action ids)."""
    return self.num_bins

  @property
  def bin_width(self) -> jax.Array:
    """`[D]` width of one bin in un-normalized units (non-binary dims)."""
    return (self.high - self.low) / self.num_bins

  # ------------------------------------------------------------ transforms
  def _check_dim(self, x, name: str) -> None:
    if x.ndim < 1 or x.shape[-1] != self.action_dim:
      raise ValueError(f"{name} must be [..., D={self.action_dim}]; got shape {tuple(x.shape)}")

  def normalize(self, actions: jax.Array) -> jax.Array:
    """`[..., D]` -> `[..., D]` in [-1, 1] (clipped)."""
    actions = jnp.asarray(actions, jnp.float32)
    self._check_dim(actions, "actions")
    x = 2.0 * (actions - self.low) / (self.high - self.low) - 1.0
    return jnp.clip(x, -1.0, 1.0)

  def unnormalize(self, x: jax.Array) -> jax.Array:
    """Inverse of `normalize` on [-1, 1]."""
    x = jnp.asarray(x, jnp.float32)
    self._check_dim(x, "normalized actions")
    return (x + 1.0) * 0.5 * (self.high - self.low) + self.low

  def encode(self, actions: jax.Array) -> jax.Array:
    """`actions: [..., D] float` -> `[..., D] int32` ids in [0, K)."""
    x = self.normalize(actions)
    k = self.num_bins
    ids = jnp.floor((x + 1.0) * 0.5 * k).astype(jnp.int32)
    ids = jnp.clip(ids, 0, k - 1)
    grip = jnp.where(x >= 0.0, k - 1, 0).astype(jnp.int32)
    return jnp.where(self.binary, grip, ids)

  def decode_normalized(self, ids: jax.Array) -> jax.Array:
    """`ids: [..., D] int` -> bin centers in normalized [-1, 1] space."""
    ids = jnp.asarray(ids)
    self._check_dim(ids, "ids")
    k = self.num_bins
    ids = jnp.clip(ids, 0, k - 1)
    centers = (ids.astype(jnp.float32) + 0.5) * (2.0 / k) - 1.0
    grip = jnp.where(ids >= k // 2, 1.0, -1.0)
    return jnp.where(self.binary, grip, centers)

  def decode(self, ids: jax.Array) -> jax.Array:
    """`ids: [..., D] int` -> un-normalized actions at bin centers, float32."""
    return self.unnormalize(self.decode_normalized(ids))

  def soft_targets(self, actions: jax.Array, sigma: float) -> jax.Array:
    """HL-Gauss targets: `actions: [B, H, D]` raw, `sigma` > 0 in bins -> `[B, L=H*D, K]` float32,
    time-major like `chunk`, each row summing to 1.

    A non-binary dim's row is the mass of N(u, sigma^2) on each bin [k, k+1) of the continuous bin
    coordinate u = (x + 1) / 2 * K of its normalized (clipped) value x, renormalized over [0, K), so
    p_k = Phi((k + 1 - u) / sigma) - Phi((k - u) / sigma) up to that factor; a binary (gripper) dim's
    row is the one-hot of its token."""
    x = self.normalize(actions)
    if x.ndim != 3:
      raise ValueError(f"soft_targets expects [B, H, D]; got shape {tuple(x.shape)}")
    k = self.num_bins
    u = (x + 1.0) * 0.5 * k                                                   # [B, H, D]
    edges = jnp.arange(k + 1, dtype=jnp.float32)                              # bin k is [k, k+1)
    cdf = erf((edges - u[..., None]) / (sigma * np.sqrt(2.0)))                # 2 Phi - 1, [B, H, D, K+1]
    p = jnp.maximum(cdf[..., 1:] - cdf[..., :-1], 0.0)                        # no tail bin below 0 by rounding
    p = p / p.sum(-1, keepdims=True)
    p = jnp.where(self.binary[:, None], jax.nn.one_hot(self.encode(actions), k, dtype=jnp.float32), p)
    return p.reshape(p.shape[0], -1, k)

  @staticmethod
  def chunk(ids: jax.Array) -> jax.Array:
    """`[B, H, D]` -> `[B, L=H*D]`, time-major (l = h*D + d)."""
    ids = jnp.asarray(ids)
    if ids.ndim != 3:
      raise ValueError(f"chunk expects [B, H, D]; got shape {tuple(ids.shape)}")
    return ids.reshape(ids.shape[0], -1)

  def unchunk(self, tokens: jax.Array) -> jax.Array:
    """`[B, L]` -> `[B, H, D]` (inverse of `chunk`)."""
    tokens = jnp.asarray(tokens)
    d = self.action_dim
    if tokens.ndim != 2 or tokens.shape[1] % d:
      raise ValueError(f"tokens must be [B, L] with L a multiple of D={d}; got shape {tuple(tokens.shape)}")
    return tokens.reshape(tokens.shape[0], -1, d)

  def tokenize_chunk(self, actions: jax.Array) -> jax.Array:
    """`actions: [B, H, D] float` -> `[B, H*D] int32` tokens."""
    return self.chunk(self.encode(actions))

  def detokenize_chunk(self, tokens: jax.Array) -> jax.Array:
    """`tokens: [B, H*D] int` -> `[B, H, D] float32` actions."""
    return self.decode(self.unchunk(tokens))

  # ------------------------------------------------------------ codec interface
  def model_fields(self) -> dict:
    return {"num_bins": self.num_bins}

  def host_targets(self, actions: np.ndarray) -> dict:
    return {}

  def decode_status(self, out: jax.Array):
    """The decoder's output -> (raw actions `[B, H, D]`, decoded `[B]` bool): every output
    decodes here (FAST's can fail)."""
    actions = self.detokenize_chunk(out)
    return actions, jnp.ones(actions.shape[:1], bool)

  def targets(self, batch, step_weights: jax.Array | None = None):
    """`batch["actions"] [B, H, D]` -> (tokens `[B, L = H*D]` int32, weights `[B, L]` or None);
    `step_weights [B, H]` (e.g. the real-step mask) repeat over each step's D tokens."""
    weights = None if step_weights is None else jnp.repeat(step_weights, self.action_dim, axis=1)
    return self.tokenize_chunk(batch["actions"]), weights

  # ---------------------------------------------------------- serialization
  def to_dict(self) -> dict:
    return {"num_bins": self.num_bins, "low": np.asarray(self.low).tolist(),
            "high": np.asarray(self.high).tolist(), "binary": np.asarray(self.binary).tolist()}

  @classmethod
  def from_dict(cls, d: dict) -> "ActionTokenizer":
    missing = {"num_bins", "low", "high", "binary"} - set(d)
    if missing:
      raise ValueError(f"action tokenizer dict lacks keys {sorted(missing)}")
    low = np.asarray(d["low"], np.float32)
    high = np.asarray(d["high"], np.float32)
    binary = np.asarray(d["binary"], bool)
    if not (low.shape == high.shape == binary.shape) or low.ndim != 1:
      raise ValueError(f"action tokenizer low/high/binary must be [D]; got {low.shape}, {high.shape}, "
                       f"{binary.shape}")
    return cls(low=jnp.asarray(low), high=jnp.asarray(high), binary=jnp.asarray(binary),
               num_bins=int(d["num_bins"]))

  def to_json(self) -> str:
    return json.dumps(self.to_dict())

  @classmethod
  def from_json(cls, s: str) -> "ActionTokenizer":
    return cls.from_dict(json.loads(s))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContinuousActions(ActionTokenizer):
  """The flow head's codec: the chunk stays continuous, normalized with the K-bin tokenizer's
  q01/q99 (the bins themselves are unused). Its targets are the normalized chunk `[B, H, D]`
  in [-1, 1]; decoding clips to [-1, 1], snaps binary (gripper) dims to -1 / +1 and
  un-normalizes."""
  kind = "continuous"

  @property
  def bins(self) -> ActionTokenizer:
    return ActionTokenizer(low=self.low, high=self.high, binary=self.binary, num_bins=self.num_bins)

  @classmethod
  def of(cls, bins: ActionTokenizer) -> "ContinuousActions":
    return cls(low=bins.low, high=bins.high, binary=bins.binary, num_bins=bins.num_bins)

  def model_fields(self) -> dict:
    return {"action_head": "flow"}

  def targets(self, batch, step_weights: jax.Array | None = None):
    """-> (normalized chunk `[B, H, D]` float32, `step_weights [B, H]` or None)."""
    return self.normalize(batch["actions"]), step_weights

  def detokenize_chunk(self, x: jax.Array) -> jax.Array:
    """Normalized chunk `[B, H, D]` float -> raw actions `[B, H, D]` float32."""
    x = jnp.clip(jnp.asarray(x, jnp.float32), -1.0, 1.0)
    return self.unnormalize(jnp.where(self.binary, jnp.where(x >= 0.0, 1.0, -1.0), x))

  def to_dict(self) -> dict:
    return dict(super().to_dict(), kind=self.kind)

  @classmethod
  def from_dict(cls, d: dict) -> "ContinuousActions":
    return cls.of(ActionTokenizer.from_dict({k: v for k, v in d.items() if k != "kind"}))


def codec_from_dict(d: dict):
  """The action codec a saved dict describes: its "kind" (absent: "bins", every workdir
  written before the other heads)."""
  kind = d.get("kind", "bins")
  if kind == "bins":
    return ActionTokenizer.from_dict(d)
  if kind == "continuous":
    return ContinuousActions.from_dict(d)
  if kind == "fast":
    from ddvla_jax.fast import FastTokenizer  # needs the `tokenizers` library
    return FastTokenizer.from_dict(d)
  raise ValueError(f"unknown action tokenizer kind {kind!r}; known: {', '.join(CODEC_KINDS)}")


CODEC_KINDS = ("bins", "continuous", "fast")
