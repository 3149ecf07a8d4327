"""HF Llama state dict <-> `ddvla_jax.models.llama.Llama` params.

Key map (`P` = optional name prefix, e.g. `'language_model.'` inside an OpenVLA
checkpoint; `L` = `P model.layers.{i}.`; HF Linear weights are `[out, in]`,
ours `[in, ...out]`):

  P model.embed_tokens.weight [V, d]         -> embed_tokens/embedding [V, d]
  L self_attn.q_proj.weight [H*Dh, d]        -> layers_{i}/attn/q_proj [d, H, Dh]   (T, reshape)
  L self_attn.k_proj.weight [KV*Dh, d]       -> layers_{i}/attn/k_proj [d, KV, Dh]  (T, reshape)
  L self_attn.v_proj.weight [KV*Dh, d]       -> layers_{i}/attn/v_proj [d, KV, Dh]  (T, reshape)
  L self_attn.o_proj.weight [d, H*Dh]        -> layers_{i}/attn/o_proj [H, Dh, d]   (T, reshape)
  L mlp.gate_proj.weight [F, d]              -> layers_{i}/mlp/gate_proj [d, F]     (T)
  L mlp.up_proj.weight [F, d]                -> layers_{i}/mlp/up_proj [d, F]       (T)
  L mlp.down_proj.weight [d, F]              -> layers_{i}/mlp/down_proj [F, d]     (T)
  L input_layernorm.weight [d]               -> layers_{i}/input_norm/scale [d]
  L post_attention_layernorm.weight [d]      -> layers_{i}/post_attn_norm/scale [d]
  P model.norm.weight [d]                    -> norm/scale [d]
  P lm_head.weight [V, d]                    -> lm_head/kernel [d, V]  (T; ignored when tied)

HF's q/k weights are already permuted for the `rotate_half` RoPE convention
that our model uses, so no head permutation is needed. Legacy
`rotary_emb.inv_freq` buffers are ignored. With `config.scan_layers` the
per-layer params are stacked under `layers/` (see `stack_layer_params`); with
`config.fused_projections` q/k/v and gate/up are fused (see
`fuse_projection_params`). `params_to_hf` accepts every layout.

config.json. `config_from_hf` reads an HF Llama config (transformers 4.x
`rope_theta` + `rope_scaling`, or 5.x `rope_parameters`) into a `LlamaConfig`
and refuses, in one line naming them, the features this model does not
implement (other rope types, attention/MLP biases, non-SiLU activations,
partial rotary, sliding windows, non-Llama model types): tensors alone would
load and give wrong logits. `load_hf_llama` checks the config.json beside the
weights against the config it is given (`check_hf_config`).
"""
from __future__ import annotations

import json
import os
from typing import Any, Dict, Mapping, Optional

import numpy as np

from ddvla_jax.models.llama import (ROPE_SCALING_TYPES, LlamaConfig, RopeScaling,
                                    fuse_projection_params, stack_layer_params,
                                    unfuse_projection_params, unstack_layer_params)
from ddvla_jax.weights import common

_IGNORED_SUFFIXES = ("rotary_emb.inv_freq",)

# HF key -> LlamaConfig field, with transformers' LlamaConfig defaults (used
# when a key is absent from a full config.json).
_HF_FIELDS = {
    "vocab_size": ("vocab_size", 32000), "hidden_size": ("hidden_size", 4096),
    "intermediate_size": ("intermediate_size", 11008),
    "num_hidden_layers": ("num_layers", 32), "num_attention_heads": ("num_heads", 32),
    "num_key_value_heads": ("num_kv_heads", None), "head_dim": ("head_dim", None),
    "rms_norm_eps": ("rms_norm_eps", 1e-6), "tie_word_embeddings": ("tie_embeddings", False),
}


def _hf_rope(hf: Mapping[str, Any]):
  """(rope_theta or None, RopeScaling or None, refusal or None) from either config generation."""
  params = hf.get("rope_parameters") or {}
  if isinstance(params, Mapping) and params and not ("rope_type" in params or "type" in params
                                                      or "rope_theta" in params):
    return None, None, "per-layer rope_parameters are not implemented"
  theta = params.get("rope_theta", hf.get("rope_theta"))
  scaling = hf.get("rope_scaling") or {k: v for k, v in params.items() if k != "rope_theta"}
  kind = (scaling or {}).get("rope_type") or (scaling or {}).get("type")
  if not scaling or kind in (None, "default"):
    return theta, None, None
  if kind not in ROPE_SCALING_TYPES:
    return theta, None, (f"rope_scaling type {kind!r} is not implemented (supported: "
                         f"{', '.join(ROPE_SCALING_TYPES)})")
  if kind == "llama3" and "original_max_position_embeddings" not in scaling and \
      "max_position_embeddings" in hf:  # transformers' fallback for the pretraining context
    scaling = {**scaling, "original_max_position_embeddings": hf["max_position_embeddings"]}
  try:
    return theta, RopeScaling.from_hf(scaling), None
  except ValueError as e:
    return theta, None, str(e)


def unsupported_hf_features(hf: Mapping[str, Any]) -> list:
  """The features an HF config asks for that `Llama` does not implement (empty: none)."""
  problems = []
  model_type = hf.get("model_type", "llama")
  if model_type != "llama":
    problems.append(f"model_type {model_type!r} is not 'llama'")
  act = hf.get("hidden_act", "silu")
  if act not in ("silu", "swish"):
    problems.append(f"hidden_act {act!r} is not implemented (only silu)")
  for key in ("attention_bias", "mlp_bias"):
    if hf.get(key):
      problems.append(f"{key}=True is not implemented")
  if hf.get("partial_rotary_factor", 1.0) != 1.0:
    problems.append(f"partial_rotary_factor={hf['partial_rotary_factor']} is not implemented")
  if hf.get("sliding_window") is not None:
    problems.append(f"sliding_window={hf['sliding_window']} is not implemented")
  problem = _hf_rope(hf)[2]
  if problem:
    problems.append(problem)
  return problems


def config_from_hf(hf: Mapping[str, Any], **overrides) -> LlamaConfig:
  """HF Llama config.json dict -> `LlamaConfig` (overrides: e.g. dtype, scan_layers).

  Raises `WeightImportError` (one line) naming every feature we do not implement.
  """
  problems = unsupported_hf_features(hf)
  if problems:
    raise common.WeightImportError("unsupported Llama config: " + "; ".join(problems))
  kw = {field: hf.get(key, default) for key, (field, default) in _HF_FIELDS.items()}
  if kw["num_kv_heads"] is None:
    kw["num_kv_heads"] = kw["num_heads"]
  theta, scaling, _ = _hf_rope(hf)
  kw.update(rope_theta=10000.0 if theta is None else float(theta), rope_scaling=scaling)
  kw.update(overrides)
  return LlamaConfig(**kw)


def check_hf_config(hf: Mapping[str, Any], config: LlamaConfig, what: str = "config.json") -> None:
  """Refuse unsupported features, then any disagreement between `hf` and `config`.

  Only keys present in `hf` are compared (OpenVLA's `text_config` is partial).
  Raises one `WeightImportError` (one line) naming the fields.
  """
  problems = unsupported_hf_features(hf)
  if problems:
    raise common.WeightImportError(f"{what}: unsupported Llama config: " + "; ".join(problems))
  diffs = []
  for key, (field, _) in _HF_FIELDS.items():
    if hf.get(key) is not None and hf[key] != getattr(config, field):
      diffs.append(f"{key}={hf[key]!r} vs {field}={getattr(config, field)!r}")
  theta, scaling, _ = _hf_rope(hf)
  if theta is not None and float(theta) != config.rope_theta:
    diffs.append(f"rope_theta={theta!r} vs rope_theta={config.rope_theta!r}")
  if ("rope_scaling" in hf or "rope_parameters" in hf) and scaling != config.rope_scaling:
    diffs.append(f"rope scaling {scaling} vs rope_scaling={config.rope_scaling}")
  if diffs:
    raise common.WeightImportError(f"{what} disagrees with the LlamaConfig: " + "; ".join(diffs))


def _find_config_json(path: str, prefix: str) -> Optional[Dict[str, Any]]:
  """The Llama section of the config.json beside `path` (file or dir), or None."""
  directory = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
  try:
    with open(os.path.join(directory, "config.json")) as f:
      hf = json.load(f)
  except FileNotFoundError:
    return None
  if "num_hidden_layers" in hf:        # a bare LM config: must describe a Llama
    return hf
  text = hf.get("text_config")         # a VLA's config: its LM part, when it says Llama
  if prefix and isinstance(text, Mapping) and text.get("model_type", "llama") == "llama":
    return dict(text)
  return None


def hf_llama_config(path: str, **overrides) -> LlamaConfig:
  """`LlamaConfig` from the config.json beside an HF Llama checkpoint (file or dir)."""
  hf = _find_config_json(path, prefix="")
  if hf is None:
    raise FileNotFoundError(f"hf_llama_config: no Llama config.json beside {path!r}")
  return config_from_hf(hf, **overrides)


def hf_shapes(config: LlamaConfig, prefix: str = "") -> Dict[str, tuple]:
  """Expected HF state-dict names and shapes for `config` (lm_head included even if tied)."""
  c = config
  d, f, v = c.hidden_size, c.intermediate_size, c.vocab_size
  hq, hkv = c.num_heads * c.head_dim, c.num_kv_heads * c.head_dim
  shapes = {f"{prefix}model.embed_tokens.weight": (v, d), f"{prefix}model.norm.weight": (d,),
            f"{prefix}lm_head.weight": (v, d)}
  for i in range(c.num_layers):
    p = f"{prefix}model.layers.{i}."
    shapes.update({
        p + "self_attn.q_proj.weight": (hq, d), p + "self_attn.k_proj.weight": (hkv, d),
        p + "self_attn.v_proj.weight": (hkv, d), p + "self_attn.o_proj.weight": (d, hq),
        p + "mlp.gate_proj.weight": (f, d), p + "mlp.up_proj.weight": (f, d),
        p + "mlp.down_proj.weight": (d, f), p + "input_layernorm.weight": (d,),
        p + "post_attention_layernorm.weight": (d,)})
  return shapes


def hf_to_params(state_dict: Mapping[str, np.ndarray], config: LlamaConfig,
                 prefix: str = "") -> dict:
  """HF Llama state dict (numpy arrays) -> our nested params (numpy, source dtype).

  Only names starting with `prefix` are considered (others belong to other
  converters). Raises one `WeightImportError` listing all missing, unexpected
  and mis-shaped HF names.
  """
  c = config
  sd = {k: v for k, v in state_dict.items()
        if k.startswith(prefix) and not k.endswith(_IGNORED_SUFFIXES)}
  expected = hf_shapes(c, prefix)
  lm_head = f"{prefix}lm_head.weight"
  common.check_keys(expected, {k: tuple(np.shape(v)) for k, v in sd.items()},
                    what="HF Llama state dict",
                    optional=[lm_head] if c.tie_embeddings else [])
  d, h, kv, dh = c.hidden_size, c.num_heads, c.num_kv_heads, c.head_dim
  a = lambda name: np.asarray(sd[prefix + name])  # noqa: E731
  flat = {"embed_tokens/embedding": a("model.embed_tokens.weight"),
          "norm/scale": a("model.norm.weight")}
  if not c.tie_embeddings:
    flat["lm_head/kernel"] = a("lm_head.weight").T
  for i in range(c.num_layers):
    p, o = f"model.layers.{i}.", f"layers_{i}/"
    flat[o + "attn/q_proj"] = a(p + "self_attn.q_proj.weight").T.reshape(d, h, dh)
    flat[o + "attn/k_proj"] = a(p + "self_attn.k_proj.weight").T.reshape(d, kv, dh)
    flat[o + "attn/v_proj"] = a(p + "self_attn.v_proj.weight").T.reshape(d, kv, dh)
    flat[o + "attn/o_proj"] = a(p + "self_attn.o_proj.weight").T.reshape(h, dh, d)
    flat[o + "mlp/gate_proj"] = a(p + "mlp.gate_proj.weight").T
    flat[o + "mlp/up_proj"] = a(p + "mlp.up_proj.weight").T
    flat[o + "mlp/down_proj"] = a(p + "mlp.down_proj.weight").T
    flat[o + "input_norm/scale"] = a(p + "input_layernorm.weight")
    flat[o + "post_attn_norm/scale"] = a(p + "post_attention_layernorm.weight")
  params = common.unflatten(flat)
  if c.fused_projections:
    params = fuse_projection_params(params, c)
  if c.scan_layers:
    params = stack_layer_params(params, c.num_layers)
  return params


def params_to_hf(params: Mapping, config: LlamaConfig, prefix: str = "") -> Dict[str, np.ndarray]:
  """Our params (plain or boxed arrays, either layer layout) -> HF state dict (numpy)."""
  c = config
  params = common.unflatten(common.flatten(params))
  if "layers" in params:
    params = unstack_layer_params(params)
  if "qkv_proj" in params["layers_0"]["attn"]:
    params = unfuse_projection_params(params, c)
  flat = {k: np.asarray(v) for k, v in common.flatten(params).items()}
  d, hq, hkv = c.hidden_size, c.num_heads * c.head_dim, c.num_kv_heads * c.head_dim
  sd = {f"{prefix}model.embed_tokens.weight": flat["embed_tokens/embedding"],
        f"{prefix}model.norm.weight": flat["norm/scale"]}
  if not c.tie_embeddings:
    sd[f"{prefix}lm_head.weight"] = flat["lm_head/kernel"].T
  for i in range(c.num_layers):
    p, o = f"{prefix}model.layers.{i}.", f"layers_{i}/"
    sd[p + "self_attn.q_proj.weight"] = flat[o + "attn/q_proj"].reshape(d, hq).T
    sd[p + "self_attn.k_proj.weight"] = flat[o + "attn/k_proj"].reshape(d, hkv).T
    sd[p + "self_attn.v_proj.weight"] = flat[o + "attn/v_proj"].reshape(d, hkv).T
    sd[p + "self_attn.o_proj.weight"] = flat[o + "attn/o_proj"].reshape(hq, d).T
    sd[p + "mlp.gate_proj.weight"] = flat[o + "mlp/gate_proj"].T
    sd[p + "mlp.up_proj.weight"] = flat[o + "mlp/up_proj"].T
    sd[p + "mlp.down_proj.weight"] = flat[o + "mlp/down_proj"].T
    sd[p + "input_layernorm.weight"] = flat[o + "input_norm/scale"]
    sd[p + "post_attention_layernorm.weight"] = flat[o + "post_attn_norm/scale"]
  return {k: np.ascontiguousarray(v) for k, v in sd.items()}


def param_template(config: LlamaConfig) -> dict:
  """Abstract params (`jax.ShapeDtypeStruct`, no memory) of `Llama(config)`."""
  import flax.linen as nn
  import jax
  import jax.numpy as jnp

  from ddvla_jax.models.llama import Llama

  ids = jnp.zeros((1, 1), jnp.int32)
  mask = jnp.ones((1, 1, 1), bool)
  shapes = jax.eval_shape(lambda: Llama(config).init(jax.random.key(0), ids, positions=ids,
                                                     attn_mask=mask))
  return nn.meta.unbox(shapes)["params"]


def load_hf_llama(path: str, config: LlamaConfig, prefix: str = "",
                  template: Optional[Mapping] = None) -> dict:
  """Read HF Llama safetensors (file or sharded dir) -> our params (numpy, param dtype).

  A config.json beside the weights is checked against `config` first
  (`check_hf_config`): unsupported features and disagreeing shapes are refused.
  template: the param tree to match (default: `param_template(config)`);
  shapes and dtypes are checked and cast against it.
  """
  hf = _find_config_json(path, prefix)
  if hf is not None:
    check_hf_config(hf, config, what=f"config.json beside {path}")
  sd = common.load_safetensors(path, prefix=prefix or None)
  params = hf_to_params(sd, config, prefix=prefix)
  if template is None:
    template = param_template(config)
  return common.assign(template, params, what=f"Llama params from {path}")
