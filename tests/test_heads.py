"""The FAST and continuous flow-matching action heads: codec round trips, losses, samplers, Policy."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import test_train_step as tts  # the synthetic prompt -> chunk task and its batches
from ddvla_jax import decoding, text, train_step as ts
from ddvla_jax.fast import FastTokenizer, dct_matrix
from ddvla_jax.models import llama as llama_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.policy import Policy, generate
from ddvla_jax.policy_spec import DecoderSpec, ImageSpec, PolicySpec
from ddvla_jax.tokenizer import ActionTokenizer, ContinuousActions, codec_from_dict

H = 8


def _smooth_chunks(n=400, h=H, seed=0):
  """`[n, h, 7]` smooth chunks inside [-0.5, 0.5] (sines of random frequency and phase), gripper +-1."""
  rng = np.random.default_rng(seed)
  t = np.linspace(0.0, 1.0, h)[None, :, None]
  x = 0.5 * np.sin(2 * np.pi * (t * rng.uniform(0.1, 1.0, (n, 1, 7)) + rng.uniform(0, 1, (n, 1, 7))))
  x[..., 6] = np.where(rng.uniform(size=(n, 1)) < 0.5, -1.0, 1.0)
  return x.astype(np.float32)


@pytest.fixture(scope="module")
def fast_tok():
  chunks = _smooth_chunks()
  bins = ActionTokenizer.from_stats(-0.6 * np.ones(7), 0.6 * np.ones(7))
  return FastTokenizer.fit(chunks, bins, vocab_size=512), chunks


def test_dct_matrix_is_scipys_orthonormal_dct():
  import scipy.fft
  x = np.random.default_rng(0).normal(size=(H, 7))
  np.testing.assert_allclose(dct_matrix(H) @ x, scipy.fft.dct(x, axis=0, norm="ortho"), atol=1e-12)
  np.testing.assert_allclose(dct_matrix(H).T @ dct_matrix(H), np.eye(H), atol=1e-12)


def test_fast_round_trip_is_within_the_quantization_error(fast_tok):
  tok, chunks = fast_tok
  tokens = tok.encode(chunks)
  assert tokens.shape == (len(chunks), tok.max_len) and tok.max_len % 8 == 0
  lengths = np.argmax(tokens == tok.end_id, axis=1)
  assert lengths.min() >= 1 and np.all(tokens[np.arange(len(chunks)), lengths] == tok.end_id)
  assert lengths.mean() < H * 7 / 2  # BPE compresses the 56 coefficients of a smooth chunk
  actions, ok = tok.decode_status(tokens)
  assert bool(np.all(ok))
  err = np.abs(np.asarray(actions) - chunks)
  half_range = 0.6  # (q99 - q01) / 2
  assert err[..., :6].max() <= tok.error_bound * half_range + 1e-6  # 0.5 sqrt(H) / scale, normalized
  np.testing.assert_array_equal(np.asarray(actions)[..., 6], chunks[..., 6])  # the gripper is exact


def test_fast_decode_failures_fall_back_to_the_zero_chunk_and_are_reported(fast_tok):
  tok, chunks = fast_tok
  tokens = tok.encode(chunks[:3])
  bad = tokens.copy()
  bad[0, 0] = tok.end_id                      # too few coefficients
  bad[1] = 0                                  # no end id, and too many coefficients
  actions, ok = tok.decode_status(bad)
  assert np.asarray(ok).tolist() == [False, False, True]
  np.testing.assert_array_equal(np.asarray(actions)[:2], 0.0)  # normalized zero of the symmetric range
  np.testing.assert_array_equal(np.asarray(actions)[2], np.asarray(tok.decode_status(tokens)[0])[2])


def test_fast_tokenizer_save_load_and_the_policy_spec(fast_tok):
  tok, chunks = fast_tok
  back = codec_from_dict(json.loads(json.dumps(tok.to_dict())))
  assert isinstance(back, FastTokenizer) and back == tok and back.to_dict() == tok.to_dict()
  np.testing.assert_array_equal(back.encode(chunks), tok.encode(chunks))
  cfg = vla_lib.VLAConfig(llm=llama_lib.LlamaConfig.tiny(), vision=(), horizon=H, attention="causal",
                          **tok.model_fields())
  assert cfg.action_len == tok.max_len and cfg.num_bins == tok.end_id + 1
  spec = PolicySpec(model=cfg, action_tokenizer=tok, normalizer=None, decoder=DecoderSpec(kind="ar", attention="causal"),
                    image=ImageSpec(size=0))
  again = PolicySpec.from_dict(json.loads(json.dumps(spec.to_dict())))
  assert again == spec and again.action_tokenizer == tok
  # The other codecs: an old K-bin dict has no kind; the flow head's says "continuous".
  bins = tok.bins
  assert "kind" not in bins.to_dict() and type(codec_from_dict(bins.to_dict())) is ActionTokenizer
  flow = ContinuousActions.of(bins)
  assert type(codec_from_dict(flow.to_dict())) is ContinuousActions
  assert vla_lib.VLAConfig.from_dict(cfg.to_dict()) == cfg
  assert "action_head" not in vla_lib.VLAConfig(llm=cfg.llm).to_dict()  # old model_config.json unchanged


# ------------------------------------------------------------------ training and decoding
def _setup(objective, codec, steps):
  cfg = vla_lib.VLAConfig(llm=llama_lib.LlamaConfig.tiny(), vision=(), num_views=1, proprio_dim=0, horizon=tts.H,
                          max_prompt_len=tts.PROMPT, attention=ts.model_attention(objective, "prefix_causal_actions_bidirectional"),
                          **codec.model_fields())
  model = vla_lib.VLA(cfg)
  params = jax.tree_util.tree_map(jnp.array, tts._init(cfg))
  opt = ts.OptimizerConfig(learning_rate=3e-3, warmup_steps=20, total_steps=steps, b2=0.99)
  state = ts.TrainState.create(params, ts.make_optimizer(opt))
  return cfg, model, state, ts.make_train_step(ts.vla_apply_fn(model), codec, ts.ObjectiveConfig(objective=objective))


def _train(objective, codec, steps):
  prompts, actions = tts._task()
  cfg, model, state, step = _setup(objective, codec, steps)
  rng, losses = np.random.default_rng(1), []
  for i in range(steps):
    idx = rng.integers(0, tts.NUM_TASKS, size=32)
    batch = tts._batch(prompts, actions, idx)
    batch.update(codec.host_targets(np.asarray(batch["actions"])))
    state, m = step(state, batch, jax.random.key(i))
    losses.append(float(m["loss"]))
  return cfg, model, state.params, losses, prompts, actions


def _inputs(prompts):
  b = len(prompts)
  return {"images": jnp.zeros((b, 1, 1, 1, 3), jnp.uint8), "view_valid": jnp.ones((b, 1), bool),
          "proprio": jnp.zeros((b, 1)), "prompt_ids": jnp.asarray(prompts), "prompt_valid": jnp.ones(prompts.shape, bool)}


@pytest.fixture(scope="module")
def flow_run():
  """(codec, config, model, params, losses, prompts, actions) of a flow head trained on the task."""
  codec = ContinuousActions.of(ActionTokenizer.from_stats(-np.ones(7), np.ones(7)))
  return (codec,) + _train("flow", codec, steps=300)


@pytest.fixture(scope="module")
def fast_run():
  """The same for the FAST head (its BPE fitted on the task's chunks and some smooth ones)."""
  prompts, actions = tts._task()
  bins = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  codec = FastTokenizer.fit(np.concatenate([actions, _smooth_chunks(200, tts.H)]), bins, vocab_size=256)
  return (codec,) + _train("fast", codec, steps=120)


def test_flow_loss_falls_and_the_euler_sampler_reaches_the_targets(flow_run):
  codec, cfg, model, params, losses, prompts, actions = flow_run
  assert np.mean(losses[-20:]) < 0.2 * np.mean(losses[:10])
  out, _ = jax.jit(lambda p: generate(model, p, _inputs(prompts), jax.random.key(0), decoder="flow",
                                      decode_config=decoding.DecodeConfig(steps=10)))(params)
  a, ok = codec.decode_status(out)
  err = np.abs(np.asarray(a) - actions)[..., :6].mean()
  assert bool(np.all(ok)) and err < 0.25 * np.abs(actions[..., :6]).mean(), err  # the zero chunk: 1.0x
  np.testing.assert_array_equal(np.asarray(a)[..., 6], actions[..., 6])


def test_fast_objective_learns_and_decodes_the_chunks(fast_run):
  codec, cfg, model, params, losses, prompts, actions = fast_run
  assert cfg.attention == "causal" and losses[-1] < 0.2 * losses[0]
  out, _ = jax.jit(lambda p: generate(model, p, _inputs(prompts), jax.random.key(0), decoder="ar",
                                      decode_config=decoding.DecodeConfig()))(params)
  a, ok = codec.decode_status(out)
  assert np.mean(np.asarray(ok)) >= 7 / 8
  sel = np.asarray(ok)
  assert np.abs(np.asarray(a) - actions)[sel].max() <= codec.error_bound + 1e-6


def test_flow_sampler_with_the_prefix_cache_equals_full_recompute(flow_run):
  """Padded prompts included: the cached passes see exactly the sequence a full pass sees."""
  codec, cfg, model, params, _, prompts, _ = flow_run
  inputs = dict(_inputs(prompts[:3]), prompt_valid=jnp.asarray(np.arange(tts.PROMPT)[None] < np.array([[4], [2], [1]])))
  dcfg = decoding.DecodeConfig(steps=10)
  cached, trace = generate(model, params, inputs, jax.random.key(3), decoder="flow", decode_config=dcfg)
  args = [inputs[k] for k in ("images", "view_valid", "proprio", "prompt_ids", "prompt_valid")]
  full = decoding.decode_flow(lambda x, t: model.apply({"params": params}, *args, x, time=t), jax.random.key(3),
                              shape=(3, tts.H, 7), steps=10)
  assert trace is None and cached.shape == (3, tts.H, 7)
  np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=1e-5)


# ------------------------------------------------------------------ Policy
INSTR = ["pick up the red block", "open the drawer"]


@pytest.mark.filterwarnings("ignore:prompt 0 has")  # the task's 4 prompt slots cut the instructions
@pytest.mark.parametrize("head", ["fast", "flow"])
def test_policy_infer_and_spec_round_trip(head, fast_run, flow_run):
  codec, cfg, _, params = (fast_run if head == "fast" else flow_run)[:4]
  decoder = {"fast": "ar", "flow": "flow"}[head]
  spec = PolicySpec(model=cfg, action_tokenizer=codec, normalizer=None,
                    decoder=DecoderSpec(kind=decoder, attention=cfg.attention, settings=decoding.DecodeConfig(steps=10)),
                    image=ImageSpec(size=0))
  spec = PolicySpec.from_dict(json.loads(json.dumps(spec.to_dict())))
  policy = Policy.from_spec(spec, params, text.BuiltinTextTokenizer.build_for_prompts(INSTR))
  obs = {"images": np.zeros((2, 1, 8, 8, 3), np.uint8), "instruction": INSTR}
  a, out, _, info = policy.infer(obs, return_trace=True, return_info=True)
  assert a.shape == (2, tts.H, 7) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
  assert set(np.unique(a[..., 6])) <= {-1.0, 0.0, 1.0}  # 0.0: a FAST row that failed to decode
  assert out.shape == ((2, codec.max_len) if head == "fast" else (2, tts.H, 7))
  assert all(np.all(a[i] == 0.0) for i in info["decode_failures"])
  assert policy.spec == spec
  np.testing.assert_array_equal(a, policy.infer(obs))


# ------------------------------------------------------------------ end to end
@pytest.mark.slow  # a tiny training run and an MJX eval compile per head (minutes on 2 cores)
@pytest.mark.parametrize("head", ["fast", "flow"])
def test_train_then_policy_and_mjx_eval_from_the_workdir(head, tmp_path, tiny_dataset, tiny_args, jax_cache_env):
  """`configs/libero.py:tiny,HEAD` trains, its workdir alone serves `Policy.infer`, and the MJX eval
  runs it (python -m ddvla_jax.eval), the codec coming from meta/ and policy.json."""
  from _fixtures import run_module
  from ddvla_jax import checkpoints
  from ddvla_jax.evaluation import results as results_lib
  wd = tmp_path / "wd"
  args = tiny_args(wd, tiny_dataset, "--config.train.steps=4", "--config.train.save_every=4",
                   "--config.train.log_every=2")
  args[0] += f",{head}"  # configs/libero.py:tiny,HEAD
  run_module("ddvla_jax.train", *args, env=jax_cache_env)
  spec = PolicySpec.load(str(wd))
  assert spec.action_tokenizer.kind == {"fast": "fast", "flow": "continuous"}[head]
  assert spec.decoder.kind == {"fast": "ar", "flow": "flow"}[head]
  saved = checkpoints.read_meta(str(wd), "action_tokenizer.json")
  assert codec_from_dict(saved).to_dict() == spec.action_tokenizer.to_dict()
  policy = Policy.from_checkpoint(str(wd))
  obs = {"images": np.zeros((2, 2, 32, 32, 3), np.uint8), "proprio": np.zeros((2, 8), np.float32),
         "instruction": ["pick up the red block", "open the top drawer"]}
  a = policy.infer(obs)
  assert a.shape == (2, policy.horizon, 7) and np.all(np.isfinite(a))
  out = tmp_path / "eval"
  run_module("ddvla_jax.eval", f"--workdir={wd}", "--suite=spatial", "--tasks=0", "--episodes_per_task=2",
             "--max_steps=4", f"--out={out}", "--nofigure", env=jax_cache_env)
  r = results_lib.read_results(str(out / "results.json"))
  assert r["episodes"] == 2 and r["decoder"]["decoder"] == spec.decoder.kind
  assert r["decode_failures"] == sum(t["decode_failures"] for t in r["tasks"]) >= 0  # always 0 but for FAST


def test_rollout_counts_the_chunks_that_did_not_decode():
  """envs.rollout with an `(actions, decoded)` policy (Policy.policy_fn(with_status=True)) counts
  the chunks that did not decode while the episode ran; a plain policy counts none."""
  from _fixtures import fake_rollout_env
  from ddvla_jax.envs import suite as suite_lib
  env = fake_rollout_env(done_after=[100, 1])  # episode 1 ends after its first step, episode 0 runs on

  ids = np.zeros(2, np.int32)
  failing = lambda obs, rng: (jnp.zeros((2, 2, 7)), jnp.array([False, False]))
  out = suite_lib.rollout(env, failing, jax.random.key(0), ids, ids, chunk=2, max_steps=6)
  assert np.asarray(out["decode_failures"]).tolist() == [3, 1]  # 6 steps / chunk 2; episode 1 planned once
  plain = suite_lib.rollout(env, lambda obs, rng: jnp.zeros((2, 2, 7)), jax.random.key(0), ids, ids, chunk=2,
                            max_steps=6)
  assert np.asarray(plain["decode_failures"]).tolist() == [0, 0]


def test_the_fast_bpe_fit_is_the_same_in_every_process():
  """Each host fits the FAST BPE on its own copy of the data (train.py checks that the copies
  agree): the fit itself must not depend on the process (the BPE trainer is Rust code with
  per-process hash seeds), or hosts would train on different token ids."""
  import subprocess
  import sys
  code = ("import hashlib, numpy as np; from ddvla_jax.fast import FastTokenizer; "
          "from ddvla_jax.tokenizer import ActionTokenizer; rng = np.random.default_rng(0); "
          "t = np.linspace(0, 1, 8)[None, :, None]; "
          "c = (np.sin(t * rng.uniform(1, 6, (2000, 1, 7)) + rng.uniform(0, 6, (2000, 1, 7))) * 0.8).astype(np.float32); "
          "tok = FastTokenizer.fit(c, ActionTokenizer.from_stats(-np.ones(7), np.ones(7)), vocab_size=512); "
          "print(hashlib.sha256(tok.bpe_json.encode()).hexdigest())")
  fits = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=120).stdout.strip() for _ in range(3)}
  assert len(fits) == 1, fits
