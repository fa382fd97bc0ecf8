// The implicit backward of GPA for one sequence: dL/dS at the converged fixed point, given the
// cotangents of (aligned, R, t, mean). The compiled twin of procrustes/gpa_implicit.py
// (implicit_vjp, structured_solve, _dense_solve, and the exact rescaling of
// _ImplicitGPA.backward); derivation in docs/gpa.md, section "implicit".
//
// Everything runs in double whatever the storage dtype, on the points times one exact power
// of two (exact_scale.h), so that the system, quadratic in the points, neither over- nor
// underflows. The gauge-reduced system H lambda = -u (H = -A^T, frames 2..F) is solved
//   - iterative: conjugate gradients preconditioned by H's 3x3 diagonal blocks, O(F P) per
//     iteration, iterations independent of F (falls back to a direct solve when it stalls);
//   - structured: Woodbury on the 3P-dimensional coupling through the mean, O(F P^2 + P^3);
//   - dense: Cholesky of the assembled (3F-3)^2 system, O(F^2 P + F^3);
// all shifted by eps = SOLVE_DAMPING |blockdiag(H)|_F and refined once against the unshifted
// system, as the Python code does. The status says which solve answered, or that none could
// vouch for the sequence (the structured solve's rule, or the dense Cholesky failing, or a
// non-finite input): the caller then solves it with the Python code (its LU fallback included).
//
// Matrices live in caller-owned scratch, row-major with rows padded to kImplicitPad doubles;
// symmetric ones hold their upper triangle. The inner loops run over contiguous rows from a
// multiple of kImplicitPad, so that the compiler can vectorise them across independent entries
// (every entry still rounds as in the scalar loop: no reassociation, -ffp-contract=off); the
// extra entries they write lie below the diagonal and are never read.
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

#include "exact_scale.h"
#include "io.h"
#include "macros.h"
#include "mat3.h"

namespace procrustes {
namespace core {

// procrustes/gpa_implicit.py's SOLVE_DAMPING, BACKWARD_ERROR, ITERATIVE_TOLERANCE and
// ITERATIVE_MAX_STEPS.
constexpr double kImplicitDamping = 1e-7;
constexpr double kImplicitBackwardError = 1e-12;
constexpr double kIterativeTolerance = 1e-16;
constexpr int kIterativeMaxSteps = 100;
constexpr int64_t kImplicitPad = 4;  // doubles: an AVX2 vector, two SSE2 ones
static_assert(kImplicitPad == 4, "the partial sums and panels below are written out for four lanes");

// The op's `solve` argument, and (as kImplicitUnsolved/Dense/Structured) what answered.
enum ImplicitSolve : int { kImplicitAuto = 0, kImplicitDense = 1, kImplicitStructured = 2, kImplicitIterative = 3 };
enum ImplicitStatus : int {
  kImplicitUnsolved = 0,
  kImplicitSolvedDense = 1,
  kImplicitSolvedStructured = 2,
  kImplicitSolvedIterative = 3
};

PROCRUSTES_HD int64_t implicit_padded(int64_t n) { return (n + kImplicitPad - 1) / kImplicitPad * kImplicitPad; }

// Multiply-adds per sequence of the direct solves (n = F - 1 solved frames, Q = 3P): the
// structured one forms the capacitance (3 n Q^2 / 2) and factors it (Q^3 / 6); the dense one
// forms the 3n x 3n Gram (P (3n)^2 / 2) and factors it ((3n)^3 / 6). The other work (O(n P))
// is common to both. The structured solve's run about 30 % faster (all of them in the packed
// rank updates).
PROCRUSTES_HD bool implicit_structured_is_cheaper(int64_t F, int64_t P) {
  const double n = static_cast<double>(F - 1), Q = 3.0 * static_cast<double>(P), N = 3.0 * n;
  return 0.7 * (1.5 * n * Q * Q + Q * Q * Q / 6.0) < 0.5 * static_cast<double>(P) * N * N + N * N * N / 6.0;
}

PROCRUSTES_HD int implicit_direct_solve(int64_t F, int64_t P) {
  return implicit_structured_is_cheaper(F, P) ? kImplicitStructured : kImplicitDense;
}

// The iterative solve costs O(n P) per step, and on converged problems it takes 10 to 60 steps
// (two solves together) whatever F. Measured on the op (1 thread, AVX2, deformation 0.3) it is
// the cheapest solve at every shape tried, P = 3 to 100 and F = 3 to 128 (docs/gpa.md), so
// "auto" picks it wherever there is a system to solve; where it stalls, the direct solve takes
// over.
PROCRUSTES_HD int implicit_pick_solve(int solve, int64_t F, int64_t P) {
  if (solve != kImplicitAuto) return solve;
  return F > 1 ? kImplicitIterative : implicit_direct_solve(F, P);
}

// The matrix scratch of a solve, in doubles: the structured one's Q x Q capacitance (Q = 3P),
// or the dense one's P x 3n transpose of b and 3n x 3n system; the iterative one needs none
// but keeps its direct fallback's.
PROCRUSTES_HD int64_t implicit_matrix_doubles(int64_t F, int64_t P, int solve) {
  const int64_t n = F - 1;
  if (n <= 0) return 0;
  int picked = implicit_pick_solve(solve, F, P);
  if (picked == kImplicitIterative) picked = implicit_direct_solve(F, P);
  if (picked == kImplicitStructured) return 3 * P * implicit_padded(3 * P);
  return (P + 3 * n) * implicit_padded(3 * n);
}

// One sequence's inputs, in the storage dtype: the fused forward's outputs and the cotangents
// (null where absent).
template <typename T>
struct ImplicitInputs {  // shapes for 3-D; 2-D's (gpa_implicit2d.h) have 2 for 3
  const T* aligned;  // (F, P, 3)
  const T* w;        // (F, P) or null (all ones)
  const T* R;        // (F, 3, 3)
  const T* t;        // (F, 3)
  const T* mean;     // (P, 3)
  const T* g_aligned;
  const T* g_R;
  const T* g_t;
  const T* g_mean;
};

// The working memory of one sequence (n = F - 1 solved frames, Qp = padded 3P), owned by the
// caller and reused across sequences; every entry read is written first for each sequence.
struct ImplicitScratch {
  double* A;           // F*P*3  aligned points times the power of two, 0 where masked
  double* b;           // n*3*P  b_ip = w_ip a_ip / sqrt(W_p) of frames 2..F, as rows b[i][x][p]
  double* m;           // P*3    the mean times the power of two
  double* mw;          // 3*P    m_p sqrt(W_p), as rows mw[x][p]
  double* inv_W;       // P      1 / W_p (0 where W_p = 0)
  double* inv_sqrt_W;  // P
  double* z;           // P*3    the VJP's z_p
  double* V;           // F*P*3  v_ip, the cotangent of aligned point (i, p) (with the mean's part)
  double* v_sum;       // F*3    sum_p v_ip
  double* u;           // F*3    dL/domega
  double* lam;         // F*3    the multipliers (lambda_1 = 0)
  double* g_c;         // F*3    dL/dc from the translations
  double* W_frame;     // F
  double* Delta;       // n*9    the diagonal blocks of H before the coupling
  double* H_diag;      // n*9    the diagonal blocks of H: Delta_i - (c_i I - E_i)
  double* Linv;        // n*6    L_i^{-1} of sym(Delta_i) + eps I = L_i L_i^T
  double* lam0;        // n*3
  double* y;           // n*3
  double* r;           // n*3
  double* x;           // n*3
  double* step;        // n*3    the iterative solve's search direction
  double* image;       // n*3    and its image under the system
  double* tq;          // Qp     a vector of the coupling space
  double* inv_diag;    // max(Qp, 3n)  1 / the pivots of the Cholesky factor
  double* zx;          // 12*Qp  the rows of Z_i for four frames
  double* matrix;      // implicit_matrix_doubles(F, P, solve)
};

PROCRUSTES_HD double* implicit_take(double* base, int64_t& at, int64_t count) {
  double* p = base == nullptr ? nullptr : base + at;
  at += count;
  return p;
}

// Lays the common scratch out from `base` (null: only counts it) and returns its size in
// doubles; `matrix` is the solve's (implicit_matrix_doubles).
PROCRUSTES_HD int64_t implicit_scratch_at(double* base, double* matrix, int64_t F, int64_t P, ImplicitScratch& s) {
  const int64_t n = F > 1 ? F - 1 : 0, Qp = implicit_padded(3 * P);
  int64_t at = 0;
  s.A = implicit_take(base, at, 3 * F * P);
  s.b = implicit_take(base, at, 3 * n * P);
  s.m = implicit_take(base, at, 3 * P);
  s.mw = implicit_take(base, at, 3 * P);
  s.inv_W = implicit_take(base, at, P);
  s.inv_sqrt_W = implicit_take(base, at, P);
  s.z = implicit_take(base, at, 3 * P);
  s.V = implicit_take(base, at, 3 * F * P);
  s.v_sum = implicit_take(base, at, 3 * F);
  s.u = implicit_take(base, at, 3 * F);
  s.lam = implicit_take(base, at, 3 * F);
  s.g_c = implicit_take(base, at, 3 * F);
  s.W_frame = implicit_take(base, at, F);
  s.Delta = implicit_take(base, at, 9 * n);
  s.H_diag = implicit_take(base, at, 9 * n);
  s.Linv = implicit_take(base, at, 6 * n);
  s.lam0 = implicit_take(base, at, 3 * n);
  s.y = implicit_take(base, at, 3 * n);
  s.r = implicit_take(base, at, 3 * n);
  s.x = implicit_take(base, at, 3 * n);
  s.step = implicit_take(base, at, 3 * n);
  s.image = implicit_take(base, at, 3 * n);
  s.tq = implicit_take(base, at, Qp);
  s.inv_diag = implicit_take(base, at, Qp > 3 * n ? Qp : 3 * n);
  s.zx = implicit_take(base, at, 12 * Qp);
  s.matrix = matrix;
  return at;
}

PROCRUSTES_HD int64_t implicit_common_doubles(int64_t F, int64_t P) {
  ImplicitScratch unused;
  return implicit_scratch_at(nullptr, nullptr, F, P, unused);
}

// sum_k x_k y_k in kImplicitPad partial sums (a single chain of dependent additions was the
// bottleneck of every short reduction here); the order is fixed, so every build rounds alike.
PROCRUSTES_HD double implicit_dot(const double* __restrict__ x, const double* __restrict__ y, int64_t n) {
  double part[kImplicitPad] = {0.0, 0.0, 0.0, 0.0};
  int64_t k = 0;
  for (; k + kImplicitPad <= n; k += kImplicitPad)
    for (int l = 0; l < kImplicitPad; ++l) part[l] += x[k + l] * y[k + l];
  for (int l = 0; k < n; ++k, ++l) part[l] += x[k] * y[k];
  return (part[0] + part[1]) + (part[2] + part[3]);
}

// ---------------------------------------------------------------------------------------------
// small dense kernels (row-major, leading dimension ld, a multiple of kImplicitPad)
// ---------------------------------------------------------------------------------------------

// A[j][k] -= (or +=) sum_r C[r][j] C[r][k] over the kRows rows of C, for the upper triangle
// (k >= j, from j rounded down to kImplicitPad) of the rows j < rows and the columns k < cols.
// kRows rows at once: each entry of A is loaded and stored once per kRows products, which the
// rank-1 loop made its bottleneck. Rows of C that are all zero at j (masked points) add nothing.
template <int kRows, bool kSubtract>
PROCRUSTES_HD void implicit_rank_update(double* __restrict__ A, int64_t rows, int64_t cols, int64_t lda,
                                        const double* __restrict__ C, int64_t ldc) {
  for (int64_t j = 0; j < rows; ++j) {
    double a[kRows];
    bool any = false;
    for (int r = 0; r < kRows; ++r) {
      a[r] = C[r * ldc + j];
      any = any || a[r] != 0.0;
    }
    if (!any) continue;
    double* __restrict__ row = A + j * lda;
    for (int64_t k = j & ~(kImplicitPad - 1); k < cols; ++k) {
      double sum = a[0] * C[k];
      for (int r = 1; r < kRows; ++r) sum += a[r] * C[r * ldc + k];
      row[k] = kSubtract ? row[k] - sum : row[k] + sum;
    }
  }
}

// Index of row r, column c of kRows rows packed in panels of kImplicitPad columns,
// [c / 4][r][c % 4]: the rank update then reads one panel from one pointer (12 row pointers
// did not fit the registers).
template <int kRows>
PROCRUSTES_HD int64_t implicit_packed(int r, int64_t c) {
  return (c / kImplicitPad * kRows + r) * kImplicitPad + c % kImplicitPad;
}

// implicit_rank_update with C packed (implicit_packed, cols a multiple of kImplicitPad and
// C zero beyond the columns that exist).
template <int kRows, bool kSubtract>
PROCRUSTES_HD void implicit_rank_update_packed(double* __restrict__ A, int64_t rows, int64_t cols, int64_t lda,
                                               const double* __restrict__ C) {
  for (int64_t j = 0; j < rows; ++j) {
    double a[kRows];
    bool any = false;
    for (int r = 0; r < kRows; ++r) {
      a[r] = C[implicit_packed<kRows>(r, j)];
      any = any || a[r] != 0.0;
    }
    if (!any) continue;
    double* __restrict__ row = A + j * lda;
    for (int64_t k0 = j / kImplicitPad; k0 < cols / kImplicitPad; ++k0) {
      const double* __restrict__ panel = C + k0 * kRows * kImplicitPad;
      double sum[kImplicitPad];
      for (int l = 0; l < kImplicitPad; ++l) sum[l] = a[0] * panel[l];
      for (int r = 1; r < kRows; ++r)
        for (int l = 0; l < kImplicitPad; ++l) sum[l] += a[r] * panel[r * kImplicitPad + l];
      double* __restrict__ out = row + k0 * kImplicitPad;
      for (int l = 0; l < kImplicitPad; ++l) out[l] = kSubtract ? out[l] - sum[l] : out[l] + sum[l];
    }
  }
}

// implicit_rank_update for 1 <= count <= 4 rows (the blocks' remainders).
template <bool kSubtract>
PROCRUSTES_HD void implicit_rank_update_upto4(int count, double* A, int64_t rows, int64_t cols, int64_t lda,
                                              const double* C, int64_t ldc) {
  switch (count) {
    case 4: implicit_rank_update<4, kSubtract>(A, rows, cols, lda, C, ldc); break;
    case 3: implicit_rank_update<3, kSubtract>(A, rows, cols, lda, C, ldc); break;
    case 2: implicit_rank_update<2, kSubtract>(A, rows, cols, lda, C, ldc); break;
    default: implicit_rank_update<1, kSubtract>(A, rows, cols, lda, C, ldc); break;
  }
}

// In place, the upper Cholesky factor U (A = U^T U) of the symmetric n x n matrix whose upper
// triangle A holds, and 1 / U_jj in inv_diag; false at a non-positive (or NaN) pivot, as
// LAPACK's potrf. In panels of 4 rows: each panel is factored row by row, then the rows below
// take its rank-4 update at once. Columns up to ld are processed (they must be 0 beyond n).
PROCRUSTES_HD bool implicit_cholesky_upper(double* __restrict__ A, int64_t n, int64_t ld, double* __restrict__ inv_diag) {
  for (int64_t j0 = 0; j0 < n; j0 += 4) {
    const int64_t j1 = j0 + 4 < n ? j0 + 4 : n;
    for (int64_t j = j0; j < j1; ++j) {
      double* __restrict__ row = A + j * ld;
      const double d = row[j];
      if (!(d > 0.0)) return false;
      const double pivot = std::sqrt(d), inv = 1.0 / pivot;
      row[j] = pivot;
      inv_diag[j] = inv;
      for (int64_t k = j + 1; k < ld; ++k) row[k] *= inv;
      for (int64_t i = j + 1; i < j1; ++i) {
        const double a = row[i];
        double* __restrict__ target = A + i * ld;
        for (int64_t k = i; k < ld; ++k) target[k] -= a * row[k];
      }
    }
    if (j1 < n)
      implicit_rank_update_upto4<true>(static_cast<int>(j1 - j0), A + j1 * ld + j1, n - j1, ld - j1, ld,
                                       A + j0 * ld + j1, ld);
  }
  return true;
}

// x = (U^T U)^{-1} x for the factor of implicit_cholesky_upper (with its reciprocal pivots:
// a division on every step's critical path was this solve's bottleneck).
PROCRUSTES_HD void implicit_cholesky_solve(const double* __restrict__ U, const double* __restrict__ inv_diag, int64_t n,
                                           int64_t ld, double* __restrict__ x) {
  for (int64_t j = 0; j < n; ++j) {  // U^T y = x, by columns of U^T (rows of U)
    const double* __restrict__ row = U + j * ld;
    const double yj = x[j] * inv_diag[j];
    x[j] = yj;
    for (int64_t k = j + 1; k < n; ++k) x[k] -= row[k] * yj;
  }
  for (int64_t j = n - 1; j >= 0; --j)  // U x = y
    x[j] = (x[j] - implicit_dot(U + j * ld + j + 1, x + j + 1, n - j - 1)) * inv_diag[j];
}

// ---------------------------------------------------------------------------------------------
// the coupling V (blocks V_ip = [b_ip]x) applied without forming it
// ---------------------------------------------------------------------------------------------

// (V^T x)_p = sum_i x_i x b_ip, into tq ordered (y, p) like the rows of b.
PROCRUSTES_HD void implicit_Vt(const double* __restrict__ b, const double* __restrict__ x, int64_t n, int64_t P,
                               double* __restrict__ tq) {
  for (int64_t k = 0; k < 3 * P; ++k) tq[k] = 0.0;
  double* __restrict__ t0 = tq;
  double* __restrict__ t1 = tq + P;
  double* __restrict__ t2 = tq + 2 * P;
  for (int64_t i = 0; i < n; ++i) {
    const double* __restrict__ b0 = b + 3 * P * i;
    const double* __restrict__ b1 = b0 + P;
    const double* __restrict__ b2 = b1 + P;
    const double x0 = x[3 * i], x1 = x[3 * i + 1], x2 = x[3 * i + 2];
    for (int64_t p = 0; p < P; ++p) {
      t0[p] += x1 * b2[p] - x2 * b1[p];
      t1[p] += x2 * b0[p] - x0 * b2[p];
      t2[p] += x0 * b1[p] - x1 * b0[p];
    }
  }
}

// (V t)_i = sum_p b_ip x t_p, for tq ordered (y, p).
PROCRUSTES_HD void implicit_V(const double* __restrict__ b, const double* __restrict__ tq, int64_t n, int64_t P,
                              double* __restrict__ out) {
  const double* t0 = tq;
  const double* t1 = tq + P;
  const double* t2 = tq + 2 * P;
  for (int64_t i = 0; i < n; ++i) {
    const double* b0 = b + 3 * P * i;
    const double* b1 = b0 + P;
    const double* b2 = b1 + P;
    out[3 * i] = implicit_dot(b1, t2, P) - implicit_dot(b2, t1, P);
    out[3 * i + 1] = implicit_dot(b2, t0, P) - implicit_dot(b0, t2, P);
    out[3 * i + 2] = implicit_dot(b0, t1, P) - implicit_dot(b1, t0, P);
  }
}

// L^{-1} of the 3x3 Cholesky factor of the symmetric D (entries i00, i10, i11, i20, i21, i22),
// as procrustes/gpa_implicit.py's _cholesky3; false where D is not positive definite.
PROCRUSTES_HD bool implicit_cholesky3(const Mat3& D, double* e) {
  const double d00 = D(0, 0), d10 = D(1, 0), d11 = D(1, 1), d20 = D(2, 0), d21 = D(2, 1), d22 = D(2, 2);
  if (!(d00 > 0.0)) return false;
  const double l00 = std::sqrt(d00), l10 = d10 / l00, l20 = d20 / l00;
  const double p1 = d11 - l10 * l10;
  if (!(p1 > 0.0)) return false;
  const double l11 = std::sqrt(p1), l21 = (d21 - l20 * l10) / l11;
  const double p2 = d22 - l20 * l20 - l21 * l21;
  if (!(p2 > 0.0)) return false;
  const double l22 = std::sqrt(p2);
  const double i00 = 1.0 / l00, i11 = 1.0 / l11, i22 = 1.0 / l22;
  const double i10 = -l10 * i00 / l11, i21 = -l21 * i11 / l22, i20 = -(l20 * i00 + l21 * i10) / l22;
  e[0] = i00, e[1] = i10, e[2] = i11, e[3] = i20, e[4] = i21, e[5] = i22;
  return std::isfinite(i00 + i10 + i11 + i20 + i21 + i22);
}

// (L L^T)^{-1} v = L^{-T} (L^{-1} v), from the entries of L^{-1}: never N = L^{-T} L^{-1} itself,
// which overflows where eps is tiny (an all-zero sequence) although N v does not.
PROCRUSTES_HD Vec3 implicit_apply_N(const double* e, const Vec3& v) {
  const double a0 = e[0] * v(0), a1 = e[1] * v(0) + e[2] * v(1), a2 = e[3] * v(0) + e[4] * v(1) + e[5] * v(2);
  return Vec3(e[0] * a0 + e[1] * a1 + e[3] * a2, e[2] * a1 + e[4] * a2, e[5] * a2);
}

PROCRUSTES_HD Vec3 implicit_vec(const double* p) { return Vec3(p[0], p[1], p[2]); }

PROCRUSTES_HD void implicit_put(const Vec3& v, double* p) { p[0] = v(0), p[1] = v(1), p[2] = v(2); }

PROCRUSTES_HD Mat3 implicit_mat(const double* p) {
  Mat3 M;
  for (int k = 0; k < 9; ++k) M(k / 3, k % 3) = p[k];
  return M;
}

// |x|^2 over n entries, in order.
PROCRUSTES_HD double implicit_sq_n(const double* x, int64_t n) {
  double s = 0.0;
  for (int64_t k = 0; k < n; ++k) s += x[k] * x[k];
  return s;
}

// |x|^2 over the n solved frames' 3-vectors.
PROCRUSTES_HD double implicit_sq(const double* x, int64_t n) { return implicit_sq_n(x, 3 * n); }

// out = V V^T lam, the coupling through the mean.
PROCRUSTES_HD void implicit_coupled(const ImplicitScratch& s, int64_t n, int64_t P, const double* lam, double* out) {
  implicit_Vt(s.b, lam, n, P, s.tq);
  implicit_V(s.b, s.tq, n, P, out);
}

// out_i = u_i + Delta_i lam_i - (V V^T lam)_i: u - A^T lam against the unshifted, unsymmetrised
// system (frames 2..F).
PROCRUSTES_HD void implicit_residual(const ImplicitScratch& s, int64_t n, int64_t P, const double* lam, double* out) {
  implicit_coupled(s, n, P, lam, out);
  for (int64_t i = 0; i < n; ++i) {
    const Vec3 Dl = mul(implicit_mat(s.Delta + 9 * i), implicit_vec(lam + 3 * i));
    for (int k = 0; k < 3; ++k) out[3 * i + k] = s.u[3 * (i + 1) + k] + Dl(k) - out[3 * i + k];
  }
}

// ---------------------------------------------------------------------------------------------
// the solves of H lambda = -u on frames 2..F
// ---------------------------------------------------------------------------------------------

// The shift eps = SOLVE_DAMPING |blockdiag(H)|_F (the same in every solve; docs/gpa.md, "The
// shift"), from the squared norm of the diagonal blocks that the frame pass accumulates.
PROCRUSTES_HD double implicit_shift(double diagonal_norm) {
  return kImplicitDamping * (diagonal_norm > std::numeric_limits<double>::min() ? diagonal_norm
                                                                                 : std::numeric_limits<double>::min());
}

// The true residuals of lam0 (frames 2..F): u + H lam0 against the unshifted, unsymmetrised
// system into `unshifted` (what the refinement step solves against), and the squared norm of
// u + (sym(Delta) + eps I - V V^T) lam0, the residual in the system the structured solve
// factors and the iterative one iterates on (the backward error both vouch for), returned.
PROCRUSTES_HD double implicit_true_residuals(const ImplicitScratch& s, int64_t n, int64_t P, double eps,
                                             const double* lam0, double* unshifted) {
  const double* u = s.u + 3;
  implicit_coupled(s, n, P, lam0, unshifted);
  double factored2 = 0.0;
  for (int64_t i = 0; i < n; ++i) {
    const double* D = s.Delta + 9 * i;
    const double* l = lam0 + 3 * i;
    for (int r = 0; r < 3; ++r) {
      double full = 0.0, sym = 0.0;
      for (int c = 0; c < 3; ++c) {
        full += D[3 * r + c] * l[c];
        sym += (0.5 * (D[3 * r + c] + D[3 * c + r]) + (r == c ? eps : 0.0)) * l[c];
      }
      const double coupled = unshifted[3 * i + r], ur = u[3 * i + r];
      const double f = ur + sym - coupled;
      factored2 += f * f;
      unshifted[3 * i + r] = ur + full - coupled;
    }
  }
  return factored2;
}

// x = (Delta_s - V V^T)^{-1} r by Woodbury: y = N r, x = y + N V S^{-1} V^T y.
PROCRUSTES_HD void implicit_woodbury_solve(const ImplicitScratch& s, int64_t n, int64_t P, const double* S,
                                           const double* r, double* x) {
  const int64_t Q = 3 * P, Qp = implicit_padded(Q);
  for (int64_t i = 0; i < n; ++i) implicit_put(implicit_apply_N(s.Linv + 6 * i, implicit_vec(r + 3 * i)), s.y + 3 * i);
  implicit_Vt(s.b, s.y, n, P, s.tq);
  implicit_cholesky_solve(S, s.inv_diag, Q, Qp, s.tq);
  implicit_V(s.b, s.tq, n, P, x);
  for (int64_t i = 0; i < n; ++i) {
    const Vec3 v = implicit_vec(s.y + 3 * i) + implicit_apply_N(s.Linv + 6 * i, implicit_vec(x + 3 * i));
    implicit_put(v, x + 3 * i);
  }
}

// lambda from the structured solve; false where it cannot vouch for it (procrustes/
// gpa_implicit.py, structured_solve: a 3x3 block or the capacitance not positive definite, the
// backward error of the first solve above kImplicitBackwardError, a non-finite value).
// `norm_H` is |blockdiag(H)|_F, the scale of the shift and of the backward error.
PROCRUSTES_HD bool implicit_structured(const ImplicitScratch& s, int64_t n, int64_t P, double norm_H) {
  const int64_t Q = 3 * P, Qp = implicit_padded(Q);
  double* __restrict__ S = s.matrix;
  const double eps = implicit_shift(norm_H);
  if (!std::isfinite(eps)) return false;
  for (int64_t k = 0; k < Q * Qp; ++k) S[k] = 0.0;
  for (int64_t j = 0; j < Q; ++j) S[j * Qp + j] = 1.0;
  for (int64_t k = 0; k < 12 * Qp; ++k) s.zx[k] = 0.0;  // the padding columns stay 0
  for (int64_t i0 = 0; i0 < n; i0 += 4) {
    const int frames = static_cast<int>(n - i0 < 4 ? n - i0 : 4);
    for (int f = 0; f < frames; ++f) {
      const int64_t i = i0 + f;
      const double* D = s.Delta + 9 * i;
      Mat3 Ds;
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) Ds(r, c) = 0.5 * (D[3 * r + c] + D[3 * c + r]) + (r == c ? eps : 0.0);
      double* e = s.Linv + 6 * i;
      if (!implicit_cholesky3(Ds, e)) return false;
      // Rows x of Z_i = L_i^{-1} [b_ip]x: (l_x x b_ip)^T, l_x the rows of L^{-1}, at (y, p).
      const double* b0 = s.b + 3 * P * i;
      const double* b1 = b0 + P;
      const double* b2 = b1 + P;
      double* z = s.zx;
      const int r = 3 * f;
      const double i00 = e[0], i10 = e[1], i11 = e[2], i20 = e[3], i21 = e[4], i22 = e[5];
      for (int64_t p = 0; p < P; ++p) {
        const double c0 = b0[p], c1 = b1[p], c2 = b2[p];
        z[implicit_packed<12>(r, p)] = 0.0;
        z[implicit_packed<12>(r, P + p)] = -i00 * c2;
        z[implicit_packed<12>(r, 2 * P + p)] = i00 * c1;
        z[implicit_packed<12>(r + 1, p)] = i11 * c2;
        z[implicit_packed<12>(r + 1, P + p)] = -i10 * c2;
        z[implicit_packed<12>(r + 1, 2 * P + p)] = i10 * c1 - i11 * c0;
        z[implicit_packed<12>(r + 2, p)] = i21 * c2 - i22 * c1;
        z[implicit_packed<12>(r + 2, P + p)] = i22 * c0 - i20 * c2;
        z[implicit_packed<12>(r + 2, 2 * P + p)] = i20 * c1 - i21 * c0;
      }
    }
    if (frames < 4)  // the last block's absent frames add 0
      for (int r = 3 * frames; r < 12; ++r)
        for (int64_t c = 0; c < Qp; ++c) s.zx[implicit_packed<12>(r, c)] = 0.0;
    implicit_rank_update_packed<12, true>(S, Q, Qp, Qp, s.zx);  // S -= Z^T Z over these frames at once
  }
  if (!implicit_cholesky_upper(S, Q, Qp, s.inv_diag)) return false;

  const double* u = s.u + 3;  // frames 2..F
  implicit_woodbury_solve(s, n, P, S, u, s.lam0);
  for (int64_t k = 0; k < 3 * n; ++k) s.lam0[k] = -s.lam0[k];
  const double factored2 = implicit_true_residuals(s, n, P, eps, s.lam0, s.r);
  implicit_woodbury_solve(s, n, P, S, s.r, s.x);
  double* lam = s.lam + 3;
  bool finite = true;
  for (int64_t k = 0; k < 3 * n; ++k) {
    lam[k] = s.lam0[k] - s.x[k];
    finite = finite && std::isfinite(lam[k]);
  }
  const double bound = kImplicitBackwardError * (norm_H * std::sqrt(implicit_sq(s.lam0, n)) + std::sqrt(implicit_sq(u, n)));
  return finite && std::sqrt(factored2) <= bound;
}

// lambda from the dense solve (procrustes/gpa_implicit.py, _dense_solve of
// negated_gauge_reduced_system): the lower triangle of H + eps I factored (held as the upper
// triangle of its transpose), one refinement step; false where that Cholesky fails.
PROCRUSTES_HD bool implicit_dense(const ImplicitScratch& s, int64_t n, int64_t P, double norm_H) {
  const int64_t N = 3 * n, Np = implicit_padded(N);
  double* __restrict__ bt = s.matrix;       // P x Np: bt[p][(i, x)] = b_ip,x
  double* __restrict__ H = bt + P * Np;     // N x Np
  for (int64_t p = 0; p < P; ++p) {
    double* row = bt + p * Np;
    for (int64_t i = 0; i < n; ++i)
      for (int x = 0; x < 3; ++x) row[3 * i + x] = s.b[3 * P * i + x * P + p];
    for (int64_t k = N; k < Np; ++k) row[k] = 0.0;
  }
  for (int64_t k = 0; k < N * Np; ++k) H[k] = 0.0;
  for (int64_t p = 0; p < P; ++p) {  // G = sum_p c_p c_p^T, c_p = (b_ip,x) over (i, x); upper triangle
    const double* __restrict__ c = bt + p * Np;
    for (int64_t j = 0; j < N; ++j) {
      const double a = c[j];
      if (a == 0.0) continue;
      double* __restrict__ row = H + j * Np;
      for (int64_t k = j & ~(kImplicitPad - 1); k < Np; ++k) row[k] += a * c[k];
    }
  }
  // Blocks (i, k), i <= k, of G hold sum_p b_ip b_kp^T; H's block (k, i) is sum_p b_ip b_kp^T -
  // (b_ip . b_kp) I (+ Delta_k for k = i), and its transpose is what is factored there.
  for (int64_t i = 0; i < n; ++i)
    for (int64_t k = i; k < n; ++k) {
      double G[9];
      for (int x = 0; x < 3; ++x)
        for (int y = 0; y < 3; ++y)
          G[3 * x + y] = (k == i && y < x) ? H[(3 * i + y) * Np + 3 * k + x] : H[(3 * i + x) * Np + 3 * k + y];
      const double tr = G[0] + G[4] + G[8];
      double blk[9];  // H's block (k, i)
      for (int x = 0; x < 3; ++x)
        for (int y = 0; y < 3; ++y) blk[3 * x + y] = G[3 * x + y] - (x == y ? tr : 0.0);
      if (k == i)
        for (int q = 0; q < 9; ++q) blk[q] += s.Delta[9 * i + q];
      for (int x = 0; x < 3; ++x)  // the upper triangle of H^T: H^T[(i, y), (k, x)] = H[(k, x), (i, y)]
        for (int y = 0; y < 3; ++y)
          if (k != i || y <= x) H[(3 * i + y) * Np + 3 * k + x] = blk[3 * x + y];
    }
  const double eps = implicit_shift(norm_H);
  for (int64_t j = 0; j < N; ++j) H[j * Np + j] += eps;
  if (!implicit_cholesky_upper(H, N, Np, s.inv_diag)) return false;
  for (int64_t k = 0; k < N; ++k) s.lam0[k] = -s.u[3 + k];
  implicit_cholesky_solve(H, s.inv_diag, N, Np, s.lam0);
  implicit_residual(s, n, P, s.lam0, s.r);
  implicit_cholesky_solve(H, s.inv_diag, N, Np, s.r);
  for (int64_t k = 0; k < N; ++k) s.lam[3 + k] = s.lam0[k] - s.r[k];
  return true;
}

// out = (sym(Delta) + eps I - V V^T) x: the system the iterative solve works on, the one the
// structured solve factors.
PROCRUSTES_HD void implicit_apply_shifted(const ImplicitScratch& s, int64_t n, int64_t P, double eps, const double* x,
                                          double* out) {
  implicit_coupled(s, n, P, x, out);
  for (int64_t i = 0; i < n; ++i) {
    const double* D = s.Delta + 9 * i;
    const double* l = x + 3 * i;
    for (int r = 0; r < 3; ++r) {
      double sym = 0.0;
      for (int c = 0; c < 3; ++c) sym += (0.5 * (D[3 * r + c] + D[3 * c + r]) + (r == c ? eps : 0.0)) * l[c];
      out[3 * i + r] = sym - out[3 * i + r];
    }
  }
}

// H lambda = -u on frames 2..F in 3-D, as the iterative solve sees it: kDof unknowns per
// frame, the shifted system (implicit_apply_shifted), its 3x3 diagonal blocks as the
// preconditioner and the true residuals that vouch for a solution. The 2-D core
// (gpa_implicit2d.h) supplies its own with kDof = 1, so that both run one implicit_cg and one
// implicit_iterative_solve.
struct ImplicitSystem3 {
  static constexpr int kDof = 3;
  const ImplicitScratch& s;
  int64_t n, P;
  double eps;
  // The preconditioner's factors into s.Linv; false where a block is not positive definite.
  PROCRUSTES_HD bool factor() const {
    for (int64_t i = 0; i < n; ++i) {
      const double* D = s.H_diag + 9 * i;
      Mat3 Ds;
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) Ds(r, c) = 0.5 * (D[3 * r + c] + D[3 * c + r]) + (r == c ? eps : 0.0);
      if (!implicit_cholesky3(Ds, s.Linv + 6 * i)) return false;
    }
    return true;
  }
  PROCRUSTES_HD void precondition(const double* r, double* z) const {
    for (int64_t i = 0; i < n; ++i) implicit_put(implicit_apply_N(s.Linv + 6 * i, implicit_vec(r + 3 * i)), z + 3 * i);
  }
  PROCRUSTES_HD void apply(const double* x, double* out) const { implicit_apply_shifted(s, n, P, eps, x, out); }
  PROCRUSTES_HD double true_residuals(const double* lam0, double* unshifted) const {
    return implicit_true_residuals(s, n, P, eps, lam0, unshifted);
  }
};

// x = (sym(Delta) + eps I - V V^T)^{-1} rhs by conjugate gradients from x = 0, preconditioned by
// the system's diagonal blocks (System::precondition). Stops once the updated residual
// |rhs - A x| is at most stop + stop_x |x|; false where it is not within kIterativeMaxSteps
// steps, or where a step finds the system not positive definite.
template <typename System>
PROCRUSTES_HD bool implicit_cg(const System& sys, const ImplicitScratch& s, const double* rhs, double* x, double stop,
                               double stop_x) {
  const int64_t N = System::kDof * sys.n;
  double* __restrict__ r = s.r;
  double* __restrict__ z = s.y;
  double* __restrict__ d = s.step;
  double* __restrict__ q = s.image;
  double rz = 0.0, rr = 0.0;
  for (int64_t k = 0; k < N; ++k) x[k] = 0.0, r[k] = rhs[k], rr += rhs[k] * rhs[k];
  if (std::sqrt(rr) <= stop) return true;
  sys.precondition(r, z);
  for (int64_t k = 0; k < N; ++k) d[k] = z[k], rz += r[k] * z[k];
  for (int step = 0; step < kIterativeMaxSteps; ++step) {
    sys.apply(d, q);
    const double curvature = implicit_dot(d, q, N);
    if (!(curvature > 0.0) || !(rz > 0.0)) return false;
    const double alpha = rz / curvature;
    double xx = 0.0;
    rr = 0.0;
    for (int64_t k = 0; k < N; ++k) {
      x[k] += alpha * d[k];
      r[k] -= alpha * q[k];
      xx += x[k] * x[k];
      rr += r[k] * r[k];
    }
    if (!std::isfinite(rr)) return false;
    if (std::sqrt(rr) <= stop + stop_x * std::sqrt(xx)) return true;
    sys.precondition(r, z);
    const double rz_next = implicit_dot(r, z, N), beta = rz_next / rz;
    rz = rz_next;
    for (int64_t k = 0; k < N; ++k) d[k] = z[k] + beta * d[k];
  }
  return false;
}

// lambda (frames 2..F, into s.lam + kDof) from the iterative solve (procrustes/gpa_implicit.py,
// iterative_solve): conjugate gradients on the system the structured solve factors, then the
// same refinement against the unshifted system; false where it cannot vouch for lambda (a
// diagonal block not positive definite, no convergence, the first solve's true backward error
// above kImplicitBackwardError, a non-finite value). `norm_H` is |blockdiag(H)|_F.
template <typename System>
PROCRUSTES_HD bool implicit_iterative_solve(const System& sys, const ImplicitScratch& s, double norm_H) {
  const int64_t N = System::kDof * sys.n;
  if (!sys.factor()) return false;
  const double* u = s.u + System::kDof;  // frames 2..F
  const double norm_u = std::sqrt(implicit_sq_n(u, N));
  if (!std::isfinite(norm_u)) return false;  // else its infinite stopping bound would accept x = 0
  for (int64_t k = 0; k < N; ++k) s.x[k] = -u[k];
  if (!implicit_cg(sys, s, s.x, s.lam0, kIterativeTolerance * norm_u, kIterativeTolerance * norm_H)) return false;
  const double factored2 = sys.true_residuals(s.lam0, s.x);
  const double scale = norm_H * std::sqrt(implicit_sq_n(s.lam0, N)) + norm_u;
  if (!std::isfinite(scale) || !(std::sqrt(factored2) <= kImplicitBackwardError * scale)) return false;
  double* lam = s.lam + System::kDof;
  if (!implicit_cg(sys, s, s.x, lam, kIterativeTolerance * scale, 0.0)) return false;
  bool finite = true;
  for (int64_t k = 0; k < N; ++k) {
    lam[k] = s.lam0[k] - lam[k];
    finite = finite && std::isfinite(lam[k]);
  }
  return finite;
}

// The 3-D iterative solve; false sends the caller to a direct solve.
PROCRUSTES_HD bool implicit_iterative(const ImplicitScratch& s, int64_t n, int64_t P, double norm_H) {
  const double eps = implicit_shift(norm_H);
  if (!std::isfinite(eps)) return false;
  return implicit_iterative_solve(ImplicitSystem3{s, n, P, eps}, s, norm_H);
}

// ---------------------------------------------------------------------------------------------
// the sequence: rescaling, u, the solve, and dL/dS
// ---------------------------------------------------------------------------------------------

template <typename T>
PROCRUSTES_HD double implicit_weight(const T* w, int64_t k) {
  return w == nullptr ? 1.0 : static_cast<double>(w[k]);
}

PROCRUSTES_HD double implicit_reciprocal(double x) { return x > 0.0 ? 1.0 / x : 0.0; }

// The power of two that brings the largest unmasked coordinate into [0.5, 1) (exact_scale.h);
// 1 where one is not finite (the sequence's gradient is not finite then anyway). Branch-free,
// in kImplicitPad lanes (one chain of dependent max and add was its bottleneck): a - a is 0 for
// a finite a and NaN otherwise, and their sum says whether all were finite.
template <int D, typename T>
PROCRUSTES_HD double implicit_down(const T* aligned, const T* w, int64_t F, int64_t P) {
  double largest[kImplicitPad] = {0.0, 0.0, 0.0, 0.0}, finite[kImplicitPad] = {0.0, 0.0, 0.0, 0.0};
  const int64_t count = D * F * P;
  int64_t k = 0;
  if (w == nullptr) {
    for (; k + kImplicitPad <= count; k += kImplicitPad)
      for (int l = 0; l < kImplicitPad; ++l) {
        const double a = std::fabs(static_cast<double>(aligned[k + l]));
        finite[l] += a - a;
        largest[l] = a > largest[l] ? a : largest[l];
      }
  }
  for (int l = 0; k < count; ++k, l = (l + 1) % kImplicitPad) {
    const double a = (w == nullptr || w[k / D] != T(0)) ? std::fabs(static_cast<double>(aligned[k])) : 0.0;
    finite[l] += a - a;
    largest[l] = a > largest[l] ? a : largest[l];
  }
  double top = 0.0, all = 0.0;
  for (int l = 0; l < kImplicitPad; ++l) {
    all += finite[l];
    top = largest[l] > top ? largest[l] : top;
  }
  return all == 0.0 ? exact_scale(top).down : 1.0;
}

// W_p, W_i, the mean (scaled) and m_p sqrt(W_p), for points of D coordinates.
template <int D, typename T>
PROCRUSTES_HD void implicit_weights(const ImplicitInputs<T>& in, int64_t F, int64_t P, double down,
                                    const ImplicitScratch& s) {
  for (int64_t p = 0; p < P; ++p) s.inv_W[p] = in.w == nullptr ? static_cast<double>(F) : 0.0;  // W_p, for now
  for (int64_t i = 0; i < F; ++i) {
    double W = in.w == nullptr ? static_cast<double>(P) : 0.0;
    if (in.w != nullptr)
      for (int64_t p = 0; p < P; ++p) {
        const double wp = static_cast<double>(in.w[P * i + p]);
        W += wp;
        s.inv_W[p] += wp;
      }
    s.W_frame[i] = W;
  }
  for (int64_t p = 0; p < P; ++p) {
    const double W = s.inv_W[p];
    const double sqrt_W = W > 0.0 ? std::sqrt(W) : 0.0;
    s.inv_W[p] = implicit_reciprocal(W);
    s.inv_sqrt_W[p] = implicit_reciprocal(sqrt_W);
    for (int k = 0; k < D; ++k) {
      s.m[D * p + k] = static_cast<double>(in.mean[D * p + k]) * down;
      s.mw[k * P + p] = s.m[D * p + k] * sqrt_W;
    }
  }
}

// One pass over the points, frame by frame: A (masked, scaled), v_ip = dL/da_ip + w_ip dL/dm_p
// / W_p (kept in `V`, null without cotangents of aligned and mean), u_i = sum_p a_ip x v_ip +
// vee(G_R R^T - R G_R^T) + t_i x g_t,i, dL/dc_i = -R_i^T g_t,i and sum_p v_ip; for frames
// 2..F also b (rows b[i][x][p]), Delta_i = tr(M_i) I - M_i^T with M_i = sum_p b_ip (sqrt(W_p)
// m_p)^T, H's diagonal blocks H_ii = Delta_i - (c_i I - E_i) (E_i = sum_p b_ip b_ip^T, c_i =
// tr E_i) and the sum of their squared norms, returned.
template <typename T>
PROCRUSTES_HD double implicit_frame_pass(const ImplicitInputs<T>& in, int64_t F, int64_t P, double down, bool center,
                                         const ImplicitScratch& s, double* V, double* v_sum) {
  double diagonal = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    double* b0 = s.b + 3 * P * (i > 0 ? i - 1 : 0);  // written for frames 2..F only
    double* b1 = b0 + P;
    double* b2 = b1 + P;
    double u0 = 0.0, u1 = 0.0, u2 = 0.0, vs0 = 0.0, vs1 = 0.0, vs2 = 0.0;
    for (int64_t p = 0; p < P; ++p) {
      const int64_t k = P * i + p;
      const double wp = implicit_weight(in.w, k);
      const T* x = in.aligned + 3 * k;
      const bool keep = wp != 0.0;
      // In locals, stored once: reading back what was just stored as scalars stalled the
      // vector loads that followed (store forwarding).
      const double x0 = static_cast<double>(x[0]) * down, x1 = static_cast<double>(x[1]) * down,
                   x2 = static_cast<double>(x[2]) * down;
      const double a0 = keep ? x0 : 0.0, a1 = keep ? x1 : 0.0, a2 = keep ? x2 : 0.0;
      double* a = s.A + 3 * k;
      a[0] = a0, a[1] = a1, a[2] = a2;
      if (V != nullptr) {
        double v0 = 0.0, v1 = 0.0, v2 = 0.0;
        if (in.g_aligned != nullptr) {
          const T* g = in.g_aligned + 3 * k;
          v0 = static_cast<double>(g[0]), v1 = static_cast<double>(g[1]), v2 = static_cast<double>(g[2]);
        }
        if (in.g_mean != nullptr) {
          const T* g = in.g_mean + 3 * p;
          v0 += wp * (static_cast<double>(g[0]) * s.inv_W[p]);
          v1 += wp * (static_cast<double>(g[1]) * s.inv_W[p]);
          v2 += wp * (static_cast<double>(g[2]) * s.inv_W[p]);
        }
        V[3 * k] = v0, V[3 * k + 1] = v1, V[3 * k + 2] = v2;
        vs0 += v0, vs1 += v1, vs2 += v2;
        // A masked point enters through its own cotangent only, and an unused one not at all.
        const bool used = keep || v0 != 0.0 || v1 != 0.0 || v2 != 0.0;
        const double e0 = used ? x0 : 0.0, e1 = used ? x1 : 0.0, e2 = used ? x2 : 0.0;
        u0 += e1 * v2 - e2 * v1, u1 += e2 * v0 - e0 * v2, u2 += e0 * v1 - e1 * v0;
      }
      if (i > 0) {
        const double scale = wp * s.inv_sqrt_W[p];
        const double c0 = a0 * scale, c1 = a1 * scale, c2 = a2 * scale;
        b0[p] = c0, b1[p] = c1, b2[p] = c2;
      }
    }
    Vec3 u(u0, u1, u2);
    const Mat3 R = load_mat3(in.R + 9 * i);
    if (in.g_R != nullptr) {
      const Mat3 C = mul_nt(load_mat3(in.g_R + 9 * i) * down, R);  // G R^T - R G^T = C - C^T
      u += Vec3(C(2, 1) - C(1, 2), C(0, 2) - C(2, 0), C(1, 0) - C(0, 1));
    }
    Vec3 g_c = Vec3::Zero();
    if (in.g_t != nullptr && center) {
      const Vec3 gt = load_vec3(in.g_t + 3 * i);
      u += cross3(load_vec3(in.t + 3 * i) * down, gt);
      g_c = -mul_t(R, gt);
    }
    implicit_put(u, s.u + 3 * i);
    implicit_put(g_c, s.g_c + 3 * i);
    v_sum[3 * i] = vs0, v_sum[3 * i + 1] = vs1, v_sum[3 * i + 2] = vs2;
    if (i == 0) continue;
    // M_i = sum_p b_ip (sqrt(W_p) m_p)^T and E_i = sum_p b_ip b_ip^T from the rows (separate
    // dot products: one loop holding all 15 sums spilled them to the stack).
    const double* rows[3] = {b0, b1, b2};
    double M[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) M[3 * r + c] = implicit_dot(rows[r], s.mw + c * P, P);
    const double tr = M[0] + M[4] + M[8];
    double* D = s.Delta + 9 * (i - 1);
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) D[3 * r + c] = (r == c ? tr : 0.0) - M[3 * c + r];
    double Ef[9];
    for (int r = 0; r < 3; ++r)
      for (int c = r; c < 3; ++c) Ef[3 * r + c] = Ef[3 * c + r] = implicit_dot(rows[r], rows[c], P);
    const double c = Ef[0] + Ef[4] + Ef[8];
    double* Hd = s.H_diag + 9 * (i - 1);
    for (int q = 0; q < 9; ++q) {
      Hd[q] = D[q] - (q % 4 == 0 ? c : 0.0) + Ef[q];
      diagonal += Hd[q] * Hd[q];
    }
  }
  return diagonal;
}

// dL/dS_kp = R_k^T v_kp + w_kp (R_k^T (z_p + lambda_k x m_p) + h_k / W_k), with h_k (centring)
// = dL/dc_k - R_k^T (sum_q w_kq (z_q + lambda_k x m_q) + sum_q v_kq), and
// z_p = sum_k w_kp a_kp x lambda_k / W_p.
template <typename T>
PROCRUSTES_HD void implicit_vjp(const ImplicitInputs<T>& in, int64_t F, int64_t P, bool center,
                                const ImplicitScratch& s, const double* V, const double* v_sum, T* grad_S) {
  for (int64_t k = 0; k < 3 * P; ++k) s.z[k] = 0.0;
  for (int64_t i = 1; i < F; ++i) {
    const double l0 = s.lam[3 * i], l1 = s.lam[3 * i + 1], l2 = s.lam[3 * i + 2];
    for (int64_t p = 0; p < P; ++p) {
      const double wp = implicit_weight(in.w, P * i + p);
      const double* a = s.A + 3 * (P * i + p);
      const double a0 = wp * a[0], a1 = wp * a[1], a2 = wp * a[2];
      double* z = s.z + 3 * p;
      z[0] += a1 * l2 - a2 * l1, z[1] += a2 * l0 - a0 * l2, z[2] += a0 * l1 - a1 * l0;
    }
  }
  Vec3 wz = Vec3::Zero(), wm = Vec3::Zero();  // sum_q w_kq z_q and sum_q w_kq m_q: one pair without weights
  for (int64_t p = 0; p < P; ++p) {
    for (int k = 0; k < 3; ++k) s.z[3 * p + k] *= s.inv_W[p];
    if (in.w == nullptr) wz += implicit_vec(s.z + 3 * p), wm += implicit_vec(s.m + 3 * p);
  }
  for (int64_t i = 0; i < F; ++i) {
    const Mat3 R = load_mat3(in.R + 9 * i);
    const Vec3 l = implicit_vec(s.lam + 3 * i);
    Vec3 hh = Vec3::Zero();
    if (center) {
      if (in.w != nullptr) {
        wz = Vec3::Zero(), wm = Vec3::Zero();
        for (int64_t p = 0; p < P; ++p) {
          const double wp = static_cast<double>(in.w[P * i + p]);
          wz += wp * implicit_vec(s.z + 3 * p);
          wm += wp * implicit_vec(s.m + 3 * p);
        }
      }
      hh = (implicit_vec(s.g_c + 3 * i) - mul_t(R, wz + cross3(l, wm) + implicit_vec(v_sum + 3 * i))) *
           implicit_reciprocal(s.W_frame[i]);
    }
    for (int64_t p = 0; p < P; ++p) {
      const int64_t k = P * i + p;
      const double wp = implicit_weight(in.w, k);
      Vec3 q = wp * (implicit_vec(s.z + 3 * p) + cross3(l, implicit_vec(s.m + 3 * p)));
      if (V != nullptr) q += implicit_vec(V + 3 * k);
      store_vec3(Vec3(mul_t(R, q) + wp * hh), grad_S + 3 * k);
    }
  }
}

// dL/dS of one sequence into grad_S; the status says which solve answered, or kImplicitUnsolved
// (grad_S then NaN) where the chosen solve could not vouch for it. `solve` is an ImplicitSolve;
// kImplicitAuto picks the cheapest one. The iterative solve falls back to the cheaper direct
// solve in the same call (the scratch holds its matrix); the status names the one that answered.
template <typename T>
PROCRUSTES_HD int gpa_implicit_sequence(const ImplicitInputs<T>& in, int64_t F, int64_t P, bool center, int solve,
                                        const ImplicitScratch& s, T* grad_S) {
  const int64_t n = F - 1;
  const int picked = n > 0 ? implicit_pick_solve(solve, F, P) : kImplicitDense;
  const double down = implicit_down<3>(in.aligned, in.w, F, P);
  implicit_weights<3>(in, F, P, down, s);
  double* V = (in.g_aligned != nullptr || in.g_mean != nullptr) ? s.V : nullptr;
  const double norm_H = std::sqrt(implicit_frame_pass(in, F, P, down, center, s, V, s.v_sum));
  for (int k = 0; k < 3; ++k) s.lam[k] = 0.0;
  int status = kImplicitSolvedDense;  // also for F = 1 (no solve)
  if (n > 0) {
    int direct = picked;
    if (picked == kImplicitIterative) {
      status = kImplicitSolvedIterative;
      direct = implicit_iterative(s, n, P, norm_H) ? kImplicitIterative : implicit_direct_solve(F, P);
    }
    if (direct == kImplicitStructured)
      status = implicit_structured(s, n, P, norm_H) ? kImplicitSolvedStructured : kImplicitUnsolved;
    else if (direct == kImplicitDense)
      status = implicit_dense(s, n, P, norm_H) ? kImplicitSolvedDense : kImplicitUnsolved;
  }
  if (status == kImplicitUnsolved) {
    fill_nan(grad_S, 3 * F * P);
    return kImplicitUnsolved;
  }
  implicit_vjp(in, F, P, center, s, V, s.v_sum, grad_S);
  return status;
}

}  // namespace core
}  // namespace procrustes
