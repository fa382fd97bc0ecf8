// Signed singular value decomposition of a 3x3 matrix.
//
// M = U diag(sigma) V^T with U, V in SO(3) and sigma1 >= sigma2 >= |sigma3|, where sigma3 carries
// the sign of det(M). Keeping both factors proper is what makes the special polar factor a
// plain product (R = U V^T) and gives the "det-corrected" singular values sigma' of the
// backward for free. See docs/derivations.md, section 1.
#pragma once

#include <cmath>

#include "macros.h"
#include "exact_scale.h"
#include "mat3.h"

namespace procrustes {
namespace core {

struct SignedSvd3 {
  Mat3 U;      // proper rotation
  Mat3 V;      // proper rotation
  Vec3 sigma;  // sigma1 >= sigma2 >= |sigma3|, sign(sigma3) = sign(det M)
};

// Sweep counts: every matrix first gets kFixedColumnSweeps sweeps (nearly all random input has
// converged by then: convergence is quadratic), then more, one matrix at a time, until its
// columns are orthogonal. The count depends on each matrix alone, so a result never depends
// on its neighbours in an interleaved group (bit-identical to N = 1).
constexpr int kFixedColumnSweeps = 3;
constexpr int kMaxJacobiSweeps = 16;

PROCRUSTES_HD void swap_columns(Mat3& A, Vec3& ev, int i, int j) {
  const double e = ev(i);
  ev(i) = ev(j);
  ev(j) = e;
  for (int k = 0; k < 3; ++k) {
    const double tmp = A(k, i);
    A(k, i) = A(k, j);
    A(k, j) = tmp;
  }
}

// Unit vector along the part of `b` orthogonal to the unit vector `u`. When b has
// (numerically) no such part, the same is done with the fallback directions, which are the
// right singular vectors: a rank-deficient M then maps its null space onto itself, and M = 0
// gives U = V, R = I. "No part" is below 2e-15 |b_1|, about 9 eps: the orthogonalised columns
// carry an absolute error near eps |M|, and a larger cut (it was 1e-13) mistook sigma_2 of a
// matrix with kappa = 1e14 for zero.
PROCRUSTES_HD Vec3 orthogonal_unit(const Vec3& u, const Vec3& b, double scale, const Vec3& fallback1,
                                   const Vec3& fallback2) {
  Vec3 w = b - dot3(u, b) * u;
  double n = w.norm();
  if (n > 2e-15 * scale && n > 0.0) return w / n;
  w = fallback1 - dot3(u, fallback1) * u;
  n = w.norm();
  if (n > 1e-6) return w / n;
  w = fallback2 - dot3(u, fallback2) * u;
  return w / w.norm();
}

// Completes the signed SVD from the orthogonalised columns B = M V (columns sigma_i u_i) and V:
// sort by |b_i|, make V proper, then build a proper U by Gram-Schmidt and a cross product, so
// that sigma_3 = u_3 . b_3 carries the sign of det M.
PROCRUSTES_HD SignedSvd3 signed_svd3_from_columns(const Mat3& B_in, const Mat3& V_in) {
  SignedSvd3 out;
  Mat3& V = out.V;
  Mat3 B = B_in;
  V = V_in;
  Vec3 ev(dot3(column(B, 0), column(B, 0)), dot3(column(B, 1), column(B, 1)), dot3(column(B, 2), column(B, 2)));
  const int order[3][2] = {{0, 1}, {0, 2}, {1, 2}};
  for (const auto& pq : order) {
    if (ev(pq[0]) < ev(pq[1])) {
      Vec3 ev_b = ev;
      swap_columns(V, ev, pq[0], pq[1]);
      swap_columns(B, ev_b, pq[0], pq[1]);
    }
  }
  if (det3(V) < 0.0) {
    set_column(V, 2, -column(V, 2));
    set_column(B, 2, -column(B, 2));
  }
  const Vec3 b1 = column(B, 0);
  const double n1 = b1.norm();
  const Vec3 u1 = n1 > 0.0 ? Vec3(b1 / n1) : column(V, 0);
  const Vec3 u2 = orthogonal_unit(u1, column(B, 1), n1, column(V, 1), column(V, 2));
  const Vec3 u3 = cross3(u1, u2);
  set_column(out.U, 0, u1);
  set_column(out.U, 1, u2);
  set_column(out.U, 2, u3);
  out.sigma = Vec3(dot3(u1, b1), dot3(u2, column(B, 1)), dot3(u3, column(B, 2)));
  return out;
}

// One-sided (Hestenes) Jacobi: rotate the columns of A = M (and of V) pairwise until they are
// orthogonal; then A = M V holds sigma_i u_i. The 2x2 Gram entries of each pair are recomputed
// from the current columns instead of being updated in a formed M^T M, which is what makes
// the method accurate relative to the conditioning of M: on M^T M the error of V grew with
// kappa^2 (docs/derivations.md, section 1). The rotation is the smaller of the two that
// diagonalise [[alpha, gamma], [gamma, beta]]: tan(theta) from one sqrt and one division,
// cos(theta) from a second sqrt; branch-free, so several matrices can be rotated side by side;
// gamma = 0 gives the identity.
PROCRUSTES_HD void column_rotate(Mat3& A, Mat3& V, int p, int q) {
  double alpha = 0.0, beta = 0.0, gamma = 0.0;
  for (int k = 0; k < 3; ++k) {
    alpha += A(k, p) * A(k, p);
    beta += A(k, q) * A(k, q);
    gamma += A(k, p) * A(k, q);
  }
  const double d = 0.5 * (beta - alpha);
  const double r = std::sqrt(d * d + gamma * gamma);
  const double den = d + std::copysign(r, d);
  const double t = gamma / (den + static_cast<double>(den == 0.0));
  const double c = 1.0 / std::sqrt(1.0 + t * t);
  const double s = t * c;
  for (int k = 0; k < 3; ++k) {
    const double ap = A(k, p), aq = A(k, q);
    A(k, p) = c * ap - s * aq;
    A(k, q) = s * ap + c * aq;
    const double vp = V(k, p), vq = V(k, q);
    V(k, p) = c * vp - s * vq;
    V(k, q) = s * vp + c * vq;
  }
}

PROCRUSTES_HD void column_sweep(Mat3& A, Mat3& V) {
  column_rotate(A, V, 0, 1);
  column_rotate(A, V, 0, 2);
  column_rotate(A, V, 1, 2);
}

// Columns orthogonal to working accuracy: |a_p . a_q| <= 1e-15 |a_p| |a_q| for every pair
// (rounding of the dot product itself is about 2e-16 |a_p| |a_q|). True for NaN and zero columns.
PROCRUSTES_HD bool columns_orthogonal(const Mat3& A) {
  const Vec3 a0 = column(A, 0), a1 = column(A, 1), a2 = column(A, 2);
  const double n0 = dot3(a0, a0), n1 = dot3(a1, a1), n2 = dot3(a2, a2);
  const double g01 = dot3(a0, a1), g02 = dot3(a0, a2), g12 = dot3(a1, a2);
  constexpr double kTol = 1e-30;
  return !(g01 * g01 > kTol * n0 * n1 || g02 * g02 > kTol * n0 * n2 || g12 * g12 > kTol * n1 * n2);
}

// N matrices at once. N > 1 interleaves them: each rotation is a chain of dependent square
// roots and divisions, and independent chains side by side keep the CPU's pipelines busy
// (docs/cpu.md). The GPU uses N = 1.
template <int N>
PROCRUSTES_HD void one_sided_jacobi(Mat3 (&A)[N], Mat3 (&V)[N]) {
  for (int l = 0; l < N; ++l) V[l].setIdentity();
  for (int sweep = 0; sweep < kFixedColumnSweeps; ++sweep)
    for (int l = 0; l < N; ++l) column_sweep(A[l], V[l]);
  for (int l = 0; l < N; ++l)
    for (int sweep = kFixedColumnSweeps; sweep < kMaxJacobiSweeps && !columns_orthogonal(A[l]); ++sweep)
      column_sweep(A[l], V[l]);
}

// Signed SVD of N matrices at once (see one_sided_jacobi for why N > 1). Each matrix is
// first divided by the power of two nearest its largest entry (exact_scale.h), so the squares
// the rotations form stay inside double's range for any finite M. Power-of-two scaling is
// exact and commutes with every rounding, so the result does not depend on the units.
template <int N>
PROCRUSTES_HD void signed_svd3(const Mat3 (&M)[N], SignedSvd3 (&out)[N]) {
  Mat3 A[N], V[N], Ms[N];
  ExactScale scale[N];
  for (int l = 0; l < N; ++l) {
    scale[l] = exact_scale(max_abs_entry(M[l]));
    Ms[l] = M[l] * scale[l].down;
    A[l] = Ms[l];
  }
  one_sided_jacobi<N>(A, V);
  for (int l = 0; l < N; ++l) {
    out[l] = signed_svd3_from_columns(A[l], V[l]);
    out[l].sigma *= scale[l].up;
  }
}

PROCRUSTES_HD SignedSvd3 signed_svd3(const Mat3& M) {
  const Mat3 Ms[1] = {M};
  SignedSvd3 out[1];
  signed_svd3<1>(Ms, out);
  return out[0];
}

}  // namespace core
}  // namespace procrustes
