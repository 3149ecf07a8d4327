"""One normalizer: the training pipeline and the served policy feed the model the same proprio."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from _fixtures import INSTRUCTIONS, tiny_episodes
from ddvla_jax import text
from ddvla_jax.data import pipeline, stats as stats_lib
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.normalize import Normalizer
from ddvla_jax.policy import Policy
from ddvla_jax.tokenizer import ActionTokenizer


def test_numpy_and_jax_paths_agree_and_masked_dims_pass_through():
  n = Normalizer(low=[0.0, -1.0, 2.0], high=[2.0, 1.0, 2.0], mask=[True, False, True])
  x = np.array([[1.0, 5.0, 7.0], [3.0, -5.0, 2.0]], np.float32)
  y = n(x)
  assert isinstance(y, np.ndarray)
  np.testing.assert_allclose(y, [[0.0, 5.0, 1.0], [1.0, -5.0, -1.0]])  # dim 2: constant -> unit range
  np.testing.assert_allclose(np.asarray(jax.jit(n)(jnp.asarray(x))), y)
  assert Normalizer.from_dict(n.to_dict()) == n
  with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
    n(np.zeros((2, 4)))
  with pytest.raises(ValueError, match="lack"):
    Normalizer.from_stats({"q01": [0.0], "q99": [1.0]})


def test_a_masked_proprio_dim_reaches_the_model_identically_in_training_and_serving(tiny_vla_params):
  episodes = tiny_episodes(per_task=1, steps=8)
  st = stats_lib.compute_stats(pipeline.as_source(episodes))
  st["proprio"]["mask"] = [True] * 7 + [False]  # e.g. a dim the dataset says to leave raw
  ds = pipeline.WindowDataset(episodes, horizon=2, stats=st)
  cfg = vla_lib.preset("tiny", num_views=1, horizon=2)
  tok = ActionTokenizer.from_stats(st["action"]["q01"], st["action"]["q99"])
  instr = [INSTRUCTIONS[0]]
  policy = Policy(params=tiny_vla_params, config=cfg, action_tokenizer=tok,
                  text_tokenizer=text.BuiltinTextTokenizer.build_for_prompts(instr), norm_stats=st)
  raw = np.concatenate([e["state"] for e in episodes], 0)
  trained = np.concatenate(ds._proprio, 0)
  ids, valid = policy.encode_instructions(instr * len(raw))
  images = np.zeros((len(raw), 1, 32, 32, 3), np.uint8)
  served = np.asarray(policy.model_inputs(jnp.asarray(images), jnp.asarray(raw), ids, valid)["proprio"])
  np.testing.assert_allclose(served, trained, rtol=1e-6, atol=1e-6)  # XLA vs numpy rounding only
  # The masked dim is raw in both (the old serving path normalized it anyway).
  np.testing.assert_array_equal(served[:, 7], raw[:, 7].astype(np.float32))
  assert np.abs(raw[:, 7]).max() > 0
