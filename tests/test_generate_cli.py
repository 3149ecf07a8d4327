"""Demo-generation front matter that needs no MJX compile: suite specs, quiet import."""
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

  def gen(suite, episodes_per_task, rng_seed, image_size, progress=False):
    calls.append(suite)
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


def test_demos_beyond_the_tables_build_each_shifted_env_once(monkeypatch):
  """More demos per task than the 50 init states of a table come from envs with shifted seeds.
  A new expert for such an env per task (so its rollout traced and compiled again), not one per
  suite, cost an H100 run of 1500 spatial demos ~12 s per extra batch (`benchmarks/results/mjx_spatial_small_3k_ep150_seed1_h100/`)."""
  from ddvla_jax.envs import expert as expert_lib
  from ddvla_jax.envs import generate
  from ddvla_jax.envs import suite as suite_lib

  class FakeEnv:
    num_tasks, num_inits, task_names = 3, 4, ("a", "b", "c")

    def __init__(self, seed):
      self.seed = seed

    def max_steps(self, tids):
      return np.full(len(tids), 10)

  made, experts = [], []
  monkeypatch.setattr(suite_lib, "make_env", lambda s, p, image_size, seed: made.append(seed) or FakeEnv(seed))
  # A new Expert is a new compiled rollout (envs.expert keys its jitted functions by the expert).
  monkeypatch.setattr(expert_lib, "Expert", lambda env: experts.append(env.seed) or ("expert", env.seed))

  def episodes(env, expert, task_id, init_ids, progress=None):
    assert expert == ("expert", env.seed)  # each env is run with its own expert
    return [{"task": task_id, "seed": env.seed, "init": int(i)} for i in init_ids], np.ones(len(init_ids), bool)

  monkeypatch.setattr(generate, "_episodes_for_task", episodes)
  eps = list(generate._iter_episodes("spatial", 10, 1, 8, progress=False))
  assert sorted(made) == [1, 1 + 7919, 1 + 2 * 7919], made  # the table's env + two shifted ones, once each
  assert sorted(experts) == sorted(made), experts  # and one expert each
  assert len(eps) == 30
  # Task by task, the table's inits first, then the shifted envs' (the data is the same as before).
  assert [(e["seed"], e["init"]) for e in eps[:10]] == [(1, i) for i in range(4)] + [(7920, i) for i in range(4)] + [(15839, 0), (15839, 1)]
  assert [e["task"] for e in eps] == [0] * 10 + [1] * 10 + [2] * 10
