"""The serving contract: everything a trained network needs to act, typed, in `meta/policy.json`.

Training writes it once (train.py, next to the checkpoints); `Policy`, the MJX
and LIBERO evaluations and the server are built from it and the params alone,
never from the training config. Its parts:

  model             VLAConfig (network shapes, attention, prompt slots)
  action_tokenizer  the head's action codec (tokenizer.py): ActionTokenizer (action q01/q99, binary
                    gripper dims, bins), ContinuousActions (flow) or FastTokenizer (its BPE included);
                    its "kind" key says which (absent: the K-bin tokenizer)
  normalizer        Normalizer of the proprio input (the training pipeline's, mask included), or None
  decoder           DecoderSpec: which decoder (`diffusion` / `ar` / `flow`), the attention it decodes with,
                    and its DecodeConfig
  image             ImageSpec: model input side, eval center-crop scale, camera side trained on
  prompt_template   the OpenVLA-style template around the instruction

The text tokenizer stays in `meta/text_tokenizer/` (its own file formats).
A workdir written before this file existed has no `policy.json`; `load`
converts its `config.json`, `model_config.json`, `action_tokenizer.json` and
`norm_stats.json` (what the old loader read) and says so once.
"""
from __future__ import annotations

import dataclasses
import os
import sys
from typing import Any, Mapping, Optional

from ddvla_jax import decoding
from ddvla_jax.models import vla as vla_lib
from ddvla_jax.normalize import Normalizer
from ddvla_jax.tokenizer import ActionTokenizer, codec_from_dict

SPEC_FORMAT = 1
SPEC_FILE = "policy.json"
DECODERS = ("diffusion", "ar", "flow")
# The action heads: training objective -> (decoder kind, action codec kind). train_step.LOSSES holds
# their losses, policy.SAMPLERS the decoders, tokenizer.codec_from_dict the codecs.
HEADS = {"diffusion": ("diffusion", "bins"), "parallel": ("diffusion", "bins"), "ar": ("ar", "bins"),
         "fast": ("ar", "fast"), "flow": ("flow", "continuous")}


def decoder_for_objective(objective: str) -> str:
  """The decoder that serves a training objective (`diffusion` with T = 1 for parallel)."""
  if objective not in HEADS:
    raise ValueError(f"objective={objective!r} is not one of {tuple(HEADS)}")
  return HEADS[objective][0]


def codec_for_objective(objective: str) -> str:
  """The action codec kind a training objective's head uses (tokenizer.CODEC_KINDS)."""
  decoder_for_objective(objective)  # names an unknown objective
  return HEADS[objective][1]


@dataclasses.dataclass(frozen=True)
class DecoderSpec:
  """kind: `diffusion`, `ar` or `flow`; attention: the training attention (`full_bidirectional`
  decodes by full recompute); settings: `DecodeConfig` (ignored by `ar`; `flow` reads `steps`, the
  Euler steps)."""
  kind: str = "diffusion"
  attention: str = "prefix_causal_actions_bidirectional"
  settings: decoding.DecodeConfig = dataclasses.field(default_factory=decoding.DecodeConfig)

  def __post_init__(self):
    if self.kind not in DECODERS:
      raise ValueError(f"decoder={self.kind!r} is not one of {DECODERS}")

  def to_dict(self) -> dict:
    return {"kind": self.kind, "attention": self.attention, "settings": self.settings.to_dict()}

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "DecoderSpec":
    return cls(kind=d["kind"], attention=d["attention"], settings=decoding.DecodeConfig.from_dict(d["settings"]))


@dataclasses.dataclass(frozen=True)
class ImageSpec:
  """size: model input side (0 = no images); crop_scale: eval center crop (< 1 when trained with
  random crops); source_size: side of the camera images trained on (0 = unknown; MJX eval renders
  at it)."""
  size: int
  crop_scale: float = 1.0
  source_size: int = 0

  def __post_init__(self):
    if not 0.0 < float(self.crop_scale) <= 1.0:
      raise ValueError(f"image crop_scale must be in (0, 1]; got {self.crop_scale!r}")

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "ImageSpec":
    return cls(size=int(d["size"]), crop_scale=float(d["crop_scale"]), source_size=int(d["source_size"]))


@dataclasses.dataclass(frozen=True, eq=False)
class PolicySpec:
  """Equality is of the serialized form (the tokenizer holds arrays)."""
  model: vla_lib.VLAConfig
  action_tokenizer: Any  # an action codec: ActionTokenizer, ContinuousActions or fast.FastTokenizer
  normalizer: Optional[Normalizer]
  decoder: DecoderSpec
  image: ImageSpec
  prompt_template: Optional[str] = None

  def __post_init__(self):
    if self.image.size != self.model.image_size:
      raise ValueError(f"image.size={self.image.size} differs from the model's image_size={self.model.image_size}")
    fixed = self.action_tokenizer.model_fields()  # the action block the codec was made for
    wrong = sorted(k for k, v in fixed.items() if getattr(self.model, k) != v)
    if wrong:
      raise ValueError(f"the {self.action_tokenizer.kind!r} action tokenizer needs model {fixed}; the model has "
                       f"{ {k: getattr(self.model, k) for k in wrong} }")
    if self.normalizer is not None and self.model.proprio_dim and self.normalizer.dim != self.model.proprio_dim:
      raise ValueError(f"the proprio normalizer has {self.normalizer.dim} dims; the model takes "
                       f"{self.model.proprio_dim}")

  def __eq__(self, other) -> bool:
    return isinstance(other, PolicySpec) and self.to_dict() == other.to_dict()

  __hash__ = None

  # ------------------------------------------------------------ (de)serialize
  def to_dict(self) -> dict:
    return {"format": SPEC_FORMAT, "model": self.model.to_dict(),
            "action_tokenizer": self.action_tokenizer.to_dict(),
            "normalizer": None if self.normalizer is None else self.normalizer.to_dict(),
            "decoder": self.decoder.to_dict(), "image": self.image.to_dict(),
            "prompt_template": self.prompt_template}

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "PolicySpec":
    """Raises ValueError naming the part that does not parse."""
    if d.get("format") != SPEC_FORMAT:
      raise ValueError(f"format {d.get('format')!r} is not {SPEC_FORMAT} (written by another ddvla_jax version)")
    parts = {"model": vla_lib.VLAConfig.from_dict, "action_tokenizer": codec_from_dict,
             "normalizer": lambda x: None if x is None else Normalizer.from_dict(x),
             "decoder": DecoderSpec.from_dict, "image": ImageSpec.from_dict}
    out = {}
    for name, parse in parts.items():
      if name not in d:
        raise ValueError(f"lacks {name!r}")
      try:
        out[name] = parse(d[name])
      except (TypeError, ValueError, KeyError) as e:
        raise ValueError(f"{name!r} is not valid: {type(e).__name__}: {e}") from e
    return cls(prompt_template=d.get("prompt_template"), **out)

  # ------------------------------------------------------------ build
  @classmethod
  def from_training(cls, config: Mapping[str, Any], model: vla_lib.VLAConfig, action_tokenizer: Any,
                    stats: Optional[Mapping[str, Any]]) -> "PolicySpec":
    """From the training config (as a dict: train.py's, or an old workdir's meta/config.json),
    the model config, the action tokenizer and the dataset stats."""
    for key in ("decode", "data"):
      if key not in config:
        raise ValueError(f"the training config lacks the {key!r} section")
    data = config["data"]
    objective = config.get("objective", {}).get("objective", "diffusion")
    normalizer = None
    if model.proprio_dim and stats is not None and "proprio" in stats:
      normalizer = Normalizer.from_stats(stats["proprio"])
    return cls(model=model, action_tokenizer=action_tokenizer, normalizer=normalizer,
               decoder=DecoderSpec(kind=decoder_for_objective(objective), attention=model.attention,
                                   settings=decoding.DecodeConfig.from_dict(config["decode"])),
               image=ImageSpec(size=model.image_size,
                               crop_scale=float(data.get("crop_scale", 1.0)) if data.get("augment", False) else 1.0,
                               source_size=int(data.get("render_size", 0) or 0)),
               prompt_template=config.get("model", {}).get("prompt_template"))

  # ------------------------------------------------------------ workdirs
  @classmethod
  def load(cls, workdir: str) -> "PolicySpec":
    """`workdir/meta/policy.json`, or the documented conversion of an older workdir's meta files.
    Raises `checkpoints.CheckpointError` naming the file and the problem."""
    from ddvla_jax import checkpoints
    path = checkpoints.meta_path(workdir, SPEC_FILE)
    if os.path.exists(path):
      d = checkpoints.read_meta(workdir, SPEC_FILE)
      try:
        return cls.from_dict(d)
      except ValueError as e:
        raise checkpoints.CheckpointError(f"{path} is not a valid policy spec: {e}") from e
    return cls._from_legacy_meta(workdir)

  @classmethod
  def _from_legacy_meta(cls, workdir: str) -> "PolicySpec":
    from ddvla_jax import checkpoints
    cfg = checkpoints.read_meta(workdir, "config.json")  # a missing meta/ is named here
    parsed = {}
    for name, parse in (("model_config.json", vla_lib.VLAConfig.from_dict),
                        ("action_tokenizer.json", ActionTokenizer.from_dict)):
      try:
        parsed[name] = parse(checkpoints.read_meta(workdir, name))
      except (TypeError, ValueError, KeyError) as e:
        raise checkpoints.CheckpointError(f"{checkpoints.meta_path(workdir, name)} is not valid: {e}") from e
    stats = checkpoints.read_meta(workdir, "norm_stats.json")
    try:
      spec = cls.from_training(cfg, parsed["model_config.json"], parsed["action_tokenizer.json"], stats)
    except (TypeError, ValueError, KeyError) as e:
      raise checkpoints.CheckpointError(f"{checkpoints.meta_path(workdir, 'config.json')} cannot be converted "
                                        f"to a policy spec: {type(e).__name__}: {e}") from e
    print(f"note: {workdir} has no meta/{SPEC_FILE} (trained before the policy spec existed); built it from "
          f"meta/config.json, model_config.json, action_tokenizer.json and norm_stats.json", file=sys.stderr)
    return spec
