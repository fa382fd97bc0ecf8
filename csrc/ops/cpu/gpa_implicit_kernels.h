// The CPU builds of core::gpa_implicit_sequence (csrc/core/gpa_implicit.h): the launcher's
// own (the SSE2 baseline, any x86-64) and an AVX2 one that gpa_implicit_avx2.cpp registers here
// at load time where the CPU has AVX2 and PROCRUSTES_CPU_SIMD is not "sse2". The core's types
// are only declared here, so that the AVX2 file can include the core itself after its pragma.
#pragma once

#include <cstdint>

namespace procrustes {
namespace core {
template <typename T>
struct ImplicitInputs;
struct ImplicitScratch;
}  // namespace core

namespace ops {
namespace cpu {

template <typename T>
using ImplicitSequenceFn = int (*)(const core::ImplicitInputs<T>&, int64_t, int64_t, bool, int,
                                   const core::ImplicitScratch&, T*);

// core::gpa_implicit2d_sequence (csrc/core/gpa_implicit2d.h), which has no `solve`.
template <typename T>
using Implicit2dSequenceFn = int (*)(const core::ImplicitInputs<T>&, int64_t, int64_t, bool,
                                     const core::ImplicitScratch&, T*);

struct ImplicitSequenceKernels {
  ImplicitSequenceFn<float> f32 = nullptr;
  ImplicitSequenceFn<double> f64 = nullptr;
  Implicit2dSequenceFn<float> f32_2d = nullptr;
  Implicit2dSequenceFn<double> f64_2d = nullptr;
};

inline ImplicitSequenceKernels implicit_avx2_kernels;

template <typename T>
ImplicitSequenceFn<T> implicit_avx2_kernel() {
  if constexpr (sizeof(T) == sizeof(float)) return implicit_avx2_kernels.f32;
  else return implicit_avx2_kernels.f64;
}

template <typename T>
Implicit2dSequenceFn<T> implicit2d_avx2_kernel() {
  if constexpr (sizeof(T) == sizeof(float)) return implicit_avx2_kernels.f32_2d;
  else return implicit_avx2_kernels.f64_2d;
}

}  // namespace cpu
}  // namespace ops
}  // namespace procrustes
