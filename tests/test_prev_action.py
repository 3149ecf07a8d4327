"""`model.prev_action`: the proprio token also reads the previous executed action.

One definition (data/source.previous_actions: the action before step t, zeros at t = 0) reaches
the training windows and their stats, the held-out rows, the MJX rollout, the LIBERO episode
loop, `Policy.infer` / `policy_fn` and the server; each is checked here.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _fixtures import INSTRUCTIONS, tiny_episodes
from ddvla_jax.data import pipeline
from ddvla_jax.data.source import InMemoryEpisodes, WithPrevAction, previous_actions
from ddvla_jax.normalize import Normalizer

INSTR = ["pick up the red block", "open the drawer"]


def test_the_windows_and_their_stats_end_with_the_previous_action():
  eps = tiny_episodes(per_task=1, steps=6, size=8)
  a = eps[0]["action"]
  prev = previous_actions(a)
  np.testing.assert_array_equal(prev[0], np.zeros(7))
  np.testing.assert_array_equal(prev[1:], a[:-1])
  src = WithPrevAction(InMemoryEpisodes(eps))
  low = src.lowdim(0)
  assert low["state"].shape == (6, 15)
  np.testing.assert_array_equal(low["state"][:, :8], eps[0]["state"])
  np.testing.assert_array_equal(low["state"][:, 8:], prev)
  assert src[0]["state"].shape == (6, 15) and src.cache_key is None
  keyed = WithPrevAction(type("Keyed", (), {"cache_key": "abc", "cache_dir": "/d"})())
  assert (keyed.cache_key, keyed.cache_dir) == ("abc+prev_action", "/d")  # other stats, another cache file
  ds = pipeline.WindowDataset(eps, horizon=2, prev_action=True)
  assert len(ds.stats["proprio"]["q01"]) == 15
  plain = pipeline.WindowDataset(eps, horizon=2)
  norm = Normalizer.from_stats(ds.stats["proprio"])
  for i in (0, 1, 5):
    s = ds[i]
    assert s["proprio"].shape == (15,)
    e, p = int(s["episode_index"]), int(s["step_index"])
    want = norm(np.concatenate([eps[e]["state"][p], previous_actions(eps[e]["action"])[p]]))
    np.testing.assert_allclose(s["proprio"], want, atol=1e-6)
    np.testing.assert_array_equal(s["actions"], plain[i]["actions"])  # labels unchanged


@pytest.fixture(scope="module")
def prev_policy(tmp_path_factory):
  from ddvla_jax.policy import Policy
  from ddvla_jax.serving.demo import write_random_workdir
  wd = str(tmp_path_factory.mktemp("prev_wd"))
  write_random_workdir(wd, "tiny", step=1, instructions=INSTR, decode_steps=2, horizon=2,
                       proprio_dim=15, prev_action=True)
  return Policy.from_checkpoint(wd)


def _obs(b=2, prev=True):
  rng = np.random.default_rng(0)
  obs = {"images": rng.integers(0, 255, (b, 2, 32, 32, 3), dtype=np.uint8),
         "proprio": rng.normal(size=(b, 8)).astype(np.float32), "instruction": INSTR[:b]}
  if prev:
    obs["prev_action"] = rng.uniform(-1, 1, (b, 7)).astype(np.float32)
  return obs


def test_a_prev_action_policy_needs_the_previous_action_and_reads_it(prev_policy):
  from ddvla_jax.policy import proprio_input
  c = prev_policy.config
  assert (c.prev_action, c.proprio_dim, c.state_dim) == (True, 15, 8)
  with pytest.raises(ValueError, match="obs lacks 'prev_action'"):
    prev_policy.infer(_obs(prev=False))
  bad = _obs()
  bad["prev_action"] = bad["prev_action"][:, :6]
  with pytest.raises(ValueError, match=r"obs\['prev_action'\] must be \[B=2, 7\]"):
    prev_policy.infer(bad)
  with pytest.raises(ValueError, match="reads the previous action"):
    proprio_input(c, np.zeros((1, 8), np.float32))
  obs = _obs()
  raw = proprio_input(c, obs["proprio"], obs["prev_action"])
  assert isinstance(raw, np.ndarray) and raw.shape == (2, 15)
  ids, valid = prev_policy.encode_instructions(obs["instruction"])
  inputs = prev_policy.model_inputs(jnp.asarray(obs["images"]), raw, ids, valid)
  np.testing.assert_allclose(inputs["proprio"], prev_policy.normalizer(raw), atol=1e-6)
  # The previous action changes what the model is fed, and so its logits.
  other = dict(obs, prev_action=-obs["prev_action"])
  logits = lambda o: prev_policy.model.apply(
      {"params": prev_policy.params}, *prev_policy.model_inputs(
          jnp.asarray(o["images"]), proprio_input(c, o["proprio"], o["prev_action"]), ids, valid).values(),
      jnp.zeros((2, c.action_len), jnp.int32))
  assert not np.allclose(logits(obs), logits(other))
  a = prev_policy.infer(obs)
  assert a.shape == (2, 2, 7)
  # policy_fn (the rollouts' path) gives what infer gives (the same bins; centres to float rounding).
  fn = prev_policy.policy_fn(obs["instruction"])
  np.testing.assert_allclose(np.asarray(fn({k: jnp.asarray(v) for k, v in obs.items() if k != "instruction"},
                                           jax.random.key(0))), a, atol=1e-6)


def test_the_rollout_passes_the_last_executed_action():
  """A policy whose chunk is prev_action + 1 on a counting env: 2-step chunks planned at steps
  0, 2, 4 see prev 0, 1, 2, so the executed actions sum to 2 (1 + 2 + 3) = 12 per dim (6 if the
  rollout passed zeros)."""
  from _fixtures import fake_rollout_env
  from ddvla_jax.envs import suite as suite_lib
  env = fake_rollout_env(lambda t, i: {"proprio": jnp.zeros((len(t), 8))})
  fn = lambda obs, keys: jnp.repeat(obs["prev_action"][:, None] + 1.0, 2, axis=1)
  out = suite_lib.rollout(env, fn, jax.random.key(0), np.array([0, 1]), np.array([0, 0]), chunk=2, max_steps=6)
  np.testing.assert_allclose(np.asarray(out["state"].total), 12.0)


def test_the_libero_loop_feeds_the_last_executed_action_in_the_policys_convention():
  from _libero_fakes import FakeTaskEnv
  from ddvla_jax.envs import libero_episodes as episodes_lib
  from ddvla_jax.envs.libero_episodes import Protocol
  from ddvla_jax.evaluation import policies

  class Recording(policies.RandomPolicy):
    def __init__(self, **kw):
      super().__init__(**kw)
      self.prev, self.chunks = [], []

    def act(self, obs, seed):
      self.prev.append(np.array(obs["prev_action"]))
      out = super().act(obs, seed)
      out[..., -1] = 0.7  # closed in the dataset convention; the env gets +1
      self.chunks.append(out)
      return out

  env, pol = FakeTaskEnv(max_steps=6), Recording(image_size=8, horizon=4)
  episodes_lib.run_episode(env, pol, 0, Protocol("libero_spatial", replan=3))
  assert len(pol.prev) == 2
  np.testing.assert_array_equal(pol.prev[0], np.zeros(7))
  np.testing.assert_array_equal(pol.prev[1], pol.chunks[0][2])  # the 3rd (last executed), gripper 0.7 not +1
  assert env.actions[2][6] == 1.0


def test_the_server_takes_the_previous_action_under_its_key(prev_policy):
  from ddvla_jax.policy import proprio_input
  from ddvla_jax.serving import wire
  from ddvla_jax.serving.server import PolicyServer, RequestError
  srv = PolicyServer(prev_policy, port=0, buckets=(1,))  # no request is run: nothing compiles
  m = srv.metadata()
  assert (m["state_dim"], m["prev_action_key"]) == (8, "observation/prev_action")
  obs = _obs(1)
  req = {"observation/image": obs["images"][0, 0], "observation/wrist_image": obs["images"][0, 1],
         "observation/state": obs["proprio"][0], "prompt": INSTR[0]}
  with pytest.raises(RequestError, match="missing 'observation/prev_action'"):
    srv.parse_request(wire.packb(req))
  with pytest.raises(RequestError, match=r"'observation/prev_action' must be a float array of shape \(7,\)"):
    srv.parse_request(wire.packb(dict(req, **{"observation/prev_action": np.zeros(3, np.float32)})))
  parsed, _ = srv.parse_request(wire.packb(dict(req, **{"observation/prev_action": obs["prev_action"][0]})))
  np.testing.assert_array_equal(parsed.state, proprio_input(prev_policy.config, obs["proprio"], obs["prev_action"])[0])


def test_train_refuses_prev_action_without_the_proprio_token():
  import ml_collections
  from ddvla_jax import train
  m = ml_collections.ConfigDict({"prev_action": True, "proprio": False})
  with pytest.raises(train.TrainingError, match="model.prev_action=True .* needs model.proprio=True"):
    train._proprio_dim(m, 7)
  assert train._proprio_dim(ml_collections.ConfigDict({"prev_action": True, "proprio": True}), 7) == 15
  assert train._proprio_dim(ml_collections.ConfigDict({"prev_action": False, "proprio": True}), 7) == 8


def test_train_writes_a_prev_action_policy_that_acts(tmp_path, tiny_dataset, tiny_args, jax_cache_env):
  """`--config.model.prev_action=True` end to end: the pipeline's proprio (and the early-built
  batch spec) has 15 dims, the spec records it, and the checkpoint's policy takes prev_action."""
  from _fixtures import run_module
  from ddvla_jax.policy import Policy
  wd = tmp_path / "wd"
  run_module("ddvla_jax.train", *tiny_args(wd, tiny_dataset, "--config.train.steps=2", "--config.train.save_every=2",
                                           "--config.model.prev_action=True"), env=jax_cache_env)
  p = Policy.from_checkpoint(str(wd))
  assert (p.config.prev_action, p.config.proprio_dim, p.normalizer.dim) == (True, 15, 15)
  obs = _obs(1)
  obs["images"] = obs["images"][:, :, :p.image_size, :p.image_size]
  obs["instruction"] = [INSTRUCTIONS[0]]
  assert p.infer(obs).shape == (1, p.horizon, 7)
