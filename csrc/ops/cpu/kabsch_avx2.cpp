// The Kabsch point loops (csrc/core/kabsch_lanes.h) compiled for AVX2: four float items per
// group, one 4-double piece per lane vector, points loaded and stored four at a time by 4x4
// transposes. Registered in core::kabsch_lane_kernels at load time where the CPU has AVX2;
// the launcher runs the scalar loops everywhere else. The arrangement (headers before the
// pragma, always-inlined core) is polar3_avx2.cpp's: see there why.
#include <cmath>
#include <cstdint>
#include <type_traits>
#include <utility>

#include "../../core/macros.h"
#include "cpu_features.h"

#if defined(__x86_64__) && defined(__SSE2__) && defined(__GNUC__) && !defined(__clang__)
#include <immintrin.h>

#pragma GCC push_options
#pragma GCC target("avx2")
#define PROCRUSTES_LANES_AVX 1
#include "../../core/kabsch_lanes.h"

namespace procrustes {
namespace core {
namespace {

// Plain functions, not templates, so that each is certainly defined under the pragma.
void kabsch_moments4f_avx2(const float* const (&X)[kKabschGroup], const float* const (&Y)[kKabschGroup], const float* const (&w)[kKabschGroup],
                           int64_t P, KabschMoments (&out)[kKabschGroup]) {
  kabsch_moments_lanes<kKabschGroup, 4, false>(X, Y, w, P, out);
}

void kabsch_moments4f_weighted_avx2(const float* const (&X)[kKabschGroup], const float* const (&Y)[kKabschGroup],
                                    const float* const (&w)[kKabschGroup], int64_t P, KabschMoments (&out)[kKabschGroup]) {
  kabsch_moments_lanes<kKabschGroup, 4, true>(X, Y, w, P, out);
}

void kabsch_backward4f_avx2(const KabschBackwardRows<kKabschGroup, float>& rows, int64_t P, bool with_scale) {
  kabsch_backward_lanes<kKabschGroup, 4, false>(rows, P, with_scale);
}

void kabsch_backward4f_weighted_avx2(const KabschBackwardRows<kKabschGroup, float>& rows, int64_t P, bool with_scale) {
  kabsch_backward_lanes<kKabschGroup, 4, true>(rows, P, with_scale);
}

}  // namespace
}  // namespace core
}  // namespace procrustes
#pragma GCC pop_options

namespace procrustes {
namespace core {
namespace {

bool register_kabsch_avx2_kernels() {
  if (!ops::cpu::avx2_allowed()) return false;
  kabsch_lane_kernels.moments4f[0] = &kabsch_moments4f_avx2;
  kabsch_lane_kernels.moments4f[1] = &kabsch_moments4f_weighted_avx2;
  kabsch_lane_kernels.backward4f[0] = &kabsch_backward4f_avx2;
  kabsch_lane_kernels.backward4f[1] = &kabsch_backward4f_weighted_avx2;
  return true;
}

const bool kabsch_avx2_registered = register_kabsch_avx2_kernels();

}  // namespace
}  // namespace core
}  // namespace procrustes
#endif
