"""Weight-only quantization of the Llama linear layers for serving (`DecodeConfig.weights`).

Formats (`WEIGHT_FORMATS`):
  native  the params as stored (default; nothing changes)
  bf16    the Llama block kernels cast to bfloat16 once at load (no per-pass cast of fp32 weights)
  int8    symmetric per-output-channel int8: q = round(w / s), s = max|w| / 127 over the input axes
  fp8     float8_e4m3fn with a per-output-channel scale s = max|w| / 448 (e4m3's largest finite value)

Which weights: the q/k/v/o (or fused qkv) and gate/up/down (or fused gate_up)
kernels of every Llama block, i.e. all but ~0.1% of the bytes an LLM pass
reads at 7B. The embedding table (gathered, not read in full), the LM head, the
action head and the vision towers stay as stored.

A quantized kernel is a `QuantizedWeight` pytree (q: int8 / fp8 of the
kernel's shape; scale: float32 of the kernel's shape with its input axes set
to 1) in the place of the array, so the param tree keeps its structure and
the model keeps its code: `models/llama.py` multiplies through `llama.dense`, which
computes (x @ q) * s with float32 accumulation, i.e. the dequantization is a
convert on the matmul operand plus a per-channel scale on its output, which
XLA fuses into the matmul (no dequantized copy of the weight is materialized).

Input axes per kernel (the einsum's contracting axes, all leading):
q/k/v_proj [d, H, Dh], qkv_proj [d, KV, G+2, Dh], gate/up_proj [d, F],
gate_up_proj [d, 2, F], down_proj [F, d]: 1; o_proj [H, Dh, d]: 2. Stacked
layers (`scan_layers`, a leading layer axis) keep one scale per layer.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp

WEIGHT_FORMATS = ("native", "bf16", "int8", "fp8")
# Where `llama.dense` applies the scale: "output" computes (x @ q) * s (float32 accumulation, the scale
# on the matmul's output); "operand" computes x @ (q * s) (the dequantization on the matmul's operand).
# Both are the same math; which one XLA fuses better on a GPU is measured, not assumed, so the
# environment variable DDVLA_DEQUANT picks it at trace time (benchmark reports record it).
DEQUANT_MODES = ("output", "operand")
QUANTIZED = {"int8": (jnp.int8, 127.0), "fp8": (jnp.float8_e4m3fn, 448.0)}  # storage dtype, largest value
# Llama block kernel name -> number of leading input (contracting) axes.
KERNEL_INPUT_AXES = {"q_proj": 1, "k_proj": 1, "v_proj": 1, "qkv_proj": 1, "o_proj": 2,
                     "gate_proj": 1, "up_proj": 1, "gate_up_proj": 1, "down_proj": 1}


@functools.partial(jax.tree_util.register_dataclass, data_fields=["q", "scale"], meta_fields=["input_axes"])
@dataclasses.dataclass(frozen=True)
class QuantizedWeight:
  """A kernel as q [shape] (int8 / float8_e4m3fn) x scale [shape with the input axes 1] (float32).

  `input_axes` (static) counts the kernel's leading input axes (without a
  stacked layer axis); `shape` / `dtype` are q's, so shape checks see the
  kernel's shape. `astype` dequantizes (for code that wants the full weight).
  """
  q: jax.Array
  scale: jax.Array
  input_axes: int = 1

  @property
  def shape(self):
    return self.q.shape

  @property
  def dtype(self):
    return self.q.dtype

  @property
  def format(self) -> str:
    return "int8" if self.q.dtype == jnp.int8 else "fp8"

  def astype(self, dtype) -> jax.Array:
    return (self.q.astype(jnp.float32) * self.scale).astype(dtype)

  def output_scale(self) -> jax.Array:
    """float32 scale over one layer's kernel output axes (the trailing axes of x @ w): inside the
    model, where nn.scan has already sliced a stacked layer axis away."""
    return self.scale.reshape(self.scale.shape[self.input_axes:])


def dequant_mode() -> str:
  mode = os.environ.get("DDVLA_DEQUANT", "output")
  if mode not in DEQUANT_MODES:
    raise ValueError(f"DDVLA_DEQUANT={mode!r} is not one of {DEQUANT_MODES}")
  return mode


def check_format(weights: str) -> None:
  if weights not in WEIGHT_FORMATS:
    raise ValueError(f"weights={weights!r} is not one of {WEIGHT_FORMATS}")


@functools.partial(jax.jit, static_argnames=("fmt", "axes"))
def _quantize(w: jax.Array, fmt: str, axes: tuple):
  dtype, qmax = QUANTIZED[fmt]
  w = w.astype(jnp.float32)
  amax = jnp.max(jnp.abs(w), axis=axes, keepdims=True)
  scale = jnp.where(amax > 0, amax / qmax, 1.0)
  x = w / scale
  if fmt == "int8":
    x = jnp.clip(jnp.round(x), -qmax, qmax)
  return x.astype(dtype), scale


def quantize(w: jax.Array, fmt: str, input_axes: int = 1, stacked: bool = False) -> QuantizedWeight:
  """One kernel -> `QuantizedWeight` (`fmt` int8 or fp8); `stacked`: w has a leading layer axis."""
  if fmt not in QUANTIZED:
    raise ValueError(f"quantize: fmt={fmt!r} is not one of {tuple(QUANTIZED)}")
  offset = int(stacked)
  q, scale = _quantize(w, fmt, tuple(range(offset, offset + input_axes)))
  return QuantizedWeight(q, scale, input_axes)


def _convert(leaf: Any, fmt: str, input_axes: int, stacked: bool, where: str) -> Any:
  if isinstance(leaf, QuantizedWeight):
    if leaf.format != fmt:
      raise ValueError(f"{where} is already {leaf.format}-quantized; serving it as {fmt} needs the "
                       "unquantized params (rebuild the policy from the checkpoint)")
    return leaf
  if fmt == "bf16":
    return leaf.astype(jnp.bfloat16)
  return quantize(leaf, fmt, input_axes, stacked)


def llama_params(params: dict, weights: str) -> dict:
  """A Llama param dict (plain arrays: `embed_tokens`, `layers_i` or `layers`, ...) with its block
  kernels in format `weights`; idempotent (kernels already in that format are kept)."""
  check_format(weights)
  if weights == "native":
    return params
  out = dict(params)
  for key, layer in params.items():
    if not key.startswith("layers"):
      continue
    stacked = key == "layers"
    new_layer = {}
    for part, sub in layer.items():  # attn / mlp / norms
      if isinstance(sub, dict):
        sub = {name: _convert(v, weights, KERNEL_INPUT_AXES[name], stacked, f"{key}/{part}/{name}")
               if name in KERNEL_INPUT_AXES else v for name, v in sub.items()}
      new_layer[part] = sub
    out[key] = new_layer
  return out


def serving_params(params: dict, weights: str) -> dict:
  """VLA params (plain arrays) with the LLM's block kernels in format `weights` (module docstring)."""
  check_format(weights)
  if weights == "native" or "llm" not in params:
    return params
  return dict(params, llm=llama_params(params["llm"], weights))
