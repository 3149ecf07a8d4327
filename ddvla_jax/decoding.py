"""Action-token decoders, each a single `jax.lax.fori_loop` (docs/design.md, "Decoding").

* `decode`: discrete-diffusion decoding with adaptive order and secondary
  re-masking (paper Sec. "Adaptive Decoding and Secondary Re-Masking").
  `steps=1` is one-shot parallel decoding; `ranking="random"` is the
  random-order baseline; `candidates="noisy_ranking"` is the released code's rule.
* `decode_with_prefix`: the same with a prefix KV cache computed once and
  reused by all T action passes.
* `decode_autoregressive`: left-to-right decoding over L steps with a cache
  carried by the caller's `step_fn` (the AR baseline, and the FAST head).
* `decode_flow` / `decode_flow_with_prefix`: Euler integration of the flow
  head's velocity from noise (t = 1) to actions (t = 0) in `steps` steps.

The decoders are model-agnostic: they see the model only as `logits_fn`,
`actions_fn` or `step_fn`. The [MASK] id is `num_classes` (K), one past the
last action bin.

Decoding step k = 0..T-1 of `decode` (`candidates="tempered"`, the default):
  1. one pass: p_i = softmax(logits_fn(tokens))_i for every position i;
  2. candidates for masked positions: Gumbel-max samples at temperature
     tau_k = tau0 * (1 - k/T) ("linear") or tau0 ("fixed"); tau = 0 is argmax;
     committed positions keep their token;
  3. score: max_k p_i ("max_confidence"), p_(1) - p_(2) ("confidence_gap")
     or U(0, 1) ("random"); committed positions score +inf;
  4. keep the top L - n_k positions by score (ties: lower position first),
     mask the rest; n_k = floor(U * gamma((k+1)/T)) with gamma =
     `masking.mask_ratio(schedule, .)` and U the number of initially masked
     positions (L when decoding from scratch); n_{T-1} = 0. The counts are
     exact (`schedule_counts`, a trace-time table over U), not a float32
     floor that can land one off;
  5. re-masking (`remask=True`, not on the last step): a position committed
     before step k (not a fixed `init_tokens` entry) whose current probability
     p_i(a_i) is below eta_k = eta_max * k / T becomes [MASK] again
     (`remask_scope="earlier"`, the default). `remask_scope="kept"` is the
     literal reading of the paper's R_t = {i in K_t : s_t,i < eta_t}: every
     position kept after step 4, this step's commits included, whose max_k p_i
     is below eta_k.

Re-masking and the count: step 4 never drops a committed position (they
score +inf), so after step k exactly L - n_k positions are committed before
re-masking and L - n_k - r_k after it (r_k re-masked). The re-masked
positions are ordinary masked positions at step k + 1, where the kept count
L - n_{k+1} is again measured over all L positions, so they are refilled
(by whichever masked positions then score highest) and the schedule catches
up. The last step has n = 0 and no re-masking: every position is filled.
Freshly sampled tokens are not checked in the step that commits them; the
check reads the model's re-assessment of a token at a later pass (the paper:
"another lightweight check on previously committed tokens").

`candidates="noisy_ranking"` (the released PyTorch code, MaskGIT's rule): candidates are sampled at
temperature 1, and the ranking score is log s_i + tau'_k * g_i with Gumbel
noise g_i and tau'_k = tau0 * (1 - (k+1)/T) ("linear") or tau0 ("fixed");
s_i is the probability of the sampled candidate ("max_confidence"), the gap
p_(1) - p_(2) ("confidence_gap") or U(0, 1) ("random"). Steps 4 and 5 are
shared.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax._config_io import check_keys
from ddvla_jax.masking import SCHEDULES, _check_choice
from ddvla_jax.quantize import WEIGHT_FORMATS

RANKINGS = ("max_confidence", "confidence_gap", "random")
TEMPERATURES = ("linear", "fixed")
# How step 2-3 draw and rank candidates: "tempered" samples at tau_k and ranks by confidence;
# "noisy_ranking" samples at temperature 1 and ranks by log confidence plus tau_k-scaled Gumbel noise.
CANDIDATE_RULES = ("tempered", "noisy_ranking")
# Which committed positions step 5 re-checks: "earlier" (committed before this step, scored by
# p_i(a_i)) or "kept" (every kept position incl. this step's commits, scored by max_k p_i).
REMASK_SCOPES = ("earlier", "kept")
_LEGACY_VARIANT = {"design": "tempered", "maskgit": "noisy_ranking"}  # DecodeConfig.variant, before the rename
# A cosine count U cos(pi/2 t) computed in float64 closer than this to an
# integer (and not exactly one) cannot be floored with confidence.
_COS_MARGIN = 1e-9

Trace = Dict[str, jax.Array]


def _check_positive_int(name: str, value: Any) -> None:
  if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
    raise ValueError(f"{name} must be a positive int; got {value!r}")


@dataclasses.dataclass(frozen=True)
class DecodeConfig:
  """Settings of `decode` (hashable, so it can be a static jit argument).

  Attributes:
    steps: T, the number of model passes (1 = one-shot parallel decoding).
    schedule: mask-ratio schedule name for n_k (see `masking.SCHEDULES`).
    tau0: initial sampling temperature; 0 is argmax.
    temperature: "linear" (tau_k = tau0 (1 - k/T)) or "fixed" (tau_k = tau0).
    ranking: "max_confidence", "confidence_gap" or "random".
    remask: secondary re-masking on/off.
    eta_max: re-masking threshold at the end: eta_k = eta_max * k / T.
    candidates: "tempered" (sample at tau_k, rank by confidence: docs/design.md, "Decoding") or
      "noisy_ranking" (sample at temperature 1, rank with tau_k-scaled Gumbel noise: the released code).
    remask_scope: "earlier" or "kept" (module docstring, step 5).
    weights: serving format of the LLM block kernels, `quantize.WEIGHT_FORMATS`: "native" (as stored),
      "bf16", "int8" or "fp8" (weight-only, per-channel scales); applied by `Policy` at load and by
      `policy.generate`, not by the decoders here.
  """
  steps: int = 12
  schedule: str = "cosine"
  tau0: float = 1.0
  temperature: str = "linear"
  ranking: str = "max_confidence"
  remask: bool = True
  eta_max: float = 0.5
  candidates: str = "tempered"
  remask_scope: str = "earlier"
  weights: str = "native"

  def __post_init__(self):
    _check_positive_int("steps", self.steps)
    _check_choice("schedule", self.schedule, SCHEDULES)
    if isinstance(self.tau0, bool) or not isinstance(self.tau0, (int, float)) or \
        not math.isfinite(self.tau0) or self.tau0 < 0:
      raise ValueError(f"tau0 must be a finite float >= 0; got {self.tau0!r}")
    _check_choice("temperature", self.temperature, TEMPERATURES)
    _check_choice("ranking", self.ranking, RANKINGS)
    if not isinstance(self.remask, (bool, np.bool_)):
      raise ValueError(f"remask must be a bool; got {self.remask!r}")
    if isinstance(self.eta_max, bool) or not isinstance(self.eta_max, (int, float)) or \
        not 0.0 <= self.eta_max <= 1.0:
      raise ValueError(f"eta_max must be a float in [0, 1]; got {self.eta_max!r}")
    _check_choice("candidates", self.candidates, CANDIDATE_RULES)
    _check_choice("remask_scope", self.remask_scope, REMASK_SCOPES)
    _check_choice("weights", self.weights, WEIGHT_FORMATS)

  def to_dict(self) -> Dict[str, Any]:
    d = dataclasses.asdict(self)
    # Omitted when native, so specs and results written before the field existed still compare
    # equal (eval resume, checkpoint identity checks); from_dict fills the default back in.
    if d["weights"] == "native":
      del d["weights"]
    return d

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "DecodeConfig":
    if "variant" in d and "candidates" not in d:  # configs and workdirs written before the rename
      d = {**{k: v for k, v in d.items() if k != "variant"},
           "candidates": _LEGACY_VARIANT.get(d["variant"], d["variant"])}
    check_keys(cls, d)
    return cls(**d)


def _check_rng(rng: Any) -> None:
  if isinstance(rng, jax.Array) and jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
    if rng.shape != ():
      raise ValueError(f"rng must be a single PRNG key; got a key array of shape {rng.shape}")
    return
  shape, dtype = getattr(rng, "shape", None), getattr(rng, "dtype", None)
  if shape != (2,) or dtype != jnp.uint32:
    raise ValueError(f"rng must be a PRNG key (jax.random.key or a uint32[2] PRNGKey); "
                     f"got shape {shape}, dtype {dtype}")


def _check_logits(name: str, logits: Any, expected: Tuple[int, ...]) -> None:
  """Static shape/dtype check on a traced model output (no extra trace)."""
  shape, dtype = getattr(logits, "shape", None), getattr(logits, "dtype", None)
  if shape != expected or dtype is None or not jnp.issubdtype(dtype, jnp.floating):
    raise ValueError(f"{name} must return float logits of shape {expected}; got shape {shape}, dtype {dtype}")


def _prepare_init_tokens(init_tokens, batch_size: int, length: int, num_classes: int) -> jax.Array:
  mask_id = num_classes
  if init_tokens is None:
    return jnp.full((batch_size, length), mask_id, jnp.int32)
  shape, dtype = getattr(init_tokens, "shape", None), getattr(init_tokens, "dtype", None)
  if shape != (batch_size, length) or dtype is None or not jnp.issubdtype(dtype, jnp.integer):
    raise ValueError(f"init_tokens must be an int array of shape [B={batch_size}, L={length}] with ids in "
                     f"[0, {num_classes}] ({mask_id} = [MASK]); got shape {shape}, dtype {dtype}")
  try:  # Value check when concrete; under jit the ids cannot be inspected.
    arr = np.asarray(init_tokens)
  except jax.errors.TracerArrayConversionError:
    arr = None
  if arr is not None and arr.size and (arr.min() < 0 or arr.max() > mask_id):
      raise ValueError(f"init_tokens ids must lie in [0, {num_classes}] ({mask_id} = [MASK]); "
                       f"got min {arr.min()}, max {arr.max()}")
  return jnp.asarray(init_tokens, jnp.int32)


def _count(schedule: str, u: int, j: int, steps: int) -> int:
  """floor(u * gamma(j / steps)) exactly, for 1 <= j <= steps, 0 <= u."""
  if schedule == "linear":        # gamma = 1 - t: integer arithmetic
    return u * (steps - j) // steps
  if schedule == "square":        # gamma = 1 - t^2
    return u * (steps * steps - j * j) // (steps * steps)
  if schedule == "sqrt":          # gamma = 1 - sqrt(t): u - ceil(u sqrt(j / T))
    # ceil(u sqrt(j/T)) is the least m >= 0 with m^2 T >= u^2 j.
    target = u * u * j
    m = math.isqrt(target // steps)
    while m * m * steps < target:
      m += 1
    return u - m
  if schedule == "constant_one":
    return u
  # cosine. On [0, pi/2] cos is rational only at 0, pi/3 and pi/2 (Niven), so
  # u cos(pi/2 j/T) is an integer only there; elsewhere it is irrational and
  # float64 (error ~1e-16 u) floors it right unless it lies within
  # _COS_MARGIN of an integer, which is refused rather than guessed.
  if j == steps or u == 0:
    return 0
  if 3 * j == 2 * steps:          # cos(pi/3) = 1/2
    return u // 2
  x = u * math.cos(0.5 * math.pi * j / steps)
  n = math.floor(x)
  if min(x - n, n + 1 - x) < _COS_MARGIN:
    raise ValueError(f"cosine schedule count for U={u}, T={steps}, step {j - 1} is within "
                     f"{_COS_MARGIN} of an integer ({x!r}); float64 cannot floor it safely")
  return n


@functools.lru_cache(maxsize=64)
def schedule_counts(schedule: str, steps: int, max_unknown: int) -> np.ndarray:
  """`[T, max_unknown + 1]` int32 table: entry [k, U] = n_k, the positions left
  masked after step k when U were masked at the start.

  n_k = floor(U * gamma((k+1)/T)) computed exactly (integer arithmetic for
  linear / square / sqrt, float64 with the exact rational cases for cosine),
  and n_{T-1} = 0. Built once per (schedule, T, L) at trace time.
  """
  _check_choice("schedule", schedule, SCHEDULES)
  table = np.zeros((steps, max_unknown + 1), np.int32)
  for k in range(steps - 1):  # the last row stays 0: every position is filled
    table[k] = [_count(schedule, u, k + 1, steps) for u in range(max_unknown + 1)]
  table.setflags(write=False)
  return table


def _gumbel_argmax(rng: jax.Array, logp: jax.Array, tau: jax.Array) -> jax.Array:
  """Sample from softmax(logp / tau) by Gumbel-max: argmax(logp + tau * g); tau = 0 is argmax."""
  g = jax.random.gumbel(rng, logp.shape, jnp.float32)
  return jnp.argmax(logp + tau * g, axis=-1).astype(jnp.int32)


def _top2_gap(probs: jax.Array) -> jax.Array:
  if probs.shape[-1] < 2:
    return probs[..., 0]
  top2 = jax.lax.top_k(probs, 2)[0]
  return top2[..., 0] - top2[..., 1]


def _keep_top(score: jax.Array, num_keep: jax.Array) -> jax.Array:
  """`[B, L]` bool: the `num_keep [B]` highest scores per row; ties go to the lower position.

  Ranks by pairwise comparison ([B, L, L], one fused kernel for action-chunk
  sizes) rather than a sort; NaN scores rank last.
  """
  score = jnp.where(jnp.isnan(score), -jnp.inf, score)
  s_i, s_j = score[:, :, None], score[:, None, :]
  idx = jnp.arange(score.shape[-1])
  ahead = (s_j > s_i) | ((s_j == s_i) & (idx[None, None, :] < idx[None, :, None]))
  ranks = jnp.sum(ahead, axis=-1)
  return ranks < num_keep[:, None]


def decode_order(committed: jax.Array) -> jax.Array:
  """Step at which each position was committed for good (the decoding-order figure).

  Args:
    committed: `[T, B, L]` bool, `trace["committed"]` of `decode`.
  Returns:
    `[B, L]` int32 in [0, T): the first step after which the position stays
    committed to the end (a re-masked and refilled position counts its refill).
  """
  stays = jnp.cumprod(committed[::-1].astype(jnp.int32), axis=0)  # 1 while committed through the end
  return (committed.shape[0] - jnp.sum(stays, axis=0)).astype(jnp.int32)


def decode(logits_fn: Callable[[jax.Array], jax.Array], rng: jax.Array, *, batch_size: int, length: int,
           num_classes: int, config: DecodeConfig = DecodeConfig(),
           init_tokens: Optional[jax.Array] = None) -> Tuple[jax.Array, Trace]:
  """Discrete-diffusion decoding of L action tokens in T passes (module docstring, steps 1-5).

  Args:
    logits_fn: `tokens [B, L] int32 -> logits [B, L, K] float`; [MASK] = K.
      Called (and traced) once, inside the loop body.
    rng: PRNG key; the result is a deterministic function of it.
    batch_size, length, num_classes: B, L, K (static).
    config: `DecodeConfig`.
    init_tokens: optional `[B, L]` int ids in [0, K] (range checked when
      concrete); entries != K are given and fixed (never re-masked), the
      schedule spreads over the K (= [MASK]) entries.

  Returns:
    tokens `[B, L]` int32 in [0, K) and a trace of `[T, B, L]` arrays after
    each step: "committed" bool, "tokens" int32 (K where masked),
    "confidence" float32 max_k p_i from that step's pass, "score" float32 the
    ranking score step 4 used (+inf for positions committed before the step),
    "remasked" bool the positions step 5 re-masked.
  """
  if not isinstance(config, DecodeConfig):
    raise ValueError(f"config must be a DecodeConfig; got {type(config).__name__}")
  for name, value in (("batch_size", batch_size), ("length", length), ("num_classes", num_classes)):
    _check_positive_int(name, value)
  _check_rng(rng)
  tokens0 = _prepare_init_tokens(init_tokens, batch_size, length, num_classes)

  T, B, L, K = config.steps, batch_size, length, num_classes
  mask_id = K
  counts = jnp.asarray(schedule_counts(config.schedule, T, L))  # [T, L + 1]
  fixed = tokens0 != mask_id                                    # [B, L]
  num_unknown = jnp.sum(~fixed, axis=-1).astype(jnp.int32)      # [B]
  maskgit = config.candidates == "noisy_ranking"

  def body(k, state):
    tokens, trace = state
    logits = logits_fn(tokens)
    _check_logits("logits_fn", logits, (B, L, K))
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    probs = jnp.exp(logp)
    masked = tokens == mask_id
    kf = k.astype(jnp.float32)
    rng_sample, rng_rank = jax.random.split(jax.random.fold_in(rng, k))

    # Step 2: candidates.
    if maskgit:
      tau_sample = jnp.float32(1.0)
      tau_rank = config.tau0 * (1.0 - (kf + 1.0) / T) if config.temperature == "linear" else jnp.float32(config.tau0)
    else:
      tau_sample = config.tau0 * (1.0 - kf / T) if config.temperature == "linear" else jnp.float32(config.tau0)
    sampled = _gumbel_argmax(rng_sample, logp, tau_sample)
    cand = jnp.where(masked, sampled, tokens)

    # Step 3: ranking score.
    confidence = jnp.max(probs, axis=-1)
    if config.ranking == "max_confidence":
      metric = jnp.take_along_axis(probs, cand[..., None], axis=-1)[..., 0] if maskgit else confidence
    elif config.ranking == "confidence_gap":
      metric = _top2_gap(probs)
    else:
      metric = jax.random.uniform(rng_rank, (B, L), jnp.float32)
    if maskgit:
      noise = jax.random.gumbel(jax.random.fold_in(rng_rank, 1), (B, L), jnp.float32)
      metric = jnp.log(jnp.maximum(metric, 1e-20)) + tau_rank * noise
    score = jnp.where(masked, metric, jnp.inf)

    # Step 4: keep the top L - n_k (never fewer than the already committed).
    n_masked = counts[k][num_unknown]                            # [B]; row T - 1 is all 0
    num_keep = jnp.maximum(L - n_masked, jnp.sum(~masked, axis=-1).astype(jnp.int32))
    new_tokens = jnp.where(_keep_top(score, num_keep), cand, mask_id)

    # Step 5: secondary re-masking, never on the last step.
    remask = jnp.zeros((B, L), bool)
    if config.remask:
      eta = config.eta_max * kf / T
      if config.remask_scope == "earlier":
        p_token = jnp.take_along_axis(probs, jnp.minimum(tokens, K - 1)[..., None], axis=-1)[..., 0]
        remask = (~masked) & (~fixed) & (p_token < eta) & (k < T - 1)
      else:
        remask = (new_tokens != mask_id) & (~fixed) & (confidence < eta) & (k < T - 1)
      new_tokens = jnp.where(remask, mask_id, new_tokens)

    step = dict(committed=new_tokens != mask_id, tokens=new_tokens, confidence=confidence, score=score,
                remasked=remask)
    trace = {name: jax.lax.dynamic_update_index_in_dim(trace[name], step[name].astype(trace[name].dtype), k, 0)
             for name in trace}
    return new_tokens, trace

  trace0 = dict(committed=jnp.zeros((T, B, L), bool), tokens=jnp.zeros((T, B, L), jnp.int32),
                confidence=jnp.zeros((T, B, L), jnp.float32), score=jnp.zeros((T, B, L), jnp.float32),
                remasked=jnp.zeros((T, B, L), bool))
  tokens, trace = jax.lax.fori_loop(0, T, body, (tokens0, trace0))
  return tokens, trace


def decode_with_prefix(prefix_fn: Callable[[], Any], actions_fn: Callable[[Any, jax.Array], jax.Array],
                       rng: jax.Array, *, batch_size: int, length: int, num_classes: int,
                       config: DecodeConfig = DecodeConfig(),
                       init_tokens: Optional[jax.Array] = None) -> Tuple[jax.Array, Trace]:
  """`decode` with an exact prefix cache: `prefix_fn() -> cache` runs once, then
  `actions_fn(cache, tokens [B, L] int32) -> logits [B, L, K]` is the T passes.

  The cache is a loop constant: never recomputed, never written by the
  action passes (the prefix does not attend to actions, docs/design.md "Sequence layout").
  """
  cache = prefix_fn()
  return decode(lambda tokens: actions_fn(cache, tokens), rng, batch_size=batch_size, length=length,
                num_classes=num_classes, config=config, init_tokens=init_tokens)


def decode_autoregressive(step_fn: Callable[[Any, jax.Array, jax.Array], Tuple[jax.Array, Any]], rng: jax.Array,
                          init_carry: Any, *, batch_size: int, length: int, num_classes: int,
                          temperature: float = 0.0, start_token: Optional[int] = None) -> Tuple[jax.Array, Any]:
  """Left-to-right decoding of L tokens in L passes (the AR baseline).

  Args:
    step_fn: `(carry, prev_token [B] int32, i) -> (logits [B, K] float, carry)`;
      the carry holds the KV cache (same structure in and out); i is the
      position being predicted (int32 scalar).
    rng: PRNG key.
    init_carry: carry before position 0 (e.g. the cache after the prefix).
    batch_size, length, num_classes: B, L, K.
    temperature: Gumbel-max sampling temperature; 0 is argmax.
    start_token: prev_token of the first step; default K (the [MASK]/BOS id).

  Returns:
    tokens `[B, L]` int32 in [0, K) and the final carry.
  """
  for name, value in (("batch_size", batch_size), ("length", length), ("num_classes", num_classes)):
    _check_positive_int(name, value)
  _check_rng(rng)
  if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or \
      not math.isfinite(temperature) or temperature < 0:
    raise ValueError(f"temperature must be a finite float >= 0; got {temperature!r}")
  start = num_classes if start_token is None else start_token
  if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start <= num_classes:
    raise ValueError(f"start_token must be an int in [0, {num_classes}]; got {start_token!r}")
  B, K = batch_size, num_classes

  def body(i, state):
    tokens, prev, carry = state
    logits, carry = step_fn(carry, prev, i)
    _check_logits("step_fn", logits, (B, K))
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    token = _gumbel_argmax(jax.random.fold_in(rng, i), logp, jnp.float32(temperature))
    tokens = jax.lax.dynamic_update_index_in_dim(tokens, token, i, 1)
    return tokens, token, carry

  state0 = (jnp.zeros((B, length), jnp.int32), jnp.full((B,), start, jnp.int32), init_carry)
  tokens, _, carry = jax.lax.fori_loop(0, length, body, state0)
  return tokens, carry


def decode_flow(velocity_fn: Callable[[jax.Array, jax.Array], jax.Array], rng: jax.Array, *,
                shape: Tuple[int, int, int], steps: int = 10) -> jax.Array:
  """Euler sampling of the flow head (train_step's convention: x_1 = noise, x_0 = actions).

  Args:
    velocity_fn: `(x_t [B, H, D] float32, t [B] float32) -> velocity [B, H, D]`; called (and
      traced) once, inside the loop body.
    rng: PRNG key of the starting noise x_1 ~ N(0, I).
    shape: (B, H, D), static.
    steps: Euler steps (DecodeConfig.steps); step k goes from t = 1 - k/steps to 1 - (k+1)/steps.

  Returns:
    the normalized chunk x_0 `[B, H, D]` float32 (unclipped).
  """
  _check_positive_int("steps", steps)
  _check_rng(rng)
  dt = 1.0 / steps

  def body(k, x):
    t = jnp.full(shape[:1], 1.0 - k * dt, jnp.float32)
    v = velocity_fn(x, t)
    _check_logits("velocity_fn", v, tuple(shape))
    return x - dt * v.astype(jnp.float32)

  return jax.lax.fori_loop(0, steps, body, jax.random.normal(rng, shape, jnp.float32))


def decode_flow_with_prefix(prefix_fn: Callable[[], Any], velocity_fn: Callable[[Any, jax.Array, jax.Array], jax.Array],
                            rng: jax.Array, *, shape: Tuple[int, int, int], steps: int = 10) -> jax.Array:
  """`decode_flow` over an exact prefix cache: `prefix_fn() -> cache` once, then
  `velocity_fn(cache, x_t, t)` the `steps` passes (the cache a loop constant, as in
  `decode_with_prefix`)."""
  cache = prefix_fn()
  return decode_flow(lambda x, t: velocity_fn(cache, x, t), rng, shape=shape, steps=steps)
