"""Scripted experts succeed on a few goal-suite tasks (the full 40-task table is a
measurement: docs/expert_success.md). One compiled batch of 4 episodes."""
import numpy as np
import pytest

from ddvla_jax.envs import expert as expert_lib
from ddvla_jax.envs import suite as suite_lib

# ~2 min compile + ~1-4 min of episodes on 2 shared CPU cores: run with -m slow.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def result():
  env = suite_lib.Env("goal", render=False)
  names = ["put_bowl_on_cabinet", "open_middle_drawer", "turn_on_stove", "put_bottle_on_rack"]
  tids = np.array([env.task_id(n) for n in names], np.int32)
  iids = np.array([0, 1, 2, 3], np.int32)
  state, _ = expert_lib.run_expert(env, tids, iids)
  return env, names, state


def test_expert_succeeds(result):
  env, names, state = result
  succ = np.asarray(state.success)
  assert succ.all(), dict(zip(names, succ.tolist()))
  assert not np.asarray(state.failed).any()
  assert np.all(np.asarray(state.steps) < env.max_steps(np.asarray(state.task_ids)))


def test_gripper_held_object_while_lifted(result):
  env, names, state = result
  # the bowl was carried up onto the 22 cm cabinet top and the bottle onto the rack
  xpos = np.asarray(state.data.xpos)
  assert xpos[0, env.body_id("bowl"), 2] > 0.2
  assert xpos[3, env.body_id("bottle"), 2] > 0.07
  # the drawer slid open and the knob turned
  qpos = np.asarray(state.data.qpos)
  assert qpos[1, env._jadr["middle_drawer_joint"]] > 0.1
  assert qpos[2, env._jadr["knob_joint"]] > 0.6


def test_long_drawer_tasks_regressions():
  """Init states that failed before two expert fixes: the released bottle was
  tipped by the retreat (bottle_rack_middle_drawer) and the cheese approach
  swept the fingers through the open drawer and pushed it shut
  (top_drawer_cheese)."""
  env = suite_lib.Env("long", render=False)
  a, b = env.task_id("bottle_rack_middle_drawer"), env.task_id("top_drawer_cheese")
  tids = np.array([a, a, b, b, b], np.int32)
  iids = np.array([5, 6, 3, 4, 7], np.int32)
  state, _ = expert_lib.run_expert(env, tids, iids)
  assert np.asarray(state.success).all(), np.asarray(state.success).tolist()
  qpos, xpos = np.asarray(state.data.qpos), np.asarray(state.data.xpos)
  assert (xpos[:2, env.body_id("bottle"), 2] > 0.08).all()  # upright on the rack (centre 0.09)
  assert (qpos[2:, env._jadr["top_drawer_joint"]] > 0.12).all()  # still pulled out (~0.14)
