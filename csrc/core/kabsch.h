// Weighted Kabsch / Umeyama alignment of one point-set pair, forward and backward.
//
// Convention (points as rows): aligned = s * X R^T + t minimises sum_p w_p |s R x_p + t - y_p|^2.
// Weights enter the objective once (not squared); a zero weight deletes the point: its
// coordinates are masked (points.h), so even NaN or Inf there changes nothing, and its
// gradients (coordinates and weight) are exactly 0. With all weights zero the problem is empty
// and the result is R = I, t = 0, s = 1 with zero gradients.
// Derivation of the backward: docs/derivations.md, section 3.
#pragma once

#include <cmath>
#include <cstdint>

#include "macros.h"
#include "mat3.h"
#include "points.h"
#include "polar3.h"

namespace procrustes {
namespace core {

// What the backward needs of the forward's first pass (saved, so it is not recomputed).
struct KabschStats {
  double weight_sum = 0.0;  // W = sum_p w_p
  Vec3 x_mean = Vec3::Zero();
  Vec3 y_mean = Vec3::Zero();
  double x_var = 0.0;   // sum_p w_p |x_p - xbar|^2
  bool masked = false;  // some weight is exactly 0: the point loops mask (points.h)
};

struct KabschMoments : KabschStats {
  Mat3 cov = Mat3::Zero();  // M = sum_p w_p (y_p - ybar)(x_p - xbar)^T
  bool finite = true;
  bool negative_weight = false;
};

// The first pass: the weight sum, the weighted sums of the points, and whether some weight is
// negative or zero.
struct KabschSums {
  double W = 0.0, sx0 = 0.0, sx1 = 0.0, sx2 = 0.0, sy0 = 0.0, sy1 = 0.0, sy2 = 0.0;
  bool negative = false, zero = false;
};

template <bool kMask, typename scalar_t>
PROCRUSTES_HD KabschSums kabsch_sums(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P) {
  KabschSums r;
  double W = 0.0, sx0 = 0.0, sx1 = 0.0, sx2 = 0.0, sy0 = 0.0, sy1 = 0.0, sy2 = 0.0;
  bool negative = false, zero = false;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    negative = negative || wp < 0.0;
    zero = zero || wp == 0.0;
    W += wp;
    sx0 += wp * masked_if<kMask>(wp, static_cast<double>(X[3 * p]));
    sx1 += wp * masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]));
    sx2 += wp * masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]));
    sy0 += wp * masked_if<kMask>(wp, static_cast<double>(Y[3 * p]));
    sy1 += wp * masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 1]));
    sy2 += wp * masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 2]));
  }
  r.W = W, r.sx0 = sx0, r.sx1 = sx1, r.sx2 = sx2, r.sy0 = sy0, r.sy1 = sy1, r.sy2 = sy2;
  r.negative = negative, r.zero = zero;
  return r;
}

// The second pass's results: the means and the sums over the centred points.
struct KabschCentredSums {
  double mx0, mx1, mx2, my0, my1, my2;
  double c00, c01, c02, c10, c11, c12, c20, c21, c22;  // M
  double var;
};

// The moments from both passes (shared with the lanes in kabsch_lanes.h).
PROCRUSTES_HD KabschMoments kabsch_moments_of(const KabschSums& sums, const KabschCentredSums& c) {
  KabschMoments m;
  m.weight_sum = sums.W;
  m.x_mean = Vec3(c.mx0, c.mx1, c.mx2);
  m.y_mean = Vec3(c.my0, c.my1, c.my2);
  m.cov << c.c00, c.c01, c.c02, c.c10, c.c11, c.c12, c.c20, c.c21, c.c22;
  const double total = sums.W + c.var + c.mx0 + c.mx1 + c.mx2 + c.my0 + c.my1 + c.my2 + c.c00 + c.c01 + c.c02 +
                       c.c10 + c.c11 + c.c12 + c.c20 + c.c21 + c.c22;
  m.x_var = c.var;
  // Any NaN/Inf in the item's (unmasked) points or weights reaches this sum.
  m.finite = std::isfinite(total);
  m.negative_weight = sums.negative;
  m.masked = sums.zero;
  return m;
}

// The second pass, over the points centred on the means of `sums`.
template <bool kMask, typename scalar_t>
PROCRUSTES_HD KabschMoments kabsch_centred(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                           const KabschSums& sums) {
  const double W = sums.W;
  const double inv_W = W > 0.0 ? 1.0 / W : 0.0;
  const double mx0 = sums.sx0 * inv_W, mx1 = sums.sx1 * inv_W, mx2 = sums.sx2 * inv_W;
  const double my0 = sums.sy0 * inv_W, my1 = sums.sy1 * inv_W, my2 = sums.sy2 * inv_W;
  // Named scalars, not an array: gcc -O2 keeps an accumulator array in memory, and the
  // store-to-load latency then bounds the loop (2.7x slower, measured).
  double c00 = 0, c01 = 0, c02 = 0, c10 = 0, c11 = 0, c12 = 0, c20 = 0, c21 = 0, c22 = 0;
  double var = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    // Masked points centre to exactly 0, so nothing of them reaches the sums.
    const double x0 = masked_if<kMask>(wp, static_cast<double>(X[3 * p]) - mx0),
                 x1 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]) - mx1),
                 x2 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]) - mx2);
    const double y0 = wp * masked_if<kMask>(wp, static_cast<double>(Y[3 * p]) - my0),
                 y1 = wp * masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 1]) - my1),
                 y2 = wp * masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 2]) - my2);
    c00 += y0 * x0, c01 += y0 * x1, c02 += y0 * x2;
    c10 += y1 * x0, c11 += y1 * x1, c12 += y1 * x2;
    c20 += y2 * x0, c21 += y2 * x1, c22 += y2 * x2;
    var += wp * (x0 * x0 + x1 * x1 + x2 * x2);
  }
  return kabsch_moments_of(sums, {mx0, mx1, mx2, my0, my1, my2, c00, c01, c02, c10, c11, c12, c20, c21, c22, var});
}

// Two passes (means, then centred moments): a single raw-moment pass would cancel
// catastrophically for point sets far from the origin. Scalar accumulators, because this loop
// is the only per-point work of the forward (see mat3.h on Eigen products at -O2).
//
// Zero weights: the first pass runs plain (0 * a finite coordinate is exactly 0, so finite
// values at masked points change nothing), the second masks where the item has a zero weight.
// Only a non-finite result with zero weights present (NaN, Inf, or a square that overflows at a
// masked point) repeats the first pass masked: no extra pass for the items that need none.
template <typename scalar_t>
PROCRUSTES_HD KabschMoments kabsch_moments(const scalar_t* X, const scalar_t* Y, const scalar_t* w,
                                           int64_t P) {
  KabschSums sums = kabsch_sums<false>(X, Y, w, P);
  if (!sums.zero) return kabsch_centred<false>(X, Y, w, P, sums);
  KabschMoments m = kabsch_centred<true>(X, Y, w, P, sums);
  if (m.finite) return m;
  sums = kabsch_sums<true>(X, Y, w, P);
  return kabsch_centred<true>(X, Y, w, P, sums);
}

struct KabschSolution {
  Polar3 polar;
  Vec3 t;
  double s;
};

// Scale and translation once the rotation of the covariance is known.
PROCRUSTES_HD KabschSolution kabsch_finish(const KabschMoments& m, const Polar3& polar, bool with_scale) {
  KabschSolution sol;
  sol.polar = polar;
  // Umeyama: s = tr(R^T M) / var(X) = sum(sigma') / var(X); a collapsed X leaves s free: use 1.
  sol.s = (with_scale && m.x_var > 0.0) ? polar.sigma_p.sum() / m.x_var : 1.0;
  sol.t = m.y_mean - sol.s * mul(polar.R, m.x_mean);
  return sol;
}

PROCRUSTES_HD KabschSolution kabsch_solve(const KabschMoments& m, bool with_scale, bool allow_reflection) {
  return kabsch_finish(m, polar3(m.cov, allow_reflection), with_scale);
}

// What the backward's point loop needs of one item, from the forward's outputs R, s and what it
// saved: G = dL/dM (with the scale's term), the means, and the cotangents of the means and of
// var(X) that every point shares. Plain values (double, or lane vectors in kabsch_lanes.h), so
// the point loops touch no Eigen object.
template <typename T>
struct KabschPointGradientsOf {
  T g00, g01, g02, g10, g11, g12, g20, g21, g22;  // G
  T grad_var, two_gv;
  T ax0, ax1, ax2, ay0, ay1, ay2;  // dL/dxbar / W, dL/dybar / W
  T mx0, mx1, mx2, my0, my1, my2;
};
using KabschPointGradients = KabschPointGradientsOf<double>;

// The backward's per-item inputs, matrices as rows (M[i][j] is entry (i, j)).
template <typename T>
struct KabschBackwardInputsOf {
  T grad_R[3][3], grad_t[3], grad_s;
  T R[3][3], s;
  T V[3][3], sigma_p[3];  // the saved polar factors
  T W, x_mean[3], y_mean[3], x_var;
};

// dL/dM of the polar factor (polar3_vjp_of) and the rest of the chain rule of kabsch_finish,
// written once for double and for lane vectors: the same operations in the same order, so the
// lanes are bit-identical to the scalar code.
template <typename T>
PROCRUSTES_HD void kabsch_point_gradients_of(const KabschBackwardInputsOf<T>& in, bool with_scale,
                                             KabschPointGradientsOf<T>& c) {
  const T zero(0.0), one(1.0);
  const T(&R)[3][3] = in.R;
  // t = ybar - s R xbar
  T GR[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) GR[i][j] = in.grad_R[i][j] - in.s * in.grad_t[i] * in.x_mean[j];
  const T minus_s = -in.s;
  T grad_x_mean[3];
  for (int j = 0; j < 3; ++j)
    grad_x_mean[j] = minus_s * (R[0][j] * in.grad_t[0] + R[1][j] * in.grad_t[1] + R[2][j] * in.grad_t[2]);
  T G[3][3];
  polar3_vjp_of(GR, R, in.V, in.sigma_p, G);  // dL/dM
  T grad_var = zero;
  if (with_scale) {
    // s = sum(sigma') / var and d sum(sigma') / dM = R (R is stationary); a collapsed X
    // (var = 0) left s at 1, with no gradient.
    const auto scaled = in.x_var > zero;
    const T Rx[3] = {R[0][0] * in.x_mean[0] + R[0][1] * in.x_mean[1] + R[0][2] * in.x_mean[2],
                     R[1][0] * in.x_mean[0] + R[1][1] * in.x_mean[1] + R[1][2] * in.x_mean[2],
                     R[2][0] * in.x_mean[0] + R[2][1] * in.x_mean[1] + R[2][2] * in.x_mean[2]};
    const T grad_s_total = in.grad_s - (in.grad_t[0] * Rx[0] + in.grad_t[1] * Rx[1] + in.grad_t[2] * Rx[2]);
    const T f = grad_s_total / in.x_var;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) G[i][j] = select(scaled, G[i][j] + f * R[i][j], G[i][j]);
    grad_var = select(scaled, -grad_s_total * in.s / in.x_var, zero);
  }
  const T inv_w = select(in.W > zero, one / in.W, zero);
  c.g00 = G[0][0], c.g01 = G[0][1], c.g02 = G[0][2], c.g10 = G[1][0], c.g11 = G[1][1], c.g12 = G[1][2];
  c.g20 = G[2][0], c.g21 = G[2][1], c.g22 = G[2][2];
  c.grad_var = grad_var, c.two_gv = T(2.0) * grad_var;
  c.ax0 = inv_w * grad_x_mean[0], c.ax1 = inv_w * grad_x_mean[1], c.ax2 = inv_w * grad_x_mean[2];
  c.ay0 = inv_w * in.grad_t[0], c.ay1 = inv_w * in.grad_t[1], c.ay2 = inv_w * in.grad_t[2];
  c.mx0 = in.x_mean[0], c.mx1 = in.x_mean[1], c.mx2 = in.x_mean[2];
  c.my0 = in.y_mean[0], c.my1 = in.y_mean[1], c.my2 = in.y_mean[2];
}

// One point's gradients from its centred coordinates x, y and weight wp: o[0..2] = dL/dx_p,
// o[3..5] = dL/dy_p, and with kWeighted o[6] = dL/dw_p (before masking). Written once for
// double and lane vectors (kabsch_lanes.h), so both loops round alike.
template <bool kWeighted, typename T>
PROCRUSTES_HD void kabsch_point_backward(const KabschPointGradientsOf<T>& c, T x0, T x1, T x2, T y0, T y1, T y2,
                                         T wp, T (&o)[7]) {
  // G^T y and G x: the covariance's gradient pulled back to the centred points.
  const T gty0 = c.g00 * y0 + c.g10 * y1 + c.g20 * y2;
  const T gty1 = c.g01 * y0 + c.g11 * y1 + c.g21 * y2;
  const T gty2 = c.g02 * y0 + c.g12 * y1 + c.g22 * y2;
  const T gx0 = c.g00 * x0 + c.g01 * x1 + c.g02 * x2;
  const T gx1 = c.g10 * x0 + c.g11 * x1 + c.g12 * x2;
  const T gx2 = c.g20 * x0 + c.g21 * x1 + c.g22 * x2;
  o[0] = gty0 + c.two_gv * x0 + c.ax0, o[1] = gty1 + c.two_gv * x1 + c.ax1, o[2] = gty2 + c.two_gv * x2 + c.ax2;
  o[3] = gx0 + c.ay0, o[4] = gx1 + c.ay1, o[5] = gx2 + c.ay2;
  if constexpr (kWeighted) {  // (without weights w_p = 1, and 1 * v is v exactly)
    for (int k = 0; k < 6; ++k) o[k] = wp * o[k];
    o[6] = y0 * gx0 + y1 * gx1 + y2 * gx2 + c.grad_var * (x0 * x0 + x1 * x1 + x2 * x2) + x0 * c.ax0 + x1 * c.ax1 +
           x2 * c.ax2 + y0 * c.ay0 + y1 * c.ay1 + y2 * c.ay2;
  }
}

// Gradients of one item, in one pass over its points, given kabsch_point_gradients_of. kMask: the
// item holds a zero weight (m.masked, points.h); kWeighted: weights were given (without, w and
// grad_w are null and every w_p is 1, so the compiler drops the weight loads and products:
// with several instantiations of this loop gcc no longer unswitched it on w == nullptr by
// itself, which cost the unweighted backward 20 % more instructions, measured with callgrind).
template <bool kMask, bool kWeighted, typename scalar_t>
PROCRUSTES_HD void kabsch_backward_points(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                          const KabschPointGradients& c_in, scalar_t* grad_X, scalar_t* grad_Y,
                                          scalar_t* grad_w) {
  // A local copy: the stores to grad_X below cannot alias it, so its fields stay in registers.
  const KabschPointGradients c = c_in;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = kWeighted ? load_weight(w, p) : 1.0;
    // Masked points: centred coordinates 0, so every gradient below is wp * (finite) = 0.
    const double x0 = masked_if<kMask>(wp, static_cast<double>(X[3 * p]) - c.mx0),
                 x1 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]) - c.mx1),
                 x2 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]) - c.mx2);
    const double y0 = masked_if<kMask>(wp, static_cast<double>(Y[3 * p]) - c.my0),
                 y1 = masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 1]) - c.my1),
                 y2 = masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 2]) - c.my2);
    double o[7];
    kabsch_point_backward<kWeighted>(c, x0, x1, x2, y0, y1, y2, wp, o);
    for (int k = 0; k < 3; ++k) {
      grad_X[3 * p + k] = static_cast<scalar_t>(o[k]);
      grad_Y[3 * p + k] = static_cast<scalar_t>(o[3 + k]);
    }
    // A zero weight is a mask, not a variable: its gradient is 0 (docs/api.md).
    if (kWeighted && grad_w != nullptr) grad_w[p] = static_cast<scalar_t>(masked_if<kMask>(wp, o[6]));
  }
}

// The point loop of one item, the instantiation for its weights and masks. grad_w is given
// exactly when w is (as both launchers do).
template <typename scalar_t>
PROCRUSTES_HD void kabsch_backward_item_points(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                               const KabschPointGradients& c, bool masked, scalar_t* grad_X,
                                               scalar_t* grad_Y, scalar_t* grad_w) {
  if (w == nullptr)
    kabsch_backward_points<false, false>(X, Y, w, P, c, grad_X, grad_Y, grad_w);
  else if (!masked)
    kabsch_backward_points<false, true>(X, Y, w, P, c, grad_X, grad_Y, grad_w);
  else
    kabsch_backward_points<true, true>(X, Y, w, P, c, grad_X, grad_Y, grad_w);
}

}  // namespace core
}  // namespace procrustes
