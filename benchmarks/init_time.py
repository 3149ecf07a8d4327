"""Wall time of `train_step.create_train_state` (flax init + AdamW init, compile included) on
the host CPU (`host=True`, then copied to the shardings) and on the devices (`host=False`).

A fresh training run pays this before its first step; `small` (407 parameter leaves) spent
73-80 s on it on an H100 / H200 when it was built on the device (docs/gpu_recipe.md). Each mode
runs in its own process, so neither finds the other's compiled programs in memory; no
persistent compilation cache is used.

  python benchmarks/init_time.py --preset small --out /tmp/init_time.json     # on the GPU
  python benchmarks/init_time.py --preset tiny --modes host,device            # CPU smoke run
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def measure(preset: str, host: bool) -> dict:
  """One build in this process: seconds to a ready state, and its size."""
  import jax
  from ddvla_jax import sharding, train_step as ts
  from ddvla_jax.models import vla as vla_lib
  cfg = vla_lib.preset(preset)
  mesh = sharding.make_mesh(data=-1)
  t0 = time.perf_counter()
  state, _ = ts.create_train_state(cfg, ts.OptimizerConfig(), mesh, jax.random.key(0), host=host)
  jax.block_until_ready((state.params, state.opt_state))
  seconds = time.perf_counter() - t0
  leaves = jax.tree_util.tree_leaves(state.params)
  return dict(preset=preset, mode="host" if host else "device", seconds=round(seconds, 2),
              param_leaves=len(leaves), params=int(sum(x.size for x in leaves)),
              backend=jax.default_backend(), device_kind=jax.devices()[0].device_kind)


def main(argv=None) -> list:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--preset", default="small")
  ap.add_argument("--modes", default="host,device", help="comma list of host, device")
  ap.add_argument("--out", default=None, help="JSON file of the rows")
  ap.add_argument("--one", choices=("host", "device"), help=argparse.SUPPRESS)  # the child process
  args = ap.parse_args(argv)
  if args.one:
    print(json.dumps(measure(args.preset, args.one == "host")), flush=True)
    return []
  from ddvla_jax import benchmarking as bench, hardware
  report = dict(benchmark="init_time", **hardware.device_info(), preset=args.preset, rows=[])
  rows = report["rows"]
  for mode in args.modes.split(","):
    if mode not in ("host", "device"):
      raise SystemExit(f"error: unknown mode {mode!r}; use host and/or device")
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--preset", args.preset, "--one", mode],
                         capture_output=True, text=True, cwd=_ROOT)
    if out.returncode != 0:
      raise SystemExit(f"error: the {mode} build failed:\n{out.stderr[-2000:]}")
    rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(json.dumps(rows[-1]), flush=True)
    bench.write_report(report, args.out)  # after every row: a run cut short keeps what it measured
  return rows


if __name__ == "__main__":
  main()
