"""The LIBERO evaluation protocol around `LiberoTaskEnv`: one episode, and a worker's run over its units.

    protocol = Protocol("libero_spatial", seed=0)
    env = open_task_env(protocol, task_id=0, image_size=224, num_views=2)
    result, frames = run_episode(env, policy, init_state=3, protocol=protocol)

`policy` is a harness policy (`ddvla_jax.evaluation.policies`): `act(obs, seed) -> [H, 7]`
on one observation `{"images": [V, S, S, 3] uint8, "proprio": [8] float32, "instruction": str}`.
Chunks of H actions run open loop (`replan` executes fewer and queries again). The seed
of query q of episode (task, init_state) is `query_seed(seed, task, init_state, q)`, so
results do not depend on how episodes are spread over workers, nor on whether the
policy runs in process or behind the policy server.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ddvla_jax.data.spec import ACTION_DIM
from ddvla_jax.envs import libero as libero_env
from ddvla_jax.evaluation import DEFAULT_SEED

Unit = Tuple[int, List[int]]  # (task_id, [init_state, ...]): what one worker runs with one env


@dataclasses.dataclass(frozen=True)
class Protocol:
  """Per-run rollout settings (see `ddvla_jax.envs.libero` for the defaults' origin)."""
  suite: str
  max_steps: Optional[int] = None          # None: the suite's limit
  replan: Optional[int] = None             # actions executed per chunk; None: the policy's full horizon H
  env_image_size: int = libero_env.ENV_IMAGE_SIZE
  env_seed: int = libero_env.ENV_SEED
  seed: int = DEFAULT_SEED                 # policy queries (query_seed)
  gripper: str = "libero"
  instruction: str = "auto"
  warmup_steps: int = libero_env.WARMUP_STEPS

  def check(self) -> None:
    """Raises ValueError naming the first bad setting (before any env or worker starts)."""
    if self.gripper not in libero_env.GRIPPER_CONVENTIONS:
      raise ValueError(f"gripper={self.gripper!r} is not one of {libero_env.GRIPPER_CONVENTIONS}")
    if self.instruction not in libero_env.INSTRUCTION_SOURCES:
      raise ValueError(f"instruction={self.instruction!r} is not one of {libero_env.INSTRUCTION_SOURCES}")
    if self.max_steps is not None and self.max_steps < 1:
      raise ValueError(f"max_steps must be >= 1; got {self.max_steps}")
    if self.replan is not None and self.replan < 1:
      raise ValueError(f"replan must be >= 1; got {self.replan}")
    libero_env.base_suite(self.suite)  # raises for a suite without a known step limit


def query_seed(seed: int, task_id: int, init_state: int, query: int) -> int:
  """The uint32 decoding seed of one policy query: independent of worker assignment."""
  return libero_env.mix_seed(seed, task_id, init_state, query)


def open_task_env(protocol: Protocol, task_id: int, image_size: int, num_views: int) -> "libero_env.LiberoTaskEnv":
  """The real LIBERO env of one task under `protocol` (the default `env_factory`)."""
  return libero_env.LiberoTaskEnv(protocol.suite, task_id, image_size=image_size, seed=protocol.env_seed,
                                  env_image_size=protocol.env_image_size, num_views=num_views,
                                  max_steps=protocol.max_steps, warmup_steps=protocol.warmup_steps,
                                  instruction=protocol.instruction)


def run_episode(env, policy, init_state: int, protocol: Protocol, record: bool = False):
  """One episode; returns (result dict, frames `[T, V, H, W, 3]` uint8 or None).

  `env`: `reset(init_state) -> obs`, `step(action [7]) -> (obs, success)`, `frames()`,
  `task_id`, `instruction`, `max_steps` (a `LiberoTaskEnv`, or a fake in tests).
  """
  h = int(policy.horizon)
  n_exec = h if protocol.replan is None else int(protocol.replan)
  if not 1 <= n_exec <= h:
    raise ValueError(f"replan={protocol.replan} must be in [1, horizon={h}]")
  t0 = time.time()
  obs = env.reset(init_state)
  frames = [env.frames()] if record else None
  queue: List[Tuple[np.ndarray, np.ndarray]] = []  # (env action, the policy's action it came from)
  prev = np.zeros(ACTION_DIM, np.float32)  # the last executed action in the policy's convention; none yet
  success, steps, queries = False, 0, 0
  while steps < env.max_steps:
    if not queue:
      chunk = np.asarray(policy.act({"images": obs["images"], "proprio": obs["proprio"], "prev_action": prev,
                                     "instruction": env.instruction},
                                    query_seed(protocol.seed, env.task_id, init_state, queries)))
      if chunk.shape != (h, 7):
        raise ValueError(f"{type(policy).__name__}.act returned shape {chunk.shape}; expected [H={h}, 7]")
      queue = list(zip(libero_env.to_env_action(chunk[:n_exec], protocol.gripper), chunk[:n_exec]))
      queries += 1
    action, prev = queue.pop(0)
    prev = np.asarray(prev, np.float32)
    obs, success = env.step(action)
    steps += 1
    if record:
      frames.append(env.frames())
    if success:
      break
  result = {"task_id": int(env.task_id), "init_state": int(init_state), "success": bool(success), "steps": steps,
            "queries": queries, "time_s": round(time.time() - t0, 3)}
  return result, (np.stack(frames) if record else None)


def write_episode_video(path: str, frames: np.ndarray, instruction: str, success: bool, fps: float = 20) -> str:
  """Both cameras side by side, the instruction on top, the outcome on the last second; mp4 (else GIF)."""
  from ddvla_jax.envs import video
  strip = video.hstack_views(frames)  # [T, H, V * W, 3]
  outcome = "SUCCESS" if success else "FAILURE"
  tail = max(1, len(strip) - int(fps))
  labelled = [video.annotate(f, instruction if i < tail else f"[{outcome}] {instruction}")
              for i, f in enumerate(strip)]
  return video.write_video(path, np.stack(labelled), fps=fps)


def run_units(units: Sequence[Unit], policy, protocol: Protocol, emit: Callable[[str, dict], None], *,
              video_dir: Optional[str] = None, videos_per_task: int = 0, envs: Optional[dict] = None,
              env_factory: Callable = open_task_env) -> dict:
  """Runs work units, calling `emit("task", meta)` when a task's env opens and `emit("episode", result)`
  after each episode; init states below `videos_per_task` are filmed into `video_dir`.

  Keeps one env alive at a time in `envs` ({task_id: env}, returned; the caller closes it),
  so consecutive units of one task reuse it.
  """
  envs = {} if envs is None else envs
  for task_id, init_states in units:
    env = envs.get(task_id)
    if env is None:
      for other in list(envs):  # LIBERO envs are heavy: one per worker at a time
        envs.pop(other).close()
      env = env_factory(protocol, task_id, policy.image_size, policy.num_views)
      envs[task_id] = env
      emit("task", {"task_id": task_id, "name": env.name, "instruction": env.instruction,
                    "num_init_states": env.num_init_states, "max_steps": env.max_steps})
    for init_state in init_states:
      record = video_dir is not None and init_state < videos_per_task
      result, frames = run_episode(env, policy, init_state, protocol, record=record)
      if record:
        name = f"task{task_id:02d}_init{init_state:02d}_{'success' if result['success'] else 'failure'}.mp4"
        result["video"] = write_episode_video(os.path.join(video_dir, name), frames, env.instruction,
                                              result["success"])
      emit("episode", result)
  return envs


def make_units(episodes: Sequence[Tuple[int, int]], workers: int) -> List[Unit]:
  """(task, init_state) pairs -> per-task batches small enough that every worker gets work."""
  by_task: Dict[int, List[int]] = {}
  for t, e in episodes:
    by_task.setdefault(int(t), []).append(int(e))
  size = max(1, -(-len(episodes) // (max(1, workers) * 2)))
  units = []
  for t, inits in by_task.items():
    inits = sorted(inits)
    units += [(t, inits[s:s + size]) for s in range(0, len(inits), size)]
  return units
