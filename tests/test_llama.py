"""Llama backbone: HF parity, exact prefix KV cache, AR cache, scan layout, numerics, weight import."""
import functools
import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax import masking
from ddvla_jax.models import llama as L
from ddvla_jax.weights import common
from ddvla_jax.weights import llama as WL

CFG = L.LlamaConfig(vocab_size=97, hidden_size=64, intermediate_size=96, num_layers=2, num_heads=4,
                    num_kv_heads=2, rope_theta=500.0)


@functools.lru_cache(maxsize=None)
def _apply(config):
  """Jitted `Llama(config).apply` (eager flax apply is slow on CPU)."""
  return jax.jit(L.Llama(config).apply, static_argnames=("return_logits", "write_cache"))


@functools.lru_cache(maxsize=None)
def _init(config, seed=0):
  """HF-like random params (std 0.02, unit norm scales) in the model's param layout.

  Built with numpy on `param_template` (abstract init): a jitted `init` spends
  ~10-15 s compiling threefry on a loaded 2-core CPU.
  """
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda x: jnp.asarray(
      np.ones(x.shape) if x.ndim == 1 else 0.02 * rng.standard_normal(x.shape), x.dtype),
      WL.param_template(config))


def _randomize(params, seed=1, scale=0.2):
  """Larger-than-init random weights (incl. norm scales) so errors are not hidden by tiny values."""
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda x: jnp.asarray(
      1.0 + 0.1 * rng.standard_normal(x.shape) if x.ndim == 1 else
      scale * rng.standard_normal(x.shape), x.dtype), params)


def _positions(b, s):
  return jnp.broadcast_to(jnp.arange(s, dtype=jnp.int32), (b, s))


def _causal(b, s):
  return jnp.broadcast_to(jnp.tril(jnp.ones((s, s), bool)), (b, s, s))


def _rel(a, b):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.abs(a - b).max() / np.abs(b).max())


# ----------------------------------------------------------------------------- parity

def _hf_llama(cfg, rope=None, **hf_kwargs):
  """(torch, random transformers LlamaForCausalLM for `cfg`, its state dict, our params).

  rope: HF rope dict ({'rope_type': ..., ...}) or None; given as transformers
  5's `rope_parameters`, or 4's `rope_theta` + `rope_scaling`.
  """
  import inspect
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  if "rope_parameters" in inspect.signature(transformers.LlamaConfig.__init__).parameters:
    hf_kwargs["rope_parameters"] = {"rope_type": "default", **(rope or {}), "rope_theta": cfg.rope_theta}
  else:
    hf_kwargs.update(rope_theta=cfg.rope_theta, rope_scaling=rope)
  hf_cfg = transformers.LlamaConfig(
      vocab_size=cfg.vocab_size, hidden_size=cfg.hidden_size,
      intermediate_size=cfg.intermediate_size, num_hidden_layers=cfg.num_layers,
      num_attention_heads=cfg.num_heads, num_key_value_heads=cfg.num_kv_heads,
      rms_norm_eps=cfg.rms_norm_eps, tie_word_embeddings=cfg.tie_embeddings,
      attention_bias=False, mlp_bias=False, **hf_kwargs)
  torch.manual_seed(0)
  model = transformers.LlamaForCausalLM(hf_cfg).eval().float()
  with torch.no_grad():  # non-trivial norm scales and larger weights than HF init
    for name, p in model.named_parameters():
      p.copy_(1.0 + 0.1 * torch.randn_like(p) if "norm" in name else 0.2 * torch.randn_like(p))
  sd = {k: v.detach().numpy() for k, v in model.state_dict().items()}
  params = common.assign(WL.param_template(cfg), WL.hf_to_params(sd, cfg))
  return torch, model, sd, params


@pytest.mark.parity
@pytest.mark.parametrize("tied,fused", [(False, False), (True, False), (False, True)])
def test_logits_match_transformers(tied, fused):
  cfg = CFG.replace(tie_embeddings=tied, fused_projections=fused)
  torch, model, sd, params = _hf_llama(cfg)

  b, s = 2, 11
  ids = np.random.default_rng(0).integers(0, cfg.vocab_size, (b, s))
  with torch.no_grad():
    ref = model(torch.tensor(ids)).logits.numpy()
  hidden, logits, _ = L.Llama(cfg).apply({"params": params}, jnp.asarray(ids, jnp.int32),
                                         positions=_positions(b, s), attn_mask=_causal(b, s))
  assert logits.dtype == jnp.float32 and hidden.shape == (b, s, cfg.hidden_size)
  assert _rel(logits, ref) <= 1e-5, _rel(logits, ref)
  # Explicit, offset RoPE positions (what a cached or padded pass feeds).
  pos = np.arange(s)[None].repeat(b, 0) + np.array([[3], [17]])
  with torch.no_grad():
    ref = model(torch.tensor(ids), position_ids=torch.tensor(pos)).logits.numpy()
  _, logits, _ = L.Llama(cfg).apply({"params": params}, jnp.asarray(ids, jnp.int32),
                                    positions=jnp.asarray(pos, jnp.int32), attn_mask=_causal(b, s))
  assert _rel(logits, ref) <= 1e-5, _rel(logits, ref)

  back = WL.params_to_hf(params, cfg)
  for k, v in back.items():
    np.testing.assert_array_equal(v, sd[k], err_msg=k)


# RoPE scalings whose llama3 band edges (original_max / high, original_max / low = 16, 64)
# split CFG's 8 frequencies (head_dim 16, theta 500; wavelengths 6.3 .. 1435) into all
# three bands: 2 kept, 1 blended, 5 divided by the factor.
LLAMA3 = {"rope_type": "llama3", "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0,
          "original_max_position_embeddings": 64}
LINEAR = {"rope_type": "linear", "factor": 4.0}


@pytest.mark.parity
@pytest.mark.parametrize("rope", [LINEAR, LLAMA3], ids=["linear", "llama3"])
def test_rope_scaling_matches_transformers(rope):
  cfg = CFG.replace(rope_scaling=rope)
  torch, model, _, params = _hf_llama(cfg, rope, max_position_embeddings=1024)
  b, s = 2, 11
  ids = np.random.default_rng(8).integers(0, cfg.vocab_size, (b, s))
  # Up to position 70, past original_max = 64. Not much further: torch's float32 pow leaves
  # 3 of these 8 inverse frequencies 1 ulp off the correctly rounded ones XLA folds under
  # jit, and that phase drift grows with the position (1.6e-5 in the logits near 300).
  pos = np.arange(s)[None].repeat(b, 0) + np.array([[5], [60]])
  with torch.no_grad():
    ref = model(torch.tensor(ids), position_ids=torch.tensor(pos)).logits.numpy()
  kw = dict(positions=jnp.asarray(pos, jnp.int32), attn_mask=_causal(b, s))
  _, logits, _ = _apply(cfg)({"params": params}, jnp.asarray(ids, jnp.int32), **kw)
  assert _rel(logits, ref) <= 1e-5, _rel(logits, ref)
  _, unscaled, _ = _apply(CFG)({"params": params}, jnp.asarray(ids, jnp.int32), **kw)
  assert _rel(unscaled, ref) > 1e-2  # the scaling matters at these positions


def test_llama3_inv_freq_bands():
  base = np.asarray(L.rope_inv_freq(16, 500.0))
  scaled = np.asarray(L.rope_inv_freq(16, 500.0, L.RopeScaling.from_hf(LLAMA3)))
  wavelen = 2 * np.pi / base
  keep, scale = wavelen < 16, wavelen > 64
  blend = ~keep & ~scale
  assert keep.sum() == 2 and blend.sum() == 1 and scale.sum() == 5
  np.testing.assert_array_equal(scaled[keep], base[keep])
  np.testing.assert_allclose(scaled[scale], base[scale] / 8, rtol=1e-6)
  # Blend weight (64 / wavelen - 1) / 3 between base / 8 and base.
  w = (64 / wavelen[blend] - 1) / 3
  np.testing.assert_allclose(scaled[blend], (1 - w) * base[blend] / 8 + w * base[blend], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(L.rope_inv_freq(16, 500.0, L.RopeScaling.from_hf(LINEAR))), base / 4,
                             rtol=1e-7)


def test_rope_scaling_config_roundtrip_and_errors():
  cfg = CFG.replace(rope_scaling=LLAMA3)
  assert cfg.rope_scaling == L.RopeScaling("llama3", 8.0, 1.0, 4.0, 64)
  d = json.loads(json.dumps(cfg.to_dict()))
  assert L.LlamaConfig.from_dict(d) == cfg and hash(cfg) != hash(CFG)
  # Unset, the key is left out: configs saved before rope scaling existed still compare equal.
  assert "rope_scaling" not in CFG.to_dict()
  with pytest.raises(ValueError, match="rope_scaling type 'yarn' is not implemented"):
    CFG.replace(rope_scaling={"rope_type": "yarn", "factor": 4.0})
  with pytest.raises(ValueError, match=r"keys \['beta_fast'\] that are not implemented"):
    CFG.replace(rope_scaling={**LLAMA3, "beta_fast": 32})
  with pytest.raises(ValueError, match="factor must be a float > 0"):
    L.RopeScaling("linear", 0.0)


HF_BASE = {"model_type": "llama", "vocab_size": 97, "hidden_size": 64, "intermediate_size": 96,
           "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2,
           "rope_theta": 500.0, "rms_norm_eps": 1e-5, "hidden_act": "silu",
           "tie_word_embeddings": False, "max_position_embeddings": 2048}


@pytest.mark.parametrize("extra,match", [
    ({"rope_scaling": {"rope_type": "yarn", "factor": 4.0}}, "rope_scaling type 'yarn' is not implemented"),
    ({"rope_scaling": {"type": "dynamic", "factor": 2.0}}, "rope_scaling type 'dynamic'"),
    ({"rope_parameters": {"rope_type": "longrope", "rope_theta": 500.0}}, "'longrope'"),
    ({"attention_bias": True}, "attention_bias=True"),
    ({"mlp_bias": True}, "mlp_bias=True"),
    ({"hidden_act": "gelu"}, "hidden_act 'gelu'"),
    ({"partial_rotary_factor": 0.5}, "partial_rotary_factor=0.5"),
    ({"model_type": "mistral", "sliding_window": 4096}, "model_type 'mistral' is not 'llama'"),
])
def test_config_from_hf_refuses_unimplemented_features(extra, match):
  with pytest.raises(common.WeightImportError, match=match) as e:
    WL.config_from_hf({**HF_BASE, **extra})
  assert "\n" not in str(e.value)


def test_config_from_hf_reads_both_rope_generations():
  assert WL.config_from_hf(HF_BASE) == CFG
  v4 = WL.config_from_hf({**HF_BASE, "rope_scaling": LLAMA3})
  v5 = WL.config_from_hf({**{k: v for k, v in HF_BASE.items() if k != "rope_theta"},
                          "rope_parameters": {**LLAMA3, "rope_theta": 500.0}})
  assert v4 == v5 == CFG.replace(rope_scaling=LLAMA3)
  legacy = WL.config_from_hf({**HF_BASE, "rope_scaling": {"type": "linear", "factor": 2.0}})
  assert legacy.rope_scaling == L.RopeScaling("linear", 2.0)
  assert WL.config_from_hf({**HF_BASE, "rope_scaling": None}).rope_scaling is None
  no_orig = {k: v for k, v in LLAMA3.items() if k != "original_max_position_embeddings"}
  assert WL.config_from_hf({**HF_BASE, "rope_scaling": no_orig}).rope_scaling.original_max_position == 2048


def test_load_hf_llama_checks_the_config_json_beside_the_weights(tmp_path):
  common.save_safetensors(WL.params_to_hf(_init(CFG), CFG), str(tmp_path / "model.safetensors"))
  write = lambda d: (tmp_path / "config.json").write_text(json.dumps(d))  # noqa: E731
  write(HF_BASE)
  WL.load_hf_llama(str(tmp_path), CFG)  # agrees: loads
  assert WL.hf_llama_config(str(tmp_path / "model.safetensors")) == CFG
  write({**HF_BASE, "rope_scaling": LLAMA3})  # tensors alone would load and give wrong logits
  with pytest.raises(common.WeightImportError, match="rope scaling .*llama3.* vs rope_scaling=None"):
    WL.load_hf_llama(str(tmp_path), CFG)
  WL.load_hf_llama(str(tmp_path), CFG.replace(rope_scaling=LLAMA3))
  write({**HF_BASE, "rope_scaling": {"rope_type": "yarn", "factor": 4.0}})
  with pytest.raises(common.WeightImportError, match="unsupported Llama config: rope_scaling type 'yarn'"):
    WL.load_hf_llama(str(tmp_path), CFG)
  write({**HF_BASE, "hidden_size": 128, "rms_norm_eps": 1e-6})
  with pytest.raises(common.WeightImportError,
                     match=r"hidden_size=128 vs hidden_size=64; rms_norm_eps=1e-06 vs rms_norm_eps=1e-05"):
    WL.load_hf_llama(str(tmp_path), CFG)


# ----------------------------------------------------------------------------- cache

def _segments(b, p, l):
  seg = jnp.concatenate([jnp.zeros((b, p), jnp.int32), jnp.ones((b, l), jnp.int32)], axis=1)
  return seg


def test_exact_prefix_cache_equals_full_pass():
  cfg = CFG
  fwd = _apply(cfg)
  params = {"params": _randomize(_init(cfg))}
  b, p, l = 2, 7, 5
  rng = np.random.default_rng(1)
  prefix = jnp.asarray(rng.integers(0, cfg.vocab_size, (b, p)), jnp.int32)
  seg = _segments(b, p, l)
  valid = jnp.ones((b, p + l), bool).at[1, :2].set(False)  # row 1: left-padded prefix
  pos = jnp.maximum(jnp.cumsum(valid, axis=1) - 1, 0).astype(jnp.int32)

  cache = L.init_cache(cfg, b, p + l)
  kv_valid = valid & (jnp.arange(p + l) < p)[None]  # action slots not written yet
  m_prefix = masking.attention_mask(seg[:, :p], valid[:, :p], kv_segment_ids=seg,
                                    kv_valid=kv_valid)
  h_pre, _, cache = fwd(params, prefix, positions=pos[:, :p], attn_mask=m_prefix,
                                cache=cache, cache_index=0, return_logits=False)
  assert cache[0]["k"].shape == (b, cfg.num_kv_heads, p + l, cfg.head_dim)
  m_act = masking.attention_mask(seg[:, p:], valid[:, p:], kv_segment_ids=seg, kv_valid=valid)

  full_mask = masking.attention_mask(seg, valid)
  # Two diffusion steps with different action inputs: the second overwrites the first's slots.
  for step in range(2):
    actions = jnp.asarray(rng.integers(0, cfg.vocab_size, (b, l)), jnp.int32)
    h_act, lg_act, new_cache = fwd(params, actions, positions=pos[:, p:],
                                           attn_mask=m_act, cache=cache,
                                           cache_index=jnp.int32(p))
    h_full, lg_full, _ = fwd(params, jnp.concatenate([prefix, actions], 1),
                                     positions=pos, attn_mask=full_mask)
    assert _rel(lg_act, lg_full[:, p:]) <= 1e-5
    assert _rel(h_act, h_full[:, p:]) <= 1e-5
    # The prefix cache is exact: prefix hiddens do not depend on the actions.
    ok = valid[:, :p]
    assert _rel(np.asarray(h_pre)[ok], np.asarray(h_full[:, :p])[ok]) <= 1e-5
    # Prefix slots are untouched by the action pass.
    np.testing.assert_array_equal(new_cache[1]["k"][:, :, :p], cache[1]["k"][:, :, :p])
    # Read-only cache (no writes, keys = [cache slots, new tokens]) gives the same.
    m_ro = jnp.concatenate([m_act, jnp.ones((b, l, l), bool)], axis=2).at[:, :, p:p + l].set(False)
    h_ro, lg_ro, same = fwd(params, actions, positions=pos[:, p:], attn_mask=m_ro, cache=cache,
                            write_cache=False)
    jax.tree.map(np.testing.assert_array_equal, same, cache)  # returned unchanged
    assert _rel(lg_ro, lg_full[:, p:]) <= 1e-5


def test_ar_cache_decode_equals_causal_pass():
  cfg = CFG
  model = L.Llama(cfg)
  params = {"params": _randomize(_init(cfg))}
  b, s = 2, 9
  ids = jnp.asarray(np.random.default_rng(2).integers(0, cfg.vocab_size, (b, s)), jnp.int32)
  _, full, _ = model.apply(params, ids, positions=_positions(b, s), attn_mask=_causal(b, s))

  step = jax.jit(lambda c, tok, t: model.apply(
      params, tok, positions=jnp.full((b, 1), t, jnp.int32),
      attn_mask=jnp.broadcast_to(jnp.arange(s) <= t, (b, 1, s)), cache=c, cache_index=t))
  cache = L.init_cache(cfg, b, s)
  out = []
  for t in range(s):
    _, lg, cache = step(cache, ids[:, t:t + 1], jnp.int32(t))
    out.append(lg)
  assert _rel(jnp.concatenate(out, 1), full) <= 1e-5


def test_cache_shape_errors():
  cfg = CFG
  model = L.Llama(cfg)
  params = {"params": _init(cfg)}
  cache = L.init_cache(cfg, 1, 8)
  ids = jnp.zeros((1, 3), jnp.int32)
  with pytest.raises(ValueError, match="attn_mask"):  # mask over S, not max_len
    model.apply(params, ids, positions=_positions(1, 3), attn_mask=_causal(1, 3), cache=cache,
                cache_index=0)
  with pytest.raises(ValueError, match="cache_index"):
    model.apply(params, ids, positions=_positions(1, 3), attn_mask=jnp.ones((1, 3, 8), bool),
                cache=cache)


# ----------------------------------------------------------------------------- layouts

def test_scan_layers_matches_unrolled_including_cache():
  cfg = CFG
  params = _randomize(_init(cfg))
  scfg = cfg.replace(scan_layers=True, remat=True, remat_policy="dots_with_no_batch_dims_saveable")
  sparams = L.stack_layer_params(params, cfg.num_layers)
  # Stacked params have exactly the scanned model's shapes.
  assert jax.tree.map(jnp.shape, sparams) == jax.tree.map(jnp.shape, _init(scfg))
  b, p, l = 2, 6, 4
  ids = jnp.asarray(np.random.default_rng(3).integers(0, cfg.vocab_size, (b, p + l)), jnp.int32)
  seg = _segments(b, p, l)
  valid = jnp.ones((b, p + l), bool)
  mask = masking.attention_mask(seg, valid)
  pos = _positions(b, p + l)
  _, ref, _ = _apply(cfg)({"params": params}, ids, positions=pos, attn_mask=mask)
  _, out, _ = _apply(scfg)({"params": sparams}, ids, positions=pos, attn_mask=mask)
  assert _rel(out, ref) <= 1e-5

  cache = L.init_cache(scfg, b, p + l)
  assert cache["k"].shape == (cfg.num_layers, b, cfg.num_kv_heads, p + l, cfg.head_dim)
  _, _, cache = _apply(scfg)(
      {"params": sparams}, ids[:, :p], positions=pos[:, :p], cache=cache, cache_index=0,
      attn_mask=masking.attention_mask(seg[:, :p], valid[:, :p], kv_segment_ids=seg,
                                       kv_valid=jnp.broadcast_to(jnp.arange(p + l) < p, (b, p + l))))
  _, out_c, _ = _apply(scfg)(
      {"params": sparams}, ids[:, p:], positions=pos[:, p:], cache=cache, cache_index=p,
      attn_mask=masking.attention_mask(seg[:, p:], valid[:, p:], kv_segment_ids=seg,
                                       kv_valid=valid))
  assert _rel(out_c, ref[:, p:]) <= 1e-5
  _, out_ro, _ = _apply(scfg)(  # read-only over a prefix-only cache of max_len P
      {"params": sparams}, ids[:, p:], positions=pos[:, p:], write_cache=False,
      cache=jax.tree.map(lambda x: x[:, :, :, :p], cache), attn_mask=jnp.ones((b, l, p + l), bool))
  assert _rel(out_ro, ref[:, p:]) <= 1e-5

  back = L.unstack_layer_params(sparams)
  jax.tree.map(np.testing.assert_array_equal, back, params)


def test_remat_scan_gradients_match_unrolled():
  cfg = CFG
  params = _randomize(_init(cfg))
  scfg = cfg.replace(scan_layers=True, remat=True)
  b, s = 2, 6
  ids = jnp.asarray(np.random.default_rng(6).integers(0, cfg.vocab_size, (b, s)), jnp.int32)
  kw = dict(positions=_positions(b, s), attn_mask=_causal(b, s))

  def loss(c):
    def f(p):
      logits = L.Llama(c).apply({"params": p}, ids, **kw)[1]
      return jnp.mean(jax.nn.log_softmax(logits)[..., 0])
    return jax.jit(jax.grad(f))

  ref = loss(cfg)(params)
  out = L.unstack_layer_params(loss(scfg)(L.stack_layer_params(params, cfg.num_layers)))
  flat_ref, flat_out = common.flatten(ref), common.flatten(out)
  for name in flat_ref:
    assert _rel(flat_out[name], flat_ref[name]) <= 1e-5, name


def test_fused_projections_match_separate():
  cfg = CFG
  params = _randomize(_init(cfg))
  fcfg = cfg.replace(fused_projections=True)
  fparams = L.fuse_projection_params(params, cfg)
  assert jax.tree.map(jnp.shape, fparams) == jax.tree.map(jnp.shape, _init(fcfg))
  jax.tree.map(np.testing.assert_array_equal, L.unfuse_projection_params(fparams, cfg), params)
  b, s = 2, 7
  ids = jnp.asarray(np.random.default_rng(5).integers(0, cfg.vocab_size, (b, s)), jnp.int32)
  kw = dict(positions=_positions(b, s), attn_mask=_causal(b, s))
  _, ref, _ = _apply(cfg)({"params": params}, ids, **kw)
  _, out, _ = _apply(fcfg)({"params": fparams}, ids, **kw)
  assert _rel(out, ref) <= 1e-5
  # Scanned + fused: the helpers compose in either order.
  sfcfg = fcfg.replace(scan_layers=True)
  sf = L.fuse_projection_params(L.stack_layer_params(params, cfg.num_layers), cfg)
  jax.tree.map(np.testing.assert_array_equal, sf,
               L.stack_layer_params(fparams, cfg.num_layers))
  _, out_s, _ = _apply(sfcfg)({"params": sf}, ids, **kw)
  assert _rel(out_s, ref) <= 1e-5
  # HF export reads every layout.
  hf = WL.params_to_hf(params, cfg)
  for layout in (fparams, sf):
    jax.tree.map(np.testing.assert_array_equal, WL.params_to_hf(layout, cfg), hf)


def test_inputs_embeds_and_embed_method_match_ids():
  cfg = CFG
  model = L.Llama(cfg)
  params = {"params": _randomize(_init(cfg))}
  ids = jnp.asarray([[3, 1, 4, 1, 5]], jnp.int32)
  emb = model.apply(params, ids, method=L.Llama.embed)
  np.testing.assert_array_equal(emb[0, 2], params["params"]["embed_tokens"]["embedding"][4])
  kw = dict(positions=_positions(1, 5), attn_mask=_causal(1, 5))
  _, a, _ = model.apply(params, ids, **kw)
  _, b, _ = model.apply(params, inputs_embeds=emb, **kw)
  np.testing.assert_array_equal(a, b)
  h, none, _ = model.apply(params, ids, return_logits=False, **kw)
  assert none is None
  np.testing.assert_allclose(model.apply(params, h, method=L.Llama.logits), a, rtol=1e-6)
  with pytest.raises(ValueError, match="exactly one"):
    model.apply(params, ids, inputs_embeds=emb, **kw)
  with pytest.raises(ValueError, match="exactly one"):
    model.apply(params, **kw)
  with pytest.raises(ValueError, match="positions"):
    model.apply(params, ids, positions=_positions(1, 4), attn_mask=_causal(1, 5))


# ----------------------------------------------------------------------------- numerics

def test_bf16_compute_close_to_fp32():
  params = {"params": _init(CFG)}  # fp32 params, only the compute dtype changes
  b, s = 2, 8
  ids = jnp.asarray(np.random.default_rng(4).integers(0, CFG.vocab_size, (b, s)), jnp.int32)
  kw = dict(positions=_positions(b, s), attn_mask=_causal(b, s))
  h32, ref, _ = _apply(CFG)(params, ids, **kw)
  h16, out, _ = _apply(CFG.replace(dtype=jnp.bfloat16))(params, ids, **kw)
  assert h16.dtype == jnp.bfloat16 and out.dtype == jnp.float32
  assert np.isfinite(np.asarray(out)).all()
  assert _rel(out, ref) < 3e-2, _rel(out, ref)
  # bf16 storage too (the serving setup); params cast through `assign`.
  cfg16 = CFG.replace(dtype=jnp.bfloat16, param_dtype=jnp.bfloat16)
  p16 = common.assign(WL.param_template(cfg16), params["params"])
  assert common.flatten(p16)["norm/scale"].dtype == jnp.bfloat16
  _, out16, _ = _apply(cfg16)({"params": p16}, ids, **kw)
  assert _rel(out16, ref) < 3e-2, _rel(out16, ref)
  cache = L.init_cache(cfg16, b, s)
  assert cache[0]["k"].dtype == jnp.bfloat16


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_fully_masked_row_is_finite(dtype):
  cfg = CFG.replace(dtype=dtype)
  params = {"params": _init(cfg)}
  b, s = 1, 5
  mask = _causal(b, s).at[:, 2, :].set(False)
  hidden, logits, _ = _apply(cfg)(params, jnp.ones((b, s), jnp.int32),
                                         positions=_positions(b, s), attn_mask=mask)
  assert np.isfinite(np.asarray(hidden, np.float32)).all()
  assert np.isfinite(np.asarray(logits)).all()


def test_partition_specs_on_every_param():
  allowed = {"vocab", "embed", "mlp", "heads", "kv_heads", "head_dim", "layers"}
  for cfg in (CFG, CFG.replace(scan_layers=True), CFG.replace(tie_embeddings=True),
              CFG.replace(fused_projections=True, scan_layers=True)):
    ids = jnp.zeros((1, 3), jnp.int32)
    boxed = jax.eval_shape(lambda: L.Llama(cfg).init(jax.random.key(0), ids, positions=ids,
                                                     attn_mask=jnp.ones((1, 3, 3), bool)))
    specs = nn.get_partition_spec(boxed)["params"]
    shapes = nn.meta.unbox(boxed)["params"]
    flat_specs = common.flatten(specs)
    flat_shapes = common.flatten(shapes)
    assert set(flat_specs) == set(flat_shapes)
    for name, spec in flat_specs.items():
      assert isinstance(spec, jax.sharding.PartitionSpec), name
      assert len(spec) == flat_shapes[name].ndim, name
      assert set(spec) - {None} <= allowed, (name, spec)
      # Only the fused layout's q/k/v-group and gate/up axes are unsharded.
      assert (None in spec) == (name.endswith(("qkv_proj", "gate_up_proj"))), (name, spec)
      if cfg.scan_layers and name.startswith("layers/"):
        assert spec[0] == "layers", name
    assert ("lm_head/kernel" in flat_specs) != cfg.tie_embeddings
  mesh = jax.sharding.Mesh(np.array(jax.devices()[:8]).reshape(2, 4), ("data", "fsdp"))
  rules = (("embed", "fsdp"), ("vocab", None), ("mlp", None), ("heads", None), ("kv_heads", None),
           ("head_dim", None), ("layers", None))
  shardings = nn.logical_to_mesh_sharding(nn.get_partition_spec(boxed), mesh, rules)
  assert all(isinstance(x, jax.sharding.NamedSharding) for x in jax.tree.leaves(shardings))


def test_config_roundtrip_and_presets():
  cfg = CFG.replace(dtype=jnp.bfloat16, scan_layers=True)
  d = json.loads(json.dumps(cfg.to_dict()))
  assert L.LlamaConfig.from_dict(d) == cfg
  assert d["head_dim"] == 16 and d["dtype"] == "bfloat16"
  c7 = L.llama2_7b()
  assert (c7.num_layers, c7.hidden_size, c7.intermediate_size, c7.num_heads, c7.vocab_size,
          c7.head_dim) == (32, 4096, 11008, 32, 32064, 128)
  c1 = L.tinyllama_1b()
  assert (c1.num_layers, c1.hidden_size, c1.intermediate_size, c1.num_kv_heads) == (22, 2048, 5632, 4)
  with pytest.raises(ValueError, match="num_kv_heads"):
    L.LlamaConfig(vocab_size=8, hidden_size=64, intermediate_size=8, num_layers=1, num_heads=4,
                  num_kv_heads=3)
  with pytest.raises(ValueError, match="remat_policy"):
    CFG.replace(remat_policy="bogus")
  with pytest.raises(ValueError, match="unknown keys"):
    L.LlamaConfig.from_dict({**d, "bogus": 1})


# ----------------------------------------------------------------------------- weight import

def test_hf_conversion_errors_list_all_bad_keys():
  sd = WL.params_to_hf(_init(CFG), CFG)
  del sd["model.layers.1.mlp.up_proj.weight"]
  sd["model.layers.0.self_attn.q_proj.weight"] = np.zeros((3, 64), np.float32)
  sd["model.layers.0.self_attn.q_bias"] = np.zeros((64,), np.float32)
  sd["model.layers.0.self_attn.rotary_emb.inv_freq"] = np.zeros((8,), np.float32)  # ignored
  with pytest.raises(common.WeightImportError) as e:
    WL.hf_to_params(sd, CFG)
  msg = str(e.value)
  assert "1 missing, 1 unexpected, 1 mis-shaped" in msg
  assert "model.layers.1.mlp.up_proj.weight [96, 64]" in msg
  assert "model.layers.0.self_attn.q_bias [64]" in msg
  assert "model.layers.0.self_attn.q_proj.weight [3, 64] vs [64, 64]" in msg
  assert "inv_freq" not in msg


def test_assign_errors_list_all_bad_keys_and_casts():
  template = _init(CFG)
  flat = {k: np.asarray(v) for k, v in common.flatten(template).items()}
  out = common.assign(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.bfloat16),
                                   template), flat)
  assert common.flatten(out)["norm/scale"].dtype == jnp.bfloat16
  assert isinstance(out["layers_0"], dict)  # nested in, nested out
  flat.pop("norm/scale")
  flat["extra/kernel"] = np.zeros((2, 2))
  flat["lm_head/kernel"] = np.zeros((64, 5))
  with pytest.raises(common.WeightImportError) as e:
    common.assign(template, flat)
  msg = str(e.value)
  assert "norm/scale [64]" in msg and "extra/kernel [2, 2]" in msg
  assert "lm_head/kernel [64, 5] vs [64, 97]" in msg


def test_load_hf_llama_from_safetensors_shards(tmp_path):
  import ml_dtypes
  params = _randomize(_init(CFG))
  sd = WL.params_to_hf(params, CFG, prefix="language_model.")
  sd["vision_backbone.proj.weight"] = np.ones((3, 3), np.float32)  # another converter's key
  names = sorted(sd)
  half = len(names) // 2
  shards = {"model-00001-of-00002.safetensors": names[:half],
            "model-00002-of-00002.safetensors": names[half:]}
  for file, keys in shards.items():
    common.save_safetensors({k: sd[k].astype(ml_dtypes.bfloat16) for k in keys},
                            os.path.join(tmp_path, file))
  with open(os.path.join(tmp_path, "model.safetensors.index.json"), "w") as f:
    json.dump({"weight_map": {k: file for file, keys in shards.items() for k in keys}}, f)

  loaded = common.load_safetensors(str(tmp_path))
  assert set(loaded) == set(sd) and loaded[names[0]].dtype == ml_dtypes.bfloat16
  out = WL.load_hf_llama(str(tmp_path), CFG, prefix="language_model.")
  ref = jax.tree.map(lambda x: np.asarray(x).astype(ml_dtypes.bfloat16).astype(np.float32), params)
  jax.tree.map(np.testing.assert_array_equal, out, ref)
  assert common.flatten(out)["norm/scale"].dtype == np.float32

  scfg = CFG.replace(scan_layers=True)
  out_s = WL.load_hf_llama(str(tmp_path), scfg, prefix="language_model.")
  assert out_s["layers"]["attn"]["q_proj"].shape == (2, 64, 4, 16)
