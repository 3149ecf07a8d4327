"""How many pixels does an init state's noise move the object a policy must grasp?

    python -m ddvla_jax.evaluation.visibility --suite=spatial --body=bowl_a --sizes=64,128 --out=DIR

The by-position diagnosis (`evaluation/layout.py`) found that success follows the target's
displacement within its +-noise: the policy's grasp lands where the mean layout puts the object.
Whether a policy *could* localize it depends on how far that displacement moves the object in
the images it sees. This module answers that geometrically, with no model: for every (task,
init) it places the cameras as MuJoCo does (at the init state, and at the step where the
scripted expert first closes the gripper, when the wrist camera is closest), projects the
object's centre and the centre moved by `--shift` metres along world x and y through each
pinhole camera (`cam_fovy`, square images), and reports the image motion in pixels per image
size, beside the object's apparent width.

It also measures what not localizing costs (`blind_replay`): the expert is run on the layout's
mean (every placed body without its init noise) and its actions are replayed open loop on each
real init state. The arm moves exactly as in the mean layout, so the replay succeeds only where
the displacements happen to be within the task's tolerance: the success of a policy that has
learned the mean trajectory and sees nothing. Per task beside a policy's success, it tells how
much of that success a blind policy would have had.

Writes DIR/visibility.json and DIR/visibility.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import textwrap
from typing import Dict, Sequence

import numpy as np

PHASES = ("init", "grasp")


def _focal(fovy_deg: float, size: int) -> float:
  """Pixels per unit of x / depth in a square `size` image of vertical field of view `fovy_deg`."""
  return (size / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)


def _grid(num_tasks: int, inits: int):
  """[T * inits] task ids and init ids, task-major: every (task, init) of the suite once."""
  return (np.repeat(np.arange(num_tasks), inits).astype(np.int32),
          np.tile(np.arange(inits), num_tasks).astype(np.int32))


@functools.lru_cache(maxsize=4)
def _expert_record(suite: str, inits: int, seed: int, mean_layout: bool):
  """The scripted expert's recorded run over every (task, init), on the real tables or on the
  layout's mean (every placed body without its init noise; stacked bodies keep their +-4 mm on
  their support, `suite.layout_positions`): (env, traj as numpy). Cached: `measure`, `blind_replay`
  and `quantized` share the runs instead of making them again (minutes of physics each on CPU)."""
  import jax
  from ddvla_jax.envs.expert import run_expert
  from ddvla_jax.envs.suite import Env, make_env
  # 1 px images: the recorded (blank) frames stay small.
  if not mean_layout:
    env = make_env(suite, image_size=1, render=False, seed=seed)
  else:
    env = Env(suite, image_size=1, render=False, seed=seed)  # its own instance: the cached env is left as it is
    env.spec = dataclasses.replace(env.spec, tasks=[dataclasses.replace(t, noise=0.0) for t in env.spec.tasks])
    env._build_inits()
  _, traj = run_expert(env, *_grid(env.num_tasks, inits), record=True)
  return env, jax.tree_util.tree_map(np.asarray, traj)


def project(p_world: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float,
            size: int) -> np.ndarray:
  """[..., 3] world points -> [..., 2] pixel coordinates (u right, v down from the image centre)
  in a square `size` image of a MuJoCo camera (looks along -z of its frame, y up; cam_mat [3, 3]
  has the camera axes as columns). Points behind the camera give NaN."""
  rel = (np.asarray(p_world, np.float64) - cam_pos) @ np.asarray(cam_mat, np.float64)  # camera frame
  depth = -rel[..., 2]
  f = _focal(fovy_deg, size)
  with np.errstate(divide="ignore", invalid="ignore"):
    uv = np.stack([f * rel[..., 0] / depth, -f * rel[..., 1] / depth], -1)
  return np.where((depth > 0)[..., None], uv, np.nan)


def shift_pixels(p: np.ndarray, cam_pos, cam_mat, fovy_deg: float, size: int, shift: float) -> Dict[str, float]:
  """Image motion (px) of the point p [3] moved by `shift` m along world x and along y."""
  base = project(p, cam_pos, cam_mat, fovy_deg, size)
  out = {}
  for k, ax in enumerate("xy"):
    d = np.zeros(3)
    d[k] = shift
    out[ax] = float(np.linalg.norm(project(p + d, cam_pos, cam_mat, fovy_deg, size) - base))
  return out


def _grasp_steps(actions: np.ndarray, done: np.ndarray) -> np.ndarray:
  """actions [T, B, 7], done [T, B] -> [B] the first step whose gripper command differs from the
  episode's first (the expert starts open and closes once to grasp); -1 if it never does."""
  g = np.sign(actions[..., 6])
  changed = (g != g[:1]) & ~done
  return np.where(changed.any(0), changed.argmax(0), -1)


def measure(suite: str, body: str, sizes: Sequence[int], shift: float = 0.01,
            inits: int = 50, seed: int = 0) -> Dict:
  """Per camera, phase and image size: mean / min / max pixels moved by `shift` m along x and y,
  and the object's apparent width in px (its geom's bounding radius), over every (task, init)
  whose plan grasps `body`."""
  import mujoco
  env, traj = _expert_record(suite, inits, seed, False)
  m = env.mj_model
  bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
  if bid < 0:
    raise ValueError(f"body {body!r} not in the {suite} scene")
  gids = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == bid]
  radius = float(max(m.geom_rbound[g] for g in gids)) if gids else 0.0
  T = env.num_tasks
  task_ids, init_ids = _grid(T, inits)
  joints = traj["joint_state"]
  steps = _grasp_steps(traj["actions"], traj["done"])
  if (steps < 0).any():
    raise RuntimeError(f"the expert never closed the gripper in {int((steps < 0).sum())} episodes")
  qpos0 = np.asarray(env._init_qpos)
  bpos = np.asarray(env._init_body_pos)
  cams = {c: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in env.cameras}
  d = mujoco.MjData(m)
  rows = {}  # (camera, phase, size) -> list of (x px, y px, width px)
  for b, (t, i) in enumerate(zip(task_ids, init_ids)):
    m.body_pos[:] = bpos[t, i]
    for phase in PHASES:
      d.qpos[:] = qpos0[t, i]
      if phase == "grasp":
        d.qpos[env.ridx.arm_qadr] = joints[steps[b], b]
      mujoco.mj_forward(m, d)
      p = d.xpos[bid].copy()
      for c, cid in cams.items():
        cp, cm = d.cam_xpos[cid].copy(), d.cam_xmat[cid].reshape(3, 3).copy()
        depth = float(-((p - cp) @ cm)[2])
        for s in sizes:
          px = shift_pixels(p, cp, cm, float(m.cam_fovy[cid]), int(s), shift)
          f = _focal(float(m.cam_fovy[cid]), int(s))
          rows.setdefault((c, phase, int(s)), []).append((px["x"], px["y"], 2 * radius * f / depth, depth))
  out = {"suite": suite, "body": body, "shift_m": shift, "inits_per_task": inits, "seed": seed,
         "tasks": T, "episodes": int(len(task_ids)), "grasp_step_mean": float(steps.mean()), "rows": []}
  for (c, phase, s), v in sorted(rows.items()):
    a = np.asarray(v)
    out["rows"].append({"camera": c, "phase": phase, "size": s,
                        **{f"px_{ax}_{st}": float(fn(a[:, k])) for k, ax in enumerate("xy")
                           for st, fn in (("mean", np.nanmean), ("min", np.nanmin), ("max", np.nanmax))},
                        "width_px_mean": float(np.nanmean(a[:, 2])), "depth_m_mean": float(np.nanmean(a[:, 3]))})
  return out


def _replay(env, traj, inits: int, transform=None) -> np.ndarray:
  """Replays recorded actions `traj["actions"] [S, B, 7]` (B = tasks x inits, task-major; `traj["done"] [S, B]`
  marks the padding after each episode, where the arm holds still with its last gripper command) open loop
  from init states 0..inits-1 of `env`'s tables, `transform` ([B, 7] -> [B, 7]) applied to each step's
  actions. Returns success [T, inits] bool."""
  import jax.numpy as jnp
  T = env.num_tasks
  task_ids, _ = _grid(T, inits)
  actions = np.array(traj["actions"])                         # a copy: edited below
  done = traj["done"]
  last = np.maximum((~done).sum(0) - 1, 0)                     # [B] the episode's last step
  hold = np.zeros_like(actions[0])
  hold[:, 6] = actions[last, np.arange(len(last)), 6]          # still, the last gripper command kept
  actions = np.where(done[..., None], hold[None], actions)
  state = env.reset(None, *_grid(T, inits))
  for k in range(int(np.max(env.max_steps(task_ids)))):
    a = jnp.asarray(actions[k] if k < len(actions) else hold)
    state = env.step(state, a if transform is None else transform(a))
    if bool(np.all(np.asarray(state.done))):
      break
  return np.asarray(state.success).reshape(T, inits)


def blind_replay(suite: str, inits: int = 50, seed: int = 0, transform=None) -> Dict:
  """Per task: successes of the mean layout's expert actions replayed open loop on init states
  0..inits-1 of the `seed` tables (`transform`: [B, 7] -> [B, 7] applied to each step's actions,
  e.g. the tokenizer's round trip). Returns {"suite", "inits_per_task", "seed", "tasks": [{"task_id",
  "name", "success", "success_by_init" [inits] bool}], "success"}."""
  from ddvla_jax.envs.suite import make_env
  env = make_env(suite, image_size=1, render=False, seed=seed)
  _, traj = _expert_record(suite, inits, seed, True)
  ok = _replay(env, traj, inits, transform)
  return {"suite": suite, "inits_per_task": inits, "seed": seed, "success": float(ok.mean()),
          "tasks": [{"task_id": t, "name": env.task_names[t], "success": float(ok[t].mean()),
                     "success_by_init": ok[t].tolist()} for t in range(env.num_tasks)]}


def quantized(suite: str, inits: int = 50, seed: int = 0, num_bins: int = 256, bounds: str = "quantile") -> Dict:
  """What the action tokens alone cost, with the tokenizer's bins fitted as in training on the expert's own
  actions (`bounds`: data.stats.ACTION_BOUNDS, q01 / q99 or min / max; values outside are clipped):
  - "closed_loop": the scripted expert, closed loop, every action it sends through the tokenizer first
    (it corrects what the bins lose, so it hides a clipped command by sending it for longer);
  - "blind": the blind replay with its actions so quantized;
  - "labels": each episode's own recorded actions replayed open loop on its own init state through the
    tokenizer, i.e. what a policy that reproduced its training labels exactly would win; "labels_raw" the
    same replay unquantized (its ceiling: below 100% where replaying open loop alone diverges).
  Returns those rates, "per_task": [[closed, blind, labels, labels_raw] per task], "num_bins", "bounds_mode",
  "bounds": [low, high]."""
  from ddvla_jax.data.stats import bounds_keys, bounds_of_actions
  from ddvla_jax.envs.expert import Expert
  from ddvla_jax.tokenizer import ActionTokenizer
  bounds_keys(bounds)  # a bad mode fails before the expert's rollout
  env, traj = _expert_record(suite, inits, seed, False)
  T = env.num_tasks
  task_ids, init_ids = _grid(T, inits)
  tok = ActionTokenizer.from_stats(*bounds_of_actions(traj["actions"][~traj["done"]], bounds), num_bins=num_bins)
  roundtrip = lambda a: tok.decode(tok.encode(a))
  expert = Expert(env)
  state = env.reset(None, task_ids, init_ids)
  es = expert.init(state)
  for _ in range(int(np.max(env.max_steps(task_ids)))):
    a, es = expert.act(state, es)
    state = env.step(state, roundtrip(a))
    if bool(np.all(np.asarray(state.done))):
      break
  closed = np.asarray(state.success).reshape(T, inits).mean(1)
  blind = blind_replay(suite, inits, seed, transform=roundtrip)
  labels = _replay(env, traj, inits, roundtrip).mean(1)
  raw = _replay(env, traj, inits).mean(1)
  return {"num_bins": num_bins, "bounds_mode": bounds, "closed_loop": float(closed.mean()), "blind": blind["success"],
          "labels": float(labels.mean()), "labels_raw": float(raw.mean()),
          "per_task": [[float(c), t["success"], float(q), float(r)]
                       for c, t, q, r in zip(closed, blind["tasks"], labels, raw)],
          "bounds": [np.asarray(tok.low).tolist(), np.asarray(tok.high).tolist()]}


def against_blind(blind: Dict, runs: Sequence[Dict]) -> Dict:
  """Policy success (MJX results dicts of one suite, the blind replay's init states) split by whether
  the blind replay succeeded at the same (task, init): {"runs", "cells_blind_ok", "cells_blind_fail",
  "policy", "policy_where_blind_ok", "policy_where_blind_fails"}. A policy that localizes the object
  succeeds where the blind replay fails; one that executes the mean trajectory well succeeds where
  it does not fail."""
  from ddvla_jax.evaluation.flags import EvalError
  from ddvla_jax.evaluation.layout import successes_by_init
  s = successes_by_init(runs)
  n = blind["inits_per_task"]
  if s["suite"] != blind["suite"] or s["perturbation"] or list(s["init_ids"]) != list(range(n)):
    raise EvalError(f"the blind replay is of suite {blind['suite']!r}, inits 0-{n - 1}, no perturbation; the "
                    f"results are of {s['suite']!r}, perturbation {s['perturbation']!r}, {len(s['init_ids'])} inits")
  by_id = {t["task_id"]: t["success_by_init"] for t in blind["tasks"]}
  missing = sorted(set(s["task_ids"]) - set(by_id))
  if missing:
    raise EvalError(f"the blind replay has no task(s) {missing}")
  ok = np.array([by_id[t] for t in s["task_ids"]], bool)
  rate = s["count"] / s["runs"]
  part = lambda m: [float(r[k].mean()) if k.any() else None for r, k in zip(rate, m)]
  return {"runs": s["runs"], "task_ids": list(s["task_ids"]), "per_task": rate.mean(1).tolist(),
          "per_task_where_blind_ok": part(ok), "per_task_where_blind_fails": part(~ok), "cells_blind_ok": int(ok.sum()), "cells_blind_fail": int((~ok).sum()),
          "policy": float(rate.mean()), "policy_where_blind_ok": float(rate[ok].mean()) if ok.any() else None,
          "policy_where_blind_fails": float(rate[~ok].mean()) if (~ok).any() else None}


def markdown(res: Dict) -> str:
  cm = res["shift_m"] * 100
  lines = [f"| camera | phase | image | px per {cm:g} cm along x (mean, min-max) | along y | "
           f"{res['body']} width (px) | depth (m) |", "| --- | --- | --- | --- | --- | --- | --- |"]
  for r in res["rows"]:
    lines.append(f"| {r['camera']} | {r['phase']} | {r['size']} px | {r['px_x_mean']:.2f} ({r['px_x_min']:.2f}-"
                 f"{r['px_x_max']:.2f}) | {r['px_y_mean']:.2f} ({r['px_y_min']:.2f}-{r['px_y_max']:.2f}) | "
                 f"{r['width_px_mean']:.1f} | {r['depth_m_mean']:.2f} |")
  return "\n".join(lines) + "\n"


def figure(res: Dict, path: str, title: str = "") -> str:
  """Per task: the blind replay's success beside the policies' success on the cells the replay wins
  and on those it loses (needs `against_blind`), so the two gaps can be seen at a glance."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from ddvla_jax import figures
  b, c = res["blind"], res["against_blind"]
  tasks = [t for t in b["tasks"] if t["task_id"] in c["task_ids"]]
  ok = {t["task_id"]: v for t, v in zip(tasks, c["per_task_where_blind_ok"])}
  bad = {t["task_id"]: v for t, v in zip(tasks, c["per_task_where_blind_fails"])}
  x = np.arange(len(tasks))
  fig, ax = plt.subplots(figsize=(10, 4.2))
  w = 0.27
  ax.bar(x - w, [t["success"] for t in tasks], w, label="blind replay of the mean trajectory", color="0.65")
  ax.bar(x, [ok[t["task_id"]] for t in tasks], w, label="policies, on the cells the replay wins", color="tab:blue")
  ax.bar(x + w, [bad[t["task_id"]] or 0.0 for t in tasks], w, label="policies, on the cells it loses", color="tab:red")
  for k, t in enumerate(tasks):
    if bad[t["task_id"]] is None:  # the replay wins every init: nothing to lose there
      ax.text(x[k] + w, 0.02, "none", rotation=90, ha="center", va="bottom", fontsize=7)
  ax.set_xticks(x, [f"{t['task_id']} {t['name'][:16]}" for t in tasks], rotation=30, ha="right", fontsize=8)
  ax.set_ylim(0, 1.05)
  ax.set_ylabel("success")
  ax.grid(axis="y", alpha=0.3)
  ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.32), ncol=3)
  ax.set_title("\n".join(textwrap.wrap(title, 120)) if title else (f"MJX {b['suite']}: blind {b['success']:.1%}; policies ({c['runs']} runs) "
                         f"{c['policy_where_blind_ok']:.1%} where it wins, {c['policy_where_blind_fails']:.1%} where it loses"),
               fontsize=9)
  return figures.save(fig, path)


def report(res: Dict) -> str:
  """The markdown of a `main` result: the pixel table, the blind replay per task (beside the
  policies' per-task success when given), the split against it and the tokenizer's cost."""
  table = markdown(res) if res.get("rows") else ""
  b = res["blind"]
  c = res.get("against_blind")
  head = "| task | blind success |" + (f" policies ({c['runs']} runs) |" if c else "")
  table += (f"\nMean-layout expert replayed open loop on the real init states (blind): {b['success']:.1%} over "
            f"{len(b['tasks']) * b['inits_per_task']} episodes\n\n{head}\n| --- | --- |{' --- |' if c else ''}\n")
  per_task = dict(zip(c["task_ids"], c["per_task"])) if c else {}
  for t in b["tasks"]:
    pol = (f" {per_task[t['task_id']]:.1%} |" if t["task_id"] in per_task else " - |") if c else ""
    table += f"| {t['task_id']} {t['name']} | {sum(t['success_by_init'])}/{len(t['success_by_init'])} |{pol}\n"
  if c:
    table += (f"\nPolicies ({c['runs']} results files): {c['policy']:.1%} in all, {c['policy_where_blind_ok']:.1%} on "
              f"the {c['cells_blind_ok']} (task, init) cells the blind replay wins, {c['policy_where_blind_fails']:.1%} "
              f"on the {c['cells_blind_fail']} it loses\n")
  q = res.get("quantized")
  if q:
    from ddvla_jax.data.stats import bounds_keys
    at = " / ".join(bounds_keys(q.get("bounds_mode", "quantile")))
    table += (f"\nThrough the action tokenizer ({q['num_bins']} bins at the expert's {at}): expert closed loop "
              f"{q['closed_loop']:.1%}, blind replay {q['blind']:.1%}")
    if "labels" in q:
      table += (f", each demo's own labels replayed open loop {q['labels']:.1%} (unquantized "
                f"{q['labels_raw']:.1%})")
    table += "\n"
  return table


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--suite", default="spatial")
  ap.add_argument("--body", default="bowl_a", help="the object the tasks grasp")
  ap.add_argument("--sizes", default="64,128", help="image sizes (px), comma-separated")
  ap.add_argument("--shift", type=float, default=0.01, help="displacement (m) to measure")
  ap.add_argument("--inits", type=int, default=50)
  ap.add_argument("--out", required=True)
  ap.add_argument("--results", nargs="*", default=[],
                  help="MJX results.json files of policies (one eval set-up): their success where the blind "
                       "replay succeeds and where it fails")
  ap.add_argument("--measured", default=None,
                  help="a visibility.json written before: reuse its measurements (seconds instead of minutes "
                       "of physics) and only compare the --results against it")
  ap.add_argument("--title", default="", help="the figure's title (name the runs and the card)")
  from ddvla_jax.data.stats import ACTION_BOUNDS
  ap.add_argument("--bounds", default="quantile", choices=tuple(ACTION_BOUNDS),
                  help="the tokenizer bounds of the quantized replays (train's data.action_bounds)")
  a = ap.parse_args(argv)
  try:
    sizes = [int(s) for s in a.sizes.split(",") if s]
  except ValueError:
    sys.exit(f"visibility: --sizes must be comma-separated integers, got {a.sizes!r}")
  if not sizes or min(sizes) <= 0:
    sys.exit(f"visibility: --sizes must be positive, got {a.sizes!r}")
  if not 1 <= a.inits <= 50:
    sys.exit(f"visibility: --inits must be in 1..50, got {a.inits}")
  from ddvla_jax.evaluation import results as results_lib
  from ddvla_jax.evaluation.flags import EvalError
  try:
    runs = [results_lib.read_results(f) for f in a.results]
  except (OSError, EvalError) as e:
    sys.exit(f"visibility: {e}")
  if a.measured:
    try:
      with open(a.measured, encoding="utf-8") as f:
        res = json.load(f)
      res["blind"]["tasks"]
    except (OSError, ValueError, KeyError, TypeError) as e:
      sys.exit(f"visibility: --measured {a.measured} is not a visibility.json with a blind replay ({e!r})")
  else:
    res = measure(a.suite, a.body, sizes, a.shift, a.inits)
    res["blind"] = blind_replay(a.suite, a.inits)
    res["quantized"] = quantized(a.suite, a.inits, bounds=a.bounds)
  res.pop("against_blind", None)
  if runs:
    try:
      res["against_blind"] = against_blind(res["blind"], runs)
    except EvalError as e:
      sys.exit(f"visibility: {e}")
  os.makedirs(a.out, exist_ok=True)
  with open(os.path.join(a.out, "visibility.json"), "w") as f:
    json.dump(res, f, indent=1)
  table = report(res)
  if runs:
    figure(res, os.path.join(a.out, "blind_replay.png"), a.title)
  with open(os.path.join(a.out, "visibility.md"), "w") as f:
    f.write(table)
  print(table, end="")
  return 0


if __name__ == "__main__":
  sys.exit(main())
