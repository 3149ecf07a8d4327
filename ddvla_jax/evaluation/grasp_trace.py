"""How a policy loses an object between the grasp and the target: a per-step trace of its episodes.

    python -m ddvla_jax.evaluation.grasp_trace --workdir=DIR --suite=spatial --out=DIR \
        [--tasks=0,2] [--episodes_per_task=50] [--results=RESULTS.json] [--save_trace=TRACE.npz]
    python -m ddvla_jax.evaluation.grasp_trace --from_trace=TRACE.npz --out=DIR    # classify a saved one again

`Env.failure_modes` says that a failed episode moved its object without placing it ("moved off
target"); this says how. It reruns the eval's rollout (`envs.rollout(..., trace=True)`: the same
program plus per-step outputs, so the same episodes as `python -m ddvla_jax.eval` with the same
checkpoint, seed and tasks: the batch layout changes episodes, keep `--tasks` as the eval's) and
classifies every moved-off-target failure from the target object's track, the grip site and the
commanded gripper into `LOSS_MODES`:

  released_early       lifted, then the gripper was commanded open while the object was still in
                       the air (it fell > DROP_M) and > NEAR_M (xy) from the target box: a gripper
                       token error
  slipped              lifted, then the object left the fingers while the gripper was commanded
                       closed (for RELEASE_WINDOW steps before): a weak or marginal grasp, or knocked
                       out of the hand
  set_down_off_target  lifted, then released resting (fell < DROP_M) or near the box: carried to
                       the wrong place and set down there
  never_lifted         moved (>= 2 cm, Env.failure_modes) but never raised LIFT_M: pushed or knocked
  held_to_end          lifted and still in the hand when the episode ran out

Only the first loss counts (`relifted` in each record says whether it was picked up again). Beside the
modes it counts `LOSS_DETAILS` (slips out of the air; objects held over the target box first, how low,
whether the gripper opened there, whether the z command turned up) and the successes' carries (steps from
the lift, z reversals) for comparison. Writes OUT/grasp_trace.json (per-task counts, one record per
classified episode, the thresholds; `--results`: how many episodes have the eval's outcome) and
OUT/grasp_trace.png (object height and gripper command against time for a few episodes per mode).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from typing import Any, Dict, Optional, Sequence

import numpy as np

from ddvla_jax.evaluation.table import quartiles

LOSS_MODES = ("released_early", "slipped", "set_down_off_target", "never_lifted", "held_to_end")
# Counted beside the modes (diagnose's "loss_details"), over the same episodes: slips whose object fell
# > DROP_M (out of the air, not left at a touchdown); objects held over the box's footprint before the loss;
# of those, held within NEAR_M above the box's height band with the gripper commanded closed the whole time
# (brought to the target and not released there); of those held over the box, the ones whose commanded z
# turned upward (mean over the RELEASE_WINDOW steps after their lowest point there > 0).
LOSS_DETAILS = ("slipped_in_air", "held_over_box", "held_over_box_low_closed", "rose_from_over_box")
# Lifted: the object's centre rose more than this above its start. Pushes, nudges and a bowl pressed
# by a closing finger move it < 1 cm in z; the scripted expert lifts it to 0.30 m.
LIFT_M = 0.03
# Left the hand: the object's offset from the grip site changed by more than this since it was lifted.
# A held object moves with the grip site within ~1 cm (box on two pads); 3 cm is half a bowl's width.
SEP_M = 0.03
# A release caused the loss when the gripper was commanded open at some step of the last RELEASE_WINDOW
# control steps up to the separation (the fingers open and a falling object drops 3 cm in < 2 steps of
# 50 ms); closed over all of them: the object slipped.
RELEASE_WINDOW = 3
# Dropped vs set down: how far the object fell within SETTLE_STEPS after the release. The expert
# releases 8 mm above rest (tasks.place, drop=0.008); a fall of more than 2 cm was in the air.
DROP_M = 0.02
SETTLE_STEPS = 10
# Near the target: the object's xy within a bowl's half width of the success box's footprint
# (xy only: a carried object is above the box's height band everywhere).
NEAR_M = 0.03
# z_reversals: a grip-site step under 3 mm in z is a pause, not a direction (the arm moves ~2 cm a step).
REVERSAL_M = 0.003
# A turn up of the commanded z (`turns_up`): from below TURN_DOWN (descending; the expert's slowest
# descent command is about -0.2) at one step to above TURN_UP (a deliberate rise) at the next.
TURN_DOWN = -0.1
TURN_UP = 0.3


def box_xy_distance(obj_xy, ref_xy, lo, hi) -> np.ndarray:
  """Horizontal distance (m) of obj from the box ref + [lo, hi] (xy parts used), 0 inside; [..., 2] -> [...]."""
  from ddvla_jax.envs.suite import box_distance
  rel = np.asarray(obj_xy)[..., :2] - np.asarray(ref_xy)[..., :2]
  return box_distance(rel, np.asarray(lo)[:2], np.asarray(hi)[:2])


def z_reversals(z) -> int:
  """How often a height track [T] turns between going up and going down (steps moving < REVERSAL_M ignored)."""
  dz = np.diff(np.asarray(z, np.float64))
  return int(np.sum(np.diff(np.sign(dz[np.abs(dz) > REVERSAL_M])) != 0))


def turns_up(z_cmd, start: int = 0, stop: Optional[int] = None) -> np.ndarray:
  """The steps t in (start, stop) where the commanded z [T] turns from descending (< TURN_DOWN at t - 1)
  to rising (> TURN_UP at t). A step's chunk phase is t % chunk: 0 is the first action of a new chunk."""
  z = np.asarray(z_cmd, np.float64)[:stop]
  t = np.arange(max(start, 0) + 1, z.shape[0])
  return t[(z[t - 1] < TURN_DOWN) & (z[t] > TURN_UP)]


def _first(mask) -> Optional[int]:
  i = np.flatnonzero(mask)
  return int(i[0]) if i.size else None


def classify_episode(obj, eef, grip, miss_xy, obj0, fingers=None, above_box=None, z_cmd=None) -> Dict[str, Any]:
  """One failed episode's track (host numpy, its first `steps` control steps, the state after each):
  obj [T, 3] the target object's centre, eef [T, 3] the grip site, grip [T] the commanded gripper
  action (> 0 closed), miss_xy [T] (m) the object's xy distance from its success box, obj0 [3] its
  position at reset, fingers [T] (m, optional) the finger opening, above_box [T] (m, optional) the
  object's height above the top of the box's z band. -> {"mode": one of LOSS_MODES, and the features
  that decided it (steps are indices into T; None where an event did not happen); with above_box also
  over_box_steps (held with its xy inside the box's footprint), min_cm_above_box (the lowest it was
  held there) and open_over_box (the gripper commanded open at one of those steps); with z_cmd [T] (the
  commanded z action, + up) also z_cmd_at_lowest (at that lowest step over the box) and z_cmd_after_lowest
  (the mean of the next RELEASE_WINDOW steps: going on down, or back up)}."""
  obj, eef, grip, miss_xy = (np.asarray(x, np.float64) for x in (obj, eef, grip, miss_xy))
  obj0 = np.asarray(obj0, np.float64)
  T = obj.shape[0]
  rise = obj[:, 2] - obj0[2]
  rec: Dict[str, Any] = {"steps": T, "max_lift_cm": round(100 * float(rise.max(initial=0.0)), 2),
                         "t_lift": None, "t_loss": None, "t_release": None, "drop_cm": None,
                         "miss_xy_cm_at_loss": None, "final_miss_xy_cm": round(100 * float(miss_xy[-1]), 2),
                         "relifted": False}
  if fingers is not None:
    rec["fingers_mm_at_lift"] = rec["fingers_mm_at_loss"] = None
  t_lift = _first(rise > LIFT_M)
  if t_lift is None:
    return dict(rec, mode="never_lifted")
  rec["t_lift"] = t_lift
  offset = obj - eef
  t_sep = _first(np.linalg.norm(offset[t_lift:] - offset[t_lift], axis=-1) > SEP_M)
  if fingers is not None:
    rec["fingers_mm_at_lift"] = round(1000 * float(np.asarray(fingers)[t_lift]), 1)
  t_sep = None if t_sep is None else t_sep + t_lift
  rec["z_reversals"] = z_reversals(eef[t_lift:T if t_sep is None else t_sep + 1, 2])
  if above_box is not None:
    held = slice(t_lift, T if t_sep is None else t_sep)
    over = np.flatnonzero(miss_xy[held] == 0.0) + t_lift
    rec.update(over_box_steps=int(over.size), open_over_box=bool(np.any(grip[over] <= 0)),
               min_cm_above_box=round(100 * float(np.asarray(above_box)[over].min()), 2) if over.size else None)
    if z_cmd is not None:
      k = int(over[np.argmin(np.asarray(above_box)[over])]) if over.size else None
      z_cmd = np.asarray(z_cmd, np.float64)
      rec.update(z_cmd_at_lowest=None if k is None else round(float(z_cmd[k]), 3),
                 z_cmd_after_lowest=None if k is None or k + 1 >= T else
                 round(float(z_cmd[k + 1:k + 1 + RELEASE_WINDOW].mean()), 3))
  if t_sep is None:
    return dict(rec, mode="held_to_end")
  rec["t_loss"] = t_sep
  rec["miss_xy_cm_at_loss"] = round(100 * float(miss_xy[t_sep]), 2)
  rec["max_lift_cm"] = round(100 * float(rise[:t_sep + 1].max()), 2)
  if fingers is not None:
    rec["fingers_mm_at_loss"] = round(1000 * float(np.asarray(fingers)[t_sep]), 1)
  rec["relifted"] = bool(_first(rise[t_sep + SETTLE_STEPS:] > LIFT_M) is not None)
  closed = grip > 0
  w0 = max(t_lift, t_sep - RELEASE_WINDOW)
  opened = np.flatnonzero(~closed[w0:t_sep + 1])
  if not opened.size:   # drop_cm: how far it fell from the window's start (> DROP_M: out of the air)
    rec["drop_cm"] = round(100 * float(obj[w0, 2] - obj[w0:t_sep + SETTLE_STEPS + 1, 2].min()), 2)
    return dict(rec, mode="slipped")
  t_rel = w0 + int(opened[0])
  while t_rel > t_lift and not closed[t_rel - 1]:   # back to the start of that open stretch
    t_rel -= 1
  drop = obj[t_rel, 2] - obj[t_rel:t_rel + SETTLE_STEPS + 1, 2].min()
  rec.update(t_release=t_rel, drop_cm=round(100 * float(drop), 2),
             miss_xy_cm_at_loss=round(100 * float(miss_xy[t_rel]), 2))
  early = drop > DROP_M and miss_xy[t_rel] > NEAR_M
  return dict(rec, mode="released_early" if early else "set_down_off_target")


def diagnose(env, tids, iids, success, steps, init_xpos, qpos, trace, chunk: Optional[int] = None) -> Dict[str, Any]:
  """Every failed moved-off-target episode of a traced rollout classified (`classify_episode`).

  tids, iids, success, steps [B]; init_xpos [B, nbody, 3]; qpos [B, nq] the final state's; trace:
  rollout(trace=True)'s dict as numpy ([T, B, ...]). -> {"tasks": [per task: episodes, successes,
  failure_modes, loss_modes counts, failure_by_init as the eval writes it], "episodes": [one record per
  classified episode], "loss_modes": summed counts, "loss_details": summed `LOSS_DETAILS` counts}; with
  `chunk` (the actions executed per policy call) also "turns_up_by_chunk_step": how many `turns_up` of
  the commanded z fall on each step of a chunk [chunk], from the lift to the loss of the classified
  episodes ("lost") and from the lift to the success of the successes ("succeeded"): a turn decided
  by a new chunk lands on step 0, one inside a chunk's own motion elsewhere."""
  from ddvla_jax.envs.suite import FAILURE_MODES, failure_names
  xpos, proprio, action = (np.asarray(trace[k]) for k in ("xpos", "proprio", "action"))
  tids, success, steps = np.asarray(tids), np.asarray(success, bool), np.asarray(steps)
  modes, _ = env.failure_modes(tids, init_xpos, xpos[-1], qpos)
  moved = FAILURE_MODES.index("moved_off_target")
  records, tasks = [], []
  for t in sorted(set(tids.tolist())):
    sel = tids == t
    counts = dict.fromkeys(LOSS_MODES, 0)
    details = dict.fromkeys(LOSS_DETAILS, 0)
    for i in np.flatnonzero(sel & ~success & (modes == moved)):
      n = int(steps[i])
      obj, ref, lo, hi = env.position_clause(int(t), xpos[n - 1, i])
      rec = classify_episode(xpos[:n, i, obj], proprio[:n, i, :3], action[:n, i, 6],
                             box_xy_distance(xpos[:n, i, obj], xpos[:n, i, ref], lo, hi), init_xpos[i, obj],
                             fingers=proprio[:n, i, 6:8].sum(-1),
                             above_box=xpos[:n, i, obj, 2] - xpos[:n, i, ref, 2] - hi[2], z_cmd=action[:n, i, 2])
      counts[rec["mode"]] += 1
      details["slipped_in_air"] += rec["mode"] == "slipped" and rec["drop_cm"] > 100 * DROP_M
      details["held_over_box"] += rec.get("over_box_steps", 0) > 0
      details["held_over_box_low_closed"] += (rec.get("over_box_steps", 0) > 0 and not rec["open_over_box"]
                                            and rec["min_cm_above_box"] < 100 * NEAR_M)
      details["rose_from_over_box"] += (rec.get("z_cmd_after_lowest") or 0.0) > 0
      if chunk and rec["t_lift"] is not None:
        rec["z_turns_up"] = turns_up(action[:n, i, 2], rec["t_lift"], rec["t_loss"]).tolist()
      records.append({"task_id": int(t), "init_id": int(iids[i]), **rec})
    lost = modes[sel & ~success]
    tasks.append({"task_id": int(t), "name": env.task_names[int(t)], "episodes": int(sel.sum()),
                  "successes": int(success[sel].sum()),
                  "failure_modes": {m: int((lost == k).sum()) for k, m in enumerate(FAILURE_MODES) if k},
                  "loss_modes": counts, "loss_details": {k: int(v) for k, v in details.items()},
                  "failure_by_init": failure_names(modes[sel], success[sel])})
  total = {m: sum(r["loss_modes"][m] for r in tasks) for m in LOSS_MODES}
  # The successes' carries for comparison: steps from the lift to the success and the grip site's z reversals.
  carry = []
  for i in np.flatnonzero(success):
    clause = env.position_clause(int(tids[i]))
    if clause is None:
      continue
    obj = clause[0]
    t_lift = _first(xpos[:steps[i], i, obj, 2] - init_xpos[i, obj, 2] > LIFT_M)
    if t_lift is not None:
      carry.append((int(steps[i]) - t_lift, z_reversals(proprio[t_lift:steps[i], i, 2]),
                    turns_up(action[:steps[i], i, 2], t_lift)))
  summed = {m: sum(r["loss_details"][m] for r in tasks) for m in LOSS_DETAILS}
  succ = {"lifted": len(carry)}
  if carry:
    succ.update({f"{k}_quartiles": quartiles([c[j] for c in carry])
                 for j, k in enumerate(("carry_steps", "z_reversals"))})
  out = {"tasks": tasks, "episodes": records, "loss_modes": total, "loss_details": summed, "successes": succ}
  if chunk:
    phase = lambda ts: np.bincount(np.asarray(ts, np.int64) % chunk, minlength=chunk).tolist()
    out["turns_up_by_chunk_step"] = {
        "chunk": int(chunk), "lost": phase([u for r in records for u in r.get("z_turns_up", [])]),
        "succeeded": phase([u for c in carry for u in c[2]])}
  return out


def traced_rollout(policy, suite: str, task_ids: Optional[Sequence[int]] = None, episodes_per_task: int = 50,
                   seed: int = 0,
                   progress: bool = True) -> Dict[str, Any]:
  """The MJX eval's rollout (`evaluation/mjx.py`: its `episode_batch`, keys and jitted arguments) with
  the per-step trace, on the host as numpy, with env, tids, iids and the wall time. (On one device: a
  multi-device eval shards the batch, which this does not.)"""
  import jax
  import jax.numpy as jnp
  from ddvla_jax import envs
  from ddvla_jax.evaluation.mjx import episode_batch
  env, _, tids, iids, max_steps = episode_batch(policy, suite, task_ids=task_ids, episodes_per_task=episodes_per_task)
  prompt = policy.encode_instructions(env.instructions(tids))

  def report(t, done, succeeded):
    print(f"step {int(t)}/{max_steps}: {int(np.sum(done))}/{len(tids)} done, {int(np.sum(succeeded))} succeeded",
          file=sys.stderr, flush=True)

  run = jax.jit(lambda p, pr, r, t, i: envs.rollout(
      env, policy.policy_fn(prompt=pr, params=p, with_status=True), r, t, i, chunk=policy.horizon,
      max_steps=max_steps, trace=True, progress=report if progress else None))
  t0 = time.perf_counter()
  compiled = run.lower(policy.params, prompt, jax.random.key(seed), jnp.asarray(tids), jnp.asarray(iids)).compile()
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  out = jax.device_get(compiled(policy.params, prompt, jax.random.key(seed), jnp.asarray(tids), jnp.asarray(iids)))
  return {"env": env, "tids": tids, "iids": iids, "success": np.asarray(out["success"]),
          "steps": np.asarray(out["steps"]), "init_xpos": np.asarray(out["init_xpos"]),
          "qpos": np.asarray(out["state"].data.qpos),
          "trace": {k: np.asarray(v) for k, v in out["trace"].items()}, "chunk": int(policy.horizon),
          "compile_time_s": compile_s, "wall_time_s": time.perf_counter() - t0}


def grasp_offsets(success, proprio, action, xpos, body: int) -> Dict[str, Any]:
  """Where the gripper closed relative to `body` (its index in xpos), successes against failures: the
  grip site (proprio[..., :3]) minus the body's position at each episode's first closing command.
  success [B] bool, proprio [S, B, 8], action [S, B, 7], xpos [S, B, nbody, 3] (the trace). Returns
  {"succeeded" | "failed": {"episodes", "x_cm" | "y_cm" | "z_cm": quartiles}, "never_closed": int}:
  a knob or handle grasped off its centre slips and turns less (goal's stove knob)."""
  success = np.asarray(success, bool)
  closes = np.asarray(action)[..., 6] > 0                    # [S, B] the commanded gripper
  ever = closes.any(0)
  first = np.argmax(closes, 0)                                # [B]
  b = np.arange(success.shape[0])
  off = 100 * (np.asarray(proprio)[first, b, :3] - np.asarray(xpos)[first, b, body])   # [B, 3] cm
  out = {"never_closed": int((~ever).sum())}
  for name, sel in (("succeeded", success & ever), ("failed", ~success & ever)):
    out[name] = {"episodes": int(sel.sum()),
                 **{f"{ax}_cm": quartiles(off[sel, k], 2) for k, ax in enumerate("xyz")}}
  return out


TRACE_KEYS = ("tids", "iids", "success", "steps", "init_xpos", "qpos", "trace")  # diagnose's arguments after env


def save_trace(path: str, r: Dict[str, Any], meta: Dict[str, Any]) -> None:
  """A traced rollout (`traced_rollout`'s TRACE_KEYS) and its run's metadata (JSON) -> one .npz."""
  np.savez_compressed(path, meta=json.dumps(meta), **{k: r[k] for k in TRACE_KEYS[:-1]},
                      **{f"trace_{k}": v for k, v in r["trace"].items()})


def load_trace(path: str) -> Dict[str, Any]:
  """A `save_trace` file -> {TRACE_KEYS: numpy, "meta": dict} (`diagnose(env, *(r[k] for k in TRACE_KEYS))`)."""
  with np.load(path) as z:
    r = {k: z[k] for k in TRACE_KEYS[:-1]}
    r["trace"] = {k[len("trace_"):]: z[k] for k in z.files if k.startswith("trace_")}
    r["meta"] = json.loads(str(z["meta"])) if "meta" in z.files else {}
  return r


def agreement(diag: Dict[str, Any], results: Dict[str, Any]) -> Dict[str, int]:
  """Episodes whose outcome (success / failure mode) matches an eval's results file (`failure_by_init`)."""
  by_task = {r["task_id"]: r for r in results["tasks"]}
  same = total = 0
  for t in diag["tasks"]:
    ref = by_task.get(t["task_id"], {}).get("failure_by_init")
    if ref is None:
      continue
    mine = t["failure_by_init"]
    same += sum(a == b for a, b in zip(mine, ref))
    total += len(mine)
  return {"episodes_compared": total, "episodes_same": same}


def figure(diag: Dict[str, Any], trace, tids, iids, init_xpos, env, path: str, per_mode: int = 3,
           title: str = "") -> Optional[str]:
  """Object height above its start (solid) and commanded gripper (dashed, +1 closed) against time
  for up to `per_mode` episodes of each loss mode, one colour per mode. Returns the path or None."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  present = [m for m in LOSS_MODES if any(r["mode"] == m for r in diag["episodes"])]
  if not present:
    return None
  colours = dict(zip(LOSS_MODES, ("tab:red", "tab:blue", "tab:green", "tab:gray", "tab:purple")))
  fig, axes = plt.subplots(1, len(present), figsize=(3.4 * len(present), 3.3), squeeze=False, sharey=True)
  index = {(int(t), int(i)): b for b, (t, i) in enumerate(zip(tids, iids))}
  for ax, m in zip(axes[0], present):
    for r in [r for r in diag["episodes"] if r["mode"] == m][:per_mode]:
      b = index[(r["task_id"], r["init_id"])]
      obj = env.position_clause(r["task_id"], trace["xpos"][r["steps"] - 1, b])[0]
      z = 100 * (trace["xpos"][:r["steps"], b, obj, 2] - init_xpos[b, obj, 2])
      line, = ax.plot(z, color=colours[m], lw=1.2, label=f"task {r['task_id']} init {r['init_id']}")
      ax.plot(5 * trace["action"][:r["steps"], b, 6], color=line.get_color(), lw=0.8, ls="--", alpha=0.6)
      if r["t_loss"] is not None:
        ax.axvline(r["t_loss"], color=line.get_color(), lw=0.6, ls=":")
    ax.set_title(m.replace("_", " "), fontsize=9)
    ax.set_xlabel("control step")
    ax.legend(fontsize=6, loc="upper right")
  axes[0][0].set_ylabel("object z above start (cm)\ndashed: grip command x5 (+ closed)", fontsize=8)
  fig.suptitle(title or "moved-off-target episodes by loss mode (dotted: the object left the hand)", fontsize=9)
  from ddvla_jax import figures
  return figures.save(fig, path)


def report(diag: Dict[str, Any]) -> str:
  """The per-task table of loss modes (moved-off-target failures only)."""
  head = f"{'task':<24} {'succ':>6} {'moved':>6} " + " ".join(f"{m[:12]:>12}" for m in LOSS_MODES)
  rows = [head]
  for t in diag["tasks"]:
    rows.append(f"{t['task_id']:>2} {t['name'][:21]:<21} {t['successes']:>3}/{t['episodes']:<2} "
                f"{t['failure_modes']['moved_off_target']:>6} "
                + " ".join(f"{t['loss_modes'][m]:>12}" for m in LOSS_MODES))
  rows.append(f"{'all':<24} {'':>6} {sum(t['failure_modes']['moved_off_target'] for t in diag['tasks']):>6} "
              + " ".join(f"{diag['loss_modes'][m]:>12}" for m in LOSS_MODES))
  rows.append("details: " + ", ".join(f"{k} {v}" for k, v in diag.get("loss_details", {}).items()))
  if diag.get("successes", {}).get("lifted"):
    s = diag["successes"]
    rows.append(f"successes lifted {s['lifted']}: lift to success {s['carry_steps_quartiles'][1]:.0f} steps, "
                f"{s['z_reversals_quartiles'][1]:.0f} z reversals (medians)")
  if "turns_up_by_chunk_step" in diag:
    c = diag["turns_up_by_chunk_step"]
    rows.append(f"z turns up by step of the {c['chunk']}-action chunk (0 = a new chunk's first action): "
                f"lost {c['lost']}, succeeded {c['succeeded']}")
  return "\n".join(rows)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--workdir", default=None, help="training workdir (meta/ + checkpoints/); or --from_trace")
  p.add_argument("--suite", default="spatial")
  p.add_argument("--tasks", default=None, help="comma-separated task ids (default all: the eval's batch, "
                 "so the same episodes; a subset is another batch layout and may differ episode for episode)")
  p.add_argument("--episodes_per_task", type=int, default=50)
  p.add_argument("--seed", type=int, default=0, help="the eval's --seed")
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--weights", default="auto", choices=("auto", "ema", "params"))
  p.add_argument("--results", default=None, help="the eval's results.json of the same run: count the episodes "
                 "whose outcome this rollout reproduces")
  p.add_argument("--out", required=True, help="folder for grasp_trace.json and grasp_trace.png")
  p.add_argument("--save_trace", default=None, help="also write the rollout and its trace to this .npz")
  p.add_argument("--grasp_body", default=None, help="a body of the scene (e.g. knob): where the gripper first "
                 "closed relative to it, successes against failures (grasp_offsets)")
  p.add_argument("--decode", action="append", default=[], help="a decoder setting FIELD=VALUE, repeatable, as "
                 "the eval's --decode (e.g. tau0=0 for argmax): trace the eval run with those settings")
  p.add_argument("--chunk", type=int, default=None, help="actions per policy call, for a --from_trace file saved "
                 "without it (the policy's horizon; rollouts record it): counts the z command's turns by chunk step")
  p.add_argument("--from_trace", default=None, help="classify a --save_trace file again (no rollout, no "
                 "checkpoint; its suite and run metadata come from the file)")
  args = p.parse_args(argv)
  if not (args.workdir or args.from_trace):
    p.error("--workdir (a rollout) or --from_trace (a saved one) is required")
  from ddvla_jax import compile_cache
  from ddvla_jax.evaluation import results as results_lib
  from ddvla_jax.evaluation.flags import parse_task_ids
  from ddvla_jax.evaluation.policies import CheckpointPolicy
  from ddvla_jax.evaluation.results import EvalError
  from ddvla_jax.hardware import device_name
  compile_cache.enable()
  try:
    from ddvla_jax.serve import decode_changes  # the eval's and the server's --decode syntax
    decode = tuple(sorted(decode_changes(args.decode).items()))
    # The folders before anything slow: a path that cannot be written fails now, not after the rollout.
    for d in (args.out, os.path.dirname(args.save_trace or "")):
      if d:
        os.makedirs(d, exist_ok=True)
    ref = results_lib.read_results(args.results) if args.results else None
    if args.from_trace:
      r = load_trace(args.from_trace)
      meta = dict(r.pop("meta"), trace_file=args.from_trace)
      from ddvla_jax import envs
      r["env"] = envs.make_env(meta.get("suite", args.suite), render=False)
    else:
      policy = CheckpointPolicy(args.workdir, args.step, decode, args.weights)()
      tasks = parse_task_ids(args.tasks)  # None: all of the suite's, as the eval
    if args.grasp_body:  # a name the scene lacks fails now, not after minutes of rollout
      from ddvla_jax import envs
      scene = r["env"] if args.from_trace else envs.make_env(args.suite, image_size=1, render=False)
      try:
        scene.body_id(args.grasp_body)
      except KeyError:
        where = meta.get("suite", args.suite) if args.from_trace else args.suite
        raise ValueError(f"--grasp_body={args.grasp_body!r} is not a body of the {where} scene") from None
  except (EvalError, OSError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if not args.from_trace:
    try:
      r = traced_rollout(policy, args.suite, tasks, args.episodes_per_task, args.seed)
    except EvalError as e:  # a bad suite, task id or episode count (episode_batch names it)
      print(f"error: {e}", file=sys.stderr)
      return 2
    meta = dict(suite=args.suite, workdir=os.path.abspath(args.workdir), checkpoint_step=policy.step,
                weights=policy.weights, seed=args.seed, episodes_per_task=args.episodes_per_task,
                decode=dict(decode), chunk=r["chunk"],
                device=device_name(), wall_time_s=r["wall_time_s"], compile_time_s=r["compile_time_s"],
                date=datetime.date.today().isoformat())
    if args.save_trace:
      save_trace(args.save_trace, r, meta)
  diag = diagnose(r["env"], *(r[k] for k in TRACE_KEYS), chunk=args.chunk or meta.get("chunk"))
  if ref is not None:
    diag["agreement_with_results"] = dict(agreement(diag, ref), file=args.results)
  diag.update(meta, success_rate=float(np.mean(r["success"])),
              thresholds={k: globals()[k] for k in ("LIFT_M", "SEP_M", "RELEASE_WINDOW", "DROP_M", "SETTLE_STEPS",
                                                     "NEAR_M")})
  if args.grasp_body:
    body = r["env"].body_id(args.grasp_body)  # checked before the rollout
    t = r["trace"]
    diag["grasp_offsets"] = dict(grasp_offsets(r["success"], t["proprio"], t["action"], t["xpos"], body),
                                 body=args.grasp_body)
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "grasp_trace.json"), "w") as f:
    json.dump(diag, f, indent=1)
  fig = figure(diag, r["trace"], r["tids"], r["iids"], r["init_xpos"], r["env"],
               os.path.join(args.out, "grasp_trace.png"))
  print(report(diag))
  if "grasp_offsets" in diag:
    g = diag["grasp_offsets"]
    for name in ("succeeded", "failed"):
      print(f"grip - {g['body']} at the first close, {name} ({g[name]['episodes']}): "
            + ", ".join(f"{ax} {g[name][ax + '_cm']} cm" for ax in "xyz") + " (quartiles)")
  if "agreement_with_results" in diag:
    a = diag["agreement_with_results"]
    print(f"outcome as in {args.results}: {a['episodes_same']}/{a['episodes_compared']} episodes")
  print(f"rollout {meta.get('wall_time_s', float('nan')):.0f} s (compile {meta.get('compile_time_s', float('nan')):.0f} s); "
        f"wrote {args.out}/grasp_trace.json"
        + (" and grasp_trace.png" if fig else ""))
  return 0


if __name__ == "__main__":
  sys.exit(main())
