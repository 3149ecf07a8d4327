"""HF / timm / OpenVLA ViT state dicts -> `ddvla_jax.models.vit.ViT` params.

Two source layouts, each under an optional name prefix `P`:

* `hf_to_flax`: transformers `SiglipVisionModel` (P = '' for a v5 standalone
  vision model, 'vision_model.' for a `SiglipModel` / v4 checkpoint) and
  `Dinov2Model` / `Dinov2WithRegistersModel` (P = '').
* `timm_to_flax`: timm `VisionTransformer` names, as in OpenVLA / Prismatic
  checkpoints (P = OPENVLA_PREFIX[...]). NB: in OpenVLA's `dinosiglip-vit-so-224px`
  backbone the *featurizer* is DINOv2 (`vit_large_patch14_reg4_dinov2.lvd142m`) and
  the *fused_featurizer* is SigLIP (`vit_so400m_patch14_siglip_224`); the projector
  sees `concat([dinov2, siglip], -1)`. Both were built with timm's default exact GELU
  (`timm_override_act_layers=[None, None]`), so use `siglip_so400m_224(timm=True)`.

Ours (unrolled; with `scan_layers` the `block_{i}` subtrees are stacked on a leading
axis under `blocks`). Torch Linear weights are `[out, in]`; d = hidden, H x Dh = heads.

================================  ======================================================  ====================================================  =========================
ours                              HF SigLIP (P + ...)                                     HF DINOv2 (P + ...)                                   timm (P + ...)
================================  ======================================================  ====================================================  =========================
patch_embed/kernel [p,p,3,d]      embeddings.patch_embedding.weight [d,3,p,p]             embeddings.patch_embeddings.projection.weight          patch_embed.proj.weight
patch_embed/bias                  embeddings.patch_embedding.bias                         embeddings.patch_embeddings.projection.bias            patch_embed.proj.bias
pos_embed [N,d]                   embeddings.position_embedding.weight [N0,d]             embeddings.position_embeddings[0, 1:] [1,1+N0,d]       pos_embed[0] [1,N0,d]  (or [0,1:] if it has a CLS row)
cls_token [1,d]                   -                                                       embeddings.cls_token[0] + position_embeddings[0, :1]   cls_token[0] (+ pos_embed[0,:1] if CLS row)
register_tokens [R,d]             -                                                       embeddings.register_tokens[0]                          reg_token[0]
block_{i}/norm1/{scale,bias}      encoder.layers.{i}.layer_norm1.{weight,bias}            encoder.layer.{i}.norm1.*                              blocks.{i}.norm1.*
block_{i}/attn/query/kernel       ...self_attn.q_proj.weight -> T, [d,H,Dh]               ...attention.q_proj (v5) | attention.attention.query   blocks.{i}.attn.qkv.weight rows [0:d]
block_{i}/attn/key, value         ...self_attn.k_proj / v_proj                            ...k_proj/v_proj | attention.attention.key/value       qkv rows [d:2d] / [2d:3d]
block_{i}/attn/out/kernel         ...self_attn.out_proj.weight -> T, [H,Dh,d]             ...attention.o_proj | attention.output.dense           blocks.{i}.attn.proj
block_{i}/ls1/scale, ls2/scale    -                                                       encoder.layer.{i}.layer_scale{1,2}.lambda1             blocks.{i}.ls{1,2}.gamma | .scale_factor (OpenVLA HF)
block_{i}/norm2/*                 encoder.layers.{i}.layer_norm2.*                        encoder.layer.{i}.norm2.*                              blocks.{i}.norm2.*
block_{i}/mlp/fc{1,2}/kernel      encoder.layers.{i}.mlp.fc{1,2}.weight -> T              encoder.layer.{i}.mlp.fc{1,2}.weight -> T              blocks.{i}.mlp.fc{1,2}.weight -> T
final_norm/* (final_norm=True)    post_layernorm.*                                        layernorm.*                                            norm.*
================================  ======================================================  ====================================================  =========================

Dropped at import, by name, and logged (the key check stays strict for everything
else): blocks at index >= `config.num_blocks` and the final norm (when the chosen
layer does not need them); SigLIP's pooling head (`head.*`, timm `attn_pool.*`),
timm `fc_norm.*` / `head.*`, DINOv2's `embeddings.mask_token` (pretraining only), and
the `position_ids` buffer of old HF checkpoints.

Position tables trained at another grid (DINOv2's 37x37 at 518 px) are resized once
here to the config's grid with torch-exact bicubic interpolation (align_corners=False):
without antialias for `Dinov2Model` and `SiglipVisionModel` (their
`interpolate_pos_encoding`), with antialias for `Dinov2WithRegistersModel` and for timm
(`resample_abs_pos_embed`). Same grid: the table is copied as is, as HF does.
"""
from __future__ import annotations

import logging
import math
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from ddvla_jax.models.vit import ViT, ViTConfig
from ddvla_jax.weights import common

log = logging.getLogger(__name__)

# OpenVLA (`dinosiglip-vit-so-224px`) tower -> name prefix in its checkpoint.
OPENVLA_PREFIX = {"dinov2": "vision_backbone.featurizer.", "siglip": "vision_backbone.fused_featurizer."}

_IGNORED_SUFFIXES = ("position_ids",)


# ----------------------------------------------------------------------------- resizing

def _cubic_aa(x: np.ndarray, a: float) -> np.ndarray:
  x = np.abs(x)
  return np.where(x < 1, ((a + 2) * x - (a + 3)) * x * x + 1,
                  np.where(x < 2, (((x - 5) * x + 8) * x - 4) * a, 0.0))


def _bicubic_matrix(n_in: int, n_out: int, antialias: bool) -> np.ndarray:
  """[n_out, n_in] weights of torch's 1-D bicubic resize (align_corners=False)."""
  scale = n_in / n_out
  w = np.zeros((n_out, n_in), np.float64)
  if antialias:  # torch's separable AA kernel (PIL-style, a=-0.5), support scaled when shrinking
    support = 2.0 * scale if scale >= 1 else 2.0
    inv = 1.0 / scale if scale >= 1 else 1.0
    for i in range(n_out):
      center = scale * (i + 0.5)
      lo = max(int(center - support + 0.5), 0)
      hi = min(int(center + support + 0.5), n_in)
      j = np.arange(lo, hi)
      k = _cubic_aa((j - center + 0.5) * inv, -0.5)
      w[i, lo:hi] = k / k.sum()
  else:  # torch's upsample_bicubic2d: 4 taps, a=-0.75, edge-clamped indices
    for i in range(n_out):
      src = scale * (i + 0.5) - 0.5
      x0 = math.floor(src)
      t = src - x0
      taps = _cubic_aa(np.array([t + 1, t, 1 - t, 2 - t]), -0.75)
      for k, wk in zip(range(x0 - 1, x0 + 3), taps):
        w[i, min(max(k, 0), n_in - 1)] += wk
  return w


def resize_pos_embed(table: np.ndarray, new_hw: Tuple[int, int], antialias: bool) -> np.ndarray:
  """Bicubic resize of a position grid `[h, w, d] -> [new_h, new_w, d]`, matching
  `torch.nn.functional.interpolate(mode='bicubic', align_corners=False, antialias=...)`."""
  h, w, _ = table.shape
  if (h, w) == tuple(new_hw):
    return table
  wh = _bicubic_matrix(h, new_hw[0], antialias)
  ww = _bicubic_matrix(w, new_hw[1], antialias)
  out = np.einsum("ah,hwd,bw->abd", wh, table.astype(np.float64), ww)
  return out.astype(np.float32)


def _patch_table(rows: np.ndarray, config: ViTConfig, antialias: bool, name: str) -> np.ndarray:
  """Position rows `[N0, d]` on a square grid -> `[N, d]` at the config's grid."""
  n0, d = rows.shape
  g0 = math.isqrt(n0)
  if g0 * g0 != n0:
    raise common.WeightImportError(f"{name}: {n0} patch positions do not form a square grid")
  g = config.grid_size
  return resize_pos_embed(rows.reshape(g0, g0, d), (g, g), antialias).reshape(g * g, d)


# ----------------------------------------------------------------------------- plans

class _Plan:
  """Expected source names and shapes, plus dropped groups, for one source layout."""

  def __init__(self, prefix: str):
    self.prefix = prefix
    self.expected: Dict[str, tuple] = {}   # name (with prefix) -> shape
    self.optional: set = set()
    self.unused: set = set()               # expected names we drop (later blocks, final norm ...)
    self.drop_prefixes: Tuple[str, ...] = ()

  def add(self, name: str, shape, used: bool = True, optional: bool = False):
    full = self.prefix + name
    self.expected[full] = tuple(shape)
    if optional:
      self.optional.add(full)
    if not used:
      self.unused.add(full)


def _select(state: Mapping[str, np.ndarray], plan: _Plan, what: str) -> Dict[str, np.ndarray]:
  """Check `state` against `plan` (one error listing every problem); log what is dropped."""
  p = plan.prefix
  sd = {k: v for k, v in state.items() if k.startswith(p) and not k.endswith(_IGNORED_SUFFIXES)}
  if not any(k in sd for k in plan.expected):
    hint = sorted({k[: k.index(s)] for k in state for s in ("patch_embed", "embeddings.")
                   if s in k})[:5]
    raise common.WeightImportError(
        f"{what}: no expected key under prefix {p!r} (e.g. {next(iter(plan.expected))!r}); "
        f"prefixes in the state dict that hold embeddings: {hint}")
  dropped_groups = sorted(k for k in sd if k[len(p):].startswith(plan.drop_prefixes))
  rest = {k: tuple(np.shape(v)) for k, v in sd.items() if k not in dropped_groups}
  common.check_keys(plan.expected, rest, what=what, optional=plan.optional)
  dropped = sorted(dropped_groups + [k for k in plan.unused if k in sd])
  if dropped:
    log.info("%s: dropping %d tensors the feature layer does not use: %s", what, len(dropped), dropped)
  return {k[len(p):]: np.asarray(v) for k, v in sd.items() if k not in dropped}


def _pos_shape(state, name: str, d: int, extra: int, default: tuple) -> tuple:
  """Accept any square position table of width d (resized later); else expect ours."""
  v = state.get(name)
  if v is None:
    return default
  s = tuple(np.shape(v))
  rows = s[-2] - extra if len(s) >= 2 else -1
  if len(s) == len(default) and s[-1] == d and rows > 0 and math.isqrt(rows) ** 2 == rows \
      and s[:-2] == default[:-2]:
    return s
  return default


def _block_names(c: ViTConfig, fmt: str, variant: dict) -> Dict[str, tuple]:
  """{our leaf path under block_i: (source name template, shape)}; `variant` holds names."""
  d, f = c.hidden_size, c.intermediate_size
  names = {"norm1/scale": (variant["norm1"] + ".weight", (d,)), "norm1/bias": (variant["norm1"] + ".bias", (d,)),
           "norm2/scale": (variant["norm2"] + ".weight", (d,)), "norm2/bias": (variant["norm2"] + ".bias", (d,)),
           "mlp/fc1/kernel": ("mlp.fc1.weight", (f, d)), "mlp/fc1/bias": ("mlp.fc1.bias", (f,)),
           "mlp/fc2/kernel": ("mlp.fc2.weight", (d, f)), "mlp/fc2/bias": ("mlp.fc2.bias", (d,)),
           "attn/out/kernel": (variant["out"] + ".weight", (d, d)), "attn/out/bias": (variant["out"] + ".bias", (d,))}
  if "qkv" in variant:
    names["attn/qkv/kernel"] = (variant["qkv"] + ".weight", (3 * d, d))
    if c.qkv_bias:
      names["attn/qkv/bias"] = (variant["qkv"] + ".bias", (3 * d,))
  else:
    for ours in ("query", "key", "value"):
      names[f"attn/{ours}/kernel"] = (variant[ours] + ".weight", (d, d))
      if c.qkv_bias:
        names[f"attn/{ours}/bias"] = (variant[ours] + ".bias", (d,))
  if c.layerscale:
    names["ls1/scale"] = (variant["ls1"], (d,))
    names["ls2/scale"] = (variant["ls2"], (d,))
  return {k: (fmt + v[0], v[1]) for k, v in names.items()}


def _convert_blocks(sd, c: ViTConfig, block_map_for, flat: dict):
  d, h, dh = c.hidden_size, c.num_heads, c.head_dim
  for i in range(c.num_blocks):
    o = f"block_{i}/"
    for ours, (src, _) in block_map_for(i).items():
      v = sd[src]
      if ours == "attn/qkv/kernel":
        for j, name in enumerate(("query", "key", "value")):
          flat[o + f"attn/{name}/kernel"] = v[j * d:(j + 1) * d].T.reshape(d, h, dh)
      elif ours == "attn/qkv/bias":
        for j, name in enumerate(("query", "key", "value")):
          flat[o + f"attn/{name}/bias"] = v[j * d:(j + 1) * d].reshape(h, dh)
      elif ours.startswith("attn/") and ours.endswith("/kernel") and ours != "attn/out/kernel":
        flat[o + ours] = v.T.reshape(d, h, dh)
      elif ours.startswith("attn/") and ours.endswith("/bias") and ours != "attn/out/bias":
        flat[o + ours] = v.reshape(h, dh)
      elif ours == "attn/out/kernel":
        flat[o + ours] = v.T.reshape(h, dh, d)
      elif ours.endswith("/kernel"):
        flat[o + ours] = v.T
      else:
        flat[o + ours] = v


def _add_blocks(plan: _Plan, c: ViTConfig, block_map_for):
  for i in range(c.num_layers):
    for _, (src, shape) in block_map_for(i).items():
      plan.add(src, shape, used=i < c.num_blocks)


def _finish(flat: dict, c: ViTConfig) -> dict:
  params = common.unflatten(flat)
  if c.scan_layers:
    params = stack_blocks(params, c.num_blocks)
  return params


def _conv_kernel(w: np.ndarray) -> np.ndarray:
  return np.transpose(w, (2, 3, 1, 0))  # [d, 3, p, p] -> [p, p, 3, d]


# ----------------------------------------------------------------------------- HF

def _dinov2_variant(state, prefix: str) -> dict:
  legacy = any(k.startswith(prefix + "encoder.layer.0.attention.attention.") for k in state)
  if legacy:
    att = "attention.attention."
    return {"query": att + "query", "key": att + "key", "value": att + "value", "out": "attention.output.dense",
            "norm1": "norm1", "norm2": "norm2", "ls1": "layer_scale1.lambda1", "ls2": "layer_scale2.lambda1"}
  return {"query": "attention.q_proj", "key": "attention.k_proj", "value": "attention.v_proj",
          "out": "attention.o_proj", "norm1": "norm1", "norm2": "norm2",
          "ls1": "layer_scale1.lambda1", "ls2": "layer_scale2.lambda1"}


_SIGLIP_VARIANT = {"query": "self_attn.q_proj", "key": "self_attn.k_proj", "value": "self_attn.v_proj",
                   "out": "self_attn.out_proj", "norm1": "layer_norm1", "norm2": "layer_norm2"}


def _hf_plan(c: ViTConfig, p: str, state) -> Tuple[_Plan, dict]:
  d, pz = c.hidden_size, c.patch_size
  plan = _Plan(p)
  if c.kind == "siglip":
    if c.use_cls_token or c.num_register_tokens or c.layerscale:
      raise ValueError("hf_to_flax: HF SigLIP has no CLS/register tokens or layer scale; "
                       f"config has use_cls_token={c.use_cls_token}, "
                       f"num_register_tokens={c.num_register_tokens}, layerscale={c.layerscale}")
    names = dict(emb="embeddings.patch_embedding", pos="embeddings.position_embedding.weight",
                 final="post_layernorm")
    variant, fmt = _SIGLIP_VARIANT, "encoder.layers.{i}."
    plan.add(names["pos"], _pos_shape(state, p + names["pos"], d, 0, (c.num_patches, d)))
    plan.drop_prefixes = ("head.",)
  else:
    if not c.use_cls_token:
      raise ValueError("hf_to_flax: HF DINOv2 always has a CLS token; config has use_cls_token=False")
    names = dict(emb="embeddings.patch_embeddings.projection", pos="embeddings.position_embeddings",
                 final="layernorm")
    variant, fmt = _dinov2_variant(state, p), "encoder.layer.{i}."
    plan.add(names["pos"], _pos_shape(state, p + names["pos"], d, 1, (1, 1 + c.num_patches, d)))
    plan.add("embeddings.cls_token", (1, 1, d))
    plan.add("embeddings.mask_token", (1, d), used=False, optional=True)
    if c.num_register_tokens:
      plan.add("embeddings.register_tokens", (1, c.num_register_tokens, d))
  plan.add(names["emb"] + ".weight", (d, 3, pz, pz))
  plan.add(names["emb"] + ".bias", (d,))
  plan.add(names["final"] + ".weight", (d,), used=c.final_norm)
  plan.add(names["final"] + ".bias", (d,), used=c.final_norm)
  names["blocks"] = lambda i: _block_names(c, fmt.format(i=i), variant)
  _add_blocks(plan, c, names["blocks"])
  return plan, names


def _check_stem(c: ViTConfig) -> None:
  if c.stem != "patch":  # SigLIP / DINOv2 checkpoints have one patch conv: nothing to load a conv stem from
    raise common.WeightImportError(f"ViTConfig.stem={c.stem!r} has no pretrained weights (checkpoints hold the 'patch' "
                            f"stem); use stem='patch' to import, or train this tower from scratch")


def hf_to_flax(state: Mapping[str, np.ndarray], config: ViTConfig, prefix: str = "",
               antialias: Optional[bool] = None) -> dict:
  """HF `SiglipVisionModel` / `Dinov2Model` / `Dinov2WithRegistersModel` state dict -> our
  nested params (numpy). Only names under `prefix` are read.

  antialias: position-table resize mode when the source grid differs from the config's;
    default = what the HF class does (True only for DINOv2 with registers).
  Raises one `WeightImportError` listing every missing/unexpected/mis-shaped name.
  """
  c = config
  _check_stem(c)
  plan, names = _hf_plan(c, prefix, state)
  sd = _select(state, plan, what=f"HF {c.kind} state dict")
  if antialias is None:
    antialias = c.kind == "dinov2" and c.num_register_tokens > 0
  emb, pos, final = names["emb"], names["pos"], names["final"]
  flat = {"patch_embed/kernel": _conv_kernel(sd[emb + ".weight"]), "patch_embed/bias": sd[emb + ".bias"]}
  if c.kind == "siglip":
    flat["pos_embed"] = _patch_table(sd[pos], c, antialias, prefix + pos)
  else:
    table = sd[pos][0].astype(np.float32)  # fold the class position in float32 (bf16 checkpoints)
    flat["pos_embed"] = _patch_table(table[1:], c, antialias, prefix + pos)
    flat["cls_token"] = sd["embeddings.cls_token"][0].astype(np.float32) + table[:1]
    if c.num_register_tokens:
      flat["register_tokens"] = sd["embeddings.register_tokens"][0]
  if c.final_norm:
    flat["final_norm/scale"], flat["final_norm/bias"] = sd[final + ".weight"], sd[final + ".bias"]
  _convert_blocks(sd, c, names["blocks"], flat)
  return _finish(flat, c)


# ----------------------------------------------------------------------------- timm

def _timm_variant(state, prefix: str) -> dict:
  ls = "scale_factor" if (prefix + "blocks.0.ls1.scale_factor") in state else "gamma"
  return {"qkv": "attn.qkv", "out": "attn.proj", "norm1": "norm1", "norm2": "norm2",
          "ls1": f"ls1.{ls}", "ls2": f"ls2.{ls}"}


def _timm_cls_rows(c: ViTConfig, state, p: str) -> int:
  """1 if the stored pos_embed has a class-token row (timm without `no_embed_class`), else 0."""
  v = state.get(p + "pos_embed")
  if v is None or np.ndim(v) != 3 or not c.use_cls_token:
    return 0
  rows = np.shape(v)[1]
  return int(math.isqrt(rows - 1) ** 2 == rows - 1 and math.isqrt(rows) ** 2 != rows)


def _timm_plan(c: ViTConfig, p: str, state) -> Tuple[_Plan, dict]:
  d, pz = c.hidden_size, c.patch_size
  plan = _Plan(p)
  cls_rows = _timm_cls_rows(c, state, p)
  plan.add("pos_embed", _pos_shape(state, p + "pos_embed", d, cls_rows, (1, c.num_patches, d)))
  plan.add("patch_embed.proj.weight", (d, 3, pz, pz))
  plan.add("patch_embed.proj.bias", (d,))
  if c.use_cls_token:
    plan.add("cls_token", (1, 1, d))
  if c.num_register_tokens:
    plan.add("reg_token", (1, c.num_register_tokens, d))
  plan.add("norm.weight", (d,), used=c.final_norm)
  plan.add("norm.bias", (d,), used=c.final_norm)
  plan.drop_prefixes = ("attn_pool.", "fc_norm.", "head.")
  variant = _timm_variant(state, p)
  names = {"cls_rows": cls_rows, "blocks": lambda i: _block_names(c, f"blocks.{i}.", variant)}
  _add_blocks(plan, c, names["blocks"])
  return plan, names


def timm_to_flax(state: Mapping[str, np.ndarray], config: ViTConfig, prefix: str = "",
                 antialias: bool = True) -> dict:
  """timm `VisionTransformer` state dict (e.g. OpenVLA's `vision_backbone.featurizer.*`) ->
  our nested params (numpy). Fused `qkv` is split into query/key/value.

  The position table may or may not have a row for the class token (timm's
  `no_embed_class`); with one, it is folded into `cls_token`. antialias: resize mode
  if the table's grid differs from the config's (timm resamples with antialias).
  """
  c = config
  _check_stem(c)
  plan, names = _timm_plan(c, prefix, state)
  sd = _select(state, plan, what=f"timm {c.kind} state dict")
  rows = names["cls_rows"]
  table = sd["pos_embed"][0].astype(np.float32)
  flat = {"patch_embed/kernel": _conv_kernel(sd["patch_embed.proj.weight"]),
          "patch_embed/bias": sd["patch_embed.proj.bias"],
          "pos_embed": _patch_table(table[rows:], c, antialias, prefix + "pos_embed")}
  if c.use_cls_token:
    flat["cls_token"] = sd["cls_token"][0].astype(np.float32) + (table[:1] if rows else 0)
  if c.num_register_tokens:
    flat["register_tokens"] = sd["reg_token"][0]
  if c.final_norm:
    flat["final_norm/scale"], flat["final_norm/bias"] = sd["norm.weight"], sd["norm.bias"]
  _convert_blocks(sd, c, names["blocks"], flat)
  return _finish(flat, c)


def source_shapes(config: ViTConfig, source: str, prefix: str = "") -> Dict[str, tuple]:
  """Every tensor name and shape a full checkpoint of `config` has in layout `source`
  ('hf' | 'timm'; all num_layers blocks and the final norm; no pooling head or mask token),
  position table at the config's grid. For tests that write tiny checkpoints."""
  if source not in ("hf", "timm"):
    raise ValueError(f"source_shapes: source={source!r}; expected 'hf' or 'timm'")
  plan, _ = (_hf_plan if source == "hf" else _timm_plan)(config, prefix, {})
  return {k: v for k, v in plan.expected.items() if k not in plan.optional}


_HF_ACTS = {"gelu_pytorch_tanh": "gelu_tanh", "gelu_new": "gelu_tanh", "gelu": "gelu"}


def config_from_hf(hf: Mapping, image_size: Optional[int] = None, **overrides) -> ViTConfig:
  """ViTConfig from a transformers config dict (`config.json` / `PretrainedConfig.to_dict()`)
  of SiglipVisionModel / SiglipModel (its `vision_config`) / Dinov2Model /
  Dinov2WithRegistersModel. image_size: the size we run at (default: the trained size;
  DINOv2 hub configs say 518, OpenVLA runs at 224 and the table is resized at import)."""
  hf = dict(hf)
  mt = hf.get("model_type", "")
  if "vision_config" in hf:  # a full SiglipModel config
    hf, mt = dict(hf["vision_config"]), "siglip_vision_model"
  if mt.startswith("siglip"):
    kind, extra = "siglip", dict(use_cls_token=False, intermediate_size=hf["intermediate_size"])
  elif mt in ("dinov2", "dinov2_with_registers"):
    if hf.get("use_swiglu_ffn", False):
      raise ValueError("config_from_hf: DINOv2 with SwiGLU FFN (giant) is not supported")
    kind = "dinov2"
    extra = dict(use_cls_token=True, layerscale=True, qkv_bias=hf.get("qkv_bias", True),
                 num_register_tokens=hf.get("num_register_tokens", 0) if mt.endswith("registers") else 0,
                 intermediate_size=int(hf["hidden_size"] * hf.get("mlp_ratio", 4)))
  else:
    raise ValueError(f"config_from_hf: model_type={mt!r}; expected siglip*, dinov2, dinov2_with_registers")
  act = hf.get("hidden_act", "gelu_pytorch_tanh" if kind == "siglip" else "gelu")
  if act not in _HF_ACTS:
    raise ValueError(f"config_from_hf: hidden_act={act!r}; expected one of {sorted(_HF_ACTS)}")
  cfg = dict(kind=kind, image_size=image_size or hf["image_size"], patch_size=hf["patch_size"],
             hidden_size=hf["hidden_size"], num_layers=hf["num_hidden_layers"],
             num_heads=hf["num_attention_heads"], layer_norm_eps=hf.get("layer_norm_eps", 1e-6),
             mlp_act=_HF_ACTS[act], **extra)
  return ViTConfig(**{**cfg, **overrides})


# ----------------------------------------------------------------------------- layout / loading

def stack_blocks(params: dict, num_blocks: int) -> dict:
  """Unrolled (`block_0` .. `block_{n-1}`) -> scanned layout (`blocks`, leading axis). numpy."""
  params = dict(params)
  missing = [f"block_{i}" for i in range(num_blocks) if f"block_{i}" not in params]
  if missing:
    raise ValueError(f"stack_blocks: missing {missing}; got keys {sorted(params)}")
  per = [common.flatten(params.pop(f"block_{i}")) for i in range(num_blocks)]
  params["blocks"] = common.unflatten({k: np.stack([b[k] for b in per]) for k in per[0]})
  return params


def param_template(config: ViTConfig) -> dict:
  """Abstract params (`jax.ShapeDtypeStruct`, no memory) of `ViT(config)`."""
  import flax.linen as nn
  import jax
  import jax.numpy as jnp

  x = jnp.zeros((1, config.image_size, config.image_size, 3), jnp.float32)
  shapes = jax.eval_shape(lambda: ViT(config).init(jax.random.key(0), x))
  return nn.meta.unbox(shapes)["params"]


def convert(state: Mapping[str, np.ndarray], config: ViTConfig, source: str, prefix: str = "",
            template: Optional[Mapping] = None, **kw) -> dict:
  """`hf_to_flax` or `timm_to_flax` (source 'hf' | 'timm'), then checked and cast against the
  model's param template (default `param_template(config)`)."""
  if source not in ("hf", "timm"):
    raise ValueError(f"convert: source={source!r}; expected 'hf' or 'timm'")
  fn = hf_to_flax if source == "hf" else timm_to_flax
  params = fn(state, config, prefix=prefix, **kw)
  if template is None:
    template = param_template(config)
  return common.assign(template, params, what=f"{source} {config.kind} ViT params (prefix {prefix!r})")


def load_vit(path: str, config: ViTConfig, source: str, prefix: str = "", **kw) -> dict:
  """Read safetensors (file or sharded dir) -> checked ViT params (numpy, param dtype)."""
  state = common.load_safetensors(path, prefix=prefix or None)
  return convert(state, config, source, prefix=prefix, **kw)


def load_openvla_towers(state: Mapping[str, np.ndarray], configs: Sequence[ViTConfig]) -> Tuple[dict, ...]:
  """OpenVLA state dict -> params of each tower in `configs` (matched by kind via OPENVLA_PREFIX)."""
  return tuple(convert(state, c, "timm", prefix=OPENVLA_PREFIX[c.kind]) for c in configs)
