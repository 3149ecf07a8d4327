"""Weight-only int8 / fp8 serving (ddvla_jax/quantize.py, `DecodeConfig.weights`): dequantization
error bounds, the fused (x @ q) * s matmul, the param-tree conversion, the Policy switch, and decoded
tokens of a trained tiny model (slow)."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax import benchmarking as bench
from ddvla_jax import decoding, quantize
from ddvla_jax.models import llama as llama_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.weights import random as random_weights


def _towerless(**kw):
  """The tiny preset without towers or proprio (fp32): a VLA that compiles in seconds."""
  return vla_lib.preset("tiny", **kw).replace(vision=(), num_views=1, proprio_dim=0)


# (kernel shape, input axes, einsum of models/llama.py) for every kind of Llama kernel.
KERNELS = [((64, 4, 16), 1, "bsd,dhk->bshk"), ((4, 16, 64), 2, "bshk,hkd->bsd"), ((64, 2, 4, 16), 1, "bsd,dngk->bsngk"),
           ((64, 2, 96), 1, "bsd,dtf->bstf"), ((96, 64), 1, "bsf,fd->bsd")]


@pytest.mark.parametrize("shape,axes,eq", KERNELS)
def test_dequantize_within_tolerance(shape, axes, eq):
  w = jax.random.normal(jax.random.key(0), shape, jnp.float32) * jnp.linspace(0.01, 1.0, shape[-1])
  w = w.at[..., 0].set(0.0)  # an all-zero output channel gets scale 1, not a division by zero
  out_shape = shape[axes:]
  for fmt, dtype in (("int8", jnp.int8), ("fp8", jnp.float8_e4m3fn)):
    qw = quantize.quantize(w, fmt, axes)
    assert qw.q.shape == shape and qw.q.dtype == dtype and qw.format == fmt
    assert qw.scale.shape == (1,) * axes + out_shape and qw.output_scale().shape == out_shape
    err = np.abs(np.asarray(qw.astype(jnp.float32) - w))
    scale = np.asarray(qw.scale)
    if fmt == "int8":  # round to nearest: at most half a step of the channel's scale
      assert np.all(err <= 0.5 * scale + 1e-7)
    else:  # e4m3: 3 mantissa bits, relative error <= 2^-4 (plus the subnormal step 2^-9 x scale)
      assert np.all(err <= 2 ** -4 * np.abs(np.asarray(w)) + 2 ** -9 * scale + 1e-7)
    assert np.all(np.asarray(qw.astype(jnp.float32))[..., 0] == 0)
    # Relative to the channel's largest weight, int8 is within 1/254 and fp8 within 1/16.
    bound = {"int8": 1 / 254, "fp8": 1 / 16}[fmt]
    assert np.all(err <= bound * np.max(np.abs(np.asarray(w)), axis=tuple(range(axes)), keepdims=True) + 1e-7)
  # The matmul applies the scale to the output: equal to x @ dequantized w.
  x = jax.random.normal(jax.random.key(1), (2, 3) + shape[:axes], jnp.float32)
  qw = quantize.quantize(w, "int8", axes)
  np.testing.assert_allclose(llama_lib.dense(eq, x, qw, jnp.float32),
                             jnp.einsum(eq, x, qw.astype(jnp.float32)), rtol=1e-5, atol=1e-5)
  with pytest.MonkeyPatch.context() as mp:  # the other place for the scale (DDVLA_DEQUANT), same values
    mp.setenv("DDVLA_DEQUANT", "operand")
    np.testing.assert_allclose(llama_lib.dense(eq, x, qw, jnp.float32),
                               jnp.einsum(eq, x, qw.astype(jnp.float32)), rtol=1e-5, atol=1e-5)
  stacked = quantize.quantize(jnp.stack([w, 2 * w]), "int8", axes, stacked=True)  # scan layout: per-layer scales
  np.testing.assert_allclose(stacked.scale[1][..., 1:], 2 * stacked.scale[0][..., 1:], rtol=1e-6)
  with pytest.raises(ValueError, match="not one of"):
    quantize.quantize(w, "int4", axes)


def test_serving_params_convert_only_the_block_kernels(tiny_vla_params):
  params = tiny_vla_params
  for fmt in ("int8", "fp8"):
    served = quantize.serving_params(params, fmt)
    layer = served["llm"]["layers_0"]
    for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
      assert isinstance(layer["attn"][name], quantize.QuantizedWeight), name
    for name in ("gate_proj", "up_proj", "down_proj"):
      assert isinstance(layer["mlp"][name], quantize.QuantizedWeight), name
    assert layer["attn"]["o_proj"].input_axes == 2 and layer["input_norm"]["scale"] is params["llm"]["layers_0"]["input_norm"]["scale"]
    for key in ("embed_tokens", "norm", "lm_head"):
      assert served["llm"][key] is params["llm"][key]
    assert served["action_head"] is params["action_head"] and served["tower_0"] is params["tower_0"]
    assert quantize.serving_params(served, fmt) is not served  # a new dict, the same kernels (idempotent)
    assert quantize.serving_params(served, fmt)["llm"]["layers_1"]["mlp"]["up_proj"] is \
        served["llm"]["layers_1"]["mlp"]["up_proj"]
    with pytest.raises(ValueError, match="already .*-quantized"):
      quantize.serving_params(served, "bf16" if fmt == "int8" else "int8")
  assert quantize.serving_params(params, "native") is params
  bf16 = quantize.serving_params(params, "bf16")
  assert bf16["llm"]["layers_0"]["mlp"]["down_proj"].dtype == jnp.bfloat16
  assert bf16["llm"]["embed_tokens"]["embedding"].dtype == params["llm"]["embed_tokens"]["embedding"].dtype
  # Fused projections and scanned layers (a leading layer axis) convert too.
  cfg = llama_lib.LlamaConfig.tiny(fused_projections=True)
  fused = llama_lib.fuse_projection_params(params["llm"], cfg)
  stacked = llama_lib.stack_layer_params(fused, cfg.num_layers)
  q = quantize.llama_params(stacked, "int8")["layers"]
  assert q["attn"]["qkv_proj"].scale.shape == (2, 1, 2, 4, 16) and q["mlp"]["gate_up_proj"].q.dtype == jnp.int8


def test_scanned_and_fused_int8_forward_equals_unrolled():
  """The int8 kernels run through nn.scan (sliced per layer) and the fused layout like plain arrays."""
  cfg = llama_lib.LlamaConfig.tiny(vocab_size=64)
  model = llama_lib.Llama(cfg)
  ids = jnp.arange(8)[None] % 64
  pos, mask = jnp.arange(8)[None], jnp.tril(jnp.ones((8, 8), bool))[None]
  abstract = jax.eval_shape(lambda r: nn.unbox(model.init(r, ids, positions=pos, attn_mask=mask)), jax.random.key(0))
  params = random_weights.random_params(abstract["params"], 0, host=True)
  run = lambda c, p: llama_lib.Llama(c).apply({"params": p}, ids, positions=pos, attn_mask=mask)[0]
  ref = run(cfg, quantize.llama_params(params, "int8"))
  scanned = cfg.replace(scan_layers=True, fused_projections=True)
  p2 = llama_lib.stack_layer_params(llama_lib.fuse_projection_params(params, scanned), cfg.num_layers)
  np.testing.assert_allclose(run(scanned, quantize.llama_params(p2, "int8")), ref, rtol=1e-4, atol=1e-4)


def test_logits_error_of_each_format():
  """One VLA forward on a random tiny model: bf16 < int8 < fp8 errors, all small."""
  cfg = _towerless(horizon=2)
  params = bench.random_vla_params(cfg, 0)
  errs = {fmt: bench.logits_error(cfg, params, fmt, batch=2) for fmt in ("native", "bf16", "int8", "fp8")}
  assert errs["native"]["max_abs"] == 0 and errs["native"]["argmax_agreement"] == 1
  assert errs["bf16"]["rel_rms"] < errs["int8"]["rel_rms"] < errs["fp8"]["rel_rms"]
  assert errs["bf16"]["rel_rms"] < 3e-3 and errs["int8"]["rel_rms"] < 1e-2 and errs["fp8"]["rel_rms"] < 3e-2, errs
  print("logits error (random tiny VLA):", errs)


def test_policy_switch(tiny_vla_params):
  """`DecodeConfig.weights` converts a Policy's params once at load; the spec records the format."""
  from ddvla_jax.policy_spec import DecoderSpec
  cfg = vla_lib.preset("tiny", horizon=2)
  native = bench.latency_policy(cfg, tiny_vla_params, "dd_cache", 12)
  q_proj = lambda p: p.params["llm"]["layers_0"]["attn"]["q_proj"]
  assert native.decode_config.weights == "native" and q_proj(native) is tiny_vla_params["llm"]["layers_0"]["attn"]["q_proj"]
  int8 = native.with_decoding(weights="int8")
  assert isinstance(int8.params["llm"]["layers_0"]["attn"]["q_proj"], quantize.QuantizedWeight)
  assert q_proj(int8.with_decoding(steps=4)).q is q_proj(int8).q  # not quantized twice
  with pytest.raises(ValueError, match="unquantized params"):
    int8.with_decoding(weights="fp8")
  with pytest.raises(ValueError, match="weights"):
    decoding.DecodeConfig(weights="int4")
  spec = DecoderSpec(settings=int8.decode_config)
  assert DecoderSpec.from_dict(spec.to_dict()).settings.weights == "int8"
  old = decoding.DecodeConfig().to_dict()  # native is omitted: as written before the field existed
  assert "weights" not in old and decoding.DecodeConfig.from_dict(old).weights == "native"
  from configs import base
  section = base.get_config("tiny", "mjx").decode  # --config.decode.weights=int8 sets it for training / eval
  assert decoding.DecodeConfig.from_dict(dict(section.to_dict(), weights="int8")).weights == "int8"


def test_decode_agreement_compares_formats_on_the_same_keys():
  """`benchmarking.decode_agreement`: the policy against itself agrees exactly (same key per batch, so the
  comparison isolates the weights); int8 on random weights moves some tokens; the measures are consistent."""
  cfg = _towerless(horizon=2)
  policy = bench.latency_policy(cfg, bench.random_vla_params(cfg, 0), "dd_cache", 4)
  batches = [bench.random_observation(cfg, 3, seed=s) for s in (1, 2)]
  out = bench.decode_agreement(policy, batches, ("native", "int8", "fp8"))
  assert out["native"] == {"token_agreement": 1.0, "within_one_bin": 1.0, "first_action_agreement": 1.0,
                           "chunk_agreement": 1.0,
                           "action_max_abs": 0.0, "action_mean_abs": 0.0, "rows": 6}
  for fmt in ("int8", "fp8"):
    r = out[fmt]
    assert r["rows"] == 6 and r["chunk_agreement"] <= r["token_agreement"] <= r["within_one_bin"] <= 1.0
    assert (r["action_max_abs"] > 0) == (r["token_agreement"] < 1)  # a token differs iff an action does
  # A "format" that serves other weights altogether must show up as disagreement.
  other = bench.latency_policy(cfg, bench.random_vla_params(cfg, 1), "dd_cache", 4)

  class Swapped:  # `policy`, but every serving format is `other`
    decoder, config, infer = policy.decoder, policy.config, policy.infer
    with_decoding = staticmethod(lambda **_: other)

  r = bench.decode_agreement(Swapped(), batches, ("int8",))["int8"]
  assert r["token_agreement"] < 0.5 and r["within_one_bin"] < 0.5 and r["chunk_agreement"] == 0, r
  assert r["action_max_abs"] > 0.1, r
  with pytest.raises(ValueError, match="at least one"):
    bench.decode_agreement(policy, [])


def test_quant_agreement_cli_refuses_bad_flags(capsys):
  import importlib.util
  import os
  path = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "quant_agreement.py")
  spec = importlib.util.spec_from_file_location("quant_agreement", path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  for flags, msg in ((["--weights=int4"], "--weights: ['int4']"), (["--demo_seed=1"], "not held out")):
    with pytest.raises(SystemExit):
      mod.parse_args(["--workdir=/nowhere", "--out=/tmp/x.json", *flags])
    assert msg in capsys.readouterr().err
  assert mod.main(["--workdir=/nowhere/wd", "--out=/tmp/x.json"]) == 2  # one line naming the missing workdir
  assert "/nowhere/wd" in capsys.readouterr().err


@pytest.mark.slow
def test_quantized_decoding_matches_on_a_trained_tiny_model():
  """A towerless tiny VLA trained to memorize 8 chunks (~15 s): int8, fp8 and bf16 serving decode
  >= 99% of action tokens as the fp32 weights do (default decoder, fixed seed); logits error printed."""
  from ddvla_jax import train_step as ts
  from ddvla_jax.tokenizer import ActionTokenizer
  cfg = _towerless(horizon=8).replace(max_prompt_len=8)
  g = np.random.default_rng(0)
  n = 8
  prompts = g.integers(4, cfg.llm.vocab_size, (n, cfg.max_prompt_len)).astype(np.int32)
  batch = {"images": np.zeros((n, 1, 1, 1, 3), np.uint8), "view_valid": np.ones((n, 1), bool),
           "proprio": np.zeros((n, 1), np.float32), "prompt_ids": prompts, "prompt_valid": np.ones_like(prompts, bool),
           "actions": g.uniform(-1, 1, (n, cfg.horizon, 7)).astype(np.float32),
           "action_pad_mask": np.ones((n, cfg.horizon), bool)}
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  state = ts.TrainState.create(bench.random_vla_params(cfg, 0), ts.make_optimizer(
      ts.OptimizerConfig(learning_rate=3e-3, warmup_steps=10, total_steps=300)))
  step = jax.jit(ts.make_train_step(ts.vla_apply_fn(vla_lib.VLA(cfg)), tok, ts.ObjectiveConfig()))
  for i in range(300):
    state, metrics = step(state, batch, jax.random.key(i))
  assert float(metrics["loss"]) < 0.1
  tokens = {}
  for fmt in ("native", "bf16", "int8", "fp8"):
    policy = bench.latency_policy(cfg, state.params, "dd_cache", 12, weights=fmt)
    fn, args = bench.device_call(policy, bench.random_observation(cfg, n), jax.random.key(0))
    args = args[:3] + (jnp.asarray(prompts), jnp.ones_like(jnp.asarray(prompts), bool)) + args[5:]
    tokens[fmt] = np.asarray(fn(*args)[1])
  assert len(np.unique(tokens["native"])) > 100  # the chunks differ: agreement is not trivial
  for fmt in ("bf16", "int8", "fp8"):
    agreement = float(np.mean(tokens[fmt] == tokens["native"]))
    err = bench.logits_error(cfg, state.params, fmt, batch=2)
    print(f"{fmt}: token agreement {agreement:.4f}, logits error {err}")
    assert agreement >= 0.99, (fmt, agreement)
