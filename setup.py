"""Build of the `procrustes._C` extension: the C++ CPU kernels, plus the CUDA kernels when
building for CUDA, on the LibTorch stable ABI.

The extension uses only torch's stable C shim (csrc/ops/stable.h) and the limited Python API,
so one build (tagged cp310-abi3) loads unchanged in every torch from TORCH_TARGET_VERSION on
and every CPython from 3.10 on. It no longer has to be compiled against the torch it runs
with: `pip install .` builds it in an isolated environment with any torch >= 2.10 (see the
README on keeping that torch small); `pip install --no-build-isolation -e .` is the fast
developer build against the torch already installed.
"""
import glob
import os
import sys

from setuptools import setup

try:
    import torch  # noqa: F401
    from torch.utils import cpp_extension
except ImportError:  # pragma: no cover - only a build without isolation and without torch
    sys.exit(
        "error: building torch-procrustes needs torch. `pip install .` installs it into the build "
        "environment itself; with --no-build-isolation, install torch (>= 2.10) first."
    )

HERE = os.path.dirname(os.path.abspath(__file__))

# The oldest torch whose stable ABI the extension targets (major 2, minor 10). Raising it
# allows newer shim functions and drops support for older torch at run time: keep it equal
# to the torch lower bound in pyproject.toml.
TORCH_TARGET_VERSION = "0x020a000000000000"


def eigen_include_dir() -> str:
    candidates = [os.environ.get("EIGEN_INCLUDE_DIR"), "/usr/include/eigen3", "/usr/local/include/eigen3"]
    for path in candidates:
        if path and os.path.isfile(os.path.join(path, "Eigen", "Core")):
            return path
    sys.exit(
        "error: Eigen 3 headers not found (looked for Eigen/Core in "
        + ", ".join(p for p in candidates if p)
        + "). Install them with `sudo apt-get install libeigen3-dev` on Debian/Ubuntu, or set "
        "EIGEN_INCLUDE_DIR to the folder that contains Eigen/Core."
    )


def wants_cuda() -> bool:
    # The CPU torch wheel reports CUDA_HOME as None whatever the environment says, so this
    # fails safe to a CPU-only build there.
    if os.environ.get("FORCE_CUDA", "0") == "1":
        if cpp_extension.CUDA_HOME is None:
            sys.exit("error: FORCE_CUDA=1 but torch found no CUDA toolkit (set CUDA_HOME, use a CUDA torch).")
        return True
    return torch.cuda.is_available() and cpp_extension.CUDA_HOME is not None


def sources(pattern):
    # Relative paths: setuptools refuses absolute source paths in an sdist build.
    return sorted(glob.glob(pattern, recursive=True))


def extension():
    cpp_sources = sources("csrc/ops/*.cpp") + sources("csrc/ops/cpu/*.cpp")
    # -O3, not -O2: at -O2 gcc 12 spilled the accumulators of the per-point loops (docs/cpu.md).
    # -g0 drops the debug info Python's CFLAGS add. No -fopenmp: the launchers parallelise
    # through torch's own thread pool (torch::stable::parallel_for), not through inline OpenMP.
    # -fvisibility=hidden: the library exports PyInit__C alone, so header-only inline code
    # (torch's headeronly helpers live in namespace c10) never shows up as a dynamic symbol.
    common = [f"-DTORCH_TARGET_VERSION={TORCH_TARGET_VERSION}", "-DNDEBUG"]
    # -Wno-maybe-uninitialized: gcc 12 misreads std::optional<torch::stable::Tensor> moves.
    # -ffp-contract=off: no fused multiply-adds, on any target, so the SVD's lane vectors
    # (csrc/core/lanes.h) round exactly as its scalar code and a result never depends on the
    # item's neighbours. -Wno-psabi: gcc notes that passing the lane vectors by value has an
    # ABI that changed in gcc 4.6; they never cross a non-inlined call.
    cxx_flags = ["-O3", "-g0", "-fvisibility=hidden", "-ffp-contract=off", "-Wno-maybe-uninitialized",
                 "-Wno-psabi", *common]
    include_dirs = [os.path.join(HERE, "csrc"), eigen_include_dir()]
    cuda_sources = sources("csrc/ops/cuda/*.cu")
    if wants_cuda() and cuda_sources:
        # 20012: Eigen's defaulted constructors carry __host__ __device__ annotations nvcc ignores.
        nvcc_flags = ["-O2", *common, "-Xcompiler", "-fvisibility=hidden", "--expt-relaxed-constexpr",
                      "-diag-suppress", "20012"]
        return cpp_extension.CUDAExtension(
            "procrustes._C",
            cpp_sources + cuda_sources,
            include_dirs=include_dirs,
            # USE_CUDA exposes the CUDA part of the stable C shim (the current stream).
            define_macros=[("PROCRUSTES_WITH_CUDA", "1"), ("USE_CUDA", "1")],
            extra_compile_args={"cxx": cxx_flags, "nvcc": nvcc_flags},
            py_limited_api=True,
        )
    return cpp_extension.CppExtension(
        "procrustes._C",
        cpp_sources,
        include_dirs=include_dirs,
        extra_compile_args={"cxx": cxx_flags},
        py_limited_api=True,
    )


setup(
    ext_modules=[extension()],
    cmdclass={"build_ext": cpp_extension.BuildExtension.with_options(use_ninja=True)},
    options={"bdist_wheel": {"py_limited_api": "cp310"}},
)
