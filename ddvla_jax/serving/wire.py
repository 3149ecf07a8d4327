"""msgpack with NumPy arrays, in the layout openpi-client speaks (no pickle, ever).

An array travels as a msgpack map with bytes keys:

    {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": "<f4", b"shape": [H, W, 3]}

and a NumPy scalar as {b"__npgeneric__": True, b"data": <python number>, b"dtype": "<i8"}.
Everything else is plain msgpack (str, bytes, int, float, bool, None, lists, maps).

Decoding is strict: only bool / int / uint / float dtypes are accepted (object,
void, complex and string dtypes are refused, so nothing can smuggle in
executable payloads), shapes must be lists of non-negative ints and the byte
count must match shape x itemsize exactly.
"""
from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

ALLOWED_KINDS = "biuf"  # bool, signed int, unsigned int, float
MAX_NDIM = 8


class WireError(ValueError):
  """A frame that is not valid msgpack-numpy, with the reason."""


def _dtype(spec: Any) -> np.dtype:
  if not isinstance(spec, (str, bytes)):
    raise WireError(f"array dtype must be a string like '<f4'; got {type(spec).__name__}")
  try:
    dt = np.dtype(spec.decode() if isinstance(spec, bytes) else spec)
  except TypeError as e:
    raise WireError(f"unknown array dtype {spec!r}") from e
  if dt.kind not in ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
    raise WireError(f"array dtype {dt.str!r} is not allowed (only bool, int, uint and float arrays)")
  return dt


def _decode_hook(obj: dict) -> Any:
  if b"__ndarray__" in obj:
    data, shape = obj.get(b"data"), obj.get(b"shape")
    dt = _dtype(obj.get(b"dtype"))
    if not isinstance(data, bytes):
      raise WireError("array 'data' must be bytes")
    if (not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
      raise WireError(f"array 'shape' must be a list of at most {MAX_NDIM} non-negative ints; got {shape!r:.80}")
    want = math.prod(shape) * dt.itemsize
    if len(data) != want:
      raise WireError(f"array of shape {tuple(shape)} {dt.str} needs {want} bytes; got {len(data)}")
    return np.frombuffer(data, dtype=dt).reshape(shape)
  if b"__npgeneric__" in obj:
    dt = _dtype(obj.get(b"dtype"))
    value = obj.get(b"data")
    if not isinstance(value, (bool, int, float)):
      raise WireError(f"scalar 'data' must be a number; got {type(value).__name__}")
    try:
      return dt.type(value)
    except (OverflowError, ValueError) as e:
      raise WireError(f"scalar {value!r} does not fit {dt.str}: {e}") from e
  return obj


def _encode_default(obj: Any) -> Any:
  if isinstance(obj, (np.ndarray, np.generic)):
    if obj.dtype.kind not in ALLOWED_KINDS:
      raise TypeError(f"cannot send a {obj.dtype} array (only bool, int, uint and float)")
    if isinstance(obj, np.generic):
      return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
            b"shape": list(obj.shape)}
  raise TypeError(f"cannot send a {type(obj).__name__} (msgpack-numpy carries numbers, str, bytes, "
                  "lists, maps and NumPy arrays)")


def packb(obj: Any) -> bytes:
  """Python/NumPy object -> msgpack bytes (arrays in the openpi layout)."""
  return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
  """msgpack bytes -> object; raises WireError naming what is wrong (never runs code)."""
  if not isinstance(data, (bytes, bytearray, memoryview)):
    raise WireError(f"expected bytes; got {type(data).__name__}")
  try:
    return msgpack.unpackb(data, object_hook=_decode_hook, raw=False, strict_map_key=True)
  except WireError:
    raise
  except Exception as e:  # msgpack raises ValueError subclasses, TypeError, StackError, ...
    raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from e
