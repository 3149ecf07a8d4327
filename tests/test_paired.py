"""The paired comparison of two evaluations of the same episodes (evaluation/paired.py)."""
import json
import math

import pytest

from ddvla_jax.evaluation import paired
from ddvla_jax.evaluation import results as results_lib


def _mjx(by_task, suite="spatial"):
  """A valid MJX results dict from {task_id: [0/1 per init]}."""
  tasks = [results_lib.task_row(t, f"t{t}", "do it", [bool(s) for s in v], success_by_init=list(v))
           for t, v in by_task.items()]
  n = sum(len(v) for v in by_task.values())
  return {"benchmark": "mjx", "suite": suite, "perturbation": None, "tasks": tasks,
          "success_rate": sum(sum(v) for v in by_task.values()) / n, "episodes": n, "seeds": {"rng": 0},
          "decoder": {}, "checkpoint_step": 1, "device": "cpu", "date": "2026-12-24", "wall_time_s": 1.0}


def test_discordant_episodes_and_the_exact_sign_test(tmp_path):
  a = _mjx({0: [1, 1, 0, 0], 1: [1, 0, 0, 0]})
  b = _mjx({0: [1, 1, 1, 1], 1: [0, 1, 1, 1]})
  c = paired.compare(a, b)
  assert [(r["a"], r["b"], r["only_a"], r["only_b"]) for r in c["tasks"]] == [(2, 4, 0, 2), (1, 3, 1, 3)]
  assert (c["only_a"], c["only_b"], c["episodes"]) == (1, 5, 8)
  assert c["diff_points"] == pytest.approx(100 * 4 / 8)
  assert c["z"] == pytest.approx(4 / math.sqrt(6))
  assert c["p"] == pytest.approx(2 * (1 + 6) / 64)  # P(X <= 1 | n = 6, 1/2), both tails
  assert paired.sign_test(0, 0) == {"z": 0.0, "p": 1.0}
  assert paired.sign_test(7, 7)["p"] == 1.0 and paired.sign_test(0, 10)["p"] == pytest.approx(2 / 1024)
  # The CLI reads validated files and writes the same numbers.
  pa, pb, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
  results_lib.write_results(str(pa), a)
  results_lib.write_results(str(pb), b)
  assert paired.main([str(pa), str(pb), f"--json={out}"]) == 0
  assert json.loads(out.read_text())["only_b"] == 5


def test_libero_records_pair_by_init_state():
  def lib(succ):  # {(task, init_state): success}
    r = _mjx({0: [0]})
    r["benchmark"] = "libero"
    for t in r["tasks"]:
      del t["success_by_init"]
    r["episode_results"] = [{"task_id": t, "init_state": i, "success": s} for (t, i), s in succ.items()]
    return r
  c = paired.compare(lib({(0, 3): True, (0, 7): False}), lib({(0, 7): True, (0, 3): True}))
  assert (c["only_a"], c["only_b"], c["episodes"]) == (0, 1, 2)
  with pytest.raises(results_lib.EvalError, match="task 0 has init states 2 \\(3..7\\) against 2 \\(3..8\\)"):
    paired.compare(lib({(0, 3): True, (0, 7): False}), lib({(0, 3): True, (0, 8): False}))


def test_runs_of_other_episodes_are_refused(capsys, tmp_path):
  a = _mjx({0: [1, 0]})
  with pytest.raises(results_lib.EvalError, match="suite spatial/None against goal/None"):
    paired.compare(a, _mjx({0: [1, 0]}, suite="goal"))
  with pytest.raises(results_lib.EvalError, match="tasks \\[0\\] against \\[0, 1\\]"):
    paired.compare(a, _mjx({0: [1, 0], 1: [0, 0]}))
  with pytest.raises(results_lib.EvalError, match="task 0 has init states 2 \\(0..1\\) against 3 \\(0..2\\)"):
    paired.compare(a, _mjx({0: [1, 0, 1]}))
  bad = tmp_path / "bad.json"
  bad.write_text("{")
  assert paired.main([str(bad), str(bad)]) == 2
  assert "is not a JSON results file" in capsys.readouterr().err
