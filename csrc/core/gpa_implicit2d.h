// The implicit backward of GPA for one sequence of 2-D points: the compiled twin of
// procrustes/gpa_implicit_nd.py at D = 2 (derivation: docs/derivations.md, section 7), run by
// the op gpa_implicit_backward for aligned (B, F, P, 2). It is gpa_implicit.h with k = 1: so(2)
// is one-dimensional, so every frame has one multiplier and every block is a scalar.
//
// With Omega_i = lambda_i J, J = [[0, -1], [1, 0]] (the 2-D counterpart of [lambda]x; the
// torch code's orthonormal basis element is -J / sqrt(2), so its system is this one over 2
// and its lambda this one times -sqrt(2), the gradient being the same), the gauge-reduced
// system H lambda = -u on frames 2..F reads
//   H_ik = delta_ik Delta_i - sum_p b_ip . b_kp,   Delta_i = sum_p w_ip m_p . a_ip,
//   u_i = sum_p a_ip x v_ip + [G_R,i R_i^T]_10 - [G_R,i R_i^T]_01 + t_i x g_t,i,
// b_ip = w_ip a_ip / sqrt(W_p) and a x v = a0 v1 - a1 v0. It is solved by gpa_implicit.h's
// implicit_iterative_solve (conjugate gradients preconditioned by H's diagonal, the same shift,
// stopping rule, refinement and vouching by backward error). There is no compiled direct
// solve in 2-D: a sequence the iterative one cannot vouch for comes back kImplicitUnsolved, and
// the Python code redoes it densely (gpa_implicit_nd).
#pragma once

#include "gpa_implicit.h"

namespace procrustes {
namespace core {

// The scratch of one 2-D sequence, in gpa_implicit.h's ImplicitScratch with k = 1 sizes: A, V
// 2FP; b 2nP (rows b[i][x][p]); m, mw, z, tq 2P; v_sum, g_c 2F; u, lam, W_frame F; Delta,
// H_diag, Linv (1 / sqrt(H_ii + eps)) and the solve's vectors n. No matrix, zx or inv_diag.
PROCRUSTES_HD int64_t implicit2d_scratch_at(double* base, int64_t F, int64_t P, ImplicitScratch& s) {
  const int64_t n = F > 1 ? F - 1 : 0;
  int64_t at = 0;
  s.A = implicit_take(base, at, 2 * F * P);
  s.b = implicit_take(base, at, 2 * n * P);
  s.m = implicit_take(base, at, 2 * P);
  s.mw = implicit_take(base, at, 2 * P);
  s.inv_W = implicit_take(base, at, P);
  s.inv_sqrt_W = implicit_take(base, at, P);
  s.z = implicit_take(base, at, 2 * P);
  s.V = implicit_take(base, at, 2 * F * P);
  s.v_sum = implicit_take(base, at, 2 * F);
  s.u = implicit_take(base, at, F);
  s.lam = implicit_take(base, at, F);
  s.g_c = implicit_take(base, at, 2 * F);
  s.W_frame = implicit_take(base, at, F);
  s.Delta = implicit_take(base, at, n);
  s.H_diag = implicit_take(base, at, n);
  s.Linv = implicit_take(base, at, n);
  s.lam0 = implicit_take(base, at, n);
  s.y = implicit_take(base, at, n);
  s.r = implicit_take(base, at, n);
  s.x = implicit_take(base, at, n);
  s.step = implicit_take(base, at, n);
  s.image = implicit_take(base, at, n);
  s.tq = implicit_take(base, at, 2 * P);
  s.inv_diag = nullptr;
  s.zx = nullptr;
  s.matrix = nullptr;
  return at;
}

PROCRUSTES_HD int64_t implicit2d_doubles(int64_t F, int64_t P) {
  ImplicitScratch unused;
  return implicit2d_scratch_at(nullptr, F, P, unused);
}

// out = V V^T x, the coupling through the mean: (V^T x)_p = sum_i x_i b_ip, (V t)_i = sum_p b_ip . t_p.
PROCRUSTES_HD void implicit2d_coupled(const ImplicitScratch& s, int64_t n, int64_t P, const double* __restrict__ x,
                                      double* __restrict__ out) {
  double* __restrict__ t0 = s.tq;
  double* __restrict__ t1 = s.tq + P;
  for (int64_t p = 0; p < 2 * P; ++p) s.tq[p] = 0.0;
  for (int64_t i = 0; i < n; ++i) {
    const double* __restrict__ b0 = s.b + 2 * P * i;
    const double* __restrict__ b1 = b0 + P;
    const double xi = x[i];
    for (int64_t p = 0; p < P; ++p) t0[p] += xi * b0[p], t1[p] += xi * b1[p];
  }
  for (int64_t i = 0; i < n; ++i) {
    const double* b0 = s.b + 2 * P * i;
    out[i] = implicit_dot(b0, t0, P) + implicit_dot(b0 + P, t1, P);
  }
}

// ImplicitSystem3's counterpart (gpa_implicit.h) for k = 1. H is symmetric in 2-D, so the
// factored and the unshifted system differ by eps I only.
struct ImplicitSystem2 {
  static constexpr int kDof = 1;
  const ImplicitScratch& s;
  int64_t n, P;
  double eps;
  // 1 / sqrt(H_ii + eps), applied twice: 1 / (H_ii + eps) itself overflows where eps is tiny
  // (an all-zero sequence), as ImplicitSystem3's L^{-1} explains.
  PROCRUSTES_HD bool factor() const {
    for (int64_t i = 0; i < n; ++i) {
      const double d = s.H_diag[i] + eps;
      if (!(d > 0.0)) return false;
      s.Linv[i] = 1.0 / std::sqrt(d);
      if (!std::isfinite(s.Linv[i])) return false;
    }
    return true;
  }
  PROCRUSTES_HD void precondition(const double* r, double* z) const {
    for (int64_t i = 0; i < n; ++i) z[i] = s.Linv[i] * (s.Linv[i] * r[i]);
  }
  // (Delta + eps I - V V^T) x.
  PROCRUSTES_HD void apply(const double* x, double* out) const {
    implicit2d_coupled(s, n, P, x, out);
    for (int64_t i = 0; i < n; ++i) out[i] = (s.Delta[i] + eps) * x[i] - out[i];
  }
  // u + (H + eps I) lam0 (returned, squared) and u + H lam0 (into `unshifted`).
  PROCRUSTES_HD double true_residuals(const double* lam0, double* unshifted) const {
    implicit2d_coupled(s, n, P, lam0, unshifted);
    double factored2 = 0.0;
    for (int64_t i = 0; i < n; ++i) {
      const double u = s.u[1 + i], coupled = unshifted[i];
      const double f = u + (s.Delta[i] + eps) * lam0[i] - coupled;
      factored2 += f * f;
      unshifted[i] = u + s.Delta[i] * lam0[i] - coupled;
    }
    return factored2;
  }
};

// gpa_implicit.h's implicit_frame_pass in 2-D: A, V, v_sum, u, dL/dc, b, Delta and H's diagonal
// (returned: the sum of its squares).
template <typename T>
PROCRUSTES_HD double implicit2d_frame_pass(const ImplicitInputs<T>& in, int64_t F, int64_t P, double down, bool center,
                                           const ImplicitScratch& s, double* V) {
  double diagonal = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    double* b0 = s.b + 2 * P * (i > 0 ? i - 1 : 0);  // written for frames 2..F only
    double* b1 = b0 + P;
    double u = 0.0, vs0 = 0.0, vs1 = 0.0;
    for (int64_t p = 0; p < P; ++p) {
      const int64_t k = P * i + p;
      const double wp = implicit_weight(in.w, k);
      const bool keep = wp != 0.0;
      const double x0 = static_cast<double>(in.aligned[2 * k]) * down,
                   x1 = static_cast<double>(in.aligned[2 * k + 1]) * down;
      const double a0 = keep ? x0 : 0.0, a1 = keep ? x1 : 0.0;
      s.A[2 * k] = a0, s.A[2 * k + 1] = a1;
      if (V != nullptr) {
        double v0 = 0.0, v1 = 0.0;
        if (in.g_aligned != nullptr)
          v0 = static_cast<double>(in.g_aligned[2 * k]), v1 = static_cast<double>(in.g_aligned[2 * k + 1]);
        if (in.g_mean != nullptr) {
          v0 += wp * (static_cast<double>(in.g_mean[2 * p]) * s.inv_W[p]);
          v1 += wp * (static_cast<double>(in.g_mean[2 * p + 1]) * s.inv_W[p]);
        }
        V[2 * k] = v0, V[2 * k + 1] = v1;
        vs0 += v0, vs1 += v1;
        const bool used = keep || v0 != 0.0 || v1 != 0.0;  // as in 3-D: an unused masked point adds nothing
        u += used ? x0 * v1 - x1 * v0 : 0.0;
      }
      if (i > 0) {
        const double scale = wp * s.inv_sqrt_W[p];
        b0[p] = a0 * scale, b1[p] = a1 * scale;
      }
    }
    const T* R = in.R + 4 * i;
    const double r00 = R[0], r01 = R[1], r10 = R[2], r11 = R[3];
    if (in.g_R != nullptr) {  // <J, G R^T> = (G R^T)_10 - (G R^T)_01
      const T* G = in.g_R + 4 * i;
      const double g00 = G[0] * down, g01 = G[1] * down, g10 = G[2] * down, g11 = G[3] * down;
      u += (g10 * r00 + g11 * r01) - (g00 * r10 + g01 * r11);
    }
    double gc0 = 0.0, gc1 = 0.0;
    if (in.g_t != nullptr && center) {
      const double gt0 = in.g_t[2 * i], gt1 = in.g_t[2 * i + 1];
      u += (in.t[2 * i] * down) * gt1 - (in.t[2 * i + 1] * down) * gt0;
      gc0 = -(r00 * gt0 + r10 * gt1), gc1 = -(r01 * gt0 + r11 * gt1);
    }
    s.u[i] = u;
    s.g_c[2 * i] = gc0, s.g_c[2 * i + 1] = gc1;
    s.v_sum[2 * i] = vs0, s.v_sum[2 * i + 1] = vs1;
    if (i == 0) continue;
    const double Delta = implicit_dot(b0, s.mw, P) + implicit_dot(b1, s.mw + P, P);
    const double Hii = Delta - (implicit_dot(b0, b0, P) + implicit_dot(b1, b1, P));
    s.Delta[i - 1] = Delta;
    s.H_diag[i - 1] = Hii;
    diagonal += Hii * Hii;
  }
  return diagonal;
}

// dL/dS_kp = R_k^T (v_kp + w_kp (z_p + lambda_k J m_p)) + w_kp h_k / W_k, with h_k (centring)
// = dL/dc_k - R_k^T (sum_q w_kq (z_q + lambda_k J m_q) + sum_q v_kq) and
// z_p = -sum_i w_ip lambda_i J a_ip / W_p: gpa_implicit.h's implicit_vjp with Lambda = lambda J.
template <typename T>
PROCRUSTES_HD void implicit2d_vjp(const ImplicitInputs<T>& in, int64_t F, int64_t P, bool center,
                                  const ImplicitScratch& s, const double* V, T* grad_S) {
  for (int64_t k = 0; k < 2 * P; ++k) s.z[k] = 0.0;
  for (int64_t i = 1; i < F; ++i) {
    const double l = s.lam[i];
    for (int64_t p = 0; p < P; ++p) {
      const double wl = implicit_weight(in.w, P * i + p) * l;
      const double* a = s.A + 2 * (P * i + p);
      s.z[2 * p] += wl * a[1], s.z[2 * p + 1] -= wl * a[0];
    }
  }
  double wz0 = 0.0, wz1 = 0.0, wm0 = 0.0, wm1 = 0.0;  // sum_q w_kq z_q and sum_q w_kq m_q: one pair without weights
  for (int64_t p = 0; p < P; ++p) {
    s.z[2 * p] *= s.inv_W[p], s.z[2 * p + 1] *= s.inv_W[p];
    if (in.w == nullptr) wz0 += s.z[2 * p], wz1 += s.z[2 * p + 1], wm0 += s.m[2 * p], wm1 += s.m[2 * p + 1];
  }
  for (int64_t i = 0; i < F; ++i) {
    const T* R = in.R + 4 * i;
    const double r00 = R[0], r01 = R[1], r10 = R[2], r11 = R[3];
    const double l = s.lam[i];
    double h0 = 0.0, h1 = 0.0;
    if (center) {
      if (in.w != nullptr) {
        wz0 = wz1 = wm0 = wm1 = 0.0;
        for (int64_t p = 0; p < P; ++p) {
          const double wp = static_cast<double>(in.w[P * i + p]);
          wz0 += wp * s.z[2 * p], wz1 += wp * s.z[2 * p + 1];
          wm0 += wp * s.m[2 * p], wm1 += wp * s.m[2 * p + 1];
        }
      }
      const double q0 = wz0 - l * wm1 + s.v_sum[2 * i], q1 = wz1 + l * wm0 + s.v_sum[2 * i + 1];
      const double inv = implicit_reciprocal(s.W_frame[i]);
      h0 = (s.g_c[2 * i] - (r00 * q0 + r10 * q1)) * inv;
      h1 = (s.g_c[2 * i + 1] - (r01 * q0 + r11 * q1)) * inv;
    }
    for (int64_t p = 0; p < P; ++p) {
      const int64_t k = P * i + p;
      const double wp = implicit_weight(in.w, k);
      double q0 = wp * (s.z[2 * p] - l * s.m[2 * p + 1]), q1 = wp * (s.z[2 * p + 1] + l * s.m[2 * p]);
      if (V != nullptr) q0 += V[2 * k], q1 += V[2 * k + 1];
      grad_S[2 * k] = static_cast<T>(r00 * q0 + r10 * q1 + wp * h0);
      grad_S[2 * k + 1] = static_cast<T>(r01 * q0 + r11 * q1 + wp * h1);
    }
  }
}

// dL/dS of one 2-D sequence into grad_S (in the scratch of implicit2d_scratch_at); the status is
// kImplicitSolvedIterative, kImplicitSolvedDense for F = 1 (nothing to solve, as in 3-D), or
// kImplicitUnsolved (grad_S NaN) where the iterative solve cannot vouch for the sequence.
template <typename T>
PROCRUSTES_HD int gpa_implicit2d_sequence(const ImplicitInputs<T>& in, int64_t F, int64_t P, bool center,
                                          const ImplicitScratch& s, T* grad_S) {
  const int64_t n = F - 1;
  const double down = implicit_down<2>(in.aligned, in.w, F, P);
  implicit_weights<2>(in, F, P, down, s);
  double* V = (in.g_aligned != nullptr || in.g_mean != nullptr) ? s.V : nullptr;
  const double norm_H = std::sqrt(implicit2d_frame_pass(in, F, P, down, center, s, V));
  s.lam[0] = 0.0;
  int status = kImplicitSolvedDense;
  if (n > 0) {
    const double eps = implicit_shift(norm_H);
    const bool solved = std::isfinite(eps) && implicit_iterative_solve(ImplicitSystem2{s, n, P, eps}, s, norm_H);
    status = solved ? kImplicitSolvedIterative : kImplicitUnsolved;
  }
  if (status == kImplicitUnsolved) {
    fill_nan(grad_S, 2 * F * P);
    return kImplicitUnsolved;
  }
  implicit2d_vjp(in, F, P, center, s, V, grad_S);
  return status;
}

}  // namespace core
}  // namespace procrustes
