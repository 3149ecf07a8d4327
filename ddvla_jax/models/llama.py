"""Flax Llama-2 backbone with explicit attention masks and one fixed-size KV cache.

The model is a decoder-only Llama-2 (RMSNorm, rotary embeddings with the HF
`rotate_half` convention, grouped-query attention, SwiGLU MLP, optionally tied
embeddings). Llama-3-style rotary scaling (`rope_scaling`, types "linear" and
"llama3", HF semantics) rescales the rotary frequencies; see `RopeScaling`. Unlike a plain LM it takes the attention mask from the caller
(`ddvla_jax.masking.attention_mask` builds it), because the discrete diffusion
policy needs a prefix-causal / action-bidirectional pattern (docs/design.md,
"Sequence layout and attention").

KV cache. One fixed-size buffer serves both discrete diffusion and the AR
baseline: `init_cache(config, batch, max_len)` gives per-layer k/v of shape
`[B, n_kv, max_len, head_dim]` (unrolled layers: a list of `{'k', 'v'}` dicts,
one per layer; `scan_layers=True`: one `{'k', 'v'}` dict with a leading layer
axis). A call with `cache` writes the new tokens' k/v at `cache_index` and lets
the queries attend over the whole buffer with `attn_mask: [B, S_q, max_len]`:

* prefix pass: writes slots [0, P) with a prefix-causal mask;
* each diffusion step: writes the L action slots [P, P+L) (overwriting the
  previous step's) and attends to prefix + actions, so the prefix cache is exact;
* AR: writes one slot per step with a causal mask.

Unfilled slots must be masked out by the caller. Read-only variant
(`write_cache=False`): the new tokens attend to the cache buffer followed by
themselves (`attn_mask: [B, S_q, max_len + S_q]`) and nothing is written. A
diffusion loop that closes over the prefix cache should use it: writing into
a loop-invariant buffer makes XLA copy the whole cache every step (at B=8 on
the 7B, ~1.5 GB per step), while the read-only pass never copies it.

Dtypes. `param_dtype` is the storage dtype of the params, `dtype` the compute
dtype (weights are cast at use); attention softmax and RMSNorm statistics run
in float32, and logits are returned in float32. For serving, the block kernels
may be given as `quantize.QuantizedWeight` (int8 / fp8, weight-only) in place
of arrays; `dense` applies them (ddvla_jax/quantize.py).

Logical axis names (every param is wrapped with `nn.with_logical_partitioning`
so `nn.get_partition_spec` / `nn.logical_to_mesh_sharding` work on the output
of `init`; `apply` also accepts the unboxed plain arrays):

  embed_tokens/embedding [V, d]           ('vocab', 'embed')
  layers_i/attn/q_proj [d, H, Dh]         ('embed', 'heads', 'head_dim')
  layers_i/attn/k_proj [d, KV, Dh]        ('embed', 'kv_heads', 'head_dim')
  layers_i/attn/v_proj [d, KV, Dh]        ('embed', 'kv_heads', 'head_dim')
  layers_i/attn/o_proj [H, Dh, d]         ('heads', 'head_dim', 'embed')
  layers_i/mlp/gate_proj [d, F]           ('embed', 'mlp')
  layers_i/mlp/up_proj [d, F]             ('embed', 'mlp')
  layers_i/mlp/down_proj [F, d]           ('mlp', 'embed')
  layers_i/input_norm/scale [d]           ('embed',)
  layers_i/post_attn_norm/scale [d]       ('embed',)
  norm/scale [d]                          ('embed',)
  lm_head/kernel [d, V]                   ('embed', 'vocab')   (absent when tied)

With `scan_layers=True` the per-layer params live under `layers/...` with a
leading `'layers'` axis; `stack_layer_params` / `unstack_layer_params` convert
between the two layouts (same values). With `fused_projections=True` (a
serving layout: fewer, wider matmuls at small batch) q/k/v become
`attn/qkv_proj [d, KV, H/KV + 2, Dh]` ('embed', 'kv_heads', None, 'head_dim')
and gate/up become `mlp/gate_up_proj [d, 2, F]` ('embed', None, 'mlp');
`fuse_projection_params` / `unfuse_projection_params` convert exactly.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax._config_io import check_keys
from ddvla_jax import quantize
from ddvla_jax.quantize import QuantizedWeight

Array = jax.Array

# Finite "minus infinity" for masked scores: a fully masked row becomes a
# uniform softmax instead of NaN.
_MASK_VALUE = float(np.finfo(np.float32).min)

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def _dtype_name(dtype) -> str:
  return jnp.dtype(dtype).name


ROPE_SCALING_TYPES = ("linear", "llama3")


@dataclasses.dataclass(frozen=True)
class RopeScaling:
  """Rotary frequency scaling, as HF's `rope_scaling` / `rope_parameters` dicts.

  linear: every inverse frequency is divided by `factor` (position
    interpolation).
  llama3: frequencies whose wavelength exceeds original_max_position /
    low_freq_factor are divided by `factor`, those shorter than
    original_max_position / high_freq_factor are kept, and the band between
    is blended linearly in original_max_position / wavelength (Llama 3.1).
  """
  rope_type: str
  factor: float
  low_freq_factor: float = 1.0
  high_freq_factor: float = 4.0
  original_max_position: int = 8192

  def __post_init__(self):
    if self.rope_type not in ROPE_SCALING_TYPES:
      raise ValueError(f"rope_scaling type {self.rope_type!r} is not implemented; supported: "
                       f"{ROPE_SCALING_TYPES}")
    if isinstance(self.factor, bool) or not isinstance(self.factor, (int, float)) or not self.factor > 0:
      raise ValueError(f"rope_scaling factor must be a float > 0; got {self.factor!r}")
    if self.rope_type == "llama3":
      if not 0 < self.low_freq_factor < self.high_freq_factor:
        raise ValueError("llama3 rope_scaling needs 0 < low_freq_factor < high_freq_factor; got "
                         f"{self.low_freq_factor}, {self.high_freq_factor}")
      if isinstance(self.original_max_position, bool) or not isinstance(
          self.original_max_position, (int, np.integer)) or self.original_max_position < 1:
        raise ValueError("llama3 rope_scaling original_max_position must be a positive int; got "
                         f"{self.original_max_position!r}")

  @classmethod
  def from_hf(cls, d: dict) -> "RopeScaling":
    """HF dict (`rope_type` or legacy `type`, `factor`, ...) -> RopeScaling; unknown keys refused."""
    d = dict(d)
    kind = d.pop("rope_type", None) or d.pop("type", None)
    d.pop("type", None)
    d.pop("rope_theta", None)  # transformers 5 keeps theta inside rope_parameters; read separately
    known = {"factor": "factor", "low_freq_factor": "low_freq_factor",
             "high_freq_factor": "high_freq_factor",
             "original_max_position_embeddings": "original_max_position",
             "original_max_position": "original_max_position"}
    unknown = sorted(set(d) - set(known))
    if unknown:
      raise ValueError(f"rope_scaling {kind!r} has keys {unknown} that are not implemented")
    if "factor" not in d:
      raise ValueError(f"rope_scaling {kind!r} lacks 'factor'")
    return cls(rope_type=kind, **{known[k]: v for k, v in d.items()})

  def scale_inv_freq(self, inv_freq: Array) -> Array:
    """inv_freq: [Dh/2] float32 -> scaled [Dh/2] float32."""
    if self.rope_type == "linear":
      return inv_freq / self.factor
    wavelen = 2 * np.pi / inv_freq
    low_wavelen = self.original_max_position / self.low_freq_factor    # longer: fully scaled
    high_wavelen = self.original_max_position / self.high_freq_factor  # shorter: untouched
    smooth = ((self.original_max_position / wavelen - self.low_freq_factor) /
              (self.high_freq_factor - self.low_freq_factor))
    blended = (1 - smooth) * inv_freq / self.factor + smooth * inv_freq
    return jnp.where(wavelen > low_wavelen, inv_freq / self.factor,
                     jnp.where(wavelen < high_wavelen, inv_freq, blended))


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
  """Shape and numerics of a Llama backbone (hashable, JSON-able via to_dict)."""
  vocab_size: int
  hidden_size: int
  intermediate_size: int
  num_layers: int
  num_heads: int
  num_kv_heads: int
  head_dim: Optional[int] = None  # None -> hidden_size // num_heads
  rope_theta: float = 10000.0
  rms_norm_eps: float = 1e-5
  rope_scaling: Optional[RopeScaling] = None  # also accepts the HF dict form
  tie_embeddings: bool = False
  param_dtype: Any = jnp.float32
  dtype: Any = jnp.float32  # compute dtype
  remat: bool = False
  remat_policy: Optional[str] = None  # a jax.checkpoint_policies name; None saves nothing
  scan_layers: bool = False
  fused_projections: bool = False  # serving layout: one QKV and one gate/up matmul per layer

  def __post_init__(self):
    for name in ("vocab_size", "hidden_size", "intermediate_size", "num_layers", "num_heads",
                 "num_kv_heads"):
      value = getattr(self, name)
      if not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"LlamaConfig.{name} must be a positive int; got {value!r}")
    if self.head_dim is None:
      if self.hidden_size % self.num_heads:
        raise ValueError(f"hidden_size={self.hidden_size} is not divisible by num_heads="
                         f"{self.num_heads}; pass head_dim explicitly")
      object.__setattr__(self, "head_dim", self.hidden_size // self.num_heads)
    if isinstance(self.rope_scaling, dict):
      object.__setattr__(self, "rope_scaling", RopeScaling.from_hf(self.rope_scaling))
    elif self.rope_scaling is not None and not isinstance(self.rope_scaling, RopeScaling):
      raise ValueError(f"LlamaConfig.rope_scaling must be None, a RopeScaling or its dict; got "
                       f"{self.rope_scaling!r}")
    if self.num_heads % self.num_kv_heads:
      raise ValueError(f"num_heads={self.num_heads} must be a multiple of num_kv_heads="
                       f"{self.num_kv_heads}")
    if self.remat_policy is not None and not hasattr(jax.checkpoint_policies, self.remat_policy):
      raise ValueError(f"LlamaConfig.remat_policy={self.remat_policy!r} is not a "
                       "jax.checkpoint_policies name (e.g. 'dots_with_no_batch_dims_saveable')")
    for name in ("param_dtype", "dtype"):
      value = getattr(self, name)
      if isinstance(value, str):
        if value not in _DTYPES:
          raise ValueError(f"LlamaConfig.{name}={value!r} is not one of {tuple(_DTYPES)}")
        object.__setattr__(self, name, _DTYPES[value])

  def replace(self, **changes) -> "LlamaConfig":
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict:
    """JSON-able dict (dtypes as names) for checkpoints."""
    d = dataclasses.asdict(self)
    d["param_dtype"] = _dtype_name(self.param_dtype)
    d["dtype"] = _dtype_name(self.dtype)
    # Omitted when unset, so configs saved before rope scaling existed still
    # compare equal on resume (checkpoints.identity_diff).
    if self.rope_scaling is None:
      del d["rope_scaling"]
    return d

  @classmethod
  def from_dict(cls, d: dict) -> "LlamaConfig":
    check_keys(cls, d)
    d = dict(d)
    if isinstance(d.get("rope_scaling"), dict):
      d["rope_scaling"] = RopeScaling(**d["rope_scaling"])
    return cls(**d)

  @classmethod
  def llama2_7b(cls, **overrides) -> "LlamaConfig":
    """Llama-2-7B as OpenVLA uses it: vocab 32000 padded to 32064."""
    kw = dict(vocab_size=32064, hidden_size=4096, intermediate_size=11008, num_layers=32,
              num_heads=32, num_kv_heads=32)
    kw.update(overrides)
    return cls(**kw)

  @classmethod
  def tinyllama_1b(cls, **overrides) -> "LlamaConfig":
    """TinyLlama-1.1B shape (22 layers, d 2048, FFN 5632, 32 heads / 4 KV heads)."""
    kw = dict(vocab_size=32000, hidden_size=2048, intermediate_size=5632, num_layers=22,
              num_heads=32, num_kv_heads=4)
    kw.update(overrides)
    return cls(**kw)

  @classmethod
  def tiny(cls, **overrides) -> "LlamaConfig":
    """A few-hundred-kilobyte model for CPU tests and demos."""
    kw = dict(vocab_size=512, hidden_size=64, intermediate_size=128, num_layers=2, num_heads=4,
              num_kv_heads=2)
    kw.update(overrides)
    return cls(**kw)


def llama2_7b(**overrides) -> LlamaConfig:
  return LlamaConfig.llama2_7b(**overrides)


def tinyllama_1b(**overrides) -> LlamaConfig:
  return LlamaConfig.tinyllama_1b(**overrides)


# ----------------------------------------------------------------------------- layers

def _param(module: nn.Module, name: str, shape, names, init, dtype):
  return module.param(name, nn.with_logical_partitioning(init, names), shape, dtype)


_kernel_init = nn.initializers.normal(stddev=0.02)


class RMSNorm(nn.Module):
  """RMSNorm (HF semantics): statistics in float32, scale applied in compute dtype."""
  config: LlamaConfig

  @nn.compact
  def __call__(self, x: Array) -> Array:
    c = self.config
    scale = _param(self, "scale", (x.shape[-1],), ("embed",), nn.initializers.ones,
                   c.param_dtype)
    xf = x.astype(jnp.float32)
    xf = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + c.rms_norm_eps)
    return xf.astype(c.dtype) * scale.astype(c.dtype)


def rope_inv_freq(head_dim: int, theta: float, scaling: Optional[RopeScaling] = None) -> Array:
  """[Dh/2] float32 inverse rotary frequencies theta^(-2i/Dh), optionally scaled.

  float32 throughout, as HF builds its `inv_freq` buffer; without scaling the
  values are exactly those of the unscaled model before scaling existed.
  """
  inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
  return inv_freq if scaling is None else scaling.scale_inv_freq(inv_freq)


def apply_rope(x: Array, positions: Array, theta: float,
               scaling: Optional[RopeScaling] = None) -> Array:
  """Rotary embedding, HF `rotate_half` convention, computed in float32.

  x: [B, S, N, Dh]; positions: [B, S] int; scaling: optional frequency
  scaling (`RopeScaling`). Returns x's dtype.
  """
  dh = x.shape[-1]
  inv_freq = rope_inv_freq(dh, theta, scaling)  # [Dh/2]
  angles = positions.astype(jnp.float32)[..., None] * inv_freq  # [B, S, Dh/2]
  cos = jnp.cos(angles)[:, :, None, :]
  sin = jnp.sin(angles)[:, :, None, :]
  xf = x.astype(jnp.float32)
  x1, x2 = xf[..., : dh // 2], xf[..., dh // 2:]
  out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
  return out.astype(x.dtype)


def einsum_f32(eq: str, a: Array, b: Array) -> Array:
  """Two-operand einsum with float32 accumulation and output.

  On CPU the operands are upcast instead (same values): jax 0.10's CPU runtime
  has no bf16 x bf16 -> f32 dot.
  """
  if jax.default_backend() == "cpu":
    return jnp.einsum(eq, a.astype(jnp.float32), b.astype(jnp.float32))
  return jnp.einsum(eq, a, b, preferred_element_type=jnp.float32)


def dense(eq: str, x: Array, w, dtype) -> Array:
  """`einsum(eq, x, w)` in compute `dtype`, for every block kernel. A `quantize.QuantizedWeight`
  (int8 / fp8 serving) is applied as (x @ q) * scale with float32 accumulation: a convert on the
  matmul operand and a per-channel scale on its output, both fused by XLA into the matmul, so no
  dequantized copy of the weight exists. The kernel's output axes are the output's trailing axes.
  DDVLA_DEQUANT=operand computes x @ (q * s) instead (`quantize.DEQUANT_MODES`), to compare on a GPU."""
  if isinstance(w, QuantizedWeight):
    if quantize.dequant_mode() == "operand":  # x @ (q * s): the dequantization on the operand instead
      return jnp.einsum(eq, x, (w.q.astype(jnp.float32) * w.scale).astype(dtype))
    return (einsum_f32(eq, x, w.q.astype(dtype)) * w.output_scale()).astype(dtype)
  return jnp.einsum(eq, x, w.astype(dtype))


def attend(q: Array, ks, vs, mask: Array) -> Array:
  """Masked GQA attention without repeating k/v.

  q: [B, S, H, Dh]; ks, vs: one [B, KV, T, Dh] array or a sequence of key /
  value blocks [B, KV, T_j, Dh] that act as their concatenation along T
  without copying them (the read-only cache path); mask: [B or 1, S, sum T_j]
  bool (True = attend). Scores and softmax in float32; returns q's dtype.
  """
  if not isinstance(ks, (list, tuple)):
    ks, vs = (ks,), (vs,)
  b, s, h, dh = q.shape
  kv = ks[0].shape[1]
  q = q.reshape(b, s, kv, h // kv, dh)
  scores = [einsum_f32("bskgd,bktd->bkgst", q, k) for k in ks]
  scores = scores[0] if len(scores) == 1 else jnp.concatenate(scores, axis=-1)
  scores = scores * (dh ** -0.5)
  scores = jnp.where(mask[:, None, None, :, :], scores, _MASK_VALUE)
  probs = jax.nn.softmax(scores, axis=-1)
  out, start = 0, 0
  for v in vs:
    t = v.shape[2]
    out = out + einsum_f32("bkgst,bktd->bskgd", probs[..., start:start + t].astype(v.dtype), v)
    start += t
  return out.astype(q.dtype).reshape(b, s, h, dh)


class Attention(nn.Module):
  """GQA self-attention with RoPE and an optional fixed-size KV cache."""
  config: LlamaConfig

  @nn.compact
  def __call__(self, x, positions, attn_mask, cache=None, cache_index=None):
    """cache given: write the new k/v at cache_index, or (cache_index None) read it only."""
    c = self.config
    d, h, kv, dh = c.hidden_size, c.num_heads, c.num_kv_heads, c.head_dim
    x = x.astype(c.dtype)
    if c.fused_projections:
      g = h // kv
      wqkv = _param(self, "qkv_proj", (d, kv, g + 2, dh), ("embed", "kv_heads", None, "head_dim"),
                    _kernel_init, c.param_dtype)
      qkv = dense("bsd,dngk->bsngk", x, wqkv, c.dtype)  # [B, S, KV, G + 2, Dh]
      b, s = x.shape[:2]
      q = qkv[:, :, :, :g].reshape(b, s, h, dh)  # q head n * G + j belongs to kv head n
      k, v = qkv[:, :, :, g], qkv[:, :, :, g + 1]
    else:
      wq = _param(self, "q_proj", (d, h, dh), ("embed", "heads", "head_dim"), _kernel_init,
                  c.param_dtype)
      wk = _param(self, "k_proj", (d, kv, dh), ("embed", "kv_heads", "head_dim"), _kernel_init,
                  c.param_dtype)
      wv = _param(self, "v_proj", (d, kv, dh), ("embed", "kv_heads", "head_dim"), _kernel_init,
                  c.param_dtype)
      q = dense("bsd,dhk->bshk", x, wq, c.dtype)
      k = dense("bsd,dhk->bshk", x, wk, c.dtype)
      v = dense("bsd,dhk->bshk", x, wv, c.dtype)
    wo = _param(self, "o_proj", (h, dh, d), ("heads", "head_dim", "embed"), _kernel_init,
                c.param_dtype)
    q = apply_rope(q, positions, c.rope_theta, c.rope_scaling)
    # k/v in the cache layout [B, KV, S, Dh]: the attention dots then have their
    # batch dims (B, KV) major-most, so the cache is never transposed per pass.
    k = apply_rope(k, positions, c.rope_theta, c.rope_scaling).transpose(0, 2, 1, 3)
    v = v.transpose(0, 2, 1, 3)
    new_cache = None
    if cache is None:
      out = attend(q, k, v, attn_mask)
    elif cache_index is not None:
      idx = jnp.asarray(cache_index, jnp.int32)
      zero = jnp.zeros((), jnp.int32)
      ck = jax.lax.dynamic_update_slice(cache["k"], k.astype(cache["k"].dtype),
                                        (zero, zero, idx, zero))
      cv = jax.lax.dynamic_update_slice(cache["v"], v.astype(cache["v"].dtype),
                                        (zero, zero, idx, zero))
      new_cache = {"k": ck, "v": cv}
      out = attend(q, ck.astype(c.dtype), cv.astype(c.dtype), attn_mask)
    else:  # read-only cache: keys are [cache slots, new tokens]; nothing is copied
      out = attend(q, (cache["k"].astype(c.dtype), k), (cache["v"].astype(c.dtype), v), attn_mask)
    out = dense("bshk,hkd->bsd", out, wo, c.dtype)
    return out, new_cache


class MLP(nn.Module):
  """SwiGLU feed-forward: down(silu(gate(x)) * up(x))."""
  config: LlamaConfig

  @nn.compact
  def __call__(self, x):
    c = self.config
    d, f = c.hidden_size, c.intermediate_size
    x = x.astype(c.dtype)
    if c.fused_projections:
      wgu = _param(self, "gate_up_proj", (d, 2, f), ("embed", None, "mlp"), _kernel_init,
                   c.param_dtype)
      gu = dense("bsd,dtf->bstf", x, wgu, c.dtype)
      g, u = gu[:, :, 0], gu[:, :, 1]
    else:
      wg = _param(self, "gate_proj", (d, f), ("embed", "mlp"), _kernel_init, c.param_dtype)
      wu = _param(self, "up_proj", (d, f), ("embed", "mlp"), _kernel_init, c.param_dtype)
      g = dense("bsd,df->bsf", x, wg, c.dtype)
      u = dense("bsd,df->bsf", x, wu, c.dtype)
    wd = _param(self, "down_proj", (f, d), ("mlp", "embed"), _kernel_init, c.param_dtype)
    return dense("bsf,fd->bsd", nn.silu(g) * u, wd, c.dtype)


class Block(nn.Module):
  """Pre-norm decoder block. Returns (x, new_layer_cache) so it can be scanned."""
  config: LlamaConfig

  @nn.compact
  def __call__(self, x, positions, attn_mask, cache=None, cache_index=None):
    h, new_cache = Attention(self.config, name="attn")(
        RMSNorm(self.config, name="input_norm")(x), positions, attn_mask, cache, cache_index)
    x = x + h
    x = x + MLP(self.config, name="mlp")(RMSNorm(self.config, name="post_attn_norm")(x))
    return x, new_cache


class _Kernel(nn.Module):
  """Holds one logically partitioned parameter (embedding table or LM head)."""
  shape: tuple
  names: tuple
  param_name: str
  dtype: Any

  @nn.compact
  def __call__(self):
    return _param(self, self.param_name, self.shape, self.names, _kernel_init, self.dtype)


# ----------------------------------------------------------------------------- model

class Llama(nn.Module):
  """Llama-2 decoder. See the module docstring for params, cache and masks.

  `__call__` returns `(hidden [B, S, d] after the final norm, logits [B, S, V]
  float32 or None, new_cache)`. `embed(ids)` and `logits(hidden)` are exposed
  for `apply(..., method=...)` and for parent modules (the VLA).
  """
  config: LlamaConfig

  def setup(self):
    c = self.config
    self.embed_tokens = _Kernel((c.vocab_size, c.hidden_size), ("vocab", "embed"), "embedding",
                                c.param_dtype)
    block = Block
    if c.remat:
      policy = None if c.remat_policy is None else getattr(jax.checkpoint_policies, c.remat_policy)
      block = nn.remat(block, prevent_cse=not c.scan_layers, policy=policy)
    if c.scan_layers:
      self.layers = nn.scan(
          block, variable_axes={"params": 0}, split_rngs={"params": True},
          in_axes=(nn.broadcast, nn.broadcast, 0, nn.broadcast), length=c.num_layers,
          metadata_params={nn.PARTITION_NAME: "layers"})(c)
    else:
      self.layers = [block(c) for _ in range(c.num_layers)]
    self.norm = RMSNorm(c)
    if not c.tie_embeddings:
      self.lm_head = _Kernel((c.hidden_size, c.vocab_size), ("embed", "vocab"), "kernel",
                             c.param_dtype)

  def embed(self, ids: Array) -> Array:
    """ids: [B, S] int -> embeddings [B, S, d] in compute dtype."""
    table = self.embed_tokens()
    return jnp.take(table, ids, axis=0).astype(self.config.dtype)

  def logits(self, hidden: Array) -> Array:
    """hidden: [B, S, d] (after the final norm) -> float32 logits [B, S, V]."""
    c = self.config
    if c.tie_embeddings:
      w = self.embed_tokens().astype(c.dtype)
      return einsum_f32("bsd,vd->bsv", hidden.astype(c.dtype), w)
    w = self.lm_head().astype(c.dtype)
    return einsum_f32("bsd,dv->bsv", hidden.astype(c.dtype), w)

  def __call__(self, input_ids=None, *, inputs_embeds=None, positions, attn_mask, cache=None,
               cache_index=None, write_cache=True, return_logits=True):
    """Forward pass.

    Args:
      input_ids: [B, S] int, or inputs_embeds: [B, S, d] (exactly one).
      positions: [B, S] int32 RoPE positions.
      attn_mask: [B or 1, S, S_kv] bool, True = may attend. S_kv = S without a
        cache, max_len with a written cache, max_len + S with a read-only one.
      cache: from `init_cache` (or a previous call).
      cache_index: scalar int32 slot of the first new token (write mode).
      write_cache: False = read-only cache: the new tokens attend to the cache
        slots followed by themselves, nothing is written, and the cache is
        returned as given. Diffusion action passes use this so the loop never
        copies the (loop-invariant) prefix cache.
      return_logits: False skips the LM head (logits None).
    Returns:
      (hidden [B, S, d] after the final norm, logits [B, S, V] float32 or
      None, new cache or None).
    """
    c = self.config
    if (input_ids is None) == (inputs_embeds is None):
      raise ValueError("pass exactly one of input_ids [B, S] or inputs_embeds [B, S, d]; got "
                       f"input_ids={_shape(input_ids)}, inputs_embeds={_shape(inputs_embeds)}")
    if input_ids is not None:
      if input_ids.ndim != 2 or not jnp.issubdtype(input_ids.dtype, jnp.integer):
        raise ValueError(f"input_ids must be [B, S] int; got {input_ids.shape} {input_ids.dtype}")
      x = self.embed(input_ids)
    else:
      if inputs_embeds.ndim != 3 or inputs_embeds.shape[-1] != c.hidden_size:
        raise ValueError(f"inputs_embeds must be [B, S, {c.hidden_size}]; got "
                         f"{inputs_embeds.shape}")
      x = inputs_embeds.astype(c.dtype)
    b, s = x.shape[:2]
    if tuple(positions.shape) != (b, s):
      raise ValueError(f"positions must be [B, S] = {(b, s)}; got {tuple(positions.shape)}")
    s_kv = s
    if cache is not None:
      s_kv = _cache_len(cache, c)
      if not write_cache:
        s_kv, cache_index = s_kv + s, None  # layers read-only when cache_index is None
      elif cache_index is None:
        raise ValueError("cache_index (scalar int32 write position) is required with cache "
                         "unless write_cache=False")
      elif s > s_kv:
        raise ValueError(f"{s} new tokens do not fit a cache of max_len {s_kv}")
    if (attn_mask.ndim != 3 or attn_mask.shape[0] not in (1, b) or
        tuple(attn_mask.shape[1:]) != (s, s_kv)):
      raise ValueError(f"attn_mask must be [B, S_q, S_kv] = [{b}, {s}, {s_kv}] bool (S_kv = S "
                       "without a cache, max_len with a written cache, max_len + S with a "
                       f"read-only one); got {tuple(attn_mask.shape)}")
    attn_mask = attn_mask.astype(bool)

    if c.scan_layers:
      x, new_cache = self.layers(x, positions, attn_mask, cache, cache_index)
    else:
      new_cache = [] if cache is not None else None
      for i, layer in enumerate(self.layers):
        x, layer_cache = layer(x, positions, attn_mask, None if cache is None else cache[i],
                               cache_index)
        if cache is not None:
          new_cache.append(layer_cache)
    if cache is not None and not write_cache:
      new_cache = cache
    hidden = self.norm(x)
    logits = None
    if return_logits or self.is_initializing():  # always create lm_head params at init
      logits = self.logits(hidden)
    if not return_logits:
      logits = None
    return hidden, logits, new_cache


def _shape(x):
  return None if x is None else tuple(x.shape)


def _cache_len(cache, config: LlamaConfig) -> int:
  if config.scan_layers:
    if not isinstance(cache, dict) or cache["k"].ndim != 5:
      raise ValueError("with scan_layers the cache must be {'k', 'v'} of shape "
                       "[num_layers, B, n_kv, max_len, head_dim] (use init_cache)")
    return cache["k"].shape[3]
  if not isinstance(cache, (list, tuple)) or len(cache) != config.num_layers:
    raise ValueError(f"the cache must be a list of {config.num_layers} per-layer {{'k', 'v'}} "
                     "dicts (use init_cache)")
  return cache[0]["k"].shape[2]


def init_cache(config: LlamaConfig, batch: int, max_len: int, dtype=None):
  """Zero KV cache: per layer k, v [B, n_kv, max_len, head_dim] (dtype default: compute dtype).

  Unrolled layers: a list of `{'k', 'v'}` dicts; scan_layers: one dict with a
  leading `num_layers` axis.
  """
  dtype = config.dtype if dtype is None else dtype
  shape = (batch, config.num_kv_heads, max_len, config.head_dim)
  if config.scan_layers:
    shape = (config.num_layers,) + shape
    return {"k": jnp.zeros(shape, dtype), "v": jnp.zeros(shape, dtype)}
  return [{"k": jnp.zeros(shape, dtype), "v": jnp.zeros(shape, dtype)}
          for _ in range(config.num_layers)]


# ----------------------------------------------------------------------------- layouts

def _stack(leaves):
  xp = np if all(isinstance(x, np.ndarray) for x in leaves) else jnp
  return xp.stack(leaves)


def stack_layer_params(params: dict, num_layers: int) -> dict:
  """Unrolled params (`layers_0` .. `layers_{N-1}`) -> scanned layout (`layers`, leading axis).

  Works on plain (unboxed) arrays; numpy inputs stay numpy.
  """
  params = dict(params)
  missing = [f"layers_{i}" for i in range(num_layers) if f"layers_{i}" not in params]
  if missing:
    raise ValueError(f"stack_layer_params: missing {missing}; got keys {sorted(params)}")
  per_layer = [params.pop(f"layers_{i}") for i in range(num_layers)]
  params["layers"] = jax.tree.map(lambda *xs: _stack(xs), *per_layer)
  return params


def unstack_layer_params(params: dict) -> dict:
  """Scanned layout (`layers` with a leading axis) -> unrolled (`layers_0` ..)."""
  params = dict(params)
  if "layers" not in params:
    raise ValueError(f"unstack_layer_params: no 'layers' entry; got keys {sorted(params)}")
  stacked = params.pop("layers")
  n = jax.tree.leaves(stacked)[0].shape[0]
  for i in range(n):
    params[f"layers_{i}"] = jax.tree.map(lambda x: x[i], stacked)
  return params


def _xp(*arrays):
  return np if all(isinstance(x, np.ndarray) for x in arrays) else jnp


def fuse_projection_params(params: dict, config: LlamaConfig) -> dict:
  """Separate q/k/v and gate/up kernels -> the `fused_projections=True` layout.

  qkv_proj [d, KV, G + 2, Dh] holds, per KV head n, its G query heads
  (q head n * G + j), then k_n, then v_n (G = H / KV), so sharding the
  'kv_heads' axis still splits q, k and v consistently; gate_up_proj
  [d, 2, F] stacks gate and up. Works on either layer layout (a leading
  'layers' axis is carried along); numpy inputs stay numpy.
  """
  c = config
  g = c.num_heads // c.num_kv_heads

  def fuse(layer):
    attn, mlp = dict(layer["attn"]), dict(layer["mlp"])
    q, k, v = attn.pop("q_proj"), attn.pop("k_proj"), attn.pop("v_proj")
    xp = _xp(q, k, v)
    q = q.reshape(q.shape[:-2] + (c.num_kv_heads, g, c.head_dim))
    attn["qkv_proj"] = xp.concatenate([q, k[..., None, :], v[..., None, :]], axis=-2)
    gate, up = mlp.pop("gate_proj"), mlp.pop("up_proj")
    mlp["gate_up_proj"] = _xp(gate, up).stack([gate, up], axis=-2)
    return dict(layer, attn=attn, mlp=mlp)

  return {k: fuse(v) if k.startswith("layers") else v for k, v in params.items()}


def unfuse_projection_params(params: dict, config: LlamaConfig) -> dict:
  """Inverse of `fuse_projection_params` (exact)."""
  c = config
  g = c.num_heads // c.num_kv_heads

  def unfuse(layer):
    attn, mlp = dict(layer["attn"]), dict(layer["mlp"])
    qkv = attn.pop("qkv_proj")
    attn["q_proj"] = qkv[..., :g, :].reshape(qkv.shape[:-3] + (c.num_heads, c.head_dim))
    attn["k_proj"], attn["v_proj"] = qkv[..., g, :], qkv[..., g + 1, :]
    gu = mlp.pop("gate_up_proj")
    mlp["gate_proj"], mlp["up_proj"] = gu[..., 0, :], gu[..., 1, :]
    return dict(layer, attn=attn, mlp=mlp)

  return {k: unfuse(v) if k.startswith("layers") else v for k, v in params.items()}
