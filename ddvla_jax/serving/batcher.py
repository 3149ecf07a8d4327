"""Dynamic batching of single observations into one jitted call per padded batch.

    batcher = Batcher(policy, image_shape=(32, 32), buckets=(1, 2, 4, 8), max_wait_ms=5)
    batcher.compile()                    # one executable per bucket, before serving
    batcher.start()
    fut = batcher.submit(Request(images, state, prompt_ids, prompt_valid, seed=3))
    actions, info = fut.result()         # actions [H, D] float32

A worker thread takes the oldest waiting request, waits at most `max_wait_ms`
for more (or until the largest bucket is full, or until `expected()` requests,
e.g. one per open connection, are queued: no one else can come), pads the batch to the
smallest bucket that holds it by repeating its last row, and runs the
executable of that bucket.

Results do not depend on batch mates: the jitted function is `Policy.act_per_row`
(a `jax.vmap` of batch-of-one inference), and every row gets its own PRNG key
`jax.random.key(seed)`, so row i is computed exactly as
`Policy.infer(obs_i[None], rng=jax.random.key(seed_i))` would compute it.
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from ddvla_jax.policy import Policy


class Overloaded(RuntimeError):
  """The request queue is full."""


class Closed(RuntimeError):
  """The batcher is draining or stopped and takes no new requests."""


@dataclasses.dataclass
class Request:
  """One observation, validated and tokenized.

  Attributes:
    images: `[V, H, W, 3] uint8` (V = the model's views, H x W = the batcher's image shape).
    state: `[P] float32` the model's raw proprio (P = `config.proprio_dim`: the state, then the previous
      action for a `prev_action` model; `policy.proprio_input`), or 1 zero when the model has none.
    prompt_ids: `[Tp] int32`, prompt_valid: `[Tp] bool` (Tp = `config.max_prompt_len`).
    seed: decoding seed, 0 <= seed < 2**32; the row's key is `jax.random.key(seed)`.
  """
  images: np.ndarray
  state: np.ndarray
  prompt_ids: np.ndarray
  prompt_valid: np.ndarray
  seed: int = 0
  submitted: float = dataclasses.field(default_factory=time.monotonic)


def parse_buckets(spec: str) -> Tuple[int, ...]:
  """'1,2,4,8' -> (1, 2, 4, 8); raises ValueError for anything but increasing positive ints."""
  try:
    out = tuple(int(s) for s in str(spec).split(",") if s.strip())
  except ValueError:
    raise ValueError(f"batch buckets must be comma-separated ints like 1,2,4,8; got {spec!r}") from None
  if not out or any(b < 1 for b in out) or list(out) != sorted(set(out)):
    raise ValueError(f"batch buckets must be increasing positive ints like 1,2,4,8; got {spec!r}")
  return out


class Batcher:
  """Groups `Request`s into padded batches for one compiled call each (see module doc)."""

  def __init__(self, policy: Policy, image_shape: Tuple[int, int], buckets: Sequence[int] = (1, 2, 4, 8),
               max_wait_ms: float = 5.0, max_pending: int = 256,
               expected: Optional[Callable[[], int]] = None, executables: Optional[Dict[int, object]] = None):
    self.policy = policy
    self.image_shape = tuple(int(s) for s in image_shape)
    self.buckets = parse_buckets(",".join(str(b) for b in buckets))
    if max_wait_ms < 0:
      raise ValueError(f"max_wait_ms must be >= 0; got {max_wait_ms}")
    self.max_wait_s = max_wait_ms / 1000.0
    self.max_pending = int(max_pending)
    self._expected = expected
    c = policy.config
    self.state_dim = c.proprio_dim or 1
    self.action_shape = (c.horizon, c.action_dim)
    self._fn = jax.jit(self._batch)
    # {bucket: compiled executable}; may be shared with another Batcher of the same policy and image shape.
    self._compiled: Dict[int, object] = {} if executables is None else executables
    self._queue: collections.deque = collections.deque()
    self._cv = threading.Condition()
    self._closing = False
    self._flush = False
    self._held = False
    self._busy = 0
    self._thread: Optional[threading.Thread] = None
    self.stats = {"requests": 0, "batches": 0, "padded_rows": 0, "errors": 0,
                  "batch_sizes": collections.Counter()}

  # ------------------------------------------------------------- compute
  def _batch(self, params, images, state, prompt_ids, prompt_valid, seeds):
    """images [B, V, H, W, 3], state [B, P], ids/valid [B, Tp], seeds [B] uint32 -> actions [B, H, D]."""
    p = self.policy
    inputs = p.model_inputs(images, state if p.config.proprio_dim else None, prompt_ids, prompt_valid)
    return p.act_per_row(params, inputs, jax.vmap(jax.random.key)(seeds))[0]

  def _shapes(self, b: int):
    c = self.policy.config
    s = jax.ShapeDtypeStruct
    return (s((b, c.num_views) + self.image_shape + (3,), jnp.uint8), s((b, self.state_dim), jnp.float32),
            s((b, c.max_prompt_len), jnp.int32), s((b, c.max_prompt_len), jnp.bool_), s((b,), jnp.uint32))

  def compile(self) -> Dict[int, float]:
    """Compiles every bucket ahead of time; returns {bucket: seconds}."""
    times = {}
    for b in self.buckets:
      if b in self._compiled:
        continue
      t = time.perf_counter()
      self._compiled[b] = self._fn.lower(self.policy.params, *self._shapes(b)).compile()
      times[b] = time.perf_counter() - t
    return times

  @property
  def executables(self) -> Dict[int, object]:
    return self._compiled

  def bucket_for(self, n: int) -> int:
    for b in self.buckets:
      if b >= n:
        return b
    raise ValueError(f"{n} rows exceed the largest bucket {self.buckets[-1]}")

  def infer_many(self, requests: Sequence[Request]) -> np.ndarray:
    """Runs up to `max(buckets)` requests in one padded call -> actions `[N, H, D]` float32."""
    n = len(requests)
    b = self.bucket_for(n)
    rows = list(requests) + [requests[-1]] * (b - n)
    args = (np.stack([r.images for r in rows]), np.stack([r.state for r in rows]).astype(np.float32),
            np.stack([r.prompt_ids for r in rows]).astype(np.int32),
            np.stack([r.prompt_valid for r in rows]).astype(bool),
            np.asarray([r.seed for r in rows], np.uint32))
    fn = self._compiled.get(b)
    if fn is None:  # not compiled ahead (tests, library use): compile now
      fn = self._compiled[b] = self._fn.lower(self.policy.params, *self._shapes(b)).compile()
    out = np.asarray(fn(self.policy.params, *args), np.float32)
    with self._cv:
      self.stats["padded_rows"] += b - n
    return out[:n]

  def snapshot(self) -> Dict[str, object]:
    """A consistent copy of `stats` (safe from any thread)."""
    with self._cv:
      return dict(self.stats, batch_sizes=dict(self.stats["batch_sizes"]))

  # ----------------------------------------------------------- the queue
  def submit(self, request: Request) -> concurrent.futures.Future:
    """Queues one request; the future gives (actions [H, D] float32, info dict)."""
    fut: concurrent.futures.Future = concurrent.futures.Future()
    with self._cv:
      if self._closing:
        raise Closed("the server is shutting down and takes no new requests")
      if len(self._queue) >= self.max_pending:
        raise Overloaded(f"server overloaded: {len(self._queue)} requests already queued (max_pending="
                         f"{self.max_pending}); retry later")
      self._queue.append((request, fut))
      self._cv.notify_all()
    return fut

  def pending(self) -> int:
    """Requests queued or being computed."""
    with self._cv:
      return len(self._queue) + self._busy

  def hold(self) -> None:
    """Stops taking batches from the queue until `release()` (tests use it to group requests)."""
    with self._cv:
      self._held = True

  def release(self) -> None:
    with self._cv:
      self._held = False
      self._cv.notify_all()

  def flush(self) -> None:
    """Stops waiting for batch mates: everything queued runs as soon as possible (drain)."""
    with self._cv:
      self._flush = True
      self._cv.notify_all()

  def start(self) -> None:
    if self._thread is None:
      self._thread = threading.Thread(target=self._loop, name="ddvla-batcher", daemon=True)
      self._thread.start()

  def stop(self, timeout: Optional[float] = None) -> None:
    """Refuses new requests, finishes the queued ones, ends the worker thread."""
    with self._cv:
      self._closing = True
      self._held = False
      self._cv.notify_all()
    if self._thread is not None:
      self._thread.join(timeout)

  def _take(self) -> Optional[List]:
    top = self.buckets[-1]
    with self._cv:
      while True:
        if self._queue and not self._held:
          deadline = self._queue[0][0].submitted + self.max_wait_s
          now = time.monotonic()
          everyone = self._expected is not None and len(self._queue) >= self._expected()
          if len(self._queue) >= top or everyone or now >= deadline or self._flush or self._closing:
            batch = [self._queue.popleft() for _ in range(min(top, len(self._queue)))]
            self._busy = len(batch)
            return batch
          self._cv.wait(deadline - now)
        elif self._closing and not self._queue:
          return None
        else:
          self._cv.wait()

  def _loop(self) -> None:
    while True:
      batch = self._take()
      if batch is None:
        return
      live = [(r, f) for r, f in batch if f.set_running_or_notify_cancel()]
      t0 = time.monotonic()
      try:
        if not live:
          continue
        actions = self.infer_many([r for r, _ in live])
      except Exception as e:  # a failed call fails its batch, not the server
        with self._cv:
          self.stats["errors"] += 1
        for _, f in live:
          f.set_exception(e)
      else:
        t1 = time.monotonic()
        n = len(live)
        with self._cv:
          self.stats["requests"] += n
          self.stats["batches"] += 1
          self.stats["batch_sizes"][n] += 1
        for i, (r, f) in enumerate(live):
          f.set_result((actions[i], {"batch_size": n, "padded_batch_size": self.bucket_for(n),
                                     "queue_ms": 1000 * (t0 - r.submitted), "infer_ms": 1000 * (t1 - t0)}))
      finally:
        with self._cv:
          self._busy = 0
          self._cv.notify_all()
