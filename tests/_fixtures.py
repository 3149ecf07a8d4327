"""Small datasets and runners shared by the training and evaluation tests."""
import json
import os
import subprocess
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTRUCTIONS = ("pick up the red block", "open the top drawer", "push the blue bowl left")


def tiny_episodes(per_task=2, steps=12, size=32, seed=0):
  """Episodes in the OpenVLA LIBERO layout whose actions depend on the task (and the image)."""
  rng = np.random.default_rng(seed)
  out = []
  for t, instr in enumerate(INSTRUCTIONS):
    base = rng.uniform(-0.8, 0.8, size=(1, 7)).astype(np.float32)
    for _ in range(per_task):
      a = np.repeat(base, steps, 0) + 0.02 * rng.normal(size=(steps, 7)).astype(np.float32)
      a[:, 6] = np.where(np.arange(steps) < steps // 2, -1.0, 1.0)
      img = (np.full((steps, size, size, 3), 60 * t, np.uint8)
             + rng.integers(0, 20, (steps, size, size, 3), dtype=np.uint8))
      out.append({"image": img, "wrist_image": img[:, ::-1].copy(),
                  "state": rng.normal(size=(steps, 8)).astype(np.float32), "action": a,
                  "language_instruction": instr})
  return out


def load_module(relpath, name=None):
  """A repository file that is not in a package (benchmarks/*.py, configs/*.py) as a module."""
  import importlib.util
  spec = importlib.util.spec_from_file_location(name or relpath.replace("/", "_")[:-3], os.path.join(REPO, relpath))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


def write_tiny_dataset(root, **kw):
  from ddvla_jax.data import rlds
  return rlds.write_episodes(str(root), tiny_episodes(**kw), name="tiny_libero", image_size=kw.get("size", 32))


def train_metrics(workdir):
  """The rows of a training run's metrics.jsonl, in order."""
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    return [json.loads(l) for l in f]


def checkpoint_params(workdir, step):
  """The trained params of checkpoint `step` of a workdir (no EMA, no optimizer state)."""
  import orbax.checkpoint as ocp
  from ddvla_jax import checkpoints
  ckpt = checkpoints.Checkpointer(str(workdir), read_only=True)
  item = ckpt.manager.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore()))
  ckpt.close()
  return item["params"]


def run_module(module, *args, env=None, timeout=900, check=True):
  """Runs `python -m module args` with a shared persistent compilation cache."""
  full_env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", **(env or {}))
  full_env.pop("XLA_FLAGS", None)  # one CPU device in subprocesses, like a user's run
  cmd = [sys.executable, "-m", module, *args]
  proc = subprocess.run(cmd, cwd=REPO, env=full_env, capture_output=True, text=True, timeout=timeout)
  if check and proc.returncode != 0:
    raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}")
  return proc


def frame_count(path) -> int:
  """Frames of a video written by `video.write_video` (GIF, or mp4 through imageio's ffmpeg)."""
  if str(path).endswith(".gif"):
    from PIL import Image
    with Image.open(path) as im:
      return im.n_frames
  import imageio.v2 as iio
  return len(iio.mimread(str(path), memtest=False))


def fake_rollout_env(obs_fn=None, done_after=None):
  """A stand-in for `envs.suite.Env` in `envs.rollout` tests (no physics): its state's `total`
  [B, 7] sums every executed action; `obs_fn(task_ids, init_ids) -> obs dict` gives the
  observation at reset and after (default {}); episode b is done after done_after[b] steps
  (default: never)."""
  import flax
  import jax
  import jax.numpy as jnp

  @flax.struct.dataclass
  class State:
    task_ids: jax.Array
    obs: dict
    done: jax.Array
    success: jax.Array
    steps: jax.Array
    total: jax.Array

  class Env:
    def reset(self, rng, task_ids, init_ids):
      z = jnp.zeros(len(task_ids), jnp.int32)
      obs = {} if obs_fn is None else obs_fn(np.asarray(task_ids), np.asarray(init_ids))
      return State(task_ids=jnp.asarray(task_ids), obs=obs, done=z > 0, success=z > 0, steps=z,
                   total=jnp.zeros((len(task_ids), 7)))

    def step(self, state, action):
      steps = state.steps + 1
      done = state.done if done_after is None else steps >= jnp.asarray(done_after)
      return state.replace(steps=steps, done=done, total=state.total + action)

  return Env()
