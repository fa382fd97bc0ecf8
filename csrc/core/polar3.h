// Special (or orthogonal) polar factor of a 3x3 matrix and its vector-Jacobian product.
//
// Forward: R = U' V^T, the rotation nearest to M, from the signed SVD. U' = U (special) or
// U diag(1, 1, sign sigma3) (reflections allowed); sigma' are the matching det-corrected
// singular values, so M = U' diag(sigma') V^T in both cases.
//
// Backward (docs/derivations.md, section 2): with H = U'^T G V,
//   dL/dM = U' [ (H - H^T)_ij * d(sigma'_i + sigma'_j) ] V^T,
// where d(t) = t / (t^2 + eps^2) is 1/t damped near zero, eps = kPolarDamping * ||M||_F.
// Only sums of singular values appear, so repeated singular values are harmless; the damping
// bounds the gradient where the rotation itself is undetermined (rank <= 1, or a planar set
// whose best proper fit needs a reflection).
#pragma once

#include "exact_scale.h"
#include "macros.h"
#include "mat3.h"
#include "svd3.h"

namespace procrustes {
namespace core {

// Relative to ||M||_F, so the damping is invariant to the units of the points.
constexpr double kPolarDamping = 1e-5;

struct Polar3 {
  Mat3 R;        // nearest rotation (or orthogonal matrix)
  Mat3 V;        // right singular vectors
  Vec3 sigma_p;  // det-corrected singular values sigma'
};

PROCRUSTES_HD Polar3 polar3_from_svd(const SignedSvd3& svd, bool allow_reflection) {
  Mat3 U = svd.U;
  Vec3 sp = svd.sigma;
  if (allow_reflection && sp(2) < 0.0) {
    set_column(U, 2, -column(U, 2));
    sp(2) = -sp(2);
  }
  Polar3 out;
  out.R = mul_nt(U, svd.V);
  out.V = svd.V;
  out.sigma_p = sp;
  return out;
}

// Polar factors of N matrices at once (N > 1 interleaves the SVDs; see svd3.h).
template <int N>
PROCRUSTES_HD void polar3(const Mat3 (&M)[N], bool allow_reflection, Polar3 (&out)[N]) {
  SignedSvd3 svd[N];
  signed_svd3<N>(M, svd);
  for (int l = 0; l < N; ++l) out[l] = polar3_from_svd(svd[l], allow_reflection);
}

PROCRUSTES_HD Polar3 polar3(const Mat3& M, bool allow_reflection) {
  return polar3_from_svd(signed_svd3(M), allow_reflection);
}

PROCRUSTES_HD double damped_reciprocal(double t, double eps) {
  const double den = t * t + eps * eps;
  return den > 0.0 ? t / den : 0.0;
}

// dL/dM given G = dL/dR and the factors saved by the forward (U' is recovered as R V).
// The damped reciprocal squares the singular values: it runs on sigma' / 2^e (exact_scale.h),
// then divides by 2^e, so the gradient of 1e-200 * M is 1e200 times that of M, not 0.
PROCRUSTES_HD Mat3 polar3_vjp(const Mat3& G, const Mat3& R, const Mat3& V, const Vec3& sigma_p) {
  const Mat3 Up = mul(R, V);
  const Mat3 H = mul(mul_tn(Up, G), V);
  const ExactScale scale =
      exact_scale(std::fmax(std::fabs(sigma_p(0)), std::fmax(std::fabs(sigma_p(1)), std::fabs(sigma_p(2)))));
  const Vec3 sp = sigma_p * scale.down;
  const double eps = kPolarDamping * sp.norm();
  Mat3 Omega = Mat3::Zero();
  const int pairs[3][2] = {{0, 1}, {0, 2}, {1, 2}};
  for (int k = 0; k < 3; ++k) {
    const int i = pairs[k][0], j = pairs[k][1];
    const double w = (H(i, j) - H(j, i)) * damped_reciprocal(sp(i) + sp(j), eps) * scale.down;
    Omega(i, j) = w;
    Omega(j, i) = -w;
  }
  return mul_nt(mul(Up, Omega), V);
}

}  // namespace core
}  // namespace procrustes
