// Signed singular value decomposition of a 3x3 matrix.
//
// M = U diag(sigma) V^T with U, V in SO(3) and sigma1 >= sigma2 >= |sigma3|, where sigma3 carries
// the sign of det(M). Keeping both factors proper is what makes the special polar factor a
// plain product (R = U V^T) and gives the "det-corrected" singular values sigma' of the
// backward for free. See docs/derivations.md, section 1.
//
// Every routine is written once, on a scalar type T: double (the GPU, one matrix per thread;
// and single matrices on the CPU) or Lanes<N> (csrc/core/lanes.h, CPU only: N matrices, one
// per lane of a vector of doubles). Branches of the scalar algorithm are selects, so both
// instantiations perform the same IEEE operations on each matrix and give bit-identical
// results; in the one data-dependent loop (sweeps until converged) each lane keeps only the
// sweeps its own matrix needs.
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

// ---------------------------------------------------------------------------------------------
// Scalar forms of the lane operations in lanes.h, so that one template serves both.
// ---------------------------------------------------------------------------------------------
PROCRUSTES_HD double one_where_zero(double x) { return static_cast<double>(x == 0.0); }
PROCRUSTES_HD bool any_lane(bool b) { return b; }
PROCRUSTES_HD double select(bool where, double a, double b) { return where ? a : b; }
PROCRUSTES_HD double lane(double x, int /*l*/) { return x; }

// 3-vectors and 3x3 matrices of T as plain arrays; matrices are stored columns first:
// A[j][i] is entry (i, j), so A[j] is column j. Results are written to output arrays (which
// may alias an input: every entry is read before it is written): for lane vectors a returned
// 3-vector is an aggregate that gcc copies through memory.
template <typename T>
using Columns3 = T[3][3];

// The same association as dot3 (mat3.h) and Eigen's squaredNorm: (a0 b0 + a1 b1) + a2 b2.
template <typename T>
PROCRUSTES_HD T dot(const T (&a)[3], const T (&b)[3]) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

template <typename T>
PROCRUSTES_HD T norm(const T (&a)[3]) {
  using std::sqrt;
  return sqrt(dot(a, a));
}

template <typename T>
PROCRUSTES_HD void divide(const T (&a)[3], const T& d, T (&out)[3]) {
  for (int i = 0; i < 3; ++i) out[i] = a[i] / d;
}

// out = b - s u
template <typename T>
PROCRUSTES_HD void minus_scaled(const T (&b)[3], const T& s, const T (&u)[3], T (&out)[3]) {
  for (int i = 0; i < 3; ++i) out[i] = b[i] - s * u[i];
}

template <typename T>
PROCRUSTES_HD void cross(const T (&a)[3], const T (&b)[3], T (&out)[3]) {
  const T c0 = a[1] * b[2] - a[2] * b[1], c1 = a[2] * b[0] - a[0] * b[2], c2 = a[0] * b[1] - a[1] * b[0];
  out[0] = c0;
  out[1] = c1;
  out[2] = c2;
}

// out = where ? a : b
template <typename T, typename Mask>
PROCRUSTES_HD void select(const Mask& where, const T (&a)[3], const T (&b)[3], T (&out)[3]) {
  for (int i = 0; i < 3; ++i) out[i] = select(where, a[i], b[i]);
}

template <typename T, typename Mask>
PROCRUSTES_HD void negate_where(const Mask& where, T (&a)[3]) {
  for (int i = 0; i < 3; ++i) a[i] = select(where, -a[i], a[i]);
}

// As det3 (mat3.h), entry for entry.
template <typename T>
PROCRUSTES_HD T det(const Columns3<T>& A) {
  return A[0][0] * (A[1][1] * A[2][2] - A[2][1] * A[1][2]) - A[1][0] * (A[0][1] * A[2][2] - A[2][1] * A[0][2]) +
         A[2][0] * (A[0][1] * A[1][2] - A[1][1] * A[0][2]);
}

template <typename T>
PROCRUSTES_HD void set_identity(Columns3<T>& V) {
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) V[j][i] = T(i == j ? 1.0 : 0.0);
}

// ---------------------------------------------------------------------------------------------
// Jacobi sweeps
// ---------------------------------------------------------------------------------------------

// Which lanes a rotation updates: all of them (AllLanes), or those of a mask (the further
// sweeps, below).
struct AllLanes {};
template <typename T>
PROCRUSTES_HD T updated(AllLanes, const T& rotated, const T& /*old*/) {
  return rotated;
}
template <typename T, typename Mask>
PROCRUSTES_HD T updated(const Mask& where, const T& rotated, const T& old) {
  return select(where, rotated, old);
}

// One-sided (Hestenes) Jacobi: rotate the columns of A = M (and of V) pairwise until they are
// orthogonal; then A = M V holds sigma_i u_i. The 2x2 Gram entries of each pair are recomputed
// from the current columns instead of being updated in a formed M^T M, which is what makes
// the method accurate relative to the conditioning of M: on M^T M the error of V grew with
// kappa^2 (docs/derivations.md, section 1). The rotation is the smaller of the two that
// diagonalise [[alpha, gamma], [gamma, beta]]: tan(theta) from one sqrt and one division,
// cos(theta) from a second sqrt; branch-free, so several matrices can be rotated side by side;
// gamma = 0 gives the identity.
template <typename T, typename Which = AllLanes>
PROCRUSTES_HD void column_rotate(Columns3<T>& A, Columns3<T>& V, int p, int q, const Which& which = {}) {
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
    A[p][k] = updated(which, c * ap - s * aq, ap);
    A[q][k] = updated(which, s * ap + c * aq, aq);
    const T vp = V[p][k], vq = V[q][k];
    V[p][k] = updated(which, c * vp - s * vq, vp);
    V[q][k] = updated(which, s * vp + c * vq, vq);
  }
}

template <typename T, typename Which = AllLanes>
PROCRUSTES_HD void column_sweep(Columns3<T>& A, Columns3<T>& V, const Which& which = {}) {
  column_rotate(A, V, 0, 1, which);
  column_rotate(A, V, 0, 2, which);
  column_rotate(A, V, 1, 2, which);
}

// Not yet orthogonal to working accuracy: some pair has |a_p . a_q| > 1e-15 |a_p| |a_q|
// (rounding of the dot product itself is about 2e-16 |a_p| |a_q|). False for NaN and zero
// columns. A bool for T = double, a per-lane mask for lane vectors.
template <typename T>
PROCRUSTES_HD auto columns_not_orthogonal(const Columns3<T>& A) {
  const T n0 = dot(A[0], A[0]), n1 = dot(A[1], A[1]), n2 = dot(A[2], A[2]);
  const T g01 = dot(A[0], A[1]), g02 = dot(A[0], A[2]), g12 = dot(A[1], A[2]);
  const T tol(1e-30);
  return g01 * g01 > tol * n0 * n1 || g02 * g02 > tol * n0 * n2 || g12 * g12 > tol * n1 * n2;
}

// The sweeps after the fixed ones, for one matrix: until its columns are orthogonal.
PROCRUSTES_HD void finish_jacobi(Columns3<double>& A, Columns3<double>& V) {
  for (int sweep = kFixedColumnSweeps; sweep < kMaxJacobiSweeps && columns_not_orthogonal(A); ++sweep)
    column_sweep(A, V);
}

#if !defined(__CUDACC__) && !defined(__HIPCC__)
// Lane vectors: the further sweeps run on all lanes while any lane is unconverged, and a lane
// keeps the result of a sweep only while it was unconverged before it, so that each lane does
// exactly its own matrix's sweeps. (Lanes are not taken out and finished alone: a third of
// random matrices need a fourth sweep, and a scalar sweep costs as much as a vector one.)
template <int N, int W>
PROCRUSTES_HD void finish_jacobi(Columns3<Lanes<N, W>>& A, Columns3<Lanes<N, W>>& V) {
  for (int sweep = kFixedColumnSweeps; sweep < kMaxJacobiSweeps; ++sweep) {
    const LaneMask<N, W> open = columns_not_orthogonal(A);
    if (!any_lane(open)) return;
    column_sweep(A, V, open);
  }
}
#endif

// ---------------------------------------------------------------------------------------------
// From the orthogonalised columns to the signed SVD
// ---------------------------------------------------------------------------------------------

// Unit vector along the part of `b` orthogonal to the unit vector `u`. When b has
// (numerically) no such part, the same is done with the fallback directions, which are the
// right singular vectors: a rank-deficient M then maps its null space onto itself, and M = 0
// gives U = V, R = I. "No part" is below 2e-15 |b_1|, about 9 eps: the orthogonalised columns
// carry an absolute error near eps |M|, and a larger cut (it was 1e-13) mistook sigma_2 of a
// matrix with kappa = 1e14 for zero. The fallbacks are computed only when some lane needs them.
template <typename T>
PROCRUSTES_HD void orthogonal_unit(const T (&u)[3], const T (&b)[3], const T& scale, const T (&fallback1)[3],
                                   const T (&fallback2)[3], T (&unit)[3]) {
  T w[3];
  minus_scaled(b, dot(u, b), u, w);
  const T n = norm(w);
  const auto has_part = n > T(2e-15) * scale && n > T(0.0);
  divide(w, n, unit);
  if (any_lane(!has_part)) {
    T w1[3], w2[3];
    minus_scaled(fallback1, dot(u, fallback1), u, w1);
    const T n1 = norm(w1);
    minus_scaled(fallback2, dot(u, fallback2), u, w2);
    divide(w1, n1, w1);
    divide(w2, norm(w2), w2);
    select(n1 > T(1e-6), w1, w2, w1);
    // Once more against u ("twice is enough"): a fallback direction nearly parallel to u (n1
    // just above 1e-6) leaves w1 . u near eps / n1, which made R orthonormal only to about
    // 1e-11 for some rank-one M; after this step it is at eps. (The main path needs no second
    // pass: the Jacobi sweeps leave b nearly orthogonal to u already, so nothing cancels.)
    minus_scaled(w1, dot(u, w1), u, w2);
    divide(w2, norm(w2), w1);
    select(has_part, unit, w1, unit);
  }
}

// Swaps columns p and q of A where `where` holds.
template <typename T, typename Mask>
PROCRUSTES_HD void swap_columns_where(const Mask& where, Columns3<T>& A, int p, int q) {
  for (int k = 0; k < 3; ++k) {
    const T ap = A[p][k], aq = A[q][k];
    A[p][k] = select(where, aq, ap);
    A[q][k] = select(where, ap, aq);
  }
}

template <typename T>
struct SignedSvd3Of {
  Columns3<T> U, V;
  T sigma[3];
};

// Completes the signed SVD from the orthogonalised columns B = M V (columns sigma_i u_i) and V:
// sort by |b_i|, make V proper, then build a proper U by Gram-Schmidt and a cross product, so
// that sigma_3 = u_3 . b_3 carries the sign of det M. B and V are overwritten.
template <typename T>
PROCRUSTES_HD void signed_svd3_from_columns(Columns3<T>& B, Columns3<T>& V, SignedSvd3Of<T>& out) {
  T ev[3] = {dot(B[0], B[0]), dot(B[1], B[1]), dot(B[2], B[2])};
  const int order[3][2] = {{0, 1}, {0, 2}, {1, 2}};
  for (const auto& pq : order) {
    const int p = pq[0], q = pq[1];
    const auto swap = ev[p] < ev[q];
    swap_columns_where(swap, V, p, q);
    swap_columns_where(swap, B, p, q);
    const T ep = ev[p];
    ev[p] = select(swap, ev[q], ep);
    ev[q] = select(swap, ep, ev[q]);
  }
  const auto improper = det(V) < T(0.0);
  negate_where(improper, V[2]);
  negate_where(improper, B[2]);
  T(&U)[3][3] = out.U;
  const T n1 = norm(B[0]);
  divide(B[0], n1, U[0]);
  select(n1 > T(0.0), U[0], V[0], U[0]);
  orthogonal_unit(U[0], B[1], n1, V[1], V[2], U[1]);
  cross(U[0], U[1], U[2]);
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) out.V[j][i] = V[j][i];
  for (int j = 0; j < 3; ++j) out.sigma[j] = dot(U[j], B[j]);
}

// Signed SVD of A, already divided by its exact scale (whose inverse is `up`); A is
// overwritten. Each matrix was divided by the power of two nearest its largest entry
// (exact_scale.h), so the squares the rotations form stay inside double's range for any
// finite M. Power-of-two scaling is exact and commutes with every rounding, so the result
// does not depend on the units.
template <typename T>
PROCRUSTES_HD void signed_svd3_scaled(Columns3<T>& A, const T& up, SignedSvd3Of<T>& out) {
  Columns3<T> V;
  set_identity(V);
  for (int sweep = 0; sweep < kFixedColumnSweeps; ++sweep) column_sweep(A, V);
  finish_jacobi(A, V);
  signed_svd3_from_columns(A, V, out);
  for (int i = 0; i < 3; ++i) out.sigma[i] = out.sigma[i] * up;
}

// ---------------------------------------------------------------------------------------------
// Entry points on Eigen matrices
// ---------------------------------------------------------------------------------------------

// One matrix, T = double.
PROCRUSTES_HD void signed_svd3_columns(const Mat3& M, SignedSvd3Of<double>& out) {
  const ExactScale scale = exact_scale(max_abs_entry(M));
  Columns3<double> A;
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) A[j][i] = M(i, j) * scale.down;
  signed_svd3_scaled(A, scale.up, out);
}

#if !defined(__CUDACC__) && !defined(__HIPCC__)
// N matrices M[0..N) in the lanes of Lanes<N, W>: every instruction shared, each lane as
// signed_svd3_columns above.
template <int N, int W>
PROCRUSTES_HD void signed_svd3_columns(const Mat3* M, SignedSvd3Of<Lanes<N, W>>& out) {
  using L = Lanes<N, W>;
  Columns3<L> A;
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) A[j][i] = gather_lanes<N, W>([&](int l) { return M[l](i, j); });
  L down, up;
  exact_scale(max_abs_entry(A), down, up);
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) A[j][i] = A[j][i] * down;
  signed_svd3_scaled(A, up, out);
}
#endif

// Lane l of a solved SVD as Eigen matrices.
template <typename T>
PROCRUSTES_HD SignedSvd3 lane_svd(const SignedSvd3Of<T>& s, int l) {
  SignedSvd3 out;
  for (int j = 0; j < 3; ++j) {
    for (int i = 0; i < 3; ++i) {
      out.U(i, j) = lane(s.U[j][i], l);
      out.V(i, j) = lane(s.V[j][i], l);
    }
    out.sigma(j) = lane(s.sigma[j], l);
  }
  return out;
}

// Signed SVD of N matrices at once: on the CPU in the lanes of a vector (even N), on the GPU one
// after the other (N = 1 there). The hot paths use polar3<N> (polar3.h), which also picks the
// lane width at run time.
template <int N>
PROCRUSTES_HD void signed_svd3(const Mat3 (&M)[N], SignedSvd3 (&out)[N]) {
#if !defined(__CUDACC__) && !defined(__HIPCC__)
  if constexpr (N % 2 == 0) {
    SignedSvd3Of<Lanes<N>> s;
    signed_svd3_columns<N, 2>(M, s);
    for (int l = 0; l < N; ++l) out[l] = lane_svd(s, l);
    return;
  }
#endif
  for (int l = 0; l < N; ++l) {
    SignedSvd3Of<double> s;
    signed_svd3_columns(M[l], s);
    out[l] = lane_svd(s, 0);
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
