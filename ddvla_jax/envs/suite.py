"""Vector env over one MJX suite: `make_env`, `Env.reset/step`, `EnvState`, `rollout`.

Everything after construction is functional and jit/vmap-able: `reset` and
`step` map batched arrays to a new `EnvState` (a registered pytree), so a whole
evaluation (policy + physics + rendering) can run inside one `lax.scan`.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from ddvla_jax.envs._mjx import mjx

from ddvla_jax.envs import robot, scene, tasks as tasks_lib

PERTURBATIONS = ("lang", "vision", "layout")  # OOD perturbations (docs/mjx_envs.md); "+"-joinable
ACTION_DIM = 7
# Env.failure_modes: how an episode ended, and the displacement (m) that counts as an object having moved
FAILURE_MODES = ("succeeded", "untouched", "moved_off_target", "joint_short")
MOVED_M = 0.02
PROPRIO_DIM = 8


def box_distance(rel, lo, hi) -> np.ndarray:
  """Distance (m) of offsets rel [..., k] from the box [lo, hi] ([k] each, per axis), 0 inside (host numpy)."""
  rel = np.asarray(rel)
  return np.linalg.norm(np.maximum(np.asarray(lo) - rel, 0.0) + np.maximum(rel - np.asarray(hi), 0.0), axis=-1)


def failure_names(modes, success) -> list:
  """Each episode's outcome by name (the results' `failure_by_init`): "succeeded", else its
  `Env.failure_modes` mode from FAILURE_MODES; modes, success [N]."""
  return ["succeeded" if s else FAILURE_MODES[int(m)] for m, s in zip(modes, success)]


@flax.struct.dataclass
class EnvState:
  """Batched env state. obs: {"images": [B, V, H, W, 3] uint8, "proprio": [B, 8] float32}."""
  data: mjx.Data
  obs: dict
  success: jax.Array      # [B] bool, latched
  done: jax.Array         # [B] bool, latched (success, failure or step limit)
  failed: jax.Array       # [B] bool: a NaN action or non-finite physics ended the episode
  steps: jax.Array        # [B] int32 control steps taken
  task_ids: jax.Array     # [B] int32
  init_ids: jax.Array     # [B] int32
  geom_rgba: jax.Array    # [B, G, 4] float32 per-env colours (task identity, indicators)
  body_pos: jax.Array     # [B, nbody, 3] per-env model.body_pos (landmark layout)
  reward: jax.Array       # [B] float32: 1 on the step the task first succeeds


def parse_perturbation(perturbation: str | None) -> frozenset:
  """'lang+vision' -> {'lang', 'vision'}; None / '' / 'none' -> {} (the base suite)."""
  if perturbation is None or perturbation in ("", "none", "id"):
    return frozenset()
  parts = frozenset(str(perturbation).split("+"))
  bad = sorted(parts - set(PERTURBATIONS))
  if bad:
    raise ValueError(f"unknown perturbation {perturbation!r} (bad part(s) {bad}); expected None or a '+'-join "
                     f"of {PERTURBATIONS}")
  return parts


class Env:
  """One suite as a batched MJX environment (build with `make_env`)."""

  def __init__(self, suite: str, perturbation: str | None = None, image_size: int = 128,
               cameras: Sequence[str] = ("agentview", "wrist"), render: bool = True,
               instructions: dict | None = None, lang_index: int = 0, seed: int | Sequence[int] = 0):
    """seed: the init tables' seed (0: the evaluation tables; the demos use 1), or several seeds,
    whose 50-init tables are stacked: init i is init i % 50 of seed[i // 50] (more demos per task
    in one batch, the same init states as one env per seed)."""
    if suite not in tasks_lib.SUITES:
      raise ValueError(f"unknown suite {suite!r}; expected one of {tasks_lib.SUITES}")
    if isinstance(cameras, str):
      cameras = (cameras,)
    cameras = tuple(cameras)
    for c in cameras:
      if c not in ("agentview", "wrist"):
        raise ValueError(f"unknown camera {c!r}; expected 'agentview' and/or 'wrist'")
    if int(image_size) <= 0:
      raise ValueError(f"image_size must be positive, got {image_size}")
    self.suite_name = suite
    self.perturbation = perturbation
    self._perturbation = parse_perturbation(perturbation)
    spec = _suite_spec(suite, self._perturbation)
    self.mirror = "layout" in self._perturbation
    self.spec = spec
    self.image_size = int(image_size)
    self.cameras = cameras
    self.seeds = seeds = _seeds(seed)
    self.seed = seeds[0]
    self.num_tasks = len(spec.tasks)
    self.num_inits = tasks_lib.NUM_INITS * len(seeds)
    self.task_names = [t.name for t in spec.tasks]
    self._instructions = [t.instruction for t in spec.tasks]
    if "lang" in self._perturbation:
      self._instructions = [t.paraphrases[lang_index % len(t.paraphrases)] for t in spec.tasks]
    for k, v in (instructions or {}).items():
      self._instructions[self.task_id(k) if isinstance(k, str) else self._check_tid(k)] = str(v)

    self.xml = scene.build_xml(spec.bodies)
    self.mj_model = scene.compile_model(self.xml)
    self.mjx_model = mjx.put_model(self.mj_model)
    self.ridx = robot.RobotIndex(self.mj_model)
    m = self.mj_model
    self._bid = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i): i for i in range(m.nbody)}
    self._gid = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i): i for i in range(m.ngeom)}
    self._jadr = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i): int(m.jnt_qposadr[i])
                  for i in range(m.njnt)}
    self._build_inits()
    self._build_success()
    self._build_rgba()
    self._max_steps = np.full((self.num_tasks,), spec.max_steps, np.int32)
    self.render_enabled = bool(render)
    self.renderer = None
    if render:
      from ddvla_jax.envs.render import Renderer
      self.renderer = Renderer(m, cameras, self.image_size, self.image_size, **self._appearance())
    self._cam_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cameras])
    self._reset_jit = jax.jit(self._reset)
    self._step_jit = jax.jit(self._step)

  def reset(self, rng, task_ids, init_ids) -> EnvState:
    """rng: PRNG key (unused: init states are fixed tables). task_ids, init_ids: [B] int32."""
    task_ids, init_ids = self._check_ids(task_ids, init_ids)
    return self._reset_jit(rng, task_ids, init_ids)

  def step(self, state: EnvState, actions) -> EnvState:
    """actions: [B, 7] float32. NaN/inf actions end that episode as failed."""
    self._check_actions(state, actions)
    return self._step_jit(state, actions)

  # --- static tables -----------------------------------------------------------

  def _check_tid(self, t):
    t = int(t)
    if not 0 <= t < self.num_tasks:
      raise ValueError(f"task id {t} out of range [0, {self.num_tasks}) for suite {self.suite_name!r}")
    return t

  def task_id(self, name: str) -> int:
    if name not in self.task_names:
      raise ValueError(f"unknown task {name!r} in suite {self.suite_name!r}; tasks: {self.task_names}")
    return self.task_names.index(name)

  def instructions(self, task_ids) -> list:
    return [self._instructions[self._check_tid(t)] for t in np.asarray(task_ids).reshape(-1)]

  def max_steps(self, task_ids) -> np.ndarray:
    return self._max_steps[np.asarray(task_ids)]

  def body_id(self, name):
    return self._bid[name]

  def failure_modes(self, task_ids, init_xpos, xpos, qpos):
    """How each episode ended, from its first and last states (host numpy): task_ids [B], init_xpos /
    xpos [B, nbody, 3] world body positions, qpos [B, nq] -> (mode [B] int indices into FAILURE_MODES,
    miss [B] float m: how far the deciding position clause's object is from its target box, NaN where
    no position clause decides).

    The first success clause (in the task's order) that does not hold at the end decides: a
    relative-position clause whose object never left its place (< MOVED_M in x, y and z) is
    "untouched" (never grasped, or put back where it was), one whose object moved is
    "moved_off_target" (grasped or pushed but not placed in the target box), a joint clause is
    "joint_short" (drawer or knob not far enough). All clauses met: "succeeded"."""
    kind, a, b, lo, hi = (np.asarray(x) for x in self._succ)
    t = np.asarray(task_ids, np.int64).reshape(-1)
    x0, x1, q = (np.asarray(v, np.float64) for v in (init_xpos, xpos, qpos))
    n = np.arange(t.shape[0])
    untouched, moved_off, joint_short = (FAILURE_MODES.index(m) for m in ("untouched", "moved_off_target",
                                                                          "joint_short"))
    mode = np.full(t.shape, FAILURE_MODES.index("succeeded"), np.int32)
    miss = np.full(t.shape, np.nan)
    decided = np.zeros(t.shape, bool)
    for c in range(kind.shape[1]):
      k = kind[t, c]
      ia, ib = np.where(k == 0, a[t, c], 0), np.where(k == 0, b[t, c], 0)    # body ids (rel clauses)
      ja = np.where(k == 1, a[t, c], 0)                                      # qpos address (joint clauses)
      rel = x1[n, ia] - x1[n, ib]
      met_rel = np.all((rel >= lo[t, c]) & (rel <= hi[t, c]), -1)
      met = np.where(k == 0, met_rel, np.where(k == 1, q[n, ja] > lo[t, c, 0], True))
      moved = np.any(np.abs(x1[n, ia] - x0[n, ia]) >= MOVED_M, -1)
      this = np.where(k == 0, np.where(moved, moved_off, untouched), joint_short)
      new = ~decided & ~met
      mode = np.where(new, this, mode)
      miss = np.where(new & (k == 0), box_distance(rel, lo[t, c], hi[t, c]), miss)
      decided |= new
    return mode, miss

  def joint_fraction(self, task_ids, qpos) -> np.ndarray:
    """How far the deciding joint clause got (host numpy): task_ids [B], qpos [B, nq] -> [B] float, the
    joint's final value over its success threshold for the first joint clause (in the task's order) that
    does not hold, else the task's first joint clause; NaN for tasks without one. Below 1 is "joint_short":
    0.9 is a knob turned to 90% of its threshold (a near miss), ~0 one never turned."""
    kind, a, _, lo, _ = (np.asarray(x) for x in self._succ)
    t = np.asarray(task_ids, np.int64).reshape(-1)
    q = np.asarray(qpos, np.float64)
    n = np.arange(t.shape[0])
    frac = np.full(t.shape, np.nan)
    first = np.full(t.shape, np.nan)
    for c in range(kind.shape[1]):
      joint = kind[t, c] == 1
      ja = np.where(joint, a[t, c], 0)
      thr = lo[t, c, 0]
      f = np.where(joint, q[n, ja] / np.where(thr != 0, thr, 1.0), np.nan)
      first = np.where(np.isnan(first) & joint, f, first)
      frac = np.where(np.isnan(frac) & joint & (q[n, ja] <= thr), f, frac)
    return np.where(np.isnan(frac), first, frac)

  def others_moved(self, task_ids, init_xpos, xpos) -> np.ndarray:
    """Whether a free object that the task's success clauses do not name moved (>= MOVED_M in x, y or
    z) between the first and last states (host numpy): task_ids [B], init_xpos / xpos [B, nbody, 3] ->
    [B] bool. On a failed episode it tells a wrong pick (the other black bowl carried, the target
    left "untouched") from a policy that never grasped anything."""
    t = np.asarray(task_ids, np.int64).reshape(-1)
    x0, x1 = np.asarray(init_xpos, np.float64), np.asarray(xpos, np.float64)
    moved = np.any(np.abs(x1 - x0) >= MOVED_M, -1)                                    # [B, nbody]
    return np.any(moved & self._unnamed_free[t], -1)

  def position_clause(self, task_id: int, xpos=None):
    """(object body, reference body, lo [3], hi [3]) of the task's first relative-position success
    clause unmet in the body positions xpos [nbody, 3] (the clause `failure_modes` names a
    moved-off-target or untouched episode by, when the joint clauses before it hold); xpos None: the
    first position clause. None where there is none (a joint-only task, or all met)."""
    kind, a, b, lo, hi = (np.asarray(x)[task_id] for x in self._succ)
    for c in range(kind.shape[0]):
      if kind[c] != 0:
        continue
      rel = None if xpos is None else np.asarray(xpos[a[c]]) - np.asarray(xpos[b[c]])
      if rel is None or not np.all((rel >= lo[c]) & (rel <= hi[c])):
        return int(a[c]), int(b[c]), lo[c], hi[c]
    return None

  def _build_inits(self):
    m = self.mj_model
    s = self.spec
    q0 = scene.home_qpos(m)
    free = [b.name for b in s.bodies if b.kind == "free"]
    fixed = [b.name for b in s.bodies if b.kind == "fixed"]
    self._free_qadr = {n: int(m.jnt_qposadr[m.body_jntadr[self._bid[n]]]) for n in free}
    T, N = self.num_tasks, self.num_inits
    qpos = np.zeros((T, N, m.nq), np.float32)
    bpos = np.repeat(np.repeat(np.asarray(m.body_pos, np.float32)[None, None], T, 0), N, 1)
    suite_idx = tasks_lib.SUITES.index(self.suite_name)
    for t, task in enumerate(s.tasks):
      for i in range(N):
        seed, j = self.seeds[i // tasks_lib.NUM_INITS], i % tasks_lib.NUM_INITS
        pos = layout_positions(s, task, _init_rng(seed, suite_idx, t, j), j, self.mirror)
        _check_overlaps(s, pos, f"{self.suite_name}/{task.name}/init{i}")
        q = q0.copy()
        for k, n in enumerate(free):
          p = pos.get(n, np.array([0.3 + 0.15 * k, scene.PARK_Y, s.body(n).half_height]))
          q[self._free_qadr[n]:self._free_qadr[n] + 7] = [*p, 1, 0, 0, 0]
        qpos[t, i] = q
        for k, n in enumerate(fixed):
          p = pos.get(n, np.array([0.3 + 0.3 * k, -scene.PARK_Y, s.body(n).half_height]))
          bpos[t, i, self._bid[n]] = p
    self._init_qpos = jnp.asarray(qpos)
    self._init_body_pos = jnp.asarray(bpos)

  def _build_success(self):
    cl = [t.success for t in self.spec.tasks]
    C = max(len(c) for c in cl)
    T = self.num_tasks
    kind = np.full((T, C), 2, np.int32)
    a = np.zeros((T, C), np.int32)
    b = np.zeros((T, C), np.int32)
    lo = np.zeros((T, C, 3), np.float32)
    hi = np.zeros((T, C, 3), np.float32)
    for t, clauses in enumerate(cl):
      for c, clause in enumerate(clauses):
        if clause[0] == "rel":
          _, obj, ref, l, h = clause
          kind[t, c], a[t, c], b[t, c] = 0, self._bid[obj], self._bid[ref]
          lo[t, c], hi[t, c] = l, h
          if self.mirror:  # mirrored layouts mirror the y tolerance band too
            lo[t, c, 1], hi[t, c, 1] = -h[1], -l[1]
        elif clause[0] == "joint_gt":
          kind[t, c], a[t, c] = 1, self._jadr[clause[1]]
          lo[t, c, 0] = clause[2]
        else:
          raise ValueError(f"unknown clause {clause}")
    self._succ = tuple(jnp.asarray(x) for x in (kind, a, b, lo, hi))
    # others_moved: per task, the free bodies its relative-position clauses name neither as object nor
    # as reference ([T, nbody] bool; parked bodies of other tasks included: they stand still)
    unnamed = np.zeros((T, self.mj_model.nbody), bool)
    unnamed[:, [self._bid[b.name] for b in self.spec.bodies if b.kind == "free"]] = True
    for t, clauses in enumerate(cl):
      for clause in clauses:
        if clause[0] == "rel":
          unnamed[t, [self._bid[clause[1]], self._bid[clause[2]]]] = False
    self._unnamed_free = unnamed

  def _appearance(self):
    """Renderer material overrides of the vision perturbation: per-geom specular / checker size."""
    if "vision" not in self._perturbation:
      return {}
    G = self.mj_model.ngeom
    spec, chk = np.zeros((G,), np.float32), np.zeros((G,), np.float32)
    for g, v in self.spec.vision.items():
      spec[self._gid[g]] = v.get("specular", 0.0)
      chk[self._gid[g]] = v.get("checker", 0.0)
    return {"specular": spec, "checker": chk}

  def _build_rgba(self):
    m = self.mj_model
    base = np.array(m.geom_rgba, np.float32)
    tab = np.repeat(base[None], self.num_tasks, 0)
    for t, task in enumerate(self.spec.tasks):
      for g, c in task.rgba.items():
        tab[t, self._gid[g]] = c
    self._rgba = jnp.asarray(tab)
    self._indicators = [(self._gid[g], self._jadr[j], float(th), jnp.asarray(c, jnp.float32))
                        for g, j, th, c in self.spec.indicators]

  # --- per-env functions --------------------------------------------------------

  def _success_one(self, d, task_id):
    kind, a, b, lo, hi = (x[task_id] for x in self._succ)
    rel = d.xpos[a] - d.xpos[b]
    ok_rel = jnp.all((rel >= lo) & (rel <= hi), -1)
    ok_j = d.qpos[a] > lo[:, 0]
    ok = jnp.where(kind == 0, ok_rel, jnp.where(kind == 1, ok_j, True))
    return jnp.all(ok)

  def _rgba_one(self, d, task_id):
    rgba = self._rgba[task_id]
    for g, j, th, c in self._indicators:
      rgba = rgba.at[g].set(jnp.where(d.qpos[j] > th, c, rgba[g]))
    return rgba

  def _model(self, body_pos):
    return self.mjx_model.replace(body_pos=body_pos.astype(self.mjx_model.body_pos.dtype))

  def _ctrl_step_one(self, d, action, body_pos):
    m, idx = self._model(body_pos), self.ridx
    goal_pos, goal_rot, finger = robot.action_goal(d, idx, action)

    def sub(d, _):
      q = robot.ik_targets(m, d, idx, goal_pos, goal_rot)
      ctrl = d.ctrl.at[idx.arm_act].set(q).at[idx.finger_act].set(finger)
      return mjx.step(m, d.replace(ctrl=ctrl)), None

    d, _ = jax.lax.scan(sub, d, None, length=scene.N_SUBSTEPS)
    return d

  def _reset_one(self, task_id, init_id):
    m = self._model(self._init_body_pos[task_id, init_id])
    d = mjx.make_data(m)
    ctrl = d.ctrl.at[self.ridx.arm_act].set(jnp.asarray(robot.HOME_QPOS, d.ctrl.dtype))
    ctrl = ctrl.at[self.ridx.finger_act].set(robot.FINGER_OPEN)
    d = d.replace(qpos=self._init_qpos[task_id, init_id].astype(d.qpos.dtype), ctrl=ctrl)
    return mjx.forward(m, d)

  def _obs(self, data, geom_rgba):
    prop = jax.vmap(lambda d: robot.proprio(d, self.ridx))(data)
    B = prop.shape[0]
    V, S = len(self.cameras), self.image_size
    if self.renderer is None:
      images = jnp.zeros((B, V, S, S, 3), jnp.uint8)
    else:
      ci = self._cam_ids
      images = self.renderer.render(data.geom_xpos, data.geom_xmat, data.cam_xpos[:, ci],
                                    data.cam_xmat[:, ci], geom_rgba=geom_rgba)
    return {"images": images, "proprio": prop}

  # --- batched API ----------------------------------------------------------------

  def _check_ids(self, task_ids, init_ids):
    task_ids = jnp.asarray(task_ids, jnp.int32)
    init_ids = jnp.asarray(init_ids, jnp.int32)
    if task_ids.ndim != 1 or init_ids.shape != task_ids.shape:
      raise ValueError(f"task_ids and init_ids must both be [B] int32, got shapes "
                       f"{task_ids.shape} and {init_ids.shape}")
    for name, x, n in (("task_ids", task_ids, self.num_tasks), ("init_ids", init_ids, self.num_inits)):
      if not isinstance(x, jax.core.Tracer):
        xn = np.asarray(x)
        if xn.size and (xn.min() < 0 or xn.max() >= n):
          raise ValueError(f"{name} must lie in [0, {n}), got values {xn.min()}..{xn.max()}")
    return task_ids, init_ids

  def _check_actions(self, state, actions):
    B = state.task_ids.shape[0]
    shape = tuple(getattr(actions, "shape", np.shape(actions)))
    if shape != (B, ACTION_DIM):
      raise ValueError(f"actions must have shape [B, {ACTION_DIM}] = ({B}, {ACTION_DIM}), got {shape}")

  def _reset(self, rng, task_ids, init_ids) -> EnvState:
    del rng
    data = jax.vmap(self._reset_one)(task_ids, init_ids)
    rgba = jax.vmap(self._rgba_one)(data, task_ids)
    B = task_ids.shape[0]
    zeros = jnp.zeros((B,), bool)
    succ = jax.vmap(self._success_one)(data, task_ids)
    return EnvState(data=data, obs=self._obs(data, rgba), success=succ, done=succ, failed=zeros,
                    steps=jnp.zeros((B,), jnp.int32), task_ids=task_ids, init_ids=init_ids,
                    geom_rgba=rgba, body_pos=self._init_body_pos[task_ids, init_ids],
                    reward=jnp.zeros((B,), jnp.float32))

  def _step(self, state: EnvState, actions) -> EnvState:
    """actions: [B, 7] float32 (LIBERO delta-EEF + gripper). Finished envs stay frozen."""
    B = state.task_ids.shape[0]
    self._check_actions(state, actions)
    actions = jnp.asarray(actions).astype(jnp.float32)
    bad = ~jnp.all(jnp.isfinite(actions), -1)
    actions = jnp.where(bad[:, None], 0.0, actions)
    data = jax.vmap(self._ctrl_step_one)(state.data, actions, state.body_pos)
    sim_bad = ~(jnp.all(jnp.isfinite(data.qpos), -1) & jnp.all(jnp.isfinite(data.qvel), -1))
    failed = state.failed | ((bad | sim_bad) & ~state.done)
    keep = state.done | bad | sim_bad  # frozen / invalid envs keep their previous data

    def sel(new, old):
      k = keep.reshape((B,) + (1,) * (new.ndim - 1))
      return jnp.where(k, old, new)

    data = jax.tree.map(sel, data, state.data)
    steps = state.steps + (~state.done).astype(jnp.int32)
    succ_now = jax.vmap(self._success_one)(data, state.task_ids) & ~failed
    success = state.success | succ_now
    limit = jnp.asarray(self._max_steps)[state.task_ids]
    done = state.done | success | failed | (steps >= limit)
    rgba = jax.vmap(self._rgba_one)(data, state.task_ids)
    reward = (success & ~state.success).astype(jnp.float32)
    return state.replace(data=data, obs=self._obs(data, rgba), success=success, done=done,
                         failed=failed, steps=steps, geom_rgba=rgba, reward=reward)


def _suite_spec(suite: str, perturbations: frozenset):
  """The suite's task spec under parsed perturbations (`vision` rescales and recolours bodies)."""
  spec = tasks_lib.get_suite(suite)
  return tasks_lib.apply_vision(spec) if "vision" in perturbations else spec


def _seeds(seed) -> tuple:
  """An init-table seed or a sequence of them -> a non-empty tuple of ints (Env's tables, the env cache's key)."""
  seeds = (int(seed),) if np.ndim(seed) == 0 else tuple(int(x) for x in seed)
  if not seeds:
    raise ValueError("seed: give one init-table seed or a non-empty sequence of them")
  return seeds


def _init_rng(seed: int, suite_idx: int, task_id: int, init_id: int) -> np.random.Generator:
  """The generator of one init state: the same tables whichever tasks or inits a caller builds."""
  return np.random.default_rng([int(seed), int(suite_idx), int(task_id), int(init_id)])


def layout_positions(spec, task, rng, init_id: int, mirror: bool = False) -> dict:
  """Body name -> world position [3] of its origin for one init state of `task` (a `tasks.Task` of
  `spec`): the task's layout (after its `init_fn`), each placed body moved by uniform noise within
  +-task.noise, bodies `("on", support, dx, dy)` following their support; `mirror` flips y."""
  lay = dict(task.layout)
  if task.init_fn is not None:
    lay = task.init_fn(rng, init_id, lay)
  pos, noise = {}, {}
  for name, v in lay.items():
    if v[0] == "on":
      continue
    x, y = v
    n = rng.uniform(-task.noise, task.noise, 2)
    noise[name] = n
    pos[name] = np.array([x + n[0], y + n[1], spec.body(name).half_height])
  for name, v in lay.items():
    if v[0] != "on":
      continue
    _, sup, dx, dy = v
    n = noise[sup] + rng.uniform(-0.004, 0.004, 2)
    bx, by = lay[sup]
    pos[name] = np.array([bx + dx + n[0], by + dy + n[1], pos[sup][2] + spec.top(sup) + spec.body(name).half_height])
  if mirror:
    for p in pos.values():
      p[1] = -p[1]
  return pos


def init_layout(suite: str, task_id: int, init_id: int, seed: int = 0, perturbation: str | None = None) -> dict:
  """Body name -> world position [3] in init state `init_id` of task `task_id`, exactly as
  `Env(suite, perturbation, seed=seed)` places it (seed 0: the evaluation tables; the demos use
  seed 1), without building the MuJoCo model: for relating success to where the objects were."""
  if suite not in tasks_lib.SUITES:
    raise ValueError(f"unknown suite {suite!r}; expected one of {tasks_lib.SUITES}")
  perturbations = parse_perturbation(perturbation)
  spec = _suite_spec(suite, perturbations)
  if not 0 <= int(task_id) < len(spec.tasks):
    raise ValueError(f"task_id {task_id} out of range for suite {suite!r} ({len(spec.tasks)} tasks)")
  if not 0 <= int(init_id) < tasks_lib.NUM_INITS:
    raise ValueError(f"init_id {init_id} out of range: {tasks_lib.NUM_INITS} init states per task")
  rng = _init_rng(seed, tasks_lib.SUITES.index(suite), task_id, init_id)
  return layout_positions(spec, spec.tasks[int(task_id)], rng, int(init_id), "layout" in perturbations)


def _check_overlaps(s, pos, where):
  """Raises if two table-resting bodies' footprints overlap (layout authoring errors)."""
  boxes = []
  for name, p in pos.items():
    b = s.body(name)
    g = b.geoms[0]
    if abs(p[2] - b.half_height) > 1e-6:  # stacked on a support
      continue
    boxes.append((name, p[0] - g.size[0], p[0] + g.size[0], p[1] - g.size[1], p[1] + g.size[1]))
  for i in range(len(boxes)):
    for j in range(i + 1, len(boxes)):
      a, c = boxes[i], boxes[j]
      if a[1] < c[2] - 0.005 and c[1] < a[2] - 0.005 and a[3] < c[4] - 0.005 and c[3] < a[4] - 0.005:
        raise ValueError(f"layout overlap in {where}: {a[0]} and {c[0]}")


@functools.lru_cache(maxsize=16)
def _cached_env(suite, perturbation, image_size, cameras, render, seed):
  return Env(suite, perturbation, image_size, cameras, render=render, seed=seed)


def make_env(suite: str, perturbation: str | None = None, image_size: int = 128,
             cameras: Sequence[str] = ("agentview", "wrist"), render: bool = True,
             instructions: dict | None = None, seed: int | Sequence[int] = 0) -> Env:
  """Builds (or returns the cached) env for a suite and OOD perturbation.

  seed: the init tables' seed, or a sequence of seeds whose tables are stacked (`Env`).

  perturbation: None | 'lang' | 'vision' | 'layout' | '+'-joins (e.g. 'lang+vision').
  instructions: optional {task id or name: string} overriding instructions.
  """
  cams = (cameras,) if isinstance(cameras, str) else tuple(cameras)
  if instructions:
    return Env(suite, perturbation, image_size, cams, render=render, instructions=instructions, seed=seed)
  return _cached_env(suite, perturbation, int(image_size), cams, bool(render), _seeds(seed))


def rollout(env: Env, policy_fn: Callable, rng, task_ids, init_ids, chunk: int = 8,
            replan: int | None = None, max_steps: int | None = None, return_frames: bool = False,
            progress: Callable | None = None, film: Sequence[int] | None = None, trace: bool = False):
  """Runs policy + env for max_steps control steps inside one lax.scan.

  policy_fn(obs, keys) -> actions [B, chunk, 7], or (actions, decoded [B] bool)
  (obs: the env's, plus "prev_action" [B, 7], the last executed action, zeros at the start)
  for a policy whose output can fail to decode (the FAST head); it is called
  every `replan` steps (default: chunk) and its chunk executed open loop.
  `keys` is a PRNG key array [B], one per episode: fold_in(rng, task, init, control
  step). An episode's rollout therefore depends on (rng, task, init) only, not on
  which other episodes share the batch (a subset of tasks, a filmed or sharded
  batch gives each episode the same noise), provided the policy decodes each row
  with its own key (`Policy.policy_fn` does).
  Finished episodes freeze (env.step keeps done envs unchanged). Returns a dict
  with success [B], done [B], steps [B], decode_failures [B] int32 (chunks
  planned for a running episode that did not decode; 0 for a plain policy),
  state, init_xpos [B, nbody, 3] (the reset state's body positions, for `Env.failure_modes`; absent for
  an env whose state has no MJX data), and frames [T, B, V, H, W, 3] if asked; `film` (batch indices, static) returns
  frames [T, len(film), V, H, W, 3] of those episodes only, so the filmed episodes are the
  scored ones and not a second rollout. `progress(step, done, success)` (host function,
  optional) is called at every policy query with the control step and which episodes have finished
  and succeeded so far, done [B] and success [B] bool (`jax.debug.callback`: a long batched eval
  shows it is moving, and a cut one keeps what it had).
  `trace` (off by default: the program and its outputs are then unchanged) adds `trace`, per-step
  arrays stacked over the scan: action [T, B, 7] (the action executed at step t; [..., 6] > 0
  commands the gripper closed) and, where the env has them, proprio [T, B, 8] (after the step: grip
  site, axis-angle, the two finger joints) and xpos [T, B, nbody, 3] (every body after the step);
  a finished episode's rows after `steps` repeat its frozen state (evaluation/grasp_trace.py reads it).
  """
  replan = chunk if replan is None else int(replan)
  if not 1 <= replan <= chunk:
    raise ValueError(f"replan must be in [1, chunk={chunk}], got {replan}")
  if max_steps is None:
    # Under jit the ids are traced: take the longest limit of the suite's tasks.
    ids = np.arange(env.num_tasks) if isinstance(task_ids, jax.core.Tracer) else np.asarray(task_ids)
    max_steps = int(np.max(env.max_steps(ids)))
  state = env.reset(rng, task_ids, init_ids)
  B = state.task_ids.shape[0]
  if not jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
    rng = jax.random.wrap_key_data(rng)  # a raw uint32 key (jax.random.PRNGKey)
  episode_keys = jax.vmap(lambda t, i: jax.random.fold_in(jax.random.fold_in(rng, t), i))(
      jnp.asarray(task_ids, jnp.int32), jnp.asarray(init_ids, jnp.int32))        # [B]
  # The batch rows whose frames the scan returns: all, the filmed ones, or none.
  rows = slice(None) if return_frames else (None if film is None else np.asarray(film, np.int32))
  if isinstance(rows, np.ndarray) and (rows.ndim != 1 or not np.all((0 <= rows) & (rows < B))):
    raise ValueError(f"film must be batch indices in [0, {B}); got {np.asarray(film).tolist()}")

  def body(carry, t):
    state, buf, failures = carry

    def plan(_):
      # obs["prev_action"]: the last executed action (data/source.previous_actions). A plan at step t
      # follows the old chunk's entry replan - 1, and the buffer starts as zeros, so that entry is
      # also the "nothing executed yet" of step 0. A policy that does not read it ignores it.
      obs = dict(state.obs, prev_action=buf[:, replan - 1])
      out = policy_fn(obs, jax.vmap(jax.random.fold_in, (0, None))(episode_keys, t))
      a, decoded = out if isinstance(out, tuple) else (out, jnp.ones((B,), bool))
      if a.shape != (B, chunk, ACTION_DIM):
        raise ValueError(f"policy_fn must return [B, chunk, 7] = ({B}, {chunk}, 7), got {a.shape}")
      return a.astype(jnp.float32), failures + (~decoded & ~state.done).astype(jnp.int32)

    buf, failures = jax.lax.cond(t % replan == 0, plan, lambda _: (buf, failures), None)
    if progress is not None:
      # Per-episode flags, not counts: a cut eval writes what each task had finished (evaluation/mjx.py).
      jax.lax.cond(t % replan == 0, lambda: jax.debug.callback(progress, t, state.done, state.success),
                   lambda: None)
    action = buf[:, t % replan]
    new = env.step(state, action)
    frames = None if rows is None else new.obs["images"][rows]
    step_trace = None
    if trace:
      step_trace = dict(action=action)
      if "proprio" in new.obs:
        step_trace["proprio"] = new.obs["proprio"]
      if getattr(new, "data", None) is not None:
        step_trace["xpos"] = new.data.xpos
    return (new, buf, failures), (frames, step_trace)

  carry0 = (state, jnp.zeros((B, chunk, ACTION_DIM), jnp.float32), jnp.zeros((B,), jnp.int32))
  # The reset body positions, for Env.failure_modes (env-like test doubles without MJX data have none).
  init_xpos = getattr(getattr(state, "data", None), "xpos", None)
  (state, _, failures), (frames, step_trace) = jax.lax.scan(body, carry0, jnp.arange(max_steps))
  out = dict(success=state.success, done=state.done, steps=state.steps, decode_failures=failures, state=state)
  if init_xpos is not None:
    out["init_xpos"] = init_xpos
  if rows is not None:
    out["frames"] = frames
  if trace:
    out["trace"] = step_trace
  return out
