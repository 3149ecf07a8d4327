"""`ddvla_jax.serve`: the openpi websocket protocol against the real openpi-client, batching, faults.

The client is `openpi_client.websocket_client_policy.WebsocketClientPolicy` from
PyPI (openpi-client 0.1.2). Its wheel pins numpy<2, which clashes with jax
0.11, so it is installed without its dependencies (all of which, dm-tree,
msgpack, pillow, websockets, are already ours):

    pip install --no-deps openpi-client==0.1.2

Frames openpi-client cannot send (text, garbage, oversize, a half-finished
request) go through a raw `websockets.sync.client` connection.
"""
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import jax
import numpy as np
import pytest
import websockets
from websockets.sync.client import connect

from _fixtures import REPO
from ddvla_jax.policy import Policy
from ddvla_jax.serving import wire
from ddvla_jax.serving.demo import write_random_workdir
from ddvla_jax.serving.server import PolicyServer

openpi_client = pytest.importorskip(
    "openpi_client.websocket_client_policy",
    reason="needs openpi-client: pip install --no-deps openpi-client==0.1.2 (its numpy<2 pin clashes with jax)")
from openpi_client import msgpack_numpy as openpi_msgpack  # noqa: E402

Client = openpi_client.WebsocketClientPolicy
INSTR = ["pick up the red block", "open the drawer", "push the blue bowl left"]
STEP = 7
S = 32  # tiny preset image size


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  wd = str(tmp_path_factory.mktemp("serve_wd"))
  write_random_workdir(wd, "tiny", step=STEP, instructions=INSTR, decode_steps=4, horizon=2)
  return wd


@pytest.fixture(scope="module")
def policy(workdir):
  return Policy.from_checkpoint(workdir)


@pytest.fixture(scope="module")
def server(policy):
  # One bucket (a single request is padded to 4): each compile costs seconds on a 2-core CPU.
  srv = PolicyServer(policy, port=0, buckets=(4,), max_message_bytes=64 << 10)
  srv.batcher.compile()
  srv.start_in_thread()
  yield srv
  srv.stop_thread()


def _obs(i=0, seed=None, **changes):
  rng = np.random.default_rng(i)
  obs = {"observation/image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
         "observation/wrist_image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
         "observation/state": rng.normal(size=8),  # float64, as LIBERO clients send it
         "prompt": INSTR[i % len(INSTR)]}
  if seed is not None:
    obs["seed"] = seed
  obs.update(changes)
  return obs


def _reference(policy, obs):
  """What in-process `Policy.infer` gives for one openpi observation ([H, 7])."""
  batch = {"images": np.stack([obs["observation/image"], obs["observation/wrist_image"]])[None],
           "proprio": np.asarray(obs["observation/state"], np.float32)[None], "instruction": [obs["prompt"]]}
  return policy.infer(batch, rng=jax.random.key(obs.get("seed", 0)))[0]


def _wait_for(cond, what, timeout=60.0):
  end = time.monotonic() + timeout
  while not cond():
    if time.monotonic() > end:
      raise AssertionError(f"timed out waiting for {what}")
    time.sleep(0.01)


def _get(url):
  try:
    with urllib.request.urlopen(url, timeout=10) as r:
      return r.status, r.read().decode()
  except urllib.error.HTTPError as e:
    return e.code, e.read().decode()


# ------------------------------------------------------------------- wire
def test_wire_matches_openpi_msgpack_numpy_and_refuses_unsafe_frames():
  obj = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.uint8(7), "c": "x", "d": [1, 2.5, None],
         "e": np.zeros((0, 4), bool)}
  for packed in (wire.packb(obj), openpi_msgpack.packb(obj)):
    for back in (wire.unpackb(packed), openpi_msgpack.unpackb(packed)):
      np.testing.assert_array_equal(back["a"], obj["a"])
      assert back["a"].dtype == np.float32 and back["b"] == 7 and back["b"].dtype == np.uint8
      assert back["c"] == "x" and back["d"] == [1, 2.5, None] and back["e"].shape == (0, 4)
  arr = lambda kw: wire.msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4",
                                              b"shape": [2], **kw}}, use_bin_type=True)
  with pytest.raises(wire.WireError, match=r"dtype '\|O' is not allowed"):
    wire.unpackb(arr({b"dtype": "|O"}))
  with pytest.raises(wire.WireError, match=r"needs 12 bytes; got 8"):
    wire.unpackb(arr({b"shape": [3]}))
  with pytest.raises(wire.WireError, match="non-negative ints"):
    wire.unpackb(arr({b"shape": [-2, -1]}))
  with pytest.raises(wire.WireError, match="unknown array dtype"):
    wire.unpackb(arr({b"dtype": "nonsense"}))
  with pytest.raises(wire.WireError, match="not a msgpack message"):
    wire.unpackb(b"\xc1\xc1 not msgpack")
  with pytest.raises(TypeError, match="cannot send a object array"):
    wire.packb({"x": np.array([None])})
  with pytest.raises(TypeError, match="cannot send a set"):
    wire.packb({"x": {1}})


# --------------------------------------------------------------- protocol
def test_metadata_matches_the_checkpoint(server, policy):
  meta = Client("127.0.0.1", server.port).get_server_metadata()
  c = policy.config
  assert meta["checkpoint_step"] == STEP and meta["action_horizon"] == c.horizon == 2 and meta["action_dim"] == 7
  assert meta["weights"] == "params"  # a run without EMA
  assert meta["camera_keys"] == ["observation/image", "observation/wrist_image"]
  assert meta["image_shape"] == [S, S, 3] and meta["state_dim"] == 8 and meta["max_prompt_tokens"] == c.max_prompt_len
  assert meta["decode_config"] == policy.decode_config.to_dict() and meta["decode_config"]["steps"] == 4
  assert meta["decoder"] == "diffusion" and meta["batch_buckets"] == [4]


def test_round_trip_equals_policy_infer(server, policy):
  client = Client("127.0.0.1", server.port)
  seen = []
  for obs in (_obs(0), _obs(1, seed=5), _obs(1, seed=6), _obs(2, seed=2 ** 32 - 1)):
    reply = client.infer(obs)
    assert reply["actions"].shape == (2, 7) and reply["actions"].dtype == np.float32
    np.testing.assert_array_equal(reply["actions"], _reference(policy, obs))
    assert reply["seed"] == obs.get("seed", 0)
    timing = reply["server_timing"]
    assert timing["batch_size"] == 1 and timing["padded_batch_size"] == 4 and timing["infer_ms"] > 0
    seen.append(reply["actions"])
  assert not np.array_equal(seen[1], seen[2])  # the seed reaches the decoder (tau0 = 1 samples)


def test_concurrent_clients_share_one_call_and_batch_mates_change_nothing(server, policy):
  obs = [_obs(i, seed=10 + i) for i in range(3)]
  solo = [_reference(policy, o) for o in obs]
  clients = [Client("127.0.0.1", server.port) for _ in obs]
  replies = [None] * 3
  batches0 = server.batcher.stats["batches"]
  server.batcher.hold()
  try:
    threads = [threading.Thread(target=lambda i=i: replies.__setitem__(i, clients[i].infer(obs[i]))) for i in range(3)]
    for t in threads:
      t.start()
    _wait_for(lambda: server.batcher.pending() == 3, "3 queued requests")
  finally:
    server.batcher.release()
  for t in threads:
    t.join(60)
  assert server.batcher.stats["batches"] == batches0 + 1
  for r, want in zip(replies, solo):
    assert r["server_timing"]["batch_size"] == 3 and r["server_timing"]["padded_batch_size"] == 4
    np.testing.assert_array_equal(r["actions"], want)


def test_a_row_does_not_depend_on_its_batch_mates(server, policy):
  """Same request alone, and at row 2 of a padded batch of 4 beside other observations and seeds."""
  p, b = policy, server.batcher
  mk = lambda o: server.parse_request(wire.packb(o))[0]
  target = mk(_obs(1, seed=3))
  alone = b.infer_many([target])[0]
  mates = b.infer_many([mk(_obs(0, seed=3)), mk(_obs(2, seed=99)), target])  # both padded to 4
  np.testing.assert_array_equal(mates[2], alone)
  np.testing.assert_array_equal(alone, _reference(p, _obs(1, seed=3)))
  assert not np.array_equal(mates[0], mates[2])


BAD = [
    (lambda o: {k: v for k, v in o.items() if k != "prompt"}, r"missing 'prompt'"),
    (lambda o: {k: v for k, v in o.items() if k != "observation/wrist_image"}, r"missing camera 'observation/wrist_image'"),
    (lambda o: dict(o, **{"observation/image": o["observation/image"][:16]}),
     r"'observation/image' must be a uint8 array of shape \(32, 32, 3\); got array shape \(16, 32, 3\)"),
    (lambda o: dict(o, **{"observation/image": o["observation/image"].astype(np.float32)}), r"dtype float32"),
    (lambda o: dict(o, **{"observation/state": np.full(8, np.nan)}), r"'observation/state' contains NaN"),
    (lambda o: dict(o, **{"observation/state": np.zeros(7)}), r"shape \(8,\); got array shape \(7,\)"),
    (lambda o: dict(o, **{"observation/left_image": o["observation/image"]}), r"unknown key\(s\) \['observation/left_image'\]"),
    (lambda o: dict(o, prompt=7), r"'prompt' must be a str"),
    (lambda o: dict(o, prompt="pick " * 40), r"prompt too long: prompt 0 has \d+ tokens > max_len=24"),
    (lambda o: dict(o, seed=-1), r"'seed' must be an int in \[0, 2\*\*32\)"),
    (lambda o: [1, 2], r"request must be a map"),
]


def test_every_bad_request_gets_an_error_and_the_next_good_one_succeeds(server, policy):
  client = Client("127.0.0.1", server.port)
  good = _obs(0)
  want = _reference(policy, good)
  for make, pattern in BAD:
    with pytest.raises(RuntimeError, match=pattern):
      client.infer(make(dict(good)))
    np.testing.assert_array_equal(client.infer(good)["actions"], want)
  # Frames openpi-client never sends: text, garbage bytes.
  with connect(f"ws://127.0.0.1:{server.port}", compression=None) as ws:
    ws.recv()  # metadata
    ws.send("hello")
    assert ws.recv() == "bad request: expected a binary msgpack frame; got a text frame"
    ws.send(b"\xc1\xc1\xc1")
    assert re.match(r"bad request: request is not msgpack-numpy: not a msgpack message", ws.recv())
    ws.send(wire.packb(good))
    np.testing.assert_array_equal(wire.unpackb(ws.recv())["actions"], want)


def test_prompt_truncation_is_reported_and_the_queue_is_bounded(server, policy):
  from ddvla_jax.serving.batcher import Batcher, Overloaded
  srv = PolicyServer(policy, port=0, buckets=(4,), prompt_overflow="truncate", executables=server.batcher.executables)
  long = _obs(0, prompt="pick up the red block " * 10)
  req, extras = srv.parse_request(wire.packb(long))
  assert extras["prompt_truncated"] is True and bool(req.prompt_valid.all())
  short_req, short_extras = srv.parse_request(wire.packb(_obs(0)))
  assert "prompt_truncated" not in short_extras and not bool(short_req.prompt_valid.all())
  assert srv.batcher.infer_many([req]).shape == (1, 2, 7)
  b = Batcher(policy, (S, S), buckets=(4,), max_pending=1)  # never started: requests stay queued
  b.submit(short_req)
  with pytest.raises(Overloaded, match=r"server overloaded: 1 requests already queued \(max_pending=1\)"):
    b.submit(short_req)
  with pytest.raises(ValueError, match="prompt_overflow='cut' is not one of"):
    PolicyServer(policy, prompt_overflow="cut")


def test_oversize_message_closes_with_1009_and_others_are_served(server, policy):
  # The reply before the fault, from the same padded program: the in-process batch-of-1 reference
  # can differ from it in a near-tied token on some CPUs (XLA's batch-4 and batch-1 programs are not
  # bitwise equal), which is what test_round_trip_equals_policy_infer covers, not this test.
  undisturbed = Client("127.0.0.1", server.port).infer(_obs(2))["actions"]
  with connect(f"ws://127.0.0.1:{server.port}", compression=None) as ws:
    ws.recv()
    ws.send(b"\0" * (server.max_message_bytes + 1))
    with pytest.raises(websockets.ConnectionClosedError) as e:
      ws.recv()
    assert e.value.rcvd.code == 1009 and "exceeds limit" in e.value.rcvd.reason
  np.testing.assert_array_equal(Client("127.0.0.1", server.port).infer(_obs(2))["actions"], undisturbed)


def test_client_that_disconnects_mid_request_does_not_disturb_the_batch(server, policy):
  stays = Client("127.0.0.1", server.port)
  undisturbed = stays.infer(_obs(2))["actions"]  # as in the oversize test: same program, before the fault
  out = {}
  server.batcher.hold()
  try:
    with connect(f"ws://127.0.0.1:{server.port}", compression=None) as gone:
      gone.recv()
      gone.send(wire.packb(_obs(0, seed=1)))
      t = threading.Thread(target=lambda: out.setdefault("r", stays.infer(_obs(1, seed=2))))
      t.start()
      _wait_for(lambda: server.batcher.pending() == 2, "2 queued requests")
      gone.close_socket()  # abrupt: no close frame
  finally:
    server.batcher.release()
  t.join(60)
  assert out["r"]["server_timing"]["batch_size"] == 2
  np.testing.assert_array_equal(out["r"]["actions"], _reference(policy, _obs(1, seed=2)))
  np.testing.assert_array_equal(stays.infer(_obs(2))["actions"], undisturbed)


def test_health_stats_and_client_limit(policy):
  srv = PolicyServer(policy, port=0, buckets=(1,), max_clients=1)  # no request is run: nothing compiles
  srv.start_in_thread()
  try:
    base = f"http://127.0.0.1:{srv.port}"
    assert _get(base + "/healthz") == (200, "OK\n") and _get(base + "/")[0] == 200
    first = Client("127.0.0.1", srv.port)
    assert first.get_server_metadata()["checkpoint_step"] == STEP
    with pytest.raises(websockets.InvalidStatus, match="503"):
      connect(f"ws://127.0.0.1:{srv.port}", compression=None)
    status, body = _get(base + "/stats")
    assert status == 200 and json.loads(body)["open_connections"] == 1
  finally:
    srv.stop_thread()
  assert not srv._thread.is_alive()


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, workdir):
  from ddvla_jax import serve
  assert serve.main([f"--workdir={tmp_path}"]) == 2
  assert "not a ddvla_jax training workdir" in capsys.readouterr().err
  assert serve.main([f"--workdir={workdir}", "--image_keys=observation/image"]) == 2
  assert "the model has 2 camera views but 1 image keys" in capsys.readouterr().err
  with pytest.raises(SystemExit):
    serve.main([f"--workdir={workdir}", "--buckets=4,2"])
  assert "increasing positive ints" in capsys.readouterr().err
  assert serve.main([f"--workdir={workdir}", "--decode=stepz=3"]) == 2
  assert "--decode stepz=...: not a decoder setting; known: steps, schedule" in capsys.readouterr().err
  assert serve.main([f"--workdir={workdir}", "--decode=steps=0"]) == 2
  assert "steps must be" in capsys.readouterr().err
  assert serve.main([f"--workdir={workdir}", "--decode=steps"]) == 2
  assert "--decode takes FIELD=VALUE" in capsys.readouterr().err
  assert serve.decode_changes(["steps=1", "ranking=random", "remask=false"]) == {
      "steps": 1, "ranking": "random", "remask": False}


# ------------------------------------------------------------------ SIGTERM
def test_sigterm_drains_in_flight_requests_then_returns(server, policy, capsys):
  """SIGTERM to this process while 3 requests wait in the queue: all 3 are answered, then the server
  stops. The signal comes twice, as GNU `timeout` sends it (to the process, then its group): one
  drain, announced once."""
  from ddvla_jax import serve
  # A 60 s batching wait and a 4th, idle client hold the 3 requests in the queue until SIGTERM flushes them.
  srv = PolicyServer(policy, port=0, buckets=(4,), max_wait_ms=60000, executables=server.batcher.executables)
  ready, out = threading.Event(), {"replies": [None] * 3}
  obs = [_obs(i, seed=20 + i) for i in range(3)]

  def clients():
    try:
      ready.wait(60)
      cs = [Client("127.0.0.1", srv.port) for _ in range(4)]
      ts = [threading.Thread(target=lambda i=i: out["replies"].__setitem__(i, cs[i].infer(obs[i]))) for i in range(3)]
      for t in ts:
        t.start()
      _wait_for(lambda: srv.batcher.pending() == 3, "3 queued requests")
      os.kill(os.getpid(), signal.SIGTERM)
      _wait_for(lambda: srv.draining, "the drain to start")
      os.kill(os.getpid(), signal.SIGTERM)  # the second one, while draining
      for t in ts:
        t.join(60)
      try:  # the idle client: refused, or already closed, depending on how far the drain got
        cs[3].infer(obs[0])
      except websockets.ConnectionClosed as e:
        out["idle"] = f"closed {e.rcvd.code}"
      except RuntimeError as e:
        out["idle"] = str(e)
    except BaseException as e:  # reported below; the server must still be stopped
      out["error"] = e
      srv.request_stop()

  helper = threading.Thread(target=clients)
  helper.start()
  import asyncio
  asyncio.run(serve.serve_until_signal(srv, ready.set))
  helper.join(60)
  assert "error" not in out, out.get("error")
  for r, o in zip(out["replies"], obs):
    assert r["server_timing"]["batch_size"] == 3
    np.testing.assert_array_equal(r["actions"], _reference(policy, o))
  assert out["idle"] == "closed 1001" or "server is shutting down; no new requests" in out["idle"], out["idle"]
  assert srv.stats()["replies"] == 3 and srv.stats()["in_flight"] == 0
  with pytest.raises(ConnectionRefusedError):
    Client("127.0.0.1", srv.port)
  printed = capsys.readouterr().out
  assert printed.count("SIGTERM: draining") == 1, printed


def test_during_the_drain_queued_requests_are_answered_and_new_ones_refused(server, policy):
  srv = PolicyServer(policy, port=0, buckets=(4,), executables=server.batcher.executables)
  srv.start_in_thread()
  a, b = Client("127.0.0.1", srv.port), Client("127.0.0.1", srv.port)
  out = {}
  srv.batcher.hold()
  try:
    t = threading.Thread(target=lambda: out.setdefault("a", a.infer(_obs(0, seed=4))))
    t.start()
    _wait_for(lambda: srv.batcher.pending() == 1, "1 queued request")
    srv.request_stop()
    _wait_for(lambda: srv.draining, "the drain to start")
    with pytest.raises(RuntimeError, match="server is shutting down; no new requests"):
      b.infer(_obs(1))
    assert _get(f"http://127.0.0.1:{srv.port}/healthz") == (503, "draining\n")
  finally:
    srv.batcher.release()
  t.join(60)
  srv._thread.join(60)
  np.testing.assert_array_equal(out["a"]["actions"], _reference(policy, _obs(0, seed=4)))
  assert not srv._thread.is_alive() and srv.stats()["replies"] == 1


# ----------------------------------------------------------------- process
@pytest.mark.slow
def test_cli_serves_and_sigterm_drains_in_flight_requests(workdir, policy):
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
  env.pop("XLA_FLAGS", None)
  # A 60 s batching wait holds the requests in the queue until SIGTERM flushes them.
  proc = subprocess.Popen([sys.executable, "-m", "ddvla_jax.serve", f"--workdir={workdir}", "--port=0",
                           "--buckets=4", "--max_wait_ms=60000", "--decode=steps=2"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
  try:
    lines = []
    for line in proc.stdout:
      lines.append(line)
      m = re.match(r"serving ws://127\.0\.0\.1:(\d+)", line)
      if m:
        break
    assert m, f"no 'serving' line:\n{''.join(lines)}\n{proc.stderr.read()[-3000:]}"
    assert any(re.match(r"compiled in [\d.]+ s \(4: [\d.]+ s\)", l) for l in lines), lines
    port = int(m.group(1))
    assert _get(f"http://127.0.0.1:{port}/healthz") == (200, "OK\n")
    obs = [_obs(i, seed=i) for i in range(3)]
    clients = [Client("127.0.0.1", port) for _ in range(4)]  # the 4th stays idle, so the batch waits
    meta = clients[0].get_server_metadata()
    assert meta["checkpoint_step"] == STEP and set(meta["compile_s"]) == {"4"}
    assert meta["decode_config"]["steps"] == 2  # --decode reached the served policy
    replies = [None] * 3
    threads = [threading.Thread(target=lambda i=i: replies.__setitem__(i, clients[i].infer(obs[i]))) for i in range(3)]
    for t in threads:
      t.start()
    _wait_for(lambda: json.loads(_get(f"http://127.0.0.1:{port}/stats")[1])["pending"] == 3, "3 queued requests")
    proc.send_signal(signal.SIGTERM)
    for t in threads:
      t.join(60)
    two_steps = policy.with_decoding(steps=2)
    for r, o in zip(replies, obs):
      assert r is not None and r["server_timing"]["batch_size"] == 3
      np.testing.assert_array_equal(r["actions"], _reference(two_steps, o))
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-3000:]
    assert "SIGTERM: draining 3 queued request(s)" in out and "stopped: 3 replies" in out
    with pytest.raises(websockets.ConnectionClosed):  # the idle client was closed by the drain (1001)
      clients[3].infer(obs[0])
    with pytest.raises(ConnectionRefusedError):
      Client("127.0.0.1", port)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.communicate()
