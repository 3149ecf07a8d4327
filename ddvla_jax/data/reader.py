"""Random-access reading of OpenVLA LIBERO RLDS datasets (array_record or TFRecord), numpy only.

Records are `tf.train.Example` protos in both file formats; tfds parses them
with its bundled protos, so the reader needs TF for neither array_record nor
TFRecord: TFRecord shards are indexed once by scanning their record headers
(`tfrecord.TFRecordSource`), which gives the published datasets random
access too. `backend="tf"` (the `[rlds]` extra, TensorFlow imported lazily)
only swaps the TFRecord file IO for `tf.io.gfile`, as a cross-check of the
TF-free reader.

Reading never decodes images it does not need: low-dim data (state, action,
instruction) of an episode is read with image decoding skipped, and one
step's images are decoded on demand (`step_images`, which finds the two
JPEGs with `protowire.scan_bytes_features`). `RLDSDataset` is an
`EpisodeSource` (`data/source.py`).
"""
from __future__ import annotations

import collections
import glob
import hashlib
import io
import json
import os
import threading
import warnings
from typing import Iterator

import numpy as np

from ddvla_jax.data.protowire import scan_bytes_features
from ddvla_jax.data.spec import (ACTION_DIM, IMAGE_KEYS, JOINT_STATE_DIM, STATE_DIM, DatasetSpecError, flatten_features,
                                 validate_features)
from ddvla_jax.data.tfrecord import TFRecordSource
from ddvla_jax.fileio import atomic_write


def _resolve_dataset_dir(path) -> str:
  """`path` may be the version dir (holding dataset_info.json), its parent or the data_dir above."""
  path = os.path.abspath(os.path.expanduser(os.fspath(path)))
  if not os.path.exists(path):
    raise FileNotFoundError(f"dataset dir {path} does not exist")
  if not os.path.isdir(path):
    raise NotADirectoryError(f"dataset path {path} is not a directory")
  if os.path.isfile(os.path.join(path, "dataset_info.json")):
    return path
  if not os.listdir(path):
    raise FileNotFoundError(f"dataset dir {path} is empty: expected a TFDS dataset (<dir>/<version>/"
                            f"dataset_info.json, as written by write_episodes or tfds build)")
  found = sorted(os.path.dirname(p) for pat in ("*/dataset_info.json", "*/*/dataset_info.json")
                 for p in glob.glob(os.path.join(path, pat)))
  if not found:
    raise FileNotFoundError(f"no TFDS dataset under {path}: found no dataset_info.json in it or in "
                            f"<version>/ or <name>/<version>/ subdirs")
  parents = {os.path.dirname(d) for d in found}
  if len(parents) > 1:
    raise ValueError(f"{path} holds several datasets {sorted(parents)}; pass one of them")

  def vkey(d):
    try:
      return tuple(int(x) for x in os.path.basename(d).split("."))
    except ValueError:
      return (-1,)
  return max(found, key=vkey)


def cache_paths(cache_dir: str, filename: str) -> list[str]:
  """Where a derived-data cache file (stats, low-dim index) lives: the dataset dir, else (read-only
  dataset) `$XDG_CACHE_HOME/ddvla_jax/` (default ~/.cache). Read the first that exists; write the first
  that works."""
  fallback = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "ddvla_jax")
  return [os.path.join(cache_dir, filename), os.path.join(fallback, filename)]


def _decode_image(data: bytes, shape: tuple, where: str) -> np.ndarray:
  from PIL import Image
  with Image.open(io.BytesIO(data)) as im:
    arr = np.asarray(im.convert("RGB"))
  if arr.ndim != 3 or any(want is not None and got != want for got, want in zip(arr.shape, shape)):
    raise ValueError(f"{where}: decoded image is {arr.shape}; the dataset's features say {shape}")
  return arr


def _floats(feature, width: int, where: str) -> np.ndarray:
  a = np.asarray(feature.float_list.value, np.float32)
  if a.size % width:
    raise ValueError(f"{where}: {a.size} floats is not a multiple of the feature width {width}")
  return a.reshape(-1, width)


class RLDSDataset:
  """Random-access episodes of an OpenVLA-style RLDS dataset, numpy only.

  `len(ds)` episodes; `ds[i]` -> {"image": [T, H, W, 3] uint8, "wrist_image": ..., "state": [T, 8],
  "action": [T, 7], "language_instruction": str, "joint_state": [T, 7] (if present),
  "file_path": str}; `lowdim(i)` the same without images (no image decoding),
  `step_images(i, t)` -> {"image": [H, W, 3], "wrist_image": [H, W, 3]}.

  Episodes are read as raw records (array_record: tfds's data source; TFRecord:
  `TFRecordSource`) and parsed with the `tf.train.Example` proto that tfds
  bundles; `step_images` only scans the record for that step's two JPEGs.
  The last `episode_cache` raw records are kept (consecutive samples of one
  episode then cost one read).
  """

  def __init__(self, path, split: str = "train", backend: str = "auto", episode_cache: int = 4):
    import tensorflow_datasets as tfds
    self.path = _resolve_dataset_dir(path)
    if backend not in ("auto", "numpy", "tf"):
      raise ValueError(f"backend must be 'auto', 'numpy' or 'tf'; got {backend!r}")
    try:
      self.builder = tfds.builder_from_directory(self.path)
    except Exception as e:  # tfds raises several types for unreadable metadata
      raise DatasetSpecError(f"cannot read TFDS metadata in {self.path}: {type(e).__name__}: {e}") from e
    info = self.builder.info
    validate_features(info.features, where=f"dataset {self.path}")
    if split not in info.splits:
      raise ValueError(f"dataset {self.path} has no split {split!r}; splits: {sorted(info.splits)}")
    self.split = split
    self.features = info.features
    self.file_format = info.file_format.value if info.file_format else "tfrecord"
    flat = flatten_features(info.features)
    self.has_joint_state = "steps/observation/joint_state" in flat
    self.image_shapes = {k: tuple(flat[f"steps/observation/{k}"].shape) for k in IMAGE_KEYS}
    self.image_shape = self.image_shapes["image"]
    paths = info.splits[split].filepaths
    if not paths or not all(os.path.exists(os.fspath(p)) for p in paths):
      missing = [os.fspath(p) for p in paths if not os.path.exists(os.fspath(p))]
      raise FileNotFoundError(f"dataset {self.path} split {split!r} lacks data files: {missing or 'none listed'}")
    if self.file_format == "array_record":
      src = self.builder.as_data_source(split=split, deserialize_method=tfds.decode.DeserializeMethod.RAW_BYTES)
      self._read, self._count = src.__getitem__, len(src)
    elif self.file_format == "tfrecord":
      opener = _tf_opener() if backend == "tf" else (lambda p: open(p, "rb"))
      src = TFRecordSource(paths, opener)
      self._read, self._count = src.__getitem__, len(src)
    else:
      raise ValueError(f"dataset {self.path} has file format {self.file_format!r}; "
                       f"only array_record and tfrecord are supported")
    if self._count == 0:
      raise ValueError(f"dataset {self.path} split {split!r} holds no episodes")
    from tensorflow_datasets.proto import tf_example_pb2
    self._parse = tf_example_pb2.Example.FromString
    self.version = str(info.version)
    self._lowdim: dict[int, dict] = {}
    self._raw_cache: collections.OrderedDict = collections.OrderedDict()
    self._raw_cache_size = episode_cache
    self._lock = threading.Lock()

  # -- identity (stats caching)
  @property
  def cache_key(self) -> str:
    """Changes when the dataset's path, version, split or shard contents change."""
    paths = [os.fspath(p) for p in self.builder.info.splits[self.split].filepaths]
    sig = [self.path, self.version, self.split, len(self)] + [(os.path.basename(p), os.path.getsize(p),
                                                                 int(os.path.getmtime(p))) for p in paths]
    return hashlib.sha1(json.dumps(sig).encode()).hexdigest()[:16]

  @property
  def cache_dir(self) -> str:
    return self.path

  def __len__(self) -> int:
    return self._count

  def _record(self, i: int) -> bytes:
    if not 0 <= i < len(self):
      raise IndexError(f"episode index {i} out of range [0, {len(self)})")
    with self._lock:
      if i in self._raw_cache:
        self._raw_cache.move_to_end(i)
        return self._raw_cache[i]
    rec = self._read(i)
    with self._lock:
      self._raw_cache[i] = rec
      while len(self._raw_cache) > self._raw_cache_size:
        self._raw_cache.popitem(last=False)
    return rec

  def _example(self, i: int):
    """(feature map of the parsed tf.train.Example, number of steps T)."""
    feats = self._parse(self._record(i)).features.feature
    n = len(feats["steps/is_first"].int64_list.value)
    if n == 0:
      raise ValueError(f"episode {i} of {self.path} has no steps")
    return feats, n

  def lowdim(self, i: int) -> dict:
    """{"state": [T, 8] float32, "action": [T, 7] float32, "instructions": list[str] per step,
    "language_instruction": str (step 0), "file_path": str}, memoized."""
    if i in self._lowdim:
      return self._lowdim[i]
    feats, n = self._example(i)
    where = f"episode {i} of {self.path}"
    state = _floats(feats["steps/observation/state"], STATE_DIM, where)
    action = _floats(feats["steps/action"], ACTION_DIM, where)
    instr = [b.decode("utf-8") for b in feats["steps/language_instruction"].bytes_list.value]
    if not len(state) == len(action) == len(instr) == n:
      raise ValueError(f"{where}: steps disagree in length (state {len(state)}, action {len(action)}, "
                       f"language_instruction {len(instr)}, is_first {n})")
    fp = feats["episode_metadata/file_path"].bytes_list.value if "episode_metadata/file_path" in feats else []
    out = {"state": state, "action": action, "instructions": instr, "language_instruction": instr[0],
           "file_path": fp[0].decode("utf-8") if fp else f"episode_{i}"}
    self._lowdim[i] = out
    return out

  def preload_lowdim(self, use_cache: bool = True) -> None:
    """Reads every episode's low-dim data (one pass over the records, no image decoding).

    Cached as `ddvla_lowdim_<cache_key>.npz` (see `cache_paths`), so a restart
    on a big dataset skips the pass. Called by the pipeline and the stats.
    """
    if len(self._lowdim) == len(self):
      return
    name = f"ddvla_lowdim_{self.cache_key}.npz"
    if use_cache:
      for path in cache_paths(self.cache_dir, name):
        if os.path.isfile(path):
          try:
            self._load_lowdim(path)
            return
          except (OSError, ValueError, KeyError) as e:
            warnings.warn(f"ignoring unreadable low-dim cache {path}: {e}")
    for i in range(len(self)):
      self.lowdim(i)
    if use_cache:
      lows = [self._lowdim[i] for i in range(len(self))]
      table = sorted({s for lo in lows for s in lo["instructions"]})
      ids = {s: j for j, s in enumerate(table)}
      arrays = {"state": np.concatenate([lo["state"] for lo in lows]),
                "action": np.concatenate([lo["action"] for lo in lows]),
                "lengths": np.array([len(lo["action"]) for lo in lows], np.int64),
                "instruction_ids": np.array([ids[s] for lo in lows for s in lo["instructions"]], np.int32),
                "instruction_table": np.array(table, dtype=str),
                "file_paths": np.array([lo["file_path"] for lo in lows], dtype=str)}
      for path in cache_paths(self.cache_dir, name):
        try:
          atomic_write(path, lambda f: np.savez(f, **arrays))
          break
        except OSError:
          continue

  def _load_lowdim(self, path: str) -> None:
    with np.load(path, allow_pickle=False) as z:
      lengths = z["lengths"]
      if len(lengths) != len(self):
        raise ValueError(f"cache holds {len(lengths)} episodes, the dataset {len(self)}")
      table = [str(x) for x in z["instruction_table"]]
      state, action, ids, fps = z["state"], z["action"], z["instruction_ids"], z["file_paths"]
    ends = np.cumsum(lengths)
    for i, (a, b) in enumerate(zip(ends - lengths, ends)):
      instr = [table[j] for j in ids[a:b]]
      self._lowdim[i] = {"state": state[a:b], "action": action[a:b], "instructions": instr,
                         "language_instruction": instr[0], "file_path": str(fps[i])}

  def step_images(self, i: int, t: int) -> dict:
    """Decoded {"image": [H, W, 3] uint8, "wrist_image": [H, W, 3] uint8} of step t of episode i."""
    got = scan_bytes_features(self._record(i), {f"steps/observation/{k}": int(t) for k in IMAGE_KEYS})
    return {k: _decode_image(got[f"steps/observation/{k}"], self.image_shapes[k], f"episode {i} step {t} {k}")
            for k in IMAGE_KEYS}

  def __getitem__(self, i: int) -> dict:
    low = self.lowdim(i)
    feats, n = self._example(i)
    out = {"state": low["state"], "action": low["action"], "language_instruction": low["language_instruction"],
           "file_path": low["file_path"]}
    for k in IMAGE_KEYS:
      vals = feats[f"steps/observation/{k}"].bytes_list.value
      out[k] = np.stack([_decode_image(v, self.image_shapes[k], f"episode {i} step {t} {k}")
                         for t, v in enumerate(vals)])
    if self.has_joint_state:
      out["joint_state"] = _floats(feats["steps/observation/joint_state"], JOINT_STATE_DIM, f"episode {i}")
    return out

  def __iter__(self) -> Iterator[dict]:
    for i in range(len(self)):
      yield self[i]

  def __repr__(self) -> str:
    return (f"RLDSDataset({self.path!r}, split={self.split!r}, episodes={len(self)}, "
            f"format={self.file_format}, image={self.image_shape})")


def _tf_opener():
  try:
    import tensorflow as tf  # noqa: F401
  except ImportError as e:
    raise ImportError("backend='tf' reads files through tf.io.gfile and needs TensorFlow: "
                      "pip install 'ddvla_jax[rlds]' (tensorflow-cpu). Local TFRecord and array_record "
                      "datasets need no TensorFlow: use backend='auto'.") from e
  return lambda p: tf.io.gfile.GFile(p, "rb")


def open_dataset(path_or_dir, split: str = "train", backend: str = "auto") -> RLDSDataset:
  """Opens an OpenVLA LIBERO RLDS dataset (array_record or TFRecord) for random access.

  `path_or_dir`: the version dir holding dataset_info.json (e.g. `.../libero_spatial_no_noops/1.0.0`),
  its parent (the newest version is picked) or a data_dir with one dataset.
  Raises FileNotFoundError for a missing/empty dir and DatasetSpecError when
  the features differ from the spec (naming each offending feature).
  """
  return RLDSDataset(path_or_dir, split=split, backend=backend)
