"""Normalization statistics of actions and proprio state, and OpenVLA's no-op filter.

The stats dict follows OpenVLA's `dataset_statistics.json` layout so the two
can be compared side by side:

  {"action":  {"mean", "std", "min", "max", "q01", "q99": [7] lists, "mask": [7] bool,
               "gripper_dims": [6]},
   "proprio": {... same over the 8 state dims ..., "gripper_dims": [6, 7]},
   "num_transitions": int, "num_trajectories": int,
   "options": {"filter_noops": bool, "noop_threshold": float}, "format": 1}

`mask` is OpenVLA's: True where a dim is normalized with q01/q99, False for
the action gripper (LIBERO's gripper command is already -1 open / +1 close;
the tokenizer binarizes it). All state dims, gripper finger positions
included, are normalized. Stats are computed once per dataset and option set
and cached as JSON in the dataset dir (`get_stats`); `save_stats` /
`load_stats` put them next to checkpoints.
"""
from __future__ import annotations

import hashlib
import json
import os
import warnings
from typing import Sequence

import numpy as np

STATS_FORMAT = 1
ACTION_GRIPPER_DIMS = (6,)
STATE_GRIPPER_DIMS = (6, 7)
_FIELDS = ("mean", "std", "min", "max", "q01", "q99")


# Which of the stats bound each action dim for the tokenizer (values outside are clipped):
#   "quantile": q01 / q99, OpenVLA's choice, robust to outliers in teleoperated data;
#   "range":    min / max. Scripted demos have no outliers, and a short saturated command (the stove knob's
#               turn: 5 of ~27 steps at yaw 1.0, 0.2% of a goal dataset's steps) lies beyond q99 and would be
#               learned at a fifth of its size (docs/mjx_envs.md, "What the action bounds clip"). Measured
#               on `mini` goal: the policy fails the knob as often with "range", and loses 5.8 points overall.
ACTION_BOUNDS = {"quantile": ("q01", "q99"), "range": ("min", "max")}


def bounds_keys(mode: str):
  """The (low, high) stats keys of bounds `mode` (a key of `ACTION_BOUNDS`); a one-line error for others."""
  if mode not in ACTION_BOUNDS:
    raise ValueError(f"unknown action bounds {mode!r}; use one of {', '.join(ACTION_BOUNDS)}")
  return ACTION_BOUNDS[mode]


def action_bounds(stats: dict, mode: str = "quantile"):
  """`(low [D], high [D])` float64 arrays bounding each action dim for the tokenizer, from
  `stats["action"]` by `mode` (a key of `ACTION_BOUNDS`)."""
  lo, hi = bounds_keys(mode)
  return np.asarray(stats["action"][lo], np.float64), np.asarray(stats["action"][hi], np.float64)


def bounds_of_actions(actions: np.ndarray, mode: str = "quantile"):
  """`action_bounds` of raw `actions [N, D]`: the bounds training's stats of those steps would give."""
  a = np.asarray(actions, np.float64)
  return action_bounds({"action": _dim_stats(a, ACTION_GRIPPER_DIMS, [True] * a.shape[-1])}, mode)


def clipped_by_bounds(actions: np.ndarray, low, high) -> dict:
  """What bounds `low` / `high` `[D]` clip of `actions [N, D]`: per dim the fraction of steps outside
  them ("steps") and the fraction of the summed |action| lost to the clipping ("magnitude")."""
  a = np.asarray(actions, np.float64)
  if a.ndim != 2 or a.shape[1] != len(low):
    raise ValueError(f"actions must be [N, {len(low)}]; got shape {a.shape}")
  c = np.clip(a, low, high)
  total = np.abs(a).sum(0)
  lost = np.abs(a - c).sum(0)
  return {"steps": ((a < low) | (a > high)).mean(0).tolist(),
          "magnitude": np.where(total > 0, lost / np.maximum(total, 1e-12), 0.0).tolist()}


def noop_keep_mask(actions: np.ndarray, threshold: float = 1e-4) -> np.ndarray:
  """`actions: [T, 7]` -> keep `[T] bool`, False at OpenVLA "no-op" steps.

  OpenVLA's LIBERO regeneration (the `*_no_noops` datasets) drops a step when
  the norm of its 6 pose dims is below `threshold` and its gripper command
  equals the previous *kept* step's (at the first step only the norm counts):
  the second criterion keeps "stand still while opening/closing the gripper".
  """
  actions = np.asarray(actions)
  if actions.ndim != 2 or actions.shape[1] < 2:
    raise ValueError(f"actions must be [T, D>=2]; got shape {actions.shape}")
  small = np.linalg.norm(actions[:, :-1], axis=1) < threshold
  keep = np.ones(actions.shape[0], bool)
  prev_grip = None
  for t in range(actions.shape[0]):
    if small[t] and (prev_grip is None or actions[t, -1] == prev_grip):
      keep[t] = False
    else:
      prev_grip = actions[t, -1]
  return keep


def _dim_stats(x: np.ndarray, gripper_dims: Sequence[int], mask: Sequence[bool]) -> dict:
  x = np.asarray(x, np.float64)
  return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist(), "min": x.min(0).tolist(),
          "max": x.max(0).tolist(), "q01": np.quantile(x, 0.01, axis=0).tolist(),
          "q99": np.quantile(x, 0.99, axis=0).tolist(), "mask": [bool(m) for m in mask],
          "gripper_dims": [int(d) for d in gripper_dims]}


def compute_stats(source, *, filter_noops: bool = False, noop_threshold: float = 1e-4,
                  action_gripper_dims: Sequence[int] = ACTION_GRIPPER_DIMS,
                  state_gripper_dims: Sequence[int] = STATE_GRIPPER_DIMS) -> dict:
  """Stats over every step of `source` (a `data.source.EpisodeSource`), no-op steps
  dropped first when `filter_noops`."""
  source.preload_lowdim()  # an `EpisodeSource` (data/source.py)
  actions, states = [], []
  n_traj = 0
  for i in range(len(source)):
    low = source.lowdim(i)
    a, s = np.asarray(low["action"]), np.asarray(low["state"])
    if filter_noops:
      keep = noop_keep_mask(a, noop_threshold)
      a, s = a[keep], s[keep]
    if len(a):
      n_traj += 1
      actions.append(a)
      states.append(s)
  if not actions:
    raise ValueError("no steps left to compute stats from" + (" after no-op filtering" if filter_noops else ""))
  actions, states = np.concatenate(actions), np.concatenate(states)
  for name, x in (("action", actions), ("state", states)):
    if not np.all(np.isfinite(x)):
      raise ValueError(f"dataset {name}s contain NaN or Inf; clean the dataset before computing stats")
  adim, sdim = actions.shape[1], states.shape[1]
  amask = [d not in set(int(g) % adim for g in action_gripper_dims) for d in range(adim)]
  return {"action": _dim_stats(actions, action_gripper_dims, amask),
          "proprio": _dim_stats(states, state_gripper_dims, [True] * sdim),
          "num_transitions": int(actions.shape[0]), "num_trajectories": n_traj,
          "options": {"filter_noops": bool(filter_noops), "noop_threshold": float(noop_threshold)},
          "format": STATS_FORMAT}


def stats_cache_path(source, filter_noops: bool, noop_threshold: float = 1e-4) -> str | None:
  """Cache file (in the dataset dir) for `source`'s stats under these options; None for sources
  without a `cache_key` (in-memory episodes)."""
  paths = _cache_paths(source, filter_noops, noop_threshold)
  return paths[0] if paths else None


def _cache_paths(source, filter_noops, noop_threshold) -> list[str]:
  from ddvla_jax.data.rlds import cache_paths
  key = getattr(source, "cache_key", None)
  cache_dir = getattr(source, "cache_dir", None)
  if key is None or cache_dir is None:
    return []
  opts = json.dumps({"key": key, "filter_noops": bool(filter_noops), "noop_threshold": float(noop_threshold),
                     "format": STATS_FORMAT}, sort_keys=True)
  return cache_paths(cache_dir, f"ddvla_stats_{hashlib.sha1(opts.encode()).hexdigest()[:16]}.json")


def get_stats(source, *, filter_noops: bool = False, noop_threshold: float = 1e-4, use_cache: bool = True) -> dict:
  """`compute_stats` once: read from / write to the JSON cache in the dataset dir.

  The cache file name hashes the dataset identity (path, version, shard
  sizes; `source.cache_key`) and the options, so a changed dataset or option
  never reads stale stats. A read-only dataset dir falls back to
  `$XDG_CACHE_HOME/ddvla_jax/` (default ~/.cache).
  """
  paths = _cache_paths(source, filter_noops, noop_threshold) if use_cache else []
  for p in paths:
    if os.path.isfile(p):
      try:
        return load_stats(p)
      except (ValueError, OSError) as e:
        warnings.warn(f"ignoring unreadable stats cache {p}: {e}")
  stats = compute_stats(source, filter_noops=filter_noops, noop_threshold=noop_threshold)
  for p in paths:
    try:
      save_stats(p, stats)
      break
    except OSError as e:
      warnings.warn(f"could not cache dataset stats at {p}: {e}")
  return stats


def validate_stats(stats: dict, where: str = "stats") -> dict:
  """Checks the layout (keys, per-dim list lengths); returns `stats`."""
  if not isinstance(stats, dict):
    raise ValueError(f"{where} must be a dict; got {type(stats).__name__}")
  for group in ("action", "proprio"):
    if group not in stats:
      raise ValueError(f"{where} lacks '{group}'; has {sorted(stats)}")
    g = stats[group]
    missing = [k for k in (*_FIELDS, "mask", "gripper_dims") if k not in g]
    if missing:
      raise ValueError(f"{where}['{group}'] lacks {missing}")
    dims = {k: len(g[k]) for k in (*_FIELDS, "mask")}
    if len(set(dims.values())) != 1:
      raise ValueError(f"{where}['{group}'] has per-dim lists of different lengths: {dims}")
  return stats


def save_stats(path: str, stats: dict) -> None:
  """Writes stats JSON atomically (temp file + rename), creating parent dirs."""
  from ddvla_jax.fileio import atomic_write as _atomic_write
  validate_stats(stats)
  _atomic_write(os.fspath(path), lambda f: f.write(json.dumps(stats, indent=1).encode()))


def load_stats(path: str) -> dict:
  """Reads and validates stats JSON written by `save_stats`."""
  path = os.fspath(path)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"stats file {path} does not exist")
  with open(path) as f:
    try:
      stats = json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f"stats file {path} is not valid JSON: {e}") from e
  return validate_stats(stats, where=f"stats file {path}")
