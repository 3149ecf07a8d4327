#!/usr/bin/env bash
# The slim wheel set for MJX jobs on the GPU machine: links the wheels an MJX train/eval job
# imports from .whl/ (fetched by `bash ../shared/device/wheels.sh`) into .whl_mjx/, leaving out
# tensorflow-datasets, array-record, tensorflow-metadata and pyopengl (~19 MB). In-memory MJX
# demos never read RLDS and the JAX renderer needs no OpenGL, and the space they free under the
# 64 MiB carry limit holds a compilation cache (jaxcache_carry/, benchmarks/gpu_suite.sh).
# Checked on CPU by running benchmarks/mjx_train_eval.sh with those packages made unimportable.
#
#   bash benchmarks/gpu_wheels.sh   # then carry [".whl_mjx", "jaxcache_carry"] and set WHEELS=.whl_mjx
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
keep=(mujoco mujoco_mjx brax ml_collections jaxopt trimesh tensorboardx glfw websockets imageio
      immutabledict simple_parsing dm_tree)
rm -rf .whl_mjx && mkdir .whl_mjx
for name in "${keep[@]}"; do
  found=(.whl/"$name"-*.whl)
  [ -e "${found[0]}" ] || { echo "missing .whl/$name-*.whl: run bash ../shared/device/wheels.sh first" >&2; exit 1; }
  ln -f "${found[@]}" .whl_mjx/
done
du -sh .whl_mjx
