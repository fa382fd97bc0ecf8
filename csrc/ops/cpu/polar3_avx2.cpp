// The CPU's 3x3 polar factor (csrc/core/polar3.h) compiled for AVX2: groups of 16 matrices in
// lane vectors of four 4-double pieces (the launchers' blocks), and of 4 in one piece (GPA). It registers itself in core::polar3_kernels at load
// time where the CPU has AVX2; the baseline build (SSE2, any x86-64) is used everywhere else.
//
// Why a file of its own, with a pragma, and not a target attribute on one function: gcc
// optimises an inlined callee first in its own (baseline) context, where a 32-byte vector is
// not a register type, so the whole SVD went through the stack (2.3x slower than baseline,
// measured). Under the pragma every core function defined below it is compiled for AVX2 from
// the start. Only the core headers come after the pragma (Eigen and the standard headers are
// included first, for the baseline), and the core's helpers are always inlined, so no code
// compiled for AVX2 can be linked into baseline callers. -ffp-contract=off (setup.py) keeps
// FMA out, so the lanes round exactly as the baseline and GPU code (lanes.h).
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <utility>

#include "../../core/macros.h"
#include "cpu_features.h"

#if defined(__x86_64__) && defined(__SSE2__) && defined(__GNUC__) && !defined(__clang__)
#include <immintrin.h>

#pragma GCC push_options
#pragma GCC target("avx2")
#define PROCRUSTES_LANES_AVX 1
#include "../../core/polar3.h"

namespace procrustes {
namespace core {
namespace {

void polar3_lanes16_avx2(const Mat3* M, bool allow_reflection, Polar3* out) {
  polar3_lanes<16, 4>(M, allow_reflection, out);
}

void polar3_lanes4_avx2(const Mat3* M, bool allow_reflection, Polar3* out) {
  polar3_lanes<4, 4>(M, allow_reflection, out);
}

}  // namespace
}  // namespace core
}  // namespace procrustes
#pragma GCC pop_options

namespace procrustes {
namespace core {
namespace {

bool register_avx2_kernels() {
  if (!ops::cpu::avx2_allowed()) return false;
  polar3_kernels.lanes16 = &polar3_lanes16_avx2;
  polar3_kernels.lanes4 = &polar3_lanes4_avx2;
  return true;
}

const bool avx2_registered = register_avx2_kernels();

}  // namespace
}  // namespace core
}  // namespace procrustes
#endif
