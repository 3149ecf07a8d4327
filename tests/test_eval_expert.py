"""The scripted expert, wrapped as a chunked open-loop policy, through the eval rollout path.

An expert runs closed loop once, its actions are recorded, and a replay policy
serves them in chunks of H through `envs.suite.rollout`: the chunk indexing,
open-loop execution (and replanning every `replan` < H steps), freezing of
finished episodes and success accounting of the eval loop must reproduce the
expert's outcome exactly.

Default (seconds): a 1-D point env in plain JAX with a proportional expert.
Slow (`-m slow`, two MJX physics compiles): the scripted MJX expert on the
spatial suite, whose success must also be >= 95%.
"""
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax.envs import expert as expert_lib
from ddvla_jax.envs import suite as suite_lib

H = 8


class _ClockEnv:
  """Adds the control-step counter to obs so a replay policy knows where it is."""

  def __init__(self, env):
    self.env = env

  def _with_clock(self, state):
    return state.replace(obs=dict(state.obs, t=state.steps))

  def reset(self, rng, task_ids, init_ids):
    return self._with_clock(self.env.reset(rng, task_ids, init_ids))

  def step(self, state, actions):
    inner = state.replace(obs={k: v for k, v in state.obs.items() if k != "t"})
    return self._with_clock(self.env.step(inner, actions))

  def max_steps(self, task_ids):
    return self.env.max_steps(task_ids)


@flax.struct.dataclass
class _PointState:
  obs: dict               # {"x": [B] float32, "t": [B] int32}
  success: jax.Array      # [B] bool, latched
  done: jax.Array         # [B] bool, latched
  steps: jax.Array        # [B] int32
  task_ids: jax.Array     # [B] int32


class _PointEnv:
  """x += clip(action[0], +-0.1) until x reaches the task's goal; finished episodes freeze."""
  num_tasks = 4
  goals = np.array([0.3, 0.55, 0.9, 5.0], np.float32)  # task 3 cannot make it within the step limit
  limit = 20

  def max_steps(self, task_ids):
    return np.full(np.shape(task_ids), self.limit, np.int32)

  def reset(self, rng, task_ids, init_ids):
    x = -0.05 * jnp.asarray(init_ids, jnp.float32)
    b = x.shape[0]
    return _PointState(obs={"x": x, "t": jnp.zeros(b, jnp.int32)}, success=jnp.zeros(b, bool),
                       done=jnp.zeros(b, bool), steps=jnp.zeros(b, jnp.int32), task_ids=jnp.asarray(task_ids))

  def step(self, state, actions):
    run = ~state.done
    x = jnp.where(run, state.obs["x"] + jnp.clip(actions[:, 0], -0.1, 0.1), state.obs["x"])
    steps = state.steps + run.astype(jnp.int32)
    success = state.success | (x >= jnp.asarray(self.goals)[state.task_ids])
    done = state.done | success | (steps >= self.limit)
    return state.replace(obs={"x": x, "t": steps}, success=success, done=done, steps=steps)


@pytest.mark.parametrize("replan", [None, 3])
def test_replayed_expert_through_rollout_path_matches_it(replan):
  env = _PointEnv()
  tids = np.repeat(np.arange(4, dtype=np.int32), 2)
  iids = np.tile(np.arange(2, dtype=np.int32), 4)
  state, actions = env.reset(None, tids, iids), []
  for _ in range(env.limit):  # closed loop: proportional steps toward the goal
    a = jnp.zeros((len(tids), 7)).at[:, 0].set(jnp.asarray(env.goals)[tids] - state.obs["x"] + 0.01)
    actions.append(a)
    state = env.step(state, a)
  table = np.full((len(tids), env.limit + H, 7), -1.0, np.float32)  # beyond the record: moves back (must not run)
  table[:, :env.limit] = np.swapaxes(np.stack(actions), 0, 1)
  table = jnp.asarray(table)

  def replay(obs, rng):
    idx = obs["t"][:, None] + jnp.arange(H)[None]             # [B, H] steps taken + chunk offsets
    return jnp.take_along_axis(table, idx[..., None], axis=1)   # [B, H, 7]

  out = jax.jit(lambda: suite_lib.rollout(env, replay, jax.random.PRNGKey(0), jnp.asarray(tids), jnp.asarray(iids),
                                          chunk=H, replan=replan))()
  np.testing.assert_array_equal(np.asarray(out["success"]), np.asarray(state.success))
  np.testing.assert_array_equal(np.asarray(out["steps"]), np.asarray(state.steps))
  np.testing.assert_allclose(np.asarray(out["state"].obs["x"]), np.asarray(state.obs["x"]), rtol=1e-6)
  assert np.asarray(out["success"]).tolist() == [True] * 6 + [False] * 2  # the far goal fails at the limit
  assert np.all(np.asarray(out["done"]))


@pytest.mark.slow
def test_expert_through_rollout_path_scores_its_success_rate():
  env = suite_lib.make_env("spatial", render=False)
  tids = np.repeat(np.arange(10, dtype=np.int32), 2)
  iids = np.tile(np.arange(2, dtype=np.int32), 10)
  max_steps = 120
  final, traj = expert_lib.run_expert(env, tids, iids, max_steps=max_steps, record=True)
  expert_success = np.asarray(final.success)
  actions = np.asarray(traj["actions"])                       # [T, B, 7]
  t_rec = actions.shape[0]
  table = np.zeros((len(tids), max_steps + H, 7), np.float32)  # padded: time beyond the record is a no-op
  table[:, :t_rec] = np.swapaxes(actions, 0, 1)
  table = jnp.asarray(table)

  def replay(obs, rng):
    t = obs["t"]                                              # [B] control steps taken
    idx = t[:, None] + jnp.arange(H)[None]
    return jnp.take_along_axis(table, idx[..., None], axis=1)  # [B, H, 7]

  out = jax.jit(lambda: suite_lib.rollout(_ClockEnv(env), replay, jax.random.PRNGKey(0), jnp.asarray(tids),
                                          jnp.asarray(iids), chunk=H, max_steps=max_steps))()
  success = np.asarray(out["success"])
  assert expert_success.mean() >= 0.95
  np.testing.assert_array_equal(success, expert_success)
  # Success is latched and episodes freeze once done.
  assert np.all(np.asarray(out["done"])[success])
