#!/usr/bin/env bash
# The prepared GPU check, for a machine with a CUDA GPU and its own CUDA torch (PYTHON, default
# python3): builds the extension with CUDA, runs the GPU tests and the GPU benchmark, writes
# benchmarks/results/gpu_*.md (and copies them to $OUT when set). Bounded to 8 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
export CUDA_HOME=${CUDA_HOME:-/usr/local/cuda} FORCE_CUDA=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export MAX_JOBS=${MAX_JOBS:-8} PROCRUSTES_REQUIRE_EXT=1
"$PY" -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name())"
timeout 240 "$PY" setup.py build_ext --inplace > /tmp/procrustes_gpu_build.log 2>&1 || { tail -50 /tmp/procrustes_gpu_build.log; exit 1; }
mkdir -p benchmarks/results
status=0
timeout 150 "$PY" -m pytest -q tests/test_cuda.py 2>&1 | tee benchmarks/results/gpu_tests.md || status=1
timeout 90 "$PY" benchmarks/gpu_benchmark.py --json benchmarks/results/gpu_benchmark.json || status=1
if [ -n "${OUT:-}" ]; then
  cp benchmarks/results/gpu_tests.md benchmarks/results/gpu_benchmark.md benchmarks/results/gpu_benchmark.json "$OUT"/ 2>/dev/null || true
fi
exit $status
