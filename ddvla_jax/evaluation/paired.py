"""Two evaluations of the same episodes, compared episode by episode (a paired sign test).

    python -m ddvla_jax.evaluation.paired A/results.json B/results.json [--json=OUT.json]

Two results files of one suite with the same tasks and init states (MJX `success_by_init`; LIBERO
`episode_results`) are paired by (task, init): only the discordant episodes, those that one run
solves and the other does not, carry information about which is better. With b episodes solved by
A alone and c by B alone, z = (c - b) / sqrt(b + c) (normal approximation of the sign test) and
p is the exact two-sided binomial probability of a split at least that uneven under no
difference. This is how "+13.6 points, z = 4.4" statements in the docs are computed; the spread
over training seeds is the other half of the evidence (a paired gain on one seed can still be a
tie across seeds).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Dict, List

from ddvla_jax.evaluation.results import EvalError, read_results


def _outcomes(result: Dict[str, Any]) -> Dict[int, Dict[int, bool]]:
  """{task_id: {init id: success}} of one results dict."""
  out: Dict[int, Dict[int, bool]] = {}
  for t in result["tasks"]:
    if "success_by_init" in t:  # MJX: init ids 0..n-1
      out[int(t["task_id"])] = {i: bool(s) for i, s in enumerate(t["success_by_init"])}
  if not out:  # LIBERO: one record per (task, init state)
    for e in result.get("episode_results", []):
      out.setdefault(int(e["task_id"]), {})[int(e["init_state"])] = bool(e["success"])
  if not out:
    raise EvalError("results have no per-episode outcomes (success_by_init or episode_results) to pair")
  return out


def sign_test(b: int, c: int) -> Dict[str, float]:
  """z = (c - b) / sqrt(b + c) and the exact two-sided binomial p (0.5 per discordant episode)."""
  n = b + c
  if n == 0:
    return {"z": 0.0, "p": 1.0}
  k = min(b, c)
  tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n  # exact: comb is an integer
  return {"z": (c - b) / math.sqrt(n), "p": min(1.0, 2 * tail)}


def _span(inits) -> str:
  ids = sorted(inits)
  return f"{len(ids)} ({ids[0]}..{ids[-1]})" if ids else "0"


def compare(a: Dict[str, Any], b: Dict[str, Any]) -> Dict[str, Any]:
  """Per-task and overall successes of two runs on the same episodes, the discordant counts
  (`only_a`, `only_b`) and the sign test. Raises EvalError where the runs are not the same episodes."""
  if a["suite"] != b["suite"] or a.get("perturbation") != b.get("perturbation"):
    raise EvalError(f"not the same episodes: suite {a['suite']}/{a.get('perturbation')} against "
                    f"{b['suite']}/{b.get('perturbation')}")
  oa, ob = _outcomes(a), _outcomes(b)
  if sorted(oa) != sorted(ob):
    raise EvalError(f"not the same episodes: tasks {sorted(oa)} against {sorted(ob)}")
  rows, tot = [], {"a": 0, "b": 0, "only_a": 0, "only_b": 0, "episodes": 0}
  for t in sorted(oa):
    if sorted(oa[t]) != sorted(ob[t]):
      raise EvalError(f"not the same episodes: task {t} has init states {_span(oa[t])} against {_span(ob[t])}")
    pairs = [(oa[t][i], ob[t][i]) for i in sorted(oa[t])]
    row = {"task_id": t, "episodes": len(pairs), "a": sum(x for x, _ in pairs), "b": sum(y for _, y in pairs),
           "only_a": sum(x and not y for x, y in pairs), "only_b": sum(y and not x for x, y in pairs)}
    rows.append(row)
    for k in tot:
      tot[k] += row[k]
  n = tot["episodes"]
  return {"suite": a["suite"], "perturbation": a.get("perturbation"), "tasks": rows, **tot,
          "rate_a": tot["a"] / n, "rate_b": tot["b"] / n, "diff_points": 100 * (tot["b"] - tot["a"]) / n,
          **sign_test(tot["only_a"], tot["only_b"])}


def format_comparison(c: Dict[str, Any], name_a: str = "A", name_b: str = "B") -> str:
  lines = [f"A: {name_a}", f"B: {name_b}", f"{'task':>4}  {'A':>7}  {'B':>7}  {'only A':>6}  {'only B':>6}"]
  for r in c["tasks"]:
    lines.append(f"{r['task_id']:>4}  {r['a']:>3}/{r['episodes']:<3}  {r['b']:>3}/{r['episodes']:<3}  "
                 f"{r['only_a']:>6}  {r['only_b']:>6}")
  lines.append(f"{'all':>4}  {100 * c['rate_a']:6.1f}%  {100 * c['rate_b']:6.1f}%  {c['only_a']:>6}  {c['only_b']:>6}"
               f"   B - A = {c['diff_points']:+.1f} points over {c['episodes']} episodes; sign test "
               f"z = {c['z']:+.1f}, p = {c['p']:.2g}")
  return "\n".join(lines)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("a", help="results.json of run A")
  ap.add_argument("b", help="results.json of run B (the difference is B - A)")
  ap.add_argument("--json", help="also write the comparison here")
  args = ap.parse_args(argv)
  try:
    c = compare(read_results(args.a), read_results(args.b))
  except (EvalError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(format_comparison(c, args.a, args.b))
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"a": args.a, "b": args.b, **c}, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
