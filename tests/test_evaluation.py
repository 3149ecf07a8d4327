"""The evaluation package on fakes: results writer, table, shared flags, LIBERO workers that die,
resume from a partial results file, the policy-server path, the mp4 fallback.

LIBERO itself (~1 s per env step on CPU) is replaced by `_libero_fakes.FakeEnvFactory`,
which spawned workers build like the real env.
"""
import json
import os

import numpy as np
import pytest

from _libero_fakes import FakeEnvFactory, FakeTaskEnv
from ddvla_jax.envs import libero_episodes as episodes_lib
from ddvla_jax.envs.libero_episodes import Protocol
from ddvla_jax.evaluation import libero as ev
from ddvla_jax.evaluation import policies
from ddvla_jax.evaluation import results as results_lib
from ddvla_jax.evaluation.results import EvalError
from ddvla_jax.evaluation.table import format_table

FAKE = dict(num_tasks=3, num_init_states=5, progress=False)


def _strip(results):
  """Episode outcomes without timings (what must not depend on workers, resume or transport)."""
  return [{k: v for k, v in e.items() if k != "time_s"} for e in results["episode_results"]]


def _run(out_dir=None, workers=1, factory=FakeEnvFactory(max_steps=6, success_at=3), seed=0, policy=None, **kw):
  policy = policy or policies.RandomPolicyFactory(image_size=8, num_views=2, horizon=2)
  return ev.evaluate(policy, "libero_spatial", tasks=[0, 1], episodes_per_task=2, workers=workers,
                     results_path=None if out_dir is None else str(out_dir / "results.json"),
                     protocol=Protocol("libero_spatial", seed=seed),
                     env_factory=factory, **FAKE, **kw)


# ---------------------------------------------------------------- results and table
def test_results_are_validated_on_write(tmp_path):
  r = _run()
  assert [t["successes"] for t in r["tasks"]] == [2, 2] and r["complete"] is True
  path = str(tmp_path / "r.json")
  results_lib.write_results(path, r)
  assert results_lib.read_results(path) == json.loads(json.dumps(r))
  bad = dict(r, episodes=99)
  with pytest.raises(EvalError, match="tasks sum"):
    results_lib.write_results(path, bad)
  assert json.loads(open(path).read())["episodes"] == 4  # the old file is untouched
  with pytest.raises(EvalError, match="suite b: results lack keys"):
    results_lib.write_results(path, {"suites": {"a": r, "b": {}}, "success_rate": 1.0})
  with pytest.raises(EvalError, match="benchmark"):
    results_lib.validate_results(dict(r, benchmark="robot"))
  (tmp_path / "junk.json").write_text("{")
  with pytest.raises(EvalError, match="not a JSON results file"):
    results_lib.read_results(str(tmp_path / "junk.json"))


def test_each_results_file_gets_its_own_artifact_folder(tmp_path):
  from ddvla_jax.evaluation import flags as eval_flags
  d = str(tmp_path)
  assert eval_flags.output_paths(d) == (d, os.path.join(d, "results.json"))
  # seed0.json and seed1.json side by side (experiments/decode_ablations.py) must not share a figure
  a, b = (eval_flags.output_paths(os.path.join(d, f"seed{i}.json")) for i in (0, 1))
  assert a == (os.path.join(d, "seed0"), os.path.join(d, "seed0.json"))
  assert a[0] != b[0]


def test_one_table_for_both_benchmarks():
  r = _run()
  text = format_table(r)
  assert text.splitlines()[0].startswith("suite libero_spatial  step None")
  assert "   0    2/2     do task 0" in text and text.splitlines()[-1].startswith(" all   100.0%  (4 episodes")
  mjx_like = dict(r, benchmark="mjx", suite="goal", perturbation="lang+vision", complete=None)
  assert format_table(mjx_like).startswith("suite goal / lang+vision  step None")
  assert "(incomplete)" in format_table(dict(r, complete=False))
  assert "  step None  EMA params  " in format_table(dict(r, weights="ema")).splitlines()[0]
  assert "EMA" not in format_table(dict(r, weights="params")).splitlines()[0]
  # MJX rows say how their failures ended: one summed line after the total.
  modes = [{"untouched": 1, "moved_off_target": 0, "joint_short": 2}, {"untouched": 3, "moved_off_target": 1,
                                                                       "joint_short": 0}]
  rows = [dict(t, failure_modes=m) for t, m in zip(r["tasks"], modes)]
  assert format_table(dict(mjx_like, tasks=rows)).splitlines()[-1] == \
      "failed: untouched 4, moved off target 1, joint short 2"


def test_both_clis_and_train_share_one_flag_set():
  """Importing every entry point into one process defines each flag once (no DuplicateFlagError)."""
  import ddvla_jax.eval  # noqa: F401
  import ddvla_jax.eval_libero  # noqa: F401
  import ddvla_jax.train  # noqa: F401
  from absl import flags
  for name in ("workdir", "step", "suite", "tasks", "seed", "steps", "remask", "decode", "replan", "out",
               "perturbation", "workers", "policy_server"):
    assert name in flags.FLAGS, name
  assert "variant" not in flags.FLAGS and "open_loop_steps" not in flags.FLAGS


# ---------------------------------------------------------------- workers, deaths, resume
def test_dead_worker_is_named_finished_episodes_are_written_and_a_rerun_resumes(tmp_path, capsys):
  out = tmp_path / "out"
  reference = _run()
  killer = FakeEnvFactory(max_steps=6, success_at=3, kill_at=(1, 0), kill_marker=str(tmp_path / "killed"))
  with pytest.raises(ev.IncompleteRun) as info:
    _run(out, workers=2, factory=killer)
  msg = str(info.value)
  assert "LIBERO worker(s) died: worker" in msg and "exit code -9 (SIGKILL)" in msg and "pid " in msg
  assert "1 of 4 episodes missing (first: task 1 init state 0)" in msg and "rerun the same command" in msg
  err = capsys.readouterr().err
  assert "died with exit code -9 (SIGKILL) while running libero_spatial task 1 init states [0]" in err
  partial = results_lib.read_results(str(out / "results.json"))
  assert partial["complete"] is False and partial["missing"] == [[1, 0]] and partial["episodes"] == 3
  # The rerun runs only the missing episode, and the results equal an uninterrupted run's.
  resumed = _run(out, factory=killer)
  assert "resuming" in capsys.readouterr().out
  assert resumed["complete"] is True and resumed["missing"] == []
  assert _strip(resumed) == _strip(reference)
  assert results_lib.read_results(str(out / "results.json"))["episodes"] == 4
  # Nothing left: a third run runs nothing and keeps the file's results.
  again = _run(out, factory=FakeEnvFactory(max_steps=1))  # would fail every episode if it ran any
  assert _strip(again) == _strip(reference)


def test_resume_refuses_another_runs_file(tmp_path):
  out = tmp_path / "out"
  _run(out)
  with pytest.raises(EvalError, match=r"another run \(protocol seed=0 there, 1 now\)"):
    _run(out, seed=1)
  before = (out / "results.json").read_text()
  with pytest.raises(EvalError, match=r"another policy \(decoder="):  # checked before any new episode runs
    ev.evaluate(_ArPolicy(image_size=8, num_views=2, horizon=2), "libero_spatial", tasks=[0, 1],
                episodes_per_task=3, results_path=str(out / "results.json"), env_factory=FakeEnvFactory(), **FAKE)
  assert (out / "results.json").read_text() == before


class _ArPolicy(policies.RandomPolicy):
  def info(self):
    return dict(super().info(), decoder={"decoder": "ar"})


def test_worker_exception_is_one_line(tmp_path, capsys):
  with pytest.raises(RuntimeError, match=r"LIBERO worker \d \(pid \d+\) failed: ValueError: obs\['images'\]"):
    _run(tmp_path / "o", workers=2, factory=FakeEnvFactory(image_size=4))
  assert "Traceback" in capsys.readouterr().err  # the worker's whole traceback, for the curious


# ---------------------------------------------------------------- policy server
@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
  from ddvla_jax.policy import Policy
  from ddvla_jax.serving.demo import write_random_workdir
  wd = str(tmp_path_factory.mktemp("eval_wd"))
  write_random_workdir(wd, "tiny", step=3, instructions=["do task 0", "do task 1", "do task 2"], decode_steps=2,
                       horizon=2)
  return Policy.from_checkpoint(wd)


def test_server_and_local_policy_give_the_same_episode(tiny_policy, tmp_path):
  local = policies.LocalPolicy(tiny_policy)
  server, address = policies.serve_in_thread(tiny_policy, max_batch=1)  # one bucket: one compile
  try:
    remote = policies.ServerPolicy(address)
    assert (remote.image_size, remote.num_views, remote.horizon) == (local.image_size, local.num_views, 2)
    assert remote.info()["checkpoint_step"] == 3 and remote.info()["decoder"]["steps"] == 2
    obs = FakeTaskEnv(size=local.image_size).reset(0)
    obs = dict(obs, proprio=np.linspace(-1, 1, 8, dtype=np.float32), instruction="do task 1")
    for seed in (0, episodes_lib.query_seed(0, 1, 2, 3)):
      np.testing.assert_array_equal(remote.act(obs, seed), local.act(obs, seed))
    with pytest.raises(ValueError, match="images"):
      remote.act(dict(obs, images=obs["images"][:1]), 0)
    remote.close()
    # Spawned workers as clients of this server (policy_in_main's path) = the in-process run.
    env = FakeEnvFactory(max_steps=5)
    via_server = ev.evaluate(policies.ServerPolicyFactory(address), "libero_spatial", tasks=[0, 1],
                             episodes_per_task=1, workers=2, env_factory=env, **FAKE)
  finally:
    server.stop_thread()
  in_process = ev.evaluate(tiny_policy, "libero_spatial", tasks=[0, 1], episodes_per_task=1, env_factory=env, **FAKE)
  assert _strip(via_server) == _strip(in_process)
  assert via_server["device"].count("policy server 127.0.0.1:") == 1 and via_server["checkpoint_step"] == 3
  with pytest.raises(EvalError, match="cannot connect"):
    policies.ServerPolicy(address, timeout_s=5)


# ---------------------------------------------------------------- videos
def test_mp4_falls_back_to_gif_with_one_note(tmp_path, monkeypatch, capsys):
  from ddvla_jax.envs import video
  monkeypatch.setattr(video, "mp4_available", lambda: False)
  monkeypatch.setattr(video, "_NOTED_NO_MP4", [])
  frames = np.zeros((3, 2, 8, 8, 3), np.uint8)
  paths = [episodes_lib.write_episode_video(str(tmp_path / f"ep{i}.mp4"), frames, "do it", True) for i in range(2)]
  assert [os.path.basename(p) for p in paths] == ["ep0.gif", "ep1.gif"] and all(os.path.exists(p) for p in paths)
  notes = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
  assert len(notes) == 1 and "no ffmpeg backend" in notes[0] and "pip install imageio-ffmpeg" in notes[0]


# ---------------------------------------------------------------- reproducible GPU evals
def test_xla_flag_default_is_added_once_and_never_overrides_the_users(monkeypatch):
  from ddvla_jax import _xla_flags
  monkeypatch.setenv("XLA_FLAGS", "--xla_foo=1")
  monkeypatch.setattr(_xla_flags, "_backends_started", lambda: False)
  assert _xla_flags.set_default("xla_gpu_deterministic_ops", "true") == "true"
  assert os.environ["XLA_FLAGS"] == "--xla_foo=1 --xla_gpu_deterministic_ops=true"
  assert _xla_flags.set_default("xla_gpu_deterministic_ops", "true") == "true"  # idempotent
  assert os.environ["XLA_FLAGS"].count("deterministic") == 1
  assert _xla_flags.value("xla_gpu_deterministic_ops") == "true"
  monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")  # the user's choice wins
  assert _xla_flags.set_default("xla_gpu_deterministic_ops", "true") == "false"
  assert os.environ["XLA_FLAGS"] == "--xla_gpu_deterministic_ops=false"
  monkeypatch.delenv("XLA_FLAGS")
  assert _xla_flags.value("xla_gpu_deterministic_ops") is None


def test_xla_flag_default_refuses_a_started_backend(monkeypatch):
  # XLA reads XLA_FLAGS once, when the first backend starts: a flag set later would be silently ignored.
  from ddvla_jax import _xla_flags
  monkeypatch.setenv("XLA_FLAGS", "")
  monkeypatch.setattr(_xla_flags, "_backends_started", lambda: True)
  with pytest.raises(RuntimeError, match="xla_gpu_deterministic_ops.*after"):
    _xla_flags.set_default("xla_gpu_deterministic_ops", "true")
  assert os.environ["XLA_FLAGS"] == ""


@pytest.mark.parametrize("cli", ["mjx", "libero"])
@pytest.mark.parametrize("deterministic", [True, False])
def test_eval_clis_ask_xla_for_deterministic_gpu_ops_before_running(cli, deterministic, monkeypatch):
  # Measured on an H100 (benchmarks/results/mjx_spatial_small_3k_ep150_seed1_h100/deterministic/):
  # without the flag two evals of one checkpoint differed in 80 of 500 episodes; with it, in none.
  import importlib
  import types
  from ddvla_jax import _xla_flags
  from ddvla_jax.evaluation import flags as eval_flags
  mod = importlib.import_module(f"ddvla_jax.evaluation.{cli}")
  seen = {}
  monkeypatch.setenv("XLA_FLAGS", "")
  monkeypatch.setattr(_xla_flags, "_backends_started", lambda: False)
  monkeypatch.setattr(mod, "run", lambda argv: seen.setdefault("flags", os.environ["XLA_FLAGS"]))
  monkeypatch.setattr(eval_flags, "DETERMINISTIC", types.SimpleNamespace(value=deterministic))  # as parsed
  mod.cli_main(["eval"])
  assert ("--xla_gpu_deterministic_ops=true" in seen["flags"]) == deterministic, seen


def test_a_late_determinism_request_warns_and_records_false(monkeypatch, capsys):
  # An in-process caller that started jax before the eval CLI: the flag would be ignored, so it is
  # not set, a warning says so, and the results would record False.
  import types
  from ddvla_jax import _xla_flags
  from ddvla_jax.evaluation import flags as eval_flags
  monkeypatch.setenv("XLA_FLAGS", "")
  monkeypatch.setattr(_xla_flags, "_backends_started", lambda: True)
  monkeypatch.setattr(eval_flags, "DETERMINISTIC", types.SimpleNamespace(value=True))
  import jax
  for backend, warned in (("cpu", False), ("gpu", True)):  # CPU evals reproduce anyway: no warning there
    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    assert eval_flags.request_determinism() is False
    assert os.environ["XLA_FLAGS"] == "" and eval_flags.deterministic_ops() is False
    err = capsys.readouterr().err
    assert err.startswith("warning: --xla_gpu_deterministic_ops=true asked for after jax started") == warned, err
    assert ("not deterministic" in err) == warned, err



def test_libero_results_record_whether_gpu_ops_were_deterministic(monkeypatch):
  for flags, expected in (("", False), ("--xla_gpu_deterministic_ops=true", True)):
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert _run()["xla_deterministic_ops"] is expected


# ---------------------------------------------------------------- an MJX eval that is cut keeps what it had

def test_the_rollout_reports_which_episodes_have_finished():
  """`progress` gets per-episode flags at every policy query: episode 0 ends after 3 steps, episode 1
  runs on; 2-step chunks are planned at steps 0, 2, 4."""
  import jax
  import jax.numpy as jnp
  from _fixtures import fake_rollout_env
  from ddvla_jax.envs import suite as suite_lib
  env = fake_rollout_env(done_after=[3, 100])
  calls = []
  suite_lib.rollout(env, lambda obs, keys: jnp.zeros((2, 2, 7)), jax.random.key(0), np.array([0, 1]),
                    np.array([0, 0]), chunk=2, max_steps=6,
                    progress=lambda t, d, s: calls.append((int(t), np.asarray(d).tolist(), np.asarray(s).tolist())))
  jax.effects_barrier()
  assert sorted(calls) == [(0, [False, False], [False, False]), (2, [False, False], [False, False]),
                           (4, [True, False], [False, False])], calls


def test_partial_results_count_per_task_and_bound_the_rate(tmp_path):
  """A GPU eval of the long suite killed at control step 400 of 520 had 72 of 73 finished episodes
  succeeded and wrote nothing (2026-12-24, benchmarks/results/mjx_long_small_3k_seed0_h200_cut/)."""
  from ddvla_jax.evaluation import mjx as ev_mjx
  tids = np.array([0, 0, 0, 2, 2, 2])
  done = np.array([1, 1, 0, 1, 0, 0], bool)
  success = np.array([1, 0, 0, 1, 0, 0], bool)
  p = ev_mjx.partial_results({"suite": "long", "checkpoint_step": 2500}, ["a", "b", "c"], tids, 400, 520, done, success)
  assert p["partial"] is True and p["suite"] == "long" and p["checkpoint_step"] == 2500
  assert (p["control_step"], p["max_steps"], p["episodes"], p["episodes_done"], p["successes"]) == (400, 520, 6, 3, 2)
  assert p["success_rate_bounds"] == [2 / 6, 5 / 6]  # the 3 running episodes may still succeed
  assert p["tasks"] == [{"task_id": 0, "name": "a", "episodes": 3, "done": 2, "successes": 1},
                        {"task_id": 2, "name": "c", "episodes": 3, "done": 1, "successes": 1}]
  with pytest.raises(EvalError, match="lack keys"):  # never mistaken for a results file
    results_lib.validate(p)
  assert ev_mjx.partial_results_path(str(tmp_path / "r.json")) == str(tmp_path / "r.partial.json")
  assert ev_mjx.partial_results_path(str(tmp_path / "eval" / "results.json")).endswith("eval/results.partial.json")


def test_quartiles_rounds_and_returns_none_without_values():
  from ddvla_jax.evaluation.table import quartiles
  assert quartiles([]) is None and quartiles(np.zeros((0, 3))) is None
  assert quartiles([1.0, 2.0, 3.0, 4.0, 5.0]) == [2.0, 3.0, 4.0]
  assert quartiles([0.123, 0.456, 0.789], 1) == [0.3, 0.5, 0.6]
