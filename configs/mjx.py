"""Training on the built-in MJX suite: scripted-expert demos, generated once and cached as RLDS.

    python -m ddvla_jax.train --config=configs/mjx.py --workdir=DIR          # small, GPU
    python -m ddvla_jax.train --config=configs/mjx.py:mini --workdir=DIR     # the laptop recipe (docs/laptop.md)
    python -m ddvla_jax.train --config=configs/mjx.py:tiny --workdir=DIR     # CPU smoke run

The part after ':' is PRESET[,OBJECTIVE] (configs/base.py), e.g. `configs/mjx.py:small,ar`.
For a LIBERO RLDS dataset use configs/libero.py.
"""
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # loaded by path (--config=...): make `configs.base` importable from any cwd
  sys.path.insert(0, _ROOT)
from configs import base  # noqa: E402


def get_config(arg: str = "small"):
  c = base.get_config(arg, source="mjx")
  c.data.suite = "spatial"           # one suite, a comma list, or "all" (joint training on the four)
  c.data.episodes_per_task = 50
  c.data.cache_dir = ""              # default ~/.cache/ddvla_jax/mjx_demos
  c.data.in_memory = False           # demos kept in host memory instead of an RLDS cache
  c.data.demo_seed = 1               # demo init states (seed 0 = the evaluation tables)
  c.data.action_noise = 0.0          # DART: std of noise on the expert's executed arm actions (labels clean);
                                     # i.i.d. noise measured to ruin a chunked token policy (docs/mjx_envs.md)
  c.data.noise_burst = 0             # 0: that noise at every step; L > 0: pushes of L steps, the labels a push
                                     # makes unforeseeable dropped from the loss (needs data.in_memory=True)
  if c.model.preset == "tiny":
    c.data.episodes_per_task = 2
  return c
