"""Training on a LIBERO RLDS dataset (e.g. OpenVLA's `libero_spatial_no_noops/1.0.0`).

    python -m ddvla_jax.train --config=configs/libero.py:openvla_7b --workdir=DIR \
        --config.model.init_from=/path/to/openvla-7b --config.data.rlds_dir=/path/libero_spatial_no_noops/1.0.0
    python -m ddvla_jax.train --config=configs/libero.py:small --workdir=DIR --config.data.rlds_dir=DIR

The part after ':' is PRESET[,OBJECTIVE] (configs/base.py). `data.render_size` is the
dataset's image side. To train on the built-in MJX suite instead use configs/mjx.py.
"""
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:  # loaded by path (--config=...): make `configs.base` importable from any cwd
  sys.path.insert(0, _ROOT)
from configs import base  # noqa: E402


def get_config(arg: str = "small"):
  c = base.get_config(arg, source="rlds")
  c.data.rlds_dir = ""               # required: the <dataset>/<version> directory
  return c
