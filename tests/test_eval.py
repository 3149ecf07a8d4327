"""`python -m ddvla_jax.eval` end to end from a workdir alone, determinism, bad input (in process)."""
import json
import os
import shutil

import pytest

from _fixtures import frame_count, run_module


@pytest.fixture(scope="module")
def env_vars(jax_cache_env):
  return jax_cache_env  # the session's persistent XLA cache (tests/conftest.py)


@pytest.fixture(scope="module")
def workdir(tiny_run):
  """The session's finished tiny run (tests/conftest.py; last checkpoint 16). Read only: every eval
  here writes to --out, and the broken copy is a copy."""
  return tiny_run["wd"]


EVAL_ARGS = ("--suite=spatial", "--tasks=0,3", "--episodes_per_task=2", "--max_steps=8", "--seed=3")
TIMINGS = ("wall_time_s", "compile_time_s", "date")


def test_eval_from_workdir_alone_is_valid(workdir, tmp_path, env_vars):
  from ddvla_jax.evaluation import results as results_lib
  out1 = tmp_path / "r1"
  # --nofigure: the figure costs two more compiles (env reset, traced decode); the slow test draws it.
  # --video films one episode per task inside the scored rollout (no second rollout to compile).
  p = run_module("ddvla_jax.eval", f"--workdir={workdir}", *EVAL_ARGS, f"--out={out1}", "--nofigure",
                 "--video", "--videos_per_task=1", env=env_vars)
  assert "suite spatial" in p.stdout and "all" in p.stdout
  # The batched rollout shows a bar over its control steps while it runs (8 steps here).
  assert "eval spatial" in p.stderr and "8/8" in p.stderr and "/4 done" in p.stderr, p.stderr[-1500:]
  r1 = results_lib.read_results(str(out1 / "results.json"))  # the shared schema, checked again
  assert not (out1 / "results.partial.json").exists()  # the progress file goes once the results are complete
  assert r1["benchmark"] == "mjx" and r1["perturbation"] is None
  assert r1["suite"] == "spatial" and r1["episodes"] == 4 and r1["checkpoint_step"] == 16
  assert [t["task_id"] for t in r1["tasks"]] == [0, 3]
  assert all(t["episodes"] == 2 and 0 <= t["successes"] <= 2 for t in r1["tasks"])
  # How each failure ended (Env.failure_modes): every failed episode counted once, none "succeeded".
  for t in r1["tasks"]:
    assert set(t["failure_modes"]) == {"untouched", "moved_off_target", "joint_short"}, t
    assert sum(t["failure_modes"].values()) == t["episodes"] - t["successes"], t
    assert [m == "succeeded" for m in t["failure_by_init"]] == [bool(s) for s in t["success_by_init"]], t
    moved = t["failure_modes"]["moved_off_target"]
    assert (t["miss_cm_quartiles"] is None) == (moved == 0), t
    assert moved == 0 or 0 < t["miss_cm_quartiles"][0] <= t["miss_cm_quartiles"][2], t
    short = t["failure_modes"]["joint_short"]  # spatial tasks have no joint clause: never short, no quartiles
    assert short == 0 and t["joint_short_quartiles"] is None, t
    # Of each mode's failures, those that also moved an object the task does not name.
    assert set(t["others_moved"]) == set(t["failure_modes"]), t
    assert all(0 <= t["others_moved"][m] <= t["failure_modes"][m] for m in t["others_moved"]), t
  assert "\nfailed: untouched " in p.stdout, p.stdout[-800:]  # the printed table's failure lines
  assert "\n  of which another object moved: untouched " in p.stdout, p.stdout[-800:]
  assert r1["decoder"]["steps"] == 12 and r1["decoder"]["remask"] is True
  for key in ("seeds", "device", "date", "wall_time_s", "compile_time_s", "success_rate"):
    assert key in r1
  # The results name the weights they came from (decode_ablations refuses a table of several).
  from ddvla_jax import checkpoints
  from ddvla_jax.policy import Policy
  served = Policy.from_checkpoint(workdir, weights=r1["weights"]).params
  assert r1["params_digest"] == checkpoints.params_digest(served), r1["params_digest"]
  # Each video is the scored episode: its outcome is the table's, and it stops where the episode did.
  videos = json.loads((out1 / "videos.json").read_text())
  assert [(v["task_id"], v["init_id"]) for v in videos] == [(0, 0), (3, 0)]
  by_task = {t["task_id"]: t["success_by_init"] for t in r1["tasks"]}
  for v in videos:
    assert v["success"] == bool(by_task[v["task_id"]][v["init_id"]]), v
    assert 1 <= v["frames"] == min(v["steps"], 8), v
    assert frame_count(out1 / v["file"]) == v["frames"], v  # mp4 with the [video] extra, else GIF
  # --compile_only from meta/ alone (a training run before its first step): the stand-in policy's
  # rollout is the program this eval compiled (params are arguments), so it loads from the cache
  # (which is what lets a GPU job compile the eval while it trains). Run after the eval, not before,
  # so that the test pays for no extra cold compile; a cache key is the same in either order.
  early = tmp_path / "early"
  shutil.copytree(workdir / "meta", early / "meta")
  p = run_module("ddvla_jax.eval", f"--workdir={early}", *EVAL_ARGS, f"--out={tmp_path / 'r2'}", "--nofigure",
                 "--video", "--videos_per_task=1", "--compile_only", env=env_vars)
  assert "compiled the spatial rollout" in p.stdout and "from the compile cache" in p.stdout, p.stdout[-800:]
  assert not (tmp_path / "r2").exists() and sorted(os.listdir(early)) == ["meta"]  # nothing written
  assert r1["compile_cache_hit"] in (True, False)  # the results say whether their rollout came from the cache


def test_eval_writes_its_results_before_the_videos(workdir, tmp_path, env_vars):
  """A GPU eval cut while it wrote its figure lost a finished 500-episode rollout (2026-12-22,
  benchmarks/results/mjx_spatial_small_3k_ep150_seed1_h100/): the results file now comes first, so
  a failure (or a timeout) in the videos or the figure keeps it. The rollout is the test above's
  program (same flags), loaded from the session's compile cache."""
  from ddvla_jax.evaluation import results as results_lib
  (tmp_path / "r").write_text("a file where the videos' folder would go")  # --out=DIR/r.json films into DIR/r/
  p = run_module("ddvla_jax.eval", f"--workdir={workdir}", *EVAL_ARGS, f"--out={tmp_path / 'r.json'}", "--nofigure",
                 "--video", "--videos_per_task=1", env=env_vars, check=False)
  assert p.returncode == 2, (p.stdout[-1500:], p.stderr[-3000:])
  err = p.stderr.strip().splitlines()[-1]
  assert err.startswith("error: ") and str(tmp_path / "r") in err, p.stderr[-2000:]  # one line naming the path
  r = results_lib.read_results(str(tmp_path / "r.json"))
  assert r["episodes"] == 4 and r["workdir"] == str(workdir) and f"wrote {tmp_path / 'r.json'}" in p.stdout


@pytest.mark.slow  # a rollout of its own (another length): one more compile
def test_a_killed_eval_leaves_what_it_had_finished(workdir, tmp_path, env_vars):
  """A job's time limit killed a GPU eval of the long suite at control step 400 of 520, with 72 of its 73
  finished episodes succeeded, and it wrote nothing (2026-12-24). While the rollout runs, the eval keeps
  `results.partial.json` beside its results file; SIGKILL (no handler runs) once the file exists."""
  import signal
  import subprocess
  import sys
  import time
  from _fixtures import REPO
  out = tmp_path / "cut"
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", **env_vars)
  env.pop("XLA_FLAGS", None)
  proc = subprocess.Popen([sys.executable, "-m", "ddvla_jax.eval", f"--workdir={workdir}", "--suite=spatial",
                           "--tasks=0,3", "--episodes_per_task=2", "--max_steps=2000", "--seed=3", f"--out={out}",
                           "--nofigure"], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  partial = out / "results.partial.json"
  try:
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
      if partial.exists() and json.loads(partial.read_text())["control_step"] > 0:
        break
      time.sleep(0.2)
    assert proc.poll() is None, proc.stderr.read().decode()[-3000:]  # still running: the kill is mid-rollout
    proc.send_signal(signal.SIGKILL)
  finally:
    proc.kill()
    proc.wait()
  p = json.loads(partial.read_text())
  assert p["partial"] is True and p["suite"] == "spatial" and p["checkpoint_step"] == 16 and p["max_steps"] == 2000
  assert 0 < p["control_step"] < 2000 and p["episodes"] == 4
  assert [(t["task_id"], t["episodes"]) for t in p["tasks"]] == [(0, 2), (3, 2)]
  assert all(0 <= t["successes"] <= t["done"] <= 2 for t in p["tasks"])
  lo, hi = p["success_rate_bounds"]
  assert lo == p["successes"] / 4 and hi == (p["successes"] + 4 - p["episodes_done"]) / 4
  assert not (out / "results.json").exists()


@pytest.mark.slow  # two evals (the second from the compile cache): ~40 s more than the test above
def test_eval_reruns_give_the_same_results(workdir, tmp_path, env_vars):
  from ddvla_jax.evaluation import results as results_lib
  out1, out2 = tmp_path / "r1", tmp_path / "r2"
  run_module("ddvla_jax.eval", f"--workdir={workdir}", *EVAL_ARGS, f"--out={out1}", "--nofigure", env=env_vars)
  r1 = results_lib.read_results(str(out1 / "results.json"))
  # The same seed again gives the same results. The rerun loads its compiled rollout from the
  # persistent compilation cache the first run wrote (measured: 25 s instead of a 155 s compile).
  run_module("ddvla_jax.eval", f"--workdir={workdir}", *EVAL_ARGS, f"--out={out2}", "--nofigure", env=env_vars)
  r2 = results_lib.read_results(str(out2 / "results.json"))
  strip = lambda r: {k: v for k, v in r.items() if k not in TIMINGS}
  assert strip(r2) == strip(r1)


@pytest.mark.slow
def test_decoder_flags_reach_the_results_and_the_figure(workdir, tmp_path, env_vars):
  out = tmp_path / "r"
  run_module("ddvla_jax.eval", f"--workdir={workdir}", "--suite=goal", "--tasks=1", "--episodes_per_task=1",
             "--max_steps=4", "--steps=2", "--noremask", "--ranking=random", f"--out={out}/seed0.json",
             env=env_vars)
  r = json.loads((out / "seed0.json").read_text())
  assert r["decoder"]["steps"] == 2 and r["decoder"]["remask"] is False and r["decoder"]["ranking"] == "random"
  # --out=FILE.json: the figure goes to FILE's own folder, so seeds written side by side keep theirs
  assert (out / "seed0" / "decoding_order.png").stat().st_size > 1000
  assert not (out / "decoding_order.png").exists()


@pytest.mark.slow
def test_remask_scope_and_decode_stats_reach_the_results(workdir, tmp_path, env_vars):
  out = tmp_path / "r.json"
  run_module("ddvla_jax.eval", f"--workdir={workdir}", "--suite=goal", "--tasks=0,1", "--episodes_per_task=2",
             "--max_steps=4", "--remask", "--remask_scope=kept", "--eta_max=1", "--decode_stats", "--nofigure",
             f"--out={out}", env=env_vars)
  r = json.loads(out.read_text())
  assert r["decoder"]["remask_scope"] == "kept"
  stats = r["decode_stats"]
  # eta_max = 1 re-opens every kept token whose max_k p < eta_k: an untrained-ish tiny model has many
  assert stats["chunks"] == 4 and 0 < stats["remasked_per_chunk"] <= stats["remasked_per_chunk_max"]


def _cli_error(capsys, *args):
  """Runs the eval CLI in process (as `python -m ddvla_jax.eval` would, minus the process start);
  returns its stderr, asserting exit code 2."""
  from absl import flags
  from ddvla_jax import eval as eval_cli
  from ddvla_jax.evaluation import flags as eval_flags
  try:
    eval_flags.parse(["eval", *args])
    with pytest.raises(SystemExit) as info:
      eval_cli.main(["eval"])
  finally:
    flags.FLAGS.unparse_flags()
  assert info.value.code == 2
  err = capsys.readouterr().err
  assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
  return err


def test_eval_bad_input(workdir, tmp_path, capsys):
  # Small runs, so a case that should fail but loads fine ends in seconds, not a 500-episode eval.
  small = ("--tasks=0", "--episodes_per_task=1", "--max_steps=2", "--nofigure", f"--out={tmp_path / 'out'}")
  empty = tmp_path / "empty"
  empty.mkdir()
  assert "not a ddvla_jax training workdir" in _cli_error(capsys, f"--workdir={empty}", "--suite=spatial", *small)
  assert "unknown suite 'kitchen'" in _cli_error(capsys, f"--workdir={workdir}", "--suite=kitchen", *small)
  err = _cli_error(capsys, f"--workdir={workdir}", "--suite=spatial", "--perturbation=rainbow", *small)
  assert "unknown perturbation 'rainbow'" in err
  assert "--tasks=abc" in _cli_error(capsys, f"--workdir={workdir}", "--tasks=abc")
  # No checkpoints at all (a broken meta/ is Policy.from_checkpoint's to report: tests/test_faults.py).
  broken = tmp_path / "broken"
  shutil.copytree(workdir, broken)
  shutil.rmtree(broken / "checkpoints")
  assert "checkpoints" in _cli_error(capsys, f"--workdir={broken}", "--suite=spatial", *small)
  # --compile_only needs meta/ (written at a training run's start) and the persistent cache it fills.
  err = _cli_error(capsys, f"--workdir={empty}", "--suite=spatial", "--compile_only", *small)
  assert "--compile_only needs" in err and "policy.json" in err, err
  import jax
  assert not jax.config.jax_compilation_cache_dir  # tests run with DDVLA_COMPILE_CACHE=off (conftest.py)
  assert "persistent compile cache" in _cli_error(capsys, f"--workdir={workdir}", "--compile_only", *small)


def test_episode_batch_is_the_eval_layout_and_names_bad_input():
  # The one home of the batch layout that grasp_trace reruns: task-major, init ids 0..n-1 per task.
  import types
  import numpy as np
  from ddvla_jax.evaluation.mjx import episode_batch
  from ddvla_jax.evaluation.results import EvalError
  policy = types.SimpleNamespace(source_image_size=None, image_size=32)
  env, tasks, tids, iids, max_steps = episode_batch(policy, "spatial", task_ids=[3, 1], episodes_per_task=2)
  assert tasks == [3, 1] and tids.tolist() == [3, 3, 1, 1] and iids.tolist() == [0, 1, 0, 1]
  assert max_steps == int(np.max(env.max_steps(tids))) and env.image_size == 32
  assert episode_batch(policy, "spatial", task_ids=[0], episodes_per_task=1, max_steps=7)[4] == 7
  with pytest.raises(EvalError, match=r"task ids \[10\] are out of range for suite 'spatial'"):
    episode_batch(policy, "spatial", task_ids=[10])
  with pytest.raises(EvalError, match=r"episodes_per_task must be in \[1, 50\]; got 51"):
    episode_batch(policy, "spatial", episodes_per_task=51)
  with pytest.raises(EvalError, match="bogus"):
    episode_batch(policy, "bogus")
