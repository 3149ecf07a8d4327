"""Demo generation with the scripted experts: successful episodes only.

  python -m ddvla_jax.envs.generate --suite=spatial --episodes-per-task=50 --out=DIR [--video]

writes an OpenVLA-LIBERO-layout RLDS dataset (via ddvla_jax.data.rlds) named
`mjx_<suite>` under DIR; `generate_episodes` returns the same episodes in
memory (numpy dicts) for GPU training runs.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from ddvla_jax import fileio

EPISODE_KEYS = ("image", "wrist_image", "state", "action", "language_instruction")


def suite_names(spec: str) -> tuple:
  """'spatial' -> ('spatial',); 'spatial,goal' -> both; 'all' -> the four suites."""
  from ddvla_jax.envs.tasks import SUITES
  names = SUITES if spec == "all" else tuple(s.strip() for s in str(spec).split(",") if s.strip())
  bad = [s for s in names if s not in SUITES]
  if bad or not names:
    raise ValueError(f"unknown suite(s) {bad or [spec]}: use one of {SUITES}, a comma-separated list, or 'all'")
  return names


def _episodes_for_task(env, expert, task_id, init_ids, keep_failed=False, progress=None, action_noise=0.0,
                       noise_seed=0, noise_burst=0):
  import jax
  from ddvla_jax.envs import expert as expert_lib
  tids = np.full((len(init_ids),), task_id, np.int32)
  state, traj = expert_lib.run_expert(env, tids, np.asarray(init_ids, np.int32), record=True,
                                      expert=expert, progress=progress, action_noise=action_noise,
                                      noise_seed=noise_seed, noise_burst=noise_burst)
  traj = jax.device_get(traj)
  success = np.asarray(state.success)
  steps = np.asarray(state.steps)
  instr = env.instructions([task_id])[0]
  views = list(env.cameras)
  out = []
  for b in range(len(init_ids)):
    if not (success[b] or keep_failed):
      continue
    n = int(steps[b])
    ep = {"state": np.asarray(traj["proprio"][:n, b], np.float32),
          "action": np.asarray(traj["actions"][:n, b], np.float32),
          "joint_state": np.asarray(traj["joint_state"][:n, b], np.float32),
          "language_instruction": instr}
    # Which executed actions a push noised: the pipeline masks the labels they make unforeseeable. Not for
    # i.i.d. noise (every step noised: only chunk position 0 would train), which trains unmasked as on RLDS.
    if action_noise > 0 and noise_burst > 0:
      ep["action_noised"] = np.asarray(traj["noised"][:n, b], bool)
    imgs = traj["images"][:n, b]
    if "agentview" in views:
      ep["image"] = np.asarray(imgs[:, views.index("agentview")])
    if "wrist" in views:
      ep["wrist_image"] = np.asarray(imgs[:, views.index("wrist")])
    out.append(ep)
  return out, success


def _iter_episodes(suite, episodes_per_task, rng_seed, image_size, perturbation=None, progress=True,
                   stats=None, action_noise=0.0, noise_burst=0):
  if episodes_per_task <= 0:
    raise ValueError(f"episodes_per_task must be positive, got {episodes_per_task}")
  from ddvla_jax.envs.expert import check_action_noise, check_noise_burst
  check_action_noise(action_noise)  # before the first compile (run_expert checks them too)
  check_noise_burst(noise_burst)
  for name in suite_names(suite):
    yield from _iter_suite_episodes(name, episodes_per_task, rng_seed, image_size, perturbation, progress, stats,
                                    action_noise, noise_burst)


SEED_STRIDE = 7919   # init seed of the k-th table of 50 inits beyond the first: rng_seed + SEED_STRIDE * k
MAX_BATCH = 200      # inits per expert batch (a 128 px batch records ~30 MB of frames per episode)


def _iter_suite_episodes(suite, episodes_per_task, rng_seed, image_size, perturbation, progress, stats,
                         action_noise=0.0, noise_burst=0):
  """Per task, inits 0..E-1 of the stacked tables of seeds rng_seed + SEED_STRIDE * k (k < ceil(E / 50),
  one env, so one compiled expert rollout and batches of up to MAX_BATCH inits), then, for inits
  the expert failed, the tables of further seeds until E demos are kept. With action_noise > 0 the
  executed actions are noised (`expert.run_expert`; in bursts of `noise_burst` steps when > 0), a noise
  stream per (task, table, first init)."""
  import jax
  from ddvla_jax.envs import expert as expert_lib
  from ddvla_jax.envs import suite as suite_lib
  from ddvla_jax.envs.tasks import NUM_INITS
  n_tables = -(-episodes_per_task // NUM_INITS)
  seeds = tuple(rng_seed + SEED_STRIDE * k for k in range(n_tables))
  env = suite_lib.make_env(suite, perturbation, image_size=image_size, seed=seeds[0] if n_tables == 1 else seeds)
  expert = expert_lib.Expert(env)
  bar = None
  if progress:
    from tqdm import tqdm
    backend = jax.default_backend()
    print(f"generating {env.num_tasks * episodes_per_task} expert demos of the {suite} suite at {image_size} px "
          f"on {backend} (cached once); the first task also compiles the expert and renderer"
          + (" (a few minutes on a CPU)" if backend == "cpu" else ""), flush=True)
    # Progress in tasks, moved every few control steps so a CPU run shows a rate at once.
    bar = tqdm(total=env.num_tasks, desc=f"mjx {suite} demos", unit="task",
               bar_format="{l_bar}{bar}| {n:.1f}/{total} tasks [{elapsed}<{remaining}{postfix}]")
  kept = 0
  # The extra seeds' envs, each with its expert built once for the suite: a new expert is a new traced
  # and compiled rollout (envs.expert keys its jitted functions by the expert), ~12 s on an H100.
  extra = {}

  def env_at(k):
    if k not in extra:
      e = suite_lib.make_env(suite, perturbation, image_size=image_size, seed=rng_seed + SEED_STRIDE * k)
      extra[k] = (e, expert_lib.Expert(e))
    return extra[k]

  for t in range(env.num_tasks):
    limit = int(np.max(env.max_steps(np.full((1,), t, np.int32))))
    stacked = iter([(env, expert, np.arange(a, min(a + MAX_BATCH, episodes_per_task)))
                    for a in range(0, episodes_per_task, MAX_BATCH)])
    done, k = 0, n_tables
    while done < episodes_per_task:
      batch = next(stacked, None)
      if batch is None:  # inits the expert failed: as many more from the next seed's table
        if k > n_tables + 4 and done == 0:
          raise RuntimeError(f"expert never succeeds on {suite}/{env.task_names[t]}")
        batch = (*env_at(k), np.arange(min(NUM_INITS, episodes_per_task - done)))
        k += 1
      e, ex, ids = batch
      tick = None
      if bar is not None:
        base, span = bar.n, len(ids) / episodes_per_task / limit  # this batch's share of the task
        tick = lambda steps, base=base, span=span: bar.update(min(base + steps * span, t + 1) - bar.n)
      noise_seed = (rng_seed * 1_000_003 + t * 10_007 + k * 101 + int(ids[0])) % (2 ** 31)
      eps, succ = _episodes_for_task(e, ex, t, ids, progress=tick, action_noise=action_noise, noise_seed=noise_seed,
                                     noise_burst=noise_burst)
      if stats is not None:
        stats.setdefault(env.task_names[t], []).extend(succ.tolist())
      for ep in eps[:episodes_per_task - done]:
        done += 1
        kept += 1
        yield ep
      if bar is not None:
        bar.set_postfix_str(f"{kept} demos")
    if bar is not None:
      bar.update(t + 1 - bar.n)
  if bar is not None:
    bar.close()


def generate_episodes(suite: str, episodes_per_task: int, rng_seed: int = 1, image_size: int = 128,
                      perturbation: str | None = None, progress: bool = False, action_noise: float = 0.0,
                      noise_burst: int = 0) -> list:
  """In-memory demos: list of {"image", "wrist_image": [T, H, W, 3] uint8, "state": [T, 8],
  "action": [T, 7] float32, "language_instruction": str}, successful episodes only.
  action_noise: DART noise on the executed actions, the recorded ones clean (`expert.run_expert`),
  held over bursts of `noise_burst` steps when > 0; noisy episodes also hold "action_noised": [T] bool."""
  return list(_iter_episodes(suite, episodes_per_task, rng_seed, image_size, perturbation, progress,
                             action_noise=action_noise, noise_burst=noise_burst))


# The modules whose code decides what a demo holds (scene, tasks, physics wrapper, renderer, expert, this
# loop): a demo cache records their digest, and one made by other code is named when it is read.
GENERATOR_MODULES = ("expert", "generate", "suite", "tasks", "scene", "robot", "render", "raycast", "_mjx")
GENERATOR_FILE = "generator.json"


def generator_info() -> dict:
  """{"digest": 16 hex digits over the GENERATOR_MODULES' source and the jax / mujoco versions, ...}:
  what made a demo cache. Two trees with the same digest make the same demos on the same machine; a
  different one may not (a changed program or library version moves the physics' float rounding, and
  contact-rich trajectories amplify it)."""
  import hashlib

  import jax
  import mujoco
  h = hashlib.sha256()
  here = os.path.dirname(os.path.abspath(__file__))
  for name in GENERATOR_MODULES:
    with open(os.path.join(here, name + ".py"), "rb") as f:
      h.update(name.encode() + b"\0" + f.read() + b"\0")
  h.update(f"jax {jax.__version__} mujoco {mujoco.__version__}".encode())
  return {"digest": h.hexdigest()[:16], "jax": jax.__version__, "mujoco": mujoco.__version__}


def write_generator_info(cache_dir: str, info: dict | None = None) -> None:
  """Records `info` (default `generator_info()`) in a demo cache, before its COMPLETE marker."""
  fileio.atomic_write(os.path.join(cache_dir, GENERATOR_FILE), json.dumps(info or generator_info(), indent=1) + "\n")


def stale_cache_warning(cache_dir: str) -> str | None:
  """A one-line warning when a complete demo cache was made by other generator code or library versions
  than this tree's (or before caches recorded it), else None. A warning, not a refusal: the demos are
  valid episodes, and a resumed run's dataset fingerprint check already refuses other data."""
  try:
    with open(os.path.join(cache_dir, GENERATOR_FILE)) as f:
      made = json.load(f)
  except (OSError, ValueError):
    made = None
  now = generator_info()
  if made is not None and made.get("digest") == now["digest"]:
    return None
  what = ("by an older tree that did not record its generator" if made is None else
          f"by other demo code (generator {made.get('digest')}, jax {made.get('jax')}, mujoco {made.get('mujoco')}; "
          f"this tree: {now['digest']}, jax {now['jax']}, mujoco {now['mujoco']})")
  return (f"the demo cache {cache_dir} was made {what}: it may hold other demos than this tree makes; "
          "delete it to make them again")


def warn_if_stale(cache_dir: str) -> None:
  msg = stale_cache_warning(cache_dir)
  if msg:
    print(f"warning: {msg}", flush=True)


def cached_episodes(cache_dir: str, make) -> list:
  """`make()`'s episodes (as `generate_episodes` returns them), made once and kept in `cache_dir`
  as one uncompressed `.npz` per episode (about 100 KB per step at 128 px, two views).

  Why keep in-memory demos at all: MJX on a GPU is not bitwise reproducible (its float
  reductions are unordered), so demos made again from the same seeds drift, and a resumed run
  would train on other data than its first start (train.py refuses that resume). The cache is
  trusted only with its COMPLETE marker, written last; a cut write is made again. Runs that
  share the cache take turns (a lock file beside it): the first makes it, the others read it.
  A complete cache is never written again, so it is read without the lock (it may sit on a
  read-only volume, where no lock file can be made).
  """
  if os.path.exists(os.path.join(cache_dir, "COMPLETE")):
    warn_if_stale(cache_dir)
    return _read_cache(cache_dir)
  with fileio.exclusive(cache_dir.rstrip("/") + ".lock"):
    return _cached_episodes(cache_dir, make)


def _read_cache(cache_dir: str) -> list:
  names = sorted(f for f in os.listdir(cache_dir) if f.endswith(".npz"))
  out = []
  for name in names:
    with np.load(os.path.join(cache_dir, name), allow_pickle=False) as z:
      ep = {k: z[k] for k in z.files}
    ep["language_instruction"] = str(ep["language_instruction"])
    out.append(ep)
  return out


def _cached_episodes(cache_dir: str, make) -> list:
  done = os.path.join(cache_dir, "COMPLETE")
  if os.path.exists(done):  # another run made it while this one waited for the lock
    return _read_cache(cache_dir)
  info = generator_info()  # of the code that makes them (read before: a long make may outlive an edit)
  episodes = make()
  os.makedirs(cache_dir, exist_ok=True)
  for name in os.listdir(cache_dir):  # leftovers of a cut write
    if name.endswith(".npz"):
      os.remove(os.path.join(cache_dir, name))
  for i, ep in enumerate(episodes):
    tmp = os.path.join(cache_dir, f"episode_{i:06d}.tmp.npz")
    np.savez(tmp, **{k: np.asarray(v) for k, v in ep.items()})
    os.replace(tmp, os.path.join(cache_dir, f"episode_{i:06d}.npz"))
  write_generator_info(cache_dir, info)
  with open(done, "w") as f:
    f.write(f"{len(episodes)}\n")
  return episodes


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--suite", required=True, help="spatial | object | goal | long, a comma list, or all")
  p.add_argument("--episodes-per-task", type=int, default=50)
  p.add_argument("--out", required=True)
  p.add_argument("--image-size", type=int, default=128)
  p.add_argument("--perturbation", default=None, help="OOD perturbation: lang | vision | layout ('+'-joinable)")
  p.add_argument("--seed", type=int, default=1,
                 help="init-state seed (0 is the evaluation benchmark; demos default to 1)")
  p.add_argument("--video", action="store_true", help="also write one gif per task to OUT/videos")
  p.add_argument("--name", default=None, help="dataset name (default mjx_<suite>)")
  p.add_argument("--action-noise", type=float, default=0.0,
                 help="std of Gaussian noise on the executed arm actions, the recorded labels clean (DART)")
  p.add_argument("--noise-burst", type=int, default=0,
                 help="0: fresh noise at every step; L > 0: pushes of L steps with clean stretches between")
  args = p.parse_args(argv)
  try:
    suite_names(args.suite)
  except ValueError as e:
    p.error(str(e))
  from ddvla_jax.envs.expert import check_action_noise, check_noise_burst
  try:
    check_action_noise(args.action_noise, "--action-noise")
    check_noise_burst(args.noise_burst, "--noise-burst")
  except ValueError as e:
    p.error(str(e))
  from ddvla_jax.data import rlds
  from ddvla_jax.envs import video
  if args.action_noise and args.noise_burst:
    print("note: the RLDS layout has no field for the per-step noise flags, so a trainer reading this dataset "
          "cannot mask the labels after a push; train.py makes such demos itself with "
          "--config.data.noise_burst and --config.data.in_memory=True", flush=True)
  os.makedirs(args.out, exist_ok=True)
  vid_dir = os.path.join(args.out, "videos")
  seen = set()

  def episodes():
    for ep in _iter_episodes(args.suite, args.episodes_per_task, args.seed, args.image_size,
                             args.perturbation, action_noise=args.action_noise, noise_burst=args.noise_burst):
      if args.video and ep["language_instruction"] not in seen:
        seen.add(ep["language_instruction"])
        os.makedirs(vid_dir, exist_ok=True)
        name = ep["language_instruction"].replace(" ", "_")[:80]
        video.write_video(os.path.join(vid_dir, f"{name}.gif"),
                    np.stack([ep["image"], ep["wrist_image"]], 1))
      yield ep

  path = rlds.write_episodes(args.out, episodes(), name=args.name or f"mjx_{args.suite.replace(',', '_')}",
                             image_size=args.image_size)
  print(f"wrote {path}")


if __name__ == "__main__":
  main()
