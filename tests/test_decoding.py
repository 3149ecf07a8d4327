"""Decoders with synthetic logits functions (no model)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ddvla_jax.decoding import (CANDIDATE_RULES, RANKINGS, DecodeConfig, decode, decode_autoregressive, decode_order,
                                decode_with_prefix)

B, L, K = 2, 56, 16


def _target(seed=0, b=B, l=L, k=K):
  return jax.random.randint(jax.random.key(seed), (b, l), 0, k, jnp.int32)


def _noisy_oracle(target, scale=6.0, noise=1.0, seed=1):
  """Logits peaked on `target`, with input-independent noise so confidences differ per position."""
  base = scale * jax.nn.one_hot(target, K) + noise * jax.random.normal(jax.random.key(seed), target.shape + (K,))
  return lambda tokens: base


_JITTED = {}


def _run(logits_fn, rng=0, config=DecodeConfig(), b=B, l=L, k=K, init_tokens=None):
  """Jitted `decode`, compiled once per (logits_fn, config, shapes) so repeated calls are cheap."""
  key = (logits_fn, config, b, l, k, init_tokens is None)
  if key not in _JITTED:
    _JITTED[key] = jax.jit(lambda rng, init: decode(logits_fn, rng, batch_size=b, length=l, num_classes=k,
                                                    config=config, init_tokens=init))
  return _JITTED[key](jax.random.key(rng), init_tokens)


def _commit_step(committed):
  return np.asarray(decode_order(committed))


def test_schedule_formula_and_counts_without_remasking():
  expected = [1, 1, 3, 3, 4, 5, 5, 6, 7, 7, 7, 7]
  n = [math.floor(56 * math.cos(math.pi / 2 * (k + 1) / 12)) for k in range(12)]
  assert np.diff([0] + [56 - x for x in n]).tolist() == expected
  _, trace = _run(_noisy_oracle(_target()), config=DecodeConfig(remask=False))
  counts = np.asarray(trace["committed"]).sum(-1)  # [T, B]
  for row in range(B):
    assert np.diff(np.concatenate([[0], counts[:, row]])).tolist() == expected
  # Committed positions stay committed and keep their token.
  c, t = np.asarray(trace["committed"]), np.asarray(trace["tokens"])
  assert np.all(c[1:] >= c[:-1])
  assert np.all(np.where(c[:-1], t[1:] == t[:-1], True))
  assert np.all(np.where(c, t < K, t == K))


@pytest.mark.parametrize("candidates", CANDIDATE_RULES)
@pytest.mark.parametrize("ranking", RANKINGS)
def test_oracle_recovered_and_everything_filled(candidates, ranking):
  # Row 0: a sharply peaked oracle (argmax, and the noisy_ranking rule's temperature-1
  # samples, are the target). Row 1: a weakly peaked model, so that re-masking
  # (eta_max = 1) re-opens commits. Both rows must end fully committed.
  target = _target(3)
  sharp = 50.0 * jax.nn.one_hot(target[0], K)
  weak = jax.random.normal(jax.random.key(1), (L, K))
  logits = jnp.stack([sharp, weak])
  cfg = DecodeConfig(tau0=0.0, ranking=ranking, candidates=candidates, remask=True, eta_max=1.0)
  tokens, trace = _run(lambda t: logits, config=cfg)
  tokens = np.asarray(tokens)
  assert tokens.shape == (B, L) and tokens.dtype == np.int32
  assert tokens.min() >= 0 and tokens.max() < K
  np.testing.assert_array_equal(tokens[0], np.asarray(target[0]))
  committed = np.asarray(trace["committed"])
  assert committed[-1].all()
  assert np.any(committed[:-1, 1] & ~committed[1:, 1])      # row 1 had commits re-opened
  assert np.all(committed[:-1, 0] <= committed[1:, 0])       # row 0 never did
  np.testing.assert_array_equal(np.asarray(trace["tokens"])[-1], tokens)
  for name, dtype in (("committed", bool), ("tokens", np.int32), ("confidence", np.float32),
                      ("score", np.float32), ("remasked", bool)):
    assert trace[name].shape == (12, B, L) and trace[name].dtype == dtype


def test_parallel_decoding_is_one_step_argmax():
  target = _target(4)
  calls = []
  base = _noisy_oracle(target, scale=3.0)
  def logits_fn(tokens):
    calls.append(tokens)
    return base(tokens)
  tokens, trace = _run(logits_fn, config=DecodeConfig(steps=1, tau0=0.0))
  assert len(calls) == 1 and trace["committed"].shape == (1, B, L)
  np.testing.assert_array_equal(np.asarray(tokens), np.argmax(np.asarray(base(None)), -1))


def test_remasking_reopens_a_commit_whose_probability_drops():
  # Position 0 is the most confident first (token 3). Once >= 20 positions are
  # committed, the model changes its mind there: token 5, p(3) ~ 0.
  l, k = 56, 8
  def logits_fn(tokens):
    n_committed = jnp.sum(tokens != k, axis=-1, keepdims=True)  # [B, 1]
    rest = jnp.broadcast_to(4.0 * jax.nn.one_hot(jnp.arange(l) % k, k), tokens.shape + (k,))
    early = 20.0 * jax.nn.one_hot(3, k)
    late = 20.0 * jax.nn.one_hot(5, k)
    pos0 = jnp.where((n_committed >= 20)[..., None], late, early)  # [B, 1, K]
    return rest.at[:, 0].set(pos0[:, 0])

  cfg = DecodeConfig(tau0=0.0, remask=True)
  tokens, trace = _run(logits_fn, config=cfg, b=1, l=l, k=k)
  committed = np.asarray(trace["committed"])[:, 0, 0]
  assert committed[0]                          # committed first ...
  reopened = np.flatnonzero(~committed)
  assert reopened.size == 1                    # ... re-masked exactly once ...
  assert int(tokens[0, 0]) == 5                # ... and refilled with the new belief.
  # Re-masked at the first step whose pass sees >= 20 commits (17 after step 5, 22 after step 6).
  assert reopened[0] == 7
  # Without re-masking the early (now wrong) commit persists.
  tokens_off, _ = _run(logits_fn, config=DecodeConfig(tau0=0.0, remask=False), b=1, l=l, k=k)
  assert int(tokens_off[0, 0]) == 3


def test_remasking_never_on_the_last_step_and_count_catches_up():
  # The model always disowns committed tokens: p(a_i) ~ 0 at every committed position.
  def logits_fn(tokens):
    masked = tokens == K
    disown = jax.nn.one_hot((tokens + 1) % K, K)
    fresh = jax.nn.one_hot(jnp.zeros_like(tokens), K)
    return 30.0 * jnp.where(masked[..., None], fresh, disown)

  T = 12
  _, trace = _run(logits_fn, config=DecodeConfig(tau0=0.0, remask=True))
  counts = np.asarray(trace["committed"]).sum(-1)[:, 0]
  n = [math.floor(L * math.cos(math.pi / 2 * (k + 1) / T)) for k in range(T)]
  # Step 0: nothing to re-mask (eta_0 = 0). Steps 1..T-2: kept L - n_k then every
  # earlier commit re-masked. Last step: everything filled, nothing re-masked.
  expected = [L - n[0]]
  for k in range(1, T - 1):
    expected.append(L - n[k] - expected[-1])
  expected.append(L)
  assert counts.tolist() == expected


def test_remasking_threshold_is_eta_max_k_over_T():
  # Every committed token keeps probability 0.3 under the model; eta_k = 0.5 k / 12
  # crosses 0.3 at k = 8 (eta_8 = 0.333 > 0.3; eta_7 = 0.292).
  p = 0.3
  def logits_fn(tokens):
    masked = tokens == K
    others = jnp.log((1 - p) / (K - 1))
    held = jnp.where(jax.nn.one_hot(jnp.minimum(tokens, K - 1), K) > 0, jnp.log(p), others)
    fresh = 30.0 * jax.nn.one_hot(jnp.zeros_like(tokens), K)
    return jnp.where(masked[..., None], fresh, held)

  _, trace = _run(logits_fn, config=DecodeConfig(tau0=0.0, remask=True, eta_max=0.5))
  counts = np.asarray(trace["committed"]).sum(-1)[:, 0]
  _, trace_off = _run(logits_fn, config=DecodeConfig(tau0=0.0, remask=False))
  counts_off = np.asarray(trace_off["committed"]).sum(-1)[:, 0]
  np.testing.assert_array_equal(counts[:8], counts_off[:8])
  assert counts[8] < counts_off[8]
  assert counts[-1] == L


def test_determinism_and_rng_dependence():
  fn = _noisy_oracle(_target(), scale=1.0)
  cfg = DecodeConfig(tau0=1.0)
  a, ta = _run(fn, rng=7, config=cfg)
  b, tb = _run(fn, rng=7, config=cfg)
  c, _ = _run(fn, rng=8, config=cfg)
  np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  for name in ta:
    np.testing.assert_array_equal(np.asarray(ta[name]), np.asarray(tb[name]))
  assert not np.array_equal(np.asarray(a), np.asarray(c))
  # tau0 = 0 with a non-random ranking: no dependence on the rng at all.
  cfg0 = DecodeConfig(tau0=0.0)
  np.testing.assert_array_equal(np.asarray(_run(fn, rng=1, config=cfg0)[0]), np.asarray(_run(fn, rng=2, config=cfg0)[0]))


def test_ties_break_to_the_lower_position():
  # Identical confidence everywhere: commits go left to right under max_confidence.
  l, k = 8, 4
  fn = lambda tokens: jnp.zeros(tokens.shape + (k,)).at[..., 1].set(2.0)
  _, trace = _run(fn, config=DecodeConfig(steps=8, schedule="linear", tau0=0.0, remask=False), b=1, l=l, k=k)
  np.testing.assert_array_equal(_commit_step(trace["committed"])[0], np.arange(l))


def test_random_ranking_differs_from_max_confidence():
  fn = _noisy_oracle(_target(), scale=3.0)
  _, t_conf = _run(fn, config=DecodeConfig(tau0=0.0, remask=False))
  _, t_rand = _run(fn, config=DecodeConfig(tau0=0.0, remask=False, ranking="random"))
  order_conf = _commit_step(t_conf["committed"])
  order_rand = _commit_step(t_rand["committed"])
  assert not np.array_equal(order_conf, order_rand)
  # Max-confidence commits in order of the (input-independent) confidence.
  conf = np.asarray(t_conf["confidence"])[0]
  for row in range(B):
    assert _is_sorted_by_groups(order_conf[row], conf[row])
    assert not _is_sorted_by_groups(order_rand[row], conf[row])


def _is_sorted_by_groups(step, conf):
  """Every position committed earlier is at least as confident as any committed later."""
  for s in np.unique(step):
    if step[step > s].size and conf[step == s].min() < conf[step > s].max():
      return False
  return True


def test_confidence_gap_orders_by_p1_minus_p2():
  # 4 positions, 4 steps, one commit per step (linear schedule). Max prob and
  # gap rank the positions in opposite orders.
  probs = np.array([[0.50, 0.49, 0.01],    # max 0.50, gap 0.01
                    [0.48, 0.44, 0.08],    # max 0.48, gap 0.04
                    [0.46, 0.36, 0.18],    # max 0.46, gap 0.10
                    [0.44, 0.28, 0.28]])   # max 0.44, gap 0.16
  probs = probs / probs.sum(-1, keepdims=True)
  top = np.sort(probs, -1)[:, ::-1]
  gap, mx = top[:, 0] - top[:, 1], top[:, 0]
  logits = jnp.asarray(np.log(probs), jnp.float32)[None]
  fn = lambda tokens: logits
  cfg = dict(steps=4, schedule="linear", tau0=0.0, remask=False)
  _, t_gap = _run(fn, config=DecodeConfig(ranking="confidence_gap", **cfg), b=1, l=4, k=3)
  _, t_max = _run(fn, config=DecodeConfig(ranking="max_confidence", **cfg), b=1, l=4, k=3)
  np.testing.assert_array_equal(_commit_step(t_gap["committed"])[0], np.argsort(np.argsort(-gap)))
  np.testing.assert_array_equal(_commit_step(t_max["committed"])[0], np.argsort(np.argsort(-mx)))
  assert not np.array_equal(np.argsort(-gap), np.argsort(-mx))


def test_noisy_ranking_samples_at_temperature_one():
  # With tau0 = 0 the tempered rule is argmax; noisy_ranking still samples candidates at temperature 1.
  fn = _noisy_oracle(_target(), scale=0.0, noise=0.5)
  argmax = np.argmax(np.asarray(fn(None)), -1)
  design, _ = _run(fn, config=DecodeConfig(tau0=0.0))
  maskgit, trace = _run(fn, config=DecodeConfig(tau0=0.0, candidates="noisy_ranking", remask=False))
  np.testing.assert_array_equal(np.asarray(design), argmax)
  assert not np.array_equal(np.asarray(maskgit), argmax)
  assert np.asarray(trace["committed"])[-1].all()


def test_whole_decode_traces_logits_fn_once_and_compiles_once():
  traces = {"logits_fn": 0, "decode": 0}
  base = _noisy_oracle(_target(), scale=2.0)
  def logits_fn(tokens):
    traces["logits_fn"] += 1
    return base(tokens)

  @jax.jit
  def run(rng):
    traces["decode"] += 1
    return decode(logits_fn, rng, batch_size=B, length=L, num_classes=K, config=DecodeConfig())

  a, _ = run(jax.random.key(0))
  b, _ = run(jax.random.key(1))
  jax.block_until_ready(b)
  assert traces == {"logits_fn": 1, "decode": 1}
  assert not np.array_equal(np.asarray(a), np.asarray(b))


def test_whole_decode_is_one_loop_in_the_jaxpr():
  jaxpr = jax.make_jaxpr(lambda rng: decode(_noisy_oracle(_target()), rng, batch_size=B, length=L,
                                             num_classes=K))(jax.random.key(0))
  loops = [e for e in jaxpr.jaxpr.eqns if e.primitive.name in ("scan", "while")]
  assert len(loops) == 1


def test_init_tokens_are_kept_and_schedule_spreads_over_the_rest():
  target = _target(5)
  init = np.full((B, L), K, np.int32)
  init[:, :28] = (np.asarray(target[:, :28]) + 1) % K   # given tokens the model disagrees with
  tokens, trace = _run(_noisy_oracle(target, scale=20.0), config=DecodeConfig(tau0=0.0, eta_max=1.0),
                       init_tokens=jnp.asarray(init))
  tokens = np.asarray(tokens)
  np.testing.assert_array_equal(tokens[:, :28], init[:, :28])       # fixed, never re-masked
  np.testing.assert_array_equal(tokens[:, 28:], np.asarray(target)[:, 28:])
  counts = np.asarray(trace["committed"]).sum(-1)[:, 0] - 28
  n = [math.floor(28 * math.cos(math.pi / 2 * (k + 1) / 12)) for k in range(12)]
  assert counts.tolist() == [28 - x for x in n]


def test_autoregressive_oracle_left_to_right_in_one_loop():
  target = _target(6)
  traces = [0]
  def step_fn(carry, prev, i):
    traces[0] += 1
    calls, ok = carry
    expected_prev = jnp.where(i == 0, K, target[:, jnp.maximum(i - 1, 0)])
    ok = ok & jnp.all(prev == expected_prev)
    logits = 20.0 * jax.nn.one_hot(target[:, i], K) + jax.random.normal(jax.random.key(9), (B, K))
    return logits, (calls + 1, ok)

  run = jax.jit(lambda rng: decode_autoregressive(step_fn, rng, (jnp.int32(0), jnp.bool_(True)), batch_size=B,
                                                  length=L, num_classes=K))
  tokens, (calls, ok) = run(jax.random.key(0))
  np.testing.assert_array_equal(np.asarray(tokens), np.asarray(target))
  assert int(calls) == L and bool(ok) and traces[0] == 1
  run(jax.random.key(1))
  assert traces[0] == 1
  jaxpr = jax.make_jaxpr(run)(jax.random.key(0))
  assert "while" in str(jaxpr) or "scan" in str(jaxpr)


def test_autoregressive_sampling_depends_on_rng():
  logits = jnp.zeros((B, K))
  step_fn = lambda carry, prev, i: (logits, carry)
  jitted = {t: jax.jit(lambda rng, t=t: decode_autoregressive(step_fn, rng, (), batch_size=B, length=L,
                                                               num_classes=K, temperature=t)[0])
            for t in (0.0, 1.0)}
  run = lambda seed, t: jitted[t](jax.random.key(seed))
  np.testing.assert_array_equal(np.asarray(run(0, 1.0)), np.asarray(run(0, 1.0)))
  assert not np.array_equal(np.asarray(run(0, 1.0)), np.asarray(run(1, 1.0)))
  assert np.all(np.asarray(run(1, 0.0)) == 0)


def test_decode_with_prefix_runs_prefix_once_and_reuses_cache():
  target = _target(7)
  counts = {"prefix": 0, "actions": 0}
  def prefix_fn():
    counts["prefix"] += 1
    return {"kv": 20.0 * jax.nn.one_hot(target, K)}
  def actions_fn(cache, tokens):
    counts["actions"] += 1
    return cache["kv"] + 0.0 * tokens[..., None]

  run = jax.jit(lambda rng: decode_with_prefix(prefix_fn, actions_fn, rng, batch_size=B, length=L, num_classes=K,
                                               config=DecodeConfig(tau0=0.0)))
  tokens, trace = run(jax.random.key(0))
  np.testing.assert_array_equal(np.asarray(tokens), np.asarray(target))
  assert counts == {"prefix": 1, "actions": 1} and trace["committed"].shape[0] == 12
  # Eagerly, too: the prefix runs once while the loop makes its 12 passes.
  counts.update(prefix=0, actions=0)
  decode_with_prefix(prefix_fn, actions_fn, jax.random.key(0), batch_size=B, length=L, num_classes=K)
  assert counts["prefix"] == 1


def test_config_roundtrip_and_validation():
  cfg = DecodeConfig(steps=4, ranking="random", candidates="noisy_ranking", remask=False)
  assert DecodeConfig.from_dict(cfg.to_dict()) == cfg
  hash(cfg)
  bad = [("steps", 0), ("steps", 2.0), ("schedule", "cosinus"), ("tau0", -1.0), ("temperature", "cosine"),
         ("ranking", "max"), ("remask", 1), ("eta_max", 1.5), ("candidates", "paper")]
  for field, value in bad:
    with pytest.raises(ValueError, match=field):
      DecodeConfig(**{field: value})
  with pytest.raises(ValueError, match="unknown keys.*'stpes'"):
    DecodeConfig.from_dict({"stpes": 3})


def test_bad_inputs_raise_named_errors():
  fn = _noisy_oracle(_target())
  kw = dict(batch_size=B, length=L, num_classes=K)
  with pytest.raises(ValueError, match=r"logits_fn must return float logits of shape \(2, 56, 16\).*\(2, 56, 17\)"):
    decode(lambda t: jnp.zeros((B, L, K + 1)), jax.random.key(0), **kw)
  with pytest.raises(ValueError, match="logits_fn.*int32"):
    decode(lambda t: jnp.zeros((B, L, K), jnp.int32), jax.random.key(0), **kw)
  with pytest.raises(ValueError, match=r"init_tokens ids must lie in \[0, 16\].*max 17"):
    decode(fn, jax.random.key(0), init_tokens=jnp.full((B, L), K + 1, jnp.int32), **kw)
  with pytest.raises(ValueError, match=r"init_tokens.*min -1"):
    decode(fn, jax.random.key(0), init_tokens=jnp.full((B, L), -1, jnp.int32), **kw)
  with pytest.raises(ValueError, match=r"init_tokens must be an int array of shape \[B=2, L=56\].*\(2, 55\)"):
    decode(fn, jax.random.key(0), init_tokens=jnp.zeros((B, L - 1), jnp.int32), **kw)
  with pytest.raises(ValueError, match="init_tokens.*float32"):
    decode(fn, jax.random.key(0), init_tokens=jnp.zeros((B, L), jnp.float32), **kw)
  with pytest.raises(ValueError, match="length must be a positive int"):
    decode(fn, jax.random.key(0), batch_size=B, length=0, num_classes=K)
  with pytest.raises(ValueError, match="rng must be a PRNG key"):
    decode(fn, 0, **kw)
  with pytest.raises(ValueError, match="config must be a DecodeConfig"):
    decode(fn, jax.random.key(0), config={"steps": 3}, **kw)
  step_fn = lambda carry, prev, i: (jnp.zeros((B, L, K)), carry)
  with pytest.raises(ValueError, match=r"step_fn must return float logits of shape \(2, 16\)"):
    decode_autoregressive(step_fn, jax.random.key(0), (), **kw)
  with pytest.raises(ValueError, match="temperature must be"):
    decode_autoregressive(step_fn, jax.random.key(0), (), temperature=-1.0, **kw)
  with pytest.raises(ValueError, match=r"start_token must be an int in \[0, 16\]"):
    decode_autoregressive(step_fn, jax.random.key(0), (), start_token=17, **kw)
  # Raw uint32[2] keys are accepted too.
  decode(fn, jax.random.PRNGKey(0), config=DecodeConfig(steps=2), **kw)


def test_decode_order_counts_the_final_commit():
  committed = np.array([[False, True, False], [True, True, False], [False, True, True], [True, True, True]])
  np.testing.assert_array_equal(np.asarray(decode_order(jnp.asarray(committed)[:, None])), [[3, 0, 2]])


def test_keep_top_ties_and_nan():
  from ddvla_jax.decoding import _keep_top
  score = jnp.asarray([[0.5, jnp.nan, 0.5, jnp.inf, 0.1]])
  np.testing.assert_array_equal(np.asarray(_keep_top(score, jnp.asarray([2]))), [[True, False, False, True, False]])
  np.testing.assert_array_equal(np.asarray(_keep_top(score, jnp.asarray([4]))), [[True, False, True, True, True]])


# ----------------------------------------------------------------------------- exact schedule counts

_PI = __import__("decimal").Decimal("3.14159265358979323846264338327950288419716939937510582097494459")


def _dec_cos(x):
  """cos(x) for a Decimal x in [0, pi/2] to ~50 digits (Taylor series; the exact reference)."""
  import decimal
  with decimal.localcontext() as ctx:
    ctx.prec = 60
    term, total, n = decimal.Decimal(1), decimal.Decimal(1), 0
    while abs(term) > decimal.Decimal(10) ** -55:
      n += 2
      term = -term * x * x / ((n - 1) * n)
      total += term
    return total


def _reference_counts(schedule, steps, max_u):
  """[T, U+1] n_k = the largest n with n <= U gamma((k+1)/T), decided without floats."""
  import decimal
  from fractions import Fraction
  out = np.zeros((steps, max_u + 1), np.int64)
  for k in range(steps - 1):
    j = k + 1
    with decimal.localcontext() as ctx:
      ctx.prec = 60
      cos = _dec_cos(_PI / 2 * j / steps) if schedule == "cosine" else None
    for u in range(max_u + 1):
      if schedule == "linear":
        n = math.floor(Fraction(u * (steps - j), steps))
      elif schedule == "square":
        n = math.floor(u * (1 - Fraction(j, steps) ** 2))
      elif schedule == "sqrt":  # n <= u (1 - sqrt(j/T))  <=>  (u - n)^2 T >= u^2 j
        ok = lambda n: 0 <= n <= u and (u - n) ** 2 * steps >= u * u * j  # noqa: E731
        n = max(0, math.floor(u * (1 - math.sqrt(j / steps))) - 1)  # a guess; the predicate decides
        while ok(n + 1):
          n += 1
        while n > 0 and not ok(n):
          n -= 1
      elif schedule == "constant_one":
        n = u
      else:
        with decimal.localcontext() as ctx:
          ctx.prec = 60
          x = u * cos
          # Exact integers (cos(pi/3) = 1/2) come out a hair off in any finite precision.
          n = int((x + decimal.Decimal(10) ** -40).to_integral_value(decimal.ROUND_FLOOR))
      out[k, u] = n
  return out


@pytest.mark.parametrize("schedule", ["cosine", "linear", "sqrt", "square", "constant_one"])
def test_schedule_counts_are_exact_on_the_grid(schedule):
  from ddvla_jax.decoding import schedule_counts
  for steps in range(1, 33):  # U <= 300 covers every L <= 300 (the table depends on U only)
    ref = _reference_counts(schedule, steps, 300)
    np.testing.assert_array_equal(schedule_counts(schedule, steps, 300), ref,
                                  err_msg=f"{schedule} T={steps}")
  np.testing.assert_array_equal(schedule_counts(schedule, 13, 117), _reference_counts(schedule, 13, 117))


def test_schedule_count_regression_and_decode_uses_it():
  from ddvla_jax.decoding import schedule_counts
  # L = 117, T = 13, k = 10: 117 cos(11 pi / 26) = 27.99993, so 27 stay masked; the float32 ratio
  # plus the old 1e-6 slack floored to 28.
  old = math.floor(117 * (float(np.cos(np.float32(0.5 * np.pi) * np.float32(11 / 13))) + 1e-6))
  assert old == 28 and schedule_counts("cosine", 13, 117)[10, 117] == 27
  assert schedule_counts("cosine", 12, 56)[7, 56] == 28  # cos(pi/3) = 1/2 exactly: 28, not 27
  l, k = 117, 16
  target = jax.random.randint(jax.random.key(9), (1, l), 0, k, jnp.int32)
  base = 6.0 * jax.nn.one_hot(target, k) + jax.random.normal(jax.random.key(3), (1, l, k))
  _, trace = _run(lambda tokens: base, config=DecodeConfig(steps=13, remask=False), b=1, l=l, k=k)
  committed = np.asarray(trace["committed"]).sum(-1)[:, 0]
  np.testing.assert_array_equal(committed, l - schedule_counts("cosine", 13, l)[:, l])
  assert committed[10] == l - 27


def test_decode_config_reads_the_pre_rename_variant_key():
  """Workdirs and configs written before `candidates` existed said variant=design|maskgit."""
  assert DecodeConfig.from_dict({"variant": "design"}) == DecodeConfig(candidates="tempered")
  assert DecodeConfig.from_dict({"steps": 4, "variant": "maskgit"}) == DecodeConfig(steps=4, candidates="noisy_ranking")
  with pytest.raises(ValueError, match="candidates"):
    DecodeConfig(candidates="design")


def test_remask_scope_kept_rechecks_this_steps_commits_and_trace_counts_them():
  # A flat model (max_k p = 1/K = 0.125 everywhere) with eta_max = 1: eta_k = k / 12 exceeds
  # 0.125 from step 2 on. "earlier" then re-opens the positions committed before the step and
  # keeps the step's fresh commits; "kept" re-opens the fresh commits too, so nothing stays
  # committed from step 2 until the last step, which fills every position.
  l, k = 16, 8
  flat = lambda tokens: jnp.zeros(tokens.shape + (k,))
  for scope in ("earlier", "kept"):
    cfg = DecodeConfig(tau0=0.0, remask=True, eta_max=1.0, remask_scope=scope)
    tokens, trace = _run(flat, config=cfg, b=1, l=l, k=k)
    committed, remasked = np.asarray(trace["committed"])[:, 0], np.asarray(trace["remasked"])[:, 0]
    assert committed[-1].all() and not remasked[-1].any() and not remasked[:2].any()
    if scope == "earlier":
      for step in range(2, 11):
        np.testing.assert_array_equal(remasked[step], committed[step - 1])  # exactly the earlier commits
        assert committed[step].any() and not (committed[step] & committed[step - 1]).any()
    else:
      assert not committed[2:-1].any() and remasked[2:-1].any()
  # Re-masking off: the trace says no position was re-masked.
  _, trace = _run(flat, config=DecodeConfig(tau0=0.0, remask=False), b=1, l=l, k=k)
  assert not np.asarray(trace["remasked"]).any()


def test_remask_scope_is_checked_and_old_configs_load():
  with pytest.raises(ValueError, match="remask_scope"):
    DecodeConfig(remask_scope="all")
  old = DecodeConfig().to_dict()
  del old["remask_scope"]  # a spec written before the option existed
  assert DecodeConfig.from_dict(old).remask_scope == "earlier"
