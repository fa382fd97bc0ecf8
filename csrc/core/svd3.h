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
#include "lanes.h"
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

// Scalar helpers of the rotation, overloaded for the CPU's lane vectors in lanes.h, so that
// one template below serves both.
PROCRUSTES_HD double one_where_zero(double x) { return static_cast<double>(x == 0.0); }
PROCRUSTES_HD bool any_lane(bool b) { return b; }

// The Jacobi works on plain arrays, columns first: A[j][i] is entry (i, j). T is double (the
// GPU, and the CPU's unconverged lanes) or Lanes<N> (lanes.h: N matrices, one per lane).
template <typename T>
using Columns3 = T[3][3];

// One-sided (Hestenes) Jacobi: rotate the columns of A = M (and of V) pairwise until they are
// orthogonal; then A = M V holds sigma_i u_i. The 2x2 Gram entries of each pair are recomputed
// from the current columns instead of being updated in a formed M^T M, which is what makes
// the method accurate relative to the conditioning of M: on M^T M the error of V grew with
// kappa^2 (docs/derivations.md, section 1). The rotation is the smaller of the two that
// diagonalise [[alpha, gamma], [gamma, beta]]: tan(theta) from one sqrt and one division,
// cos(theta) from a second sqrt; branch-free, so several matrices can be rotated side by side;
// gamma = 0 gives the identity.
template <typename T>
PROCRUSTES_HD void column_rotate(Columns3<T>& A, Columns3<T>& V, int p, int q) {
  using std::copysign;
  using std::sqrt;
  T alpha(0.0), beta(0.0), gamma(0.0);
  for (int k = 0; k < 3; ++k) {
    alpha += A[p][k] * A[p][k];
    beta += A[q][k] * A[q][k];
    gamma += A[p][k] * A[q][k];
  }
  const T d = 0.5 * (beta - alpha);
  const T r = sqrt(d * d + gamma * gamma);
  const T den = d + copysign(r, d);
  const T t = gamma / (den + one_where_zero(den));
  const T c = T(1.0) / sqrt(1.0 + t * t);
  const T s = t * c;
  for (int k = 0; k < 3; ++k) {
    const T ap = A[p][k], aq = A[q][k];
    A[p][k] = c * ap - s * aq;
    A[q][k] = s * ap + c * aq;
    const T vp = V[p][k], vq = V[q][k];
    V[p][k] = c * vp - s * vq;
    V[q][k] = s * vp + c * vq;
  }
}

template <typename T>
PROCRUSTES_HD void column_sweep(Columns3<T>& A, Columns3<T>& V) {
  column_rotate(A, V, 0, 1);
  column_rotate(A, V, 0, 2);
  column_rotate(A, V, 1, 2);
}

template <typename T>
PROCRUSTES_HD T column_dot(const Columns3<T>& A, int p, int q) {
  return A[p][0] * A[q][0] + A[p][1] * A[q][1] + A[p][2] * A[q][2];
}

// Not yet orthogonal to working accuracy: some pair has |a_p . a_q| > 1e-15 |a_p| |a_q|
// (rounding of the dot product itself is about 2e-16 |a_p| |a_q|). False for NaN and zero
// columns. A bool for T = double, a per-lane mask for lane vectors.
template <typename T>
PROCRUSTES_HD auto columns_not_orthogonal(const Columns3<T>& A) {
  const T n0 = column_dot(A, 0, 0), n1 = column_dot(A, 1, 1), n2 = column_dot(A, 2, 2);
  const T g01 = column_dot(A, 0, 1), g02 = column_dot(A, 0, 2), g12 = column_dot(A, 1, 2);
  const T tol(1e-30);
  return g01 * g01 > tol * n0 * n1 || g02 * g02 > tol * n0 * n2 || g12 * g12 > tol * n1 * n2;
}

template <typename T>
PROCRUSTES_HD void set_identity(Columns3<T>& V) {
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) V[j][i] = T(i == j ? 1.0 : 0.0);
}

// The sweeps after the fixed ones, for one matrix: until its columns are orthogonal.
PROCRUSTES_HD void finish_jacobi(Columns3<double>& A, Columns3<double>& V) {
  for (int sweep = kFixedColumnSweeps; sweep < kMaxJacobiSweeps && columns_not_orthogonal(A); ++sweep)
    column_sweep(A, V);
}

// Signed SVD of one matrix A (already scaled by exact_scale), its Jacobi finished.
PROCRUSTES_HD SignedSvd3 signed_svd3_finish(Columns3<double>& A, Columns3<double>& V, double up) {
  finish_jacobi(A, V);
  Mat3 B, Vm;
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) {
      B(i, j) = A[j][i];
      Vm(i, j) = V[j][i];
    }
  SignedSvd3 out = signed_svd3_from_columns(B, Vm);
  out.sigma *= up;
  return out;
}

// Signed SVD of N matrices at once. Each matrix is first divided by the power of two nearest
// its largest entry (exact_scale.h), so the squares the rotations form stay inside double's
// range for any finite M. Power-of-two scaling is exact and commutes with every rounding, so
// the result does not depend on the units.
//
// On the CPU the N matrices share every instruction of the first kFixedColumnSweeps sweeps
// (lane vectors, lanes.h; the lane results are bit-identical to this scalar code's); then
// each matrix continues alone until converged, so its result never depends on its
// neighbours. The GPU solves one matrix per thread with T = double.
template <int N>
PROCRUSTES_HD void signed_svd3(const Mat3 (&M)[N], SignedSvd3 (&out)[N]) {
  ExactScale scale[N];
  for (int l = 0; l < N; ++l) scale[l] = exact_scale(max_abs_entry(M[l]));
#if !defined(__CUDACC__) && !defined(__HIPCC__)
  if constexpr (N > 1) {
    using L = Lanes<N>;
    Columns3<L> A, V;
    for (int j = 0; j < 3; ++j)
      for (int i = 0; i < 3; ++i)
        for (int l = 0; l < N; ++l) A[j][i].set(l, M[l](i, j) * scale[l].down);
    set_identity(V);
    for (int sweep = 0; sweep < kFixedColumnSweeps; ++sweep) column_sweep(A, V);
    for (int l = 0; l < N; ++l) {
      Columns3<double> Al, Vl;
      for (int j = 0; j < 3; ++j)
        for (int i = 0; i < 3; ++i) {
          Al[j][i] = A[j][i][l];
          Vl[j][i] = V[j][i][l];
        }
      out[l] = signed_svd3_finish(Al, Vl, scale[l].up);
    }
    return;
  }
#endif
  for (int l = 0; l < N; ++l) {
    Columns3<double> A, V;
    for (int j = 0; j < 3; ++j)
      for (int i = 0; i < 3; ++i) A[j][i] = M[l](i, j) * scale[l].down;
    set_identity(V);
    for (int sweep = 0; sweep < kFixedColumnSweeps; ++sweep) column_sweep(A, V);
    out[l] = signed_svd3_finish(A, V, scale[l].up);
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
