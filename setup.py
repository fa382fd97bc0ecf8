"""Build of the `procrustes._C` extension (C++ CPU kernels; CUDA kernels when building for CUDA).

Install with `pip install --no-build-isolation -e .` into an environment that already has
torch: the extension must be compiled against the torch it will run with.
"""
import glob
import os
import sys

from setuptools import setup

try:
    import torch  # noqa: F401
    from torch.utils import cpp_extension
except ImportError:  # pragma: no cover - exercised only by a misconfigured install
    sys.exit(
        "error: torch must be installed before building torch-procrustes. Install torch first, "
        "then run `pip install --no-build-isolation -e .`."
    )

HERE = os.path.dirname(os.path.abspath(__file__))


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


def cuda_wheel_include_dirs():
    """Headers of the CUDA libraries that pip's nvidia-* wheels install beside torch (cuBLAS,
    cuSPARSE...), which ATen's CUDA headers include but /usr/local/cuda may lack."""
    import site

    roots = [os.path.join(p, "nvidia") for p in site.getsitepackages() + [site.getusersitepackages()]]
    found = []
    for root in roots:
        found += sorted(glob.glob(os.path.join(root, "*", "include")))
    return found


def extension():
    sources = sorted(glob.glob("csrc/*.cpp") + glob.glob("csrc/cpu/*.cpp"))
    # -O3, not -O2: at -O2 gcc 12 spills the accumulators of the per-point loops and the
    # kernels ran 20-25% slower (docs/cpu.md). -g0 drops the debug info Python's CFLAGS add.
    # -fopenmp: torch's CPU wheels use the OpenMP backend, and at::parallel_for is an inline
    # `#pragma omp parallel` in the headers, so without it every launcher runs on one thread.
    cxx_flags = ["-O3", "-g0", "-DNDEBUG", "-fopenmp"]
    include_dirs = [os.path.join(HERE, "csrc"), eigen_include_dir()]
    cuda_sources = sorted(glob.glob("csrc/cuda/*.cu"))
    if wants_cuda() and cuda_sources:
        # 20012: Eigen's defaulted constructors carry __host__ __device__ annotations nvcc ignores.
        nvcc_flags = ["-O2", "-DNDEBUG", "--expt-relaxed-constexpr", "-diag-suppress", "20012"]
        return cpp_extension.CUDAExtension(
            "procrustes._C",
            sources + cuda_sources,
            include_dirs=include_dirs + cuda_wheel_include_dirs(),
            define_macros=[("PROCRUSTES_WITH_CUDA", "1")],
            extra_compile_args={"cxx": cxx_flags, "nvcc": nvcc_flags},
            extra_link_args=["-fopenmp"],
        )
    return cpp_extension.CppExtension(
        "procrustes._C",
        sources,
        include_dirs=include_dirs,
        extra_compile_args={"cxx": cxx_flags},
        extra_link_args=["-fopenmp"],
    )


setup(
    ext_modules=[extension()],
    cmdclass={"build_ext": cpp_extension.BuildExtension.with_options(use_ninja=True)},
)
