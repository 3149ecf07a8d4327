"""Writes episodes as a TFDS dataset in the OpenVLA LIBERO RLDS spec (`spec.py`), no TensorFlow.

The published datasets are 256x256 and stored as TFRecord; `write_episodes`
writes the same spec (any image size) as array_record by default, or as
TFRecord (`file_format="tfrecord"`, converted by `array_record_to_tfrecord`).
Known differences from a published dataset, none visible to a reader of the
spec: JPEGs come from PIL (quality 95, TF's default) instead of `tf.image`,
so bytes differ slightly; `joint_state` is zeros unless the episode has one;
episode order is kept (tfds shuffles by key otherwise).

Why no TensorFlow: tensorflow-datasets encodes numpy images with `tf.image`,
so the writer hands it JPEG/PNG bytes encoded with PIL (tfds stores bytes as
given).
"""
from __future__ import annotations

import glob
import io
import itertools
import json
import os
import re
import shutil
import tempfile
import types
from typing import Iterable

import numpy as np

from ddvla_jax.data import tfrecord
from ddvla_jax.data.spec import JOINT_STATE_DIM, SPEC_NAME, libero_features, validate_episode


def _encode_image(image: np.ndarray, encoding: str, quality: int) -> bytes:
  from PIL import Image
  buf = io.BytesIO()
  if encoding == "jpeg":
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
  else:
    Image.fromarray(image).save(buf, format="PNG")
  return buf.getvalue()


def _to_rlds_example(ep: dict, encoding: str, quality: int, file_path: str) -> dict:
  t = ep["action"].shape[0]
  joint = ep.get("joint_state")
  if joint is None:
    joint = np.zeros((t, JOINT_STATE_DIM), np.float32)
  steps = []
  for i in range(t):
    last = i == t - 1
    steps.append({
        "observation": {
            "image": _encode_image(ep["image"][i], encoding, quality),
            "wrist_image": _encode_image(ep["wrist_image"][i], encoding, quality),
            "state": ep["state"][i],
            "joint_state": joint[i],
        },
        "action": ep["action"][i],
        "discount": 1.0,
        "reward": float(last),
        "is_first": i == 0,
        "is_last": last,
        "is_terminal": last,
        "language_instruction": ep["language_instruction"],
    })
  return {"steps": steps, "episode_metadata": {"file_path": file_path}}


def write_episodes(out_dir: str, episodes: Iterable[dict], *, name: str = "ddvla_mjx", image_size,
                   version: str = "1.0.0", image_encoding: str = "jpeg", jpeg_quality: int = 95,
                   file_format: str = "array_record", split: str = "train", overwrite: bool = False) -> str:
  """Writes episodes as a TFDS dataset in the OpenVLA LIBERO RLDS spec; returns its dir.

  `episodes` (consumed lazily): dicts as in `validate_episode`. Steps get
  RLDS flags as OpenVLA's LIBERO builder sets them for demos (reward 1 and
  is_terminal on the last step, discount 1). `joint_state` is written as zeros
  when an episode has none (the published spec has the feature; nothing here
  reads it). Images are JPEG (quality 95, TF's default) like the published
  datasets, or `image_encoding="png"` for lossless. Episode order is kept
  (shuffling disabled). `file_format="tfrecord"` writes the published
  datasets' file format (TF-free, see `array_record_to_tfrecord`).
  Returns `out_dir/name/version`.
  """
  import tensorflow_datasets as tfds
  if file_format not in ("array_record", "tfrecord"):
    raise ValueError(f"file_format must be 'array_record' or 'tfrecord'; got {file_format!r}")
  if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
    raise ValueError(f"name must be snake_case ([a-z][a-z0-9_]*), as tfds requires; got {name!r}")
  features = libero_features(image_size, image_encoding)
  ds_dir = os.path.join(os.fspath(out_dir), name, version)
  if os.path.exists(ds_dir):
    if not overwrite:
      raise FileExistsError(f"dataset dir {ds_dir} already exists; pass overwrite=True to replace it")
    shutil.rmtree(ds_dir)
  episodes = iter(episodes)
  first = next(episodes, None)
  if first is None:
    raise ValueError("episodes is empty: nothing to write")

  def generate():
    for i, ep in enumerate(itertools.chain([first], episodes)):
      ep = validate_episode(ep, i, image_size)
      fp = ep.get("file_path") or f"{name}/episode_{i:06d}"
      yield f"{i:09d}", _to_rlds_example(ep, image_encoding, jpeg_quality, fp)

  def body(ns):
    ns["name"] = name
    ns["VERSION"] = tfds.core.Version(version)
    ns["RELEASE_NOTES"] = {version: "Written by ddvla_jax.data.rlds.write_episodes."}
    ns["_info"] = lambda self: tfds.core.DatasetInfo(
        builder=self, features=features, disable_shuffling=True,
        description=f"Episodes in the {SPEC_NAME} feature spec, written by ddvla_jax.")
    ns["_split_generators"] = lambda self, dl_manager: {split: generate()}
    ns["_generate_examples"] = lambda self: generate()
    # tfds prints "Downloading and preparing dataset ..." and "... downloaded and prepared":
    # nothing is downloaded here, and the callers say what they write.
    ns["_log_download_bytes"] = lambda self: None
    ns["_log_download_done"] = lambda self: None

  cls = types.new_class("_DdvlaRldsBuilder", (tfds.core.GeneratorBasedBuilder,),
                        {"skip_registration": True}, body)
  builder = cls(data_dir=os.fspath(out_dir), file_format="array_record")
  try:
    with tempfile.TemporaryDirectory() as dl:
      builder.download_and_prepare(download_dir=dl)
  except BaseException:
    name_dir = os.path.dirname(ds_dir)  # tfds removes its incomplete.* dir; drop an empty parent too
    if os.path.isdir(name_dir) and not os.listdir(name_dir):
      os.rmdir(name_dir)
    raise
  if file_format == "tfrecord":
    array_record_to_tfrecord(ds_dir)
  return ds_dir


def array_record_to_tfrecord(ds_dir: str) -> None:
  """Rewrites a dataset's array_record shards as TFRecord shards (same records, same order)."""
  from array_record.python import array_record_module as ar
  info_path = os.path.join(ds_dir, "dataset_info.json")
  with open(info_path) as f:
    info = json.load(f)
  for path in sorted(glob.glob(os.path.join(ds_dir, "*.array_record-*"))):
    reader = ar.ArrayRecordReader(path)
    try:
      records = reader.read_all()
    finally:
      reader.close()
    tfrecord.write_tfrecord(path.replace(".array_record-", ".tfrecord-"), records)
    os.remove(path)
  info["fileFormat"] = "tfrecord"
  with open(info_path, "w") as f:
    json.dump(info, f, indent=2)
