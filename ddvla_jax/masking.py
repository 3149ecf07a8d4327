"""Attention masks from segment ids, mask-ratio schedules, and training corruption.

This module is the single home of three things the paper's method rests on:

* `attention_mask`: which token may attend to which (docs/design.md, "Sequence layout").
  Segment 0 is the vision-language(-proprio) prefix, segment 1 the L action
  tokens. In the default mode a prefix token sees earlier prefix tokens only
  (causal), an action token sees the whole prefix and every action token
  (bidirectional), so the prefix never depends on the actions and its KV
  cache is exact.
* `mask_ratio`: the schedule gamma(t) used both to draw the training mask
  ratio (Sec. "Training pipeline") and to set how many tokens stay masked
  after each decoding step (Sec. "Adaptive Decoding").
* `corrupt`: the training corruption: per example u ~ U(0,1), g = gamma(u),
  n = max(1, round(g * L)) uniformly chosen positions become [MASK]; the loss
  mask marks exactly those positions.
"""
from __future__ import annotations

from typing import Tuple

import jax
import jax.numpy as jnp

PREFIX_SEGMENT = 0
ACTION_SEGMENT = 1

ATTENTION_MODES = ("prefix_causal_actions_bidirectional", "prefix_bidirectional", "full_bidirectional", "causal")
# The modes whose prefix never attends to the actions: the prefix KV cache is exact, the action
# block bidirectional (they differ only inside the prefix).
CACHED_BIDIRECTIONAL_MODES = ("prefix_causal_actions_bidirectional", "prefix_bidirectional")
SCHEDULES = ("cosine", "linear", "sqrt", "square", "constant_one")


def _check_choice(name: str, value: str, allowed) -> None:
  if value not in allowed:
    raise ValueError(f"{name}={value!r} is not one of {tuple(allowed)}")


def attention_mask(segment_ids: jax.Array, valid: jax.Array,
                   mode: str = "prefix_causal_actions_bidirectional",
                   kv_segment_ids: jax.Array | None = None,
                   kv_valid: jax.Array | None = None,
                   q_offset: int | jax.Array = 0) -> jax.Array:
  """Boolean attention mask `[B, S_q, S_kv]` (True = query may attend to key).

  Args:
    segment_ids: `[B, S]` int, 0 for prefix tokens, 1 for action tokens.
    valid: `[B, S]` bool, False for padding (never attended to).
    mode: `prefix_causal_actions_bidirectional` (default, exact prefix cache),
      `prefix_bidirectional` (a prefix-LM: prefix tokens see every valid prefix
      token, so the image tokens attend to the instruction that follows them;
      actions as in the default; the cache stays exact),
      `full_bidirectional` (every valid token sees every valid token: the
      released PyTorch code), or `causal` (plain left-to-right: AR baseline).
    kv_segment_ids, kv_valid: `[B, S_kv]` for the keys when they differ from
      the queries (a cached pass: queries are the new tokens, keys the whole
      cache buffer). Default: the same as the queries.
    q_offset: position of the first query within the key sequence (the cache
      write index); the causal part compares `q_offset + i` with `j`.

  Positions are sequence indices (left-aligned), so the prefix must precede
  the actions within a row; padding may sit anywhere and is excluded.
  """
  _check_choice("mode", mode, ATTENTION_MODES)
  segment_ids = jnp.asarray(segment_ids)
  valid = jnp.asarray(valid, bool)
  if segment_ids.ndim != 2 or valid.shape != segment_ids.shape:
    raise ValueError(f"segment_ids and valid must both be [B, S]; got segment_ids {segment_ids.shape}, "
                     f"valid {valid.shape}")
  if kv_segment_ids is None:
    kv_segment_ids, kv_valid = segment_ids, valid
  else:
    kv_segment_ids = jnp.asarray(kv_segment_ids)
    kv_valid = jnp.ones(kv_segment_ids.shape, bool) if kv_valid is None else jnp.asarray(kv_valid, bool)
    if kv_segment_ids.ndim != 2 or kv_valid.shape != kv_segment_ids.shape or \
        kv_segment_ids.shape[0] != segment_ids.shape[0]:
      raise ValueError(f"kv_segment_ids and kv_valid must both be [B={segment_ids.shape[0]}, S_kv]; got "
                       f"{kv_segment_ids.shape} and {kv_valid.shape}")
  s_q, s_kv = segment_ids.shape[1], kv_segment_ids.shape[1]
  q_pos = (jnp.arange(s_q) + q_offset)[None, :, None]
  k_pos = jnp.arange(s_kv)[None, None, :]
  causal = k_pos <= q_pos
  both_valid = valid[:, :, None] & kv_valid[:, None, :]
  if mode == "causal":
    allowed = causal
  elif mode == "full_bidirectional":
    allowed = jnp.ones((1, s_q, s_kv), bool)
  elif mode == "prefix_bidirectional":
    # Prefix queries: every prefix key. Action queries: every key.
    allowed = (segment_ids[:, :, None] == ACTION_SEGMENT) | (kv_segment_ids[:, None, :] == PREFIX_SEGMENT)
  else:
    q_seg = segment_ids[:, :, None]
    k_seg = kv_segment_ids[:, None, :]
    # Prefix queries: causal over prefix keys only. Action queries: every
    # prefix key and every action key.
    allowed = jnp.where(q_seg == ACTION_SEGMENT, True, (k_seg == PREFIX_SEGMENT) & causal)
  mask = allowed & both_valid
  # A padded query row would otherwise be all-False; let it see itself so
  # softmax stays finite (its output is never used).
  if s_q == s_kv:
    mask = mask | (jnp.eye(s_q, dtype=bool)[None] & ~valid[:, :, None])
  return mask


def mask_ratio(schedule: str, t: jax.Array) -> jax.Array:
  """Mask-ratio schedule gamma(t) for t in [0, 1]: gamma(0) = 1, gamma(1) = 0.

  cosine: cos(pi/2 t) (MaskGIT; the paper's choice), linear: 1 - t,
  sqrt: 1 - sqrt(t), square: 1 - t^2, constant_one: 1 (the parallel-decoding
  baseline's training ratio: every action token masked).
  """
  _check_choice("schedule", schedule, SCHEDULES)
  t = jnp.asarray(t, jnp.float32)
  if schedule == "cosine":
    return jnp.cos(0.5 * jnp.pi * t)
  if schedule == "linear":
    return 1.0 - t
  if schedule == "sqrt":
    return 1.0 - jnp.sqrt(t)
  if schedule == "square":
    return 1.0 - t * t
  return jnp.ones_like(t)


def corrupt(tokens: jax.Array, rng: jax.Array, mask_id: int,
            schedule: str = "cosine") -> Tuple[jax.Array, jax.Array]:
  """Training corruption of action tokens (docs/design.md, "Training objective").

  Args:
    tokens: `[B, L]` int32 clean action tokens.
    rng: PRNG key.
    mask_id: id of [MASK] (K for a K-bin tokenizer).
    schedule: mask-ratio schedule; `constant_one` masks everything (parallel).

  Returns:
    inputs `[B, L]` int32 with the chosen positions replaced by `mask_id`, and
    loss_mask `[B, L]` bool marking exactly those positions (n = max(1,
    round(gamma(u) * L)) of them per row, u ~ U(0, 1)).
  """
  tokens = jnp.asarray(tokens)
  if tokens.ndim != 2:
    raise ValueError(f"tokens must be [B, L]; got shape {tokens.shape}")
  b, l = tokens.shape
  rng_u, rng_perm = jax.random.split(rng)
  u = jax.random.uniform(rng_u, (b,))
  n = jnp.clip(jnp.round(mask_ratio(schedule, u) * l), 1, l).astype(jnp.int32)
  # Uniform subset of size n: rank i.i.d. uniform scores, keep the n lowest.
  scores = jax.random.uniform(rng_perm, (b, l))
  ranks = jnp.argsort(jnp.argsort(scores, axis=-1), axis=-1)
  loss_mask = ranks < n[:, None]
  inputs = jnp.where(loss_mask, jnp.asarray(mask_id, tokens.dtype), tokens)
  return inputs, loss_mask
