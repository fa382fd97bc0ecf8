// One Procrustes step of a frame against a fixed reference: the differentiable part of the
// GPA layer's one_step backward mode (docs/gpa.md), forward and backward, for points in D = 2
// or 3 dimensions. Every routine is a template on D, as gpa.h's: only the nearest rotation and
// its derivative differ (polar3.h's SVD for D = 3, kabsch2d.h's closed form for D = 2), and
// both sit behind StepRotation<D>.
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

#include "gpa.h"
#include "kabsch2d.h"
#include "layout.h"
#include "macros.h"
#include "mat3.h"
#include "points.h"
#include "polar3.h"

namespace procrustes {
namespace core {

// What the backward needs of R = Pi(C) to form G_C from dL/dR: the saved SVD factors for
// D = 3; for D = 2 the closed form itself, recomputed from the saved C (the same
// kabsch2d_rotation call as the forward's, so the same numbers).
template <int D>
struct StepRotation;

template <>
struct StepRotation<3> {
  double V[3][3], sigma_p[3];
  PROCRUSTES_HD SmallMat<3> vjp(const SmallMat<3>& G, const SmallMat<3>& R) const {
    SmallMat<3> out;
    polar3_vjp_of(G.a, R.a, V, sigma_p, out.a);
    return out;
  }
};

template <>
struct StepRotation<2> {
  Kabsch2dRotation rot;
  PROCRUSTES_HD static StepRotation of(const SmallMat<2>& C) {
    Kabsch2dState m;
    m.m00 = C.a[0][0], m.m01 = C.a[0][1], m.m10 = C.a[1][0], m.m11 = C.a[1][1];
    return {kabsch2d_rotation(m, false)};
  }
  PROCRUSTES_HD SmallMat<2> matrix() const {
    SmallMat<2> R;
    rot.matrix(R.a);
    return R;
  }
  PROCRUSTES_HD SmallMat<2> vjp(const SmallMat<2>& G, const SmallMat<2>&) const {
    double gM[4];
    kabsch2d_rotation_vjp(rot, G.a[0][0], G.a[0][1], G.a[1][0], G.a[1][1], gM);
    SmallMat<2> out;
    out.a[0][0] = gM[0], out.a[0][1] = gM[1], out.a[1][0] = gM[2], out.a[1][1] = gM[3];
    return out;
  }
};

// Weighted centroid (0 for an empty frame) and weight sum; whether some weight is zero.
template <int D, bool kMask, typename scalar_t>
PROCRUSTES_HD void gpa_step_centroid(const scalar_t* X, const scalar_t* w, int64_t P, double (&c)[D], double& W,
                                     bool& zero) {
  double s[D], sum = 0.0;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) s[k] = 0.0;
  bool any_zero = false;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    any_zero = any_zero || wp == 0.0;
    sum += wp;
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) s[k] += wp * masked_if<kMask>(wp, static_cast<double>(X[D * p + k]));
  }
  W = sum;
  zero = any_zero;
  const double inv = sum > 0.0 ? 1.0 / sum : 0.0;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) c[k] = s[k] * inv;
}

// sum_p w_p m_p (x_p - c)^T.
template <int D, bool kMask, typename scalar_t>
PROCRUSTES_HD SmallMat<D> gpa_step_moments(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P,
                                           const double (&c)[D]) {
  SmallMat<D> C;
  // 3-D with nine named accumulators, as gpa.h's gpa_frame_covariance and for its reason (gcc
  // 12 -O3 vectorises the array form differently).
  if constexpr (D == 3) {
    double c00 = 0, c01 = 0, c02 = 0, c10 = 0, c11 = 0, c12 = 0, c20 = 0, c21 = 0, c22 = 0;
    for (int64_t p = 0; p < P; ++p) {
      const double wp = load_weight(w, p);
      const double x0 = masked_if<kMask>(wp, static_cast<double>(X[3 * p]) - c[0]),
                   x1 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 1]) - c[1]),
                   x2 = masked_if<kMask>(wp, static_cast<double>(X[3 * p + 2]) - c[2]);
      const double m0 = wp * masked_if<kMask>(wp, static_cast<double>(m[3 * p])),
                   m1 = wp * masked_if<kMask>(wp, static_cast<double>(m[3 * p + 1])),
                   m2 = wp * masked_if<kMask>(wp, static_cast<double>(m[3 * p + 2]));
      c00 += m0 * x0, c01 += m0 * x1, c02 += m0 * x2;
      c10 += m1 * x0, c11 += m1 * x1, c12 += m1 * x2;
      c20 += m2 * x0, c21 += m2 * x1, c22 += m2 * x2;
    }
    C.a[0][0] = c00, C.a[0][1] = c01, C.a[0][2] = c02, C.a[1][0] = c10, C.a[1][1] = c11, C.a[1][2] = c12;
    C.a[2][0] = c20, C.a[2][1] = c21, C.a[2][2] = c22;
    return C;
  }
  double acc[D * D];  // a local array, not the returned struct, which gcc keeps in memory
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) acc[k] = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    double x[D], mp[D];
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      x[k] = masked_if<kMask>(wp, static_cast<double>(X[D * p + k]) - c[k]);
      mp[k] = wp * masked_if<kMask>(wp, static_cast<double>(m[D * p + k]));
    }
    PROCRUSTES_UNROLL
    for (int r = 0; r < D; ++r) {
      PROCRUSTES_UNROLL
      for (int k = 0; k < D; ++k) acc[D * r + k] += mp[r] * x[k];
    }
  }
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) C.a[k / D][k % D] = acc[k];
  return C;
}

template <int D>
PROCRUSTES_HD bool gpa_step_finite(const SmallMat<D>& C, const double (&c)[D], double W) {
  double total = W;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) total += C.a[k / D][k % D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) total += c[k];
  return std::isfinite(total);
}

// Weighted centroid c (0 for an empty frame), its weight sum W, whether the frame holds a zero
// weight (`masked`), and the covariance with m; `finite` is false iff the frame's unmasked
// points, weights or reference are not. As kabsch_moments: the centroid pass runs plain, the
// covariance pass masks where the frame has a zero weight, and only a non-finite result there
// repeats the centroid pass masked.
template <int D, typename scalar_t>
PROCRUSTES_HD SmallMat<D> gpa_step_covariance(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P,
                                              double (&c)[D], double& W, bool& masked, bool& finite) {
  gpa_step_centroid<D, false>(X, w, P, c, W, masked);
  SmallMat<D> C = masked ? gpa_step_moments<D, true>(X, w, m, P, c) : gpa_step_moments<D, false>(X, w, m, P, c);
  finite = gpa_step_finite<D>(C, c, W);
  if (!finite && masked) {
    gpa_step_centroid<D, true>(X, w, P, c, W, masked);
    C = gpa_step_moments<D, true>(X, w, m, P, c);
    finite = gpa_step_finite<D>(C, c, W);
  }
  return C;
}

template <int D, bool kMask, typename scalar_t>
PROCRUSTES_HD void gpa_step_backward_points(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P,
                                            const scalar_t* grad_aligned, const SmallMat<D>& grad_R,
                                            const double (&grad_t)[D], const SmallMat<D>& R,
                                            const StepRotation<D>& rotation, const double (&c)[D], double W,
                                            scalar_t* grad_X, scalar_t* grad_w) {
  // dL/dR total = G_R + sum_p v_p x~_p^T - g_t c^T
  SmallMat<D> GR = grad_R;
  for (int64_t p = 0; p < P; ++p) {
    // A masked point whose output is unused (v_p = 0) adds exactly nothing, whatever x_p holds.
    bool unused = kMask && load_weight(w, p) == 0.0;
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) unused = unused && static_cast<double>(grad_aligned[D * p + k]) == 0.0;
    double x[D];
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) x[k] = unused ? 0.0 : static_cast<double>(X[D * p + k]) - c[k];
    PROCRUSTES_UNROLL
    for (int i = 0; i < D; ++i) {
      const double v = static_cast<double>(grad_aligned[D * p + i]);
      PROCRUSTES_UNROLL
      for (int j = 0; j < D; ++j) GR.a[i][j] += v * x[j];
    }
  }
  PROCRUSTES_UNROLL
  for (int i = 0; i < D; ++i) {
    PROCRUSTES_UNROLL
    for (int j = 0; j < D; ++j) GR.a[i][j] -= grad_t[i] * c[j];
  }
  const SmallMat<D> GC = rotation.vjp(GR, R);
  // First pass: dL/dx~ (kept in grad_X) and its sum.
  double sum_gx[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) sum_gx[k] = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    double v[D], mp[D];
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      v[k] = static_cast<double>(grad_aligned[D * p + k]);
      mp[k] = masked_if<kMask>(wp, static_cast<double>(m[D * p + k]));
    }
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      // (R^T v)_k + w_p (G_C^T m_p)_k
      double rv = R.a[0][k] * v[0], gm = GC.a[0][k] * mp[0];
      PROCRUSTES_UNROLL
      for (int j = 1; j < D; ++j) rv += R.a[j][k] * v[j], gm += GC.a[j][k] * mp[j];
      const double g = rv + wp * gm;
      sum_gx[k] += g;
      grad_X[D * p + k] = static_cast<scalar_t>(g);
    }
    if (grad_w != nullptr) {
      double xt[D];
      PROCRUSTES_UNROLL
      for (int k = 0; k < D; ++k) xt[k] = masked_if<kMask>(wp, static_cast<double>(X[D * p + k]) - c[k]);
      double gx[D];
      PROCRUSTES_UNROLL
      for (int i = 0; i < D; ++i) {
        gx[i] = GC.a[i][0] * xt[0];
        PROCRUSTES_UNROLL
        for (int j = 1; j < D; ++j) gx[i] += GC.a[i][j] * xt[j];
      }
      double dot = mp[0] * gx[0];
      PROCRUSTES_UNROLL
      for (int i = 1; i < D; ++i) dot += mp[i] * gx[i];
      grad_w[p] = static_cast<scalar_t>(dot);  // m_p . (G_C x~_p): 0 where masked
    }
  }
  double h[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) {
    double rt = R.a[0][k] * grad_t[0];
    PROCRUSTES_UNROLL
    for (int j = 1; j < D; ++j) rt += R.a[j][k] * grad_t[j];
    h[k] = -rt - sum_gx[k];
  }
  const double inv_W = W > 0.0 ? 1.0 / W : 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = load_weight(w, p);
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k)
      grad_X[D * p + k] = static_cast<scalar_t>(static_cast<double>(grad_X[D * p + k]) + wp * inv_W * h[k]);
    if (grad_w != nullptr) {
      double xh = (static_cast<double>(X[D * p]) - c[0]) * h[0];
      PROCRUSTES_UNROLL
      for (int k = 1; k < D; ++k) xh += (static_cast<double>(X[D * p + k]) - c[k]) * h[k];
      // A zero weight is a mask, not a variable: its gradient is 0 (docs/api.md).
      grad_w[p] = static_cast<scalar_t>(masked_if<kMask>(wp, static_cast<double>(grad_w[p]) + xh * inv_W));
    }
  }
}

// The gradients of one frame; `masked` (saved by the forward): the frame holds a zero weight.
template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_step_backward_frame(const scalar_t* X, const scalar_t* w, const scalar_t* m, int64_t P,
                                           const scalar_t* grad_aligned, const SmallMat<D>& grad_R,
                                           const double (&grad_t)[D], const SmallMat<D>& R,
                                           const StepRotation<D>& rotation, const double (&c)[D], double W,
                                           bool masked, scalar_t* grad_X, scalar_t* grad_w) {
  if (masked)
    gpa_step_backward_points<D, true>(X, w, m, P, grad_aligned, grad_R, grad_t, R, rotation, c, W, grad_X, grad_w);
  else
    gpa_step_backward_points<D, false>(X, w, m, P, grad_aligned, grad_R, grad_t, R, rotation, c, W, grad_X, grad_w);
}

// The saved factors of one frame: (StepFactors::kRows, 3) for D = 3, (Step2dFactors::kRows, 2)
// for D = 2 (layout.h).
template <int D>
PROCRUSTES_HD constexpr int64_t gpa_step_factor_size() {
  return D == 2 ? Step2dFactors::kRows * Step2dFactors::kCols : 3 * StepFactors::kRows;
}

template <int D>
struct StepSaved {
  StepRotation<D> rotation;
  double c[D];
  double W;
  bool masked;
};

template <int D>
PROCRUSTES_HD StepSaved<D> gpa_step_load(const double* f) {
  StepSaved<D> s;
  if constexpr (D == 3) {
    const StepFactors sf = StepFactors::load(f);
    for (int k = 0; k < 9; ++k) s.rotation.V[k / 3][k % 3] = sf.polar.V(k / 3, k % 3);
    for (int k = 0; k < 3; ++k) s.rotation.sigma_p[k] = sf.polar.sigma_p(k), s.c[k] = sf.centroid(k);
    s.W = sf.weight_sum, s.masked = sf.masked;
  } else {
    const Step2dFactors sf = Step2dFactors::load(f);
    SmallMat<2> C;
    for (int k = 0; k < 4; ++k) C.a[k / 2][k % 2] = sf.C[k / 2][k % 2];
    s.rotation = StepRotation<2>::of(C);
    s.c[0] = sf.centroid[0], s.c[1] = sf.centroid[1];
    s.W = sf.weight_sum, s.masked = sf.masked;
  }
  return s;
}

// The rotation and saved factors of a frame whose covariance C is finite.
template <int D>
PROCRUSTES_HD SmallMat<D> gpa_step_fit(const SmallMat<D>& C, const double (&c)[D], double W, bool masked, double* f) {
  if constexpr (D == 3) {
    const Polar3 polar = polar3(as_mat3(C), false);
    StepFactors{{polar.V, polar.sigma_p}, Vec3(c[0], c[1], c[2]), W, masked}.store(f);
    SmallMat<3> R;
    for (int k = 0; k < 9; ++k) R.a[k / 3][k % 3] = polar.R(k / 3, k % 3);
    return R;
  } else {
    Step2dFactors sf;
    for (int k = 0; k < 4; ++k) sf.C[k / 2][k % 2] = C.a[k / 2][k % 2];
    sf.centroid[0] = c[0], sf.centroid[1] = c[1], sf.weight_sum = W, sf.masked = masked;
    sf.store(f);
    return StepRotation<2>::of(C).matrix();
  }
}

// The forward of frame n = B * F index straight from the op's buffers (the CUDA kernel's and the
// 2-D CPU loop's unit; the 3-D CPU launcher interleaves the SVDs instead): aligned, R, t and the
// factors, NaN throughout for a non-finite frame.
template <int D, typename T>
PROCRUSTES_HD void gpa_step_forward_item(const T* S, const T* w, const T* mean, int64_t n, int64_t F, int64_t P,
                                         T* aligned, T* R, T* t, double* factors) {
  constexpr int64_t kF = gpa_step_factor_size<D>();
  double c[D], W;
  bool masked, finite;
  const SmallMat<D> C = gpa_step_covariance<D>(S + D * P * n, w == nullptr ? nullptr : w + P * n,
                                               mean + D * P * (n / F), P, c, W, masked, finite);
  if (!finite) {
    fill_nan(R + D * D * n, D * D);
    fill_nan(aligned + D * P * n, D * P);
    fill_nan(t + D * n, D);
    fill_nan(factors + kF * n, kF);
    return;
  }
  const SmallMat<D> Rn = gpa_step_fit<D>(C, c, W, masked, factors + kF * n);
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) R[D * D * n + k] = static_cast<T>(Rn.a[k / D][k % D]);
  gpa_write_pose<D>(S + D * P * n, c, Rn, 1.0, P, aligned + D * P * n, t + D * n);
}

template <int D, typename T>
PROCRUSTES_HD SmallMat<D> load_small(const T* p) {
  SmallMat<D> M;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) M.a[k / D][k % D] = static_cast<double>(p[k]);
  return M;
}

// The backward of frame n straight from the op's buffers (both launchers' unit of work).
template <int D, typename T>
PROCRUSTES_HD void gpa_step_backward_item(const T* grad_aligned, const T* grad_R, const T* grad_t, const T* S,
                                          const T* w, const T* mean, const T* R, const double* factors, int64_t n,
                                          int64_t F, int64_t P, T* grad_S, T* grad_w) {
  const StepSaved<D> saved = gpa_step_load<D>(factors + gpa_step_factor_size<D>() * n);
  double gt[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) gt[k] = static_cast<double>(grad_t[D * n + k]);
  gpa_step_backward_frame<D>(S + D * P * n, w == nullptr ? nullptr : w + P * n, mean + D * P * (n / F), P,
                             grad_aligned + D * P * n, load_small<D>(grad_R + D * D * n), gt,
                             load_small<D>(R + D * D * n), saved.rotation, saved.c, saved.W, saved.masked,
                             grad_S + D * P * n, grad_w == nullptr ? nullptr : grad_w + P * n);
}

}  // namespace core
}  // namespace procrustes
