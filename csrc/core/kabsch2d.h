// Weighted 2-D Kabsch / Umeyama alignment of one point-set pair in closed form, forward and
// backward, shared by the CPU launcher (csrc/ops/cpu/kabsch2d.cpp) and the CUDA kernels
// (csrc/ops/cuda/kabsch2d.cu). Math and derivation: docs/kabsch2d.md.
//
// Convention as kabsch.h (points as rows): aligned = s * X R^T + t. With M the weighted
// cross-covariance, a = M00 + M11, b = M10 - M01, the best rotation is rot(atan2(b, a)) with
// objective tr(R^T M) = hypot(a, b); with reflections allowed, the best reflection
// [[c, s], [s, -c]] of angle atan2(M10 + M01, M00 - M11) replaces it where its objective
// hypot(M00 - M11, M10 + M01) is larger. No SVD, no iteration.
//
// Zero weights are masks (points.h): those points reach no sum and get gradients exactly 0,
// whatever they hold. All weights zero: R = I, t = 0, s = 1, zero gradients. The per-item scalar
// math runs in double whatever the storage dtype; M is brought to unit scale by an exact power
// of two (exact_scale.h) before its squares are formed, so any finite magnitude works.
#pragma once

#include <cmath>
#include <cstdint>

#include "exact_scale.h"
#include "io.h"
#include "macros.h"
#include "points.h"

namespace procrustes {
namespace core {

// Damping of the rotation's derivative, relative to |M|_F: d theta = (a db - b da) / (r^2 + eps^2)
// with eps = kKabsch2dDamping |M|_F, the 3x3 kernel's damping of 1 / (sigma'_1 + sigma'_2).
constexpr double kKabsch2dDamping = 1e-5;

// The per-item state the forward saves for the backward: float64 (B, kSize), these columns.
// masked = 1 where the item holds a zero weight (the backward then runs the masked loop).
struct Kabsch2dState {
  static constexpr int kSize = 12;
  static constexpr int kWeightSum = 0, kXMean = 1, kYMean = 3, kXVar = 5, kM = 6, kMasked = 10;
  double W = 0.0, mx0 = 0.0, mx1 = 0.0, my0 = 0.0, my1 = 0.0, var = 0.0;
  double m00 = 0.0, m01 = 0.0, m10 = 0.0, m11 = 0.0;  // M = sum_p w_p (y_p - ybar)(x_p - xbar)^T
  bool masked = false;

  PROCRUSTES_HD void store(double* f) const {
    f[kWeightSum] = W;
    f[kXMean] = mx0, f[kXMean + 1] = mx1;
    f[kYMean] = my0, f[kYMean + 1] = my1;
    f[kXVar] = var;
    f[kM] = m00, f[kM + 1] = m01, f[kM + 2] = m10, f[kM + 3] = m11;
    f[kMasked] = masked ? 1.0 : 0.0;
    f[kMasked + 1] = 0.0;
  }
  PROCRUSTES_HD static Kabsch2dState load(const double* f) {
    Kabsch2dState s;
    s.W = f[kWeightSum];
    s.mx0 = f[kXMean], s.mx1 = f[kXMean + 1];
    s.my0 = f[kYMean], s.my1 = f[kYMean + 1];
    s.var = f[kXVar];
    s.m00 = f[kM], s.m01 = f[kM + 1], s.m10 = f[kM + 2], s.m11 = f[kM + 3];
    s.masked = f[kMasked] != 0.0;  // NaN (a non-finite item's state) reads as masked: the safe loop
    return s;
  }
};

struct Kabsch2dMoments : Kabsch2dState {
  bool finite = true;
  bool negative_weight = false;
};

// The first pass: W and the weighted sums of the points.
struct Kabsch2dSums {
  double W = 0.0, sx0 = 0.0, sx1 = 0.0, sy0 = 0.0, sy1 = 0.0;
  bool negative = false, zero = false;
};

template <bool kMask, typename T>
PROCRUSTES_HD Kabsch2dSums kabsch2d_sums(const T* X, const T* Y, const T* w, int64_t P) {
  double W = 0.0, sx0 = 0.0, sx1 = 0.0, sy0 = 0.0, sy1 = 0.0;
  bool negative = false, zero = false;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    negative = negative || wp < 0.0;
    zero = zero || wp == 0.0;
    W += wp;
    sx0 += wp * masked_if<kMask>(wp, static_cast<double>(X[2 * p]));
    sx1 += wp * masked_if<kMask>(wp, static_cast<double>(X[2 * p + 1]));
    sy0 += wp * masked_if<kMask>(wp, static_cast<double>(Y[2 * p]));
    sy1 += wp * masked_if<kMask>(wp, static_cast<double>(Y[2 * p + 1]));
  }
  Kabsch2dSums s;
  s.W = W, s.sx0 = sx0, s.sx1 = sx1, s.sy0 = sy0, s.sy1 = sy1;
  s.negative = negative, s.zero = zero;
  return s;
}

// The second pass, over the points centred on the means of `sums` (two passes: raw moments
// would cancel catastrophically for point sets far from the origin).
template <bool kMask, typename T>
PROCRUSTES_HD Kabsch2dMoments kabsch2d_centred(const T* X, const T* Y, const T* w, int64_t P, const Kabsch2dSums& s) {
  const double inv_W = s.W > 0.0 ? 1.0 / s.W : 0.0;
  const double mx0 = s.sx0 * inv_W, mx1 = s.sx1 * inv_W, my0 = s.sy0 * inv_W, my1 = s.sy1 * inv_W;
  double c00 = 0.0, c01 = 0.0, c10 = 0.0, c11 = 0.0, var = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    const double x0 = masked_if<kMask>(wp, static_cast<double>(X[2 * p]) - mx0);
    const double x1 = masked_if<kMask>(wp, static_cast<double>(X[2 * p + 1]) - mx1);
    const double y0 = wp * masked_if<kMask>(wp, static_cast<double>(Y[2 * p]) - my0);
    const double y1 = wp * masked_if<kMask>(wp, static_cast<double>(Y[2 * p + 1]) - my1);
    c00 += y0 * x0, c01 += y0 * x1, c10 += y1 * x0, c11 += y1 * x1;
    var += wp * (x0 * x0 + x1 * x1);
  }
  Kabsch2dMoments m;
  m.W = s.W, m.mx0 = mx0, m.mx1 = mx1, m.my0 = my0, m.my1 = my1, m.var = var;
  m.m00 = c00, m.m01 = c01, m.m10 = c10, m.m11 = c11;
  m.masked = s.zero;
  m.negative_weight = s.negative;
  // Any NaN/Inf at an unmasked point or weight reaches this sum.
  m.finite = std::isfinite(s.W + var + mx0 + mx1 + my0 + my1 + c00 + c01 + c10 + c11);
  return m;
}

// Both passes; masked only where the item holds a zero weight, and the first pass masked only
// when a masked point made the result non-finite (as kabsch.h's kabsch_moments).
template <typename T>
PROCRUSTES_HD Kabsch2dMoments kabsch2d_moments(const T* X, const T* Y, const T* w, int64_t P) {
  Kabsch2dSums sums = kabsch2d_sums<false>(X, Y, w, P);
  if (!sums.zero) return kabsch2d_centred<false>(X, Y, w, P, sums);
  Kabsch2dMoments m = kabsch2d_centred<true>(X, Y, w, P, sums);
  if (m.finite) return m;
  sums = kabsch2d_sums<true>(X, Y, w, P);
  return kabsch2d_centred<true>(X, Y, w, P, sums);
}

// The rotation (or reflection) of M and what its derivative needs, in M's unit scale.
struct Kabsch2dRotation {
  double c = 1.0, s = 0.0;  // R = [[c, -s], [s, c]], or [[c, s], [s, -c]] for a reflection
  bool reflection = false;
  double trace = 0.0;       // tr(R^T M) = r (or rho), at M's own scale
  double u0 = 0.0, u1 = 0.0;  // (a, b) (or (p, q)) of M at unit scale
  double den = 0.0;         // r^2 + eps^2 at unit scale (0 only for M = 0)
  double down = 1.0;        // M at unit scale = M * down

  PROCRUSTES_HD void matrix(double (&R)[2][2]) const {
    R[0][0] = c, R[1][0] = s;
    R[0][1] = reflection ? s : -s;
    R[1][1] = reflection ? -c : c;
  }
};

PROCRUSTES_HD Kabsch2dRotation kabsch2d_rotation(const Kabsch2dState& m, bool allow_reflection) {
  Kabsch2dRotation rot;
  const double top = fmax_nan_ignored(fmax_nan_ignored(std::fabs(m.m00), std::fabs(m.m01)),
                                      fmax_nan_ignored(std::fabs(m.m10), std::fabs(m.m11)));
  const ExactScale e = exact_scale(top);
  const double n00 = m.m00 * e.down, n01 = m.m01 * e.down, n10 = m.m10 * e.down, n11 = m.m11 * e.down;
  double u0 = n00 + n11, u1 = n10 - n01;
  double r = std::sqrt(u0 * u0 + u1 * u1);
  if (allow_reflection) {
    const double p = n00 - n11, q = n10 + n01;
    const double rho = std::sqrt(p * p + q * q);
    if (rho > r) rot.reflection = true, u0 = p, u1 = q, r = rho;
  }
  if (r > 0.0) rot.c = u0 / r, rot.s = u1 / r;  // else R = I (atan2(0, 0) = 0)
  rot.u0 = u0, rot.u1 = u1;
  rot.trace = r * e.up;
  const double eps2 = kKabsch2dDamping * kKabsch2dDamping * (n00 * n00 + n01 * n01 + n10 * n10 + n11 * n11);
  rot.den = r * r + eps2;
  rot.down = e.down;
  return rot;
}

// dL/dM (row-major) of R(M) alone, for a cotangent G of R: the damped derivative of the angle.
// Shared with special_procrustes2d (csrc/core/special_procrustes2d.h), whose R is this one.
PROCRUSTES_HD void kabsch2d_rotation_vjp(const Kabsch2dRotation& rot, double G00, double G01, double G10,
                                         double G11, double (&gM)[4]) {
  // The angle's derivative: dR = dR/dtheta d theta, d theta = (u0 du1 - u1 du0) / (r^2 + eps^2),
  // with (u0, u1) = (a, b), dR/dtheta = R J for a rotation; (p, q), dR/dphi for a reflection.
  // In unit scale: (u0 du1 - u1 du0) / den is down times that of M itself.
  const double c = rot.c, s = rot.s;
  const double g = rot.reflection ? -s * G00 + c * G01 + c * G10 + s * G11 : -s * G00 - c * G01 + c * G10 - s * G11;
  const double g0 = rot.den > 0.0 ? -(g * rot.u1 / rot.den) * rot.down : 0.0;  // dL/du0
  const double g1 = rot.den > 0.0 ? (g * rot.u0 / rot.den) * rot.down : 0.0;   // dL/du1
  if (rot.reflection) {  // u0 = M00 - M11, u1 = M10 + M01
    gM[0] = g0, gM[1] = g1, gM[2] = g1, gM[3] = -g0;
  } else {  // u0 = M00 + M11, u1 = M10 - M01
    gM[0] = g0, gM[1] = -g1, gM[2] = g1, gM[3] = g0;
  }
}

PROCRUSTES_HD double kabsch2d_scale(const Kabsch2dState& m, const Kabsch2dRotation& rot, bool with_scale) {
  // Umeyama: s = tr(R^T M) / var(X); a collapsed X leaves s free: use 1.
  return (with_scale && m.var > 0.0) ? rot.trace / m.var : 1.0;
}

// The forward of one item into R (4), t (2), s (1) and the saved state (kSize doubles); a
// non-finite item is NaN throughout.
template <typename T>
PROCRUSTES_HD void kabsch2d_forward_item(const Kabsch2dMoments& m, bool with_scale, bool allow_reflection, T* R,
                                         T* t, T* s, double* state) {
  if (!m.finite) {
    fill_nan(R, 4);
    fill_nan(t, 2);
    fill_nan(s, 1);
    fill_nan(state, Kabsch2dState::kSize);
    return;
  }
  const Kabsch2dRotation rot = kabsch2d_rotation(m, allow_reflection);
  double Rm[2][2];
  rot.matrix(Rm);
  const double sc = kabsch2d_scale(m, rot, with_scale);
  R[0] = static_cast<T>(Rm[0][0]), R[1] = static_cast<T>(Rm[0][1]);
  R[2] = static_cast<T>(Rm[1][0]), R[3] = static_cast<T>(Rm[1][1]);
  t[0] = static_cast<T>(m.my0 - sc * (Rm[0][0] * m.mx0 + Rm[0][1] * m.mx1));
  t[1] = static_cast<T>(m.my1 - sc * (Rm[1][0] * m.mx0 + Rm[1][1] * m.mx1));
  s[0] = static_cast<T>(sc);
  m.store(state);
}

// What every point of the backward shares: G = dL/dM (with the scale's term), the cotangent of
// var(X), those of the means over W, and the means.
struct Kabsch2dPointGradients {
  double g00, g01, g10, g11;
  double grad_var, two_gv;
  double ax0, ax1, ay0, ay1;
  double mx0, mx1, my0, my1;
};

// The chain rule of the forward, from the cotangents grad_R (4, row-major), grad_t (2), grad_s.
PROCRUSTES_HD Kabsch2dPointGradients kabsch2d_point_gradients(const double (&gR)[4], const double (&gt)[2], double gs,
                                                              const Kabsch2dState& m, bool with_scale,
                                                              bool allow_reflection) {
  const Kabsch2dRotation rot = kabsch2d_rotation(m, allow_reflection);
  double R[2][2];
  rot.matrix(R);
  const double sc = kabsch2d_scale(m, rot, with_scale);
  // t = ybar - s R xbar
  const double G00 = gR[0] - sc * gt[0] * m.mx0, G01 = gR[1] - sc * gt[0] * m.mx1;
  const double G10 = gR[2] - sc * gt[1] * m.mx0, G11 = gR[3] - sc * gt[1] * m.mx1;
  const double gxm0 = -sc * (R[0][0] * gt[0] + R[1][0] * gt[1]);
  const double gxm1 = -sc * (R[0][1] * gt[0] + R[1][1] * gt[1]);
  double gM[4];
  kabsch2d_rotation_vjp(rot, G00, G01, G10, G11, gM);
  Kabsch2dPointGradients k;
  k.g00 = gM[0], k.g01 = gM[1], k.g10 = gM[2], k.g11 = gM[3];
  double grad_var = 0.0;
  if (with_scale && m.var > 0.0) {
    // s = tr(R^T M) / var, and d tr(R^T M) / dM = R (R is stationary).
    const double Rx0 = R[0][0] * m.mx0 + R[0][1] * m.mx1, Rx1 = R[1][0] * m.mx0 + R[1][1] * m.mx1;
    const double gst = gs - (gt[0] * Rx0 + gt[1] * Rx1);
    const double f = gst / m.var;
    k.g00 += f * R[0][0], k.g01 += f * R[0][1], k.g10 += f * R[1][0], k.g11 += f * R[1][1];
    grad_var = -gst * sc / m.var;
  }
  const double inv_W = m.W > 0.0 ? 1.0 / m.W : 0.0;
  k.grad_var = grad_var, k.two_gv = 2.0 * grad_var;
  k.ax0 = inv_W * gxm0, k.ax1 = inv_W * gxm1, k.ay0 = inv_W * gt[0], k.ay1 = inv_W * gt[1];
  k.mx0 = m.mx0, k.mx1 = m.mx1, k.my0 = m.my0, k.my1 = m.my1;
  return k;
}

// The point loop: dL/dx_p = w_p (G^T y_p + 2 g_var x_p + ax), dL/dy_p = w_p (G x_p + ay),
// dL/dw_p = y_p^T G x_p + g_var |x_p|^2 + x_p . ax + y_p . ay on centred points. kMask: every
// output of a masked point is selected to exactly 0 (even where G is NaN).
template <bool kMask, bool kWeighted, typename T>
PROCRUSTES_HD void kabsch2d_backward_points(const T* X, const T* Y, const T* w, int64_t P,
                                            const Kabsch2dPointGradients& k_in, T* gX, T* gY, T* gw) {
  const Kabsch2dPointGradients k = k_in;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = kWeighted ? load_weight(w, p) : 1.0;
    const double x0 = masked_if<kMask>(wp, static_cast<double>(X[2 * p]) - k.mx0);
    const double x1 = masked_if<kMask>(wp, static_cast<double>(X[2 * p + 1]) - k.mx1);
    const double y0 = masked_if<kMask>(wp, static_cast<double>(Y[2 * p]) - k.my0);
    const double y1 = masked_if<kMask>(wp, static_cast<double>(Y[2 * p + 1]) - k.my1);
    const double gty0 = k.g00 * y0 + k.g10 * y1, gty1 = k.g01 * y0 + k.g11 * y1;
    const double gx0 = k.g00 * x0 + k.g01 * x1, gx1 = k.g10 * x0 + k.g11 * x1;
    double o0 = gty0 + k.two_gv * x0 + k.ax0, o1 = gty1 + k.two_gv * x1 + k.ax1;
    double o2 = gx0 + k.ay0, o3 = gx1 + k.ay1;
    if (kWeighted) {
      o0 *= wp, o1 *= wp, o2 *= wp, o3 *= wp;
      const double ow = y0 * gx0 + y1 * gx1 + k.grad_var * (x0 * x0 + x1 * x1) + x0 * k.ax0 + x1 * k.ax1 +
                        y0 * k.ay0 + y1 * k.ay1;
      gw[p] = static_cast<T>(masked_if<kMask>(wp, ow));  // a mask is not a variable
    }
    gX[2 * p] = static_cast<T>(masked_if<kMask>(wp, o0));
    gX[2 * p + 1] = static_cast<T>(masked_if<kMask>(wp, o1));
    gY[2 * p] = static_cast<T>(masked_if<kMask>(wp, o2));
    gY[2 * p + 1] = static_cast<T>(masked_if<kMask>(wp, o3));
  }
}

// The backward of item b straight from the ops' buffers: cotangents grad_R (B, 2, 2), grad_t
// (B, 2), grad_s (B), points X, Y (B, P, 2), weights (B, P) or null, the saved state (B, kSize);
// writes grad_X, grad_Y and, with weights, grad_w.
template <typename T>
PROCRUSTES_HD void kabsch2d_backward_item(const T* grad_R, const T* grad_t, const T* grad_s, const T* X, const T* Y,
                                          const T* w, const double* state, int64_t b, int64_t P, bool with_scale,
                                          bool allow_reflection, T* grad_X, T* grad_Y, T* grad_w) {
  const Kabsch2dState m = Kabsch2dState::load(state + Kabsch2dState::kSize * b);
  const double gR[4] = {static_cast<double>(grad_R[4 * b]), static_cast<double>(grad_R[4 * b + 1]),
                        static_cast<double>(grad_R[4 * b + 2]), static_cast<double>(grad_R[4 * b + 3])};
  const double gt[2] = {static_cast<double>(grad_t[2 * b]), static_cast<double>(grad_t[2 * b + 1])};
  const Kabsch2dPointGradients k =
      kabsch2d_point_gradients(gR, gt, static_cast<double>(grad_s[b]), m, with_scale, allow_reflection);
  const T *x = X + 2 * P * b, *y = Y + 2 * P * b;
  T *gx = grad_X + 2 * P * b, *gy = grad_Y + 2 * P * b;
  if (w == nullptr)
    kabsch2d_backward_points<false, false>(x, y, w, P, k, gx, gy, grad_w);
  else if (!m.masked)
    kabsch2d_backward_points<false, true>(x, y, w + P * b, P, k, gx, gy, grad_w + P * b);
  else
    kabsch2d_backward_points<true, true>(x, y, w + P * b, P, k, gx, gy, grad_w + P * b);
}

}  // namespace core
}  // namespace procrustes
