"""FAST action tokens (Pertsch et al. 2025): DCT per action dim, scale and round, BPE.

A chunk `[H, D]` of normalized actions (the K-bin tokenizer's q01/q99 map, [-1, 1])
is transformed per dim by the orthonormal DCT-II over its H steps, scaled by
`scale` (10, FAST's default) and rounded to integers. The `[H, D]` coefficients
are flattened frequency-major (all dims of frequency 0 first: the low
frequencies, which carry most of a smooth chunk, come first), each integer c is
written as the character chr(CHAR_BASE + c - min_coeff), and a BPE fitted on the
training chunks (the `tokenizers` library, vocabulary ~1024) turns that string into
a variable number of tokens. The token block has a fixed length L (`max_len`):
the BPE ids, then the end id V (= the BPE vocabulary size) repeated to the end.
The model's action vocabulary is K = V + 1 ([MASK] = K is the AR start symbol).

Decoding runs inside jit (the AR decoder's output -> actions in the same MJX
rollout): every BPE id expands to its characters through a `[K, P]` table,
the pieces before the first end id are concatenated, and a sequence that does
not give exactly H x D coefficients is a decode failure, mapped to the zero
chunk in normalized space (the middle of each dim's q01..q99) and reported by
`decode_status`. Binary (gripper) dims snap to -1 / +1 like the K-bin tokenizer.

Round trip: each coefficient is off by at most 0.5 / scale, so (orthonormal
inverse, Cauchy-Schwarz over H) each normalized action value is off by at most
`error_bound = 0.5 sqrt(H) / scale`, times (q99 - q01) / 2 in raw units.

BPE encoding is not jittable: training computes the tokens on the host per
batch (`host_targets`) and the jitted step reads `batch["action_tokens"]`.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax.tokenizer import ActionTokenizer

CHAR_BASE = 0x100  # coefficient characters start past ASCII and Latin-1 (no control or space chars)


@functools.lru_cache(maxsize=16)
def dct_matrix(n: int) -> np.ndarray:
  """`[n, n]` float64 orthonormal DCT-II: coefficients = C @ x, x = C.T @ coefficients
  (scipy.fft.dct(x, norm="ortho", axis=0))."""
  k, t = np.arange(n)[:, None], np.arange(n)[None]
  c = np.sqrt(2.0 / n) * np.cos(np.pi * (2 * t + 1) * k / (2 * n))
  c[0] /= np.sqrt(2.0)
  c.setflags(write=False)
  return c


def _strings(coeffs: np.ndarray, min_coeff: int) -> list:
  """`[N, H*D]` ints in [min_coeff, ...] -> N strings of coefficient characters."""
  return ["".join(map(chr, row)) for row in (coeffs - min_coeff + CHAR_BASE).tolist()]


@dataclasses.dataclass(frozen=True, eq=False)
class FastTokenizer:
  """The FAST codec (module docstring); equality is of the saved form.

  Attributes:
    bins: the K-bin tokenizer whose q01/q99 normalize the actions.
    horizon: H.
    bpe_json: the fitted `tokenizers.Tokenizer` (its `to_str()`).
    min_coeff, max_coeff: the coefficient range of the fit (encoding clips to it).
    max_len: L, the token block length (BPE ids + end id padding).
    scale: the DCT coefficient scale.
  """
  bins: ActionTokenizer
  horizon: int
  bpe_json: str
  min_coeff: int
  max_coeff: int
  max_len: int
  scale: float = 10.0
  kind = "fast"

  def __post_init__(self):
    from tokenizers import Tokenizer
    bpe = Tokenizer.from_str(self.bpe_json)
    v = bpe.get_vocab_size()
    pieces = [[ord(ch) - CHAR_BASE + self.min_coeff for ch in bpe.id_to_token(i)] for i in range(v)]
    width = max(map(len, pieces))
    table = np.zeros((v + 1, width), np.int32)  # row v: the end id, no characters
    for i, p in enumerate(pieces):
      table[i, :len(p)] = p
    object.__setattr__(self, "_bpe", bpe)
    object.__setattr__(self, "_pieces", table)
    object.__setattr__(self, "_piece_len", np.asarray([len(p) for p in pieces] + [0], np.int32))

  # ------------------------------------------------------------------ fit
  @classmethod
  def fit(cls, chunks, bins: ActionTokenizer, vocab_size: int = 1024, scale: float = 10.0,
          max_len: int = 0) -> "FastTokenizer":
    """Fits the BPE on raw training chunks `[N, H, D]`; `max_len` 0 = the longest training
    sequence plus its end id, rounded up to a multiple of 8."""
    from tokenizers import Tokenizer, models, trainers
    chunks = np.asarray(chunks, np.float32)
    if chunks.ndim != 3 or chunks.shape[2] != bins.action_dim or not len(chunks):
      raise ValueError(f"chunks must be a non-empty [N, H, D={bins.action_dim}] array; got {chunks.shape}")
    coeffs = _coefficients(chunks, bins, scale)
    lo, hi = int(coeffs.min()), int(coeffs.max())
    strings = _strings(coeffs, lo)
    bpe = Tokenizer(models.BPE())
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=2, show_progress=False, special_tokens=[],
                                  initial_alphabet=[chr(CHAR_BASE + i) for i in range(hi - lo + 1)])
    bpe.train_from_iterator(strings, trainer)
    longest = max(len(e.ids) for e in bpe.encode_batch(strings))
    max_len = max_len or int(math.ceil((longest + 1) / 8) * 8)
    return cls(bins=bins, horizon=chunks.shape[1], bpe_json=bpe.to_str(), min_coeff=lo, max_coeff=hi,
               max_len=int(max_len), scale=float(scale))

  # ------------------------------------------------------------- properties
  @property
  def action_dim(self) -> int:
    return self.bins.action_dim

  @property
  def end_id(self) -> int:
    """V, the BPE vocabulary size: ends the sequence and pads it."""
    return int(self._pieces.shape[0]) - 1

  @property
  def num_bins(self) -> int:
    """K = V + 1, the model's action vocabulary ([MASK] = K)."""
    return self.end_id + 1

  @property
  def mask_id(self) -> int:
    return self.num_bins

  @property
  def error_bound(self) -> float:
    """Largest round-trip error of a normalized action value (module docstring)."""
    return 0.5 * math.sqrt(self.horizon) / self.scale

  # ------------------------------------------------------------ host encode
  def encode(self, actions) -> np.ndarray:
    """Raw chunks `[B, H, D]` -> tokens `[B, L]` int32 numpy (BPE ids, then the end id; a
    sequence longer than L is cut, without its end id)."""
    actions = np.asarray(actions, np.float32)
    if actions.ndim != 3 or actions.shape[1:] != (self.horizon, self.action_dim):
      raise ValueError(f"actions must be [B, H={self.horizon}, D={self.action_dim}]; got {actions.shape}")
    coeffs = np.clip(_coefficients(actions, self.bins, self.scale), self.min_coeff, self.max_coeff)
    out = np.full((len(actions), self.max_len), self.end_id, np.int32)
    for i, e in enumerate(self._bpe.encode_batch(_strings(coeffs, self.min_coeff))):
      ids = e.ids[:self.max_len]
      out[i, :len(ids)] = ids
    return out

  # ------------------------------------------------------------ jit decode
  def decode_status(self, tokens: jax.Array):
    """Tokens `[B, L]` int -> (raw actions `[B, H, D]` float32, ok `[B]` bool); rows whose
    tokens do not expand to exactly H x D coefficients decode to the normalized zero chunk."""
    tokens = jnp.clip(jnp.asarray(tokens, jnp.int32), 0, self.end_id)
    b, n = tokens.shape
    hd = self.horizon * self.action_dim
    before_end = jnp.cumsum(tokens == self.end_id, axis=1) == 0                      # [B, L]
    lens = jnp.where(before_end, jnp.asarray(self._piece_len)[tokens], 0)            # [B, L]
    ok = lens.sum(axis=1) == hd                                                      # [B]
    width = self._pieces.shape[1]
    slot = (jnp.cumsum(lens, axis=1) - lens)[..., None] + jnp.arange(width)          # [B, L, P]
    slot = jnp.where(jnp.arange(width) < lens[..., None], slot, hd)                  # hd: dropped
    values = jnp.asarray(self._pieces)[tokens]                                       # [B, L, P]
    rows = jnp.broadcast_to(jnp.arange(b)[:, None, None], slot.shape)
    coeffs = jnp.zeros((b, hd), jnp.float32).at[rows, slot].set(values.astype(jnp.float32), mode="drop")
    coeffs = coeffs.reshape(b, self.horizon, self.action_dim) / self.scale
    x = jnp.einsum("kh,bkd->bhd", jnp.asarray(dct_matrix(self.horizon), jnp.float32), coeffs)
    x = jnp.where(ok[:, None, None], jnp.clip(x, -1.0, 1.0), 0.0)
    x = jnp.where(self.bins.binary & ok[:, None, None], jnp.where(x >= 0.0, 1.0, -1.0), x)
    return self.bins.unnormalize(x), ok

  def detokenize_chunk(self, tokens: jax.Array) -> jax.Array:
    """Tokens `[B, L]` -> raw actions `[B, H, D]` float32 (failures: see `decode_status`)."""
    return self.decode_status(tokens)[0]

  # ------------------------------------------------------------ codec interface
  def model_fields(self) -> dict:
    return {"num_bins": self.num_bins, "action_tokens": self.max_len}

  def host_targets(self, actions: np.ndarray) -> dict:
    return {"action_tokens": self.encode(actions)}

  def targets(self, batch, step_weights=None):
    """-> (`batch["action_tokens"] [B, L]`, weights `[B, L]`: the BPE tokens and the first end
    id). Chunk steps have no token of their own, so `step_weights` cannot apply and is ignored."""
    tokens = batch["action_tokens"]
    through_end = jnp.cumsum(tokens == self.end_id, axis=1) - (tokens == self.end_id) == 0
    return tokens, through_end.astype(jnp.float32)

  # ---------------------------------------------------------- serialization
  def to_dict(self) -> dict:
    return {"kind": self.kind, "bins": self.bins.to_dict(), "horizon": self.horizon, "scale": self.scale,
            "min_coeff": self.min_coeff, "max_coeff": self.max_coeff, "max_len": self.max_len,
            "bpe": json.loads(self.bpe_json)}

  @classmethod
  def from_dict(cls, d: dict) -> "FastTokenizer":
    missing = {"bins", "horizon", "scale", "min_coeff", "max_coeff", "max_len", "bpe"} - set(d)
    if missing:
      raise ValueError(f"FAST tokenizer dict lacks keys {sorted(missing)}")
    return cls(bins=ActionTokenizer.from_dict(d["bins"]), horizon=int(d["horizon"]), bpe_json=json.dumps(d["bpe"]),
               min_coeff=int(d["min_coeff"]), max_coeff=int(d["max_coeff"]), max_len=int(d["max_len"]),
               scale=float(d["scale"]))

  def __eq__(self, other) -> bool:
    return isinstance(other, FastTokenizer) and self.to_dict() == other.to_dict()

  __hash__ = None


def _coefficients(chunks: np.ndarray, bins: ActionTokenizer, scale: float) -> np.ndarray:
  """Raw chunks `[N, H, D]` -> `[N, H*D]` int64 rounded scaled DCT coefficients, frequency-major."""
  x = np.asarray(bins.normalize(chunks), np.float64)
  c = np.einsum("kh,nhd->nkd", dct_matrix(x.shape[1]), x)
  return np.round(c * scale).astype(np.int64).reshape(len(x), -1)
