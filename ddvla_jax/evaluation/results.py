"""The results schema shared by the MJX and LIBERO evaluations, and its one writer.

A results file (`results.json`) is one dict:

  {"benchmark": "mjx" | "libero", "suite", "perturbation" (the OOD perturbation or None),
   "tasks": [{"task_id", "name", "instruction", "episodes", "successes", "success_rate", ...}],
   "success_rate", "episodes", "seeds": {"rng", "init_ids", ...}, "decoder": {...},
   "checkpoint_step", "device", "date", "wall_time_s", ...}

plus benchmark-specific keys (MJX: `compile_time_s`, `num_devices`; LIBERO: `protocol`,
`episode_results`, `complete`, ...). A multi-suite summary is
`{"suites": {name: results}, "success_rate": mean}`. `write_results` validates either
before it writes (atomically), so no file on disk breaks the schema.
"""
from __future__ import annotations

import json
from typing import Any, Dict, Sequence

from ddvla_jax import fileio

BENCHMARKS = ("mjx", "libero")
RESULT_KEYS = ("benchmark", "suite", "perturbation", "tasks", "success_rate", "episodes", "seeds", "decoder",
               "checkpoint_step", "device", "date", "wall_time_s")
TASK_KEYS = ("task_id", "name", "instruction", "episodes", "successes", "success_rate")


class EvalError(ValueError):
  """A bad evaluation request or results file; the CLIs print it as one line and exit 2."""


def task_row(task_id: int, name: str, instruction: str, successes: Sequence[bool], **extra) -> Dict[str, Any]:
  """One `tasks` entry from the per-episode outcomes of a task (`successes`: one bool per episode)."""
  n, k = len(successes), int(sum(bool(s) for s in successes))
  return {"task_id": int(task_id), "name": name, "instruction": instruction, "episodes": n, "successes": k,
          "success_rate": k / n if n else 0.0, **extra}


def validate_results(results: Dict[str, Any]) -> None:
  """Raises EvalError naming the first way `results` breaks the schema.

  A LIBERO file of an unfinished run (`complete: False`) may have no tasks yet.
  """
  missing = [k for k in RESULT_KEYS if k not in results]
  if missing:
    raise EvalError(f"results lack keys {missing}")
  if results["benchmark"] not in BENCHMARKS:
    raise EvalError(f"results['benchmark']={results['benchmark']!r} is not one of {BENCHMARKS}")
  partial = results.get("complete", True) is False
  if not isinstance(results["tasks"], list) or not (results["tasks"] or partial):
    raise EvalError("results['tasks'] must be a non-empty list")
  n = k = 0
  for row in results["tasks"]:
    miss = [x for x in TASK_KEYS if x not in row]
    if miss:
      raise EvalError(f"task row {row.get('task_id')} lacks keys {miss}")
    if not 0 <= row["successes"] <= row["episodes"]:
      raise EvalError(f"task {row['task_id']}: successes={row['successes']} not in [0, episodes={row['episodes']}]")
    if row["episodes"] and abs(row["success_rate"] - row["successes"] / row["episodes"]) > 1e-9:
      raise EvalError(f"task {row['task_id']}: success_rate {row['success_rate']} != successes / episodes")
    n, k = n + row["episodes"], k + row["successes"]
  if results["episodes"] != n:
    raise EvalError(f"results['episodes']={results['episodes']} but the tasks sum to {n}")
  if n and abs(results["success_rate"] - k / n) > 1e-9:
    raise EvalError(f"results['success_rate']={results['success_rate']} but the tasks give {k / n}")
  try:
    json.dumps(results)
  except (TypeError, ValueError) as e:
    raise EvalError(f"results are not JSON-serializable: {e}") from e


def validate(obj: Dict[str, Any]) -> None:
  """`validate_results` for one suite's results, or for each suite of a `{"suites": ...}` summary."""
  if "suites" in obj:
    for name, r in obj["suites"].items():
      try:
        validate_results(r)
      except EvalError as e:
        raise EvalError(f"suite {name}: {e}") from e
  else:
    validate_results(obj)


def write_results(path: str, obj: Dict[str, Any]) -> str:
  """Validates `obj` (results or a multi-suite summary) and writes it to `path` as JSON, atomically."""
  validate(obj)
  fileio.atomic_write(path, json.dumps(obj, indent=2) + "\n")
  return path


def read_results(path: str) -> Dict[str, Any]:
  """A results file written by `write_results`, validated again (it may have been edited)."""
  try:
    with open(path, encoding="utf-8") as f:
      obj = json.load(f)
  except json.JSONDecodeError as e:
    raise EvalError(f"{path} is not a JSON results file: {e}") from e
  if not isinstance(obj, dict):
    raise EvalError(f"{path} is not a results file (top level is {type(obj).__name__})")
  try:
    validate(obj)
  except EvalError as e:
    raise EvalError(f"{path}: {e}") from e
  return obj
