"""ViT towers: shapes, feature-layer selection, weight import (HF / timm / OpenVLA) and
parity with transformers' SiglipVisionModel / Dinov2Model / Dinov2WithRegistersModel."""
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax.models import vit
from ddvla_jax.weights import common
from ddvla_jax.weights import vit as wvit

RTOL = 1e-5


def _rel(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _apply(cfg, params, pixels):
  return np.asarray(vit.ViT(cfg).apply({"params": params}, jnp.asarray(pixels)))


def _random_state(shapes, seed=0):
  rng = np.random.default_rng(seed)
  return {k: (0.2 * rng.standard_normal(s)).astype(np.float32) for k, s in shapes.items()}


def _pixels(b, size, seed=0):
  return np.random.default_rng(seed).standard_normal((b, size, size, 3)).astype(np.float32)


# ----------------------------------------------------------------------------- config / shapes

def test_preset_shapes():
  for cfg, d in [(vit.siglip_so400m_224(), 1152), (vit.dinov2_vitl14_reg_224(), 1024),
                 (vit.siglip_small_128(), 384), (vit.dinov2_small_128(), 384)]:
    x = jax.ShapeDtypeStruct((2, cfg.image_size, cfg.image_size, 3), jnp.float32)
    out = jax.eval_shape(lambda x, cfg=cfg: vit.ViT(cfg).init_with_output(jax.random.key(0), x)[0], x)
    assert out.shape == (2, cfg.num_patches, d), (cfg.kind, out.shape)
  assert vit.siglip_so400m_224().num_patches == 256 and vit.dinov2_vitl14_reg_224().num_patches == 256
  assert vit.siglip_so400m_224().num_blocks == 26 and vit.dinov2_vitl14_reg_224().num_blocks == 23
  assert vit.siglip_so400m_224(timm=True).mlp_act == "gelu"


def test_config_roundtrip_and_validation():
  cfg = vit.dinov2_vitl14_reg_224(dtype="bfloat16", scan_layers=True)
  assert vit.ViTConfig.from_dict(cfg.to_dict()) == cfg
  with pytest.raises(ValueError, match="unknown keys.*bogus"):
    vit.ViTConfig.from_dict({**cfg.to_dict(), "bogus": 1})
  with pytest.raises(ValueError, match="feature_layer=0"):
    vit.tiny(feature_layer=0)
  with pytest.raises(ValueError, match="feature_layer=4"):
    vit.tiny(num_layers=3, feature_layer=4)
  with pytest.raises(ValueError, match="image_size=30 must be a positive multiple of patch_size=8"):
    vit.tiny(image_size=30)
  with pytest.raises(ValueError, match="final_norm=True needs the last layer"):
    vit.tiny(feature_layer=-2, final_norm=True)


def test_bad_image_size_raises():
  model = vit.ViT(vit.tiny("dinov2"))
  with pytest.raises(ValueError, match=r"pixels must be \[B, 32, 32, 3\]; got \(1, 48, 48, 3\)"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 48, 48, 3)))
  with pytest.raises(ValueError, match=r"pixels must be \[B, 32, 32, 3\]; got \(32, 32, 3\)"):
    jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((32, 32, 3)))


def test_param_logical_axes():
  cfg = vit.tiny("dinov2", scan_layers=True)
  boxed = jax.eval_shape(vit.ViT(cfg).init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))
  spec = common.flatten(jax.tree_util.tree_map(
      lambda x: tuple(x.names), boxed["params"], is_leaf=lambda x: hasattr(x, "names")))
  assert spec["blocks/attn/query/kernel"] == ("layers", "embed", "heads", "head_dim")
  assert spec["blocks/attn/out/kernel"] == ("layers", "heads", "head_dim", "embed")
  assert spec["blocks/mlp/fc1/kernel"] == ("layers", "embed", "mlp")
  assert spec["pos_embed"] == (None, "embed")


def test_conv_stem_keeps_the_token_grid_and_each_row_its_own():
  """stem='conv': log2(patch) stride-2 convs, then a 1x1 conv to d, give the patch stem's token
  grid; GroupNorm keeps a row's features independent of its batch mates; the config checks
  the stem; the importers refuse it (no checkpoint has one)."""
  cfg = vit.mini(stem="conv")
  assert vit.conv_stem_widths(cfg) == (32, 32, 48, 96)
  assert vit.conv_stem_widths(vit.tiny(stem="conv")) == (32, 32, 32)  # d 32, patch 8
  x = _pixels(3, 64)
  params = vit.ViT(cfg).init(jax.random.key(0), jnp.asarray(x))["params"]
  flat = common.flatten(jax.tree_util.tree_map(np.shape, params))
  assert flat["stem/conv_0/kernel"] == (3, 3, 3, 32) and flat["stem/conv_3/kernel"] == (3, 3, 48, 96)
  assert flat["patch_embed/kernel"] == (1, 1, 96, 96) and flat["pos_embed"] == (16, 96)
  out = _apply(cfg, params, x)
  assert out.shape == (3, 16, 96) and np.isfinite(out).all()
  np.testing.assert_allclose(_apply(cfg, params, x[1:2]), out[1:2], rtol=1e-5, atol=1e-5)
  # each token sees its own patch: changing one 16x16 patch of the image changes that token most
  y = x.copy()
  y[:, 48:, 48:] += 1.0
  delta = np.abs(_apply(cfg, params, y) - out).mean(axis=(0, 2))
  assert delta.argmax() == 15, delta
  with pytest.raises(ValueError, match="stem='bogus'"):
    vit.mini(stem="bogus")
  with pytest.raises(ValueError, match="patch_size must be a power of 2"):
    vit.tiny(stem="conv", image_size=28, patch_size=14)
  with pytest.raises(common.WeightImportError, match="stem='conv' has no pretrained weights"):
    wvit.convert(_random_state(wvit.source_shapes(vit.tiny(), "hf")), vit.tiny(stem="conv"), "hf")
  with pytest.raises(common.WeightImportError, match="stem='conv' has no pretrained weights"):
    wvit.convert(_random_state(wvit.source_shapes(vit.tiny(), "timm")), vit.tiny(stem="conv"), "timm")


def test_preprocess():
  img = np.array([[[[0, 255, 128]]]], np.uint8)
  s = np.asarray(vit.preprocess(img, "siglip"))
  np.testing.assert_allclose(s[0, 0, 0], [-1.0, 1.0, 128 / 255 * 2 - 1], atol=1e-6)
  dn = np.asarray(vit.preprocess(img, "dinov2"))
  np.testing.assert_allclose(dn[0, 0, 0, 0], (0 - 0.485) / 0.229, rtol=1e-6)
  with pytest.raises(ValueError, match="uint8"):
    vit.preprocess(img.astype(np.float32), "siglip")
  with pytest.raises(ValueError, match="kind='clip'"):
    vit.preprocess(img, "clip")


def test_feature_layer_selects_block_output():
  """feature_layer=k returns what block k-1 of a deeper model outputs (same weights)."""
  full = vit.tiny("dinov2", num_layers=3, feature_layer=-1)
  state = _random_state(wvit.source_shapes(full, "timm"))
  x = _pixels(2, 32)
  params_full = wvit.convert(state, full, "timm")
  _, inter = vit.ViT(full).apply({"params": params_full}, jnp.asarray(x), capture_intermediates=True)
  for k in (1, 2, -2):
    cfg = full.replace(feature_layer=k)
    out = _apply(cfg, wvit.convert(state, cfg, "timm"), x)
    ref = np.asarray(inter["intermediates"][f"block_{cfg.num_blocks - 1}"]["__call__"][0])[:, 3:]
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-6)
  assert sorted(k for k in wvit.convert(state, full.replace(feature_layer=-2), "timm")
                if k.startswith("block_")) == ["block_0", "block_1"]


def test_bf16_compute_close_to_float32():
  cfg = vit.tiny("siglip")
  state = _random_state(wvit.source_shapes(cfg, "hf"))
  x = _pixels(2, 32)
  ref = _apply(cfg, wvit.convert(state, cfg, "hf"), x)
  c16 = cfg.replace(dtype="bfloat16")
  out = vit.ViT(c16).apply({"params": wvit.convert(state, c16, "hf")}, jnp.asarray(x))
  assert out.dtype == jnp.bfloat16
  assert _rel(np.asarray(out, np.float32), ref) < 3e-2


def test_scan_and_remat_match_unrolled():
  cfg = vit.tiny("dinov2", num_layers=3)
  state = _random_state(wvit.source_shapes(cfg, "timm"))
  x = _pixels(2, 32)
  ref = _apply(cfg, wvit.convert(state, cfg, "timm"), x)
  for kw in ({"scan_layers": True}, {"remat": True}, {"scan_layers": True, "remat": True}):
    c = cfg.replace(**kw)
    np.testing.assert_allclose(_apply(c, wvit.convert(state, c, "timm"), x), ref, rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- key checks

@pytest.mark.parametrize("source", ["hf", "timm"])
def test_key_errors_name_the_key(source):
  cfg = vit.tiny("dinov2")
  p = "vision_backbone.featurizer." if source == "timm" else ""
  state = _random_state(wvit.source_shapes(cfg, source, prefix=p))
  wvit.convert(state, cfg, source, prefix=p)  # complete state converts
  name = p + ("blocks.1.attn.qkv.weight" if source == "timm" else "encoder.layer.1.attention.q_proj.weight")

  missing = dict(state)
  del missing[name]
  with pytest.raises(common.WeightImportError, match=r"1 missing(.|\n)*" + name.replace(".", r"\.")):
    wvit.convert(missing, cfg, source, prefix=p)

  renamed = dict(state)
  renamed[name.replace("blocks.1", "blocks.one").replace("layer.1", "layer.one")] = renamed.pop(name)
  with pytest.raises(common.WeightImportError) as e:
    wvit.convert(renamed, cfg, source, prefix=p)
  assert "missing" in str(e.value) and "unexpected" in str(e.value) and ".one." in str(e.value)

  bad = dict(state)
  bad[name] = bad[name][:, :-1]
  with pytest.raises(common.WeightImportError, match="mis-shaped(.|\n)*" + name.replace(".", r"\.")):
    wvit.convert(bad, cfg, source, prefix=p)

  with pytest.raises(common.WeightImportError, match="no expected key under prefix 'nope.'"):
    wvit.convert(state, cfg, source, prefix="nope.")


def test_bf16_checkpoint_file_loads(tmp_path):
  import ml_dtypes
  cfg = vit.tiny("dinov2")
  p = wvit.OPENVLA_PREFIX["dinov2"]
  state = _random_state(wvit.source_shapes(cfg, "timm", prefix=p))
  path = str(tmp_path / "m.safetensors")
  common.save_safetensors({k: v.astype(ml_dtypes.bfloat16) for k, v in state.items()}, path)
  params = wvit.load_vit(path, cfg, "timm", prefix=p)
  assert all(v.dtype == np.float32 for v in common.flatten(params).values())
  ref = wvit.convert(state, cfg, "timm", prefix=p)
  np.testing.assert_allclose(params["block_0"]["mlp"]["fc1"]["kernel"], ref["block_0"]["mlp"]["fc1"]["kernel"],
                             rtol=1e-2, atol=1e-2)


def test_config_from_hf_full_siglip_model():
  hf = {"model_type": "siglip", "text_config": {}, "vision_config": {
      "model_type": "siglip_vision_model", "hidden_size": 1152, "intermediate_size": 4304,
      "num_hidden_layers": 27, "num_attention_heads": 16, "image_size": 224, "patch_size": 14,
      "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": 1e-6}}
  assert wvit.config_from_hf(hf) == vit.siglip_so400m_224()
  dino = {"model_type": "dinov2_with_registers", "hidden_size": 1024, "mlp_ratio": 4, "num_hidden_layers": 24,
          "num_attention_heads": 16, "image_size": 518, "patch_size": 14, "hidden_act": "gelu",
          "layer_norm_eps": 1e-6, "num_register_tokens": 4, "qkv_bias": True}
  assert wvit.config_from_hf(dino, image_size=224) == vit.dinov2_vitl14_reg_224()
  with pytest.raises(ValueError, match="model_type='clip'"):
    wvit.config_from_hf({"model_type": "clip"})


def test_unused_tensors_are_dropped_by_name(caplog):
  cfg = vit.tiny("siglip", num_layers=3, feature_layer=-2)
  p = wvit.OPENVLA_PREFIX["siglip"]
  state = _random_state(wvit.source_shapes(cfg, "timm", prefix=p))
  state[p + "attn_pool.latent"] = np.zeros((1, 1, 32), np.float32)
  state["projector.fc1.weight"] = np.zeros((4, 4), np.float32)  # other components: ignored
  with caplog.at_level(logging.INFO, logger="ddvla_jax.weights.vit"):
    params = wvit.convert(state, cfg, "timm", prefix=p)
  msg = caplog.text
  for name in ("attn_pool.latent", "blocks.2.attn.qkv.weight", "norm.weight"):
    assert p + name in msg
  assert "blocks.1." not in msg and "block_2" not in params


# ----------------------------------------------------------------------------- parity (torch)

def _torch():
  return pytest.importorskip("torch")


def _randomize(model, seed=0):
  torch = _torch()
  g = torch.Generator().manual_seed(seed)
  with torch.no_grad():
    for p in model.parameters():
      p.copy_(0.3 * torch.randn(p.shape, generator=g))
  return model.eval()


def _state(model):
  return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def _hf_hidden(model, x_nhwc, index, n_prefix):
  torch = _torch()
  with torch.no_grad():
    out = model(torch.from_numpy(x_nhwc).permute(0, 3, 1, 2).contiguous(), output_hidden_states=True)
  assert len(out.hidden_states) == model.config.num_hidden_layers + 1
  h = out.last_hidden_state if index == "last" else out.hidden_states[index]
  return h.numpy()[:, n_prefix:]


def _siglip(layers=3):
  _torch()
  import transformers as T
  cfg = T.SiglipVisionConfig(hidden_size=32, intermediate_size=48, num_hidden_layers=layers,
                             num_attention_heads=4, image_size=16, patch_size=4, layer_norm_eps=1e-6)
  return _randomize(T.SiglipVisionModel(cfg))


def _dinov2(registers: int, layers=3):
  _torch()
  import transformers as T
  kw = dict(hidden_size=32, mlp_ratio=2, num_hidden_layers=layers, num_attention_heads=4, image_size=24,
            patch_size=4, layer_norm_eps=1e-6)
  if registers:
    return _randomize(T.Dinov2WithRegistersModel(T.Dinov2WithRegistersConfig(num_register_tokens=registers, **kw)))
  return _randomize(T.Dinov2Model(T.Dinov2Config(**kw)))


def _cfg_siglip(model, **kw):
  cfg = wvit.config_from_hf(model.config.to_dict(), **kw)
  assert (cfg.kind, cfg.mlp_act, cfg.use_cls_token, cfg.intermediate_size) == ("siglip", "gelu_tanh", False, 48)
  return cfg


def _cfg_dinov2(model, image_size=None, **kw):
  cfg = wvit.config_from_hf(model.config.to_dict(), image_size=image_size, **kw)
  assert (cfg.kind, cfg.mlp_act, cfg.layerscale, cfg.intermediate_size) == ("dinov2", "gelu", True, 64)
  return cfg


@pytest.mark.parity
@pytest.mark.parametrize("feature_layer,final_norm,index", [(-2, False, -2), (1, False, 1), (-1, True, "last")])
def test_siglip_matches_hf(feature_layer, final_norm, index):
  model = _siglip()
  cfg = _cfg_siglip(model, feature_layer=feature_layer, final_norm=final_norm)
  x = _pixels(2, 16)
  ours = _apply(cfg, wvit.convert(_state(model), cfg, "hf"), x)
  ref = _hf_hidden(model, x, index, 0)
  assert ours.shape == ref.shape == (2, 16, 32)
  assert _rel(ours, ref) <= RTOL


@pytest.mark.parity
@pytest.mark.parametrize("registers", [0, 3])
@pytest.mark.parametrize("image_size", [24, 16, 32])  # table grid 6x6 -> same, shrink to 4x4, grow to 8x8
def test_dinov2_matches_hf(registers, image_size):
  model = _dinov2(registers)
  cfg = _cfg_dinov2(model, image_size=image_size)
  assert cfg.num_register_tokens == registers
  x = _pixels(2, image_size)
  ours = _apply(cfg, wvit.convert(_state(model), cfg, "hf"), x)
  ref = _hf_hidden(model, x, -2, 1 + registers)
  assert ours.shape == ref.shape == (2, cfg.num_patches, 32)
  assert _rel(ours, ref) <= RTOL


@pytest.mark.parity
def test_dinov2_legacy_hf_names():
  """Hub checkpoints use transformers-v4 names (attention.attention.query, attention.output.dense)."""
  model = _dinov2(2)
  cfg = _cfg_dinov2(model)
  rename = {"attention.q_proj": "attention.attention.query", "attention.k_proj": "attention.attention.key",
            "attention.v_proj": "attention.attention.value", "attention.o_proj": "attention.output.dense"}
  state = {}
  for k, v in _state(model).items():
    for new, old in rename.items():
      k = k.replace(new, old)
    state[k] = v
  x = _pixels(2, 24)
  assert _rel(_apply(cfg, wvit.convert(state, cfg, "hf"), x), _hf_hidden(model, x, -2, 3)) <= RTOL


def _timm_from_hf_siglip(sd, layers):
  t = {"patch_embed.proj.weight": sd["embeddings.patch_embedding.weight"],
       "patch_embed.proj.bias": sd["embeddings.patch_embedding.bias"],
       "pos_embed": sd["embeddings.position_embedding.weight"][None],
       "norm.weight": sd["post_layernorm.weight"], "norm.bias": sd["post_layernorm.bias"],
       # timm's MAP head (OpenVLA keeps it in the checkpoint, never runs it)
       "attn_pool.latent": np.zeros((1, 1, 32), np.float32), "attn_pool.q.weight": np.zeros((32, 32), np.float32),
       "attn_pool.kv.weight": np.zeros((64, 32), np.float32), "attn_pool.mlp.fc1.weight": np.zeros((48, 32), np.float32)}
  for i in range(layers):
    h, b = f"encoder.layers.{i}.", f"blocks.{i}."
    qkv = [sd[h + f"self_attn.{n}_proj.weight"] for n in "qkv"]
    t[b + "attn.qkv.weight"] = np.concatenate(qkv, 0)
    t[b + "attn.qkv.bias"] = np.concatenate([sd[h + f"self_attn.{n}_proj.bias"] for n in "qkv"], 0)
    for ours, theirs in [("attn.proj", "self_attn.out_proj"), ("norm1", "layer_norm1"), ("norm2", "layer_norm2"),
                         ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")]:
      for s in ("weight", "bias"):
        t[b + f"{ours}.{s}"] = sd[h + f"{theirs}.{s}"]
  return t


def _timm_from_hf_dinov2(sd, layers, registers, ls_name="gamma", cls_row=False):
  pos = sd["embeddings.position_embeddings"]
  t = {"patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
       "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
       "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"]}
  if cls_row:  # timm default layout: pos_embed has the class-token row
    t["cls_token"], t["pos_embed"] = sd["embeddings.cls_token"], pos
  else:  # timm `no_embed_class` (the reg4 DINOv2 OpenVLA uses): class position folded into cls_token
    t["cls_token"], t["pos_embed"] = sd["embeddings.cls_token"] + pos[:, :1], pos[:, 1:]
  if registers:
    t["reg_token"] = sd["embeddings.register_tokens"]
  for i in range(layers):
    h, b = f"encoder.layer.{i}.", f"blocks.{i}."
    t[b + "attn.qkv.weight"] = np.concatenate([sd[h + f"attention.{n}_proj.weight"] for n in "qkv"], 0)
    t[b + "attn.qkv.bias"] = np.concatenate([sd[h + f"attention.{n}_proj.bias"] for n in "qkv"], 0)
    t[b + f"ls1.{ls_name}"] = sd[h + "layer_scale1.lambda1"]
    t[b + f"ls2.{ls_name}"] = sd[h + "layer_scale2.lambda1"]
    for ours, theirs in [("attn.proj", "attention.o_proj"), ("norm1", "norm1"), ("norm2", "norm2"),
                         ("mlp.fc1", "mlp.fc1"), ("mlp.fc2", "mlp.fc2")]:
      for s in ("weight", "bias"):
        t[b + f"{ours}.{s}"] = sd[h + f"{theirs}.{s}"]
  return t


@pytest.mark.parity
def test_openvla_timm_layout_matches_hf(tmp_path):
  """An OpenVLA-style checkpoint (timm names, both towers, other components) -> both towers."""
  sig, dino = _siglip(), _dinov2(4)
  state = {"projector.fc1.weight": np.zeros((8, 64), np.float32),
           "language_model.model.embed_tokens.weight": np.zeros((10, 8), np.float32)}
  for k, v in _timm_from_hf_dinov2(_state(dino), 3, 4, ls_name="scale_factor").items():
    state[wvit.OPENVLA_PREFIX["dinov2"] + k] = v
  for k, v in _timm_from_hf_siglip(_state(sig), 3).items():
    state[wvit.OPENVLA_PREFIX["siglip"] + k] = v
  path = str(tmp_path / "model.safetensors")
  common.save_safetensors(state, path)
  cfg_d, cfg_s = _cfg_dinov2(dino), _cfg_siglip(sig)
  p_d, p_s = wvit.load_openvla_towers(common.load_safetensors(path), [cfg_d, cfg_s])
  xd, xs = _pixels(2, 24, seed=1), _pixels(2, 16, seed=2)
  assert _rel(_apply(cfg_d, p_d, xd), _hf_hidden(dino, xd, -2, 5)) <= RTOL
  assert _rel(_apply(cfg_s, p_s, xs), _hf_hidden(sig, xs, -2, 0)) <= RTOL
  # the same through the single-tower loader
  p_s2 = wvit.load_vit(path, cfg_s, "timm", prefix=wvit.OPENVLA_PREFIX["siglip"])
  assert _rel(_apply(cfg_s, p_s2, xs), _hf_hidden(sig, xs, -2, 0)) <= RTOL


@pytest.mark.parity
def test_timm_dinov2_with_class_pos_row_matches_hf():
  dino = _dinov2(0)
  cfg = _cfg_dinov2(dino)
  state = _timm_from_hf_dinov2(_state(dino), 3, 0, cls_row=True)
  x = _pixels(2, 24)
  assert _rel(_apply(cfg, wvit.convert(state, cfg, "timm"), x), _hf_hidden(dino, x, -2, 1)) <= RTOL


@pytest.mark.parity
@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("src,dst", [(37, 16), (6, 4), (4, 9), (5, 5)])
def test_resize_pos_embed_matches_torch(src, dst, antialias):
  torch = _torch()
  table = np.random.default_rng(0).standard_normal((src, src, 8)).astype(np.float32)
  ref = torch.nn.functional.interpolate(torch.from_numpy(table).permute(2, 0, 1)[None], size=(dst, dst),
                                        mode="bicubic", align_corners=False, antialias=antialias)
  ref = ref[0].permute(1, 2, 0).numpy()
  ours = wvit.resize_pos_embed(table, (dst, dst), antialias=antialias)
  np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def _timm():
  _torch()
  try:
    import timm  # needs a torchvision that matches the installed torch
  except Exception as e:  # noqa: BLE001  (a mismatched torchvision raises RuntimeError, not ImportError)
    pytest.skip(f"timm not importable: {type(e).__name__}: {e}")
  return timm


@pytest.mark.parity
def test_real_timm_towers_match_ours():
  """timm's own OpenVLA tower classes (tiny shapes): get_intermediate_layers(n={depth-2})."""
  timm, torch = _timm(), _torch()
  sig = _randomize(timm.create_model("vit_so400m_patch14_siglip_224", pretrained=False, num_classes=0,
                                     embed_dim=32, depth=3, num_heads=4, mlp_ratio=1.5, img_size=16, patch_size=4))
  dino = _randomize(timm.create_model("vit_large_patch14_reg4_dinov2", pretrained=False, num_classes=0,
                                      embed_dim=32, depth=3, num_heads=4, img_size=24, patch_size=4))
  cfg_s = vit.ViTConfig(kind="siglip", image_size=16, patch_size=4, hidden_size=32, intermediate_size=48,
                        num_layers=3, num_heads=4, mlp_act="gelu")  # timm's SigLIP uses exact GELU
  cfg_d = vit.ViTConfig(kind="dinov2", image_size=24, patch_size=4, hidden_size=32, intermediate_size=128,
                        num_layers=3, num_heads=4, num_register_tokens=4, layerscale=True, use_cls_token=True,
                        mlp_act="gelu")
  for model, cfg in ((sig, cfg_s), (dino, cfg_d)):
    x = _pixels(2, cfg.image_size)
    with torch.no_grad():
      ref = model.get_intermediate_layers(torch.from_numpy(x).permute(0, 3, 1, 2), n={1})[0].numpy()
    ours = _apply(cfg, wvit.convert(_state(model), cfg, "timm"), x)
    assert ours.shape == ref.shape == (2, cfg.num_patches, 32)
    assert _rel(ours, ref) <= RTOL, cfg.kind


@pytest.mark.parity
def test_real_timm_pos_embed_resample_matches_ours():
  timm, torch = _timm(), _torch()
  from timm.layers import resample_abs_pos_embed
  table = np.random.default_rng(0).standard_normal((1, 37 * 37, 8)).astype(np.float32)
  ref = resample_abs_pos_embed(torch.from_numpy(table), new_size=(16, 16), old_size=(37, 37),
                               num_prefix_tokens=0).numpy()[0]
  ours = wvit.resize_pos_embed(table[0].reshape(37, 37, 8), (16, 16), antialias=True).reshape(256, 8)
  np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)
