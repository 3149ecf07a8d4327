"""evaluation/grasp_trace.py: the loss-mode classifier on hand-built tracks, its per-task tables on a
synthetic spatial trace, and `rollout(trace=...)` on a plain-JAX env (fast; the MJX rollout with the
trace on and off is in test_envs_api.py, slow)."""
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax.envs import suite as suite_lib
from ddvla_jax.evaluation import grasp_trace as gt

T = 80
Z0 = 0.02     # the bowl's resting centre height


def _track(lift_at=10, lift=0.20, carry_to=0.4, loss_at=None, fall_to=Z0, open_at=None, lower_at=None,
           close_again_at=None):
  """A bowl at x=0 picked at `lift_at`, raised by `lift` over 10 steps and carried along x (0.01 m/step, to
  `carry_to`); at `lower_at` it is lowered to rest with the hand; at `loss_at` it falls to `fall_to` in two
  steps while the hand stays; the gripper is commanded closed from lift_at - 3 until `open_at` (then open,
  closed again from `close_again_at`). Box: |x - 0.6| <= 0.05, |y| <= 0.05 (xy).
  -> (obj, eef, grip, miss_xy, obj0)."""
  t = np.arange(T, dtype=np.float64)
  x = np.clip((t - lift_at) * 0.01, 0.0, carry_to)
  z = Z0 + lift * np.clip((t - lift_at) / 10.0, 0.0, 1.0)
  if lower_at is not None:
    z = np.where(t >= lower_at, Z0 + lift * np.clip(1 - (t - lower_at) / 5.0, 0.0, 1.0), z)
  eef = np.stack([x, np.zeros(T), z + 0.005], -1)               # the pads hold the bowl 5 mm below the site
  obj = eef - [0.0, 0.0, 0.005]
  if loss_at is not None:                                       # falls out of the hand, which goes on
    f = np.clip((t - loss_at) / 2.0, 0.0, 1.0)[:, None]
    obj = np.where(t[:, None] >= loss_at, obj[loss_at] * (1 - f) + np.array([obj[loss_at, 0], 0.0, fall_to]) * f, obj)
  if lower_at is not None and open_at is not None:              # after the release the hand rises, the bowl stays
    eef = np.where(t[:, None] > open_at + 2, eef + [0.0, 0.0, 0.01] * (t[:, None] - open_at - 2), eef)
    obj = np.where(t[:, None] > open_at, obj[open_at], obj)
  grip = np.where(t >= lift_at - 3, 1.0, -1.0)
  if open_at is not None:
    grip = np.where(t >= open_at, -1.0, grip)
  if close_again_at is not None:
    grip = np.where(t >= close_again_at, 1.0, grip)
  miss = gt.box_xy_distance(obj[:, :2], np.array([0.6, 0.0]), [-0.05, -0.05, 0], [0.05, 0.05, 0])
  return obj, eef, grip, miss, np.array([0.0, 0.0, Z0])


def _mode(**kw):
  return gt.classify_episode(*_track(**kw))


def test_box_xy_distance_is_zero_inside_and_the_gap_outside():
  lo, hi = [-0.05, -0.05, 0.01], [0.05, 0.05, 0.04]
  ref = np.array([0.4, -0.1, 0.0])
  d = gt.box_xy_distance(np.array([[0.42, -0.12, 0.3], [0.4 + 0.15, -0.1, 0.02], [0.5, 0.0, 0.0]]), ref, lo, hi)
  np.testing.assert_allclose(d, [0.0, 0.10, np.hypot(0.05, 0.05)], atol=1e-12)   # z never counts


def test_slipped_while_commanded_closed():
  r = _mode(loss_at=40)
  assert r["mode"] == "slipped", r
  assert r["t_lift"] == 12 and r["t_loss"] in (41, 42) and r["t_release"] is None
  assert r["miss_xy_cm_at_loss"] == pytest.approx(100 * (0.55 - 0.30), abs=1.5)   # lost 25 cm short of the box
  assert not r["relifted"]


def test_released_early_far_from_the_target_while_in_the_air():
  r = _mode(open_at=40, loss_at=41)
  assert r["mode"] == "released_early", r
  assert r["t_release"] == 40 and r["drop_cm"] == pytest.approx(20.0, abs=0.5)


def test_a_release_over_the_box_is_a_placement_not_an_early_release():
  # Carried to x = 0.58 (inside the box's footprint) and dropped from 20 cm: aimed at the target.
  r = _mode(carry_to=0.58, open_at=75, loss_at=76)
  assert r["mode"] == "set_down_off_target", r
  assert r["miss_xy_cm_at_loss"] == 0.0


def test_set_down_at_the_wrong_place():
  r = _mode(carry_to=0.3, lower_at=50, open_at=60)
  assert r["mode"] == "set_down_off_target", r
  assert r["t_release"] == 60 and r["drop_cm"] < 100 * gt.DROP_M and r["t_loss"] > 60


def test_never_lifted_when_pushed_along_the_table():
  r = _mode(lift=0.0)
  assert r["mode"] == "never_lifted" and r["t_lift"] is None, r
  # a rise just under LIFT_M still counts as never lifted; just over it, as lifted
  assert _mode(lift=gt.LIFT_M - 0.005)["mode"] == "never_lifted"
  assert _mode(lift=gt.LIFT_M + 0.005)["mode"] == "held_to_end"


def test_held_to_the_end_and_a_harmless_open_flicker():
  assert _mode()["mode"] == "held_to_end"
  # one open step while the bowl stays in the hand loses nothing: still held
  assert _mode(open_at=30, close_again_at=31)["mode"] == "held_to_end"
  # an open stretch long before a slip (closed again for more than RELEASE_WINDOW steps) is not the cause
  assert _mode(open_at=25, close_again_at=27, loss_at=40)["mode"] == "slipped"
  # but a flicker just before the fall is: a gripper-token error
  r = _mode(open_at=39, close_again_at=40, loss_at=40)
  assert r["mode"] == "released_early" and r["t_release"] == 39, r


def test_fingers_and_relift_are_reported():
  obj, eef, grip, miss, obj0 = _track(loss_at=30)
  obj[60:, 2] = Z0 + 0.1                                  # picked up again later
  fingers = np.full(T, 0.059)
  r = gt.classify_episode(obj, eef, grip, miss, obj0, fingers=fingers)
  assert r["mode"] == "slipped" and r["relifted"] and r["fingers_mm_at_lift"] == 59.0


def test_z_reversals_count_turns_and_ignore_pauses():
  z = np.concatenate([np.linspace(0, 0.2, 10), np.full(5, 0.2) + 0.001 * (np.arange(5) % 2),   # up, jitter
                      np.linspace(0.2, 0.05, 8), np.linspace(0.05, 0.3, 12)])                  # down, up
  assert gt.z_reversals(z) == 2
  assert gt.z_reversals(np.linspace(0, 0.3, 20)) == 0


def test_held_over_the_box_without_opening_then_slipped():
  # Carried over the box's footprint (x >= 0.55 from step 65) at 22 cm, never opened, fell at 75.
  obj, eef, grip, miss, obj0 = _track(carry_to=0.58, loss_at=75)
  t = np.arange(T)
  above = obj[:, 2] - 0.04 + 0.001 * np.abs(t - 70)    # its lowest over the box at step 70
  z_cmd = np.where(t > 70, 1.0, -0.5)                  # down to there, then back up
  r = gt.classify_episode(obj, eef, grip, miss, obj0, above_box=above, z_cmd=z_cmd)
  assert r["mode"] == "slipped" and r["drop_cm"] == pytest.approx(20.0, abs=0.5), r
  assert r["z_cmd_at_lowest"] == -0.5 and r["z_cmd_after_lowest"] == 1.0
  assert r["over_box_steps"] >= 8 and not r["open_over_box"]
  assert r["min_cm_above_box"] == pytest.approx(18.0, abs=0.5)
  assert r["z_reversals"] == 0                        # straight up and over: no bobbing
  r = gt.classify_episode(*_track(loss_at=40), above_box=np.zeros(T))
  assert r["over_box_steps"] == 0 and r["min_cm_above_box"] is None


@pytest.fixture(scope="module")
def spatial():
  return suite_lib.Env("spatial", render=False)


def test_diagnose_counts_moved_off_target_failures_per_task(spatial):
  """A synthetic spatial trace (no physics): task 0 with a bowl that slips on the way, one placed on
  the plate (succeeded), one left where it stood (untouched: not classified)."""
  env = spatial
  bowl, plate = env.body_id("bowl_a"), env.body_id("plate")
  nb = env.mj_model.nbody
  init = np.zeros((3, nb, 3))
  init[:, bowl], init[:, plate] = [0.42, -0.01, Z0], [0.42, -0.16, 0.01]
  obj, eef, grip, _, _ = _track(loss_at=40)
  xpos = np.repeat(init[None], T, 0)
  xpos[:, 0, bowl] = obj + init[0, bowl] - [0, 0, Z0]
  xpos[-1, 1, bowl] = init[1, plate] + [0.0, 0.0, 0.026]       # on the plate at the end
  proprio = np.zeros((T, 3, 8))
  proprio[:, 0, :3] = eef + init[0, bowl] - [0, 0, Z0]
  action = np.zeros((T, 3, 7))
  action[:, 0, 6] = grip
  tids, iids = np.zeros(3, np.int32), np.arange(3)
  success, steps = np.array([False, True, False]), np.array([T, T, T])
  diag = gt.diagnose(env, tids, iids, success, steps, init, np.zeros((3, env.mj_model.nq)),
                     {"xpos": xpos, "proprio": proprio, "action": action})
  (task,) = diag["tasks"]
  assert task["failure_by_init"] == ["moved_off_target", "succeeded", "untouched"]
  assert task["loss_modes"]["slipped"] == 1 and sum(task["loss_modes"].values()) == 1
  assert diag["loss_modes"]["slipped"] == 1 and [e["init_id"] for e in diag["episodes"]] == [0]
  # it fell 20 cm, never over the plate (y = -0.01 against the plate's box -0.215..-0.105)
  assert diag["loss_details"] == {"slipped_in_air": 1, "held_over_box": 0, "held_over_box_low_closed": 0,
                                  "rose_from_over_box": 0}
  assert diag["successes"] == {"lifted": 0}          # the placed bowl never rose LIFT_M in this trace
  assert "slipped" in gt.report(diag)
  ref = {"tasks": [{"task_id": 0, "failure_by_init": ["moved_off_target", "moved_off_target", "untouched"]}]}
  assert gt.agreement(diag, ref) == {"episodes_compared": 3, "episodes_same": 2}
  assert "turns_up_by_chunk_step" not in diag                  # no chunk given: no phase table
  # The slipping bowl's z command: down, then up at step 24 (a new chunk of 8) and at 29 (inside one),
  # both between its lift (10) and its loss (40); one more turn after the loss is not counted.
  z = np.full(T, -0.5)
  z[24:27], z[29:31], z[50:52] = 1.0, 1.0, 1.0
  action[:, 0, 2] = z
  diag = gt.diagnose(env, tids, iids, success, steps, init, np.zeros((3, env.mj_model.nq)),
                     {"xpos": xpos, "proprio": proprio, "action": action}, chunk=8)
  assert diag["episodes"][0]["z_turns_up"] == [24, 29]
  assert diag["turns_up_by_chunk_step"] == {"chunk": 8, "lost": [1, 0, 0, 0, 0, 1, 0, 0], "succeeded": [0] * 8}
  assert "z turns up by step of the 8-action chunk" in gt.report(diag)


@flax.struct.dataclass
class _LineState:
  obs: dict
  success: jax.Array
  done: jax.Array
  steps: jax.Array
  task_ids: jax.Array


class _LineEnv:
  """x += action[0] until x > 1 (success) or 12 steps; finished episodes freeze."""
  num_tasks = 1

  def max_steps(self, task_ids):
    return np.full(np.shape(task_ids), 12, np.int32)

  def reset(self, rng, task_ids, init_ids):
    b = np.shape(task_ids)[0]
    return _LineState(obs={"proprio": jnp.zeros((b, 8))}, success=jnp.zeros(b, bool), done=jnp.zeros(b, bool),
                      steps=jnp.zeros(b, jnp.int32), task_ids=jnp.asarray(task_ids))

  def step(self, state, actions):
    run = ~state.done
    p = jnp.where(run[:, None], state.obs["proprio"].at[:, 0].add(actions[:, 0]), state.obs["proprio"])
    steps = state.steps + run.astype(jnp.int32)
    success = state.success | (p[:, 0] > 1.0)
    return state.replace(obs={"proprio": p}, success=success, done=state.done | success | (steps >= 12), steps=steps)


def test_rollout_trace_off_changes_nothing_and_on_records_each_step():
  env = _LineEnv()

  def policy(obs, keys):
    b = obs["proprio"].shape[0]
    speed = jnp.array([0.3, 0.05])[:b, None]
    return jnp.zeros((b, 4, 7)).at[:, :, 0].set(speed + 0.01 * jnp.arange(4)).at[:, :, 6].set(1.0)

  tids, iids = jnp.zeros(2, jnp.int32), jnp.arange(2, dtype=jnp.int32)
  run = lambda **kw: jax.jit(lambda: suite_lib.rollout(env, policy, jax.random.key(0), tids, iids, chunk=4, **kw))()
  off, on = run(), run(trace=True)
  assert "trace" not in off and set(off) == set(on) - {"trace"}
  for k in off:
    for a, b in zip(jax.tree.leaves(off[k]), jax.tree.leaves(on[k])):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=k)
  tr = on["trace"]
  assert set(tr) == {"action", "proprio"}      # no MJX data: no xpos
  assert tr["action"].shape == (12, 2, 7) and tr["proprio"].shape == (12, 2, 8)
  np.testing.assert_allclose(np.asarray(tr["action"])[:8, 1, 0], 0.05 + 0.01 * np.tile(np.arange(4), 2), rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(tr["proprio"])[-1], np.asarray(on["state"].obs["proprio"]))
  n = int(on["steps"][0])                          # the fast episode finished early: its rows freeze
  assert bool(on["success"][0]) and n < 12
  np.testing.assert_array_equal(np.asarray(tr["proprio"])[n - 1:, 0], np.asarray(tr["proprio"])[-1:, 0].repeat(12 - n + 1, 0))


@pytest.mark.slow  # two MJX rollout compiles (~2-4 min on 2 CPU cores)
def test_mjx_rollout_trace_off_is_the_same_rollout_and_on_tracks_the_bodies():
  env = suite_lib.make_env("spatial", image_size=16)

  def policy(obs, keys):  # down and closing: the fingers move, the arm moves
    b = obs["proprio"].shape[0]
    return jnp.zeros((b, 4, 7)).at[:, :, 2].set(-0.3).at[:, :, 6].set(jnp.array([-1.0, -1.0, 1.0, 1.0]))

  tids, iids = np.array([0, 3], np.int32), np.array([0, 1], np.int32)
  run = lambda **kw: jax.jit(lambda: suite_lib.rollout(env, policy, jax.random.key(0), tids, iids, chunk=4,
                                                       max_steps=6, **kw))()
  off, on = run(), run(trace=True)
  assert "trace" not in off and set(off) == set(on) - {"trace"}
  for k in off:
    for a, b in zip(jax.tree.leaves(off[k]), jax.tree.leaves(on[k])):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=k)
  tr = {k: np.asarray(v) for k, v in on["trace"].items()}
  assert tr["xpos"].shape == (6, 2, env.mj_model.nbody, 3) and tr["proprio"].shape == (6, 2, 8)
  np.testing.assert_array_equal(tr["xpos"][-1], np.asarray(on["state"].data.xpos))
  np.testing.assert_array_equal(tr["action"][:, 0, 6], [-1, -1, 1, 1, -1, -1])
  fingers = tr["proprio"][:, :, 6:8].sum(-1)                  # open at 0.08; closing after step 2
  assert fingers[1].min() > 0.07 and fingers[3].max() < fingers[1].min() - 0.01
  assert tr["proprio"][-1, 0, 2] < tr["proprio"][0, 0, 2] - 0.02  # the grip site went down


def test_cli_refuses_a_decode_setting_without_a_value_in_one_line(tmp_path, capsys):
  # --decode takes the eval's FIELD=VALUE syntax; a bare word is a one-line error, before any checkpoint loads.
  rc = gt.main(["--workdir", str(tmp_path / "none"), "--decode", "argmax", "--out", str(tmp_path / "o")])
  err = capsys.readouterr().err
  assert rc == 2 and "FIELD=VALUE" in err and "argmax" in err and len(err.strip().splitlines()) == 1
  assert not (tmp_path / "o").exists()


def test_cli_makes_its_output_folders_before_the_rollout(tmp_path, monkeypatch):
  # A --save_trace in a folder that does not exist yet once failed after a 15-minute rollout (nothing
  # saved): both folders are made before the policy loads, so a bad path fails at once.
  made = {}

  def stop(*a, **k):  # the checkpoint load: record what exists by then, and stop there
    made.update(out=(tmp_path / "o").is_dir(), trace=(tmp_path / "t").is_dir())
    raise ValueError("stop")

  monkeypatch.setattr("ddvla_jax.evaluation.policies.CheckpointPolicy.__call__", stop)
  rc = gt.main(["--workdir", str(tmp_path), "--out", str(tmp_path / "o"), "--save_trace", str(tmp_path / "t" / "x.npz")])
  assert rc == 2 and made == {"out": True, "trace": True}


def test_turns_up_finds_descent_to_rise_steps_and_their_chunk_phase():
  z = np.full(40, -0.5)
  z[8:12] = 1.0          # turns up at 8 (a new chunk of 8) ...
  z[21:24] = 0.5         # ... and at 21 (inside a chunk)
  z[30:33] = 0.2         # a slow rise under TURN_UP is no turn
  z[35] = 0.0; z[36] = 1.0   # a pause first: from 0.0, not descending, no turn
  assert gt.turns_up(z).tolist() == [8, 21]
  assert gt.turns_up(z, start=8).tolist() == [21]       # only after the start step
  assert gt.turns_up(z, stop=21).tolist() == [8]
  assert (gt.turns_up(z) % 8).tolist() == [0, 5]


def test_grasp_offsets_split_where_the_gripper_closed_by_outcome():
  """Two episodes close on the knob's centre and succeed, two close 1 cm short along -x and fail, one never
  closes: the quartiles of grip - body at the first close tell them apart."""
  S, B, nbody, knob = 6, 5, 3, 1
  proprio, action, xpos = np.zeros((S, B, 8)), -np.ones((S, B, 7)), np.zeros((S, B, nbody, 3))
  xpos[:, :, knob] = [0.5, 0.1, 0.2]
  proprio[:, :, :3] = [0.5, 0.1, 0.2]
  proprio[:, 2:4, 0] -= 0.01                                    # the failures' grip: 1 cm short along x
  proprio[:3, :, 0] += 0.3                                      # before the close: far away (not measured)
  action[3:, :4, 6] = 1.0                                       # closed from step 3 on; episode 4 never
  g = gt.grasp_offsets([True, True, False, False, False], proprio, action, xpos, knob)
  assert g["never_closed"] == 1
  assert g["succeeded"]["episodes"] == 2 and g["succeeded"]["x_cm"] == [0.0, 0.0, 0.0]
  assert g["failed"]["episodes"] == 2 and g["failed"]["x_cm"] == [-1.0, -1.0, -1.0]
  assert g["failed"]["y_cm"] == [0.0, 0.0, 0.0]
