"""A stand-in for `LiberoTaskEnv` (LIBERO takes ~1 s per step on CPU) that spawned workers can build.

`FakeEnvFactory` has the `env_factory(protocol, task_id, image_size, num_views)` signature
of `ddvla_jax.evaluation.libero.evaluate`; it is a frozen dataclass so it pickles into
spawned workers (this module is on their sys.path, as on the test process's).
"""
import dataclasses
import os
import signal
from typing import Optional, Tuple

import numpy as np


class FakeTaskEnv:
  """Counts steps, records actions, succeeds after `success_at` steps (never if None).

  Observations are all zeros except proprio[0] = steps taken, so a policy sees time pass.
  """

  def __init__(self, task_id=3, max_steps=10, success_at=None, size=8, num_views=2, kill_at=None,
               kill_marker=None):
    self.task_id, self.instruction, self.max_steps = int(task_id), f"do task {task_id}", int(max_steps)
    self.name, self.num_init_states = f"task_{task_id}", 50
    self.success_at, self.size, self.num_views = success_at, size, num_views
    self.kill_at, self.kill_marker = kill_at, kill_marker
    self.actions, self.resets, self.closed = [], [], False

  def _obs(self):
    proprio = np.zeros(8, np.float32)
    proprio[0] = len(self.actions)
    return {"images": np.zeros((self.num_views, self.size, self.size, 3), np.uint8), "proprio": proprio}

  def reset(self, init_state):
    if self.kill_at == (self.task_id, init_state) and not os.path.exists(self.kill_marker):
      open(self.kill_marker, "w").close()  # die once: the resumed run gets past this episode
      os.kill(os.getpid(), signal.SIGKILL)
    self.resets.append(init_state)
    self.actions = []
    return self._obs()

  def step(self, action):
    self.actions.append(np.asarray(action))
    return self._obs(), self.success_at is not None and len(self.actions) >= self.success_at

  def frames(self):
    return np.zeros((self.num_views, 4, 4, 3), np.uint8)

  def close(self):
    self.closed = True


@dataclasses.dataclass(frozen=True)
class FakeEnvFactory:
  max_steps: int = 4
  success_at: Optional[int] = None
  kill_at: Optional[Tuple[int, int]] = None  # (task, init_state) whose reset SIGKILLs the worker once
  kill_marker: Optional[str] = None
  image_size: Optional[int] = None  # set: images of this size instead of the policy's (a bad env)

  def __call__(self, protocol, task_id, image_size, num_views):
    # Task t succeeds after success_at + t steps, so tasks differ in the results.
    success = None if self.success_at is None else self.success_at + task_id
    return FakeTaskEnv(task_id, protocol.max_steps or self.max_steps, success, self.image_size or image_size, num_views,
                       self.kill_at, self.kill_marker)
