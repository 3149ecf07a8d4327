"""Demo-generation front matter that needs no MJX compile: suite specs, quiet import."""
import os
import subprocess
import sys

import numpy as np
import pytest

from _fixtures import REPO


def test_suite_specs():
  from ddvla_jax.envs.generate import suite_names
  assert suite_names("spatial") == ("spatial",)
  assert suite_names("goal,long") == ("goal", "long")
  assert suite_names("all") == ("spatial", "object", "goal", "long")
  with pytest.raises(ValueError, match=r"unknown suite\(s\) \['kitchen'\]"):
    suite_names("spatial,kitchen")


def test_mjx_import_prints_no_optional_backend_noise():
  """MJX prints 'Failed to import warp' twice when Warp is absent; users never see it."""
  out = subprocess.run([sys.executable, "-c", "import ddvla_jax.envs.suite"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr
  assert "warp" not in (out.stdout + out.stderr).lower()


def test_train_refuses_an_unknown_suite(tmp_path):
  sys.path.insert(0, str(REPO))
  from configs import mjx
  from ddvla_jax import train as train_lib
  cfg = mjx.get_config("tiny")
  cfg.data.suite = "spatial,kitchen"
  with pytest.raises(train_lib.TrainingError, match="data.suite='spatial,kitchen'"):
    train_lib.resolve_data(cfg)


def _fake_episodes(calls):
  """A stand-in generator whose output differs per call, as MJX demos regenerated on a GPU do
  (its float reductions are not bitwise reproducible, so the trajectories drift)."""
  import numpy as np

  def gen(suite, episodes_per_task, rng_seed, image_size, progress=False, action_noise=0.0, noise_burst=0):
    calls.append(suite if not action_noise else (suite, action_noise) if not noise_burst
                 else (suite, action_noise, noise_burst))
    rng = np.random.default_rng(len(calls))
    return [{"image": rng.integers(0, 255, (3, 4, 4, 3), np.uint8),
             "wrist_image": rng.integers(0, 255, (3, 4, 4, 3), np.uint8),
             "state": rng.normal(size=(3, 8)).astype(np.float32),
             "action": rng.normal(size=(3, 7)).astype(np.float32),
             "language_instruction": f"task {i}"} for i in range(2)]
  return gen


def test_in_memory_demos_are_generated_once_and_reused(tmp_path, monkeypatch):
  """A run resumed with data.in_memory must see the demos the first start trained on: they are
  kept on disk, not regenerated (a regenerated GPU set differs and the resume is refused)."""
  import numpy as np
  sys.path.insert(0, str(REPO))
  from configs import mjx
  from ddvla_jax import train as train_lib
  from ddvla_jax.envs import generate
  calls = []
  monkeypatch.setattr(generate, "generate_episodes", _fake_episodes(calls))
  cfg = mjx.get_config("tiny")
  cfg.data.suite, cfg.data.in_memory, cfg.data.cache_dir = "goal", True, str(tmp_path / "demos")
  first = train_lib.resolve_data(cfg)
  again = train_lib.resolve_data(cfg)
  assert len(calls) == 1 and len(again) == len(first) == 2
  for a, b in zip(first, again):
    assert a.keys() == b.keys() and a["language_instruction"] == b["language_instruction"]
    for k in ("image", "wrist_image", "state", "action"):
      np.testing.assert_array_equal(a[k], b[k])
      assert a[k].dtype == b[k].dtype
  # A cache cut mid-write (no COMPLETE marker) is not trusted: the demos are made again.
  marker, = tmp_path.glob("demos/*/COMPLETE")
  marker.unlink()
  train_lib.resolve_data(cfg)
  assert len(calls) == 2


def test_a_joint_runs_demos_are_cached_per_suite(tmp_path, monkeypatch):
  """data.suite=all: each suite's demos get their own cache, concatenated in the spec's order, so a job
  cut after some suites keeps them and the next job makes only the rest."""
  sys.path.insert(0, str(REPO))
  from configs import mjx
  from ddvla_jax import train as train_lib
  from ddvla_jax.envs import generate
  calls = []
  fake = _fake_episodes(calls)

  cut = {"long"}

  def cut_at_long(suite, *a, **k):  # the first job's limit strikes while the long suite is made
    if suite in cut:
      cut.discard(suite)
      raise KeyboardInterrupt("the job's time limit")
    return [dict(ep, language_instruction=f"{suite} {ep['language_instruction']}") for ep in fake(suite, *a, **k)]
  monkeypatch.setattr(generate, "generate_episodes", cut_at_long)
  cfg = mjx.get_config("tiny")
  cfg.data.suite, cfg.data.in_memory, cfg.data.cache_dir = "all", True, str(tmp_path / "demos")
  with pytest.raises(KeyboardInterrupt):
    train_lib.resolve_data(cfg)
  assert calls == ["spatial", "object", "goal"]
  eps = train_lib.resolve_data(cfg)                                  # the next job: only long is made
  assert calls == ["spatial", "object", "goal", "long"]
  assert [e["language_instruction"].split()[0] for e in eps] == [s for s in generate.suite_names("all")
                                                                 for _ in range(2)]
  again = train_lib.resolve_data(cfg)
  assert len(calls) == 4 and all(np.array_equal(a["image"], b["image"]) for a, b in zip(eps, again))
  px = cfg.data.render_size
  assert sorted(p.name for p in (tmp_path / "demos").iterdir() if p.is_dir()) == sorted(
      f"{s}_ep2_px{px}_s1_npz" for s in generate.suite_names("all"))
  assert train_lib._demo_cache_dirs(cfg, 1) == [str(tmp_path / "demos" / f"{s}_ep2_px{px}_s1_npz")
                                                for s in generate.suite_names("all")]


@pytest.mark.parametrize("in_memory", [True, False])
def test_a_demo_cache_made_by_other_code_is_named_when_read(tmp_path, monkeypatch, capsys, in_memory):
  """Both demo caches record the generator's digest (its modules' source, jax and mujoco versions); a
  cache read by a tree with another digest, or one from before the record existed, gets one warning
  that names it and says how to make the demos again. The same tree reads its own cache silently."""
  sys.path.insert(0, str(REPO))
  import json
  from configs import mjx
  from ddvla_jax import train as train_lib
  from ddvla_jax.envs import generate
  calls = []
  monkeypatch.setattr(generate, "generate_episodes", _fake_episodes(calls))
  cfg = mjx.get_config("tiny")
  cfg.data.suite, cfg.data.in_memory, cfg.data.cache_dir = "goal", in_memory, str(tmp_path / "demos")
  cfg.data.render_size = 4  # the stand-in's frames
  train_lib.resolve_data(cfg)
  cache, = [p for p in (tmp_path / "demos").iterdir() if p.is_dir()]
  assert json.loads((cache / "generator.json").read_text()) == generate.generator_info()
  capsys.readouterr()
  train_lib.resolve_data(cfg)
  assert "demo cache" not in capsys.readouterr().out and len(calls) == 1
  made = dict(generate.generator_info(), digest="0123456789abcdef")
  (cache / "generator.json").write_text(json.dumps(made))
  train_lib.resolve_data(cfg)
  out = capsys.readouterr().out
  assert f"warning: the demo cache {cache} was made by other demo code (generator 0123456789abcdef" in out, out
  assert f"this tree: {generate.generator_info()['digest']}" in out and "delete it to make them again" in out
  (cache / "generator.json").unlink()
  train_lib.resolve_data(cfg)
  assert "made by an older tree that did not record its generator" in capsys.readouterr().out
  assert len(calls) == 1  # warned, not made again


def test_the_generator_digest_covers_its_modules_source(monkeypatch):
  from ddvla_jax.envs import generate
  a = generate.generator_info()
  assert len(a["digest"]) == 16 and a == generate.generator_info()
  monkeypatch.setattr(generate, "GENERATOR_MODULES", tuple(m for m in generate.GENERATOR_MODULES if m != "expert"))
  assert generate.generator_info()["digest"] != a["digest"]


def test_noisy_demos_are_asked_for_and_cached_apart_from_the_clean_ones(tmp_path, monkeypatch):
  """data.action_noise reaches the generator, and its demos get their own cache: a run with
  DART demos must never read (or be read as) the clean set of the same suite and seed."""
  sys.path.insert(0, str(REPO))
  from configs import mjx
  from ddvla_jax import train as train_lib
  from ddvla_jax.envs import generate
  calls = []
  monkeypatch.setattr(generate, "generate_episodes", _fake_episodes(calls))
  cfg = mjx.get_config("tiny")
  cfg.data.suite, cfg.data.in_memory, cfg.data.cache_dir = "goal", True, str(tmp_path / "demos")
  train_lib.resolve_data(cfg)
  cfg.data.action_noise = 0.2
  train_lib.resolve_data(cfg)
  train_lib.resolve_data(cfg)
  assert calls == ["goal", ("goal", 0.2)]
  px = cfg.data.render_size
  assert sorted(p.name for p in (tmp_path / "demos").iterdir() if p.is_dir()) == [
      f"goal_ep2_px{px}_s1_an0.2_npz", f"goal_ep2_px{px}_s1_npz"]
  cfg.data.action_noise = 1.5
  with pytest.raises(train_lib.TrainingError, match=r"data.action_noise=1.5: .* must be in \[0, 1\]"):
    train_lib.resolve_data(cfg)
  cfg.data.action_noise, cfg.data.noise_burst = 0.2, 4       # pushes: a third cache, the burst asked for
  train_lib.resolve_data(cfg)
  assert calls[-1] == ("goal", 0.2, 4)
  assert (tmp_path / "demos" / f"goal_ep2_px{px}_s1_an0.2_b4_npz" / "COMPLETE").exists()
  cfg.data.noise_burst = -1
  with pytest.raises(train_lib.TrainingError, match=r"data.noise_burst=-1: must be a whole number"):
    train_lib.resolve_data(cfg)
  cfg.data.noise_burst, cfg.data.in_memory = 4, False  # the RLDS layout cannot keep the per-step noise flags
  with pytest.raises(train_lib.TrainingError, match=r"data.noise_burst needs data.in_memory=True"):
    train_lib.resolve_data(cfg)


def _integrating_env(B):
  """A stand-in env whose qpos integrates the executed actions, and an expert that always acts
  `label`: the executed noise is the per-step qpos change minus the label."""
  import jax
  import jax.numpy as jnp
  from types import SimpleNamespace

  @jax.tree_util.register_dataclass
  @__import__("dataclasses").dataclass
  class State:
    qpos: jax.Array
    done: jax.Array
    success: jax.Array

    @property
    def data(self):
      return SimpleNamespace(qpos=self.qpos)

    @property
    def obs(self):
      return {"images": jnp.zeros((B, 1, 1, 1, 3), jnp.uint8), "proprio": self.qpos[:, :8]}

  env = SimpleNamespace(reset=lambda key, t, i: State(jnp.zeros((B, 8)), jnp.zeros(B, bool), jnp.zeros(B, bool)),
                        step=lambda s, a: State(s.qpos.at[:, :7].add(a), s.done, s.success),
                        ridx=SimpleNamespace(arm_qadr=jnp.arange(7)))
  label = jnp.asarray([0.1, -0.2, 0.3, 0.0, 0.05, -0.05, 1.0], jnp.float32)
  expert = SimpleNamespace(tables=None, init=lambda s: None,
                           _act=lambda s, es, tab: (jnp.broadcast_to(label, (B, 7)), es))
  return env, expert, np.asarray(label)


def _executed_noise(final, traj, label):
  executed = np.diff(np.concatenate([np.asarray(traj["joint_state"]), np.asarray(final.qpos[None, :, :7])]), axis=0)
  return executed - label                                                                      # [T, B, 7]


def test_expert_noise_moves_the_executed_actions_and_leaves_the_recorded_labels_clean():
  """DART: the env steps with the expert's action plus noise on the six arm dims (the gripper
  untouched), while the recorded `actions` are the expert's own; noise 0 executes them exactly."""
  from ddvla_jax.envs import expert as expert_lib
  B, T = 64, 50
  env, expert, label = _integrating_env(B)
  tids, iids = np.zeros(B, np.int32), np.arange(B, dtype=np.int32)
  final, traj = expert_lib.run_expert(env, tids, iids, max_steps=T, record=True, expert=expert,
                                      action_noise=0.2, noise_seed=5)
  np.testing.assert_array_equal(np.asarray(traj["actions"]), np.broadcast_to(label, (T, B, 7)))
  noise = _executed_noise(final, traj, label)
  np.testing.assert_allclose(noise[..., 6], 0.0, atol=1e-6)
  assert 0.18 < noise[..., :6].std() < 0.22 and abs(noise[..., :6].mean()) < 0.02
  assert np.abs(np.corrcoef(noise[1:, :, 0].ravel(), noise[:-1, :, 0].ravel())[0, 1]) < 0.1  # fresh each step
  assert np.asarray(traj["noised"]).all()
  final0, traj0 = expert_lib.run_expert(env, tids, iids, max_steps=T, record=True, expert=expert, action_noise=0.0)
  np.testing.assert_allclose(np.asarray(final0.qpos[:, :7]), np.broadcast_to(label * T, (B, 7)), rtol=1e-5)
  assert not np.asarray(traj0["noised"]).any()
  again, _ = expert_lib.run_expert(env, tids, iids, max_steps=T, record=True, expert=expert,
                                   action_noise=0.2, noise_seed=5)
  np.testing.assert_array_equal(np.asarray(again.qpos), np.asarray(final.qpos))  # the seed fixes the noise


def test_expert_noise_in_bursts_is_one_held_push_per_burst_flagged_step_by_step():
  """noise_burst=L: runs of exactly L noised steps, one noise vector held over each run, clean
  steps executed exactly, about a fifth of the steps noised; `noised` flags exactly those steps."""
  from ddvla_jax.envs import expert as expert_lib
  B, T, L = 64, 200, 4
  env, expert, label = _integrating_env(B)
  tids, iids = np.zeros(B, np.int32), np.arange(B, dtype=np.int32)
  final, traj = expert_lib.run_expert(env, tids, iids, max_steps=T, record=True, expert=expert,
                                      action_noise=0.2, noise_seed=3, noise_burst=L)
  noised = np.asarray(traj["noised"])                                                          # [T, B]
  noise = _executed_noise(final, traj, label)[..., :6]
  np.testing.assert_allclose(noise[~noised], 0.0, atol=1e-5)
  assert (np.abs(noise[noised]).max(-1) > 1e-3).all()
  assert 0.15 < noised.mean() < 0.25
  for b in range(B):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], noised[:, b].astype(int), [0]])))
    for start, stop in zip(edges[::2], edges[1::2]):
      assert stop - start == L or stop == T                          # whole bursts (the last may be cut)
      np.testing.assert_allclose(noise[start:stop, b], np.broadcast_to(noise[start, b], (stop - start, 6)), atol=1e-5)
  with pytest.raises(ValueError, match=r"noise_burst=2.5: must be a whole number"):
    expert_lib.run_expert(env, tids, iids, max_steps=T, record=True, expert=expert, action_noise=0.2, noise_burst=2.5)


def test_demos_beyond_the_tables_come_from_one_env_of_stacked_tables(monkeypatch):
  """More demos per task than the 50 init states of a table come from the tables of shifted seeds.
  One env per (task, extra seed), each with its own expert (a new compiled rollout), cost an H100 run
  of 1500 spatial demos ~12 s per extra batch of 50 (`benchmarks/results/mjx_spatial_small_3k_ep150_seed1_h100/`):
  now the seeds' tables are stacked in one env, whose expert runs the suite's (task, init) pairs in
  equal batches that mix tasks, and only inits the expert failed are made up from a further seed's env,
  built once for the suite. The demos still come task by task, in init order."""
  from ddvla_jax.envs import expert as expert_lib
  from ddvla_jax.envs import generate
  from ddvla_jax.envs import suite as suite_lib

  class FakeEnv:
    num_tasks, task_names, cameras = 3, ("a", "b", "c"), ("agentview", "wrist")

    def __init__(self, seed):
      self.seed = seed

    def max_steps(self, tids):
      return np.full(len(tids), 10)

  made, experts, batches = [], [], []
  monkeypatch.setattr(suite_lib, "make_env", lambda s, p, image_size, seed: made.append(seed) or FakeEnv(seed))
  monkeypatch.setattr(expert_lib, "Expert", lambda env: experts.append(env.seed) or ("expert", env.seed))
  # 10 steps x 2 views x 8 x 8 x 3 = 3840 frame bytes an env: a budget of 160 envs cuts 360 pairs into 3 of 120.
  monkeypatch.setitem(generate.FRAME_BUDGET, "cpu", 160 * 3840)
  monkeypatch.setitem(generate.MAX_ENVS, "cpu", 1 << 30)   # (a CPU's own cap is one table's 50 envs)

  def episodes(env, expert, task_ids, init_ids, progress=None, action_noise=0.0, noise_seed=0, noise_burst=0):
    assert expert == ("expert", env.seed)  # each env is run with its own expert
    batches.append((env.seed, len(init_ids), tuple(sorted(set(task_ids.tolist())))))
    ok = np.array([not (isinstance(env.seed, tuple) and i % 7 == 0) for i in init_ids])  # stacked: 18 of 120 fail
    return [{"task": int(t), "seed": env.seed, "init": int(i)} if k else None
            for t, i, k in zip(task_ids, init_ids, ok)], ok

  monkeypatch.setattr(generate, "_episodes_for_batch", episodes)
  eps = list(generate._iter_episodes("spatial", 120, 1, 8, progress=False))
  stacked, fourth = (1, 1 + 7919, 1 + 2 * 7919), 1 + 3 * 7919
  assert made == [stacked, fourth] and experts == made  # one env of three tables, one more for the failures
  # 360 pairs in 3 equal batches, one task each here; each task's failures made up before the next batch.
  assert batches == [b for t in range(3) for b in ((stacked, 120, (t,)), (fourth, 18, (t,)))]
  assert [e["task"] for e in eps] == [0] * 120 + [1] * 120 + [2] * 120
  first = eps[:120]
  assert [e["init"] for e in first[:102]] == [i for i in range(120) if i % 7]
  assert [(e["seed"], e["init"]) for e in first[102:]] == [(fourth, i) for i in range(18)]
  # Up to 50 demos per task: one table, the env of that seed alone (as the laptop recipe always made);
  # a budget of 70 envs cuts the 150 pairs into 3 batches of 50 that straddle the tasks.
  made.clear(), batches.clear()
  monkeypatch.setitem(generate.FRAME_BUDGET, "cpu", 70 * 3840)
  eps = list(generate._iter_episodes("spatial", 50, 1, 8, progress=False))
  assert made == [1] and [e["task"] for e in eps] == [0] * 50 + [1] * 50 + [2] * 50
  assert [e["init"] for e in eps] == list(range(50)) * 3
  assert [n for _, n, _ in batches] == [50, 50, 50]


def test_plan_batches_cuts_the_pairs_into_equal_batches_task_major():
  from ddvla_jax.envs import generate
  from ddvla_jax.envs.generate import plan_batches
  plan = plan_batches(3, 5, env_bytes=10, budget=60)   # 15 pairs, at most 6 an env batch: 3 batches of 5
  assert [len(t) for t, _, _ in plan] == [5, 5, 5] and [r for _, _, r in plan] == [5, 5, 5]
  assert [(int(t), int(i)) for tids, iids, _ in plan for t, i in zip(tids, iids)] == [
      (t, i) for t in range(3) for i in range(5)]
  plan = plan_batches(2, 5, env_bytes=10, budget=40)   # 10 pairs, at most 4: 3 batches of 4, the last padded
  assert [len(t) for t, _, _ in plan] == [4, 4, 4] and [r for _, _, r in plan] == [4, 4, 2]
  tids, iids, _ = plan[-1]
  assert tids.tolist() == [1, 1, 1, 1] and iids.tolist() == [3, 4, 4, 4]   # repeats of the final pair
  assert [len(t) for t, _, _ in plan_batches(10, 50, env_bytes=1 << 40, budget=1)] == [1] * 500  # one at a time
  assert [len(t) for t, _, _ in plan_batches(10, 50, env_bytes=1, budget=1 << 40)] == [500]
  # A CPU's cap, one table of 50 envs: each batch is one task's inits, as before tasks were batched together.
  plan = plan_batches(10, 50, env_bytes=1, budget=1 << 40, max_envs=generate.MAX_ENVS["cpu"])
  assert [len(t) for t, _, _ in plan] == [50] * 10 and all(len(set(t.tolist())) == 1 for t, _, _ in plan)


def test_stacked_init_tables_are_the_tables_of_their_seeds():
  from ddvla_jax.envs import suite as suite_lib
  one = suite_lib.Env("spatial", seed=1, render=False)
  other = suite_lib.Env("spatial", seed=7920, render=False)
  both = suite_lib.Env("spatial", seed=(1, 7920), render=False)
  assert both.num_inits == 100 and both.seeds == (1, 7920) and one.num_inits == 50
  np.testing.assert_array_equal(both._init_qpos[:, :50], one._init_qpos)
  np.testing.assert_array_equal(both._init_qpos[:, 50:], other._init_qpos)
  np.testing.assert_array_equal(both._init_body_pos[:, 50:], other._init_body_pos)
  with pytest.raises(ValueError, match="init_ids"):
    both.reset(None, np.array([0]), np.array([100]))


def test_two_runs_that_share_a_demo_cache_make_it_once(tmp_path):
  """Two training runs started together on one machine (gpu_suite.sh's PARALLEL seeds) share the
  demo cache: the second waits for the first's demos and reads them, instead of making its own and
  deleting the first's files as leftovers of a cut write."""
  import threading
  import time
  from ddvla_jax.envs import generate
  calls, out = [], {}

  def make():
    calls.append(threading.current_thread().name)
    time.sleep(0.5)  # long enough that the other run checks the cache while this one makes it
    rng = np.random.default_rng(len(calls))
    return [{"image": rng.integers(0, 255, (2, 4, 4, 3), np.uint8), "action": rng.normal(size=(2, 7)),
             "language_instruction": f"task {i}"} for i in range(3)]

  def run(name):
    out[name] = generate.cached_episodes(str(tmp_path / "demos_npz"), make)

  threads = [threading.Thread(target=run, args=(n,), name=n) for n in ("seed0", "seed2")]
  for t in threads:
    t.start()
  for t in threads:
    t.join(timeout=60)
  assert len(calls) == 1, calls
  assert len(out["seed0"]) == len(out["seed2"]) == 3
  for a, b in zip(out["seed0"], out["seed2"]):
    np.testing.assert_array_equal(a["image"], b["image"])
    assert a["language_instruction"] == b["language_instruction"]


@pytest.fixture
def read_only_fs(monkeypatch):
  """Call it to make every open() for writing fail with EROFS, as on a read-only volume (root
  writes through chmod, so permissions cannot stand in for one)."""
  import builtins
  import errno
  real_open = builtins.open

  def read_only_open(path, mode="r", *a, **k):
    if any(c in mode for c in "wax+"):
      raise OSError(errno.EROFS, "Read-only file system", str(path))
    return real_open(path, mode, *a, **k)

  return lambda: monkeypatch.setattr(builtins, "open", read_only_open)


def test_a_complete_demo_cache_on_a_read_only_filesystem_is_read_without_its_lock(tmp_path, monkeypatch, read_only_fs):
  """A demo cache made once and then shared read-only (a mounted dataset volume) cannot hold the
  lock file beside it; its COMPLETE marker means nothing will write it, so it is read unlocked
  rather than failing every run with EROFS. An incomplete one still needs writing: that fails
  with one line naming the cache."""
  from ddvla_jax.envs import generate
  cache = str(tmp_path / "demos_npz")
  made = [{"image": np.zeros((2, 4, 4, 3), np.uint8), "action": np.zeros((2, 7)), "language_instruction": "t"}]
  generate.cached_episodes(cache, lambda: made)
  read_only_fs()
  monkeypatch.setattr(os, "makedirs", lambda *a, **k: None)
  got = generate.cached_episodes(cache, lambda: pytest.fail("a complete cache was made again"))
  assert len(got) == 1 and got[0]["language_instruction"] == "t"
  with pytest.raises(OSError, match=r"demos_incomplete_npz"):
    generate.cached_episodes(str(tmp_path / "demos_incomplete_npz"), lambda: made)


def test_a_complete_rlds_demo_cache_on_a_read_only_filesystem_is_used_without_its_lock(tmp_path, read_only_fs):
  """The TFDS form of the demo cache, made once and then mounted read-only: train uses it
  without trying to create the lock file beside it."""
  sys.path.insert(0, str(REPO))
  from configs import mjx
  from ddvla_jax import train as train_lib
  cfg = mjx.get_config("tiny")
  cfg.data.suite, cfg.data.in_memory, cfg.data.cache_dir = "goal", False, str(tmp_path / "demos")
  out = train_lib._mjx_demo_dir(cfg, train_lib._demo_seed(cfg))
  os.makedirs(out)
  with open(os.path.join(out, "COMPLETE"), "w") as f:
    f.write("ok\n")
  read_only_fs()
  path = train_lib.resolve_data(cfg)
  assert path.startswith(out) and path.endswith("1.0.0")


def test_expert_progress_ticks_once_each_segment_has_run(monkeypatch):
  """The demo bar moves when a recorded segment has finished, not when it was queued: jax runs
  the segments asynchronously, so ticks at dispatch left the laptop bar at 0.1 of the first task for
  its whole run (with a 1:50:22 estimate for a 7-minute job) and then jumped to the end. Each segment's
  record is fetched to the host (which waits for it) before its tick."""
  import jax
  import jax.numpy as jnp
  from types import SimpleNamespace
  from ddvla_jax.envs import expert as expert_lib
  events = []
  init_fn = lambda task_ids, init_ids, noise: (jnp.zeros(2),)
  seg_fn = lambda carry, tables, seg: (carry, {"x": jnp.zeros((seg, 2))})
  monkeypatch.setattr(expert_lib, "_rollout_fns", lambda env, expert, max_steps: (init_fn, seg_fn, None))
  get = jax.device_get
  monkeypatch.setattr(expert_lib.jax, "device_get", lambda x: (events.append("ready"), get(x))[1])
  _, traj = expert_lib.run_expert(None, [0, 0], [0, 1], max_steps=50, record=True,
                                  expert=SimpleNamespace(tables=None), progress=events.append)
  assert events == ["ready", 25, "ready", 50]
  assert isinstance(traj["x"], np.ndarray) and traj["x"].shape == (50, 2)  # host arrays, whole rollout


def test_expert_eval_refuses_a_bad_noise_and_a_results_file_of_another_noise(tmp_path, capsys):
  """`expert_eval --action-noise` names a level outside [0, 1], and never merges its rows into a
  results file measured at another noise level (the table would mix two experiments)."""
  import json
  from ddvla_jax.envs import expert_eval
  with pytest.raises(SystemExit):
    expert_eval.main(["--suites=spatial", "--action-noise=1.5"])
  assert "--action-noise=1.5: must be in [0, 1]" in capsys.readouterr().err
  out = tmp_path / "clean.json"
  out.write_text(json.dumps({"device": "cpu", "results": {"spatial": {}}}))
  with pytest.raises(SystemExit):
    expert_eval.main(["--suites=spatial", "--action-noise=0.1", f"--out={out}"])
  assert "holds results at action noise 0.0, burst 0, not 0.1, burst 0" in capsys.readouterr().err
  out.write_text(json.dumps({"device": "cpu", "action_noise": 0.1, "results": {"spatial": {}}}))
  with pytest.raises(SystemExit):  # the same level in pushes is another experiment too
    expert_eval.main(["--suites=spatial", "--action-noise=0.1", "--noise-burst=4", f"--out={out}"])
  assert "burst 0, not 0.1, burst 4" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    expert_eval.main(["--suites=spatial", "--action-noise=0.1", "--noise-burst=-2"])
  assert "--noise-burst=-2: must be a whole number" in capsys.readouterr().err


def test_noise_flags_are_kept_with_pushes_only(monkeypatch):
  """The label mask is for pushes: i.i.d. noise flags every step, which would mask all but the
  first label of every chunk in memory while the RLDS path (no flags) keeps them all, so demos
  carry `action_noised` only when noise_burst > 0 and both paths train i.i.d. DART alike."""
  from types import SimpleNamespace
  from ddvla_jax.envs import expert as expert_lib
  from ddvla_jax.envs import generate
  T, B = 4, 2
  traj = {"proprio": np.zeros((T, B, 8)), "actions": np.zeros((T, B, 7)), "joint_state": np.zeros((T, B, 7)),
          "noised": np.ones((T, B), bool), "images": np.zeros((T, B, 2, 2, 2, 3), np.uint8)}
  state = SimpleNamespace(success=np.ones(B, bool), steps=np.full(B, T))
  monkeypatch.setattr(expert_lib, "run_expert", lambda *a, **k: (state, traj))
  env = SimpleNamespace(instructions=lambda ids: ["x"] * len(ids), cameras=("agentview", "wrist"))
  iid, _ = generate._episodes_for_batch(env, None, [0, 0], [0, 1], action_noise=0.1, noise_burst=0)
  pushed, _ = generate._episodes_for_batch(env, None, [0, 0], [0, 1], action_noise=0.1, noise_burst=4)
  assert all("action_noised" not in ep for ep in iid)
  assert all(ep["action_noised"].shape == (T,) and ep["action_noised"].all() for ep in pushed)
