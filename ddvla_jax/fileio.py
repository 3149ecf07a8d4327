"""Crash-safe file writes: the one place that writes a file through a temp file and a rename,
and the one inter-process lock (`exclusive`) for a cache that several runs on a machine share.

A reader (or a restart after a kill) sees either the old file or the new
one, never a torn write. The temp file is made by `tempfile.mkstemp`, which
creates it 0600; it is chmod-ed to what a plain `open()` would have given
(0644 under umask 022) before the rename, so shared workdirs, dataset
caches and benchmark results stay readable by others.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from typing import BinaryIO, Callable, Iterator, Union

Data = Union[str, bytes, Callable[[BinaryIO], object]]


def umask() -> int:
  """The process umask.

  os.umask can only be read by setting it (restored at once); the swap is
  process-wide, so callers write before worker threads that create files
  exist (as training does: meta/ and caches are written at startup).
  """
  mask = os.umask(0o022)
  os.umask(mask)
  return mask


def normal_mode(path: str) -> None:
  """chmod `path` to what open()/mkdir() would have given it (mkstemp/mkdtemp use 0600/0700)."""
  os.chmod(path, (0o777 if os.path.isdir(path) else 0o666) & ~umask())


def atomic_write(path: str, data: Data) -> None:
  """Writes `data` to `path` through a temp file beside it and `os.replace`.

  `data`: text (written UTF-8), bytes, or a callable `write(f)` given the
  open binary temp file (e.g. `lambda f: np.savez(f, **arrays)`). Parent
  directories are created; the file is fsync-ed before the rename and gets
  the umask's normal mode. On any error the temp file is removed and the old
  `path` (if any) is left as it was.
  """
  d = os.path.dirname(os.path.abspath(path))
  os.makedirs(d, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-" + os.path.basename(path))
  try:
    with os.fdopen(fd, "wb") as f:
      if callable(data):
        data(f)
      else:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
      f.flush()
      os.fsync(f.fileno())
    normal_mode(tmp)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


@contextlib.contextmanager
def exclusive(path: str) -> Iterator[None]:
  """Holds an exclusive lock on the file `path` (made if absent) for the block's duration.

  For a cache that two runs on one machine may fill at once (e.g. two training seeds started
  together on one GPU): the second waits for the first, then finds the cache made. `flock`
  locks belong to the open file, so two threads of one process exclude each other too, and
  the kernel drops the lock when its holder dies (a killed run leaves no stale lock).
  """
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "a") as f:
    fcntl.flock(f.fileno(), fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(f.fileno(), fcntl.LOCK_UN)
