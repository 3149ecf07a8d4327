"""A persistent XLA compilation cache for the command-line tools.

Every `train`, `eval`, `serve` and `diagnose` run compiles the same programs again (a `mini`
eval spends about 60 s of its start compiling the MJX reset and step on a 2-core CPU, a `small`
one over 100 s on a GPU; a resumed `small` run 76 s on its first step). With the cache on, a
second run of the same shapes loads them from disk instead.

Where: `$JAX_COMPILATION_CACHE_DIR` if set (jax reads it itself), else `$DDVLA_COMPILE_CACHE`,
else `~/.cache/ddvla_jax/xla`. `DDVLA_COMPILE_CACHE=off` turns it off. jax keys each entry on
the program, the compile options, the jax/XLA versions and the device, so a changed program
or another card compiles afresh; nothing is ever evicted (delete the directory to reclaim it).
"""
from __future__ import annotations

import os
from typing import Optional

DEFAULT_DIR = os.path.join("~", ".cache", "ddvla_jax", "xla")
OFF = ("", "0", "off", "false", "no")


def enable() -> Optional[str]:
  """Turns the cache on for this process (before the first compile); returns its directory,
  or None when it is off or cannot be created (the run then compiles as before)."""
  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return os.environ["JAX_COMPILATION_CACHE_DIR"]
  d = os.environ.get("DDVLA_COMPILE_CACHE", DEFAULT_DIR)
  if d.strip().lower() in OFF:
    return None
  return use(d)


def use(directory: str) -> Optional[str]:
  """Points jax's persistent cache at `directory` (created if missing); returns it, or None when
  it cannot be created (e.g. a read-only home: a cache is a speed-up, never a reason to fail)."""
  import jax
  d = os.path.expanduser(directory)
  try:
    os.makedirs(d, exist_ok=True)
  except OSError:
    return None
  jax.config.update("jax_compilation_cache_dir", d)
  return d


_HITS = []  # [count] once the listener is registered


def hits() -> int:
  """How many compiles of this process so far were loaded from the persistent cache (jax's
  '/jax/compilation_cache/cache_hits' event); read it before and after a compile to tell
  whether that program came from the cache. The first call registers the listener."""
  if not _HITS:
    from jax import monitoring
    _HITS.append(0)

    def listen(event, **_):
      if event == "/jax/compilation_cache/cache_hits":
        _HITS[0] += 1
    monitoring.register_event_listener(listen)
  return _HITS[0]
