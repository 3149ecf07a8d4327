"""Episode sources: what the window pipeline and the stats read episodes from.

Two implementations: `reader.RLDSDataset` (a dataset on disk) and
`InMemoryEpisodes` (a list of episode dicts, the demo generator's path).
`as_source` turns what a caller passes (a path, a list, a source) into one.
`WithPrevAction` wraps either for a model that reads the previous action
(`VLAConfig.prev_action`): its state rows end with it, so the stats, the
normalizer and the windows cover it with no other change.
"""
from __future__ import annotations

import os
from typing import Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from ddvla_jax.data.reader import open_dataset
from ddvla_jax.data.spec import IMAGE_KEYS, validate_episode


@runtime_checkable
class EpisodeSource(Protocol):
  """Random access to episodes by index, low-dim data and images apart.

  With T the episode's number of steps:
    len(src)                  number of episodes
    src.lowdim(i)             {"state": [T, 8] float32, "action": [T, 7] float32,
                               "instructions": list[str] of length T, "language_instruction": str}
                              (RLDSDataset adds "file_path": str; in-memory noisy demos
                              "action_noised": [T] bool); no image is decoded
    src.step_images(i, t)     {"image": [H, W, 3] uint8, "wrist_image": [H, W, 3] uint8}
    src[i]                    the whole episode dict as in `spec.validate_episode`
    src.preload_lowdim()      reads every episode's low-dim data up front (may be a no-op)
    src.cache_key, cache_dir  identity and home of derived-data caches (stats, low-dim
                              index), or None for a source that is not cached
  """

  cache_key: Optional[str]
  cache_dir: Optional[str]

  def __len__(self) -> int: ...

  def __getitem__(self, i: int) -> dict: ...

  def lowdim(self, i: int) -> dict: ...

  def step_images(self, i: int, t: int) -> dict: ...

  def preload_lowdim(self) -> None: ...


class InMemoryEpisodes:
  """An `EpisodeSource` over a list of episode dicts (validated by `spec.validate_episode`)."""

  cache_key = None
  cache_dir = None

  def __init__(self, episodes: Sequence[dict]):
    self._eps = [validate_episode(e, i) for i, e in enumerate(episodes)]
    if not self._eps:
      raise ValueError("episodes is empty")

  def __len__(self) -> int:
    return len(self._eps)

  def __getitem__(self, i: int) -> dict:
    return self._eps[i]

  def lowdim(self, i: int) -> dict:
    e = self._eps[i]
    n = e["action"].shape[0]
    out = {"state": e["state"], "action": e["action"], "language_instruction": e["language_instruction"],
           "instructions": [e["language_instruction"]] * n}
    if e.get("action_noised") is not None:
      out["action_noised"] = e["action_noised"]
    return out

  def step_images(self, i: int, t: int) -> dict:
    e = self._eps[i]
    return {k: e[k][t] for k in IMAGE_KEYS}

  def preload_lowdim(self) -> None:
    """Nothing to read: the episodes are in memory."""


def as_source(data) -> EpisodeSource:
  """A dataset path -> `open_dataset`; a list of episode dicts -> `InMemoryEpisodes`; a source as is."""
  if isinstance(data, (str, os.PathLike)):
    return open_dataset(data)
  if isinstance(data, (list, tuple)):
    return InMemoryEpisodes(data)
  if isinstance(data, EpisodeSource):
    return data
  raise TypeError(f"data must be a dataset dir, a list of episode dicts or an episode source (see "
                  f"data/source.py EpisodeSource); got {type(data).__name__}")


def previous_actions(actions) -> np.ndarray:
  """`[T, D]` actions -> `[T, D]` float32: row t is the action executed before step t, zeros at
  t = 0 (an episode's first frame follows no command). The one definition of the previous
  action: the training windows (`WithPrevAction`), the held-out rows (diagnose) and the rollouts
  (zeros after reset, then the last executed action) agree on it."""
  a = np.asarray(actions, np.float32)
  return np.concatenate([np.zeros_like(a[:1]), a[:-1]], axis=0)


class WithPrevAction:
  """An `EpisodeSource` whose `state` rows are `[state_t, previous_actions(action)_t]`
  (`[T, S + D]`); images, actions and instructions as the wrapped source's. The cache key
  changes with it (the stats of the longer state are other stats)."""

  def __init__(self, source: EpisodeSource):
    self.source = source
    key = getattr(source, "cache_key", None)
    self.cache_key = None if key is None else f"{key}+prev_action"
    self.cache_dir = getattr(source, "cache_dir", None)

  def __len__(self) -> int:
    return len(self.source)

  @staticmethod
  def _with_prev(ep: dict) -> dict:
    out = dict(ep)
    out["state"] = np.concatenate([np.asarray(ep["state"], np.float32), previous_actions(ep["action"])], axis=-1)
    return out

  def __getitem__(self, i: int) -> dict:
    return self._with_prev(self.source[i])

  def lowdim(self, i: int) -> dict:
    return self._with_prev(self.source.lowdim(i))

  def step_images(self, i: int, t: int) -> dict:
    return self.source.step_images(i, t)

  def preload_lowdim(self) -> None:
    self.source.preload_lowdim()
