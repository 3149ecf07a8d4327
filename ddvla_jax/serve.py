"""`python -m ddvla_jax.serve --workdir=DIR`: a policy server for openpi clients.

    python -m ddvla_jax.serve --workdir=runs/tiny [--step=N] [--host=127.0.0.1] [--port=8000]

Loads `Policy.from_checkpoint(workdir, step)`, compiles one executable per
batch bucket before it accepts connections, then serves the openpi websocket
protocol (msgpack-numpy; `openpi_client.websocket_client_policy.WebsocketClientPolicy`
works unchanged). SIGTERM or SIGINT drains in-flight requests and exits 0.
Protocol, options and measured latency: docs/serving.md.
"""
from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import signal
import socket
import sys
import threading
import time
from typing import Callable, Optional, Sequence

from ddvla_jax.serving.batcher import parse_buckets


def _image_shape(spec: str):
  try:
    parts = [int(s) for s in spec.split(",")]
  except ValueError:
    parts = []
  if len(parts) == 1:
    parts = parts * 2
  if len(parts) != 2 or min(parts) < 1:
    raise argparse.ArgumentTypeError(f"--image_size must be S or H,W (positive ints); got {spec!r}")
  return tuple(parts)


def _buckets(spec: str):
  try:
    return parse_buckets(spec)
  except ValueError as e:
    raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog="python -m ddvla_jax.serve", description=__doc__.split("\n")[0],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
  p.add_argument("--workdir", required=True, help="training workdir (meta/ + checkpoints/)")
  p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest complete one)")
  p.add_argument("--weights", default="auto", choices=("auto", "ema", "params"),
                 help="the checkpoint's EMA params or its trained ones (auto: the EMA where there is one)")
  p.add_argument("--host", default="127.0.0.1", help="bind address; 0.0.0.0 exposes the server to the network")
  p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port, printed at start)")
  p.add_argument("--image_size", type=_image_shape, default=None,
                 help="S or H,W of request images (default: the model's image size); resized on device")
  p.add_argument("--image_keys", default="observation/image,observation/wrist_image",
                 help="request keys of the model's camera views, in view order (image, wrist_image)")
  p.add_argument("--state_key", default="observation/state", help="request key of the raw proprio state")
  p.add_argument("--prev_action_key", default="observation/prev_action",
                 help="request key of the last executed action (models trained with model.prev_action)")
  p.add_argument("--prompt_key", default="prompt", help="request key of the instruction")
  p.add_argument("--prompt_overflow", choices=("error", "truncate"), default="error",
                 help="a prompt over the model's max_prompt_len tokens: refuse it, or cut it and say so in the reply")
  p.add_argument("--buckets", type=_buckets, default=(1, 2, 4, 8),
                 help="padded batch sizes, one executable each (the largest is the max batch)")
  p.add_argument("--max_wait_ms", type=float, default=5.0, help="how long the oldest request waits for batch mates")
  p.add_argument("--max_message_mb", type=float, default=4.0, help="largest request frame; bigger closes with 1009")
  p.add_argument("--max_clients", type=int, default=32, help="concurrent connections; more get HTTP 503")
  p.add_argument("--drain_timeout_s", type=float, default=30.0, help="on SIGTERM, time given to in-flight requests")
  p.add_argument("--decode", action="append", default=[], metavar="FIELD=VALUE",
                 help="override a decoder setting of the checkpoint, repeatable (steps=4, ranking=random, "
                      "tau0=0, decoder=ar, ...); values are JSON, else strings")
  p.add_argument("--log_level", default="INFO", help="logging level")
  return p


async def serve_until_signal(server, on_ready: Optional[Callable[[], None]] = None) -> None:
  """Runs `server.serve()` in this (main) thread's loop; SIGTERM or SIGINT starts the drain.

  Returns once in-flight requests are answered and connections closed.
  """
  loop = asyncio.get_running_loop()

  signalled = []

  def on_signal(sig):
    # GNU `timeout` (and many process managers) signal the process and then its group, so the
    # same SIGTERM can arrive twice: a drain already asked for is left to finish, unannounced.
    if signalled:
      return
    signalled.append(sig)
    print(f"{signal.Signals(sig).name}: draining {server.batcher.pending()} queued request(s), "
          "refusing new ones", flush=True)
    server.request_stop()

  for sig in (signal.SIGTERM, signal.SIGINT):
    loop.add_signal_handler(sig, on_signal, sig)
  try:
    started = threading.Event()
    task = asyncio.create_task(server.serve(started))
    while not started.is_set() and not task.done():
      await asyncio.sleep(0.005)
    if started.is_set() and on_ready is not None:
      on_ready()
    await task
  finally:
    for sig in (signal.SIGTERM, signal.SIGINT):
      loop.remove_signal_handler(sig)


def decode_changes(items: Sequence[str]) -> dict:
  """['steps=4', 'ranking=random'] -> {'steps': 4, 'ranking': 'random'} for `Policy.with_decoding`."""
  changes = {}
  for item in items:
    key, sep, raw = item.partition("=")
    if not sep or not key.strip():
      raise ValueError(f"--decode takes FIELD=VALUE (e.g. steps=4); got {item!r}")
    try:
      changes[key.strip()] = json.loads(raw)
    except json.JSONDecodeError:
      changes[key.strip()] = raw
  return changes


def main(argv: Optional[Sequence[str]] = None) -> int:
  args = build_parser().parse_args(argv)
  logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                      stream=sys.stderr)
  # orbax logs every checkpoint open at absl INFO (30 lines); its warnings still show, and the
  # read-only notes are dropped where the checkpoint is opened (checkpoints.Checkpointer).
  logging.getLogger("absl").setLevel(max(logging.WARNING, logging.getLogger().level))
  from ddvla_jax import checkpoints, compile_cache
  compile_cache.enable()
  from ddvla_jax.policy import Policy
  from ddvla_jax.serving.server import KeyMap, PolicyServer

  try:
    t = time.perf_counter()
    policy = Policy.from_checkpoint(args.workdir, step=args.step, weights=args.weights)
    load_s = time.perf_counter() - t
    changes = decode_changes(args.decode)
    if changes:
      fields = [f.name for f in dataclasses.fields(policy.decode_config)] + ["decoder"]
      unknown = sorted(set(changes) - set(fields))
      if unknown:
        raise ValueError(f"--decode {unknown[0]}=...: not a decoder setting; known: {', '.join(fields)}")
      policy = policy.with_decoding(**changes)  # DecodeConfig validates the values
    keys = KeyMap(image_keys=tuple(s.strip() for s in args.image_keys.split(",") if s.strip()),
                  state_key=args.state_key, prompt_key=args.prompt_key, prev_action_key=args.prev_action_key)
    server = PolicyServer(policy, host=args.host, port=args.port, image_shape=args.image_size, keys=keys,
                          buckets=args.buckets, max_wait_ms=args.max_wait_ms,
                          max_message_bytes=int(args.max_message_mb * (1 << 20)), max_clients=args.max_clients,
                          prompt_overflow=args.prompt_overflow, drain_timeout_s=args.drain_timeout_s)
  except (checkpoints.CheckpointError, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if args.port:  # fail before a long compile if the port is taken
    try:
      socket.create_server((args.host, args.port)).close()
    except OSError as e:
      print(f"error: cannot serve on {args.host}:{args.port}: {e}", file=sys.stderr)
      return 2
  print(f"loaded {args.workdir} step {policy.step} in {load_s:.1f} s; compiling buckets {list(server.batcher.buckets)} "
        f"for images {server.image_shape}", flush=True)
  t = time.perf_counter()
  server.compile_times = server.batcher.compile()  # also sent in the metadata
  per = ", ".join(f"{b}: {s:.1f} s" for b, s in server.compile_times.items())
  print(f"compiled in {time.perf_counter() - t:.1f} s ({per})", flush=True)
  if args.host not in ("127.0.0.1", "localhost", "::1"):
    print(f"warning: listening on {args.host}, reachable from the network with no authentication", flush=True)

  def ready():
    print(f"serving ws://{args.host}:{server.port} (health: GET http://{args.host}:{server.port}/healthz)",
          flush=True)

  try:
    asyncio.run(serve_until_signal(server, ready))
  except OSError as e:
    print(f"error: cannot serve on {args.host}:{args.port}: {e}", file=sys.stderr)
    return 2
  s = server.stats()
  print(f"stopped: {s['replies']} replies, {s['bad_requests']} bad requests, {s['batches']} batches", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
