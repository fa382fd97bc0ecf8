// Portability macros for the header-only numerical core.
//
// Every routine in csrc/core is written once and compiled both by the host compiler (CPU
// launchers) and by nvcc (CUDA launchers), so the CPU test-suite exercises the exact math
// that runs on the GPU.
#pragma once

#if defined(__CUDACC__) || defined(__HIPCC__)
#define PROCRUSTES_HD __host__ __device__ __forceinline__
#else
// Forced: gcc -O2 declines to inline these small helpers inside the per-point loops, which
// made them several times slower (measured; docs/cpu.md).
#define PROCRUSTES_HD inline __attribute__((always_inline))
#endif

// Full unrolling of a loop over a compile-time dimension (D = 2 or 3), so that the small arrays
// it indexes stay in registers. gcc -O3 usually does so by itself; the pragma makes it a rule.
#if defined(__CUDACC__) || defined(__HIPCC__)
#define PROCRUSTES_UNROLL _Pragma("unroll")
#elif defined(__GNUC__) && !defined(__clang__)
#define PROCRUSTES_UNROLL _Pragma("GCC unroll 16")
#elif defined(__clang__)
#define PROCRUSTES_UNROLL _Pragma("unroll")
#else
#define PROCRUSTES_UNROLL
#endif

// Eigen's fixed-size types are usable in device code; tell it not to emit host-only asserts.
#ifndef EIGEN_NO_DEBUG
#define EIGEN_NO_DEBUG
#endif
#include <Eigen/Core>

namespace procrustes {
namespace core {

// All per-item math runs in double, whatever the storage dtype: a 3x3 problem is latency
// bound, so double costs almost nothing on a CPU, and it keeps float32 results within
// rounding of a float64 reference even for ill-conditioned covariances.
using Mat3 = Eigen::Matrix<double, 3, 3>;
using Vec3 = Eigen::Matrix<double, 3, 1>;

}  // namespace core
}  // namespace procrustes
