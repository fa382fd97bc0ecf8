// Weighted Kabsch / Umeyama alignment of one point-set pair, forward and backward.
//
// Convention (points as rows): aligned = s * X R^T + t minimises sum_p w_p |s R x_p + t - y_p|^2.
// Weights enter the objective once (not squared); a zero weight deletes the point. With all
// weights zero the problem is empty and the result is R = I, t = 0, s = 1 with zero gradients.
// Derivation of the backward: docs/derivations.md, section 3.
#pragma once

#include <cmath>
#include <cstdint>

#include "macros.h"
#include "polar3.h"

namespace procrustes {
namespace core {

struct KabschMoments {
  double weight_sum = 0.0;  // W = sum_p w_p
  Vec3 x_mean = Vec3::Zero();
  Vec3 y_mean = Vec3::Zero();
  Mat3 cov = Mat3::Zero();  // M = sum_p w_p (y_p - ybar)(x_p - xbar)^T
  double x_var = 0.0;       // sum_p w_p |x_p - xbar|^2
  bool finite = true;
  bool negative_weight = false;
};

template <typename scalar_t>
PROCRUSTES_HD Vec3 load_point(const scalar_t* p) {
  return Vec3(static_cast<double>(p[0]), static_cast<double>(p[1]), static_cast<double>(p[2]));
}

template <typename scalar_t>
PROCRUSTES_HD double load_weight(const scalar_t* w, int64_t p) {
  return w == nullptr ? 1.0 : static_cast<double>(w[p]);
}

// Two passes (means, then centred moments): a single raw-moment pass would cancel
// catastrophically for point sets far from the origin.
template <typename scalar_t>
PROCRUSTES_HD KabschMoments kabsch_moments(const scalar_t* X, const scalar_t* Y, const scalar_t* w,
                                           int64_t P) {
  KabschMoments m;
  Vec3 sx = Vec3::Zero(), sy = Vec3::Zero();
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    m.negative_weight = m.negative_weight || wp < 0.0;
    m.weight_sum += wp;
    sx += wp * load_point(X + 3 * p);
    sy += wp * load_point(Y + 3 * p);
  }
  if (m.weight_sum > 0.0) {
    m.x_mean = sx / m.weight_sum;
    m.y_mean = sy / m.weight_sum;
  }
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    const Vec3 xc = load_point(X + 3 * p) - m.x_mean;
    const Vec3 yc = load_point(Y + 3 * p) - m.y_mean;
    m.cov += (wp * yc) * xc.transpose();
    m.x_var += wp * xc.squaredNorm();
  }
  // Any NaN/Inf in the item's points or weights reaches one of these sums.
  m.finite = std::isfinite(m.cov.sum() + m.x_mean.sum() + m.y_mean.sum() + m.x_var + m.weight_sum);
  return m;
}

struct KabschSolution {
  Polar3 polar;
  Vec3 t;
  double s;
};

PROCRUSTES_HD KabschSolution kabsch_solve(const KabschMoments& m, bool with_scale, bool allow_reflection) {
  KabschSolution sol;
  sol.polar = polar3(m.cov, allow_reflection);
  // Umeyama: s = tr(R^T M) / var(X) = sum(sigma') / var(X); a collapsed X leaves s free: use 1.
  sol.s = (with_scale && m.x_var > 0.0) ? sol.polar.sigma_p.sum() / m.x_var : 1.0;
  sol.t = m.y_mean - sol.s * (sol.polar.R * m.x_mean);
  return sol;
}

// Gradients of one item. `R`, `s`, `V`, `sigma_p` are the forward's outputs and saved factors.
template <typename scalar_t>
PROCRUSTES_HD void kabsch_backward_item(const scalar_t* X, const scalar_t* Y, const scalar_t* w, int64_t P,
                                        const Mat3& grad_R, const Vec3& grad_t, double grad_s,
                                        const Mat3& R, double s, const Mat3& V, const Vec3& sigma_p,
                                        bool with_scale, scalar_t* grad_X, scalar_t* grad_Y,
                                        scalar_t* grad_w) {
  const KabschMoments m = kabsch_moments(X, Y, w, P);
  // t = ybar - s R xbar
  const Mat3 grad_R_total = grad_R - s * grad_t * m.x_mean.transpose();
  const Vec3 grad_x_mean = -s * (R.transpose() * grad_t);
  const Vec3 grad_y_mean = grad_t;
  Mat3 grad_cov = polar3_vjp(grad_R_total, R, V, sigma_p);
  double grad_var = 0.0;
  if (with_scale && m.x_var > 0.0) {
    const double grad_s_total = grad_s - grad_t.dot(R * m.x_mean);
    // s = sum(sigma')/var and d sum(sigma') / dM = R (envelope theorem).
    grad_cov += (grad_s_total / m.x_var) * R;
    grad_var = -grad_s_total * s / m.x_var;
  }
  const double inv_w = m.weight_sum > 0.0 ? 1.0 / m.weight_sum : 0.0;
  const Vec3 ax = inv_w * grad_x_mean;
  const Vec3 ay = inv_w * grad_y_mean;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    const Vec3 xc = load_point(X + 3 * p) - m.x_mean;
    const Vec3 yc = load_point(Y + 3 * p) - m.y_mean;
    const Vec3 gx = wp * (grad_cov.transpose() * yc + 2.0 * grad_var * xc + ax);
    const Vec3 gy = wp * (grad_cov * xc + ay);
    for (int k = 0; k < 3; ++k) {
      grad_X[3 * p + k] = static_cast<scalar_t>(gx(k));
      grad_Y[3 * p + k] = static_cast<scalar_t>(gy(k));
    }
    if (grad_w != nullptr) {
      grad_w[p] = static_cast<scalar_t>(yc.dot(grad_cov * xc) + grad_var * xc.squaredNorm() + xc.dot(ax) +
                                        yc.dot(ay));
    }
  }
}

}  // namespace core
}  // namespace procrustes
