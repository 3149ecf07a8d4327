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
  case $name in
    # MuJoCo's viewer, studio, filament renderer, headers and test data (26.7 -> 8.5 MB) and MJX's test
    # models (7.3 -> 0.7 MB) are never imported by a job: rewritten without them (benchmarks/slim_wheel.py),
    # so that a compile cache fits beside the wheels. Checked on CPU with benchmarks/mjx_train_eval.sh
    # (tiny, demos + train + eval + video) on these wheels alone.
    mujoco) python3 benchmarks/slim_wheel.py "${found[0]}" ".whl_mjx/$(basename "${found[0]}")" mujoco/experimental/ \
              mujoco/_render_filament mujoco/include/ mujoco/testdata/ mujoco/usd/ mujoco/sysid/ ;;
    mujoco_mjx) python3 benchmarks/slim_wheel.py "${found[0]}" ".whl_mjx/$(basename "${found[0]}")" mujoco/mjx/test_data/ ;;
    *) ln -f "${found[@]}" .whl_mjx/ ;;
  esac
done
du -sh .whl_mjx
