"""fileio.atomic_write: the one temp-file-and-rename writer (checkpoints meta, dataset caches, results)."""
import os

import numpy as np
import pytest

from ddvla_jax import fileio


@pytest.fixture
def umask_002():
  old = os.umask(0o002)
  yield 0o002
  os.umask(old)


@pytest.mark.parametrize("data", ["text é\n", b"\x00bytes", lambda f: np.save(f, np.arange(3))])
def test_atomic_write_gives_the_umask_mode_and_leaves_no_temp_file(tmp_path, umask_002, data):
  path = tmp_path / "sub" / "out.bin"
  fileio.atomic_write(str(path), data)
  assert os.stat(path).st_mode & 0o777 == 0o664  # 0666 & ~002, not mkstemp's 0600
  assert os.listdir(path.parent) == ["out.bin"]
  if isinstance(data, str):
    assert path.read_text(encoding="utf-8") == data
  elif isinstance(data, bytes):
    assert path.read_bytes() == data
  else:
    np.testing.assert_array_equal(np.load(path), np.arange(3))


def test_a_failed_write_keeps_the_old_file(tmp_path):
  path = tmp_path / "f.json"
  fileio.atomic_write(str(path), "old")

  def boom(f):
    f.write(b"partial")
    raise RuntimeError("killed mid-write")
  with pytest.raises(RuntimeError, match="mid-write"):
    fileio.atomic_write(str(path), boom)
  assert path.read_text() == "old" and os.listdir(tmp_path) == ["f.json"]
