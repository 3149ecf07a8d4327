"""The one printer of a results dict (MJX and LIBERO alike)."""
from __future__ import annotations

from typing import Any, Dict


def format_table(result: Dict[str, Any]) -> str:
  """Header line, one line per task (successes / episodes, instruction), the total.

    suite spatial / lang  step 4  EMA params  cpu      ("EMA params" only for weights == "ema")
    task   success  instruction
       0    1/2     pick up the black bowl ...
     all    25.0%  (4 episodes, 3.1 s)
    failed: untouched 2, moved off target 1, joint short 0   (MJX results: `failure_modes` per task)
      of which another object moved: untouched 1, moved off target 0, joint short 0   (`others_moved`)
  """
  head = f"suite {result['suite']}" + (f" / {result['perturbation']}" if result.get("perturbation") else "")
  head += f"  step {result['checkpoint_step']}" + ("  EMA params" if result.get("weights") == "ema" else "")
  head += f"  {result['device']}"
  if result.get("complete") is False:
    head += "  (incomplete)"
  lines = [head, f"{'task':>4}  {'success':>8}  instruction"]
  for t in result["tasks"]:
    lines.append(f"{t['task_id']:>4}  {t['successes']:>3}/{t['episodes']:<4}  {t['instruction']}")
  lines.append(f"{'all':>4}  {100 * result['success_rate']:6.1f}%  ({result['episodes']} episodes, "
               f"{float(result['wall_time_s']):.1f} s)")
  if result["tasks"] and all("failure_modes" in t for t in result["tasks"]):  # MJX: how the failures ended
    total: Dict[str, int] = {}
    for t in result["tasks"]:
      for m, n in t["failure_modes"].items():
        total[m] = total.get(m, 0) + n
    lines.append("failed: " + ", ".join(f"{m.replace('_', ' ')} {n}" for m, n in total.items()))
    if all("others_moved" in t for t in result["tasks"]):  # of those, an object the task does not name moved
      other = {m: sum(t["others_moved"].get(m, 0) for t in result["tasks"]) for m in total}
      lines.append("  of which another object moved: " + ", ".join(f"{m.replace('_', ' ')} {n}"
                                                                  for m, n in other.items()))
  return "\n".join(lines)


def seed_summary(results) -> Dict[str, Any]:
  """Success over runs that differ only in a seed: {"mean", "std", "min", "max", "n", "episodes", "suite", "device"}
  ("device": the runs' distinct devices, sorted and comma-joined).

  `results`: results dicts (one per seed) of the same suite and episode count; std is the
  population std over seeds (0 for one seed), rates are fractions.
  """
  results = list(results)
  if not results:
    raise ValueError("seed_summary needs at least one results dict")
  episodes = {r["episodes"] for r in results}
  suites = {r["suite"] for r in results}
  if len(episodes) > 1 or len(suites) > 1:
    raise ValueError(f"seed_summary: runs differ in suite {sorted(suites)} or episodes {sorted(episodes)}")
  weights = {r.get("weights", "params") for r in results}  # files from before the EMA: the trained params
  if len(weights) > 1:
    raise ValueError(f"seed_summary: runs differ in the params evaluated {sorted(weights)} (EMA vs trained: "
                     "evaluate every seed with the same --weights)")
  # Seeds of one recipe may come from different cards (a short-slot GPU gives whichever is free): all named.
  devices = ", ".join(sorted({r.get("device", "") for r in results}))
  return {**spread([float(r["success_rate"]) for r in results]), "episodes": episodes.pop(),
          "suite": suites.pop(), "device": devices}


def spread(rates) -> Dict[str, Any]:
  """{"mean", "std" (population), "min", "max", "n"} of a non-empty list of rates."""
  mean = sum(rates) / len(rates)
  return {"mean": mean, "std": (sum((x - mean) ** 2 for x in rates) / len(rates)) ** 0.5,
          "min": min(rates), "max": max(rates), "n": len(rates)}


def quartiles(values, decimals: int | None = None):
  """[q25, median, q75] of `values` (any shape, flattened) as floats, rounded to `decimals` when given;
  None for no values (a task without that failure mode)."""
  import numpy as np
  v = np.asarray(values, np.float64).reshape(-1)
  if not v.size:
    return None
  q = np.percentile(v, [25, 50, 75])
  return (q if decimals is None else q.round(decimals)).tolist()


def format_mean_spread(summary: Dict[str, Any]) -> str:
  """'87.3 ± 2.1' (percent) from `seed_summary`; '87.3 ± n/a' for one seed.

  One seed has no spread to show: '± 0.0' would read as a measured zero spread and make a
  one-seed row look more certain than a three-seed one.
  """
  if summary["n"] < 2:
    return f"{100 * summary['mean']:.1f} ± n/a"
  return f"{100 * summary['mean']:.1f} ± {100 * summary['std']:.1f}"
