"""One home for the dict round trip of the frozen config dataclasses.

LlamaConfig, ViTConfig, DecodeConfig and VLAConfig are saved as JSON with a
checkpoint and read back by `from_dict`; a key the class does not know (a
typo, or a checkpoint from a newer version) must fail naming the key rather
than vanish or surface as a TypeError from the constructor.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping


def check_keys(cls: type, d: Mapping[str, Any]) -> None:
  """Raises ValueError naming the keys of `d` that are not fields of dataclass `cls`."""
  known = {f.name for f in dataclasses.fields(cls)}
  unknown = sorted(set(d) - known)
  if unknown:
    raise ValueError(f"{cls.__name__}.from_dict: unknown keys {unknown}; expected a subset of "
                     f"{sorted(known)}")
