"""Held-out action-token accuracy (ddvla_jax.diagnose): windows, padding and the metric."""
import numpy as np
import pytest

from _fixtures import tiny_episodes
from ddvla_jax import diagnose
from ddvla_jax.tokenizer import ActionTokenizer


def test_chunk_target_pads_by_repeating_the_last_action():
  a = np.arange(10, dtype=np.float32).reshape(5, 2)
  np.testing.assert_array_equal(diagnose.chunk_target(a, 3, 4), a[[3, 4, 4, 4]])


class _Oracle:
  """Predicts the expert's chunk exactly on even rows and one bin off on odd rows."""
  horizon, step = 4, 7

  def __init__(self, episodes):
    self.action_tokenizer = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
    _, _, _, self.targets, _ = diagnose.heldout_rows(episodes, self.horizon, stride=3)
    self.seen = 0

  def infer(self, obs, rng, return_trace=False):
    import jax.numpy as jnp
    b = len(obs["instruction"])
    t = self.targets[self.seen:self.seen + b]
    tokens = np.asarray(self.action_tokenizer.tokenize_chunk(jnp.asarray(t)))
    odd = (np.arange(self.seen, self.seen + b) % 2 == 1)[:, None]
    # Every token of an odd row wrong, the gripper's too (its ids 0 and K-1 swapped: any other id
    # decodes to one of the two, and the metric reads the decoded actions).
    binary = np.tile(np.asarray(self.action_tokenizer.binary), self.horizon)
    wrong = np.where(binary, 255 - tokens, (tokens + 1) % 255)
    tokens = np.where(odd, wrong, tokens)
    self.seen += b
    actions = np.asarray(self.action_tokenizer.detokenize_chunk(jnp.asarray(tokens)))
    return (actions, tokens, None) if return_trace else actions


def test_heldout_accuracy_scores_exact_bins_per_dim():
  eps = tiny_episodes(per_task=1, steps=12, size=8)
  oracle = _Oracle(eps)
  r = diagnose.heldout_accuracy(oracle, eps, stride=3, batch_size=5)
  n = oracle.targets.shape[0]
  assert r["overall"]["rows"] == n == 3 * 4   # 3 demos x steps 0, 3, 6, 9
  assert r["overall"]["token_accuracy"] == pytest.approx(np.ceil(n / 2) / n)
  assert len(r["overall"]["token_accuracy_per_dim"]) == 7 and r["checkpoint_step"] == 7
  assert set(r["per_instruction"]) == {e["language_instruction"] for e in eps}
  with pytest.raises(ValueError, match="stride"):
    diagnose.heldout_rows(eps, 4, stride=0)


def _mjx_results(success_fn, suite="spatial", tasks=(0, 4)):
  """A valid MJX results dict whose (task, init) outcomes are success_fn(task_id, init_id) -> bool."""
  from ddvla_jax.evaluation import results as results_lib
  init_ids = list(range(50))
  rows = []
  for t in tasks:
    by_init = [int(bool(success_fn(t, i))) for i in init_ids]
    rows.append({"task_id": t, "name": f"t{t}", "instruction": "i", "episodes": 50, "successes": sum(by_init),
                 "success_rate": sum(by_init) / 50, "success_by_init": by_init, "decode_failures": 0})
  k = sum(r["successes"] for r in rows)
  r = {"benchmark": "mjx", "suite": suite, "perturbation": None, "tasks": rows, "success_rate": k / (50 * len(tasks)),
       "episodes": 50 * len(tasks), "seeds": {"rng": 0, "init_ids": init_ids}, "decoder": {},
       "checkpoint_step": 1, "device": "cpu:cpu", "date": "2026-12-22", "wall_time_s": 1.0, "decode_failures": 0}
  results_lib.validate(r)
  return r


def test_success_by_position_finds_the_body_that_decides_success(tmp_path):
  """Task 4 succeeds exactly when bowl_a sits at y > its mean, task 0 everywhere: the analysis names
  bowl_a.y (r > 0.8) for task 4, no body for task 0 (nothing to explain), and counts runs per init."""
  from ddvla_jax.envs.suite import init_layout
  from ddvla_jax.evaluation import layout
  ys = np.array([init_layout("spatial", 4, i)["bowl_a"][1] for i in range(50)])
  decide = lambda t, i: t == 0 or ys[i] > ys.mean()
  a = layout.analyse([_mjx_results(decide), _mjx_results(decide)])
  t0, t4 = a["tasks"]
  assert t4["best"] == "bowl_a.y" and t4["r"] > 0.8, t4["best"]
  assert t4["count_by_init"] == [2 * int(y > ys.mean()) for y in ys]
  assert t0["best"] is None and t0["r"] is None and t0["success_rate"] == 1.0
  assert max(abs(v) for v in t4["best_displacement_cm"]) <= 1.0 + 1e-6  # spatial noise: +-1 cm
  # Runs of different eval set-ups are refused; the CLI writes the JSON and the figure.
  with pytest.raises(Exception, match="differ in suite"):
    layout.analyse([_mjx_results(decide), _mjx_results(decide, tasks=(0, 5))])
  import json
  files = []
  for k in range(2):
    files.append(str(tmp_path / f"r{k}.json"))
    json.dump(_mjx_results(decide), open(files[-1], "w"))
  assert layout.main(files + [f"--out={tmp_path / 'out'}"]) == 0
  assert json.load(open(tmp_path / "out" / "by_position.json"))["tasks"][1]["best"] == "bowl_a.y"
  assert (tmp_path / "out" / "by_position.png").stat().st_size > 10_000
  assert layout.main([str(tmp_path / "missing.json"), f"--out={tmp_path / 'o2'}"]) == 2
