"""Load on `python -m ddvla_jax.serve` over loopback: N concurrent clients x M requests.

What is measured, per concurrency level N: every client (a thread with its own
`openpi_client` WebsocketClientPolicy, or a plain websockets client when
openpi-client is not installed) sends M openpi LIBERO-style observations
(two uint8 views, an 8-dim float64 state, a prompt) one after another; the
latency of a request is send -> reply decoded, on the client. Reported: p50 /
p90 / p99 / max latency, requests/s over the level (first send to last
reply), the server's batch-size histogram (from GET /stats), and beside it
the in-process `Policy.infer` latency for one observation in this process
(the same model, no network, no batching), so the overhead of the
serialization, the socket and the batching wait is visible.

The server runs as a subprocess (`--port 0`, loopback only), so its RSS can be
read from /proc; with `--soak_s` it then serves a paced load (`--soak_rps`)
for that long and RSS is sampled every `--rss_every_s`.

Bounded: each level stops after M requests per client or `--level_timeout_s`,
whichever comes first; the whole run after `--max_s`.

  python benchmarks/serve_load.py --out benchmarks/results/serve_load_tiny_cpu.json
  python benchmarks/serve_load.py --preset small --clients 1,8,32 --requests 50 \\
      --out benchmarks/results/serve_load_small_h200.json          # on a GPU box (name the card)
  python benchmarks/serve_load.py --soak_s 600 --clients 2 --requests 20 --out /tmp/soak.json
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from typing import Dict, List

import numpy as np

# The server subprocess and this process (in-process latency) share one GPU: with JAX's default
# preallocation of 75% of its memory the second one finds too little and XLA logs a page of
# failed allocations (seen on an H200). Set before anything below imports jax.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

from ddvla_jax import benchmarking as bench
from ddvla_jax import hardware
from ddvla_jax.serving import wire
from ddvla_jax.serving.demo import INSTRUCTIONS, write_random_workdir

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the server runs from the checkout


class PlainClient:  # what benchmarks use when openpi-client is not installed
  """The openpi protocol with `websockets` alone: metadata on connect, msgpack map in, map (or error text) out."""

  def __init__(self, host: str, port: int):
    from websockets.sync.client import connect
    self._ws = connect(f"ws://{host}:{port}", compression=None, max_size=None)
    self.metadata = wire.unpackb(self._ws.recv())

  def infer(self, obs: dict) -> dict:
    self._ws.send(wire.packb(obs))
    reply = self._ws.recv()
    if isinstance(reply, str):
      raise RuntimeError(f"server error: {reply}")
    return wire.unpackb(reply)

  def close(self):
    self._ws.close()


def client_kind() -> str:
  try:
    import openpi_client.websocket_client_policy  # noqa: F401
  except ImportError:
    return "plain websockets + ddvla_jax.serving.wire"
  return "openpi_client.WebsocketClientPolicy"


def make_client(host: str, port: int):
  if client_kind().startswith("openpi"):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    return WebsocketClientPolicy(host, port)
  return PlainClient(host, port)


def close_client(c) -> None:
  ws = getattr(c, "_ws", None)  # WebsocketClientPolicy has no close(); an open connection counts as a peer
  if ws is not None:
    ws.close()


def observation(i: int, size: int) -> dict:
  rng = np.random.default_rng(i)
  return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
          "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
          "observation/state": rng.normal(size=8), "prompt": INSTRUCTIONS[i % len(INSTRUCTIONS)], "seed": i}


def rss_mb(pid: int) -> float:
  with open(f"/proc/{pid}/status") as f:
    for line in f:
      if line.startswith("VmRSS:"):
        return int(line.split()[1]) / 1024.0
  raise RuntimeError(f"no VmRSS for pid {pid}")


def get_json(url: str) -> dict:
  with urllib.request.urlopen(url, timeout=10) as r:
    return json.loads(r.read())


def percentiles(ms: List[float]) -> Dict[str, float]:
  s = sorted(ms)
  pick = lambda q: s[min(len(s) - 1, int(round(q * (len(s) - 1))))]
  return {"p50_ms": pick(0.5), "p90_ms": pick(0.9), "p99_ms": pick(0.99), "max_ms": s[-1],
          "mean_ms": statistics.fmean(s), "n": len(s)}


def run_level(port: int, n: int, m: int, size: int, timeout_s: float) -> dict:
  clients = [make_client("127.0.0.1", port) for _ in range(n)]
  for c in clients:  # one untimed request each: first-call warmup of the connection
    c.infer(observation(0, size))
  before = get_json(f"http://127.0.0.1:{port}/stats")
  lat: List[float] = []
  timing: Dict[str, List[float]] = {"queue_ms": [], "infer_ms": [], "total_ms": []}
  errors: List[str] = []
  lock = threading.Lock()
  deadline = time.monotonic() + timeout_s

  def worker(k):
    for j in range(m):
      if time.monotonic() > deadline:
        return
      obs = observation(k * 1000 + j, size)
      t = time.perf_counter()
      try:
        reply = clients[k].infer(obs)
        assert reply["actions"].ndim == 2
      except Exception as e:  # counted, not fatal
        with lock:
          errors.append(f"{type(e).__name__}: {e}")
        continue
      with lock:
        lat.append(1000 * (time.perf_counter() - t))
        for key, v in timing.items():
          v.append(reply["server_timing"][key])

  threads = [threading.Thread(target=worker, args=(k,)) for k in range(n)]
  t0 = time.perf_counter()
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  wall = time.perf_counter() - t0
  after = get_json(f"http://127.0.0.1:{port}/stats")
  hist = {b: after["batch_sizes"].get(b, 0) - before["batch_sizes"].get(b, 0) for b in after["batch_sizes"]}
  for c in clients:
    close_client(c)
  return {"clients": n, "requests_per_client": m, **percentiles(lat), "requests_per_s": len(lat) / wall,
          "wall_s": wall, "errors": len(errors), "first_errors": errors[:3],
          "batch_size_histogram": {b: v for b, v in hist.items() if v},
          "batches": after["batches"] - before["batches"],
          # Server-side means: queue (waiting for batch mates / the previous batch), the jitted call, and
          # parse -> reply-ready (the rest of the client latency is msgpack, the socket and the client).
          "server_mean_ms": {k: statistics.fmean(v) for k, v in timing.items() if v}}


def server_env() -> Dict[str, str]:
  """The server subprocess's environment: unbuffered (its 'serving ...' line is read live) and,
  like this process, no GPU memory preallocation (the two share the card)."""
  return dict(os.environ, PYTHONUNBUFFERED="1",
              XLA_PYTHON_CLIENT_PREALLOCATE=os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE", "false"))


def in_process_latency(workdir: str, size: int, repeats: int) -> dict:
  import jax
  from ddvla_jax.policy import Policy
  policy = Policy.from_checkpoint(workdir)
  o = observation(0, size)
  batch = {"images": np.stack([o["observation/image"], o["observation/wrist_image"]])[None],
           "proprio": o["observation/state"][None].astype(np.float32), "instruction": [o["prompt"]]}
  policy.infer(batch, rng=jax.random.key(0))
  times = []
  for i in range(repeats):
    t = time.perf_counter()
    policy.infer(batch, rng=jax.random.key(i))
    times.append(1000 * (time.perf_counter() - t))
  return percentiles(times)


def soak(port: int, pid: int, seconds: float, rps: float, clients: int, size: int, every_s: float) -> dict:
  cs = [make_client("127.0.0.1", port) for _ in range(clients)]
  samples = [(0.0, rss_mb(pid))]
  stop = time.monotonic() + seconds
  count, errors, lock = [0], [0], threading.Lock()

  def worker(k):
    period = clients / rps
    nxt = time.monotonic()
    j = 0
    while time.monotonic() < stop:
      try:
        cs[k].infer(observation(k * 100000 + j, size))
        ok = True
      except Exception:
        ok = False
      with lock:
        (count if ok else errors)[0] += 1
      j += 1
      nxt += period
      time.sleep(max(0.0, nxt - time.monotonic()))

  threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(clients)]
  t0 = time.monotonic()
  for t in threads:
    t.start()
  while time.monotonic() < stop:
    time.sleep(min(every_s, max(0.0, stop - time.monotonic())))
    samples.append((time.monotonic() - t0, rss_mb(pid)))
  for t in threads:
    t.join(30)
  for c in cs:
    close_client(c)
  return {"seconds": seconds, "target_rps": rps, "clients": clients, "requests": count[0], "errors": errors[0],
          "rss_start_mb": samples[0][1], "rss_end_mb": samples[-1][1], "rss_max_mb": max(s[1] for s in samples),
          "rss_samples": [[round(t, 1), round(r, 1)] for t, r in samples]}


def machine() -> dict:
  info = {"nproc": os.cpu_count()}
  try:
    with open("/proc/cpuinfo") as f:
      m = re.search(r"model name\s*:\s*(.*)", f.read())
    info["cpu"] = m.group(1) if m else None
  except OSError:
    pass
  return info


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--out", required=True)
  p.add_argument("--machine_note", default="", help="free text naming the machine (e.g. 'shared 2-core CPU')")
  p.add_argument("--workdir", default=None, help="a trained workdir (default: random params of --preset)")
  p.add_argument("--preset", default="tiny")
  p.add_argument("--clients", default="1,2,4,8")
  p.add_argument("--requests", type=int, default=40, help="timed requests per client per level")
  p.add_argument("--buckets", default="1,2,4,8")
  p.add_argument("--max_wait_ms", type=float, default=5.0)
  p.add_argument("--level_timeout_s", type=float, default=120.0)
  p.add_argument("--max_s", type=float, default=1200.0, help="the whole run, compile included")
  p.add_argument("--infer_repeats", type=int, default=50)
  p.add_argument("--soak_s", type=float, default=0.0)
  p.add_argument("--soak_rps", type=float, default=20.0)
  p.add_argument("--soak_clients", type=int, default=2)
  p.add_argument("--rss_every_s", type=float, default=30.0)
  args = p.parse_args(argv)
  t_start = time.monotonic()
  tmp = tempfile.TemporaryDirectory()
  workdir = args.workdir
  if workdir is None:
    workdir = os.path.join(tmp.name, "wd")
    write_random_workdir(workdir, args.preset)
  from ddvla_jax.policy import Policy
  cfg = Policy.from_checkpoint(workdir).config
  size = cfg.image_size
  env = server_env()
  proc = subprocess.Popen([sys.executable, "-m", "ddvla_jax.serve", f"--workdir={workdir}", "--port=0",
                           f"--buckets={args.buckets}", f"--max_wait_ms={args.max_wait_ms}", "--log_level=WARNING"],
                          cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, text=True)
  report = {"benchmark": "serve_load", "machine": dict(machine(), note=args.machine_note), **hardware.device_info(),
            "preset": args.preset, "workdir": args.workdir or f"random {args.preset} params",
            "shapes": {"views": cfg.num_views, "image_size": size, "horizon": cfg.horizon,
                       "action_dim": cfg.action_dim},
            "buckets": args.buckets, "max_wait_ms": args.max_wait_ms, "levels": []}
  try:
    port = None
    for line in proc.stdout:
      m = re.match(r"compiled in ([\d.]+) s", line)
      if m:
        report["server_compile_s"] = float(m.group(1))
      m = re.match(r"serving ws://127\.0\.0\.1:(\d+)", line)
      if m:
        port = int(m.group(1))
        break
    if port is None:
      raise RuntimeError("the server exited before serving")
    threading.Thread(target=proc.stdout.read, daemon=True).start()  # keep its pipe drained
    report["client"] = client_kind()
    report["server_rss_mb_after_compile"] = rss_mb(proc.pid)
    report["in_process_policy_infer_b1"] = in_process_latency(workdir, size, args.infer_repeats)
    bench.write_report(report, args.out)
    for n in (int(s) for s in args.clients.split(",")):
      if time.monotonic() - t_start > args.max_s:
        report["cut_short"] = f"--max_s {args.max_s} reached before {n} clients"
        break
      report["levels"].append(run_level(port, n, args.requests, size, args.level_timeout_s))
      lv = report["levels"][-1]
      print(f"{n} clients: p50 {lv['p50_ms']:.1f} ms p99 {lv['p99_ms']:.1f} ms {lv['requests_per_s']:.1f} req/s "
            f"batches {lv['batch_size_histogram']}", flush=True)
      bench.write_report(report, args.out)
    if args.soak_s > 0:
      report["soak"] = soak(port, proc.pid, args.soak_s, args.soak_rps, args.soak_clients, size, args.rss_every_s)
      print(f"soak: rss {report['soak']['rss_start_mb']:.0f} -> {report['soak']['rss_end_mb']:.0f} MB over "
            f"{report['soak']['requests']} requests", flush=True)
    report["server_rss_mb_end"] = rss_mb(proc.pid)
    report["total_s"] = time.monotonic() - t_start
    bench.write_report(report, args.out)
  finally:
    if proc.poll() is None:
      proc.send_signal(signal.SIGTERM)
      try:
        proc.wait(60)
      except subprocess.TimeoutExpired:
        proc.kill()
    tmp.cleanup()
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
