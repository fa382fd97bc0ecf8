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

// The six distinct entries of a symmetric 3x3 matrix, kept in registers during Jacobi.
struct Sym3 {
  double a00, a11, a22, a01, a02, a12;
};

// One Jacobi rotation in the (p, q) plane zeroing a_pq; a_rp, a_rq are the entries coupling
// the third index r. Uses tan(theta) from one sqrt and one division (the classic formula
// needs two of each), then cos(theta) from a second sqrt. Branch-free, so several matrices
// can be rotated side by side; a_pq = 0 gives the identity rotation.
PROCRUSTES_HD void jacobi_rotate(double& app, double& aqq, double& apq, double& arp, double& arq, Mat3& V, int p,
                                 int q) {
  const double d = 0.5 * (aqq - app);
  const double r = std::sqrt(d * d + apq * apq);
  const double den = d + std::copysign(r, d);  // |den| >= r >= |a_pq|: the smaller rotation
  // den = 0 only when r = 0, i.e. a_pq = 0: then t = 0 / 1.
  const double t = apq / (den + static_cast<double>(den == 0.0));
  const double c = 1.0 / std::sqrt(1.0 + t * t);
  const double s = t * c;
  app -= t * apq;
  aqq += t * apq;
  apq = 0.0;
  const double x = arp, y = arq;
  arp = c * x - s * y;
  arq = s * x + c * y;
  for (int k = 0; k < 3; ++k) {
    const double vp = V(k, p), vq = V(k, q);
    V(k, p) = c * vp - s * vq;
    V(k, q) = s * vp + c * vq;
  }
}

PROCRUSTES_HD bool jacobi_converged(const Sym3& S) {
  const double off = S.a01 * S.a01 + S.a02 * S.a02 + S.a12 * S.a12;
  const double diag = S.a00 * S.a00 + S.a11 * S.a11 + S.a22 * S.a22;
  return !(off > 1e-34 * diag);  // also true for NaN and for the zero matrix
}

PROCRUSTES_HD void jacobi_sweep(Sym3& S, Mat3& V) {
  jacobi_rotate(S.a00, S.a11, S.a01, S.a02, S.a12, V, 0, 1);
  jacobi_rotate(S.a00, S.a22, S.a02, S.a01, S.a12, V, 0, 2);
  jacobi_rotate(S.a11, S.a22, S.a12, S.a01, S.a02, V, 1, 2);
}

// Every matrix first gets kFixedJacobiSweeps sweeps (enough for nearly all input: quadratic
// convergence from a random start takes 3-4), then more, one matrix at a time, until it has
// converged. Sweeps past convergence change nothing measurable.
constexpr int kFixedJacobiSweeps = 4;
constexpr int kMaxJacobiSweeps = 16;

// Cyclic Jacobi eigen-decomposition of N independent symmetric 3x3 matrices: on return the
// diagonal of each S holds its eigenvalues and V its eigenvectors as columns. N > 1
// interleaves the matrices: each rotation is a chain of dependent square roots and divisions,
// and independent chains side by side keep the CPU's pipelines busy (measured in docs/cpu.md).
// The sweep count depends on each matrix alone, so a result never depends on its neighbours
// (bit-identical to N = 1). The GPU uses N = 1.
template <int N>
PROCRUSTES_HD void jacobi_eigen_sym3(Sym3 (&S)[N], Mat3 (&V)[N]) {
  for (int l = 0; l < N; ++l) V[l].setIdentity();
  for (int sweep = 0; sweep < kFixedJacobiSweeps; ++sweep)
    for (int l = 0; l < N; ++l) jacobi_sweep(S[l], V[l]);
  for (int l = 0; l < N; ++l)
    for (int sweep = kFixedJacobiSweeps; sweep < kMaxJacobiSweeps && !jacobi_converged(S[l]); ++sweep)
      jacobi_sweep(S[l], V[l]);
}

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
// gives U = V, R = I.
PROCRUSTES_HD Vec3 orthogonal_unit(const Vec3& u, const Vec3& b, double scale, const Vec3& fallback1,
                                   const Vec3& fallback2) {
  Vec3 w = b - dot3(u, b) * u;
  double n = w.norm();
  if (n > 1e-13 * scale && n > 0.0) return w / n;
  w = fallback1 - dot3(u, fallback1) * u;
  n = w.norm();
  if (n > 1e-6) return w / n;
  w = fallback2 - dot3(u, fallback2) * u;
  return w / w.norm();
}

PROCRUSTES_HD Sym3 gram(const Mat3& M) {
  const Mat3 MtM = mul_tn(M, M);
  return Sym3{MtM(0, 0), MtM(1, 1), MtM(2, 2), MtM(0, 1), MtM(0, 2), MtM(1, 2)};
}

// Completes the signed SVD of M from the eigen-decomposition (S, V) of M^T M.
// Squaring the condition number only costs accuracy in V inside near-degenerate singular
// subspaces, which does not move R = U V^T: U is rebuilt from M V, so it follows whatever
// basis V picked.
PROCRUSTES_HD SignedSvd3 signed_svd3_from_gram_eigen(const Mat3& M, const Sym3& S, const Mat3& V_in) {
  SignedSvd3 out;
  Mat3& V = out.V;
  V = V_in;
  Vec3 ev(S.a00, S.a11, S.a22);  // squared singular values
  if (ev(0) < ev(1)) swap_columns(V, ev, 0, 1);
  if (ev(0) < ev(2)) swap_columns(V, ev, 0, 2);
  if (ev(1) < ev(2)) swap_columns(V, ev, 1, 2);
  if (det3(V) < 0.0) set_column(V, 2, -column(V, 2));

  const Mat3 B = mul(M, V);  // columns sigma_i u_i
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

// Signed SVD of N matrices at once (see jacobi_eigen_sym3 for why N > 1). Each matrix is
// first divided by the power of two nearest its largest entry (exact_scale.h): M^T M and the
// squares of its entries that the convergence test forms are fourth powers of M, which left
// double's range below about 1e-77 and above 1e77. Power-of-two scaling is exact and commutes
// with every rounding, so inputs that did not over- or underflow give bit-identical results.
template <int N>
PROCRUSTES_HD void signed_svd3(const Mat3 (&M)[N], SignedSvd3 (&out)[N]) {
  Sym3 S[N];
  Mat3 V[N], Ms[N];
  ExactScale scale[N];
  for (int l = 0; l < N; ++l) {
    scale[l] = exact_scale(max_abs_entry(M[l]));
    Ms[l] = M[l] * scale[l].down;
    S[l] = gram(Ms[l]);
  }
  jacobi_eigen_sym3<N>(S, V);
  for (int l = 0; l < N; ++l) {
    out[l] = signed_svd3_from_gram_eigen(Ms[l], S[l], V[l]);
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
