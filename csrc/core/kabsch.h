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

// The second pass, over the points centred on the means of `sums`.
template <bool kMask, typename scalar_t>
PROCRUSTES_HD KabschMoments kabsch_centred(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                           const KabschSums& sums) {
  KabschMoments m;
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
  m.weight_sum = W;
  m.x_mean = Vec3(mx0, mx1, mx2);
  m.y_mean = Vec3(my0, my1, my2);
  m.cov << c00, c01, c02, c10, c11, c12, c20, c21, c22;
  const double total = W + var + mx0 + mx1 + mx2 + my0 + my1 + my2 + c00 + c01 + c02 + c10 + c11 + c12 + c20 + c21 + c22;
  m.x_var = var;
  // Any NaN/Inf in the item's (unmasked) points or weights reaches this sum.
  m.finite = std::isfinite(total);
  m.negative_weight = sums.negative;
  m.masked = sums.zero;
  return m;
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

// Gradients of one item, in one pass over its points. `R`, `s` are the forward's outputs;
// `V`, `sigma_p` and `m` are what it saved. kMask: the item holds a zero weight (m.masked,
// points.h); kWeighted: weights were given (without, w and grad_w are null and every w_p is 1,
// so the compiler drops the weight loads and products: with several instantiations of this
// loop gcc no longer unswitched it on w == nullptr by itself, which cost the unweighted
// backward 20 % more instructions, measured with callgrind).
template <bool kMask, bool kWeighted, typename scalar_t>
PROCRUSTES_HD void kabsch_backward_points(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                          const Mat3& grad_R, const Vec3& grad_t, double grad_s, const Mat3& R,
                                          double s, const Mat3& V, const Vec3& sigma_p, const KabschStats& m,
                                          bool with_scale, scalar_t* grad_X, scalar_t* grad_Y, scalar_t* grad_w) {
  // t = ybar - s R xbar
  Mat3 grad_R_total = grad_R;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) grad_R_total(i, j) -= s * grad_t(i) * m.x_mean(j);
  const Vec3 grad_x_mean = -s * mul_t(R, grad_t);
  const Vec3& grad_y_mean = grad_t;
  Mat3 G = polar3_vjp(grad_R_total, R, V, sigma_p);  // dL/dM
  double grad_var = 0.0;
  if (with_scale && m.x_var > 0.0) {
    const double grad_s_total = grad_s - dot3(grad_t, mul(R, m.x_mean));
    // s = sum(sigma') / var and d sum(sigma') / dM = R (R is stationary).
    G += (grad_s_total / m.x_var) * R;
    grad_var = -grad_s_total * s / m.x_var;
  }
  const double inv_w = m.weight_sum > 0.0 ? 1.0 / m.weight_sum : 0.0;
  const double ax0 = inv_w * grad_x_mean(0), ax1 = inv_w * grad_x_mean(1), ax2 = inv_w * grad_x_mean(2);
  const double ay0 = inv_w * grad_y_mean(0), ay1 = inv_w * grad_y_mean(1), ay2 = inv_w * grad_y_mean(2);
  const double two_gv = 2.0 * grad_var;
  // Plain locals, so the per-point loop below touches no Eigen object.
  const double mx0 = m.x_mean(0), mx1 = m.x_mean(1), mx2 = m.x_mean(2);
  const double my0 = m.y_mean(0), my1 = m.y_mean(1), my2 = m.y_mean(2);
  const double g00 = G(0, 0), g01 = G(0, 1), g02 = G(0, 2), g10 = G(1, 0), g11 = G(1, 1), g12 = G(1, 2),
               g20 = G(2, 0), g21 = G(2, 1), g22 = G(2, 2);
  for (int64_t p = 0; p < P; ++p) {
    const double wp = kWeighted ? load_weight(w, p) : 1.0;
    // Masked points: centred coordinates 0, so every gradient below is wp * (finite) = 0.
    const double x0 = masked_if<kMask>(wp, static_cast<double>(X[3 * p]) - mx0),
                 x1 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]) - mx1),
                 x2 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]) - mx2);
    const double y0 = masked_if<kMask>(wp, static_cast<double>(Y[3 * p]) - my0),
                 y1 = masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 1]) - my1),
                 y2 = masked_if<kMask>(wp, static_cast<double>(Y[3 * p + 2]) - my2);
    // G^T y and G x: the covariance's gradient pulled back to the centred points.
    const double gty0 = g00 * y0 + g10 * y1 + g20 * y2;
    const double gty1 = g01 * y0 + g11 * y1 + g21 * y2;
    const double gty2 = g02 * y0 + g12 * y1 + g22 * y2;
    const double gx0 = g00 * x0 + g01 * x1 + g02 * x2;
    const double gx1 = g10 * x0 + g11 * x1 + g12 * x2;
    const double gx2 = g20 * x0 + g21 * x1 + g22 * x2;
    grad_X[3 * p] = static_cast<scalar_t>(wp * (gty0 + two_gv * x0 + ax0));
    grad_X[3 * p + 1] = static_cast<scalar_t>(wp * (gty1 + two_gv * x1 + ax1));
    grad_X[3 * p + 2] = static_cast<scalar_t>(wp * (gty2 + two_gv * x2 + ax2));
    grad_Y[3 * p] = static_cast<scalar_t>(wp * (gx0 + ay0));
    grad_Y[3 * p + 1] = static_cast<scalar_t>(wp * (gx1 + ay1));
    grad_Y[3 * p + 2] = static_cast<scalar_t>(wp * (gx2 + ay2));
    if (kWeighted && grad_w != nullptr) {
      const double gw = y0 * gx0 + y1 * gx1 + y2 * gx2 + grad_var * (x0 * x0 + x1 * x1 + x2 * x2) + x0 * ax0 +
                        x1 * ax1 + x2 * ax2 + y0 * ay0 + y1 * ay1 + y2 * ay2;
      // A zero weight is a mask, not a variable: its gradient is 0 (docs/api.md).
      grad_w[p] = static_cast<scalar_t>(masked_if<kMask>(wp, gw));
    }
  }
}

// grad_w is given exactly when w is (as both launchers do).
template <typename scalar_t>
PROCRUSTES_HD void kabsch_backward_item(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                        const Mat3& grad_R, const Vec3& grad_t, double grad_s,
                                        const Mat3& R, double s, const Mat3& V, const Vec3& sigma_p,
                                        const KabschStats& m, bool with_scale, scalar_t* grad_X,
                                        scalar_t* grad_Y, scalar_t* grad_w) {
  if (w == nullptr)
    kabsch_backward_points<false, false>(X, Y, w, P, grad_R, grad_t, grad_s, R, s, V, sigma_p, m, with_scale,
                                         grad_X, grad_Y, grad_w);
  else if (!m.masked)
    kabsch_backward_points<false, true>(X, Y, w, P, grad_R, grad_t, grad_s, R, s, V, sigma_p, m, with_scale, grad_X,
                                        grad_Y, grad_w);
  else
    kabsch_backward_points<true, true>(X, Y, w, P, grad_R, grad_t, grad_s, R, s, V, sigma_p, m, with_scale, grad_X,
                                       grad_Y, grad_w);
}

}  // namespace core
}  // namespace procrustes
