// Signed singular value decomposition of a 3x3 matrix.
//
// M = U diag(sigma) V^T with U, V in SO(3) and sigma1 >= sigma2 >= |sigma3|, where sigma3 carries
// the sign of det(M). Keeping both factors proper is what makes the special polar factor a
// plain product (R = U V^T) and gives the "det-corrected" singular values sigma' of the
// backward for free. See docs/derivations.md, section 1.
#pragma once

#include <cmath>

#include "macros.h"

namespace procrustes {
namespace core {

struct SignedSvd3 {
  Mat3 U;       // proper rotation
  Mat3 V;       // proper rotation
  Vec3 sigma;   // sigma1 >= sigma2 >= |sigma3|, sign(sigma3) = sign(det M)
};

// One Jacobi rotation that zeroes S(p, q) of the symmetric matrix S, accumulated into V.
PROCRUSTES_HD void jacobi_rotate(Mat3& S, Mat3& V, int p, int q) {
  const double apq = S(p, q);
  if (apq == 0.0) return;
  const double theta = (S(q, q) - S(p, p)) / (2.0 * apq);
  // Large theta: the rotation is tiny; avoid overflowing theta^2.
  const double t = std::fabs(theta) > 1e150
                       ? 0.5 / theta
                       : (theta >= 0 ? 1.0 : -1.0) / (std::fabs(theta) + std::sqrt(theta * theta + 1.0));
  const double c = 1.0 / std::sqrt(t * t + 1.0);
  const double s = t * c;
  const int r = 3 - p - q;  // the third index
  S(p, p) -= t * apq;
  S(q, q) += t * apq;
  S(p, q) = S(q, p) = 0.0;
  const double srp = S(r, p), srq = S(r, q);
  S(r, p) = S(p, r) = c * srp - s * srq;
  S(r, q) = S(q, r) = s * srp + c * srq;
  for (int k = 0; k < 3; ++k) {
    const double vkp = V(k, p), vkq = V(k, q);
    V(k, p) = c * vkp - s * vkq;
    V(k, q) = s * vkp + c * vkq;
  }
}

// Cyclic Jacobi eigen-decomposition of a symmetric 3x3 matrix: on return S is diagonal (the
// eigenvalues) and V holds the eigenvectors as columns. Convergence is quadratic, so the
// sweep cap is reached only by non-finite input, for which the loop exits at once.
PROCRUSTES_HD void jacobi_eigen_sym3(Mat3& S, Mat3& V) {
  V.setIdentity();
  for (int sweep = 0; sweep < 16; ++sweep) {
    const double off = S(0, 1) * S(0, 1) + S(0, 2) * S(0, 2) + S(1, 2) * S(1, 2);
    const double diag = S(0, 0) * S(0, 0) + S(1, 1) * S(1, 1) + S(2, 2) * S(2, 2);
    if (!(off > 1e-34 * diag)) break;  // also exits on NaN and on the zero matrix
    jacobi_rotate(S, V, 0, 1);
    jacobi_rotate(S, V, 0, 2);
    jacobi_rotate(S, V, 1, 2);
  }
}

PROCRUSTES_HD void swap_columns(Mat3& A, int i, int j) {
  for (int k = 0; k < 3; ++k) {
    const double tmp = A(k, i);
    A(k, i) = A(k, j);
    A(k, j) = tmp;
  }
}

// Unit vector along `b` orthogonal to the unit vector `u`, or, when b has (numerically) no
// component orthogonal to u, the same construction applied to the fallback directions. The
// fallbacks are the right singular vectors, so a rank-deficient M maps its null space onto
// itself and M = 0 gives U = V, R = I.
PROCRUSTES_HD Vec3 orthogonal_unit(const Vec3& u, const Vec3& b, double scale, const Vec3& fallback1,
                                   const Vec3& fallback2) {
  Vec3 w = b - u.dot(b) * u;
  double n = w.norm();
  if (n > 1e-13 * scale && n > 0.0) return w / n;
  w = fallback1 - u.dot(fallback1) * u;
  n = w.norm();
  if (n > 1e-6) return w / n;
  w = fallback2 - u.dot(fallback2) * u;
  return w / w.norm();
}

// Signed SVD via the eigen-decomposition of M^T M. Squaring the condition number only costs
// accuracy in V inside near-degenerate singular subspaces, which does not move R = U V^T:
// U is rebuilt from M V, so it follows whatever basis V picked.
PROCRUSTES_HD SignedSvd3 signed_svd3(const Mat3& M) {
  SignedSvd3 out;
  Mat3 S = M.transpose() * M;
  Mat3 V;
  jacobi_eigen_sym3(S, V);
  Vec3 ev(S(0, 0), S(1, 1), S(2, 2));
  // Sort eigenvalues (squared singular values) in descending order.
  if (ev(0) < ev(1)) { const double t = ev(0); ev(0) = ev(1); ev(1) = t; swap_columns(V, 0, 1); }
  if (ev(0) < ev(2)) { const double t = ev(0); ev(0) = ev(2); ev(2) = t; swap_columns(V, 0, 2); }
  if (ev(1) < ev(2)) { const double t = ev(1); ev(1) = ev(2); ev(2) = t; swap_columns(V, 1, 2); }
  if (V.determinant() < 0.0) V.col(2) = -V.col(2);

  const Mat3 B = M * V;  // columns sigma_i u_i
  Vec3 u1 = B.col(0);
  const double n1 = u1.norm();
  u1 = n1 > 0.0 ? Vec3(u1 / n1) : Vec3(V.col(0));
  const Vec3 u2 = orthogonal_unit(u1, B.col(1), n1, V.col(1), V.col(2));
  const Vec3 u3 = u1.cross(u2);
  out.U.col(0) = u1;
  out.U.col(1) = u2;
  out.U.col(2) = u3;
  out.V = V;
  out.sigma = Vec3(u1.dot(B.col(0)), u2.dot(B.col(1)), u3.dot(B.col(2)));
  return out;
}

}  // namespace core
}  // namespace procrustes
