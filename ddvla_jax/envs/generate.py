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


def _episodes_for_batch(env, expert, task_ids, init_ids, keep_failed=False, progress=None, action_noise=0.0,
                       noise_seed=0, noise_burst=0):
  """One expert rollout of a batch of (task, init) pairs, tasks mixed: ([episode or None per pair],
  success [B] bool). None where the expert failed (unless keep_failed)."""
  from ddvla_jax.envs import expert as expert_lib
  tids = np.asarray(task_ids, np.int32)
  state, traj = expert_lib.run_expert(env, tids, np.asarray(init_ids, np.int32), record=True,
                                      expert=expert, progress=progress, action_noise=action_noise,
                                      noise_seed=noise_seed, noise_burst=noise_burst)
  success = np.asarray(state.success)
  steps = np.asarray(state.steps)
  instr = env.instructions(tids)
  views = list(env.cameras)
  out = []
  for b in range(len(tids)):
    if not (success[b] or keep_failed):
      out.append(None)
      continue
    n = int(steps[b])
    ep = {"state": np.asarray(traj["proprio"][:n, b], np.float32),
          "action": np.asarray(traj["actions"][:n, b], np.float32),
          "joint_state": np.asarray(traj["joint_state"][:n, b], np.float32),
          "language_instruction": instr[b]}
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


def table_seeds(rng_seed: int, n_tables: int) -> tuple:
  """Init-table seeds of the first `n_tables` tables of 50 inits that demos seeded `rng_seed` draw from."""
  return tuple(rng_seed + SEED_STRIDE * k for k in range(n_tables))


# Recorded frame bytes per expert batch (the host holds about twice this while a batch is cut into episodes).
# On a GPU one control step costs about the same at 50 envs as at 500 (env_throughput: 4822 steps/s at
# B = 64, 24101 at B = 512, H100), so a suite's tasks share batches; on a CPU the cost is per env, and the
# batches stay at one table's 50 envs (as before this batching), which bound the memory.
FRAME_BUDGET = {"cpu": 2 << 30, "gpu": 8 << 30}
MAX_ENVS = {"cpu": 50, "gpu": 1 << 30}


def plan_batches(num_tasks: int, per_task: int, env_bytes: int, budget: int, max_envs: int = 1 << 30) -> list:
  """The first pass over a suite's (task, init) pairs, task-major, cut into equal batches (one compiled
  rollout serves them all): [(task ids [B], init ids [B], real)], where the last batch repeats its
  final pair to fill B and `real` counts the pairs that are not repeats. B is the most envs (at most
  `max_envs`) whose frames (`env_bytes` each) fit `budget`, evened out over the batches."""
  pairs = [(t, i) for t in range(num_tasks) for i in range(per_task)]
  cap = max(1, min(len(pairs), max_envs, budget // max(1, env_bytes)))
  n = -(-len(pairs) // cap)
  b = -(-len(pairs) // n)
  out = []
  for a in range(0, len(pairs), b):
    chunk = pairs[a:a + b]
    real = len(chunk)
    chunk = chunk + [chunk[-1]] * (b - real)
    out.append((np.array([t for t, _ in chunk], np.int32), np.array([i for _, i in chunk], np.int32), real))
  return out


def _iter_suite_episodes(suite, episodes_per_task, rng_seed, image_size, perturbation, progress, stats,
                         action_noise=0.0, noise_burst=0):
  """Per task, inits 0..E-1 of the stacked tables of seeds rng_seed + SEED_STRIDE * k (k < ceil(E / 50),
  one env, so one compiled expert rollout), run in batches that mix the suite's tasks (`plan_batches`),
  then, for inits the expert failed, the tables of further seeds until E demos are kept; yielded task by
  task in init order as each task completes. With action_noise > 0 the executed actions are noised
  (`expert.run_expert`; in bursts of `noise_burst` steps when > 0), a noise stream per batch."""
  import jax
  from ddvla_jax.envs import expert as expert_lib
  from ddvla_jax.envs import suite as suite_lib
  from ddvla_jax.envs.tasks import NUM_INITS
  n_tables = -(-episodes_per_task // NUM_INITS)
  seeds = table_seeds(rng_seed, n_tables)
  env = suite_lib.make_env(suite, perturbation, image_size=image_size, seed=seeds[0] if n_tables == 1 else seeds)
  expert = expert_lib.Expert(env)
  backend = jax.default_backend()
  limit = int(np.max(env.max_steps(np.arange(env.num_tasks, dtype=np.int32))))
  env_bytes = limit * len(env.cameras) * image_size * image_size * 3
  kind = "cpu" if backend == "cpu" else "gpu"
  batches = plan_batches(env.num_tasks, episodes_per_task, env_bytes, FRAME_BUDGET[kind], MAX_ENVS[kind])
  bar = None
  if progress:
    from tqdm import tqdm
    print(f"generating {env.num_tasks * episodes_per_task} expert demos of the {suite} suite at {image_size} px "
          f"on {backend} in {len(batches)} batch(es) of {len(batches[0][0])} (cached once); the first batch also "
          "compiles the expert and renderer" + (" (a few minutes on a CPU)" if backend == "cpu" else ""), flush=True)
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

  def run(e, ex, tids, iids, share, first_task, k):
    """One rollout; `share`: the tasks' worth of the bar it moves."""
    tick = None
    if bar is not None:
      base, span = bar.n, share / limit
      tick = lambda steps, base=base, span=span: bar.update(min(base + steps * span, env.num_tasks) - bar.n)
    noise_seed = (rng_seed * 1_000_003 + first_task * 10_007 + k * 101 + int(iids[0])) % (2 ** 31)
    return _episodes_for_batch(e, ex, tids, iids, progress=tick, action_noise=action_noise, noise_seed=noise_seed,
                               noise_burst=noise_burst)

  got = {t: [] for t in range(env.num_tasks)}   # the first pass's kept episodes per task, init order
  covered = 0                                   # tasks whose first-pass pairs have all run
  for tids, iids, real in batches:
    eps, succ = run(env, expert, tids, iids, real / episodes_per_task, int(tids[0]), n_tables)
    for t, ep, ok in zip(tids[:real], eps[:real], succ[:real]):
      if stats is not None:
        stats.setdefault(env.task_names[int(t)], []).append(bool(ok))
      if ep is not None:
        got[int(t)].append(ep)
    # A task is complete once the batch holding its last init has run.
    last = int(tids[real - 1]) if int(iids[real - 1]) == episodes_per_task - 1 else int(tids[real - 1]) - 1
    for t in range(covered, last + 1):
      kept_t = got.pop(t)[:episodes_per_task]
      k = n_tables
      while len(kept_t) < episodes_per_task:  # inits the expert failed: as many more from the next seed's table
        if k > n_tables + 4 and not kept_t:
          raise RuntimeError(f"expert never succeeds on {suite}/{env.task_names[t]}")
        e, ex = env_at(k)
        need = np.arange(min(NUM_INITS, episodes_per_task - len(kept_t)), dtype=np.int32)
        more, succ = run(e, ex, np.full(len(need), t, np.int32), need, 0.0, t, k)
        if stats is not None:
          stats.setdefault(env.task_names[t], []).extend(bool(x) for x in succ)
        kept_t += [ep for ep in more if ep is not None][:episodes_per_task - len(kept_t)]
        k += 1
      for ep in kept_t:
        kept += 1
        yield ep
      if bar is not None:
        bar.set_postfix_str(f"{kept} demos")
    covered = last + 1
  if bar is not None:
    bar.update(env.num_tasks - bar.n)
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
