"""MJX suite: tables, OOD perturbations and input validation (no physics compile; fast)."""
import mujoco
import numpy as np
import pytest

from ddvla_jax.envs import suite as suite_lib
from ddvla_jax.envs import tasks as tasks_lib


@pytest.fixture(scope="module")
def goal():
  return suite_lib.Env("goal", render=False)


def test_four_suites_ten_tasks_fifty_inits():
  for name in tasks_lib.SUITES:
    env = suite_lib.Env(name, render=False)
    assert env.num_tasks == 10 and len(set(env.task_names)) == 10
    assert env._init_qpos.shape[:2] == (10, 50)
    instr = env.instructions(np.arange(10))
    assert len(set(instr)) == 10, instr
    assert np.all(env.max_steps(np.arange(10)) == tasks_lib.MAX_STEPS[name])
    # 50 distinct init states per task
    q = np.asarray(env._init_qpos)
    for t in range(10):
      assert len({tuple(np.round(r, 5)) for r in q[t]}) == 50
  # Each MJX suite takes the step limit of the LIBERO suite it mirrors (one source: envs/libero.py).
  assert tasks_lib.MAX_STEPS == {"spatial": 220, "object": 280, "goal": 300, "long": 520}
  assert tasks_lib.SUITES == ("spatial", "object", "goal", "long")


def test_robot_is_primitive_panda(goal):
  m = goal.mj_model
  types = set(np.asarray(m.geom_type).tolist())
  assert int(mujoco.mjtGeom.mjGEOM_CYLINDER) not in types
  assert int(mujoco.mjtGeom.mjGEOM_MESH) not in types
  assert m.nu == 9  # 7 arm joints + 2 fingers
  jr = np.asarray(m.jnt_range)
  j4 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "joint4")
  np.testing.assert_allclose(jr[j4], [-3.0718, -0.0698])
  # only fingertip pads and the hand collide on the robot side
  pair_geoms = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
                for g in np.concatenate([m.pair_geom1, m.pair_geom2])}
  robot_geoms = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)
                 if m.geom_bodyid[g] <= m.body("right_finger").id and m.geom_bodyid[g] > 0}
  assert pair_geoms & robot_geoms == {"left_pad", "right_pad", "hand"}
  assert m.cam("agentview").id >= 0 and m.cam("wrist").id >= 0


def test_init_tables_deterministic():
  a = suite_lib.Env("spatial", render=False)
  b = suite_lib.Env("spatial", render=False)
  np.testing.assert_array_equal(np.asarray(a._init_qpos), np.asarray(b._init_qpos))
  np.testing.assert_array_equal(np.asarray(a._init_body_pos), np.asarray(b._init_body_pos))
  c = suite_lib.Env("spatial", render=False, seed=1)
  assert not np.allclose(np.asarray(a._init_qpos), np.asarray(c._init_qpos))


def test_unknown_names_raise(goal):
  with pytest.raises(ValueError, match="unknown suite"):
    suite_lib.make_env("kitchen")
  with pytest.raises(ValueError, match=r"unknown perturbation 'weather' \(bad part\(s\) \['weather'\]\)"):
    suite_lib.make_env("goal", perturbation="weather", render=False)
  with pytest.raises(ValueError, match=r"unknown perturbation 'lang\+fog'"):
    suite_lib.parse_perturbation("lang+fog")
  assert suite_lib.parse_perturbation("lang+vision") == {"lang", "vision"} and not suite_lib.parse_perturbation(None)
  with pytest.raises(ValueError, match="unknown camera"):
    suite_lib.make_env("goal", cameras=("top",), render=False)
  with pytest.raises(ValueError, match="unknown task"):
    goal.task_id("make coffee")
  with pytest.raises(ValueError, match="task id 10 out of range"):
    goal.instructions([10])
  with pytest.raises(ValueError, match="init_ids must lie in"):
    goal.reset(None, np.array([0], np.int32), np.array([50], np.int32))
  with pytest.raises(ValueError, match=r"\[B\] int32"):
    goal.reset(None, np.zeros((2, 2), np.int32), np.zeros((2, 2), np.int32))


def test_lang_perturbation_changes_only_instructions(goal):
  lang = suite_lib.Env("goal", "lang", render=False)
  assert all(a != b for a, b in zip(goal.instructions(range(10)), lang.instructions(range(10))))
  assert lang.instructions([1])[0] == "slice open the top drawer and place the bowl inside"
  np.testing.assert_array_equal(np.asarray(goal._init_qpos), np.asarray(lang._init_qpos))
  np.testing.assert_array_equal(goal.mj_model.geom_rgba, lang.mj_model.geom_rgba)
  custom = suite_lib.make_env("goal", render=False, instructions={"turn_on_stove": "ignite it"})
  assert custom.instructions([9]) == ["ignite it"]
  assert custom.instructions([0]) == goal.instructions([0])


def test_vision_perturbation_changes_only_listed_geoms(goal):
  vis = suite_lib.Env("goal", "vision", render=False)
  m0, m1 = goal.mj_model, vis.mj_model
  listed = set(tasks_lib.GOAL_VISION)
  changed = set()
  for g in range(m0.ngeom):
    if not (np.allclose(m0.geom_rgba[g], m1.geom_rgba[g]) and np.allclose(m0.geom_size[g], m1.geom_size[g])):
      changed.add(mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_GEOM, g))
  # the listed geoms (plus labels riding on a rescaled body) and nothing else
  assert listed <= changed
  assert changed - listed <= {"cheese_label"}, changed - listed
  bowl = m0.geom("bowl_g").id
  np.testing.assert_allclose(m1.geom_size[bowl], m0.geom_size[bowl] * 1.15, rtol=1e-5)
  # physics follows the size: the larger bowl rests higher
  qa = vis._free_qadr["bowl"]
  assert np.all(np.asarray(vis._init_qpos)[:, :, qa + 2] > np.asarray(goal._init_qpos)[:, :, qa + 2])
  assert goal.instructions(range(10)) == vis.instructions(range(10))


def test_vision_success_bands_follow_the_rescaled_sizes():
  """An object resting on a rescaled support (or rescaled itself) sits higher; the band moves with it."""
  base = tasks_lib.get_suite("goal")
  vis = tasks_lib.apply_vision(base)
  clause = lambda s: next(c for c in s.tasks[6].success if c[0] == "rel")  # put_cheese_in_bowl
  (_, obj, ref, lo0, hi0), (_, _, _, lo1, hi1) = clause(base), clause(vis)
  assert (obj, ref) == ("cheese", "bowl")
  rest = lambda s: s.top(ref) + s.body(obj).half_height  # resting height above the bowl's origin
  dz = rest(vis) - rest(base)
  assert dz > 0.004  # bowl x1.15 and cheese x1.1
  np.testing.assert_allclose([lo1[2] - lo0[2], hi1[2] - hi0[2]], [dz, dz], atol=1e-7)
  assert lo1[:2] == lo0[:2] and hi1[:2] == hi0[:2]
  # Both bands hold their object's nominal resting height at the same place.
  assert lo0[2] < rest(base) < hi0[2] and lo1[2] < rest(vis) < hi1[2]
  assert (rest(vis) - lo1[2]) == pytest.approx(rest(base) - lo0[2])
  # Clauses on unscaled bodies and joint clauses are untouched.
  assert tasks_lib.apply_vision(tasks_lib.get_suite("goal")).tasks[0].success == base.tasks[0].success


def test_layout_perturbation_mirrors_positions_only(goal):
  lay = suite_lib.Env("goal", "layout", render=False)
  q0, q1 = np.asarray(goal._init_qpos), np.asarray(lay._init_qpos)
  for n, a in goal._free_qadr.items():
    np.testing.assert_allclose(q1[:, :, a + 1], -q0[:, :, a + 1], atol=1e-6)
    np.testing.assert_allclose(q1[:, :, a], q0[:, :, a], atol=1e-6)
  fixed = [goal.body_id(b.name) for b in goal.spec.bodies if b.kind == "fixed"]
  m0, m1 = np.asarray(goal._init_body_pos), np.asarray(lay._init_body_pos)
  np.testing.assert_allclose(m1[:, :, fixed, 1], -m0[:, :, fixed, 1], atol=1e-6)
  others = np.setdiff1d(np.arange(m0.shape[2]), fixed)
  np.testing.assert_array_equal(m1[:, :, others], m0[:, :, others])
  np.testing.assert_array_equal(goal.mj_model.geom_rgba, lay.mj_model.geom_rgba)
  assert goal.instructions(range(10)) == lay.instructions(range(10))


def test_object_suite_identity_colours():
  env = suite_lib.Env("object", render=False)
  rgba = np.asarray(env._rgba)
  g = env.mj_model.geom("item0_g").id
  # the target slot wears a different object's colours in every task
  assert len({tuple(rgba[t, g]) for t in range(10)}) == 10


def test_paraphrase_sets_distinct():
  for name in tasks_lib.SUITES:
    for t in tasks_lib.get_suite(name).tasks:
      assert len(t.paraphrases) >= 3
      assert len(set(t.paraphrases)) == len(t.paraphrases), t.paraphrases
      assert t.instruction not in t.paraphrases


def test_jitted_rollout_takes_the_suite_step_limit(goal):
  """rollout(max_steps=None) inside jit (ids traced) runs the suite's limit.

  Traced with eval_shape only (no MJX compile): the scan length shows in the
  frames' leading axis.
  """
  import jax
  import jax.numpy as jnp
  env = goal
  policy = lambda obs, key: jnp.zeros((obs["proprio"].shape[0], 4, 7), jnp.float32)
  fn = jax.jit(lambda t, i: suite_lib.rollout(env, policy, jax.random.key(0), t, i, chunk=4,
                                              return_frames=True))
  out = jax.eval_shape(fn, jnp.zeros((2,), jnp.int32), jnp.zeros((2,), jnp.int32))
  assert out["frames"].shape[0] == int(env.max_steps(np.arange(env.num_tasks)).max()) == 300


def test_pick_centres_tightly_only_over_objects_nearly_as_wide_as_the_gripper():
  """The vision perturbation's enlarged bowls get a 5 mm hover tolerance; base plans keep 2 cm."""
  for name in ("spatial", "goal"):
    base = tasks_lib.get_suite(name)
    vis = tasks_lib.apply_vision(base)
    obj = "bowl_a" if name == "spatial" else "bowl"
    hover = lambda s: tasks_lib.pick(s, obj)[0]["tol"]
    assert hover(base) == 0.02 and hover(vis) == 0.005
    base_tols = {w["tol"] for t in base.tasks for w in t.plan(base)}
    assert 0.005 not in base_tols


@pytest.mark.parametrize("suite,perturbation,seed", [("spatial", None, 0), ("object", "layout", 1),
                                                      ("goal", "vision", 0)])
def test_init_layout_is_where_the_env_puts_every_body(suite, perturbation, seed):
  """`init_layout` (no MuJoCo model) gives the positions the Env's tables hold: free bodies in
  qpos, fixed ones in body_pos, for every task and a spread of inits (object: its own init_fn)."""
  env = suite_lib.Env(suite, perturbation, render=False, seed=seed)
  q, bpos = np.asarray(env._init_qpos), np.asarray(env._init_body_pos)
  for t in range(env.num_tasks):
    for i in (0, 17, 49):
      pos = suite_lib.init_layout(suite, t, i, seed=seed, perturbation=perturbation)
      for name, p in pos.items():
        b = env.spec.body(name)
        got = q[t, i, env._free_qadr[name]:env._free_qadr[name] + 3] if b.kind == "free" else bpos[t, i, env.body_id(name)]
        np.testing.assert_allclose(got, p, atol=1e-6, err_msg=f"{suite} task {t} init {i} {name}")
  with pytest.raises(ValueError, match="init_id 50 out of range"):
    suite_lib.init_layout(suite, 0, 50)
  with pytest.raises(ValueError, match="task_id 10 out of range"):
    suite_lib.init_layout(suite, 10, 0)


def test_others_moved_counts_objects_the_task_does_not_name(goal):
  """A wrong pick: the target bowl left where it stood but another free object carried away. Moving the
  task's own object or its reference (the plate), or nudging another one by less than MOVED_M, does not
  count."""
  env = goal
  t = env.task_id("put_bowl_on_plate")
  free = [b.name for b in env.spec.bodies if b.kind == "free"]
  other = next(n for n in free if n not in ("bowl", "plate"))
  x0 = np.zeros((5, env.mj_model.nbody, 3))
  x1 = x0.copy()
  x1[1, env.body_id(other)] += [0.1, 0.0, 0.0]                               # carried 10 cm
  x1[2, env.body_id(other)] += [0.0, 0.0, 0.015]                             # nudged, less than MOVED_M
  x1[3, env.body_id("bowl")] += [0.0, 0.2, 0.0]                              # the target itself
  x1[4, env.body_id("plate")] += [0.05, 0.0, 0.0]                            # the reference
  assert env.others_moved([t] * 5, x0, x1).tolist() == [False, True, False, False, False]
  fixed = next(b.name for b in env.spec.bodies if b.kind == "fixed")         # fixed bodies never count
  x1[0, env.body_id(fixed)] += [0.1, 0.0, 0.0]
  assert not env.others_moved([t], x0[:1], x1[:1])[0]


def test_failure_modes_name_the_first_unmet_clause(goal):
  """Host-side, from first and last body positions: the bowl left where it stood is "untouched", moved
  but not on the plate "moved_off_target", placed inside the clause's box "succeeded"; a drawer short of
  its threshold "joint_short"."""
  env, M = goal, suite_lib.FAILURE_MODES
  bowl_task, drawer_task = env.task_id("put_bowl_on_plate"), env.task_id("open_middle_drawer")
  kind, a, b, lo, hi = (np.asarray(x) for x in env._succ)
  bowl, plate = env.body_id("bowl"), env.body_id("plate")
  assert (kind[bowl_task, 0], a[bowl_task, 0], b[bowl_task, 0]) == (0, bowl, plate)
  nb, nq = env.mj_model.nbody, env.mj_model.nq
  x0 = np.zeros((5, nb, 3))
  x0[:, bowl], x0[:, plate] = [0.5, 0.2, 0.03], [0.5, -0.1, 0.01]
  x1, q1 = x0.copy(), np.zeros((5, nq))
  x1[1, bowl] += [0.0, 0.0, 0.015]                                            # nudged less than MOVED_M
  x1[2, bowl] = [0.5, 0.35, 0.03]                                             # carried away from the plate
  x1[3, bowl] = x1[3, plate] + (lo[bowl_task, 0] + hi[bowl_task, 0]) / 2       # on the plate
  tids = [bowl_task, bowl_task, bowl_task, bowl_task, drawer_task]
  modes, miss = env.failure_modes(tids, x0, x1, q1)
  assert [M[m] for m in modes] == ["untouched", "untouched", "moved_off_target", "succeeded", "joint_short"]
  # The distance from the clause's box: the carried bowl sits 0.45 m along y from the plate.
  rel = x1[2, bowl] - x1[2, plate]
  gap = np.maximum(rel - hi[bowl_task, 0], 0) + np.maximum(lo[bowl_task, 0] - rel, 0)
  assert miss[2] == pytest.approx(np.linalg.norm(gap)) and 0.3 < miss[2] < 0.5
  assert np.isnan(miss[3]) and np.isnan(miss[4]) and miss[0] > 0
  j = a[drawer_task, 0]
  q1[4, j] = lo[drawer_task, 0, 0] + 0.01                                     # pulled past its threshold
  assert M[env.failure_modes(tids, x0, x1, q1)[0][4]] == "succeeded"
  # How far the drawer got, over its threshold: past it (1.x) here, short of it (0.5) below; NaN without one.
  frac = env.joint_fraction(tids, q1)
  assert frac[4] == pytest.approx((lo[drawer_task, 0, 0] + 0.01) / lo[drawer_task, 0, 0]) and frac[4] > 1
  assert np.all(np.isnan(frac[:4]))
  q_half = q1.copy()
  q_half[4, j] = 0.5 * lo[drawer_task, 0, 0]
  assert env.joint_fraction(tids, q_half)[4] == pytest.approx(0.5)
  x1[3, bowl, 2] += 0.2                                                        # 0.2 m above the box's centre
  modes, miss = env.failure_modes(tids, x0, x1, q1)
  assert M[modes[3]] == "moved_off_target"
  assert miss[3] == pytest.approx(0.2 - (hi[bowl_task, 0, 2] - lo[bowl_task, 0, 2]) / 2)
