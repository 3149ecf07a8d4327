"""OpenVLA/Prismatic checkpoint import (weights/openvla.py) on a tiny random checkpoint."""
import json
import os

import jax
import numpy as np
import pytest

from ddvla_jax.models import llama as llama_lib
from ddvla_jax.models import vit
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.weights import common
from ddvla_jax.weights import llama as llama_w
from ddvla_jax.weights import openvla as openvla_w
from ddvla_jax.weights import testing
from ddvla_jax.weights import vit as vit_w

LLM = llama_lib.LlamaConfig.tiny()          # vocab 512 -> V_text = 448
V_TEXT = LLM.vocab_size - 64


def _config(order=("dinov2", "siglip"), **kw):
  return vla_lib.VLAConfig(llm=LLM, vision=tuple(vit.tiny(k) for k in order), num_views=2,
                           proprio_dim=8, horizon=2, max_prompt_len=6, **kw)


CFG = _config()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
  path = str(tmp_path_factory.mktemp("openvla") / "model.safetensors")
  state = testing.write_tiny_openvla_checkpoint(path, CFG, rng=0)
  return path, state


@pytest.fixture(scope="module")
def imported(ckpt):
  return openvla_w.load_openvla(ckpt[0], CFG, 0)


def _inputs(cfg, b=2, seed=0):
  g = np.random.default_rng(seed)
  s = cfg.image_size
  return (g.integers(0, 256, (b, cfg.num_views, s, s, 3), dtype=np.uint8),
          np.array([[True, True], [True, False]]),
          g.standard_normal((b, cfg.proprio_dim)).astype(np.float32),
          g.integers(0, V_TEXT, (b, cfg.max_prompt_len)).astype(np.int32),
          np.array([[True] * 6, [True] * 4 + [False] * 2]),
          g.integers(0, cfg.num_bins + 1, (b, cfg.action_len)).astype(np.int32))


_apply = {}


def _forward(cfg, params, x):
  if cfg not in _apply:
    _apply[cfg] = jax.jit(vla_lib.VLA(cfg).apply)
  return np.asarray(_apply[cfg]({"params": params}, *x))


def _expect_error(state, cfg, tmp_path, *names):
  path = str(tmp_path / "bad.safetensors")
  common.save_safetensors(state, path)
  with pytest.raises(common.WeightImportError) as e:
    openvla_w.load_openvla(path, cfg)
  for n in names:
    assert n in str(e.value), str(e.value)
  return str(e.value)


# ----------------------------------------------------------------------------- layout

def test_checkpoint_has_openvla_names(ckpt):
  _, state = ckpt
  must = ["language_model.model.embed_tokens.weight", "language_model.lm_head.weight",
          "language_model.model.layers.0.self_attn.q_proj.weight", "language_model.model.norm.weight",
          "vision_backbone.featurizer.cls_token", "vision_backbone.featurizer.reg_token",
          "vision_backbone.featurizer.pos_embed", "vision_backbone.featurizer.blocks.0.attn.qkv.weight",
          "vision_backbone.featurizer.blocks.0.ls1.scale_factor", "vision_backbone.featurizer.norm.weight",
          "vision_backbone.fused_featurizer.patch_embed.proj.weight",
          "vision_backbone.fused_featurizer.attn_pool.latent", "vision_backbone.fused_featurizer.attn_pool.kv.weight",
          "projector.fc1.weight", "projector.fc2.bias", "projector.fc3.weight"]
  for k in must:
    assert k in state, k
  assert not any("gamma" in k for k in state)      # OpenVLA's HF port renames LayerScale gamma
  assert not any(k.startswith("vision_backbone.fused_featurizer.cls") for k in state)  # SigLIP: none
  din = 2 * 32
  assert state["projector.fc1.weight"].shape == (4 * din, din)
  assert state["projector.fc3.weight"].shape == (LLM.hidden_size, LLM.hidden_size)


# ----------------------------------------------------------------------------- import

def test_import_forward_is_deterministic(ckpt, imported):
  params, report = imported
  x = _inputs(CFG)
  out = _forward(CFG, params, x)
  assert out.shape == (2, CFG.action_len, CFG.num_bins) and np.isfinite(out).all()
  again, _ = openvla_w.load_openvla(ckpt[0], CFG, 0)
  np.testing.assert_array_equal(_forward(CFG, again, x), out)
  # The image and the proprio reach the logits (no part was left at zero).
  x2 = list(x)
  x2[0] = 255 - x[0]
  assert np.abs(_forward(CFG, params, tuple(x2)) - out).max() > 1e-4
  x2 = list(x)
  x2[2] = x[2] + 1.0
  assert np.abs(_forward(CFG, params, tuple(x2)) - out).max() > 1e-4


def test_report_lists_what_openvla_lacks(imported):
  _, report = imported
  init = set(report.initialized)
  assert {"proprio_in/kernel", "proprio_in/bias", "proprio_out/kernel", "proprio_out/bias"} <= init
  assert f"action_embed[{CFG.num_bins}]" in init
  assert not any(k.startswith(("llm/", "tower_", "projector/")) for k in init)
  assert "action_head/kernel" in report.derived
  # Blocks after the feature layer (-2 of 3 -> block 2), final norms and attn_pool are dropped.
  assert "vision_backbone.featurizer.blocks.2.attn.qkv.weight" in report.dropped
  assert "vision_backbone.fused_featurizer.attn_pool.latent" in report.dropped
  assert "vision_backbone.featurizer.blocks.1.attn.qkv.weight" not in report.dropped
  assert "initialized proprio_in/kernel" in report.summary()


def test_llm_matches_direct_llama_import(ckpt, imported):
  params, _ = imported
  direct = llama_w.load_hf_llama(ckpt[0], LLM, prefix="language_model.")
  a, b = common.flatten(params["llm"]), common.flatten(direct)
  assert set(a) == set(b)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  # ... and the towers match a direct timm import.
  for i, cfg in enumerate(CFG.vision):
    t = vit_w.load_vit(ckpt[0], cfg, "timm", prefix=openvla_w.TOWER_PREFIX[cfg.kind])
    for k, v in common.flatten(t).items():
      np.testing.assert_array_equal(common.flatten(params[f"tower_{i}"])[k], v, err_msg=k)


def test_action_rows_are_the_action_bin_tokens(ckpt, imported):
  params, report = imported
  _, state = ckpt
  ids = openvla_w.action_token_ids(V_TEXT)
  assert ids[0] == V_TEXT - 1 and ids[-1] == V_TEXT - 256  # bin 0 (lowest) -> last text id
  np.testing.assert_array_equal(report.action_token_ids, ids)
  head = np.asarray(params["action_head"]["kernel"])
  lm = state["language_model.lm_head.weight"]
  emb = state["language_model.model.embed_tokens.weight"]
  for b in (0, 1, 128, 255):
    np.testing.assert_array_equal(head[:, b], lm[V_TEXT - 1 - b])
    np.testing.assert_array_equal(params["action_embed"][b], emb[V_TEXT - 1 - b])
  np.testing.assert_allclose(params["action_embed"][256], emb[:V_TEXT].mean(0), rtol=1e-5, atol=1e-6)
  # Slicing the LM head: the action-head logits equal the LLM logits of the bin ids.
  h = np.random.default_rng(0).standard_normal((3, LLM.hidden_size)).astype(np.float32)
  full = h @ np.asarray(params["llm"]["lm_head"]["kernel"])
  np.testing.assert_allclose(h @ head, full[:, ids], rtol=1e-5, atol=1e-5)


def test_mask_init_random_and_film(ckpt):
  cfg = CFG.replace(film=True)
  params, report = openvla_w.load_openvla(ckpt[0], cfg, 3, mask_init="random")
  assert "film_proj/kernel" in report.initialized and "identity" in report.initialized["film_proj/kernel"]
  assert not np.allclose(params["action_embed"][256], 0)
  assert "random" in report.initialized["action_embed[256]"]
  assert "random" in report.initialized["proprio_in/kernel"]
  with pytest.raises(ValueError, match="mask_init"):
    openvla_w.load_openvla(ckpt[0], CFG, mask_init="zeros")


def test_init_from_given_params_keeps_their_leaves(ckpt, imported):
  flat_base = {k: np.full(v.shape, 0.5 + i, v.dtype) for i, (k, v) in
               enumerate(common.flatten(imported[0]).items())}
  base = common.unflatten(flat_base)  # stands in for e.g. the trainer's random init
  params, report = openvla_w.load_openvla(ckpt[0], CFG, base, mask_init="random")
  for k in ("proprio_in/kernel", "proprio_out/bias"):
    np.testing.assert_array_equal(common.flatten(params)[k], np.asarray(flat_base[k]))
    assert "kept" in report.initialized[k]
  np.testing.assert_array_equal(params["action_embed"][256], np.asarray(flat_base["action_embed"])[256])
  np.testing.assert_array_equal(params["action_embed"][:256], imported[0]["action_embed"][:256])
  assert "kept from the given init params" in str(report)
  with pytest.raises(ValueError, match="proprio_in"):
    openvla_w.load_openvla(ckpt[0], CFG, {"llm": {}})


def test_tower_order_is_free(ckpt, imported):
  """(siglip, dinov2) towers give the same network: fc1 rows are permuted to match."""
  params, report = imported
  cfg2 = _config(order=("siglip", "dinov2"))
  params2, report2 = openvla_w.load_openvla(ckpt[0], cfg2, 0)
  assert "projector/fc1/kernel" in report2.derived
  np.testing.assert_array_equal(params2["tower_0"]["patch_embed"]["kernel"],
                                params["tower_1"]["patch_embed"]["kernel"])
  x = _inputs(CFG)
  np.testing.assert_allclose(_forward(cfg2, params2, x), _forward(CFG, params, x), rtol=1e-4, atol=1e-5)


def test_sharded_directory_with_config_json(tmp_path, imported):
  d = str(tmp_path / "sharded")
  testing.write_tiny_openvla_checkpoint(d, CFG, rng=0, shards=3)
  assert os.path.isfile(os.path.join(d, "model.safetensors.index.json"))
  assert len([f for f in os.listdir(d) if f.endswith(".safetensors")]) == 3
  assert openvla_w.text_vocab_from_config_json(d) == V_TEXT
  params, report = openvla_w.load_openvla(d, CFG, 0)
  assert report.text_vocab_size == V_TEXT
  a, b = common.flatten(params), common.flatten(imported[0])
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  # config.json's vocab (a different V_text) moves the action rows.
  with open(os.path.join(d, "config.json")) as f:
    cj = json.load(f)
  cj["pad_to_multiple_of"] = 100
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump(cj, f)
  _, report = openvla_w.load_openvla(d, CFG, 0)
  assert report.action_token_ids[0] == LLM.vocab_size - 100 - 1


def test_openvla_dir_with_tokenizer_end_to_end(tmp_path):
  """A directory as OpenVLA ships it (shards, index, config.json, tokenizer) -> prompt -> logits."""
  from ddvla_jax import text
  d = str(tmp_path / "openvla_dir")
  testing.write_tiny_openvla_checkpoint(d, CFG, rng=2, shards=2)
  instr = ["put the bowl on the plate", "open the drawer"]
  testing.write_tiny_hf_tokenizer(d, [text.format_prompt(i) for i in instr] * 2)
  tok = text.load_text_tokenizer(d)
  assert isinstance(tok, text.HFTextTokenizer)
  text.check_vocab(tok, CFG)
  params, _ = openvla_w.load_openvla(d, CFG, 0)
  ids, valid = text.encode_prompts(tok, instr, 64)
  n = int(valid.sum(1).max())
  cfg = CFG.replace(max_prompt_len=n)
  x = list(_inputs(cfg))
  x[3], x[4] = ids[:, :n], valid[:, :n]
  out = _forward(cfg, params, tuple(x))
  assert out.shape == (2, cfg.action_len, cfg.num_bins) and np.isfinite(out).all()


def test_bf16_checkpoint_loads(tmp_path):
  ml_dtypes = pytest.importorskip("ml_dtypes")
  path = str(tmp_path / "bf16.safetensors")
  state = testing.write_tiny_openvla_checkpoint(path, CFG, rng=1, dtype=ml_dtypes.bfloat16)
  params, _ = openvla_w.load_openvla(path, CFG)
  assert params["llm"]["norm"]["scale"].dtype == np.float32
  np.testing.assert_array_equal(params["llm"]["norm"]["scale"],
                                state["language_model.model.norm.weight"].astype(np.float32))


@pytest.mark.parity
def test_llm_and_action_head_match_transformers_through_openvla_import(ckpt, tmp_path):
  """HF LlamaForCausalLM weights placed under `language_model.` in the OpenVLA layout:
  our imported LLM gives its logits, and the action head its logits at the bin ids."""
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  import jax.numpy as jnp

  from ddvla_jax import masking
  hf_cfg = transformers.LlamaConfig(
      vocab_size=LLM.vocab_size, hidden_size=LLM.hidden_size, intermediate_size=LLM.intermediate_size,
      num_hidden_layers=LLM.num_layers, num_attention_heads=LLM.num_heads,
      num_key_value_heads=LLM.num_kv_heads, rope_theta=LLM.rope_theta, rms_norm_eps=LLM.rms_norm_eps,
      tie_word_embeddings=False, attention_bias=False, mlp_bias=False)
  torch.manual_seed(0)
  model = transformers.LlamaForCausalLM(hf_cfg).eval().float()
  with torch.no_grad():
    for name, p in model.named_parameters():
      p.copy_(1.0 + 0.1 * torch.randn_like(p) if "norm" in name else 0.2 * torch.randn_like(p))
  state = {k: v for k, v in ckpt[1].items() if not k.startswith("language_model.")}
  state.update({"language_model." + k: v.detach().numpy() for k, v in model.state_dict().items()})
  path = str(tmp_path / "hf_llm.safetensors")
  common.save_safetensors(state, path)
  params, report = openvla_w.load_openvla(path, CFG, 0)

  b, s = 2, 9
  ids = np.random.default_rng(0).integers(0, LLM.vocab_size, (b, s))
  with torch.no_grad():
    ref = model(torch.tensor(ids)).logits.numpy()
  pos = jnp.broadcast_to(jnp.arange(s, dtype=jnp.int32), (b, s))
  mask = masking.attention_mask(jnp.zeros((b, s), jnp.int32), jnp.ones((b, s), bool), "causal")
  hidden, logits, _ = llama_lib.Llama(LLM).apply({"params": params["llm"]}, jnp.asarray(ids, jnp.int32),
                                                 positions=pos, attn_mask=mask)
  rel = lambda a, r: float(np.abs(np.asarray(a, np.float64) - r).max() / np.abs(r).max())  # noqa: E731
  assert rel(logits, ref) <= 1e-5
  head = np.asarray(hidden) @ np.asarray(params["action_head"]["kernel"])
  assert rel(head, ref[..., report.action_token_ids]) <= 1e-5


# ----------------------------------------------------------------------------- errors

def test_renamed_key_fails_naming_both(ckpt, tmp_path):
  state = dict(ckpt[1])
  state["projector.fc9.weight"] = state.pop("projector.fc2.weight")
  msg = _expect_error(state, CFG, tmp_path, "projector.fc2.weight", "projector.fc9.weight")
  assert "missing" in msg and "unexpected" in msg


def test_missing_keys_in_all_parts_are_one_error(ckpt, tmp_path):
  state = dict(ckpt[1])
  for k in ("language_model.model.layers.1.mlp.up_proj.weight", "vision_backbone.featurizer.reg_token",
            "vision_backbone.fused_featurizer.blocks.0.attn.qkv.bias", "projector.fc3.bias"):
    del state[k]
  state["vision_backbone.extra.weight"] = np.zeros(3, np.float32)
  _expect_error(state, CFG, tmp_path, "language_model.model.layers.1.mlp.up_proj.weight",
                "vision_backbone.featurizer.reg_token",
                "vision_backbone.fused_featurizer.blocks.0.attn.qkv.bias", "projector.fc3.bias",
                "vision_backbone.extra.weight")


def test_misshaped_key_fails_naming_it(ckpt, tmp_path):
  state = dict(ckpt[1])
  state["language_model.model.layers.0.self_attn.o_proj.weight"] = np.zeros((64, 32), np.float32)
  state["projector.fc1.bias"] = np.zeros(7, np.float32)
  msg = _expect_error(state, CFG, tmp_path, "language_model.model.layers.0.self_attn.o_proj.weight",
                      "projector.fc1.bias")
  assert "mis-shaped" in msg


def test_wrong_config_errors():
  with pytest.raises(ValueError, match="num_bins"):
    openvla_w.checkpoint_shapes(CFG.replace(num_bins=128))
  with pytest.raises(ValueError, match="dinov2"):
    openvla_w.checkpoint_shapes(_config(order=("siglip", "siglip")))
  with pytest.raises(ValueError, match="text_vocab_size"):
    openvla_w.openvla_to_params({}, CFG, text_vocab_size=LLM.vocab_size + 1)


def test_flow_head_takes_the_backbone_and_keeps_its_own_projections(ckpt, imported):
  """`:PRESET,flow` with init_from: the LLM, towers and projector come from the checkpoint as for
  the token head; the flow projections (no LM counterpart) are kept from the given init. The
  importer once always derived the token head's action_embed / action_head and refused the tree."""
  import flax.linen as nn
  cfg = CFG.replace(action_head="flow")
  abstract = jax.eval_shape(lambda: nn.unbox(vla_lib.init_params(cfg, jax.random.key(5))))
  init = jax.tree_util.tree_map(lambda a: np.full(a.shape, 0.25, a.dtype), abstract)  # stands in for a random init
  params, report = openvla_w.load_openvla(ckpt[0], cfg, init)
  flat, flat_init, flat_tok = common.flatten(params), common.flatten(init), common.flatten(imported[0])
  assert not any(k.startswith(("action_embed", "action_head")) for k in flat)
  for k in ("action_in/kernel", "action_out/kernel", "time_in/kernel", "time_out/bias"):
    np.testing.assert_array_equal(flat[k], np.asarray(flat_init[k]))
    assert "kept" in report.initialized[k]
  for k in flat_tok:
    if k.startswith(("llm/", "tower_", "projector/")):
      np.testing.assert_array_equal(flat[k], flat_tok[k], err_msg=k)
  # The tree is exactly the flow config's (common.assign checked it); the flow forward itself is
  # tested in test_heads.py.
  assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(init)
