"""OpenVLA LIBERO RLDS datasets: writing and random-access reading, no TensorFlow.

The public entry for RLDS data; the pieces live in their own modules:

  spec.py       the feature spec (`EXPECTED_FEATURES`, `libero_features`, `validate_features`)
                and the episode dicts in it (`validate_episode`)
  writer.py     `write_episodes`: episodes -> a TFDS dataset (array_record, or TFRecord)
  tfrecord.py   the TFRecord framing codec (masked CRC-32C, pure-Python fallback) and
                `TFRecordSource` (random access by a scanned record index)
  protowire.py  a protobuf wire scanner: one step's JPEGs out of an episode record
  reader.py     `RLDSDataset` / `open_dataset` (an `EpisodeSource`, see source.py)

Typical use:

  path = rlds.write_episodes(out_dir, episodes, image_size=128)   # -> out_dir/<name>/<version>
  ds = rlds.open_dataset(path)      # or a published libero_*_no_noops/1.0.0 dir
  ds.lowdim(0)["action"]            # [T, 7] float32, no image decoding
  ds.step_images(0, t)["image"]     # [H, W, 3] uint8
"""
from ddvla_jax.data.reader import RLDSDataset, cache_paths, open_dataset  # noqa: F401
from ddvla_jax.data.spec import (  # noqa: F401
    ACTION_DIM, EXPECTED_FEATURES, IMAGE_KEYS, JOINT_STATE_DIM, SPEC_NAME, STATE_DIM, DatasetSpecError,
    libero_features, validate_episode, validate_features)
from ddvla_jax.data.writer import write_episodes  # noqa: F401
from ddvla_jax.fileio import atomic_write as _atomic_write  # noqa: F401  (old name, still used by data/stats.py)
