"""SigLIP and DINOv2 ViT encoders (flax.linen) for the policy's vision towers.

The paper's policy (Architecture section) encodes every view with SigLIP and DINOv2
as OpenVLA / Prismatic do, and feeds patch features of the second-to-last block to a
projector. `ViT` returns the patch features `[B, N, d]` of one chosen layer.

Which layer (`ViTConfig.feature_layer`). It indexes the tuple that transformers
returns as `hidden_states` with `output_hidden_states=True`: index 0 is the embedding
output, index i (1 <= i <= num_layers) the output of block i-1 (0-based), and the
final LayerNorm is NOT applied to any entry (SiglipVisionModel's `post_layernorm` and
Dinov2Model's `layernorm` only touch `last_hidden_state`). Negative values count from
the end, so the default `-2` is the output of block `num_layers - 2` (0-based), which
is exactly timm's `get_intermediate_layers(n={len(blocks) - 2})` that OpenVLA's
featurizers call (norm=False). Only the blocks up to that layer are built, so the
parameters of later blocks simply do not exist (the importer drops them, by name).
`final_norm=True` (only with the last layer) applies the final LayerNorm, i.e.
transformers' `last_hidden_state`.

Token layout. SigLIP: patches + learned absolute position table, no class token.
DINOv2: `[CLS] [registers] [patches]`; patches get the position table, the class
token carries its own position embedding folded in (timm's `no_embed_class` layout),
registers get none. Prefix tokens are dropped from the output. The position table is
stored at the configured grid (`image_size // patch_size` squared); tables trained at
another resolution (DINOv2's 518 -> 37x37) are resized once at import time in
`ddvla_jax.weights.vit`, reproducing transformers' `interpolate_pos_encoding`. The
input must have exactly the configured image size.

Logical axis names on parameters (for `ddvla_jax.sharding` rules):
  'embed'    model width d (patch-embed out, norms, qkv in, out proj out, mlp in/out)
  'mlp'      MLP hidden width
  'heads'    attention heads;  'head_dim'  per-head width
  'layers'   stacked-block axis (only with `scan_layers=True`)
  None       conv kernel spatial/in-channel axes, position/class/register rows
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax._config_io import check_keys

KINDS = ("siglip", "dinov2")
MLP_ACTS = ("gelu", "gelu_tanh")
STEMS = ("patch", "conv")

# Per-channel normalization of [0, 1] pixels (SigLIP: 0.5/0.5; DINOv2: ImageNet).
PIXEL_MEAN = {"siglip": (0.5, 0.5, 0.5), "dinov2": (0.485, 0.456, 0.406)}
PIXEL_STD = {"siglip": (0.5, 0.5, 0.5), "dinov2": (0.229, 0.224, 0.225)}


@dataclasses.dataclass(frozen=True)
class ViTConfig:
  """Shapes and options of one ViT tower. Configs are data (see to_dict/from_dict).

  kind: 'siglip' | 'dinov2' (picks preprocessing and the weight converters).
  mlp_act: 'gelu_tanh' (HF SigLIP's gelu_pytorch_tanh) | 'gelu' (exact erf; DINOv2,
    and timm's SigLIP, which is what OpenVLA checkpoints were trained with).
  feature_layer: index into transformers' `hidden_states` (see module docstring).
  final_norm: apply the final LayerNorm (only with the last layer).
  remat: rematerialize each block in the backward pass.
  scan_layers: stack the blocks under one `blocks` subtree and `nn.scan` them.
  attention_impl: passed to `jax.nn.dot_product_attention` (None | 'xla' | 'cudnn').
  stem: 'patch' (one patch_size x patch_size strided conv: SigLIP's and DINOv2's, what the
    importers load) | 'conv' (log2(patch_size) 3x3 stride-2 convs with GroupNorm + ReLU, then a
    1x1 conv to d: the same token grid; an early-convolution stem, Xiao et al. 2021, for towers
    trained from scratch on little data; no pretrained weights exist for it).
  """
  kind: str = "siglip"
  image_size: int = 224
  patch_size: int = 14
  hidden_size: int = 1152
  intermediate_size: int = 4304
  num_layers: int = 27
  num_heads: int = 16
  layer_norm_eps: float = 1e-6
  num_register_tokens: int = 0
  layerscale: bool = False
  use_cls_token: bool = False
  mlp_act: str = "gelu_tanh"
  qkv_bias: bool = True
  feature_layer: int = -2
  final_norm: bool = False
  param_dtype: str = "float32"
  dtype: str = "float32"
  remat: bool = False
  scan_layers: bool = False
  attention_impl: str | None = None
  stem: str = "patch"

  def __post_init__(self):
    if self.kind not in KINDS:
      raise ValueError(f"ViTConfig.kind={self.kind!r}; expected one of {KINDS}")
    if self.mlp_act not in MLP_ACTS:
      raise ValueError(f"ViTConfig.mlp_act={self.mlp_act!r}; expected one of {MLP_ACTS}")
    if self.stem not in STEMS:
      raise ValueError(f"ViTConfig.stem={self.stem!r}; expected one of {STEMS}")
    if self.stem == "conv" and (self.patch_size < 2 or self.patch_size & (self.patch_size - 1)):
      raise ValueError(f"ViTConfig.stem='conv' halves the image per conv, so patch_size must be a power of 2 "
                       f">= 2; got {self.patch_size}")
    if self.patch_size <= 0 or self.image_size % self.patch_size:
      raise ValueError(f"ViTConfig.image_size={self.image_size} must be a positive multiple of "
                       f"patch_size={self.patch_size}")
    if self.hidden_size % self.num_heads:
      raise ValueError(f"ViTConfig.hidden_size={self.hidden_size} is not divisible by "
                       f"num_heads={self.num_heads}")
    n = self.num_layers
    if not -(n + 1) <= self.feature_layer <= n or self.feature_layer % (n + 1) == 0:
      raise ValueError(f"ViTConfig.feature_layer={self.feature_layer} must select a block output: "
                       f"1..{n} or -{n}..-1 (num_layers={n}; 0 / -{n + 1} would be the embeddings)")
    if self.final_norm and self.num_blocks != n:
      raise ValueError(f"ViTConfig.final_norm=True needs the last layer (feature_layer=-1 or {n}), "
                       f"got feature_layer={self.feature_layer}")
    if self.num_register_tokens < 0:
      raise ValueError(f"ViTConfig.num_register_tokens={self.num_register_tokens} must be >= 0")
    for name in ("param_dtype", "dtype"):
      jnp.dtype(getattr(self, name))  # raises on an unknown dtype name

  @property
  def grid_size(self) -> int:
    return self.image_size // self.patch_size

  @property
  def num_patches(self) -> int:
    return self.grid_size ** 2

  @property
  def head_dim(self) -> int:
    return self.hidden_size // self.num_heads

  @property
  def num_prefix_tokens(self) -> int:
    return int(self.use_cls_token) + self.num_register_tokens

  @property
  def num_blocks(self) -> int:
    """Blocks actually built and run: feature_layer resolved to 1..num_layers."""
    return self.feature_layer % (self.num_layers + 1)

  def replace(self, **kw) -> "ViTConfig":
    return dataclasses.replace(self, **kw)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "ViTConfig":
    check_keys(cls, d)
    return cls(**d)


# ----------------------------------------------------------------------------- presets

def siglip_so400m_224(timm: bool = False, **overrides) -> ViTConfig:
  """SigLIP So400m/14 at 224 (256 patches), penultimate-block features.

  timm=True uses exact GELU as timm's `vit_so400m_patch14_siglip_224` does, which is
  what OpenVLA's `vision_backbone.featurizer` ran with; HF SigLIP uses the tanh GELU.
  """
  cfg = dict(kind="siglip", image_size=224, patch_size=14, hidden_size=1152, intermediate_size=4304,
             num_layers=27, num_heads=16, layer_norm_eps=1e-6, mlp_act="gelu" if timm else "gelu_tanh",
             use_cls_token=False, feature_layer=-2)
  return ViTConfig(**{**cfg, **overrides})


def dinov2_vitl14_reg_224(**overrides) -> ViTConfig:
  """DINOv2 ViT-L/14 with 4 registers and layer scale at 224 (256 patches), penultimate block."""
  cfg = dict(kind="dinov2", image_size=224, patch_size=14, hidden_size=1024, intermediate_size=4096,
             num_layers=24, num_heads=16, layer_norm_eps=1e-6, num_register_tokens=4, layerscale=True,
             use_cls_token=True, mlp_act="gelu", feature_layer=-2)
  return ViTConfig(**{**cfg, **overrides})


def siglip_small_128(**overrides) -> ViTConfig:
  """ViT-S/16-like SigLIP-style tower for 128x128 images trained from scratch (64 patches, ~15M)."""
  cfg = dict(kind="siglip", image_size=128, patch_size=16, hidden_size=384, intermediate_size=1536,
             num_layers=8, num_heads=6, mlp_act="gelu_tanh", feature_layer=-1, final_norm=True)
  return ViTConfig(**{**cfg, **overrides})


def dinov2_small_128(**overrides) -> ViTConfig:
  """ViT-S/16-like DINOv2-style tower (CLS, 4 registers, layer scale) for 128x128 from scratch."""
  cfg = dict(kind="dinov2", image_size=128, patch_size=16, hidden_size=384, intermediate_size=1536,
             num_layers=8, num_heads=6, num_register_tokens=4, layerscale=True, use_cls_token=True,
             mlp_act="gelu", feature_layer=-1, final_norm=True)
  return ViTConfig(**{**cfg, **overrides})


def tiny(kind: str = "siglip", **overrides) -> ViTConfig:
  """A few-thousand-parameter tower for CPU tests: 32x32 images, patch 8 (16 patches)."""
  base = dict(image_size=32, patch_size=8, hidden_size=32, intermediate_size=64, num_layers=3,
              num_heads=2, feature_layer=-2)
  if kind == "dinov2":
    base.update(kind="dinov2", num_register_tokens=2, layerscale=True, use_cls_token=True, mlp_act="gelu")
  else:
    base.update(kind=kind, mlp_act="gelu_tanh")
  return ViTConfig(**{**base, **overrides})


def mini(kind: str = "siglip", **overrides) -> ViTConfig:
  """The laptop recipe's tower: 64x64 images, patch 16 (16 patches per view), d 96 x 4 layers (~0.35M).
  Patch 16 rather than 8: the image tokens set the CPU step cost (2.3x the samples/s of patch 8,
  docs/laptop.md) at the same loss per step."""
  return tiny(kind, **{**dict(image_size=64, patch_size=16, hidden_size=96, intermediate_size=256, num_layers=4,
                              num_heads=3), **overrides})


# ----------------------------------------------------------------------------- preprocessing

def preprocess(images, kind: str) -> jax.Array:
  """uint8 images `[..., H, W, 3]` (already resized) -> float32 normalized for tower `kind`."""
  if kind not in KINDS:
    raise ValueError(f"preprocess: kind={kind!r}; expected one of {KINDS}")
  images = jnp.asarray(images)
  if images.dtype != jnp.uint8 or images.ndim < 3 or images.shape[-1] != 3:
    raise ValueError(f"preprocess: images must be uint8 [..., H, W, 3]; got {images.dtype} "
                     f"{tuple(images.shape)}")
  x = images.astype(jnp.float32) / 255.0
  mean = jnp.asarray(PIXEL_MEAN[kind], jnp.float32)
  std = jnp.asarray(PIXEL_STD[kind], jnp.float32)
  return (x - mean) / std


# ----------------------------------------------------------------------------- modules

def _part(init, names):
  return nn.with_logical_partitioning(init, names)


_DENSE_INIT = nn.initializers.lecun_normal()
_ZEROS = nn.initializers.zeros_init()
_ONES = nn.initializers.ones_init()


def _layer_norm(cfg: ViTConfig, name: str) -> nn.LayerNorm:
  # Statistics in float32 whatever the compute dtype; params in param_dtype.
  return nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=jnp.float32, param_dtype=jnp.dtype(cfg.param_dtype),
                      scale_init=_part(_ONES, ("embed",)), bias_init=_part(_ZEROS, ("embed",)), name=name)


class Attention(nn.Module):
  """Multi-head self-attention over all tokens (no mask). x: [B, T, d] -> [B, T, d]."""
  config: ViTConfig

  @nn.compact
  def __call__(self, x):
    cfg = self.config
    dt, pdt = jnp.dtype(cfg.dtype), jnp.dtype(cfg.param_dtype)
    proj = functools.partial(
        nn.DenseGeneral, features=(cfg.num_heads, cfg.head_dim), axis=-1, use_bias=cfg.qkv_bias,
        dtype=dt, param_dtype=pdt, kernel_init=_part(_DENSE_INIT, ("embed", "heads", "head_dim")),
        bias_init=_part(_ZEROS, ("heads", "head_dim")))
    q = proj(name="query")(x)  # [B, T, H, Dh]
    k = proj(name="key")(x)
    v = proj(name="value")(x)
    o = jax.nn.dot_product_attention(q, k, v, implementation=cfg.attention_impl)
    return nn.DenseGeneral(
        features=cfg.hidden_size, axis=(-2, -1), dtype=dt, param_dtype=pdt,
        kernel_init=_part(_DENSE_INIT, ("heads", "head_dim", "embed")),
        bias_init=_part(_ZEROS, ("embed",)), name="out")(o)


class Mlp(nn.Module):
  """fc1 -> GELU -> fc2. x: [B, T, d] -> [B, T, d]."""
  config: ViTConfig

  @nn.compact
  def __call__(self, x):
    cfg = self.config
    dt, pdt = jnp.dtype(cfg.dtype), jnp.dtype(cfg.param_dtype)
    h = nn.Dense(cfg.intermediate_size, dtype=dt, param_dtype=pdt, kernel_init=_part(_DENSE_INIT, ("embed", "mlp")),
                 bias_init=_part(_ZEROS, ("mlp",)), name="fc1")(x)
    h = jax.nn.gelu(h, approximate=cfg.mlp_act == "gelu_tanh")
    return nn.Dense(cfg.hidden_size, dtype=dt, param_dtype=pdt, kernel_init=_part(_DENSE_INIT, ("mlp", "embed")),
                    bias_init=_part(_ZEROS, ("embed",)), name="fc2")(h)


class LayerScale(nn.Module):
  """Per-channel gain (DINOv2's layer scale). x: [..., d]."""
  config: ViTConfig

  @nn.compact
  def __call__(self, x):
    cfg = self.config
    gamma = self.param("scale", _part(nn.initializers.constant(1e-5), ("embed",)), (cfg.hidden_size,),
                       jnp.dtype(cfg.param_dtype))
    return x * gamma.astype(x.dtype)


class Block(nn.Module):
  """Pre-norm transformer block: x + ls1(attn(norm1 x)); then x + ls2(mlp(norm2 x))."""
  config: ViTConfig

  @nn.compact
  def __call__(self, x, _=None):
    cfg = self.config
    dt = jnp.dtype(cfg.dtype)
    h = Attention(cfg, name="attn")(_layer_norm(cfg, "norm1")(x).astype(dt))
    if cfg.layerscale:
      h = LayerScale(cfg, name="ls1")(h)
    x = x + h
    h = Mlp(cfg, name="mlp")(_layer_norm(cfg, "norm2")(x).astype(dt))
    if cfg.layerscale:
      h = LayerScale(cfg, name="ls2")(h)
    x = x + h
    return (x, None) if cfg.scan_layers else x


def conv_stem_widths(cfg: ViTConfig) -> tuple[int, ...]:
  """Output channels of the conv stem's log2(patch_size) convs: doubling up to d at the last
  one, at least 32 (and a multiple of 8, for 8 GroupNorm groups): d 96, patch 16 -> (32, 32, 48, 96)."""
  n = cfg.patch_size.bit_length() - 1
  return tuple(max(32, -(-(cfg.hidden_size >> (n - 1 - i)) // 8) * 8) for i in range(n))


class ConvStem(nn.Module):
  """pixels `[B, S, S, 3]` -> `[B, S / patch_size, S / patch_size, C]` through 3x3 stride-2 convs,
  each followed by GroupNorm (8 groups: statistics per image, so a row never depends on its
  batch mates) and ReLU; C = the last of `conv_stem_widths`."""
  config: ViTConfig

  @nn.compact
  def __call__(self, x):
    cfg = self.config
    dt, pdt = jnp.dtype(cfg.dtype), jnp.dtype(cfg.param_dtype)
    for i, width in enumerate(conv_stem_widths(cfg)):
      x = nn.Conv(width, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)), use_bias=False, dtype=dt,
                  param_dtype=pdt, kernel_init=_part(nn.initializers.he_normal(), (None, None, None, None)),
                  name=f"conv_{i}")(x)
      x = nn.GroupNorm(num_groups=8, epsilon=cfg.layer_norm_eps, dtype=jnp.float32, param_dtype=pdt,
                       scale_init=_part(_ONES, (None,)), bias_init=_part(_ZEROS, (None,)), name=f"norm_{i}")(x)
      x = jax.nn.relu(x).astype(dt)
    return x


class ViT(nn.Module):
  """pixels `[B, H, W, 3]` float32 (see `preprocess`) -> patch features `[B, N, d]` of the
  chosen layer (row-major patch order; CLS/register tokens dropped)."""
  config: ViTConfig

  @nn.compact
  def __call__(self, pixels):
    cfg = self.config
    dt, pdt = jnp.dtype(cfg.dtype), jnp.dtype(cfg.param_dtype)
    want = (cfg.image_size, cfg.image_size, 3)
    if pixels.ndim != 4 or tuple(pixels.shape[1:]) != want:
      raise ValueError(f"ViT({cfg.kind}): pixels must be [B, {want[0]}, {want[1]}, 3]; got "
                       f"{tuple(pixels.shape)} (resize images to image_size={cfg.image_size} first)")
    b, d = pixels.shape[0], cfg.hidden_size

    x = pixels.astype(dt)
    if cfg.stem == "conv":
      x = ConvStem(cfg, name="stem")(x)  # [B, grid, grid, C]
      window = (1, 1)
    else:
      window = (cfg.patch_size, cfg.patch_size)
    x = nn.Conv(d, window, strides=window, padding="VALID", dtype=dt, param_dtype=pdt,
                kernel_init=_part(_DENSE_INIT, (None, None, None, "embed")),
                bias_init=_part(_ZEROS, ("embed",)), name="patch_embed")(x)
    x = x.reshape(b, cfg.num_patches, d)
    pos = self.param("pos_embed", _part(nn.initializers.normal(0.02), (None, "embed")), (cfg.num_patches, d), pdt)
    x = x + pos.astype(dt)

    prefix = []
    if cfg.use_cls_token:
      cls = self.param("cls_token", _part(nn.initializers.normal(1e-6), (None, "embed")), (1, d), pdt)
      prefix.append(jnp.broadcast_to(cls.astype(dt), (b, 1, d)))
    if cfg.num_register_tokens:
      reg = self.param("register_tokens", _part(nn.initializers.normal(1e-6), (None, "embed")),
                       (cfg.num_register_tokens, d), pdt)
      prefix.append(jnp.broadcast_to(reg.astype(dt), (b, cfg.num_register_tokens, d)))
    if prefix:
      x = jnp.concatenate(prefix + [x], axis=1)

    block = Block
    if cfg.remat:
      block = nn.remat(block, prevent_cse=not cfg.scan_layers)
    if cfg.scan_layers:
      stack = nn.scan(block, variable_axes={"params": 0}, split_rngs={"params": True},
                      length=cfg.num_blocks, metadata_params={nn.PARTITION_NAME: "layers"})
      x, _ = stack(cfg, name="blocks")(x, None)
    else:
      for i in range(cfg.num_blocks):
        x = block(cfg, name=f"block_{i}")(x)

    if cfg.final_norm:
      x = _layer_norm(cfg, "final_norm")(x).astype(dt)
    return x[:, cfg.num_prefix_tokens:]


def param_count(config: ViTConfig) -> int:
  """Number of parameters the tower builds (only the blocks up to the feature layer)."""
  shapes = jax.eval_shape(lambda: ViT(config).init(jax.random.PRNGKey(0),
                                                   jnp.zeros((1, config.image_size, config.image_size, 3))))
  return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(nn.unbox(shapes))))
