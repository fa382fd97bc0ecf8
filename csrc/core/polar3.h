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

#include <utility>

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

// The polar factor in the form of svd3.h's templates (T = double or lane vectors).
template <typename T>
struct Polar3Of {
  Columns3<T> R, V;
  T sigma_p[3];
};

template <typename T>
PROCRUSTES_HD void polar3_from_svd(const SignedSvd3Of<T>& svd, bool allow_reflection, Polar3Of<T>& out) {
  const T(&U)[3][3] = svd.U;
  T u3[3] = {U[2][0], U[2][1], U[2][2]};
  for (int i = 0; i < 3; ++i) out.sigma_p[i] = svd.sigma[i];
  if (allow_reflection) {
    const auto reflect = svd.sigma[2] < T(0.0);
    negate_where(reflect, u3);
    out.sigma_p[2] = select(reflect, -svd.sigma[2], svd.sigma[2]);
  }
  // R = U' V^T, entry (i, j) = sum_k U'(i, k) V(j, k), as mul_nt (mat3.h).
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) out.R[j][i] = U[0][i] * svd.V[0][j] + U[1][i] * svd.V[1][j] + u3[i] * svd.V[2][j];
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) out.V[j][i] = svd.V[j][i];
}

// Lane l of a polar factor as Eigen matrices, written in place (a returned Polar3 was copied
// with `rep movsq`, whose start-up cost made this a third of the CPU kernel's time).
template <typename T>
PROCRUSTES_HD void lane_polar(const Polar3Of<T>& p, int l, Polar3& out) {
  for (int j = 0; j < 3; ++j) {
    for (int i = 0; i < 3; ++i) {
      out.R(i, j) = lane(p.R[j][i], l);
      out.V(i, j) = lane(p.V[j][i], l);
    }
    out.sigma_p(j) = lane(p.sigma_p[j], l);
  }
}

PROCRUSTES_HD Polar3 polar3_from_svd(const SignedSvd3& svd, bool allow_reflection) {
  SignedSvd3Of<double> s;
  for (int j = 0; j < 3; ++j) {
    for (int i = 0; i < 3; ++i) {
      s.U[j][i] = svd.U(i, j);
      s.V[j][i] = svd.V(i, j);
    }
    s.sigma[j] = svd.sigma(j);
  }
  Polar3Of<double> p;
  polar3_from_svd(s, allow_reflection, p);
  Polar3 out;
  lane_polar(p, 0, out);
  return out;
}

#if !defined(__CUDACC__) && !defined(__HIPCC__)
// N matrices M[0..N) in the lanes of Lanes<N, W> (svd3.h, lanes.h).
template <int N, int W>
PROCRUSTES_HD void polar3_lanes(const Mat3* M, bool allow_reflection, Polar3* out) {
  SignedSvd3Of<Lanes<N, W>> s;
  signed_svd3_columns<N, W>(M, s);
  Polar3Of<Lanes<N, W>> p;
  polar3_from_svd(s, allow_reflection, p);
  // Constant lane indices: with a loop variable gcc copied every lane vector to an indexable
  // temporary for each lane.
  [&]<int... l>(std::integer_sequence<int, l...>) {
    (lane_polar(p, l, out[l]), ...);
  }(std::make_integer_sequence<int, N>{});
}

// Kernels of other instruction sets, for groups of 16 and of 4 matrices (GPA's frames come in
// fours). csrc/ops/cpu/polar3_avx2.cpp sets them when it is linked in and the CPU has AVX2 (and
// PROCRUSTES_CPU_SIMD is not "sse2"); else they stay null and polar3 uses the baseline pieces.
// Pointers, so that these headers stay self-contained and no baseline code is ever compiled
// for AVX2.
struct Polar3Kernels {
  void (*lanes16)(const Mat3* M, bool allow_reflection, Polar3* out) = nullptr;
  void (*lanes4)(const Mat3* M, bool allow_reflection, Polar3* out) = nullptr;
};
inline Polar3Kernels polar3_kernels;
#endif

// Polar factors of N matrices at once: on the CPU in the lanes of vectors, on the GPU one after
// the other (N = 1 there). The CPU takes groups of 16 matrices in AVX2 pieces of 4 where the
// CPU has AVX2 (polar3_kernels), else groups of 8 in SSE2 pieces of 2: about as many
// independent chains as hide the latency of the rotations' square roots and divisions without
// spilling much (measured, docs/cpu.md); N = 4 (GPA) is one AVX2 piece or two SSE2 pieces.
// Either way each lane's result is bit-identical to N = 1.
template <int N>
PROCRUSTES_HD void polar3(const Mat3 (&M)[N], bool allow_reflection, Polar3 (&out)[N]) {
#if !defined(__CUDACC__) && !defined(__HIPCC__)
  if constexpr (N % 2 == 0) {
    if constexpr (N % 16 == 0) {
      if (polar3_kernels.lanes16 != nullptr) {
        for (int g = 0; g < N; g += 16) polar3_kernels.lanes16(M + g, allow_reflection, out + g);
        return;
      }
    } else if constexpr (N % 4 == 0) {
      if (polar3_kernels.lanes4 != nullptr) {
        for (int g = 0; g < N; g += 4) polar3_kernels.lanes4(M + g, allow_reflection, out + g);
        return;
      }
    }
    constexpr int G = N % 8 == 0 ? 8 : N;
    for (int g = 0; g < N; g += G) polar3_lanes<G, 2>(M + g, allow_reflection, out + g);
    return;
  }
#endif
  for (int l = 0; l < N; ++l) {
    SignedSvd3Of<double> s;
    signed_svd3_columns(M[l], s);
    Polar3Of<double> p;
    polar3_from_svd(s, allow_reflection, p);
    lane_polar(p, 0, out[l]);
  }
}

PROCRUSTES_HD Polar3 polar3(const Mat3& M, bool allow_reflection) {
  const Mat3 Ms[1] = {M};
  Polar3 out[1];
  polar3<1>(Ms, allow_reflection, out);
  return out[0];
}

// std::fmax ignoring NaN (exact_scale.h), and exact_scale, for double or lane vectors.
PROCRUSTES_HD double fmax_ignoring_nan(double a, double b) { return fmax_nan_ignored(a, b); }
template <typename L>
PROCRUSTES_HD L fmax_ignoring_nan(const L& a, const L& b) {
  return select(a == a, select(b > a, b, a), b);
}

PROCRUSTES_HD void exact_scale(double m, double& down, double& up) {
  const ExactScale e = exact_scale(m);
  down = e.down, up = e.up;
}

// dL/dM (out) given G = dL/dR and the factors saved by the forward (U' is recovered as R V),
// matrices as rows (A[i][j] is entry (i, j)), for double or lane vectors (kabsch_lanes.h):
// H = U'^T G V, Omega_ij = (H_ij - H_ji) d(sigma'_i + sigma'_j), dL/dM = U' Omega V^T, with
// d(t) = t / (t^2 + eps^2). The damped reciprocal squares the singular values: it runs on
// sigma' / 2^e (exact_scale.h), then divides by 2^e, so the gradient of 1e-200 * M is 1e200
// times that of M, not 0. out may not alias an input.
template <typename T>
PROCRUSTES_HD void polar3_vjp_of(const T (&G)[3][3], const T (&R)[3][3], const T (&V)[3][3], const T (&sigma_p)[3],
                                 T (&out)[3][3]) {
  using std::fabs;
  using std::sqrt;
  const T zero(0.0);
  T Up[3][3], A[3][3], H[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) Up[i][j] = R[i][0] * V[0][j] + R[i][1] * V[1][j] + R[i][2] * V[2][j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) A[i][j] = Up[0][i] * G[0][j] + Up[1][i] * G[1][j] + Up[2][i] * G[2][j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) H[i][j] = A[i][0] * V[0][j] + A[i][1] * V[1][j] + A[i][2] * V[2][j];
  T down, up;
  exact_scale(fmax_ignoring_nan(fabs(sigma_p[0]), fmax_ignoring_nan(fabs(sigma_p[1]), fabs(sigma_p[2]))), down, up);
  const T sp[3] = {sigma_p[0] * down, sigma_p[1] * down, sigma_p[2] * down};
  const T eps = T(kPolarDamping) * sqrt(sp[0] * sp[0] + sp[1] * sp[1] + sp[2] * sp[2]);
  const T eps2 = eps * eps;
  T Omega[3][3];
  for (int i = 0; i < 3; ++i) Omega[i][i] = zero;
  const int pairs[3][2] = {{0, 1}, {0, 2}, {1, 2}};
  for (int k = 0; k < 3; ++k) {
    const int i = pairs[k][0], j = pairs[k][1];
    const T t = sp[i] + sp[j];
    const T den = t * t + eps2;
    const T w = (H[i][j] - H[j][i]) * select(den > zero, t / den, zero) * down;
    Omega[i][j] = w;
    Omega[j][i] = -w;
  }
  T B[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) B[i][j] = Up[i][0] * Omega[0][j] + Up[i][1] * Omega[1][j] + Up[i][2] * Omega[2][j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) out[i][j] = B[i][0] * V[j][0] + B[i][1] * V[j][1] + B[i][2] * V[j][2];
}

PROCRUSTES_HD Mat3 polar3_vjp(const Mat3& G, const Mat3& R, const Mat3& V, const Vec3& sigma_p) {
  double g[3][3], r[3][3], v[3][3], sp[3], out[3][3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) g[i][j] = G(i, j), r[i][j] = R(i, j), v[i][j] = V(i, j);
    sp[i] = sigma_p(i);
  }
  polar3_vjp_of(g, r, v, sp, out);
  Mat3 M;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) M(i, j) = out[i][j];
  return M;
}

}  // namespace core
}  // namespace procrustes
