"""`mujoco.mjx`, imported without its optional-backend chatter.

MJX tries to import the Warp backend at import time and prints "Failed to
import warp" (twice) to stdout when it is absent. This project uses only the
JAX backend, so those lines are noise to a user; anything else MJX prints is
passed through.
"""
import contextlib
import io
import sys

_buf = io.StringIO()
with contextlib.redirect_stdout(_buf):
  from mujoco import mjx  # noqa: E402
for _line in _buf.getvalue().splitlines():
  if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
    print(_line, file=sys.stdout)

__all__ = ["mjx"]
