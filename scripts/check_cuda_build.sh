#!/usr/bin/env bash
# Compile check of the CUDA build on a machine without a GPU (run by .ci/run after the tests).
#
# 1. a separate venv with torch==2.14.1, whose cu130 build lies on this machine's disk (CUDA_VENV,
#    default ~/.cache/procrustes/venv-cuda: 5.5 GB, so it is shared by every clone and CI run);
# 2. builds the extension with FORCE_CUDA=1 into a temporary folder (the tree's CPU build is
#    left alone);
# 3. imports it from a copy of the package and asserts that every op has a CUDA kernel.
# Takes about 2-3 minutes here (most of it the ~60 s nvcc/g++ build and the venv's first install).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${CUDA_VENV:-$HOME/.cache/procrustes/venv-cuda}
export CUDA_HOME=${CUDA_HOME:-/usr/local/cuda}
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export FORCE_CUDA=1 MAX_JOBS=${MAX_JOBS:-2}
if [ ! -x "$CUDA_HOME/bin/nvcc" ]; then
  echo "check_cuda_build: no nvcc at $CUDA_HOME/bin/nvcc" >&2
  exit 1
fi
test -x "$VENV/bin/python" || { mkdir -p "$(dirname "$VENV")"; python3 -m venv "$VENV"; }
"$VENV/bin/python" -c "import torch" 2>/dev/null || "$VENV/bin/python" -m pip install -q "${CUDA_TORCH_SPEC:-torch==2.14.1}"
"$VENV/bin/python" -m pip install -q numpy setuptools wheel ninja
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$VENV/bin/python" setup.py build_ext --build-lib "$work/lib" --build-temp "$work/temp" > "$work/build.log" 2>&1 || { cat "$work/build.log"; exit 1; }
grep -q "nvcc" "$work/build.log" || { echo "check_cuda_build: the build compiled no CUDA source" >&2; cat "$work/build.log"; exit 1; }
# The stable ABI promise: nothing imported from libtorch's C++ API.
if nm -DC --undefined-only "$work"/lib/procrustes/_C*.so | grep -E "at::|c10::|torch::"; then
  echo "check_cuda_build: the CUDA build imports C++ symbols of libtorch (see above): not ABI-stable" >&2
  exit 1
fi
mkdir -p "$work/site"
cp -r procrustes "$work/site/"
rm -f "$work"/site/procrustes/_C*.so
cp "$work"/lib/procrustes/_C*.so "$work/site/procrustes/"
venv_python="$(cd "$VENV/bin" && pwd)/python"  # absolute, not resolved: the venv is the symlink
cd "$work"  # so that the tree's own procrustes/ (the CPU build) is not the one imported
PROCRUSTES_REQUIRE_EXT=1 PYTHONPATH="$work/site" "$venv_python" - <<'PY'
import torch
import procrustes
from procrustes import _library

assert procrustes.backend() == "cpp", procrustes.extension_error()
missing = [key for key, source in _library.kernel_sources().items() if source != "cpp"]
assert not missing, f"ops without a compiled kernel: {missing}"
print(f"check_cuda_build: torch {torch.__version__}: compiled CPU and CUDA kernels for "
      f"{len(_library.SCHEMAS)} ops: {', '.join(_library.SCHEMAS)}")
PY
