"""XLA flags set before jax starts a backend (XLA reads `XLA_FLAGS` once, at that moment).

- jax 0.10.x's CPU fusion emitters compile deep elementwise chains (MJX physics) into code ~50x
  slower than the legacy emitters; the flag that disables them aborts jax >= 0.11, so it is only
  set for 0.10.x (`apply`, at package import).
- The eval CLIs ask for deterministic GPU ops (`set_default`): without them two evals of one
  checkpoint on an H100 differed in 80 of 500 episodes (order-dependent float sums in the policy),
  with them in none, for ~15% more rollout time.
"""
import os
import re
from importlib import metadata
from typing import Optional

DETERMINISTIC_OPS = "xla_gpu_deterministic_ops"


def value(name: str) -> Optional[str]:
  """The value `XLA_FLAGS` gives `--name` (the last one, as XLA reads them), or None."""
  found = re.findall(rf"--{re.escape(name)}=(\S*)", os.environ.get("XLA_FLAGS", ""))
  return found[-1] if found else None


def _backends_started() -> bool:
  from jax._src import xla_bridge
  return xla_bridge.backends_are_initialized()


def set_default(name: str, default: str) -> str:
  """Adds `--name=default` to `XLA_FLAGS` unless it names `--name` already (the user's choice wins);
  returns the value in effect. Raises RuntimeError once a backend has started: XLA would ignore it."""
  current = value(name)
  if current is not None:
    return current
  if _backends_started():
    raise RuntimeError(f"--{name}={default} asked for after jax started a backend; XLA would ignore it")
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{name}={default}").strip()
  return default


def apply() -> None:
  try:
    version = metadata.version("jaxlib")
  except metadata.PackageNotFoundError:
    return
  flag = "--xla_cpu_use_fusion_emitters=false"
  flags = os.environ.get("XLA_FLAGS", "")
  if version.startswith("0.10.") and flag not in flags:
    os.environ["XLA_FLAGS"] = (flags + " " + flag).strip()
