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
