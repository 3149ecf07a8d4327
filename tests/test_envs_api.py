"""rollout / brax wrapper / in-memory demo generation smoke tests (slow: each compiles
a fresh MJX graph with rendering on CPU)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax.envs import suite as suite_lib

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env():
  return suite_lib.make_env("goal", image_size=16)


def test_rollout_chunks_open_loop(env):
  calls = []

  def policy(obs, rng):
    calls.append(1)  # traced once
    b = obs["proprio"].shape[0]
    a = jnp.zeros((b, 4, 7)).at[:, :, 2].set(0.2).at[:, :, 6].set(-1.0)
    return a

  out = suite_lib.rollout(env, policy, jax.random.PRNGKey(0), np.array([0, 1], np.int32),
                          np.array([0, 0], np.int32), chunk=4, replan=2, max_steps=6,
                          return_frames=True)
  assert out["frames"].shape == (6, 2, 2, 16, 16, 3) and out["frames"].dtype == jnp.uint8
  assert np.asarray(out["steps"]).tolist() == [6, 6]
  assert not np.asarray(out["success"]).any()
  assert np.asarray(out["frames"]).max() > 0  # the renderer drew something


def test_brax_wrapper(env):
  from ddvla_jax.envs.brax_env import BraxEnv
  b = BraxEnv(env, task_id=3)
  s = jax.jit(b.reset)(jax.random.PRNGKey(1))
  assert s.obs["proprio"].shape == (8,) and int(s.info["task_id"]) == 3
  s = jax.jit(b.step)(s, jnp.zeros((7,)))
  assert int(s.info["steps"]) == 1 and float(s.done) == 0.0
  with pytest.raises(ValueError):
    b.step(s, jnp.zeros((6,)))


def test_generate_episodes_in_memory(capsys):
  from ddvla_jax.envs.generate import generate_episodes
  eps = generate_episodes("goal", 1, rng_seed=1, image_size=16, progress=True)
  assert len(eps) == 10
  shown = capsys.readouterr()
  assert "generating 10 expert demos of the goal suite at 16 px" in shown.out
  assert "10.0/10 tasks" in shown.err and "10 demos" in shown.err  # the bar counts tasks and kept demos
  for ep in eps:
    t = ep["action"].shape[0]
    assert ep["image"].shape == (t, 16, 16, 3) and ep["wrist_image"].shape == (t, 16, 16, 3)
    assert ep["state"].shape == (t, 8) and ep["image"].dtype == np.uint8
    assert isinstance(ep["language_instruction"], str)
