"""Batched MJX evaluation of a training workdir.

    python -m ddvla_jax.eval --workdir=DIR [--step=N] --suite=spatial|object|goal|long|all \
        [--variant=lang|vision|layout] [--episodes_per_task=50] [--steps=12 --ranking=... --noremask ...]

Loads everything from the workdir (params, config, tokenizers, norm stats),
builds the `Policy`, and runs every task x init state of a suite as one
batch: policy inference and env steps inside one jitted `lax.scan`
(envs.rollout), action chunks executed open-loop for H steps (`--replan`
for fewer). With several devices the episodes are split over them. Writes
`results.json` (schema below), prints a table, and optionally rollout
videos and the decoding-order figure.

results.json:
  {"suite", "variant", "tasks": [{"task_id", "name", "instruction", "episodes", "successes",
   "success_rate"}], "success_rate", "episodes", "seeds": {"rng", "init_ids"}, "decoder": {...},
   "checkpoint_step", "workdir", "device", "num_devices", "wall_time_s" (the batched rollout, policy
   included, after compilation), "compile_time_s", "date"}
(`--suite=all` writes {"suites": {name: result}, "success_rate": mean}.)
"""
from __future__ import annotations

import datetime
import json
import os
import sys
import time
from typing import Any, Dict, Optional, Sequence

from absl import app, flags, logging

import ddvla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax._device import device_name

SUITES = ("spatial", "object", "goal", "long")



def _flag(define, name, *args, **kwargs):
  # train.py defines --workdir and --step (same types) too; one process (the test suite) may import both.
  return flags.FlagHolder(flags.FLAGS, flags.FLAGS[name]) if name in flags.FLAGS else define(name, *args, **kwargs)


_WORKDIR = _flag(flags.DEFINE_string, "workdir", None, "Training workdir (meta/ + checkpoints/).")
_STEP = _flag(flags.DEFINE_integer, "step", None, "Checkpoint step (default: latest complete).")
_SUITE = flags.DEFINE_string("suite", "spatial", "spatial | object | goal | long | all.")
_VARIANT = flags.DEFINE_string("variant", None, "OOD variant name (see ddvla_jax.envs), e.g. lang, vision, layout.")
_TASKS = flags.DEFINE_list("tasks", None, "Task ids to run (default: all 10).")
_EPISODES = flags.DEFINE_integer("episodes_per_task", 50, "Init states per task (<= 50).")
_SEED = flags.DEFINE_integer("seed", 0, "Decoder/rollout seed.")
_REPLAN = flags.DEFINE_integer("replan", None, "Query the policy every N env steps (default: chunk length H).")
_MAX_STEPS = flags.DEFINE_integer("max_steps", None, "Override the suite's episode step limit.")
_OUT = flags.DEFINE_string("out", None, "Output dir (default: WORKDIR/eval/<suite>[_<variant>]_step<N>).")
_VIDEO = flags.DEFINE_bool("video", False, "Write videos of a few episodes per task.")
_VIDEOS_PER_TASK = flags.DEFINE_integer("videos_per_task", 2, "Episodes per task to film with --video.")
_FIGURE = flags.DEFINE_bool("figure", True, "Write the decoding-order figure.")
# Decoder settings: every ablation is a flag.
_DEC_STEPS = flags.DEFINE_integer("steps", None, "Refinement steps T (1 = parallel decoding).")
_RANKING = flags.DEFINE_string("ranking", None, "max_confidence | confidence_gap | random.")
_TAU0 = flags.DEFINE_float("tau0", None, "Initial temperature (0 = argmax).")
_TEMPERATURE = flags.DEFINE_string("temperature", None, "linear | fixed temperature schedule.")
_REMASK = flags.DEFINE_bool("remask", None, "Secondary re-masking on/off.")
_ETA_MAX = flags.DEFINE_float("eta_max", None, "Re-masking threshold at the end of decoding.")
_SCHEDULE = flags.DEFINE_string("schedule", None, "Decoding mask schedule (cosine, linear, ...).")
_DEC_VARIANT = flags.DEFINE_string("decoder_variant", None, "design | maskgit.")
_DECODER = flags.DEFINE_string("decoder", None, "diffusion | ar (default: the training objective's).")


class EvalError(RuntimeError):
  pass


def parse_task_ids(values, flag: str = "--tasks"):
  """['0', '3'] -> [0, 3]; anything else names the flag (a bare int() error names nothing)."""
  if values is None:
    return None
  items = [v.strip() for v in (values.split(",") if isinstance(values, str) else values) if str(v).strip()]
  bad = [v for v in items if not v.lstrip("-").isdigit()]
  if bad or not items:
    raise EvalError(f"{flag}={','.join(map(str, items))}: task ids must be comma-separated integers "
                    f"(e.g. {flag}=0,3); bad: {bad}")
  return [int(v) for v in items]


def decode_overrides() -> Dict[str, Any]:
  out = {}
  for key, flag in (("steps", _DEC_STEPS), ("ranking", _RANKING), ("tau0", _TAU0), ("temperature", _TEMPERATURE),
                    ("remask", _REMASK), ("eta_max", _ETA_MAX), ("schedule", _SCHEDULE),
                    ("variant", _DEC_VARIANT), ("decoder", _DECODER)):
    if flag.value is not None:
      out[key] = flag.value
  return out


def evaluate_suite(policy, suite: str, *, variant: Optional[str] = None, task_ids: Optional[Sequence[int]] = None,
                   episodes_per_task: int = 50, seed: int = 0, replan: Optional[int] = None,
                   max_steps: Optional[int] = None, image_size: Optional[int] = None,
                   out_dir: Optional[str] = None, video: bool = False, videos_per_task: int = 2,
                   figure: bool = True, token_freq: Optional[np.ndarray] = None) -> Dict[str, Any]:
  """Runs every (task, init state) of `suite` in one batch; returns the results dict."""
  from ddvla_jax import envs
  try:
    env = envs.make_env(suite, variant=variant, image_size=image_size or max(policy.image_size, 32))
  except ValueError as e:
    raise EvalError(str(e)) from e
  num_tasks = len(env.task_names)
  task_list = list(range(num_tasks)) if task_ids is None else [int(t) for t in task_ids]
  bad = [t for t in task_list if not 0 <= t < num_tasks]
  if bad:
    raise EvalError(f"task ids {bad} are out of range for suite {suite!r} ({num_tasks} tasks)")
  from ddvla_jax.envs.tasks import NUM_INITS
  if not 1 <= episodes_per_task <= NUM_INITS:
    raise EvalError(f"episodes_per_task must be in [1, {NUM_INITS}]; got {episodes_per_task}")
  tids = np.repeat(np.asarray(task_list, np.int32), episodes_per_task)
  iids = np.tile(np.arange(episodes_per_task, dtype=np.int32), len(task_list))
  if max_steps is None:  # the suite's limit (LIBERO's), fixed on the host before jit
    max_steps = int(np.max(env.max_steps(tids)))
  instructions = env.instructions(tids)
  rng = jax.random.key(seed)
  n_dev = jax.device_count()
  if n_dev > 1 and len(tids) % n_dev == 0:
    # Episodes split over devices; everything downstream follows the batch sharding.
    from ddvla_jax import sharding
    mesh = sharding.make_mesh(data=n_dev)
    tids_d = jax.device_put(tids, sharding.batch_sharding(mesh, 1))
    iids_d = jax.device_put(iids, sharding.batch_sharding(mesh, 1))
  else:
    tids_d, iids_d = jnp.asarray(tids), jnp.asarray(iids)
  # One compiled rollout per (policy, env, episode set): repeated evaluations
  # (seeds, determinism checks) reuse it.
  cache = policy.__dict__.setdefault("_rollout_cache", {})
  key = (id(env), tuple(instructions), replan, max_steps, tids_d.shape, str(getattr(tids_d, "sharding", "")))
  t0 = time.perf_counter()
  if key not in cache:
    policy_fn = policy.policy_fn(instructions)
    run = jax.jit(lambda r, t, i: envs.rollout(env, policy_fn, r, t, i, chunk=policy.horizon, replan=replan,
                                              max_steps=max_steps, return_frames=False))
    cache[key] = run.lower(rng, tids_d, iids_d).compile()
  compiled = cache[key]
  compile_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  out = compiled(rng, tids_d, iids_d)
  success = np.asarray(jax.device_get(out["success"]))
  wall = time.perf_counter() - t0
  tasks = []
  for t in task_list:
    sel = tids == t
    k = int(success[sel].sum())
    tasks.append({"task_id": t, "name": env.task_names[t], "instruction": instructions[int(np.argmax(sel))],
                  "episodes": int(sel.sum()), "successes": k, "success_rate": k / max(int(sel.sum()), 1),
                  # per init state (ids 0..n-1), to check that success does not hinge on the index
                  "success_by_init": success[sel].astype(int).tolist()})
  dec = dict(policy.decode_config.to_dict(), decoder=policy.decoder, attention=policy.attention)
  result = {"suite": suite, "variant": variant, "tasks": tasks, "success_rate": float(success.mean()),
            "episodes": int(len(success)), "seeds": {"rng": seed, "init_ids": list(range(episodes_per_task))},
            "decoder": dec, "checkpoint_step": policy.step, "device": device_name(), "num_devices": n_dev,
            "wall_time_s": wall, "compile_time_s": compile_s, "date": datetime.date.today().isoformat()}
  if out_dir:
    os.makedirs(out_dir, exist_ok=True)
    if video:
      _write_videos(env, policy, task_list, instructions, tids, episodes_per_task, videos_per_task,
                    seed, replan, max_steps, out_dir)
    if figure and token_freq is not None:
      _write_figure(env, policy, tids, iids, instructions, token_freq, out_dir, seed)
  return result


def _write_videos(env, policy, task_list, instructions, tids, per_task, videos_per_task, seed,
                  replan, max_steps, out_dir):
  from ddvla_jax import envs
  from ddvla_jax.envs import video as video_lib
  n = min(videos_per_task, per_task)
  sel = np.concatenate([np.where(tids == t)[0][:n] for t in task_list])
  sub_instr = [instructions[i] for i in sel]
  fn = policy.policy_fn(sub_instr)
  out = jax.jit(lambda r: envs.rollout(env, fn, r, jnp.asarray(tids[sel]), jnp.asarray(sel % per_task, jnp.int32),
                                       chunk=policy.horizon, replan=replan, max_steps=max_steps,
                                       return_frames=True))(jax.random.key(seed))
  frames = np.asarray(out["frames"])       # [T, B, V, H, W, 3]
  success = np.asarray(out["success"])
  for j, i in enumerate(sel):
    label = f"{sub_instr[j]} | {'success' if success[j] else 'failure'}"
    clip = [video_lib.annotate(video_lib.hstack_views(f), label) for f in frames[:, j]]
    video_lib.write_video(os.path.join(out_dir, f"task{int(tids[i]):02d}_init{int(i % per_task):02d}.mp4"),
                          np.stack(clip), fps=20)


def _write_figure(env, policy, tids, iids, instructions, token_freq, out_dir, seed, num=3):
  from ddvla_jax import figures
  sel = np.linspace(0, len(tids) - 1, num).astype(int)
  state = env.reset(jax.random.key(seed), jnp.asarray(tids[sel]), jnp.asarray(iids[sel]))
  obs = {"images": np.asarray(state.obs["images"]), "proprio": np.asarray(state.obs["proprio"]),
         "instruction": [instructions[i] for i in sel]}
  _, _, trace = policy.infer(obs, jax.random.key(seed), return_trace=True)
  if trace is None:  # AR decoding has no refinement steps to show
    return
  figures.decoding_order_figure(np.asarray(trace["tokens"]), np.asarray(trace["committed"]),
                                np.asarray(token_freq), policy.horizon, os.path.join(out_dir, "decoding_order.png"),
                                titles=obs["instruction"])


def format_table(result: Dict[str, Any]) -> str:
  lines = [f"suite {result['suite']}" + (f" / {result['variant']}" if result.get("variant") else "")
           + f"  step {result['checkpoint_step']}  {result['device']}",
           f"{'task':>4}  {'success':>8}  instruction"]
  for t in result["tasks"]:
    lines.append(f"{t['task_id']:>4}  {t['successes']:>3}/{t['episodes']:<4}  {t['instruction']}")
  lines.append(f"{'all':>4}  {100 * result['success_rate']:6.1f}%  ({result['episodes']} episodes, "
               f"{result['wall_time_s']:.1f} s)")
  return "\n".join(lines)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not _WORKDIR.value:
    raise app.UsageError("--workdir=DIR is required")
  logging.set_verbosity(logging.WARNING)
  from ddvla_jax import checkpoints
  from ddvla_jax.policy import Policy
  suites = SUITES if _SUITE.value == "all" else (_SUITE.value,)
  try:
    for s in suites:
      if s not in SUITES:
        raise EvalError(f"unknown suite {s!r}; known: {SUITES} or 'all'")
    task_ids = parse_task_ids(_TASKS.value)
    overrides = decode_overrides()
    policy = Policy.from_checkpoint(_WORKDIR.value, step=_STEP.value)
    if overrides:
      policy = policy.with_decoding(**overrides)
    cfg = checkpoints.read_meta(_WORKDIR.value, "config.json")
    freq_path = checkpoints.meta_path(_WORKDIR.value, "token_frequency.json")
    freq = np.asarray(checkpoints.read_meta(_WORKDIR.value, "token_frequency.json")) if os.path.exists(freq_path) else None
    results = {}
    for s in suites:
      name = s + (f"_{_VARIANT.value}" if _VARIANT.value else "")
      out_dir = _OUT.value if (_OUT.value and len(suites) == 1) else os.path.join(
          _OUT.value or os.path.join(_WORKDIR.value, "eval"), f"{name}_step{policy.step}")
      r = evaluate_suite(policy, s, variant=_VARIANT.value, task_ids=task_ids,
                         episodes_per_task=_EPISODES.value, seed=_SEED.value, replan=_REPLAN.value,
                         max_steps=_MAX_STEPS.value, image_size=int(cfg["data"].get("render_size", 128)),
                         out_dir=out_dir, video=_VIDEO.value, videos_per_task=_VIDEOS_PER_TASK.value,
                         figure=_FIGURE.value, token_freq=freq)
      r["workdir"] = os.path.abspath(_WORKDIR.value)
      with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(r, f, indent=2)
      print(format_table(r))
      print(f"wrote {os.path.join(out_dir, 'results.json')}")
      results[s] = r
    if len(suites) > 1:
      summary = {"suites": results, "success_rate": float(np.mean([r["success_rate"] for r in results.values()]))}
      path = os.path.join(_OUT.value or os.path.join(_WORKDIR.value, "eval"), f"all_step{policy.step}.json")
      with open(path, "w") as f:
        json.dump(summary, f, indent=2)
      print(f"mean success {100 * summary['success_rate']:.1f}% -> {path}")
  except (EvalError, checkpoints.CheckpointError, ValueError, FileNotFoundError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
  app.run(main)
