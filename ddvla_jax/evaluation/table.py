"""The one printer of a results dict (MJX and LIBERO alike)."""
from __future__ import annotations

from typing import Any, Dict


def format_table(result: Dict[str, Any]) -> str:
  """Header line, one line per task (successes / episodes, instruction), the total.

    suite spatial / lang  step 4  cpu
    task   success  instruction
       0    1/2     pick up the black bowl ...
     all    25.0%  (4 episodes, 3.1 s)
  """
  head = f"suite {result['suite']}" + (f" / {result['perturbation']}" if result.get("perturbation") else "")
  head += f"  step {result['checkpoint_step']}  {result['device']}"
  if result.get("complete") is False:
    head += "  (incomplete)"
  lines = [head, f"{'task':>4}  {'success':>8}  instruction"]
  for t in result["tasks"]:
    lines.append(f"{t['task_id']:>4}  {t['successes']:>3}/{t['episodes']:<4}  {t['instruction']}")
  lines.append(f"{'all':>4}  {100 * result['success_rate']:6.1f}%  ({result['episodes']} episodes, "
               f"{float(result['wall_time_s']):.1f} s)")
  return "\n".join(lines)
