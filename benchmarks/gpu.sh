#!/usr/bin/env bash
# One GPU machine, one table (issue 14): Cycles views/s (Basic, LRBg; OPTIX then CUDA), the
# geometry stage's objects/s on every CPU core, trainer steps/s and samples/s (batch 128,
# 2,048 points, real shards; AMP on then off), one data-loader worker's samples/s beside
# what a step consumes, eval seconds per object at 64 and 256 cells. The rows are described
# in benchmarks/gpu_table.py.
#
#   bash benchmarks/gpu.sh                    # from a fresh clone: make install, then the table
#   GPU_BENCH_TINY=1 bash benchmarks/gpu.sh   # tiny sizes on any machine (how it is tested
#                                             # on the CPU); figures then mean nothing
#   bash benchmarks/gpu.sh --no-install [--wheels DIR]   # offline: no make install, no pip
#                                             # from an index; runs with $PYTHON (default
#                                             # python3: its own CUDA torch, numpy 2.x) and
#                                             # installs the wheels in DIR (made elsewhere by
#                                             # benchmarks/gpu_wheels.sh DIR) into a folder
#                                             # of its own, never into that Python
# A section whose packages are missing is skipped with one line (Cycles without bpy); without
# Cycles the trainer, loader and eval rows run on synthetic shards. A machine with no .venv
# whose index cannot be reached is run as --no-install.
#
# Target: under 8 minutes on one H100 or H200 (the table is cut at GPU_BENCH_TIMEOUT
# seconds, default 450, after the install). On a GPU machine whose .venv torch has no CUDA
# (requirements.lock pins a CPU build), the CUDA build of the same version is installed into
# .venv from TORCH_CUDA_INDEX first; if that fails the trainer rows run on the CPU and say so.
set -uo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
log=$(mktemp)
offline=0 wheels="" args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --no-install) offline=1 ;;
    --wheels) wheels="$2"; shift ;;
    *) args+=("$1") ;;
  esac
  shift
done
if [ $offline = 0 ] && [ ! -x .venv/bin/python ] && ! timeout 20 python3 -m pip download \
     --no-deps -q -d "$(mktemp -d)" --retries 0 --timeout 10 click >/dev/null 2>&1; then
  echo "gpu.sh: no .venv and no package index reachable: running as --no-install"
  offline=1
fi
if [ $offline = 1 ]; then
  PY=${PYTHON:-python3}
  echo "gpu.sh: offline: $($PY -c 'import sys, numpy; print(sys.executable, "numpy", numpy.__version__)' 2>&1)"
  if [ -n "$wheels" ]; then
    site=${GPU_BENCH_SITE:-$(pwd)/.gpu_site}
    # only the wheels given, none from an index; into a folder of their own (the Python's
    # own packages, its CUDA torch and numpy included, stay as they are)
    if ! $PY -m pip install -q --no-index --no-deps --target "$site" "$wheels"/*.whl >"$log" 2>&1; then
      echo "gpu.sh: installing the wheels of $wheels failed:"; tail -5 "$log"
    fi
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
  fi
  export PYTHONPATH="$(pwd)${PYTHONPATH:+:$PYTHONPATH}"
else
  if ! make install >"$log" 2>&1; then
    echo "gpu.sh: make install failed (it needs the package index, or a .venv made beforehand"
    echo "        from requirements.lock on a machine like this one; offline: --no-install):"
    tail -20 "$log"; exit 1
  fi
  echo "gpu.sh: installed in $(( $(date +%s) - t0 )) s"
  PY=.venv/bin/python
fi
if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L 2>/dev/null | grep -q '^GPU '; then
  nvidia-smi -L
  if [ $offline = 0 ] && ! $PY -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    ver=$($PY -c 'import torch; print(torch.__version__.split("+")[0])')
    idx=${TORCH_CUDA_INDEX:-https://download.pytorch.org/whl/cu124}
    echo "gpu.sh: torch $ver in .venv has no CUDA; installing its CUDA build from $idx"
    # a machine that reaches no index fails here in seconds, not after pip's default retries
    $PY -m pip install -q --retries 1 --timeout 15 "torch==$ver" --index-url "$idx" >"$log" 2>&1 \
      || { echo "gpu.sh: could not install a CUDA torch (trainer rows on the CPU):"; tail -3 "$log"; }
  fi
else
  echo "gpu.sh: no NVIDIA GPU found: every row runs on the CPU"
fi
rm -f "$log"
t1=$(date +%s)
timeout --signal=INT --kill-after=20 "${GPU_BENCH_TIMEOUT:-450}" $PY benchmarks/gpu_table.py ${args[@]+"${args[@]}"}
rc=$?
[ $rc -eq 124 ] && echo "gpu.sh: the table ran past ${GPU_BENCH_TIMEOUT:-450} s and was cut"
echo "gpu.sh: table $(( $(date +%s) - t1 )) s, total $(( $(date +%s) - t0 )) s"
exit $rc
