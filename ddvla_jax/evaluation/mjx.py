"""Batched MJX evaluation of a training workdir.

    python -m ddvla_jax.eval --workdir=DIR [--step=N] --suite=spatial|object|goal|long|all \
        [--perturbation=lang|vision|layout] [--episodes_per_task=50] [--steps=12 --ranking=... --noremask ...]

Loads everything from the workdir (params, tokenizers, norm stats) through
`Policy.from_checkpoint`, and runs every task x init state of a suite as one batch:
policy inference and env steps inside one jitted `lax.scan` (envs.rollout), action
chunks executed open-loop for H steps (`--replan` for fewer). With several devices the
episodes are split over them. The env renders at the camera size the policy was trained
on (`policy.source_image_size`). Writes `OUT/results.json` (the shared schema of
`ddvla_jax.evaluation.results`, plus `compile_time_s`, `num_devices`, `xla_deterministic_ops`, per-task
`success_by_init`, and `decode_failures` in total and per task: chunks the policy's
codec could not decode, 0 but for the FAST head), prints the table, and optionally rollout videos and the
decoding-order figure. `--suite=all` also writes `all_step<N>.json`
({"suites": {name: results}, "success_rate": mean}). While a rollout runs, `OUT/results.partial.json`
holds what it has finished (`partial_results`); a killed eval leaves it, a complete one removes it.
"""
from __future__ import annotations

import datetime
import json
import os
import sys
import time
from typing import Any, Callable, Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags, logging

from ddvla_jax import checkpoints, compile_cache, fileio
from ddvla_jax.data.spec import ACTION_DIM
from ddvla_jax.hardware import device_name
from ddvla_jax.evaluation import DEFAULT_SEED
from ddvla_jax.evaluation import flags as eval_flags
from ddvla_jax.evaluation import results as results_lib
from ddvla_jax.evaluation.policies import CheckpointPolicy, decoder_info
from ddvla_jax.evaluation.results import EvalError
from ddvla_jax.evaluation.table import format_table, quartiles

_PERTURBATION = flags.DEFINE_string("perturbation", None, "OOD perturbation of the MJX suite: lang | vision | "
                                    "layout, or a '+'-join (docs/mjx_envs.md).")
_FIGURE = flags.DEFINE_bool("figure", True, "Write the decoding-order figure.")
_COMPILE_ONLY = flags.DEFINE_bool("compile_only", False, "Compile the rollout and exit, from the workdir's meta/ "
                                  "alone (a training run writes it before its first step): with the persistent "
                                  "compile cache on, the eval that follows with the same flags loads the program "
                                  "instead of compiling it, so the compile can overlap the training.")
_DECODE_STATS = flags.DEFINE_bool("decode_stats", False, "Also decode the first chunk of every episode once "
                                  "more with the trace and report re-masked tokens per chunk (results "
                                  "'decode_stats'; one extra compile).")
DEFAULT_SUITE = "spatial"


def episode_batch(policy, suite: str, *, perturbation: Optional[str] = None,
                  task_ids: Optional[Sequence[int]] = None, episodes_per_task: int = 50,
                  max_steps: Optional[int] = None, image_size: Optional[int] = None):
  """The env and the episodes of one batched MJX eval, in the eval's order (task-major, init ids
  0..episodes_per_task-1 within each task): -> (env, task_list, tids [N] int32, iids [N] int32, max_steps).
  The one home of that layout: an episode's rollout noise and outcome depend on its batch row, so a
  tool that reruns an eval (`grasp_trace`) must build the batch the same way. Bad suite, task ids or
  episode counts raise `EvalError` naming them.

  image_size: env render size (default: `policy.source_image_size`, else the model's, at least 32);
  max_steps: default the suite's limit over the batch (LIBERO's), fixed on the host before jit."""
  from ddvla_jax import envs
  from ddvla_jax.envs.tasks import NUM_INITS
  try:
    env = envs.make_env(suite, perturbation=perturbation,
                        image_size=image_size or policy.source_image_size or max(policy.image_size, 32))
  except ValueError as e:
    raise EvalError(str(e)) from e
  num_tasks = len(env.task_names)
  task_list = list(range(num_tasks)) if task_ids is None else [int(t) for t in task_ids]
  bad = [t for t in task_list if not 0 <= t < num_tasks]
  if bad:
    raise EvalError(f"task ids {bad} are out of range for suite {suite!r} ({num_tasks} tasks)")
  if not 1 <= episodes_per_task <= NUM_INITS:
    raise EvalError(f"episodes_per_task must be in [1, {NUM_INITS}]; got {episodes_per_task}")
  tids = np.repeat(np.asarray(task_list, np.int32), episodes_per_task)                # [N]
  iids = np.tile(np.arange(episodes_per_task, dtype=np.int32), len(task_list))        # [N]
  if max_steps is None:
    max_steps = int(np.max(env.max_steps(tids)))
  return env, task_list, tids, iids, max_steps


def partial_results(meta: Dict[str, Any], task_names: Sequence[str], tids: np.ndarray, t: int, max_steps: int,
                    done: np.ndarray, success: np.ndarray) -> Dict[str, Any]:
  """What an unfinished eval knows at control step `t` of `max_steps`: `meta` (suite, checkpoint, decoder,
  ...) with `partial: True`, the episodes finished and succeeded in all and per task, and the bounds
  on the success rate that the running episodes leave open ([succeeded, succeeded + running] / N).
  tids, done, success: [N]. Not a results file (`results_lib.validate` would refuse it: no
  per-episode outcomes), so nothing that reads results mistakes it for one."""
  tids, done, success = np.asarray(tids), np.asarray(done, bool), np.asarray(success, bool)
  n, won, running = len(tids), int(success.sum()), int((~done).sum())
  tasks = [{"task_id": int(k), "name": task_names[int(k)], "episodes": int((tids == k).sum()),
            "done": int(done[tids == k].sum()), "successes": int(success[tids == k].sum())}
           for k in sorted(set(tids.tolist()))]
  return dict(meta, partial=True, control_step=int(t), max_steps=int(max_steps), episodes=n,
              episodes_done=int(done.sum()), successes=won,
              success_rate_bounds=[won / n, (won + running) / n], tasks=tasks)


def evaluate_suite(policy, suite: str, *, perturbation: Optional[str] = None,
                   task_ids: Optional[Sequence[int]] = None, episodes_per_task: int = 50, seed: int = DEFAULT_SEED,
                   replan: Optional[int] = None, max_steps: Optional[int] = None, image_size: Optional[int] = None,
                   out_dir: Optional[str] = None, video: bool = False, videos_per_task: int = 2,
                   figure: bool = True, token_freq: Optional[np.ndarray] = None,
                   decode_stats: bool = False, progress: bool = True, compile_only: bool = False,
                   on_results: Optional[Callable[[Dict[str, Any]], None]] = None,
                   partial_path: Optional[str] = None) -> Dict[str, Any]:
  """Runs every (task, init state) of `suite` in one batch; returns the results dict.

  compile_only: compile the rollout and return {"suite", "compile_time_s", "compile_cache_hit"}
  without running it (the results' `compile_cache_hit` says whether a program came from the cache).

  decode_stats: add `result["decode_stats"]` (`_decode_stats`).
  on_results: called with the results dict as soon as it is complete, before the videos and the
    figure are written (the CLI writes the results file there: a failure or a cut later keeps it).
  progress: a bar over the control steps of the batched rollout (episodes done / succeeded).
  partial_path: while the rollout runs, the `partial_results` of each policy query are written there
    (atomically), and the file is removed once the results are complete: an eval that is killed (a
    job's time limit) leaves what it had finished instead of nothing.

  image_size: env render size (default: `policy.source_image_size`, else the model's, at least 32).
  """
  from ddvla_jax import envs
  env, task_list, tids, iids, max_steps = episode_batch(policy, suite, perturbation=perturbation, task_ids=task_ids,
                                                        episodes_per_task=episodes_per_task, max_steps=max_steps,
                                                        image_size=image_size)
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
  # --video films the first videos_per_task episodes of each task inside the scored rollout.
  film = None
  if video and out_dir:
    n = min(videos_per_task, episodes_per_task)
    film = tuple(int(i) for t in task_list for i in np.where(tids == t)[0][:n]) or None
  prompt = policy.encode_instructions(instructions)                                    # ids, valid [N, P]
  # One compiled rollout per (policy, env, episode set): repeated evaluations
  # (seeds, determinism checks) reuse it.
  cache = policy.__dict__.setdefault("_rollout_cache", {})
  key = (id(env), tuple(instructions), replan, max_steps, tids_d.shape, str(getattr(tids_d, "sharding", "")), film)
  steps = int(max_steps)
  t0 = time.perf_counter()
  cache_hit = False
  if key not in cache:
    # The compiled rollout reports to whichever bar is current (one compile serves every call).
    holder = {"bar": None}

    def report(t, done, succeeded):                                               # t, [N] bool, [N] bool
      if holder["bar"] is not None:
        holder["bar"].update(int(t) - holder["bar"].n)
        holder["bar"].set_postfix_str(f"{int(np.sum(done))}/{len(tids)} done, {int(np.sum(succeeded))} succeeded",
                                      refresh=False)
      if holder.get("partial") is not None:
        holder["partial"](int(t), np.asarray(done), np.asarray(succeeded))

    # The params and the prompt tokens are arguments, not closed-over constants (see Policy.policy_fn).
    run = jax.jit(lambda p, pr, r, t, i: envs.rollout(env, policy.policy_fn(prompt=pr, params=p, with_status=True),
                                                     r, t, i, chunk=policy.horizon, replan=replan,
                                                     max_steps=max_steps, film=film, progress=report))
    lowered = run.lower(policy.params, prompt, rng, tids_d, iids_d)
    hits0 = compile_cache.hits()  # around compile() alone: exactly the rollout program
    cache[key] = (lowered.compile(), holder)
    cache_hit = compile_cache.hits() > hits0
  compiled, holder = cache[key]
  compile_s = time.perf_counter() - t0
  if compile_only:
    return {"suite": suite, "compile_time_s": compile_s, "compile_cache_hit": cache_hit}
  t0 = time.perf_counter()
  from tqdm import tqdm
  # The run's metadata: the partial file's while the rollout runs, then the results' own keys.
  meta = {"benchmark": "mjx", "suite": suite, "perturbation": perturbation, "checkpoint_step": policy.step,
          "weights": policy.weights, "decoder": decoder_info(policy), "seeds": {"rng": seed},
          "device": device_name(), "date": datetime.date.today().isoformat()}
  if partial_path and jax.process_index() == 0:
    holder["partial"] = lambda t, done, succeeded: fileio.atomic_write(partial_path, json.dumps(
        partial_results(meta, env.task_names, tids, t, steps, done, succeeded), indent=1) + "\n")
  try:
    with tqdm(total=steps, desc=f"eval {suite}", unit="step", disable=not progress or jax.process_index() != 0,
              mininterval=2.0) as holder["bar"]:
      out = compiled(policy.params, prompt, rng, tids_d, iids_d)
      success = np.asarray(jax.device_get(out["success"]))                             # [N] bool
      holder["bar"].update(steps - holder["bar"].n)
  finally:
    holder["bar"] = holder["partial"] = None
  failures = np.asarray(jax.device_get(out["decode_failures"]))                        # [N] int
  wall = time.perf_counter() - t0
  from ddvla_jax.envs.suite import FAILURE_MODES, failure_names
  x0, x1, q1 = jax.device_get((out["init_xpos"], out["state"].data.xpos, out["state"].data.qpos))
  modes, miss = env.failure_modes(tids, x0, x1, q1)                                   # [N] ids, [N] m
  others = env.others_moved(tids, x0, x1)                                              # [N] bool
  joint = env.joint_fraction(tids, q1)                                                 # [N] of the threshold
  tasks = []
  for t in task_list:
    sel = tids == t
    lost, lost_others = modes[sel & ~success], others[sel & ~success]
    off = miss[sel & ~success & (modes == FAILURE_MODES.index("moved_off_target"))]
    short = joint[sel & ~success & (modes == FAILURE_MODES.index("joint_short"))]
    # success_by_init: per init state (ids 0..n-1), to check that success does not hinge on the index;
    # failure_modes: how the failed episodes ended (Env.failure_modes: the first success clause unmet),
    # failure_by_init: each episode's mode (its FAILURE_MODES name), for splits by init;
    # miss_cm_quartiles: how far the moved-off-target objects ended from their target box (a drop on the
    # way lands far, a placement just off the plate lands close);
    # joint_short_quartiles: how far the joint-short drawers and knobs got, % of their threshold (a near miss
    # ends at 90%+, a knob never turned near 0);
    # others_moved: per failure mode, the failed episodes that moved an object the task does not name
    # (an "untouched" target with the other bowl carried is a wrong pick, not a missed grasp)
    tasks.append(results_lib.task_row(t, env.task_names[t], instructions[int(np.argmax(sel))], success[sel],
                                      success_by_init=success[sel].astype(int).tolist(),
                                      decode_failures=int(failures[sel].sum()),
                                      failure_modes={m: int((lost == k).sum()) for k, m in enumerate(FAILURE_MODES)
                                                     if k > 0 or (lost == 0).any()},
                                      failure_by_init=failure_names(modes[sel], success[sel]),
                                      others_moved={m: int(((lost == k) & lost_others).sum())
                                                    for k, m in enumerate(FAILURE_MODES) if k > 0},
                                      miss_cm_quartiles=quartiles(100 * off, 2),
                                      joint_short_quartiles=quartiles(100 * short, 1)))
  result = {**meta, "tasks": tasks, "success_rate": float(success.mean()), "episodes": int(len(success)),
            # chunks the codec could not decode (FAST; executed as its fallback): always 0 for the other heads
            "decode_failures": int(failures.sum()),
            "seeds": {**meta["seeds"], "init_ids": list(range(episodes_per_task))},
            "params_digest": checkpoints.params_digest(policy.params), "num_devices": n_dev, "wall_time_s": wall,
            "compile_time_s": compile_s, "compile_cache_hit": cache_hit,
            "xla_deterministic_ops": eval_flags.deterministic_ops()}
  if decode_stats:
    result["decode_stats"] = _decode_stats(env, policy, tids, iids, instructions, seed)
  if on_results is not None:
    on_results(result)
  if partial_path and os.path.exists(partial_path):  # the complete results supersede it
    os.remove(partial_path)
  if out_dir:  # the folder is made only for what is written into it (videos, figure)
    if film:
      _write_videos(np.asarray(jax.device_get(out["frames"])), film, success,
                    np.asarray(jax.device_get(out["steps"])), instructions, tids, iids, out_dir)
    if figure and token_freq is not None:
      _write_figure(env, policy, tids, iids, instructions, token_freq, out_dir, seed)
  return result


def _write_videos(frames, film, success, steps, instructions, tids, iids, out_dir):
  """frames [T, F, V, H, W, 3] of the scored episodes `film` (batch indices) -> one video each,
  cut where the episode ended, labelled with its scored outcome, and OUT/videos.json listing them."""
  import json
  from ddvla_jax.envs import video as video_lib
  rows = []
  os.makedirs(out_dir, exist_ok=True)
  for j, i in enumerate(film):
    label = f"{instructions[i]} | {'success' if success[i] else 'failure'}"
    n = int(np.clip(steps[i], 1, frames.shape[0]))  # a finished episode's later frames are frozen copies
    clip = [video_lib.annotate(video_lib.hstack_views(f), label) for f in frames[:n, j]]
    path = video_lib.write_video(os.path.join(out_dir, f"task{int(tids[i]):02d}_init{int(iids[i]):02d}.mp4"),
                                 np.stack(clip), fps=20)
    rows.append({"file": os.path.basename(path), "task_id": int(tids[i]), "init_id": int(iids[i]),
                 "success": bool(success[i]), "steps": int(steps[i]), "frames": n})
  with open(os.path.join(out_dir, "videos.json"), "w") as f:
    json.dump(rows, f, indent=1)


def _first_observations(env, tids, iids, instructions, seed) -> Dict[str, Any]:
  """The observations at reset of episodes (tids[i], iids[i]), as `Policy.infer` takes them."""
  state = env.reset(jax.random.key(seed), jnp.asarray(tids), jnp.asarray(iids))
  return {"images": np.asarray(state.obs["images"]), "proprio": np.asarray(state.obs["proprio"]),
          "prev_action": np.zeros((len(tids), ACTION_DIM), np.float32),  # nothing executed yet
          "instruction": list(instructions)}


def _decode_stats(env, policy, tids, iids, instructions, seed) -> Optional[Dict[str, Any]]:
  """Re-masked tokens per chunk, on the first chunk of each episode (one batched `infer` with the
  trace; the rollout itself keeps no trace). None for decoders without refinement steps (AR)."""
  obs = _first_observations(env, tids, iids, instructions, seed)
  _, _, trace = policy.infer(obs, jax.random.key(seed), return_trace=True)
  if trace is None:
    return None
  per_chunk = np.asarray(trace["remasked"]).sum(axis=(0, 2))    # [T, B, L] -> [B]
  return {"remasked_per_chunk": float(per_chunk.mean()), "remasked_per_chunk_max": int(per_chunk.max()),
          "chunks": int(per_chunk.size), "tokens_per_chunk": int(np.asarray(trace["remasked"]).shape[-1]),
          "measured_on": "the first chunk of each episode"}


def _write_figure(env, policy, tids, iids, instructions, token_freq, out_dir, seed, num=3):
  from ddvla_jax import figures
  sel = np.linspace(0, len(tids) - 1, num).astype(int)
  obs = _first_observations(env, tids[sel], iids[sel], [instructions[i] for i in sel], seed)
  _, _, trace = policy.infer(obs, jax.random.key(seed), return_trace=True)
  if trace is None:  # AR decoding has no refinement steps to show
    return
  os.makedirs(out_dir, exist_ok=True)
  figures.decoding_order_figure(np.asarray(trace["tokens"]), np.asarray(trace["committed"]),
                                np.asarray(token_freq), policy.horizon, os.path.join(out_dir, "decoding_order.png"),
                                titles=obs["instruction"])


def partial_results_path(results_path: str) -> str:
  """Where the eval writing `results_path` (DIR/NAME.json) keeps its progress: DIR/NAME.partial.json."""
  return results_path[:-len(".json")] + ".partial.json" if results_path.endswith(".json") else results_path + ".partial"


def run(argv: Sequence[str]) -> Dict[str, Any]:
  """The CLI after flag parsing: evaluates each suite, writes and prints its results; returns {suite: results}."""
  from ddvla_jax import checkpoints
  from ddvla_jax.envs.tasks import SUITES
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {list(argv[1:])}")
  workdir = eval_flags.WORKDIR.value
  if not workdir:
    raise app.UsageError("--workdir=DIR is required")
  name = eval_flags.SUITE.value or DEFAULT_SUITE
  suites = SUITES if name == "all" else (name,)
  for s in suites:
    if s not in SUITES:
      raise EvalError(f"unknown suite {s!r}; known: {SUITES} or 'all'")
  task_ids = eval_flags.parse_task_ids(eval_flags.TASKS.value)
  if _COMPILE_ONLY.value:
    return _compile_only(workdir, suites, task_ids)
  policy = CheckpointPolicy(workdir, eval_flags.STEP.value, tuple(eval_flags.decode_overrides().items()),
                            eval_flags.WEIGHTS.value)()
  freq = None
  if os.path.exists(checkpoints.meta_path(workdir, "token_frequency.json")):
    freq = np.asarray(checkpoints.read_meta(workdir, "token_frequency.json"))
  out_root = eval_flags.OUT.value or os.path.join(workdir, "eval")
  results = {}
  for s in suites:
    tag = s + (f"_{_PERTURBATION.value}" if _PERTURBATION.value else "")
    out_dir, path = eval_flags.output_paths(eval_flags.OUT.value if len(suites) == 1 and eval_flags.OUT.value else
                                            os.path.join(out_root, f"{tag}_step{policy.step}"))

    def keep(r, path=path):  # written before the videos and the figure: a cut or failure there keeps it
      r["workdir"] = os.path.abspath(workdir)
      results_lib.write_results(path, r)
      print(format_table(r))
      print(f"wrote {path}", flush=True)

    results[s] = evaluate_suite(policy, s, perturbation=_PERTURBATION.value, task_ids=task_ids,
                                episodes_per_task=eval_flags.EPISODES.value, seed=eval_flags.SEED.value,
                                replan=eval_flags.REPLAN.value, max_steps=eval_flags.MAX_STEPS.value, out_dir=out_dir,
                                video=eval_flags.VIDEO.value, videos_per_task=eval_flags.VIDEOS_PER_TASK.value,
                                figure=_FIGURE.value, token_freq=freq, decode_stats=_DECODE_STATS.value,
                                on_results=keep, partial_path=partial_results_path(path))
  if len(suites) > 1:
    summary = {"suites": results, "success_rate": float(np.mean([r["success_rate"] for r in results.values()]))}
    path = results_lib.write_results(os.path.join(out_root, f"all_step{policy.step}.json"), summary)
    print(f"mean success {100 * summary['success_rate']:.1f}% -> {path}")
  return results


def _compile_only(workdir: str, suites, task_ids) -> Dict[str, Any]:
  """`--compile_only`: the rollout of each suite compiled for the stand-in policy (meta/ alone)
  into the persistent cache; prints one line per suite and returns {suite: compile info}."""
  if not os.path.exists(checkpoints.meta_path(workdir, "policy.json")):
    raise EvalError(f"--compile_only needs {checkpoints.meta_path(workdir, 'policy.json')}, which a training "
                    "run writes before its first step; start the training first")
  if not jax.config.jax_compilation_cache_dir:
    raise EvalError("--compile_only fills the persistent compile cache, which is off here "
                    "(DDVLA_COMPILE_CACHE=off); turn it on or drop --compile_only")
  policy = CheckpointPolicy(workdir, decode=tuple(eval_flags.decode_overrides().items()), stand_in=True)()
  infos = {}
  for s in suites:
    # The eval's own flags: filming, tasks, episode counts and replanning change the program
    # (filming needs an out_dir; nothing is written when compiling only).
    infos[s] = evaluate_suite(policy, s, perturbation=_PERTURBATION.value, task_ids=task_ids,
                              episodes_per_task=eval_flags.EPISODES.value, replan=eval_flags.REPLAN.value,
                              max_steps=eval_flags.MAX_STEPS.value, out_dir=workdir if eval_flags.VIDEO.value else None,
                              video=eval_flags.VIDEO.value,
                              videos_per_task=eval_flags.VIDEOS_PER_TASK.value, compile_only=True)
    print(f"compiled the {s} rollout in {infos[s]['compile_time_s']:.1f} s "
          f"({'from' if infos[s]['compile_cache_hit'] else 'into'} the compile cache {jax.config.jax_compilation_cache_dir})")
  return infos


def cli_main(argv: Sequence[str]) -> None:
  """`app.run` main: `run`, with every error as one line on stderr and exit code 2."""
  from ddvla_jax import checkpoints, compile_cache
  logging.set_verbosity(logging.WARNING)
  compile_cache.enable()  # the rollout's compile (env reset + step + policy) is the eval's largest fixed cost
  try:
    eval_flags.request_determinism()  # before anything starts a backend: XLA reads its flags once
    run(argv)
  except (EvalError, checkpoints.CheckpointError, ValueError, OSError, RuntimeError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
