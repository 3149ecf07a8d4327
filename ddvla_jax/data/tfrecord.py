"""TFRecord files without TensorFlow: the framing codec (masked CRC-32C) and random access.

A TFRecord file is a sequence of records framed as
`[u64 length][u32 masked crc32c(length)][data][u32 masked crc32c(data)]`
(little endian). `TFRecordSource` indexes the frames once by reading the
headers and seeking past the data, which gives the published (TFRecord)
datasets random access by episode.
"""
from __future__ import annotations

import os
import struct
import threading
from typing import Iterable, Sequence


def crc32c_py(data: bytes) -> int:
  """CRC-32C (Castagnoli), bitwise; the slow fallback when google-crc32c is not installed."""
  crc = 0xFFFFFFFF
  for byte in data:
    crc ^= byte
    for _ in range(8):
      crc = (crc >> 1) ^ (0x82F63B78 & -(crc & 1))
  return crc ^ 0xFFFFFFFF


def crc32c(data: bytes) -> int:
  """CRC-32C of `data`: google-crc32c when installed, else the bitwise fallback."""
  try:
    import google_crc32c
  except ImportError:
    return crc32c_py(data)
  return google_crc32c.value(bytes(data))


def masked_crc32c(data: bytes) -> int:
  """TFRecord's masked CRC-32C of `data` (rotate right by 15, add 0xa282ead8)."""
  crc = crc32c(data)
  return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def write_tfrecord(path: str, records: Iterable[bytes]) -> None:
  """Writes `records` as one TFRecord file: per record u64 length, masked CRC of it, data, masked CRC."""
  with open(path, "wb") as f:
    for rec in records:
      header = struct.pack("<Q", len(rec))
      f.write(header + struct.pack("<I", masked_crc32c(header)) + rec + struct.pack("<I", masked_crc32c(rec)))


class TFRecordSource:
  """Random access to the raw records of TFRecord shards via a scanned (file, offset, length) index."""

  def __init__(self, paths: Sequence[str], opener=None, verify_crc: bool = False):
    self._paths = [os.fspath(p) for p in paths]
    self._open = opener or (lambda p: open(p, "rb"))
    self._verify = verify_crc
    self._index = []
    for fi, path in enumerate(self._paths):
      with self._open(path) as f:
        pos = 0
        while True:
          head = f.read(12)
          if not head:
            break
          if len(head) < 12:
            raise IOError(f"truncated TFRecord header at byte {pos} of {path}")
          (n,) = struct.unpack("<Q", head[:8])
          self._index.append((fi, pos + 12, n))
          pos += 12 + n + 4
          f.seek(pos)
    self._local = threading.local()

  def __len__(self) -> int:
    return len(self._index)

  def _file(self, fi):
    handles = getattr(self._local, "handles", None)
    if handles is None:
      handles = self._local.handles = {}
    if fi not in handles:
      handles[fi] = self._open(self._paths[fi])
    return handles[fi]

  def __getitem__(self, i: int) -> bytes:
    fi, off, n = self._index[i]
    f = self._file(fi)
    f.seek(off)
    data = f.read(n + 4)
    if len(data) != n + 4:
      raise IOError(f"truncated TFRecord record {i} in {self._paths[fi]}")
    if self._verify and struct.unpack("<I", data[n:])[0] != masked_crc32c(data[:n]):
      raise IOError(f"CRC mismatch in TFRecord record {i} of {self._paths[fi]}")
    return data[:n]
