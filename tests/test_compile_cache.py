"""The command-line tools' persistent XLA compilation cache (ddvla_jax/compile_cache.py)."""
import os
import subprocess
import sys

PROBE = ("import jax, jax.numpy as jnp; from ddvla_jax import compile_cache; d = compile_cache.enable(); "
         "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0); "
         "jax.jit(lambda x: jnp.sin(x) * 3)(jnp.ones(5)).block_until_ready(); print(d)")


def _probe(overrides):
  """Runs PROBE with os.environ updated by `overrides` (None: unset); returns what enable() gave."""
  env = dict(os.environ)
  for k, v in overrides.items():
    if v is None:
      env.pop(k, None)
    else:
      env[k] = v
  r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0, r.stderr[-2000:]
  return r.stdout.strip().splitlines()[-1]


def test_the_cache_is_on_by_default_under_home_and_can_be_moved_or_turned_off(tmp_path):
  base = {"JAX_COMPILATION_CACHE_DIR": None, "DDVLA_COMPILE_CACHE": None, "HOME": str(tmp_path / "home"),
          "JAX_PLATFORMS": "cpu"}
  default = tmp_path / "home" / ".cache" / "ddvla_jax" / "xla"
  assert _probe(base) == str(default)
  assert os.listdir(default), "the compiled program was not written to the default cache"
  moved = tmp_path / "elsewhere"
  assert _probe(dict(base, DDVLA_COMPILE_CACHE=str(moved))) == str(moved) and os.listdir(moved)
  assert _probe(dict(base, DDVLA_COMPILE_CACHE="off")) == "None"
  # jax's own variable wins (the test suite and benchmarks/gpu_suite.sh set it).
  own = tmp_path / "own"
  assert _probe(dict(base, JAX_COMPILATION_CACHE_DIR=str(own), DDVLA_COMPILE_CACHE=str(moved))) == str(own)
  assert os.listdir(own)


def test_an_unwritable_cache_dir_is_no_error(tmp_path):
  blocker = tmp_path / "file"
  blocker.write_text("not a directory")
  out = _probe({"JAX_COMPILATION_CACHE_DIR": None, "DDVLA_COMPILE_CACHE": str(blocker / "xla"), "JAX_PLATFORMS": "cpu"})
  assert out == "None"
