// One Procrustes step of a frame against a fixed reference: the differentiable part of the
// GPA layer's one_step backward mode (docs/gpa.md), forward and backward.
//
// Forward, for frame points x_p (weights w_p) and the detached reference m_p:
//   c = sum_p w_p x_p / W,   x~_p = x_p - c,   C = sum_p w_p m_p x~_p^T,
//   R = Pi(C),   a_p = R x~_p,   t = -R c.
// Backward, given v_p = dL/da_p, G_R = dL/dR, g_t = dL/dt (m receives no gradient):
//   dL/dR total = G_R + sum_p v_p x~_p^T - g_t c^T,   G_C = polar VJP of it,
//   dL/dx~_p = R^T v_p + w_p G_C^T m_p,   dL/dc (direct) = -R^T g_t,
//   dL/dw_p (direct) = m_p^T G_C x~_p,
// then through the centring: with h = dL/dc (direct) - sum_q dL/dx~_q,
//   dL/dx_p = dL/dx~_p + (w_p / W) h,   dL/dw_p += (x~_p . h) / W.
// Zero weights are masks (points.h): a masked point's x_p and m_p reach no sum, and
// dL/dw_p = 0 there. Its aligned a_p = R x~_p is still written from the given coordinates (NaN
// if they are NaN); its cotangent v_p acts as usual, except that v_p = 0 contributes exactly
// nothing (not 0 * NaN) to dL/dR, so an unused masked output never poisons the frame.
#pragma once

#include <cmath>
#include <cstdint>

#include "macros.h"
#include "mat3.h"
#include "points.h"
#include "polar3.h"

namespace procrustes {
namespace core {

// Weighted centroid (0 for an empty frame) and weight sum; whether some weight is zero.
template <bool kMask, typename scalar_t>
PROCRUSTES_HD Vec3 gpa_step_centroid(const scalar_t* X, const scalar_t* w, int64_t P, double& W, bool& zero) {
  double s0 = 0, s1 = 0, s2 = 0, sum = 0.0;
  bool any_zero = false;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    any_zero = any_zero || wp == 0.0;
    sum += wp;
    s0 += wp * masked_if<kMask>(wp, static_cast<double>(X[3 * p]));
    s1 += wp * masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]));
    s2 += wp * masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]));
  }
  W = sum;
  zero = any_zero;
  const double inv = sum > 0.0 ? 1.0 / sum : 0.0;
  return Vec3(s0 * inv, s1 * inv, s2 * inv);
}

// sum_p w_p m_p (x_p - c)^T.
template <bool kMask, typename scalar_t>
PROCRUSTES_HD Mat3 gpa_step_moments(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P, const Vec3& c) {
  double c00 = 0, c01 = 0, c02 = 0, c10 = 0, c11 = 0, c12 = 0, c20 = 0, c21 = 0, c22 = 0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    const double x0 = masked_if<kMask>(wp, static_cast<double>(X[3 * p]) - c(0)),
                 x1 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]) - c(1)),
                 x2 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]) - c(2));
    const double m0 = wp * masked_if<kMask>(wp, static_cast<double>(m[3 * p])),
                 m1 = wp * masked_if<kMask>(wp, static_cast<double>(m[3 * p + 1])),
                 m2 = wp * masked_if<kMask>(wp, static_cast<double>(m[3 * p + 2]));
    c00 += m0 * x0, c01 += m0 * x1, c02 += m0 * x2;
    c10 += m1 * x0, c11 += m1 * x1, c12 += m1 * x2;
    c20 += m2 * x0, c21 += m2 * x1, c22 += m2 * x2;
  }
  Mat3 C;
  C << c00, c01, c02, c10, c11, c12, c20, c21, c22;
  return C;
}

// Weighted centroid c (0 for an empty frame), its weight sum W, whether the frame holds a zero
// weight (`masked`), and the covariance with m; `finite` is false iff the frame's unmasked
// points, weights or reference are not. As kabsch_moments: the centroid pass runs plain, the
// covariance pass masks where the frame has a zero weight, and only a non-finite result there
// repeats the centroid pass masked.
template <typename scalar_t>
PROCRUSTES_HD Mat3 gpa_step_covariance(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P, Vec3& c,
                                       double& W, bool& masked, bool& finite) {
  c = gpa_step_centroid<false>(X, w, P, W, masked);
  Mat3 C = masked ? gpa_step_moments<true>(X, w, m, P, c) : gpa_step_moments<false>(X, w, m, P, c);
  finite = std::isfinite(C.sum() + c.sum() + W);
  if (!finite && masked) {
    c = gpa_step_centroid<true>(X, w, P, W, masked);
    C = gpa_step_moments<true>(X, w, m, P, c);
    finite = std::isfinite(C.sum() + c.sum() + W);
  }
  return C;
}

template <typename scalar_t>
PROCRUSTES_HD void gpa_step_write(const scalar_t* X, const Vec3& c, const Mat3& R, int64_t P, scalar_t* aligned,
                                  scalar_t* t) {
  for (int64_t p = 0; p < P; ++p) {
    const Vec3 a = mul(R, Vec3(static_cast<double>(X[3 * p]) - c(0), static_cast<double>(X[3 * p + 1]) - c(1),
                               static_cast<double>(X[3 * p + 2]) - c(2)));
    for (int k = 0; k < 3; ++k) aligned[3 * p + k] = static_cast<scalar_t>(a(k));
  }
  const Vec3 tt = -mul(R, c);
  for (int k = 0; k < 3; ++k) t[k] = static_cast<scalar_t>(tt(k));
}

template <bool kMask, typename scalar_t>
PROCRUSTES_HD void gpa_step_backward_points(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P,
                                            const scalar_t* grad_aligned, const Mat3& grad_R, const Vec3& grad_t,
                                            const Mat3& R, const Mat3& V, const Vec3& sigma_p, const Vec3& c,
                                            double W, scalar_t* grad_X, scalar_t* grad_w) {
  // dL/dR total = G_R + sum_p v_p x~_p^T - g_t c^T
  Mat3 GR = grad_R;
  for (int64_t p = 0; p < P; ++p) {
    // A masked point whose output is unused (v_p = 0) adds exactly nothing, whatever x_p holds.
    const bool unused = kMask && load_weight(w, p) == 0.0 && static_cast<double>(grad_aligned[3 * p]) == 0.0 &&
                        static_cast<double>(grad_aligned[3 * p + 1]) == 0.0 &&
                        static_cast<double>(grad_aligned[3 * p + 2]) == 0.0;
    const double x0 = unused ? 0.0 : static_cast<double>(X[3 * p]) - c(0),
                 x1 = unused ? 0.0 : static_cast<double>(X[3 * p + 1]) - c(1),
                 x2 = unused ? 0.0 : static_cast<double>(X[3 * p + 2]) - c(2);
    for (int i = 0; i < 3; ++i) {
      const double v = static_cast<double>(grad_aligned[3 * p + i]);
      GR(i, 0) += v * x0;
      GR(i, 1) += v * x1;
      GR(i, 2) += v * x2;
    }
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) GR(i, j) -= grad_t(i) * c(j);
  const Mat3 GC = polar3_vjp(GR, R, V, sigma_p);
  // First pass: dL/dx~ (kept in grad_X) and its sum.
  Vec3 sum_gx = Vec3::Zero();
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    const Vec3 v(static_cast<double>(grad_aligned[3 * p]), static_cast<double>(grad_aligned[3 * p + 1]),
                 static_cast<double>(grad_aligned[3 * p + 2]));
    const Vec3 mp(masked_if<kMask>(wp, static_cast<double>(m[3 * p])),
                  masked_if<kMask>(wp, static_cast<double>(m[3 * p + 1])),
                  masked_if<kMask>(wp, static_cast<double>(m[3 * p + 2])));
    const Vec3 g = mul_t(R, v) + wp * mul_t(GC, mp);
    sum_gx += g;
    for (int k = 0; k < 3; ++k) grad_X[3 * p + k] = static_cast<scalar_t>(g(k));
    if (grad_w != nullptr) {
      const Vec3 xt(masked_if<kMask>(wp, static_cast<double>(X[3 * p]) - c(0)),
                    masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]) - c(1)),
                    masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]) - c(2)));
      grad_w[p] = static_cast<scalar_t>(dot3(mp, mul(GC, xt)));  // 0 where masked
    }
  }
  const Vec3 h = -mul_t(R, grad_t) - sum_gx;
  const double inv_W = W > 0.0 ? 1.0 / W : 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    for (int k = 0; k < 3; ++k)
      grad_X[3 * p + k] = static_cast<scalar_t>(static_cast<double>(grad_X[3 * p + k]) + wp * inv_W * h(k));
    if (grad_w != nullptr) {
      const double xh = (static_cast<double>(X[3 * p]) - c(0)) * h(0) + (static_cast<double>(X[3 * p + 1]) - c(1)) * h(1) +
                        (static_cast<double>(X[3 * p + 2]) - c(2)) * h(2);
      // A zero weight is a mask, not a variable: its gradient is 0 (docs/api.md).
      grad_w[p] = static_cast<scalar_t>(masked_if<kMask>(wp, static_cast<double>(grad_w[p]) + xh * inv_W));
    }
  }
}

// The gradients of one frame; `masked` (saved by the forward): the frame holds a zero weight.
template <typename scalar_t>
PROCRUSTES_HD void gpa_step_backward_frame(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P,
                                           const scalar_t* grad_aligned, const Mat3& grad_R, const Vec3& grad_t,
                                           const Mat3& R, const Mat3& V, const Vec3& sigma_p, const Vec3& c,
                                           double W, bool masked, scalar_t* grad_X, scalar_t* grad_w) {
  if (masked)
    gpa_step_backward_points<true>(X, w, m, P, grad_aligned, grad_R, grad_t, R, V, sigma_p, c, W, grad_X, grad_w);
  else
    gpa_step_backward_points<false>(X, w, m, P, grad_aligned, grad_R, grad_t, R, V, sigma_p, c, W, grad_X, grad_w);
}

}  // namespace core
}  // namespace procrustes
