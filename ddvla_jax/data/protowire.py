"""A minimal protobuf wire-format scanner for serialized `tf.train.Example` records.

Used to pull one step's encoded images out of an episode record without
parsing the whole proto (an episode record holds every step's JPEGs; a
training sample needs one step's two).
"""
from __future__ import annotations


def varint(buf, pos: int) -> tuple[int, int]:
  """(the base-128 varint at `buf[pos]`, the position after it)."""
  result = shift = 0
  while True:
    b = buf[pos]
    pos += 1
    result |= (b & 0x7F) << shift
    if not b & 0x80:
      return result, pos
    shift += 7


def scan_bytes_features(record, wanted: dict[str, int]) -> dict[str, bytes]:
  """Element `wanted[key]` of each BytesList feature `key` of a serialized tf.train.Example.

  Walks the protobuf wire format (Example.features=1 -> Features.feature=1 map entries
  {key=1, value=2} -> Feature.bytes_list=1 -> BytesList.value=1), skipping every other
  field by length, so one step's JPEG is found without parsing the whole episode.
  """
  buf = memoryview(record)
  out = {}

  def fields(lo, hi):  # yields (field number, start, end) of length-delimited fields in [lo, hi)
    pos = lo
    while pos < hi:
      tag, pos = varint(buf, pos)
      wire = tag & 7
      if wire == 2:
        n, pos = varint(buf, pos)
        yield tag >> 3, pos, pos + n
        pos += n
      elif wire == 0:
        _, pos = varint(buf, pos)
      elif wire == 5:
        pos += 4
      elif wire == 1:
        pos += 8
      else:
        raise ValueError(f"unexpected protobuf wire type {wire}")

  for fnum, lo, hi in fields(0, len(buf)):
    if fnum != 1:
      continue
    for enum_, elo, ehi in fields(lo, hi):  # map entries
      if enum_ != 1:
        continue
      key = value = None
      for f, a, b in fields(elo, ehi):
        if f == 1:
          key = bytes(buf[a:b]).decode()
        elif f == 2:
          value = (a, b)
      if key not in wanted or value is None:
        continue
      for f, a, b in fields(*value):  # Feature oneof: bytes_list = 1
        if f == 1:
          for j, (g, c, d) in enumerate(v for v in fields(a, b) if v[0] == 1):
            if j == wanted[key]:
              out[key] = bytes(buf[c:d])
              break
  missing = set(wanted) - set(out)
  if missing:
    raise KeyError(f"record lacks bytes elements {sorted((k, wanted[k]) for k in missing)}")
  return out
