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
