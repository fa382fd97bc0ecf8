// csrc/core/gpa_implicit.h compiled for AVX2: its matrix updates and dot products are loops
// over independent entries that gcc vectorises four doubles wide here (two in the baseline).
// Registered in implicit_avx2_kernels at load time where the CPU has AVX2.
//
// Built as csrc/ops/cpu/polar3_avx2.cpp is, for the reasons given there: a file of its own
// under a pragma, Eigen and the standard headers included before it (for the baseline), the
// core after it, and the core's helpers always inlined, so that no AVX2 code is linked into
// baseline callers. -ffp-contract=off (setup.py) keeps FMA out and no loop is reassociated, so
// every entry rounds exactly as in the baseline build.
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>

#include "../../core/macros.h"
#include "gpa_implicit_kernels.h"

#if defined(__x86_64__) && defined(__SSE2__) && defined(__GNUC__) && !defined(__clang__)

#pragma GCC push_options
#pragma GCC target("avx2")
#include "../../core/gpa_implicit.h"
#include "../../core/gpa_implicit2d.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

template <typename T>
int implicit_sequence_avx2(const core::ImplicitInputs<T>& in, int64_t F, int64_t P, bool center, int solve,
                           const core::ImplicitScratch& s, T* grad_S) {
  return core::gpa_implicit_sequence(in, F, P, center, solve, s, grad_S);
}

template <typename T>
int implicit2d_sequence_avx2(const core::ImplicitInputs<T>& in, int64_t F, int64_t P, bool center,
                             const core::ImplicitScratch& s, T* grad_S) {
  return core::gpa_implicit2d_sequence(in, F, P, center, s, grad_S);
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes
#pragma GCC pop_options

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

bool register_implicit_avx2() {
  const char* env = std::getenv("PROCRUSTES_CPU_SIMD");
  if (env != nullptr && std::strcmp(env, "sse2") == 0) return false;
  __builtin_cpu_init();
  if (!__builtin_cpu_supports("avx2")) return false;
  implicit_avx2_kernels.f32 = &implicit_sequence_avx2<float>;
  implicit_avx2_kernels.f64 = &implicit_sequence_avx2<double>;
  implicit_avx2_kernels.f32_2d = &implicit2d_sequence_avx2<float>;
  implicit_avx2_kernels.f64_2d = &implicit2d_sequence_avx2<double>;
  return true;
}

const bool implicit_avx2_registered = register_implicit_avx2();

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes
#endif
