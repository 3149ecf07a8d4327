"""The OpenVLA LIBERO RLDS feature spec, its checks, and the episode dicts written in it.

The spec is the one of OpenVLA's LIBERO RLDS builders
(`libero_{spatial,object,goal,10}_no_noops`, built by the rlds_dataset_builder
`LIBERO_*_dataset_builder.py` scripts):

  steps: Dataset({
    observation: {image: Image(HxWx3 uint8, jpeg), wrist_image: Image(HxWx3 uint8, jpeg),
                  state: Tensor((8,), float32)   # EEF pos (3) + axis-angle (3) + gripper qpos (2)
                  joint_state: Tensor((7,), float32)},
    action: Tensor((7,), float32),               # delta EEF pose (6) + gripper (-1 open, +1 close)
    discount, reward: Scalar(float32), is_first, is_last, is_terminal: Scalar(bool),
    language_instruction: Text}),
  episode_metadata: {file_path: Text}

`libero_features` builds it as a tfds FeaturesDict (the writer's), and
`validate_features` checks a dataset's features against it (the reader's);
`validate_episode` checks the in-memory episode dicts both sides exchange.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


IMAGE_KEYS = ("image", "wrist_image")
STATE_DIM = 8
ACTION_DIM = 7
JOINT_STATE_DIM = 7
# The grasp target a sample carries (pipeline.WindowDataset, "target"): the state's first three dims,
# the gripper's position, at the next step where the gripper closes.
TARGET_DIM = 3
SPEC_NAME = "OpenVLA LIBERO RLDS"


class DatasetSpecError(ValueError):
  """A dataset's features do not match the OpenVLA LIBERO RLDS spec."""


# --------------------------------------------------------------------------- spec


@dataclasses.dataclass(frozen=True)


class _Want:
  """Expected feature: kind in {image, tensor, text}; shape None = any (H, W, 3)."""
  kind: str
  dtype: Any = None
  shape: tuple | None = None
  required: bool = True

  def describe(self) -> str:
    if self.kind == "image":
      return "Image(shape=(H, W, 3), dtype=uint8)"
    if self.kind == "text":
      return "Text()"
    return f"Tensor(shape={self.shape}, dtype={np.dtype(self.dtype).name})"


# Flat "steps/observation/state"-style paths. Optional features are checked
# only when present (our readers do not use them).
EXPECTED_FEATURES: dict[str, _Want] = {
    "steps/observation/image": _Want("image", np.uint8),
    "steps/observation/wrist_image": _Want("image", np.uint8),
    "steps/observation/state": _Want("tensor", np.float32, (STATE_DIM,)),
    "steps/observation/joint_state": _Want("tensor", np.float32, (JOINT_STATE_DIM,), required=False),
    "steps/action": _Want("tensor", np.float32, (ACTION_DIM,)),
    "steps/language_instruction": _Want("text"),
    "steps/is_first": _Want("tensor", np.bool_, ()),
    "steps/is_last": _Want("tensor", np.bool_, ()),
    "steps/is_terminal": _Want("tensor", np.bool_, (), required=False),
    "steps/reward": _Want("tensor", np.float32, (), required=False),
    "steps/discount": _Want("tensor", np.float32, (), required=False),
    "episode_metadata/file_path": _Want("text", required=False),
}


def size_hw(image_size) -> tuple[int, int]:
  """An image size given as int or (H, W) -> (H, W)."""
  if isinstance(image_size, (int, np.integer)):
    return int(image_size), int(image_size)
  hw = tuple(int(s) for s in image_size)
  if len(hw) != 2 or min(hw) < 1:
    raise ValueError(f"image_size must be an int or (H, W); got {image_size!r}")
  return hw


def libero_features(image_size, image_encoding: str = "jpeg"):
  """The OpenVLA LIBERO RLDS `tfds.features.FeaturesDict` at `image_size` (int or (H, W))."""
  import tensorflow_datasets as tfds
  if image_encoding not in ("jpeg", "png"):
    raise ValueError(f"image_encoding must be 'jpeg' (as OpenVLA's LIBERO RLDS) or 'png'; got {image_encoding!r}")
  h, w = size_hw(image_size)
  f = tfds.features
  img = lambda doc: f.Image(shape=(h, w, 3), dtype=np.uint8, encoding_format=image_encoding, doc=doc)
  return f.FeaturesDict({
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              "image": img("Main camera RGB observation."),
              "wrist_image": img("Wrist camera RGB observation."),
              "state": f.Tensor(shape=(STATE_DIM,), dtype=np.float32,
                                doc="Robot EEF state (6D pose, 2D gripper)."),
              "joint_state": f.Tensor(shape=(JOINT_STATE_DIM,), dtype=np.float32, doc="Robot joint angles."),
          }),
          "action": f.Tensor(shape=(ACTION_DIM,), dtype=np.float32, doc="Robot EEF action."),
          "discount": f.Scalar(dtype=np.float32, doc="Discount if provided, default to 1."),
          "reward": f.Scalar(dtype=np.float32, doc="Reward if provided, 1 on final step for demos."),
          "is_first": f.Scalar(dtype=np.bool_, doc="True on first step of the episode."),
          "is_last": f.Scalar(dtype=np.bool_, doc="True on last step of the episode."),
          "is_terminal": f.Scalar(dtype=np.bool_, doc="True on last step if it is terminal (True for demos)."),
          "language_instruction": f.Text(doc="Language Instruction."),
      }),
      "episode_metadata": f.FeaturesDict({
          "file_path": f.Text(doc="Path to the original data file."),
      }),
  })


def flatten_features(features, prefix="") -> dict[str, Any]:
  """FeaturesDict -> {"steps/observation/image": feature, ...} (Dataset features descended into)."""
  import tensorflow_datasets as tfds
  out = {}
  items = features.items() if isinstance(features, tfds.features.FeaturesDict) else []
  for k, v in items:
    path = f"{prefix}{k}"
    if isinstance(v, tfds.features.Dataset):
      out[path] = v
      out.update(flatten_features(v.feature, path + "/"))
    elif isinstance(v, tfds.features.FeaturesDict):
      out[path] = v
      out.update(flatten_features(v, path + "/"))
    else:
      out[path] = v
  return out


def validate_features(features, where: str = "dataset") -> None:
  """Raises DatasetSpecError naming every feature that is missing or has a wrong kind/shape/dtype."""
  import tensorflow_datasets as tfds
  flat = flatten_features(features)
  problems = []
  if not isinstance(flat.get("steps"), tfds.features.Dataset):
    got = type(flat["steps"]).__name__ if "steps" in flat else "missing"
    raise DatasetSpecError(f"{where}: feature 'steps' must be a tfds.features.Dataset of steps (RLDS); got "
                           f"{got}. Top-level features: {sorted(k for k in flat if '/' not in k)}")
  for path, want in EXPECTED_FEATURES.items():
    feat = flat.get(path)
    if feat is None:
      if want.required:
        problems.append(f"'{path}' is missing; expected {want.describe()}")
      continue
    if want.kind == "image":
      ok = (isinstance(feat, tfds.features.Image) and len(feat.shape) == 3 and feat.shape[-1] == 3
            and np.dtype(feat.np_dtype) == np.uint8)
    elif want.kind == "text":
      ok = isinstance(feat, tfds.features.Text)
    else:
      ok = (isinstance(feat, tfds.features.Tensor) and not isinstance(feat, (tfds.features.Image, tfds.features.Text))
            and tuple(feat.shape) == want.shape and np.dtype(feat.np_dtype) == np.dtype(want.dtype))
    if not ok:
      got = f"{type(feat).__name__}(shape={getattr(feat, 'shape', None)}, dtype={getattr(feat, 'np_dtype', None)})"
      problems.append(f"'{path}' is {got}; expected {want.describe()}")
  if problems:
    raise DatasetSpecError(f"{where} does not match the {SPEC_NAME} feature spec:\n  - " + "\n  - ".join(problems))


def validate_episode(ep: dict, index: int, image_size=None) -> dict:
  """Checks one input episode dict and returns it with arrays as numpy.

  `ep`: {"image": [T, H, W, 3] uint8, "wrist_image": [T, H, W, 3] uint8, "state": [T, 8] float32,
  "action": [T, 7] float32, "language_instruction": str}; optional "joint_state": [T, 7],
  "action_noised": [T] bool (DART demos: the executed action carried noise) and "file_path": str.
  """
  if not isinstance(ep, dict):
    raise TypeError(f"episode {index} must be a dict; got {type(ep).__name__}")
  missing = [k for k in (*IMAGE_KEYS, "state", "action", "language_instruction") if k not in ep]
  if missing:
    raise ValueError(f"episode {index} lacks keys {missing}; has {sorted(ep)}")
  out = dict(ep)
  action = np.asarray(ep["action"])
  if action.ndim != 2 or action.shape[1] != ACTION_DIM or action.shape[0] < 1:
    raise ValueError(f"episode {index}: 'action' must be [T>=1, {ACTION_DIM}]; got shape {action.shape}")
  t = action.shape[0]
  out["action"] = action.astype(np.float32)
  state = np.asarray(ep["state"])
  if state.shape != (t, STATE_DIM):
    raise ValueError(f"episode {index}: 'state' must be [T={t}, {STATE_DIM}]; got shape {state.shape}")
  out["state"] = state.astype(np.float32)
  if ep.get("joint_state") is not None:
    js = np.asarray(ep["joint_state"])
    if js.shape != (t, JOINT_STATE_DIM):
      raise ValueError(f"episode {index}: 'joint_state' must be [T={t}, {JOINT_STATE_DIM}]; got shape {js.shape}")
    out["joint_state"] = js.astype(np.float32)
  if ep.get("action_noised") is not None:
    noised = np.asarray(ep["action_noised"])
    if noised.shape != (t,):
      raise ValueError(f"episode {index}: 'action_noised' must be [T={t}] bool; got shape {noised.shape}")
    out["action_noised"] = noised.astype(bool)
  hw = None if image_size is None else size_hw(image_size)
  for k in IMAGE_KEYS:
    im = np.asarray(ep[k])
    if im.dtype != np.uint8 or im.ndim != 4 or im.shape[0] != t or im.shape[-1] != 3:
      raise ValueError(f"episode {index}: '{k}' must be [T={t}, H, W, 3] uint8; got shape {im.shape} "
                       f"dtype {im.dtype}")
    if hw is not None and im.shape[1:3] != hw:
      raise ValueError(f"episode {index}: '{k}' is {im.shape[1]}x{im.shape[2]}; image_size says {hw[0]}x{hw[1]}")
    out[k] = im
  if not isinstance(ep["language_instruction"], str):
    raise TypeError(f"episode {index}: 'language_instruction' must be str; got "
                    f"{type(ep['language_instruction']).__name__}")
  return out
