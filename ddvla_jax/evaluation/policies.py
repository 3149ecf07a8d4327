"""What the LIBERO harness runs: one interface over a local policy, a policy server and a random policy.

A harness policy has `image_size`, `num_views`, `horizon`, `info()` and

    act(obs, seed) -> actions [H, 7] float32   # obs: {"images": [V, S, S, 3] uint8,
                                               #       "proprio": [P] float32 (raw), "instruction": str,
                                               #       "prev_action": [7] float32 (optional: the last
                                               #       executed action, zeros at the start)}

one observation at a time (one env per worker), the unit of the openpi protocol. The
seed is an int in [0, 2**32): `LocalPolicy` decodes with `jax.random.key(seed)` and the
policy server does the same for a request's `seed`, so an episode gives the same actions
in process and through `python -m ddvla_jax.serve` (tests/test_evaluation.py checks it).

  LocalPolicy(policy)         an in-process `ddvla_jax.policy.Policy`
  ServerPolicy("host:port")   a client of the openpi websocket protocol (docs/serving.md)
  RandomPolicy(...)           uniform random chunks, for checking the harness without a checkpoint

Spawned workers get picklable factories (`CheckpointPolicy`, `ServerPolicyFactory`,
`RandomPolicyFactory`); `as_harness_policy` turns any of these into a harness policy.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ddvla_jax.evaluation.results import EvalError

ACTION_DIM = 7


def decoder_info(policy) -> Dict[str, Any]:
  """The decoder settings of a `Policy` as recorded in results (`DecodeConfig` fields + decoder, attention)."""
  return dict(policy.decode_config.to_dict(), decoder=policy.decoder, attention=policy.attention)


def check_observation(obs: Dict[str, Any], image_size: int, num_views: int, proprio_dim: Optional[int] = None):
  """Raises ValueError unless obs is one observation of the harness layout (see the module docstring)."""
  images, proprio, instr = np.asarray(obs["images"]), np.asarray(obs["proprio"]), obs["instruction"]
  s, v = int(image_size), int(num_views)
  if images.dtype != np.uint8 or images.shape != (v, s, s, 3):
    raise ValueError(f"obs['images'] must be [{v}, {s}, {s}, 3] uint8; got {images.shape} {images.dtype}")
  if proprio.ndim != 1 or proprio.dtype != np.float32 or (proprio_dim and proprio.shape != (proprio_dim,)):
    raise ValueError(f"obs['proprio'] must be [{proprio_dim or 'P'}] float32; got {proprio.shape} {proprio.dtype}")
  if not isinstance(instr, str):
    raise ValueError(f"obs['instruction'] must be a str; got {instr!r:.80}")
  if "prev_action" in obs:
    prev = np.asarray(obs["prev_action"])
    if prev.shape != (ACTION_DIM,) or prev.dtype != np.float32:
      raise ValueError(f"obs['prev_action'] must be [{ACTION_DIM}] float32; got {prev.shape} {prev.dtype}")


# ------------------------------------------------------------------ in process
class LocalPolicy:
  """A `ddvla_jax.policy.Policy` in this process; `act` decodes with `jax.random.key(seed)`."""

  def __init__(self, policy):
    self.policy = policy
    self.image_size, self.num_views, self.horizon = int(policy.image_size), int(policy.num_views), int(policy.horizon)

  def act(self, obs: Dict[str, Any], seed: int) -> np.ndarray:
    import jax
    check_observation(obs, self.image_size, self.num_views)
    batch = {"images": np.asarray(obs["images"])[None], "proprio": np.asarray(obs["proprio"])[None],
             "instruction": [obs["instruction"]]}
    if "prev_action" in obs:
      batch["prev_action"] = np.asarray(obs["prev_action"])[None]
    out = self.policy.infer(batch, rng=jax.random.key(int(seed)))
    return np.asarray(out, np.float32)[0]

  def info(self) -> Dict[str, Any]:
    p = self.policy
    return {"decoder": decoder_info(p), "checkpoint_step": None if p.step is None else int(p.step),
            "image_size": self.image_size, "num_views": self.num_views, "horizon": self.horizon,
            "crop_scale": float(p.crop_scale)}

  def close(self) -> None:
    pass


# ------------------------------------------------------------------ policy server client
def parse_address(address: str) -> Tuple[str, int]:
  """'host:port' -> (host, port) with a one-line error for anything else."""
  host, sep, port = str(address).rpartition(":")
  if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
    raise EvalError(f"--policy_server={address!r}: expected HOST:PORT, e.g. 127.0.0.1:8000")
  return host.strip("[]"), int(port)


class ServerPolicy:
  """A client of `python -m ddvla_jax.serve` (the openpi websocket protocol, msgpack-numpy frames).

  Connects at construction and reads the server's metadata (horizon, camera keys and image
  shape, state and prompt keys, decoder settings, checkpoint step). Each `act` sends one
  observation in the server's key layout with `seed` and returns its `actions`.

  Args:
    address: "host:port".
    timeout_s: connect timeout and the longest wait for one reply (a hung server is an error).
  """

  def __init__(self, address: str, timeout_s: float = 300.0):
    import inspect
    from websockets.sync.client import connect
    from ddvla_jax.serving import wire
    self.address, self.timeout_s = address, float(timeout_s)
    host, port = parse_address(address)
    # Newer websockets: a plain (non-context-manager) connection, and no HTTP proxy from the environment.
    known = inspect.signature(connect).parameters
    extra = {k: v for k, v in (("legacy", True), ("proxy", None)) if k in known}
    try:
      self._ws = connect(f"ws://{host}:{port}", compression=None, max_size=None, open_timeout=min(30.0, timeout_s),
                         **extra)
      self.metadata = wire.unpackb(self._ws.recv(timeout=self.timeout_s))
    except (OSError, TimeoutError) as e:
      raise EvalError(f"--policy_server={address}: cannot connect ({type(e).__name__}: {e}); is "
                      "`python -m ddvla_jax.serve` running there?") from e
    m = self.metadata
    if not isinstance(m, dict) or "action_horizon" not in m or "camera_keys" not in m:
      raise EvalError(f"--policy_server={address}: the server's metadata is not a ddvla_jax/openpi policy "
                      f"server's (got {str(m)[:80]})")
    h, w = int(m["image_shape"][0]), int(m["image_shape"][1])
    if h != w:
      raise EvalError(f"--policy_server={address} takes {h}x{w} images; the LIBERO harness sends square ones "
                      "(start the server with --image_size=S)")
    self.image_size, self.num_views, self.horizon = h, len(m["camera_keys"]), int(m["action_horizon"])

  def act(self, obs: Dict[str, Any], seed: int) -> np.ndarray:
    from websockets.exceptions import ConnectionClosed
    from ddvla_jax.serving import wire
    m = self.metadata
    check_observation(obs, self.image_size, self.num_views, m.get("state_dim"))
    request = {key: np.asarray(obs["images"][v]) for v, key in enumerate(m["camera_keys"])}
    request[m["state_key"]] = np.asarray(obs["proprio"])
    if m.get("prev_action_key"):  # the served model reads the last executed action
      if "prev_action" not in obs:
        raise ValueError(f"the policy server reads the previous action ({m['prev_action_key']!r}); "
                         "obs lacks 'prev_action'")
      request[m["prev_action_key"]] = np.asarray(obs["prev_action"])
    request[m["prompt_key"]] = obs["instruction"]
    request[m.get("seed_key", "seed")] = int(seed)
    try:
      self._ws.send(wire.packb(request))
      reply = self._ws.recv(timeout=self.timeout_s)
    except ConnectionClosed as e:
      raise RuntimeError(f"policy server {self.address} closed the connection ({e})") from e
    except TimeoutError as e:
      raise RuntimeError(f"policy server {self.address} did not reply within {self.timeout_s:.0f} s") from e
    if isinstance(reply, str):  # the protocol's error frame: one line naming the problem
      raise RuntimeError(f"policy server {self.address} refused the request: {reply}")
    return np.asarray(wire.unpackb(reply)["actions"], np.float32)

  def info(self) -> Dict[str, Any]:
    m = self.metadata
    step = m.get("checkpoint_step")
    return {"decoder": dict(m.get("decode_config") or {}, decoder=m.get("decoder")),
            "checkpoint_step": None if step is None else int(step), "image_size": self.image_size,
            "num_views": self.num_views, "horizon": self.horizon, "crop_scale": None, "policy_server": self.address}

  def close(self) -> None:
    self._ws.close()


# ------------------------------------------------------------------ random
class RandomPolicy:
  """Uniform random chunks `[H, 7]` (pose deltas in +-`scale`, gripper +-1) seeded by `seed`.

  Validates its inputs like the other policies and keeps the last observation
  (`last_obs`) so tests can inspect what the harness feeds a policy.
  """

  def __init__(self, image_size: int = 64, num_views: int = 2, horizon: int = 4, scale: float = 0.5,
               proprio_dim: int = 8):
    self.image_size, self.num_views, self.horizon = int(image_size), int(num_views), int(horizon)
    self.scale, self.proprio_dim = float(scale), int(proprio_dim)
    self.last_obs, self.calls = None, 0

  def act(self, obs: Dict[str, Any], seed: int) -> np.ndarray:
    check_observation(obs, self.image_size, self.num_views, self.proprio_dim)
    r = np.random.default_rng(int(seed))
    self.last_obs, self.calls = obs, self.calls + 1
    a = r.uniform(-self.scale, self.scale, (self.horizon, ACTION_DIM)).astype(np.float32)
    a[:, -1] = np.where(r.uniform(size=self.horizon) < 0.5, -1.0, 1.0)
    return a

  def info(self) -> Dict[str, Any]:
    return {"decoder": {"decoder": "random"}, "checkpoint_step": None, "image_size": self.image_size,
            "num_views": self.num_views, "horizon": self.horizon, "crop_scale": 1.0}

  def close(self) -> None:
    pass


# ------------------------------------------------------------------ picklable factories
@dataclasses.dataclass(frozen=True)
class CheckpointPolicy:
  """`Policy.from_checkpoint(workdir, step)` with decoder overrides; returns the `Policy` itself."""
  workdir: str
  step: Optional[int] = None
  decode: tuple = ()  # ((field, value), ...) for Policy.with_decoding
  weights: str = "auto"  # Policy.from_checkpoint's: auto | ema | params
  stand_in: bool = False  # Policy.stand_in: zero params from meta/ alone (eval --compile_only)

  def __call__(self):
    from ddvla_jax.policy import Policy
    if self.stand_in:
      policy = Policy.stand_in(self.workdir)
    else:
      policy = Policy.from_checkpoint(self.workdir, step=self.step, weights=self.weights)
    if not self.decode:
      return policy
    known = [f.name for f in dataclasses.fields(policy.decode_config)] + ["decoder"]
    unknown = sorted(set(dict(self.decode)) - set(known))
    if unknown:
      raise EvalError(f"{unknown[0]} is not a decoder setting; known: {', '.join(known)}")
    return policy.with_decoding(**dict(self.decode))


@dataclasses.dataclass(frozen=True)
class ServerPolicyFactory:
  address: str

  def __call__(self) -> ServerPolicy:
    return ServerPolicy(self.address)


@dataclasses.dataclass(frozen=True)
class RandomPolicyFactory:
  image_size: int = 64
  num_views: int = 2
  horizon: int = 4

  def __call__(self) -> RandomPolicy:
    return RandomPolicy(self.image_size, self.num_views, self.horizon)


HARNESS_POLICIES = (LocalPolicy, ServerPolicy, RandomPolicy)


def as_harness_policy(obj):
  """A harness policy from a harness policy, a `Policy`, or a factory returning either."""
  if isinstance(obj, HARNESS_POLICIES):
    return obj
  from ddvla_jax.policy import Policy  # not before: a random-policy worker need not load the model code
  if isinstance(obj, Policy):
    return LocalPolicy(obj)
  if callable(obj):
    made = obj()
    if isinstance(made, (Policy,) + HARNESS_POLICIES):
      return as_harness_policy(made)
    raise EvalError(f"policy factory {obj!r} returned a {type(made).__name__}, not a Policy or harness policy")
  raise EvalError(f"cannot evaluate a {type(obj).__name__}: pass a Policy, a harness policy "
                  f"({', '.join(c.__name__ for c in HARNESS_POLICIES)}) or a factory of one")


def serve_in_thread(policy, max_batch: int):
  """A loopback `PolicyServer` of `policy` on a free port, for `policy_in_main`; returns (server, "host:port").

  Prompts over the model's length are cut and the reply says so, as `Policy.infer` cuts them
  (with a warning) in process, so both paths decode the same prompt.
  """
  from ddvla_jax.serving.server import PolicyServer
  buckets = tuple(b for b in (1, 2, 4, 8, 16, 32) if b < max_batch) + (max(1, int(max_batch)),)
  server = PolicyServer(policy, host="127.0.0.1", port=0, buckets=buckets, prompt_overflow="truncate")
  server.start_in_thread()
  return server, f"127.0.0.1:{server.port}"
