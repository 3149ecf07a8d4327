"""Rewrites a wheel without the members an MJX GPU job never imports, so that the wheels and a compile
cache fit under the device's 64 MiB carry limit (benchmarks/gpu_wheels.sh; docs/gpu_recipe.md).

    python3 benchmarks/slim_wheel.py SRC.whl DST.whl PREFIX [PREFIX ...]

Every member whose path starts with a PREFIX (or ends with `_test.py`) is dropped, and so is its line
in the wheel's RECORD, so that pip installs the rest as a whole wheel. Prints the sizes before and after.
"""
from __future__ import annotations

import os
import sys
import zipfile


def slim(src: str, dst: str, prefixes) -> tuple[int, int]:
  """Copies `src` to `dst` without the dropped members; returns (members kept, members dropped)."""
  drop = lambda name: name.startswith(tuple(prefixes)) or name.endswith("_test.py")
  kept = dropped = 0
  with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
    for info in zin.infolist():
      if drop(info.filename):
        dropped += 1
        continue
      data = zin.read(info)
      if info.filename.endswith(".dist-info/RECORD"):
        lines = data.decode("utf-8").splitlines()
        data = ("\n".join(l for l in lines if not drop(l.split(",", 1)[0])) + "\n").encode("utf-8")
      zout.writestr(info, data)
      kept += 1
  return kept, dropped


if __name__ == "__main__":
  if len(sys.argv) < 4:
    sys.exit(__doc__)
  src, dst, *prefixes = sys.argv[1:]
  kept, dropped = slim(src, dst, prefixes)
  print(f"{os.path.basename(dst)}: {os.path.getsize(src) / 1e6:.1f} MB -> {os.path.getsize(dst) / 1e6:.1f} MB "
        f"({dropped} members dropped, {kept} kept)")
