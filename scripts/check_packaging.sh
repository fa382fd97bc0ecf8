#!/usr/bin/env bash
# Packaging check (run by .ci/run): the standard ways a user installs torch-procrustes.
#
# 1. `python -m build` with build isolation: an sdist, and from that sdist a wheel. Build
#    isolation installs torch into the build environment; PIP_CONSTRAINT pins it to the small
#    CPU wheel on this machine (scripts/build-constraints.txt) so no multi-GB CUDA torch is
#    fetched. The sdist must hold the C++ sources, the wheel the extension, configs and data.
# 2. The wheel goes into two fresh venvs: one with torch 2.13.0 (CPU) and one with torch
#    2.14.1 (the local cu130 build, borrowed from the CUDA compile check's cached venv; its
#    CPU kernels run without a GPU). The same .so must load in both: the stable ABI.
# 3. In each, the library tests run from outside the source tree with the extension required,
#    and `nrsfm train` runs from a temporary folder on a bundled config.
# About 6-8 minutes here; bounded by .ci/run's timeout.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
TOOLS_VENV=${VENV:-.venv}
CUDA_VENV=${CUDA_VENV:-$HOME/.cache/procrustes/venv-cuda}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
step() { echo "check_packaging: [$(date +%T)] $*"; }

step "building sdist and wheel (isolated)"
"$TOOLS_VENV/bin/python" -m pip install -q build
start=$(date +%s)
PIP_CONSTRAINT="$ROOT/scripts/build-constraints.txt" MAX_JOBS=2 \
  "$TOOLS_VENV/bin/python" -m build --outdir "$work/dist" . > "$work/build.log" 2>&1 || { tail -40 "$work/build.log"; exit 1; }
step "isolated sdist + wheel build took $(( $(date +%s) - start )) s"
sdist=$(ls "$work"/dist/*.tar.gz)
wheel=$(ls "$work"/dist/*.whl)
step "built $(basename "$sdist") ($(du -k "$sdist" | cut -f1) KiB), $(basename "$wheel") ($(du -k "$wheel" | cut -f1) KiB)"
case "$(basename "$wheel")" in
  *-cp310-abi3-*.whl) ;;
  *) echo "check_packaging: the wheel is not tagged cp310-abi3" >&2; exit 1 ;;
esac
"$PY" - "$sdist" "$wheel" <<'PYCHECK'
import sys, tarfile, zipfile
sdist, wheel = sys.argv[1:]
s_names = tarfile.open(sdist).getnames()
w_names = zipfile.ZipFile(wheel).namelist()
def need(names, suffixes, where):
    missing = [x for x in suffixes if not any(n.endswith(x) for n in names)]
    assert not missing, f"{where} lacks {missing}"
need(s_names, ["csrc/core/layout.h", "csrc/ops/checks.h", "csrc/ops/cpu/kabsch.cpp", "csrc/ops/cuda/gpa.cu",
               "LICENSE", "setup.py", "pyproject.toml", "tests/test_kabsch.py",
               "nrsfm_models/configs/akhter.json", "nrsfm_models/bundled/npz/akhter_drink.npz"], "sdist")
need(w_names, ["procrustes/_C.abi3.so", "nrsfm_models/configs/akhter.json", "nrsfm_models/bundled/README.md",
               "nrsfm_models/bundled/npz/akhter_drink.npz", "nrsfm_models/bundled/akhter2008/drink.mat",
               "nrsfm_models/bundled/cmu_mocap_bvh/scaled_131_01.bvh", "licenses/LICENSE"], "wheel")
print(f"check_packaging: sdist {len(s_names)} files, wheel {len(w_names)} files: contents ok")
PYCHECK
unzip -q -o "$wheel" 'procrustes/_C.abi3.so' -d "$work/so"
if nm -DC --undefined-only "$work/so/procrustes/_C.abi3.so" | grep -E "at::|c10::|torch::"; then
  echo "check_packaging: the extension imports C++ symbols of libtorch: not ABI-stable" >&2; exit 1
fi
step "the extension imports no at::/c10::/torch:: symbol"

mkdir -p "$work/run"
cp -r tests "$work/run/tests"  # outside the source tree: nothing of the checkout on sys.path
cp -r docs "$work/run/docs"    # test_gpa_modes.py checks docs/gpa.md's table against the registry
LIBRARY_TESTS=(test_special_procrustes.py test_kabsch.py test_gpa.py test_prn.py test_degenerate.py
               test_ops_generic.py test_layout.py test_backend.py test_op_registration.py test_abi.py
               test_precision.py test_gpa_modes.py test_any_dimension.py test_kabsch2d_op.py
               test_special_procrustes2d_op.py test_gpa_step_2d.py test_gpa_implicit_2d_op.py
               test_align_vectors.py test_quaternion.py)

check_venv() {  # name, then the commands that put torch into the venv
  local name=$1 venv="$work/venv-$1"; shift
  step "$name: fresh venv"
  "$PY" -m venv "$venv"
  "$@" "$venv"
  "$venv/bin/python" -m pip install -q "$wheel" pytest hypothesis scipy matplotlib
  (cd "$work/run" && PROCRUSTES_REQUIRE_EXT=1 "$venv/bin/python" -c "
import torch, procrustes
assert procrustes.backend() == 'cpp', procrustes.extension_error()
assert '/site-packages/procrustes/' in procrustes.__file__, procrustes.__file__
print('check_packaging: $name: torch', torch.__version__, 'procrustes', procrustes.__file__, 'backend cpp')")
  (cd "$work/run" && PROCRUSTES_REQUIRE_EXT=1 timeout 900 "$venv/bin/python" -m pytest -q -p no:cacheprovider \
     "${LIBRARY_TESTS[@]/#/tests/}" 2>&1 | tail -3)
  (cd "$work/run" && PROCRUSTES_REQUIRE_EXT=1 "$venv/bin/nrsfm" train --config akhter --quiet \
     --set steps=2 --set plots=false --set out_dir="$work/run/nrsfm-$name" > "$work/nrsfm-$name.log" 2>&1) \
     || { cat "$work/nrsfm-$name.log"; exit 1; }
  step "$name: nrsfm train from a temporary folder ok"
}

torch_cpu() { "$1/bin/python" -m pip install -q torch==2.13.0; }
torch_cuda_build() {
  # The 5.5 GB cu130 torch is installed once (scripts/check_cuda_build.sh) and borrowed here.
  test -x "$CUDA_VENV/bin/python" || { "$PY" -m venv "$CUDA_VENV"; "$CUDA_VENV/bin/python" -m pip install -q torch==2.14.1; }
  "$CUDA_VENV/bin/python" -c "import torch" 2>/dev/null || "$CUDA_VENV/bin/python" -m pip install -q torch==2.14.1
  local site; site=$("$CUDA_VENV/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
  echo "$site" > "$("$1/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/cuda-torch.pth"
}

check_venv torch-2.13.0-cpu torch_cpu
check_venv torch-2.14.1-cu130 torch_cuda_build
step "done: one wheel, two torch versions, extension loaded and tests passed in both"
