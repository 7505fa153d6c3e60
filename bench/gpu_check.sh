#!/usr/bin/env bash
# Issue 20's GPU check, one command from a fresh checkout on a CUDA machine (< 8 min):
#   bash bench/gpu_check.sh [args of bench/gpu_check.py]
# Uses $PYTHON, else .venv/bin/python, else python3; that interpreter needs torch (CUDA
# build), gsplat and this repo's dependencies (`make setup` or `pip install -e '.[gpu]'`:
# a machine without network cannot install them, so bring a venv). Builds our CPU kernel
# on first use (~1 min) and gsplat JIT-compiles its CUDA kernels on first use (minutes):
# both are inside the 470 s limit below. Writes bench/results/gpu_check.json; exits 0 when
# gsplat and our kernel agree and both stages ran, 1 on a failure, 2 without CUDA (the
# CPU-side parts only ran).
set -u
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
if ! "$PY" -c "import torch, numpy, cv2, pycolmap, scipy" 2>/dev/null; then
  echo "gpu_check: $PY lacks torch/numpy/opencv/pycolmap/scipy: run 'make setup' (or set PYTHON)" >&2
  exit 1
fi
export OMP_WAIT_POLICY=PASSIVE PYTHONUNBUFFERED=1
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout 470 "$PY" bench/gpu_check.py "$@"
rc=$?
[ $rc -eq 124 ] && echo "gpu_check: timed out at 470 s; bench/results/gpu_check.json holds the parts that finished" >&2
exit $rc
