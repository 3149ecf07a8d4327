"""Policy API: every decoder end to end on a tiny random policy, input validation, checkpoints."""
import re
import jax
import numpy as np
import pytest

from ddvla_jax import decoding, text
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.policy import Policy
from ddvla_jax.tokenizer import ActionTokenizer

INSTR = ["pick up the red block", "open the drawer"]


@pytest.fixture(scope="module")
def policy(tiny_vla_params):
  cfg = vla_lib.preset("tiny", horizon=2)
  params = tiny_vla_params  # tests/conftest.py: made once per test run
  low = np.array([-0.5, -0.5, -0.5, -0.2, -0.2, -0.2, -1.0])
  tok = ActionTokenizer.from_stats(low, -low)
  stats = {"proprio": {"q01": [-1.0] * 8, "q99": [1.0] * 8, "mask": [True] * 8}}
  return Policy(params=params, config=cfg, action_tokenizer=tok,
                text_tokenizer=text.BuiltinTextTokenizer.build_for_prompts(INSTR), norm_stats=stats)


def _obs(b=2, views=2, size=48):
  rng = np.random.default_rng(0)
  return {"images": rng.integers(0, 255, (b, views, size, size, 3), dtype=np.uint8),
          "proprio": rng.normal(size=(b, 8)).astype(np.float32), "instruction": INSTR[:b]}


@pytest.mark.parametrize("mode", ["diffusion", "parallel", "random", "ar", "full_bidirectional", "maskgit"])
def test_every_decoder_gives_a_chunk_in_range(policy, mode):
  changes = {"diffusion": {}, "parallel": {"steps": 1}, "random": {"ranking": "random"}, "ar": {"decoder": "ar"},
             "full_bidirectional": {}, "maskgit": {"candidates": "noisy_ranking"}}[mode]
  p = policy.with_decoding(**changes)
  if mode == "full_bidirectional":
    p = Policy(params=policy.params, config=policy.config.replace(attention="full_bidirectional"),
               action_tokenizer=policy.action_tokenizer, text_tokenizer=policy.text_tokenizer,
               norm_stats=policy.norm_stats)
  a = p.infer(_obs())
  assert a.shape == (2, 2, 7) and a.dtype == np.float32
  lo, hi = np.asarray(policy.action_tokenizer.low), np.asarray(policy.action_tokenizer.high)
  assert np.all(a >= lo - 1e-6) and np.all(a <= hi + 1e-6)
  assert set(np.unique(a[..., 6])) <= {-1.0, 1.0}
  np.testing.assert_array_equal(a, p.infer(_obs()))  # deterministic for the default rng


@pytest.mark.parametrize("attention", ["prefix_causal_actions_bidirectional", "prefix_bidirectional"])
def test_cached_and_full_recompute_decoding_agree(policy, attention):
  """The exact prefix cache changes nothing: same tokens as recomputing the whole sequence, in both
  modes whose prefix never sees the actions (the prefix pass must attend as the training mask does)."""
  from ddvla_jax.policy import generate
  if attention != policy.config.attention:
    policy = Policy(params=policy.params, config=policy.config.replace(attention=attention),
                    action_tokenizer=policy.action_tokenizer, text_tokenizer=policy.text_tokenizer,
                    norm_stats=policy.norm_stats)
  obs = _obs()
  ids, valid = policy.encode_instructions(obs["instruction"])
  inputs = policy.model_inputs(jax.numpy.asarray(obs["images"]), obs["proprio"], ids, valid)
  cfg = decoding.DecodeConfig(tau0=0.0)
  t1, _ = generate(policy.model, policy.params, inputs, jax.random.key(0), decode_config=cfg)
  # Full recompute with the same (prefix-causal) mask via logits_fn over the whole sequence.
  args = [inputs[k] for k in ("images", "view_valid", "proprio", "prompt_ids", "prompt_valid")]
  fn = lambda t: policy.model.apply({"params": policy.params}, *args, t)
  t2, _ = decoding.decode(fn, jax.random.key(0), batch_size=2, length=policy.config.action_len, num_classes=256,
                          config=cfg)
  np.testing.assert_array_equal(np.asarray(t1), np.asarray(t2))


def test_one_view_and_trace(policy):
  a, tokens, trace = policy.infer(_obs(views=1), return_trace=True)
  assert a.shape == (2, 2, 7) and tokens.shape == (2, 14)
  assert trace["committed"].shape == (12, 2, 14) and bool(trace["committed"][-1].all())


def test_input_validation_names_the_field(policy):
  obs = _obs()
  with pytest.raises(ValueError, match=r"obs\['images'\] must be uint8"):
    policy.infer(dict(obs, images=obs["images"].astype(np.float32)))
  with pytest.raises(ValueError, match=r"obs\['images'\] must be \[B, V<= 2"):
    policy.infer(dict(obs, images=obs["images"][:, 0]))
  with pytest.raises(ValueError, match=r"obs\['proprio'\] must be \[B=2, 8\]"):
    policy.infer(dict(obs, proprio=obs["proprio"][:, :5]))
  with pytest.raises(ValueError, match=r"obs\['instruction'\] must be a list of 2 strings"):
    policy.infer(dict(obs, instruction="one string"))
  with pytest.raises(ValueError, match=r"obs\['proprio'\] contains NaN"):
    policy.infer(dict(obs, proprio=np.full_like(obs["proprio"], np.nan)))
  with pytest.raises(ValueError, match="obs lacks 'proprio'"):
    policy.infer({k: v for k, v in obs.items() if k != "proprio"})
  with pytest.raises(ValueError, match="decoder='beam'"):
    policy.with_decoding(decoder="beam")


def test_vla_config_dict_round_trip_and_unknown_keys():
  from ddvla_jax.models import vla as vla_lib
  cfg = vla_lib.preset("tiny")
  d = cfg.to_dict()
  assert vla_lib.VLAConfig.from_dict(d) == cfg
  with pytest.raises(ValueError, match=r"VLAConfig.from_dict: unknown keys \['horizn'\]"):
    vla_lib.VLAConfig.from_dict({**d, "horizn": 4})
  with pytest.raises(ValueError, match=r"LlamaConfig.from_dict: unknown keys \['hiden_size'\]"):
    vla_lib.VLAConfig.from_dict({**d, "llm": {**d["llm"], "hiden_size": 8}})


def test_policy_fn_takes_params_as_an_argument_so_rollouts_do_not_embed_weights(policy):
  """Jitted rollouts pass the params in: the executable holds no weight constants, and one
  compile serves any checkpoint of the same shapes (eval of several steps, seeds)."""
  obs = _obs(size=policy.image_size)
  obs = {"images": jax.numpy.asarray(obs["images"]), "proprio": jax.numpy.asarray(obs["proprio"])}
  as_arg = jax.jit(lambda p, o, r: policy.policy_fn(INSTR, params=p)(o, r))
  closed = jax.jit(lambda o, r: policy.policy_fn(INSTR)(o, r))
  rng = jax.random.key(0)
  n_weights = sum(x.size for x in jax.tree_util.tree_leaves(policy.params))
  text_arg = as_arg.lower(policy.params, obs, rng).as_text()
  assert len(closed.lower(obs, rng).as_text()) > len(text_arg) + n_weights  # >= 1 char per embedded weight
  compiled = as_arg.lower(policy.params, obs, rng).compile()
  np.testing.assert_array_equal(np.asarray(compiled(policy.params, obs, rng)), np.asarray(closed(obs, rng)))
  other = jax.tree_util.tree_map(lambda x: x * 0.5, policy.params)
  assert not np.array_equal(np.asarray(compiled(other, obs, rng)), np.asarray(compiled(policy.params, obs, rng)))


def test_policy_fn_with_a_key_per_row_decodes_each_row_as_if_alone(policy):
  """A key array [B] (what envs.rollout passes) gives row i exactly `infer` of row i alone
  with keys[i]: an episode's actions do not depend on its batch mates."""
  obs = _obs(b=2, size=policy.image_size)
  fn = jax.jit(policy.policy_fn(INSTR))
  keys = jax.random.split(jax.random.key(7), 2)
  both = np.asarray(fn({"images": obs["images"], "proprio": obs["proprio"]}, keys))
  for i in range(2):
    alone = policy.infer({k: v[i:i + 1] for k, v in obs.items()}, rng=keys[i])
    np.testing.assert_allclose(both[i], alone[0], atol=1e-6)
  # The keys matter (Gumbel sampling): another key for row 1 changes its chunk, not row 0's.
  other = np.asarray(fn({"images": obs["images"], "proprio": obs["proprio"]},
                        jax.random.split(jax.random.key(8), 2).at[0].set(keys[0])))
  np.testing.assert_allclose(other[0], both[0], atol=1e-6)
  assert not np.allclose(other[1], both[1])


def test_rollout_gives_an_episode_the_same_noise_in_any_batch(policy):
  """envs.rollout folds (rng, task, init, step) into a key per episode: an episode's rollout is
  the same alone as beside others (eval --tasks=3 reproduces task 3 of the full table)."""
  from _fixtures import fake_rollout_env
  from ddvla_jax.envs import suite as suite_lib
  views = np.random.default_rng(0).integers(0, 255, (2, 2, 2, 16, 16, 3), dtype=np.uint8)  # per (task, init)
  # The env integrates the actions: its final state records every chunk taken.
  env = fake_rollout_env(lambda t, i: {"images": jax.numpy.asarray(views[t, i]),
                                       "proprio": jax.numpy.zeros((len(t), 8))})

  def run(tids, iids):
    tids, iids = np.asarray(tids, np.int32), np.asarray(iids, np.int32)
    fn = policy.policy_fn([INSTR[int(t)] for t in tids])
    return np.asarray(suite_lib.rollout(env, fn, jax.random.key(3), tids, iids, chunk=2, max_steps=4)["state"].total)

  many = run([0, 1, 1], [0, 0, 1])
  np.testing.assert_allclose(run([1], [1])[0], many[2], atol=1e-5)
  np.testing.assert_allclose(run([1, 0], [1, 0]), many[[2, 0]], atol=1e-5)
  assert not np.allclose(many[1], many[2])  # same task, other init: other noise


def test_policy_fn_takes_the_prompt_as_an_argument_so_rollouts_do_not_embed_it(policy):
  """`prompt=(ids, valid)` (the jitted rollout's arguments) gives the same actions as the
  instruction strings, without the token arrays as constants of the executable (a 500-episode
  eval embedded [500, P] ids and mask and XLA spent its compile constant-folding over them)."""
  obs = _obs(b=2, size=policy.image_size)
  obs = {"images": jax.numpy.asarray(obs["images"]), "proprio": jax.numpy.asarray(obs["proprio"])}
  instr = [INSTR[0], INSTR[-1]]
  ids, valid = policy.encode_instructions(instr)
  P = ids.shape[1]
  keys = jax.random.split(jax.random.key(3), 2)
  by_arg = jax.jit(lambda p, pr, o, r: policy.policy_fn(prompt=pr, params=p)(o, r))
  by_text = jax.jit(lambda p, o, r: policy.policy_fn(instr, params=p)(o, r))
  const = re.compile(rf"dense<[^>]*>\s*:\s*tensor<2x{P}xi(32|1)>")
  assert const.search(by_text.lower(policy.params, obs, keys).as_text())  # what the old eval did
  assert not const.search(by_arg.lower(policy.params, (ids, valid), obs, keys).as_text())
  np.testing.assert_array_equal(np.asarray(by_arg(policy.params, (ids, valid), obs, keys)),
                                np.asarray(by_text(policy.params, obs, keys)))
  with pytest.raises(ValueError, match="instructions or prompt"):
    policy.policy_fn(instr, prompt=(ids, valid))
  with pytest.raises(ValueError, match="instructions or prompt"):
    policy.policy_fn()


def test_prefix_bidirectional_cache_gives_the_full_pass_logits_and_differs_from_the_causal_prefix(policy):
  # The prefix pass must build the cache with the mask the model was trained with: with a causal prefix
  # cache under a prefix_bidirectional model the logits would move by as much as the two modes differ.
  obs = _obs()
  ids, valid = policy.encode_instructions(obs["instruction"])
  inputs = policy.model_inputs(jax.numpy.asarray(obs["images"]), obs["proprio"], ids, valid)
  args = [inputs[k] for k in ("images", "view_valid", "proprio", "prompt_ids", "prompt_valid")]
  masked = jax.numpy.full((2, policy.config.action_len), policy.config.num_bins, jax.numpy.int32)
  out = {}
  for mode in ("prefix_bidirectional", "prefix_causal_actions_bidirectional"):
    model = vla_lib.VLA(policy.config.replace(attention=mode))
    full = model.apply({"params": policy.params}, *args, masked)
    state = model.apply({"params": policy.params}, *args, method=vla_lib.VLA.prefix)
    cached, _ = model.apply({"params": policy.params}, state, masked, write_cache=False, method=vla_lib.VLA.actions)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(full), rtol=1e-4, atol=1e-5)
    out[mode] = np.asarray(full)
  assert np.abs(out["prefix_bidirectional"] - out["prefix_causal_actions_bidirectional"]).max() > 1e-3
