"""The openpi websocket protocol in front of a `Policy` (see docs/serving.md).

Per connection: the server sends one msgpack-numpy map of metadata, then
answers each binary msgpack-numpy observation map with a binary map

    {"actions": [H, D] float32, "seed": int, "server_timing": {...}}

or, for a request it cannot serve, one text frame naming the problem (what
`openpi_client.WebsocketClientPolicy.infer` raises as RuntimeError); the
connection stays open and the next request is served normally. A frame over
`max_message_bytes` closes that connection with code 1009 (message too big).
An HTTP GET without a websocket upgrade (any path) is a health check: 200 `OK`,
or 503 while draining; `GET /stats` returns counters as JSON.
"""
from __future__ import annotations

import asyncio
import dataclasses
import http
import json
import logging
import threading
import time
import warnings
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
import websockets
from websockets.asyncio.server import ServerConnection, serve

from ddvla_jax import text
from ddvla_jax import policy as policy_lib
from ddvla_jax.policy import Policy
from ddvla_jax.serving import wire
from ddvla_jax.serving.batcher import Batcher, Closed, Overloaded, Request

log = logging.getLogger("ddvla_jax.serve")

#: The model's view order (data/rlds.py IMAGE_KEYS) under their openpi names.
DEFAULT_IMAGE_KEYS = ("observation/image", "observation/wrist_image")
SEED_KEY = "seed"
PROMPT_OVERFLOW = ("error", "truncate")


class RequestError(ValueError):
  """A request the server cannot serve; the message goes back to the client."""


@dataclasses.dataclass(frozen=True)
class KeyMap:
  """Where each model input sits in a request map.

  image_keys: one key per model view, in the model's view order (image, wrist_image).
  """
  image_keys: Tuple[str, ...] = DEFAULT_IMAGE_KEYS
  state_key: str = "observation/state"
  prompt_key: str = "prompt"
  # The last executed action, for a model trained with model.prev_action (zeros at an episode's
  # start); a model without it ignores the key.
  prev_action_key: str = "observation/prev_action"

  def keys(self) -> Tuple[str, ...]:
    return self.image_keys + (self.state_key, self.prev_action_key, self.prompt_key, SEED_KEY)


def _describe(x: Any) -> str:
  if isinstance(x, np.ndarray):
    return f"array shape {x.shape} dtype {x.dtype}"
  return f"{type(x).__name__} {x!r:.40}"


class PolicyServer:
  """Serves one `Policy` over the openpi websocket protocol with dynamic batching.

  Args:
    policy: the `Policy` (from `Policy.from_checkpoint`).
    image_shape: (H, W) of every request image; resized to the model's size inside the jitted call.
    buckets, max_wait_ms, max_pending: batching (see `Batcher`).
    max_message_bytes: the largest frame accepted; larger ones close that connection with 1009.
    max_clients: connections beyond this get HTTP 503 at the handshake.
    prompt_overflow: 'error' (a prompt over `max_prompt_len` tokens is a bad request) or 'truncate'
      (kept to its first tokens and the reply says `prompt_truncated: True`).
    drain_timeout_s: on stop, how long in-flight requests may take before connections are closed.
    executables: compiled buckets of another server of the same policy and image shape (tests).
  """

  def __init__(self, policy: Policy, *, host: str = "127.0.0.1", port: int = 8000,
               image_shape: Optional[Tuple[int, int]] = None, keys: KeyMap = KeyMap(),
               buckets: Sequence[int] = (1, 2, 4, 8), max_wait_ms: float = 5.0, max_pending: int = 256,
               max_message_bytes: int = 4 << 20, max_clients: int = 32, prompt_overflow: str = "error",
               drain_timeout_s: float = 30.0, executables: Optional[Dict[int, object]] = None):
    c = policy.config
    if image_shape is None:
      if not c.image_size:
        raise ValueError("the model config has no image_size; pass image_shape=(H, W)")
      image_shape = (c.image_size, c.image_size)
    if len(keys.image_keys) != c.num_views:
      raise ValueError(f"the model has {c.num_views} camera views but {len(keys.image_keys)} image keys were "
                       f"given ({', '.join(keys.image_keys)}); give one key per view")
    if len(set(keys.keys())) != len(keys.keys()):
      raise ValueError(f"request keys must be distinct; got {keys.keys()}")
    if prompt_overflow not in PROMPT_OVERFLOW:
      raise ValueError(f"prompt_overflow={prompt_overflow!r} is not one of {PROMPT_OVERFLOW}")
    if max_message_bytes < 1024:
      raise ValueError(f"max_message_bytes={max_message_bytes} is too small to carry an observation")
    self.policy = policy
    self.host, self.port = host, int(port)
    self.keys = keys
    self.image_shape = tuple(int(s) for s in image_shape)
    self.max_message_bytes = int(max_message_bytes)
    self.max_clients = int(max_clients)
    self.prompt_overflow = prompt_overflow
    self.drain_timeout_s = float(drain_timeout_s)
    self._open = 0  # websocket connections past the handshake
    # One request per connection at a time: once every open connection has one queued, run at once.
    self.batcher = Batcher(policy, self.image_shape, buckets=buckets, max_wait_ms=max_wait_ms,
                           max_pending=max_pending, expected=lambda: self._open, executables=executables)
    self.compile_times: Dict[int, float] = {}
    self.draining = False
    self._in_flight = 0
    self._server = None
    self._stop: Optional[asyncio.Event] = None
    self._loop: Optional[asyncio.AbstractEventLoop] = None
    self.counters = {"connections": 0, "requests": 0, "replies": 0, "bad_requests": 0, "errors": 0}
    self._prompt_kwargs = {} if policy.prompt_template is None else {"template": policy.prompt_template}

  # ------------------------------------------------------------ metadata
  def metadata(self) -> Dict[str, Any]:
    """The map sent on connect."""
    p, c = self.policy, self.policy.config
    return {
        "server": "ddvla_jax", "protocol": "openpi-websocket-msgpack-numpy",
        "action_horizon": c.horizon, "action_dim": c.action_dim,
        "camera_keys": list(self.keys.image_keys), "image_shape": [*self.image_shape, 3], "image_dtype": "uint8",
        "model_image_size": c.image_size, "state_key": self.keys.state_key, "state_dim": c.state_dim,
        "prev_action_key": self.keys.prev_action_key if c.prev_action else None,
        "prompt_key": self.keys.prompt_key, "max_prompt_tokens": c.max_prompt_len,
        "prompt_overflow": self.prompt_overflow, "seed_key": SEED_KEY, "default_seed": 0,
        "decoder": p.decoder, "decode_config": p.decode_config.to_dict(), "checkpoint_step": p.step, "weights": p.weights,
        "batch_buckets": list(self.batcher.buckets), "max_wait_ms": 1000 * self.batcher.max_wait_s,
        "max_message_bytes": self.max_message_bytes,
        "compile_s": {str(b): round(t, 3) for b, t in self.compile_times.items()},  # str keys: msgpack maps
    }

  # ------------------------------------------------------------- parsing
  def parse_request(self, message: Any) -> Tuple[Request, Dict[str, Any]]:
    """A websocket message -> (`Request`, reply extras); raises RequestError naming the problem."""
    if isinstance(message, str):
      raise RequestError("expected a binary msgpack frame; got a text frame")
    try:
      obs = wire.unpackb(message)
    except wire.WireError as e:
      raise RequestError(f"request is not msgpack-numpy: {e}") from None
    if not isinstance(obs, dict):
      raise RequestError(f"request must be a map of observation keys; got {type(obs).__name__}")
    k, c = self.keys, self.policy.config
    unknown = sorted(str(key) for key in obs if key not in k.keys())
    if unknown:
      raise RequestError(f"unknown key(s) {unknown}; this server takes {list(k.keys())} "
                         "(cameras: serve --image_keys)")
    views = []
    for key in k.image_keys:
      if key not in obs:
        raise RequestError(f"missing camera {key!r} (uint8 [{self.image_shape[0]}, {self.image_shape[1]}, 3]); "
                           f"every request needs {list(k.image_keys)}")
      img = obs[key]
      want = self.image_shape + (3,)
      if not isinstance(img, np.ndarray) or img.shape != want or img.dtype != np.uint8:
        raise RequestError(f"{key!r} must be a uint8 array of shape {want}; got {_describe(img)}")
      views.append(img)
    if c.proprio_dim:
      parts = [(k.state_key, c.state_dim, "")] + ([(k.prev_action_key, c.action_dim, ", the last executed action: "
                                                    "zeros at an episode's start")] if c.prev_action else [])
      vals = []
      for key, dim, what in parts:
        if key not in obs:
          raise RequestError(f"missing {key!r} (float [{dim}]{what})")
        st = obs[key]
        if not isinstance(st, np.ndarray) or st.shape != (dim,) or st.dtype.kind not in "iuf":
          raise RequestError(f"{key!r} must be a float array of shape ({dim},); got {_describe(st)}")
        vals.append(st.astype(np.float32))
        if not np.all(np.isfinite(vals[-1])):
          raise RequestError(f"{key!r} contains NaN or Inf: {st.tolist()}")
      state = policy_lib.proprio_input(c, *vals)  # the model's raw proprio [proprio_dim]
    else:
      state = np.zeros((1,), np.float32)  # the model has no proprio token; a sent state is unused
    if k.prompt_key not in obs:
      raise RequestError(f"missing {k.prompt_key!r} (the instruction, a str)")
    prompt = obs[k.prompt_key]
    if not isinstance(prompt, str):
      raise RequestError(f"{k.prompt_key!r} must be a str; got {_describe(prompt)}")
    seed = obs.get(SEED_KEY, 0)
    if isinstance(seed, np.integer):
      seed = int(seed)
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2 ** 32:
      raise RequestError(f"{SEED_KEY!r} must be an int in [0, 2**32); got {_describe(seed)}")
    extras: Dict[str, Any] = {"seed": seed}
    try:
      ids, valid = text.encode_prompts(self.policy.text_tokenizer, [prompt], c.max_prompt_len,
                                       on_overflow="error", **self._prompt_kwargs)
    except ValueError as e:
      if self.prompt_overflow == "error":
        raise RequestError(f"prompt too long: {e} (or serve --prompt_overflow=truncate)") from None
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ids, valid = text.encode_prompts(self.policy.text_tokenizer, [prompt], c.max_prompt_len,
                                         on_overflow="warn", **self._prompt_kwargs)
      extras["prompt_truncated"] = True
    return Request(images=np.stack(views), state=state, prompt_ids=ids[0], prompt_valid=valid[0], seed=seed), extras

  # ------------------------------------------------------------ websocket
  def _process_request(self, connection: ServerConnection, request):
    if request.headers.get("Upgrade", "").lower() != "websocket":  # plain HTTP: health / stats
      if request.path.split("?")[0] == "/stats":
        resp = connection.respond(http.HTTPStatus.OK, json.dumps(self.stats()) + "\n")
        resp.headers["Content-Type"] = "application/json"
        return resp
      if self.draining:
        return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "draining\n")
      return connection.respond(http.HTTPStatus.OK, "OK\n")
    if self.draining:
      return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "server is shutting down\n")
    if self._open >= self.max_clients:
      return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                f"server is full ({self.max_clients} clients; serve --max_clients)\n")
    return None

  def stats(self) -> Dict[str, Any]:
    b = self.batcher.snapshot()
    return dict(self.counters, open_connections=self._open, pending=self.batcher.pending(), in_flight=self._in_flight, draining=self.draining,
                batches=b["batches"], batched_requests=b["requests"], padded_rows=b["padded_rows"],
                batch_sizes={str(k): v for k, v in sorted(b["batch_sizes"].items())})

  async def _handler(self, ws: ServerConnection) -> None:
    self.counters["connections"] += 1
    self._open += 1
    peer = ws.remote_address
    log.info("connection from %s", peer)
    try:
      await ws.send(wire.packb(self.metadata()))
      prev_total_ms = None
      async for message in ws:
        t0 = time.monotonic()
        self.counters["requests"] += 1
        if self.draining:
          await ws.send("server is shutting down; no new requests (reconnect to a running server)")
          break
        self._in_flight += 1
        try:
          try:
            req, extras = self.parse_request(message)
            fut = self.batcher.submit(req)
          except (RequestError, Overloaded, Closed) as e:
            self.counters["bad_requests" if isinstance(e, RequestError) else "errors"] += 1
            await ws.send(f"{'bad request' if isinstance(e, RequestError) else 'unavailable'}: {e}")
            continue
          except Exception as e:  # a bug in parsing must not take the connection down silently
            self.counters["errors"] += 1
            log.exception("could not parse a request")
            await ws.send(f"internal error while parsing the request: {type(e).__name__}: {e}")
            continue
          try:
            actions, info = await asyncio.wrap_future(fut)
          except Exception as e:  # the jitted call failed: this request fails, the server goes on
            self.counters["errors"] += 1
            log.exception("inference failed")
            await ws.send(f"internal error: {type(e).__name__}: {e}")
            continue
          timing = dict(info, total_ms=1000 * (time.monotonic() - t0))
          if prev_total_ms is not None:
            timing["prev_total_ms"] = prev_total_ms
          await ws.send(wire.packb(dict(extras, actions=actions, server_timing=timing)))
          self.counters["replies"] += 1
          prev_total_ms = 1000 * (time.monotonic() - t0)
        finally:
          self._in_flight -= 1
    except websockets.ConnectionClosed:
      pass
    finally:
      self._open -= 1
    log.info("connection from %s closed", peer)

  async def serve(self, ready: Optional[threading.Event] = None) -> None:
    """Serves until `request_stop()`; then drains in-flight requests and returns."""
    self._loop = asyncio.get_running_loop()
    self._stop = asyncio.Event()
    self.batcher.start()
    try:
      async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                       max_size=self.max_message_bytes, max_queue=2, compression=None,
                       logger=logging.getLogger("websockets.server")) as server:
        self._server = server
        self.port = server.sockets[0].getsockname()[1]
        if ready is not None:
          ready.set()
        await self._stop.wait()
        self.draining = True  # from here new handshakes get 503 and health checks 'draining'
        self.batcher.flush()
        deadline = time.monotonic() + self.drain_timeout_s
        while (self._in_flight or self.batcher.pending()) and time.monotonic() < deadline:
          await asyncio.sleep(0.01)
        if self._in_flight:
          log.warning("drain timeout (%.0f s): closing %d in-flight requests", self.drain_timeout_s, self._in_flight)
        server.close(close_connections=True, reason="server shutting down")  # 1001 going away
        await server.wait_closed()
    finally:
      self.batcher.stop(timeout=self.drain_timeout_s)

  def request_stop(self) -> None:
    """Thread-safe: begin the drain (what SIGTERM does)."""
    if self._loop is not None and self._stop is not None:
      self._loop.call_soon_threadsafe(self._stop.set)

  # -------------------------------------------------- in-process (tests)
  def start_in_thread(self, timeout: float = 60.0) -> threading.Thread:
    """Runs `serve()` on a daemon thread; returns once it accepts connections (self.port is bound)."""
    ready = threading.Event()
    errors = []

    def run():
      try:
        asyncio.run(self.serve(ready))
      except BaseException as e:  # surfaced below
        errors.append(e)
        ready.set()

    thread = threading.Thread(target=run, name="ddvla-serve", daemon=True)
    thread.start()
    if not ready.wait(timeout) or errors:
      raise RuntimeError(f"server did not start: {errors[0] if errors else 'timeout'}")
    self._thread = thread
    return thread

  def stop_thread(self, timeout: float = 60.0) -> None:
    self.request_stop()
    self._thread.join(timeout)
