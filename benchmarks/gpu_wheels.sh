#!/usr/bin/env bash
# The wheels the GPU table's geometry, trainer, loader and eval rows need beyond what a
# cluster's GPU node often holds (its own CUDA torch, numpy 2.x, h5py, click, pillow, tqdm;
# no bpy, no trimesh), downloaded here for CPython 3.11 on x86_64 Linux so they can be
# carried to a node that reaches no package index:
#
#   bash benchmarks/gpu_wheels.sh DIR            # on a machine with the index
#   rsync -a . DIR node:shapegen/                # the checkout and DIR
#   bash benchmarks/gpu.sh --no-install --wheels DIR        # on the node
#
# Only these, without their dependencies (--no-deps): the rows import nothing else of theirs.
# fcpw (25 MB, an optional faster distance backend), matplotlib (plots only) and bpy are
# left out. GPU_WHEELS_PYTHON_VERSION (default 3.11) picks another CPython.
#
# As downloaded they come to 66 MB, and every one is needed: the geometry and eval rows each
# import scipy (35 MB; libigl imports it too), scikit-image (14 MB, marching cubes) and libigl
# (14 MB). So benchmarks/slim_wheels.py then rewrites them without what no Python code loads
# at run time (static libraries, headers, docs, test suites, scikit-image's sample images):
# 47 MB. GPU_WHEELS_WHOLE=1 keeps them as downloaded.
set -euo pipefail
dir=${1:?usage: gpu_wheels.sh DIR}
mkdir -p "$dir"
py=${GPU_WHEELS_PYTHON_VERSION:-3.11}
pkgs=(trimesh scipy scikit-image lazy_loader packaging libigl manifold3d fast-simplification
      pykdtree tomli-w deflate)
python3 -m pip download -q --no-deps --only-binary=:all: --dest "$dir" \
  --python-version "$py" --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_24_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 "${pkgs[@]}"
[ "${GPU_WHEELS_WHOLE:-0}" = 1 ] || python3 "$(dirname "$0")/slim_wheels.py" "$dir"
total=$(du -cb "$dir"/*.whl | tail -1 | cut -f1)
ls -1 "$dir"/*.whl | sed 's|.*/|  |'
echo "gpu_wheels.sh: $(ls "$dir"/*.whl | wc -l) wheels, $(( total / 1000000 )) MB in $dir"
