"""Demo-generation front matter that needs no MJX compile: suite specs, quiet import."""
import subprocess
import sys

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
