"""What the experiment scripts share: results files that count as done, and one subprocess per run.

A run is done when its results file exists and passes the results schema; anything else
(missing, torn by a cut job, a schema break) is run again, so every script resumes.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)

from ddvla_jax.evaluation import results as results_lib  # noqa: E402


def load_valid(path: str) -> Optional[Dict[str, Any]]:
  """The results dict at `path`, or None when it is missing or breaks the schema (then it is rerun)."""
  try:
    with open(path) as f:
      r = json.load(f)
    results_lib.validate(r)
    return r
  except (OSError, ValueError):
    return None


def module_cmd(module: str, *args: str) -> List[str]:
  return [sys.executable, "-m", module, *args]


def call(cmd: Sequence[str]) -> int:
  """Runs `cmd` from the repository root with a persistent XLA compilation cache (a rerun
  of the same shapes skips most compiles); returns the exit code."""
  env = dict(os.environ)
  env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/ddvla_jax/jax_cache"))
  return subprocess.call(list(cmd), env=env, cwd=ROOT)


class Progress:
  """'[i/n, ~M min left] label' lines, the estimate from the runs finished so far."""

  def __init__(self, total: int):
    self.total, self.done, self.t0 = total, 0, time.time()

  def start(self, label: str) -> None:
    eta = "" if not self.done else f", ~{(time.time() - self.t0) / self.done * (self.total - self.done) / 60:.0f} min left"
    print(f"[{self.done + 1}/{self.total}{eta}] {label}", flush=True)

  def finish(self) -> None:
    self.done += 1


def write_markdown(out: str, name: str, lines: Sequence[str]) -> str:
  """Writes OUT/NAME from `lines` and says so; returns the path."""
  path = os.path.join(out, name)
  os.makedirs(out, exist_ok=True)
  with open(path, "w") as f:
    f.write("\n".join(lines) + "\n")
  print(f"wrote {path}")
  return path
