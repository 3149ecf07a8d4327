"""Scripted experts: per-task waypoint state machines on privileged object poses.

Each task's plan (tasks.py skills) is compiled into padded arrays [T, K, ...];
the expert state is (phase, steps in phase) per env, so `act` is a pure,
jit/vmap-able function producing LIBERO-style 7-D actions.
"""
from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax.envs import robot

ROT_TOL = 0.08  # rad
MAX_WAYPOINTS = 40  # plans are padded to this, so editing a plan never changes shapes


@flax.struct.dataclass
class ExpertState:
  phase: jax.Array   # [B] int32 current waypoint
  t_in: jax.Array    # [B] int32 control steps spent in it


class Expert:
  """Scripted expert for all tasks of an env (`env` from suite.make_env)."""

  def __init__(self, env):
    self.env = env
    plans = [t.plan(env.spec) for t in env.spec.tasks]
    K = max(MAX_WAYPOINTS, max(len(p) for p in plans))
    T = len(plans)
    self.num_waypoints = np.array([len(p) for p in plans], np.int32)
    ref = np.full((T, K, 3), -1, np.int32)
    off = np.zeros((T, K, 3), np.float32)
    carry = np.full((T, K), -1, np.int32)
    fl = {k: np.zeros((T, K), np.float32) for k in ("grip", "yaw", "tol", "speed")}
    it = {k: np.zeros((T, K), np.int32) for k in ("min_steps", "max_steps")}
    for t, plan in enumerate(plans):
      for k, w in enumerate(plan):
        ref[t, k] = [-1 if r is None else env.body_id(r) for r in w["ref"]]
        o = np.array(w["off"], np.float32)
        if env.mirror:
          o[1] = -o[1]
        off[t, k] = o
        carry[t, k] = -1 if w["carry"] is None else env.body_id(w["carry"])
        for key in fl:
          fl[key][t, k] = w[key]
        for key in it:
          it[key][t, k] = w[key]
    tab = dict(ref=ref, off=off, carry=carry, nwp=self.num_waypoints, **fl, **it)
    self.tables = {k: jnp.asarray(v) for k, v in tab.items()}
    self._r_home = jnp.asarray(np.diag([1.0, -1.0, -1.0]), jnp.float32)
    self.act = jax.jit(self._act)

  def init(self, state) -> ExpertState:
    B = state.task_ids.shape[0]
    z = jnp.zeros((B,), jnp.int32)
    return ExpertState(phase=z, t_in=z)

  def _act_one(self, tab, d, task, phase, t_in):
    n = tab["nwp"][task]
    k = jnp.minimum(phase, n - 1)
    w = {name: v[task, k] for name, v in tab.items() if name != "nwp"}
    finished = phase >= n
    idx = self.env.ridx
    eef, rot = robot.eef_pose(d, idx)
    base = jnp.where(w["ref"] >= 0, d.xpos[jnp.maximum(w["ref"], 0), jnp.arange(3)], 0.0)
    tgt = base + w["off"]
    carried = jnp.where(w["carry"] >= 0, d.xpos[jnp.maximum(w["carry"], 0)] - eef, 0.0)
    carried = jnp.clip(carried, -0.03, 0.03)  # a slipping object must not drag the target along
    tgt = tgt - carried
    err = tgt - eef
    v = err / robot.POS_SCALE
    vmax = jnp.max(jnp.abs(v))
    v = v * jnp.minimum(1.0, w["speed"] / jnp.maximum(vmax, 1e-6))
    c, s = jnp.cos(w["yaw"]), jnp.sin(w["yaw"])
    rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rerr = robot.mat_to_axis_angle(rz @ self._r_home @ rot.T)
    r = jnp.clip(rerr / robot.ROT_SCALE, -1.0, 1.0)
    grip = w["grip"]
    a = jnp.concatenate([jnp.where(finished, 0.0, v), jnp.where(finished, 0.0, r), grip[None]])
    reached = (jnp.linalg.norm(err) < w["tol"]) & (jnp.linalg.norm(rerr) < ROT_TOL)
    t_in = t_in + 1
    advance = ((reached & (t_in >= w["min_steps"])) | (t_in >= w["max_steps"])) & ~finished
    phase = jnp.where(advance, phase + 1, phase)
    t_in = jnp.where(advance, 0, t_in)
    return a.astype(jnp.float32), phase, t_in

  def _act(self, state, es: ExpertState, tables=None):
    """state: EnvState (batched) -> (actions [B, 7] float32, new ExpertState)."""
    tab = self.tables if tables is None else tables
    a, phase, t_in = jax.vmap(functools.partial(self._act_one, tab))(
        state.data, state.task_ids, es.phase, es.t_in)
    return a, ExpertState(phase=phase, t_in=t_in)


def check_action_noise(value: float, name: str = "action_noise") -> float:
  """`value` as a float, or ValueError naming `name` (a flag or key) when it is not a noise std in [0, 1]."""
  if not 0.0 <= float(value) <= 1.0:
    raise ValueError(f"{name}={value}: must be in [0, 1] (action units)")
  return float(value)


def check_noise_burst(value: int, name: str = "noise_burst") -> int:
  """`value` as an int, or ValueError naming `name` when it is not a burst length in [0, 100] steps."""
  if int(value) != float(value) or not 0 <= int(value) <= 100:
    raise ValueError(f"{name}={value}: must be a whole number of control steps in [0, 100] (0: noise at every step)")
  return int(value)


def run_expert(env, task_ids, init_ids, max_steps=None, record=False, expert=None, progress=None,
               action_noise: float = 0.0, noise_seed: int = 0, noise_burst: int = 0):
  """Runs the expert on a batch.

  action_noise: std of Gaussian noise added to the executed arm action (the 6 position and
  rotation dims, in action units; the gripper is left alone), drawn from `noise_seed`. The
  recorded `actions` stay the expert's clean actions, so demos show it correcting states its own
  plan would never visit (DART, Laskey et al. 2017): a policy that drifts off the expert's path
  has seen the way back. 0 leaves the rollout exactly as before.
  noise_burst: 0 draws fresh noise at every step and env. L > 0 gives pushes instead: a burst
  starts at a clean step with probability 1 / (4 L), holds one noise vector for L steps (a
  drift of L steps, not a jitter that averages out), and is followed by at least one clean step, so about a
  fifth of the steps are noised and the clean stretches between pushes are what a chunk's
  labels can be learned from (`noised` below; the window pipeline masks labels past a push).

  Returns (final EnvState, trajectory dict or None). With record=True the
  trajectory holds numpy arrays (on the host) images [T, B, V, H, W, 3], proprio [T, B, 8] (the obs the
  action was taken from), joint_state [T, B, 7] (arm joints), actions [T, B, 7],
  noised [T, B] bool (the executed action carried injected noise) and done [T, B] (done
  *before* the step, i.e. padding to drop), recorded in
  segments of a few control steps (one compiled `lax.scan` reused), calling
  `progress(steps_done)` once each has run, so that long CPU runs show movement.
  Without record the batch runs in one while loop that stops once all are done.
  """
  expert = expert or Expert(env)
  task_ids = jnp.asarray(task_ids, jnp.int32)
  init_ids = jnp.asarray(init_ids, jnp.int32)
  if max_steps is None:
    max_steps = int(np.max(env.max_steps(np.asarray(task_ids))))
  max_steps = int(max_steps)
  init_fn, seg_fn, run_fn = _rollout_fns(env, expert, max_steps)
  noise = (jnp.float32(check_action_noise(action_noise)), jnp.int32(check_noise_burst(noise_burst)),
           jax.random.PRNGKey(noise_seed))  # traced: any level and burst, one program
  if not record:
    return run_fn(task_ids, init_ids, expert.tables, noise)
  # The largest segment <= 25 steps that divides the limit: every segment is the
  # same compiled scan and the episode ends exactly at max_steps.
  seg = next(d for d in range(min(25, max_steps), 0, -1) if max_steps % d == 0)
  carry = init_fn(task_ids, init_ids, noise)
  parts = []
  for i in range(max_steps // seg):
    carry, out = seg_fn(carry, expert.tables, seg)
    # Each segment's record to the host as it ends: the device holds one segment's frames, not the
    # whole rollout twice over (a concatenation on the device), so a batch of hundreds of envs fits.
    parts.append(jax.device_get(out))
    if progress is not None:
      progress((i + 1) * seg)
  traj = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *parts)
  return carry[0], traj


_FN_CACHE = {}


def _rollout_fns(env, expert, max_steps):
  """(init_fn, seg_fn, run_fn) for one env/expert pair, compiled once each."""
  key = (id(env), id(expert), max_steps)
  if key in _FN_CACHE:
    return _FN_CACHE[key]

  def body(tables, carry, record):
    state, es, (std, burst, key, held, left) = carry
    a, es = expert._act(state, es, tables)
    key, k_draw, k_start = jax.random.split(key, 3)
    fresh = std * jax.random.normal(k_draw, a[:, :6].shape, a.dtype)               # [B, 6]
    # Bursts (burst > 0): a clean env starts one with probability 1 / (4 burst), its draw held;
    # left: noised steps still to come (> 0), 0 clean, -1 the clean step right after a burst.
    start = (left == 0) & (jax.random.uniform(k_start, left.shape) * 4 * burst < 1)
    left = jnp.where(start, burst, left)
    held = jnp.where(start[:, None], fresh, held)
    noised = jnp.where(burst > 0, left > 0, True) & (std > 0)                       # [B]
    arm = jnp.where(noised[:, None], jnp.where(burst > 0, held, fresh), 0.0)        # [B, 6]
    left = jnp.where(left > 1, left - 1, jnp.where(left == 1, -1, 0))  # -1: a burst's next step stays clean
    new = env.step(state, a.at[:, :6].add(arm))  # executed: noisy; recorded below: the clean label
    out = None
    if record:
      out = dict(images=state.obs["images"], proprio=state.obs["proprio"], actions=a, noised=noised,
                 done=state.done, joint_state=state.data.qpos[:, env.ridx.arm_qadr])
    return (new, es, (std, burst, key, held, left)), out

  @jax.jit
  def init_fn(task_ids, init_ids, noise):
    state = env.reset(jax.random.PRNGKey(0), task_ids, init_ids)
    b = task_ids.shape[0]
    std, burst, key = noise
    return state, expert.init(state), (std, burst, key, jnp.zeros((b, 6), jnp.float32), jnp.zeros((b,), jnp.int32))

  @functools.partial(jax.jit, static_argnums=2)
  def seg_fn(carry, tables, n):
    return jax.lax.scan(lambda c, _: body(tables, c, True), carry, None, length=n)

  @jax.jit
  def run_fn(task_ids, init_ids, tables, noise):  # stop as soon as every episode is done
    carry = init_fn(task_ids, init_ids, noise)

    def cond(c):
      return (c[1] < max_steps) & ~jnp.all(c[0][0].done)

    def wbody(c):
      carry, _ = body(tables, c[0], False)
      return carry, c[1] + 1

    (state, _, _), _ = jax.lax.while_loop(cond, wbody, (carry, jnp.int32(0)))
    return state, None

  _FN_CACHE[key] = (init_fn, seg_fn, run_fn)
  return _FN_CACHE[key]
