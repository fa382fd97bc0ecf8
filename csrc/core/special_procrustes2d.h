// The nearest rotation (or, with reflections allowed, orthogonal matrix) to one 2x2 matrix M, in
// closed form, forward and backward; shared by the CPU launcher
// (csrc/ops/cpu/special_procrustes2d.cpp) and the CUDA kernels (csrc/ops/cuda/special_procrustes2d.cu).
//
// It is the rotation step of the 2-D Kabsch (kabsch2d.h's kabsch2d_rotation, reused here so the
// two ops cannot drift apart): R = rot(atan2(M10 - M01, M00 + M11)), or the best reflection where
// its objective is larger, on M brought to unit scale by an exact power of two, with the angle's
// derivative damped by eps = 1e-5 |M|_F (docs/kabsch2d.md, docs/derivations.md section 6).
#pragma once

#include <cmath>
#include <cstdint>

#include "io.h"
#include "kabsch2d.h"
#include "macros.h"

namespace procrustes {
namespace core {

// The per-item factors the forward saves for the backward: float64 (B, kSize), these columns.
// They are the Kabsch2dRotation itself, so the backward needs neither M nor a second sqrt; a
// non-finite item's factors are NaN, and so is its gradient.
struct Rotation2dFactors {
  static constexpr int kSize = 8;
  static constexpr int kC = 0, kS = 1, kReflection = 2, kU = 3, kDen = 5, kDown = 6, kTrace = 7;

  PROCRUSTES_HD static void store(const Kabsch2dRotation& rot, double* f) {
    f[kC] = rot.c, f[kS] = rot.s;
    f[kReflection] = rot.reflection ? 1.0 : 0.0;
    f[kU] = rot.u0, f[kU + 1] = rot.u1;
    f[kDen] = rot.den, f[kDown] = rot.down, f[kTrace] = rot.trace;
  }
  PROCRUSTES_HD static Kabsch2dRotation load(const double* f) {
    Kabsch2dRotation rot;
    rot.c = f[kC], rot.s = f[kS];
    rot.reflection = f[kReflection] != 0.0;
    rot.u0 = f[kU], rot.u1 = f[kU + 1];
    rot.den = f[kDen], rot.down = f[kDown], rot.trace = f[kTrace];
    return rot;
  }
};

// Item b of M (B, 2, 2) into R (B, 2, 2) and the factors (B, kSize).
template <typename T>
PROCRUSTES_HD void special_procrustes2d_forward_item(const T* M, bool allow_reflection, int64_t b, T* R,
                                                     double* factors) {
  const T* m = M + 4 * b;
  T* r = R + 4 * b;
  double* f = factors + Rotation2dFactors::kSize * b;
  Kabsch2dState state;
  state.m00 = static_cast<double>(m[0]), state.m01 = static_cast<double>(m[1]);
  state.m10 = static_cast<double>(m[2]), state.m11 = static_cast<double>(m[3]);
  // Inf too: atan2 would give a finite angle for some infinite M, but the 3x3 op and kabsch2d
  // make every non-finite item NaN, and so does this one.
  if (!std::isfinite(state.m00 + state.m01 + state.m10 + state.m11)) {
    fill_nan(r, 4);
    fill_nan(f, Rotation2dFactors::kSize);
    return;
  }
  const Kabsch2dRotation rot = kabsch2d_rotation(state, allow_reflection);
  double Rm[2][2];
  rot.matrix(Rm);
  r[0] = static_cast<T>(Rm[0][0]), r[1] = static_cast<T>(Rm[0][1]);
  r[2] = static_cast<T>(Rm[1][0]), r[3] = static_cast<T>(Rm[1][1]);
  Rotation2dFactors::store(rot, f);
}

// Item b of dL/dM (B, 2, 2) from the cotangent grad_R (B, 2, 2) and the saved factors.
template <typename T>
PROCRUSTES_HD void special_procrustes2d_backward_item(const T* grad_R, const double* factors, int64_t b, T* grad_M) {
  const Kabsch2dRotation rot = Rotation2dFactors::load(factors + Rotation2dFactors::kSize * b);
  T* out = grad_M + 4 * b;
  // The NaN factors of a non-finite item would otherwise read as den = NaN, i.e. a zero gradient.
  if (!std::isfinite(rot.c + rot.den)) {
    fill_nan(out, 4);
    return;
  }
  const T* g = grad_R + 4 * b;
  double gM[4];
  kabsch2d_rotation_vjp(rot, static_cast<double>(g[0]), static_cast<double>(g[1]), static_cast<double>(g[2]),
                        static_cast<double>(g[3]), gM);
  for (int k = 0; k < 4; ++k) out[k] = static_cast<T>(gM[k]);
}

}  // namespace core
}  // namespace procrustes
