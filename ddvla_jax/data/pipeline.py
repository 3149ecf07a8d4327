"""Chunk windows over episodes, global index shuffling, host sharding and resumable iteration.

A sample is one (episode, step t): the step's observation (both camera
images, proprio state) and the action chunk t..t+H-1. Near an episode's end
the chunk is padded by repeating the last action (what OpenVLA-OFT does, so a
trainer that ignores the mask trains on "hold the final action") and
`action_pad_mask` marks real steps True / padded steps False, so the trainer
can instead drop padded positions from the loss. Default: repeat + mask.

Batches (numpy, per host):
  images          [B, V=2, h, w, 3] uint8   (V: image, wrist_image), resized to `image_size`
  proprio         [B, 8] float32            state normalized with the proprio q01/q99 stats ([B, 15]
                                            with prev_action: the previous action after it)
  actions         [B, H, 7] float32         raw (the trainer tokenizes with ActionTokenizer on the stats)
  action_pad_mask [B, H] bool
  action_label_mask [B, H] bool             False where a label answers injected noise (below)
  target          [B, 3] float32            the normalized proprio's first 3 dims (the gripper position)
                                            at the next kept step, this one included, whose gripper
                                            command closes after an open one: where the next grasp is
  target_valid    [B] bool                  False when no grasp follows (target then zeros)
  instruction_ids [B] int32                 into `iterator.instructions` (strings can't go through jit)
  episode_index, step_index [B] int32       where each sample came from (kept-step index)

Demos made with noise on the executed actions (DART pushes, `envs.expert.run_expert`) carry
"action_noised" [T] bool per step. The label of chunk position j is the expert's answer to the
state at t+j; when an executed action in t..t+j-1 was noised, that state holds a push the
observation at t could not foresee, so `action_label_mask` marks it False and the trainer drops
it from the loss (and keeps it masked in the diffusion head's inputs). All True without noise.

Shuffling needs no shuffle buffer: each epoch is a seeded permutation of all
sample indices (`seed`, `epoch`), so host memory holds only the low-dim
arrays (state/action per step) and the images of the samples in flight.
Host p of P takes positions p, p+P, ... of the permutation (the last N mod P
are skipped that epoch, differently each epoch), so hosts are disjoint and
in lockstep. The stream is continuous across epochs; its position is
`(epoch, position)`: `get_state()` returns it as a JSON-able dict,
`set_state()` resumes at exactly the next unseen sample.

Augmentation runs on device in the trainer: `augment` / `center_crop` from
`ddvla_jax.data.augment` (re-exported here).

Typical use:

  it = make_iterator("/data/libero_spatial_no_noops", horizon=8, batch_size=global_bs // jax.process_count(),
                     image_size=224)            # or make_iterator(list_of_episode_dicts, ...)
  tok = ActionTokenizer.from_stats(it.stats["action"]["q01"], it.stats["action"]["q99"],
                                   binary_dims=it.stats["action"]["gripper_dims"])
  save_stats(os.path.join(workdir, "norm_stats.json"), it.stats)
  it.set_state(saved["data"])                   # on resume
  batch = next(it); images = augment(rng, batch["images"])   # on device
  saved["data"] = it.get_state()                # in the checkpoint
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import os
from typing import Sequence, Union

import numpy as np

from ddvla_jax.data import stats as _stats
from ddvla_jax.normalize import Normalizer
from ddvla_jax.data.augment import augment, center_crop  # noqa: F401  (re-exported)
from ddvla_jax.data.source import EpisodeSource, InMemoryEpisodes, WithPrevAction, as_source  # noqa: F401  (re-exported)
from ddvla_jax.data.spec import IMAGE_KEYS, TARGET_DIM, size_hw

STATE_FORMAT = 1


def resize_image(image: np.ndarray, hw: tuple[int, int] | None) -> np.ndarray:
  """`image: [H, W, 3] uint8` -> `[h, w, 3]` (PIL bilinear, antialiased when shrinking); None = as is."""
  if hw is None or image.shape[:2] == hw:
    return image
  from PIL import Image
  return np.asarray(Image.fromarray(image).resize((hw[1], hw[0]), Image.BILINEAR))


_resize = resize_image  # old private name, still imported by envs/libero.py


class WindowDataset:
  """Random access to chunk-window samples (`len`, `ds[i]` -> one unbatched sample dict).

  Also a valid grain `RandomAccessDataSource` (`__len__` / `__getitem__`).
  """

  def __init__(self, source: Union[EpisodeSource, str, os.PathLike, Sequence[dict]], *, horizon: int,
               stats: dict | None = None, image_size=None,
               filter_noops: bool = False, noop_threshold: float = 1e-4, prev_action: bool = False):
    if horizon < 1:
      raise ValueError(f"horizon must be >= 1; got {horizon}")
    self.source = as_source(source)
    if prev_action:  # the proprio rows (and their stats) end with the previous action
      self.source = WithPrevAction(self.source)
    self.horizon = int(horizon)
    self.image_size = None if image_size is None else size_hw(image_size)
    self.filter_noops = bool(filter_noops)
    self.stats = stats if stats is not None else _stats.get_stats(
        self.source, filter_noops=filter_noops, noop_threshold=noop_threshold)
    _stats.validate_stats(self.stats)
    self.proprio_normalizer = Normalizer.from_stats(self.stats["proprio"])  # the one Policy also uses
    self.source.preload_lowdim()
    table: dict[str, int] = {}
    self._actions, self._proprio, self._steps, self._instr, self._pushes = [], [], [], [], []
    self._target, self._target_valid = [], []
    ep_ids, pos = [], []
    for e in range(len(self.source)):
      low = self.source.lowdim(e)
      a = np.asarray(low["action"], np.float32)
      keep = (_stats.noop_keep_mask(a, noop_threshold) if filter_noops else np.ones(len(a), bool))
      steps = np.nonzero(keep)[0].astype(np.int32)
      instr = low.get("instructions") or [low["language_instruction"]] * len(a)
      self._actions.append(a[steps])
      noised = low.get("action_noised")
      # pushes[k]: noised executed steps before kept step k (noised no-ops filtered out still count)
      self._pushes.append(None if noised is None else
                          np.concatenate([[0], np.cumsum(np.asarray(noised, bool))])[steps].astype(np.int32))
      self._proprio.append(self.proprio_normalizer(np.asarray(low["state"])[steps]))
      target, valid = next_grasp(self._actions[-1], self._proprio[-1])
      self._target.append(target)
      self._target_valid.append(valid)
      self._steps.append(steps)
      self._instr.append(np.array([table.setdefault(instr[t], len(table)) for t in steps], np.int32))
      ep_ids.append(np.full(len(steps), e, np.int32))
      pos.append(np.arange(len(steps), dtype=np.int32))
    self.instructions: list[str] = list(table)
    self._index = np.stack([np.concatenate(ep_ids), np.concatenate(pos)], axis=1)
    if len(self._index) == 0:
      raise ValueError("no samples: every step was filtered out")

  def __len__(self) -> int:
    return len(self._index)

  def window(self, episode: int, pos: int) -> tuple[np.ndarray, np.ndarray]:
    """Actions `[H, 7]` from kept step `pos` on, last action repeated past the end; mask `[H]`."""
    a = self._actions[episode]
    idx = pos + np.arange(self.horizon)
    mask = idx < len(a)
    return a[np.minimum(idx, len(a) - 1)], mask

  def label_mask(self, episode: int, pos: int) -> np.ndarray:
    """`[H]` bool: True where no noised executed step lies between kept step `pos` and the label."""
    pushes = self._pushes[episode]
    if pushes is None:
      return np.ones(self.horizon, bool)
    idx = np.minimum(pos + np.arange(self.horizon), len(pushes) - 1)
    return pushes[idx] == pushes[pos]

  def action_chunks(self) -> np.ndarray:
    """`[N, H, 7]` the raw action chunk of every sample, in index order (what a fitted action
    codec, e.g. FAST's BPE, is fitted on)."""
    return np.stack([self.window(int(e), int(p))[0] for e, p in self._index])

  def __getitem__(self, i: int) -> dict:
    e, p = (int(v) for v in self._index[int(i)])
    actions, mask = self.window(e, p)
    imgs = self.source.step_images(e, int(self._steps[e][p]))
    images = np.stack([resize_image(np.asarray(imgs[k]), self.image_size) for k in IMAGE_KEYS])
    return {"images": images, "proprio": self._proprio[e][p], "actions": actions, "action_pad_mask": mask,
            "action_label_mask": self.label_mask(e, p), "instruction_ids": self._instr[e][p],
            "target": self._target[e][p], "target_valid": self._target_valid[e][p],
            "episode_index": np.int32(e), "step_index": np.int32(p)}


def next_grasp(actions: np.ndarray, proprio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Per step of one episode, where the gripper next closes: (`[T, 3]` float32, the first 3 dims of
  `proprio` at the next step t' >= t whose gripper command (the last action dim, > 0 = close) follows an
  open one, or an episode's first step when it starts closed; `[T]` bool, whether such a step exists).
  actions [T, 7], proprio [T, P >= 3] (normalized, so the targets share the state's scale)."""
  closed = np.asarray(actions)[:, -1] > 0
  onsets = np.nonzero(closed & ~np.concatenate([[False], closed[:-1]]))[0]
  k = np.searchsorted(onsets, np.arange(len(closed)))
  valid = k < len(onsets)
  if not len(onsets):
    return np.zeros((len(closed), TARGET_DIM), np.float32), valid
  at = onsets[np.minimum(k, len(onsets) - 1)]
  target = np.where(valid[:, None], np.asarray(proprio, np.float32)[at, :TARGET_DIM], 0.0)
  return target.astype(np.float32), valid


def _collate(samples: list[dict]) -> dict:
  return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


@dataclasses.dataclass(frozen=True)
class _Pos:
  epoch: int
  position: int


class DataIterator:
  """Endless, deterministic, resumable batches of `WindowDataset` samples for this host.

  `batch_size` is per host. `shuffle=False` walks samples in order (eval).
  `num_workers` threads load the samples of a batch (image decoding releases
  the GIL) and `prefetch` batches are prepared ahead; neither changes the
  batches or the state.
  """

  def __init__(self, dataset: WindowDataset, *, batch_size: int, seed: int = 0, shuffle: bool = True,
               process_index: int | None = None, process_count: int | None = None, num_workers: int = 0,
               prefetch: int = 2):
    if batch_size < 1:
      raise ValueError(f"batch_size must be >= 1; got {batch_size}")
    if process_index is None or process_count is None:
      import jax
      process_index = jax.process_index() if process_index is None else process_index
      process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
      raise ValueError(f"process_index must be in [0, process_count={process_count}); got {process_index}")
    self.dataset = dataset
    self.batch_size, self.seed, self.shuffle = int(batch_size), int(seed), bool(shuffle)
    self.process_index, self.process_count = int(process_index), int(process_count)
    self.per_epoch = len(dataset) // self.process_count
    if self.per_epoch < 1:
      raise ValueError(f"{len(dataset)} samples cannot be split over {self.process_count} hosts")
    self._pos = _Pos(0, 0)
    self._perm_epoch, self._perm = None, None
    # Samples load on `_pool`; whole batches are assembled ahead on `_batcher`
    # (a separate single thread, so batch tasks never wait on their own pool).
    self._pool = (concurrent.futures.ThreadPoolExecutor(num_workers) if num_workers > 0 else None)
    self._batcher = (concurrent.futures.ThreadPoolExecutor(1) if num_workers > 0 else None)
    self._prefetch = max(0, int(prefetch)) if self._pool else 0
    self._queue: collections.deque = collections.deque()

  @property
  def instructions(self) -> list[str]:
    return self.dataset.instructions

  @property
  def stats(self) -> dict:
    return self.dataset.stats

  # ------------------------------------------------------------ indexing
  def epoch_indices(self, epoch: int) -> np.ndarray:
    """This host's sample indices of `epoch`, in order: `[per_epoch]` int64."""
    if self._perm_epoch != epoch:
      n = len(self.dataset)
      perm = (np.random.default_rng([self.seed, epoch]).permutation(n) if self.shuffle else np.arange(n))
      self._perm = perm[self.process_index:self.per_epoch * self.process_count:self.process_count]
      self._perm_epoch = epoch
    return self._perm

  def _plan(self, pos: _Pos) -> tuple[np.ndarray, _Pos]:
    """Sample indices of the batch starting at `pos`, and the position after it."""
    out, e, p = [], pos.epoch, pos.position
    need = self.batch_size
    while need:
      idx = self.epoch_indices(e)
      take = idx[p:p + need]
      out.append(take)
      need -= len(take)
      p += len(take)
      if p >= self.per_epoch:
        e, p = e + 1, 0
    return np.concatenate(out), _Pos(e, p)

  def _load(self, indices: np.ndarray) -> dict:
    if self._pool is None:
      return _collate([self.dataset[i] for i in indices])
    return _collate(list(self._pool.map(self.dataset.__getitem__, indices)))

  # ----------------------------------------------------------- iteration
  def __iter__(self):
    return self

  def __next__(self) -> dict:
    if self._pool is None:
      idx, nxt = self._plan(self._pos)
      batch = self._load(idx)
      self._pos = nxt
      return batch
    while len(self._queue) < self._prefetch + 1:
      start = self._queue[-1][1] if self._queue else self._pos
      idx, nxt = self._plan(start)
      self._queue.append((self._batcher.submit(self._load, idx), nxt))
    fut, nxt = self._queue.popleft()
    batch = fut.result()
    self._pos = nxt
    return batch

  # --------------------------------------------------------------- state
  def get_state(self) -> dict:
    """JSON-able position of the next batch (plus what must match on restore)."""
    return {"format": STATE_FORMAT, "epoch": self._pos.epoch, "position": self._pos.position,
            "seed": self.seed, "shuffle": self.shuffle, "num_samples": len(self.dataset),
            "batch_size": self.batch_size, "process_index": self.process_index,
            "process_count": self.process_count}

  def set_state(self, state: dict) -> None:
    """Resumes at `state` from `get_state()`; refuses a state from a different data setup."""
    current = {"seed": self.seed, "shuffle": self.shuffle, "num_samples": len(self.dataset),
               "process_count": self.process_count}
    for k, v in current.items():
      if k in state and state[k] != v:
        raise ValueError(f"iterator state has {k}={state[k]!r} but this iterator has {v!r}; the data or "
                         f"sharding changed since the state was saved")
    epoch, position = int(state["epoch"]), int(state["position"])
    if epoch < 0 or not 0 <= position < self.per_epoch:
      raise ValueError(f"iterator state position {position} (epoch {epoch}) is outside [0, {self.per_epoch})")
    for fut, _ in self._queue:
      fut.cancel()
    self._queue.clear()
    self._pos = _Pos(epoch, position)

  def close(self) -> None:
    if self._pool is not None:
      for fut, _ in self._queue:
        fut.cancel()
      self._queue.clear()
      self._batcher.shutdown(wait=True)
      self._pool.shutdown(wait=True)
      self._pool = self._batcher = None


def make_iterator(data, *, horizon: int, batch_size: int, image_size=None, stats: dict | None = None,
                  filter_noops: bool = False, seed: int = 0, shuffle: bool = True,
                  process_index: int | None = None, process_count: int | None = None,
                  num_workers: int = 0, prefetch: int = 2, prev_action: bool = False) -> DataIterator:
  """One call from data (dataset dir, episode list or source) to a resumable batch iterator.

  Stats are computed once (cached in the dataset dir) unless given; the
  iterator exposes `.stats` (save them next to checkpoints with
  `stats.save_stats`) and `.instructions` (the table `instruction_ids` index).
  """
  ds = WindowDataset(data, horizon=horizon, stats=stats, image_size=image_size, filter_noops=filter_noops,
                     prev_action=prev_action)
  return DataIterator(ds, batch_size=batch_size, seed=seed, shuffle=shuffle, process_index=process_index,
                      process_count=process_count, num_workers=num_workers, prefetch=prefetch)
