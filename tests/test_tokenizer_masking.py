import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax import masking
from ddvla_jax.tokenizer import ActionTokenizer


def _actions(rng, n=2000):
  a = rng.normal(size=(n, 7)).astype(np.float32) * np.array([0.3, 0.2, 0.5, 0.05, 0.1, 0.2, 1.0], np.float32)
  a[:, 6] = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
  return a


def test_round_trip_within_half_bin():
  rng = np.random.default_rng(0)
  a = _actions(rng)
  tok = ActionTokenizer.fit(a, binary_dims=(6,))
  ids = tok.encode(a)
  assert ids.dtype == jnp.int32 and int(ids.min()) >= 0 and int(ids.max()) < 256
  back = np.asarray(tok.decode(ids))
  low, high = np.asarray(tok.low), np.asarray(tok.high)
  inside = (a >= low) & (a <= high)
  err = np.abs(back - a)
  half = np.asarray(tok.bin_width) / 2 + 1e-6
  assert np.all(err[:, :6][inside[:, :6]] <= np.broadcast_to(half[:6], err[:, :6].shape)[inside[:, :6]])
  # Gripper is binary: exactly two ids, decoded back to -1/+1 exactly.
  assert set(np.unique(np.asarray(ids[:, 6]))) == {0, 255}
  np.testing.assert_array_equal(back[:, 6], a[:, 6])


def test_clipping_and_extremes():
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7), binary_dims=(6,))
  ids = tok.encode(jnp.array([[5.0, -5.0, 1.0, -1.0, 0.0, 0.999, 0.3]]))
  np.testing.assert_array_equal(np.asarray(ids), [[255, 0, 255, 0, 128, 255, 255]])


def test_chunk_time_major_and_json():
  rng = np.random.default_rng(1)
  tok = ActionTokenizer.fit(_actions(rng))
  a = jnp.asarray(_actions(rng, 16).reshape(2, 8, 7))
  ids = tok.encode(a)
  flat = tok.chunk(ids)
  assert flat.shape == (2, 56)
  # token l = h*D + d
  assert int(flat[1, 3 * 7 + 2]) == int(ids[1, 3, 2])
  np.testing.assert_array_equal(np.asarray(tok.unchunk(flat)), np.asarray(ids))
  tok2 = ActionTokenizer.from_json(json.dumps(json.loads(tok.to_json())))
  np.testing.assert_array_equal(np.asarray(tok2.tokenize_chunk(a)), np.asarray(flat))
  # jit-able as a pytree argument.
  out = jax.jit(lambda t, x: t.detokenize_chunk(t.tokenize_chunk(x)))(tok, a)
  assert out.shape == (2, 8, 7)


def test_tokenizer_bad_input():
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7))
  with pytest.raises(ValueError, match=r"D=7"):
    tok.encode(jnp.zeros((3, 6)))
  with pytest.raises(ValueError, match="NaN"):
    ActionTokenizer.fit(np.full((4, 7), np.nan))
  with pytest.raises(ValueError, match="binary_dims"):
    ActionTokenizer.from_stats(-np.ones(7), np.ones(7), binary_dims=(9,))
  with pytest.raises(ValueError, match="multiple of D=7"):
    tok.unchunk(jnp.zeros((2, 55), jnp.int32))
  with pytest.raises(ValueError, match="lacks keys"):
    ActionTokenizer.from_dict({"low": [0.0]})


def _segments(p, l, pad_at_end=0):
  seg = np.array([[0] * p + [1] * l + [0] * pad_at_end])
  valid = np.array([[True] * (p + l) + [False] * pad_at_end])
  return jnp.asarray(seg), jnp.asarray(valid)


def test_prefix_causal_actions_bidirectional():
  p, l = 4, 3
  seg = jnp.asarray([[0] * p + [1] * l])
  valid = jnp.asarray([[True, False, True, True] + [True] * l])  # one padded prefix slot
  m = np.asarray(masking.attention_mask(seg, valid))[0]
  # prefix rows: causal over valid prefix keys, never see actions
  assert m[3, :4].tolist() == [True, False, True, True]
  assert not m[2, 3] and not m[:4, 4:].any()
  # action rows: all valid prefix + all actions
  assert m[4:, :].tolist() == [[True, False, True, True, True, True, True]] * l
  # padded query row sees only itself
  assert m[1].tolist() == [False, True, False, False, False, False, False]


def test_prefix_bidirectional_lets_the_prefix_see_all_of_itself_and_never_the_actions():
  p, l = 4, 3
  seg = jnp.asarray([[0] * p + [1] * l])
  valid = jnp.asarray([[True, False, True, True] + [True] * l])  # one padded prefix slot
  m = np.asarray(masking.attention_mask(seg, valid, "prefix_bidirectional"))[0]
  default = np.asarray(masking.attention_mask(seg, valid))[0]
  # prefix rows: every valid prefix key, later ones included (the default sees earlier ones only)
  assert m[0, :4].tolist() == [True, False, True, True] and default[0, :4].tolist() == [True, False, False, False]
  assert not m[:4, 4:].any()                                  # never the actions: the cache stays exact
  np.testing.assert_array_equal(m[4:], default[4:])            # action rows as in the default
  # the cached action pass gives the same rows in both modes
  kv_seg, kv_valid = jnp.asarray([[0, 0, 0, 1, 1, 1]]), jnp.asarray([[True] * 5 + [False]])
  a, b = (np.asarray(masking.attention_mask(jnp.ones((1, 2), jnp.int32), jnp.ones((1, 2), bool), mode,
                                             kv_segment_ids=kv_seg, kv_valid=kv_valid, q_offset=3))
          for mode in ("prefix_bidirectional", "prefix_causal_actions_bidirectional"))
  np.testing.assert_array_equal(a, b)


def test_other_modes_and_cache_form():
  seg, valid = _segments(3, 2)
  full = np.asarray(masking.attention_mask(seg, valid, "full_bidirectional"))[0]
  assert full.all()
  causal = np.asarray(masking.attention_mask(seg, valid, "causal"))[0]
  np.testing.assert_array_equal(causal, np.tril(np.ones((5, 5), bool)))
  # Cached action pass: 2 queries (actions) over a 6-slot buffer whose last slot is unused.
  kv_seg = jnp.asarray([[0, 0, 0, 1, 1, 1]])
  kv_valid = jnp.asarray([[True] * 5 + [False]])
  m = masking.attention_mask(jnp.ones((1, 2), jnp.int32), jnp.ones((1, 2), bool),
                             kv_segment_ids=kv_seg, kv_valid=kv_valid, q_offset=3)
  assert np.asarray(m)[0].tolist() == [[True] * 5 + [False]] * 2
  with pytest.raises(ValueError, match="mode='bogus'"):
    masking.attention_mask(seg, valid, "bogus")
  with pytest.raises(ValueError, match=r"\[B, S\]"):
    masking.attention_mask(jnp.zeros((5,)), jnp.ones((5,), bool))


def test_schedules():
  t = jnp.linspace(0, 1, 5)
  np.testing.assert_allclose(masking.mask_ratio("cosine", t), np.cos(np.pi / 2 * np.linspace(0, 1, 5)), atol=1e-6)
  np.testing.assert_allclose(masking.mask_ratio("linear", t), 1 - np.linspace(0, 1, 5), atol=1e-6)
  for name in masking.SCHEDULES:
    if name != "constant_one":
      assert float(masking.mask_ratio(name, 0.0)) == pytest.approx(1.0)
      assert float(masking.mask_ratio(name, 1.0)) == pytest.approx(0.0, abs=1e-6)
  with pytest.raises(ValueError, match="schedule='cos'"):
    masking.mask_ratio("cos", t)


def test_corrupt_counts_and_distribution():
  b, l = 4096, 56
  tokens = jnp.tile(jnp.arange(l, dtype=jnp.int32)[None], (b, 1)) % 256
  inputs, loss_mask = masking.corrupt(tokens, jax.random.key(0), mask_id=256)
  n = np.asarray(loss_mask.sum(-1))
  assert n.min() >= 1 and n.max() <= l
  np.testing.assert_array_equal(np.asarray(inputs == 256), np.asarray(loss_mask))
  np.testing.assert_array_equal(np.asarray(jnp.where(loss_mask, tokens, inputs)), np.asarray(tokens))
  # E[cos(pi/2 u)] = 2/pi: mean mask ratio close to 0.637.
  assert abs(n.mean() / l - 2 / np.pi) < 0.02
  # Positions are uniform: every column masked about equally often.
  col = np.asarray(loss_mask.mean(0))
  assert col.max() - col.min() < 0.1
  _, all_mask = masking.corrupt(tokens[:8], jax.random.key(1), mask_id=256, schedule="constant_one")
  assert bool(all_mask.all())
  with pytest.raises(ValueError, match=r"\[B, L\]"):
    masking.corrupt(tokens[0], jax.random.key(0), 256)


def test_soft_targets_are_hl_gauss_around_the_continuous_bin_coordinate():
  """HL-Gauss rows: sum 1, peak at the token's own bin, symmetric about a bin centre (an off-by-half
  centre is not), the Gaussian's own bin masses, renormalized at the range's ends, one-hot grippers."""
  import math
  k = 256
  tok = ActionTokenizer.from_stats(-np.ones(7), np.ones(7), binary_dims=(6,))
  centre = lambda j: (j + 0.5) * 2.0 / k - 1.0
  edge = lambda j: j * 2.0 / k - 1.0
  rng = np.random.default_rng(0)
  rand = rng.uniform(-1, 1, (3, 2, 7)).astype(np.float32)
  rand[..., 6] = rng.choice([-1.0, 0.2, 1.0], (3, 2))
  p = np.asarray(tok.soft_targets(rand, 2.0))
  assert p.shape == (3, 14, k) and p.dtype == np.float32 and p.min() >= 0
  np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-5)
  ids = np.asarray(tok.tokenize_chunk(rand))
  np.testing.assert_array_equal(p.argmax(-1), ids)
  grip = np.arange(14) % 7 == 6                       # time-major: l = h * D + d
  np.testing.assert_array_equal(p[:, grip], np.eye(k, dtype=np.float32)[ids[:, grip]])
  # One row at a bin centre, one at a bin edge, one at +1 (clipped beyond it), sigma = 1.
  a = np.zeros((1, 1, 7), np.float32)
  a[0, 0, :5] = [centre(100), edge(60), 1.0, 1.7, centre(0)]
  q = np.asarray(tok.soft_targets(a, 1.0))[0]
  phi = lambda z: 0.5 * (1 + math.erf(z / math.sqrt(2)))
  for m in range(6):
    assert q[0, 100 - m] == pytest.approx(q[0, 100 + m], rel=1e-4, abs=1e-9)
    assert q[1, 59 - m] == pytest.approx(q[1, 60 + m], rel=1e-4, abs=1e-9)
    assert q[0, 100 + m] == pytest.approx(phi(m + 0.5) - phi(m - 0.5), rel=1e-4, abs=1e-7)
  assert q[0].argmax() == 100 and q[0, 101] < q[0, 100]
  # At +1 the Gaussian's upper half lies past the last bin: renormalized, it doubles.
  assert q[2, k - 1] == pytest.approx(2 * (phi(0.0) - phi(-1.0)), rel=1e-4) and q[2].argmax() == k - 1
  np.testing.assert_array_equal(q[3], q[2])
  # At bin 0's centre the mass below 0 is renormalized away.
  z = phi(0.5) - phi(-0.5) + sum(phi(m + 0.5) - phi(m - 0.5) for m in range(1, 8))
  assert q[4, 0] == pytest.approx((phi(0.5) - phi(-0.5)) / z, rel=1e-4)
