import os

# Tests run on CPU; 8 fake devices let sharding tests build real meshes.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("MUJOCO_GL", "egl")
# The tools' default compile cache lives under ~/.cache (ddvla_jax/compile_cache.py): tests that want
# one pass JAX_COMPILATION_CACHE_DIR (jax_cache_env below), the rest compile as on a fresh machine.
os.environ.setdefault("DDVLA_COMPILE_CACHE", "off")

import ddvla_jax  # noqa: E402,F401  (applies XLA flag fix-ups before jax starts)

import time  # noqa: E402

import pytest  # noqa: E402

# The shared tiny run: 16 steps, a checkpoint every 4 (keep=3 leaves 8, 12, 16), metrics every 2.
TINY_RUN = ("--config.train.steps=16", "--config.train.save_every=4", "--config.train.log_every=2")


@pytest.fixture(scope="session")
def jax_cache_env(tmp_path_factory):
  """Env for training/eval subprocesses: one persistent XLA cache for the whole test run, so
  only the first subprocess of each shape compiles (a cold tiny train pays ~25 s of it)."""
  return {"JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax_cache")),
          "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
  """The tests' tiny RLDS dataset (tests/_fixtures.py), written once per test run."""
  from _fixtures import write_tiny_dataset
  return write_tiny_dataset(tmp_path_factory.mktemp("tiny_data"))


def _tiny_train_args(workdir, dataset, *extra):
  from _fixtures import REPO
  return [f"--config={REPO}/configs/libero.py:tiny", f"--workdir={workdir}", f"--config.data.rlds_dir={dataset}",
          *extra]


@pytest.fixture(scope="session")
def tiny_args():
  """`tiny_args(workdir, dataset, *extra)`: `python -m ddvla_jax.train` flags for the tiny
  preset on an RLDS dataset (configs/libero.py:tiny)."""
  return _tiny_train_args


@pytest.fixture(scope="session")
def tiny_vla_params():
  """Unboxed random params of `vla.preset("tiny")` (key 0), made once per test run: the
  init costs ~20 s on a busy 2-core CPU. Their shapes do not depend on num_views or
  horizon. Shared: never modify them in place (jax arrays are immutable anyway)."""
  import flax.linen as nn
  import jax
  from ddvla_jax.models import vla as vla_lib
  cfg = vla_lib.preset("tiny")
  return jax.jit(lambda r: nn.unbox(vla_lib.init_params(cfg, r)))(jax.random.key(0))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, tiny_dataset, jax_cache_env):
  """One finished tiny training run (TINY_RUN on `tiny_dataset`) for the whole test run,
  written under umask 002 so its meta/ modes can be checked. Read only: copy it
  (shutil.copytree) before running anything that may write to it.

  Returns {"wd": workdir, "wall": seconds the run took, "data": dataset dir, "flags": TINY_RUN}.
  """
  from _fixtures import run_module
  wd = tmp_path_factory.mktemp("tiny_run") / "wd"
  old = os.umask(0o002)
  try:
    t0 = time.perf_counter()
    run_module("ddvla_jax.train", *_tiny_train_args(wd, tiny_dataset, *TINY_RUN), env=jax_cache_env)
    wall = time.perf_counter() - t0
  finally:
    os.umask(old)
  return {"wd": wd, "wall": wall, "data": tiny_dataset, "flags": TINY_RUN}
