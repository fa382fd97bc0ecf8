// Generalized Procrustes Analysis of one sequence of F frames of P points in D = 2 or 3
// dimensions, fully in-kernel. Every routine is a template on D: one algorithm for both, with
// only the nearest-rotation step differing (the 3x3 SVD of polar3.h for D = 3, the closed form
// of kabsch2d.h for D = 2).
//
// Frames are rows of points, x_ip. Each frame is centred on its weighted centroid c_i, then
//   repeat: R_i = Pi(sum_p w_ip m_p x~_ip^T)            (rotation of frame i onto the reference)
//           m_p = sum_i w_ip s_i R_i x~_ip / sum_i w_ip  (new reference: weighted mean shape)
//   until mean_p |m_new - m_old|^2 / D <= tol * size2 (points seen in some frame), or max_iter,
//   where size2 = sum_ip w_ip |x~_ip|^2 / (D sum_ip w_ip) is the squared size of the data, so
//   the test is invariant to the data's units (gpa_stop),
// followed by one last fit of every frame to the final reference (not counted in n_iter).
// The iteration runs on the centred frames times one exact power of two per sequence
// (exact_scale.h), so coordinates of any float64 magnitude neither over- nor underflow in the
// squared sums; the outputs are scaled back, exactly.
// Zero weights are masks (points.h): a masked point reaches no sum (its centred coordinates are
// stored as 0), and only its own aligned output is computed from its given coordinates. The
// two passes over the input run masked only for a sequence that holds a zero weight; the
// iteration itself never needs to (it reads the stored, already masked, frames). The
// initial reference at a point masked in frame 1 is 0, and a point masked in every frame keeps
// m_p = 0.
// With scale, s_i = tr(R_i^T C_i) / |x~_i|^2_w, rescaled jointly so that the total sum of
// squares of the scaled frames equals that of the inputs (Gower's constraint; without it the
// scales collapse to zero). Gauge: at the end everything is rotated by R_1^T, so frame 1 is
// never rotated (R_1 = I). Derivations and backward modes: docs/gpa.md.
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

#include "exact_scale.h"
#include "kabsch2d.h"
#include "macros.h"
#include "mat3.h"
#include "points.h"
#include "polar3.h"

namespace procrustes {
namespace core {

struct GpaOptions {
  double tol = 1e-8;
  int64_t max_iter = 100;
  bool scale = false;
  bool center = true;
  bool init_mean = false;  // false: the reference starts as frame 1 (as PRN does)
};

// Working memory of one sequence, owned by the caller and reused across sequences, so the
// iteration itself allocates nothing.
struct GpaScratch {
  double* X;       // F*P*D  centred frames, times the sequence's power of two; 0 where masked
  double* M;       // P*D    reference
  double* M_next;  // P*D
  double* W_point; // P      sum over frames of the weights of point p
  double* R;       // F*D*D  current rotations, row-major
  double* s;       // F      current scales
  double* norm2;   // F      |x~_i|^2_w (scaled); first the frame's largest |x_ip|
  double* c;       // F*D    centroids
};

// Layout of a sequence's scratch inside one block of gpa_scratch_doubles<D>(F, P) doubles.
template <int D>
PROCRUSTES_HD int64_t gpa_scratch_doubles(int64_t F, int64_t P) {
  return D * F * P + (2 * D + 1) * P + (D * D + D + 2) * F;
}

template <int D>
PROCRUSTES_HD GpaScratch gpa_scratch_at(double* base, int64_t F, int64_t P) {
  GpaScratch sc;
  sc.X = base;
  sc.M = sc.X + D * F * P;
  sc.M_next = sc.M + D * P;
  sc.W_point = sc.M_next + D * P;
  sc.R = sc.W_point + P;
  sc.s = sc.R + D * D * F;
  sc.norm2 = sc.s + F;
  sc.c = sc.norm2 + F;
  return sc;
}

struct GpaStatus {
  int64_t n_iter = 0;
  bool converged = false;
};

constexpr int kGpaLanes = 4;

// A D x D matrix of plain doubles: with D a constant, every loop over it unrolls and its
// entries live in registers (an Eigen temporary went through the stack; see gpa_write_frame).
// The dot products below start from their first term, not from 0.0: without -ffast-math the
// compiler must keep an `0.0 + x` (it differs from x for x = -0), an add per product.
template <int D>
struct SmallMat {
  double a[D][D];
};

template <int D>
PROCRUSTES_HD SmallMat<D> load_rotation(const double* r) {
  SmallMat<D> R;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) R.a[k / D][k % D] = r[k];
  return R;
}

// A^T B: the gauge Q R_i with Q = R_1^T.
template <int D>
PROCRUSTES_HD SmallMat<D> mul_tn(const SmallMat<D>& A, const SmallMat<D>& B) {
  SmallMat<D> C;
  PROCRUSTES_UNROLL
  for (int i = 0; i < D; ++i) {
    PROCRUSTES_UNROLL
    for (int j = 0; j < D; ++j) {
      double v = A.a[0][i] * B.a[0][j];
      PROCRUSTES_UNROLL
      for (int k = 1; k < D; ++k) v += A.a[k][i] * B.a[k][j];
      C.a[i][j] = v;
    }
  }
  return C;
}

template <typename scalar_t>
PROCRUSTES_HD double gpa_weight(const scalar_t* w, int64_t P, int64_t i, int64_t p) {
  return load_weight(w, P * i + p);
}

// ---------------------------------------------------------------------------------------------
// The building blocks, one frame or one point each, so that the CPU driver below runs them in
// loops and the CUDA driver (csrc/cuda) spreads them over the threads of a block.
// ---------------------------------------------------------------------------------------------

// First pass over frame i: its weighted centroid c_i, and the largest |coordinate| of its
// unmasked points (into sc.norm2[i], until gpa_centre_frame overwrites it). Returns a sum that
// is non-finite iff the frame's unmasked points or its weights are.
template <int D, bool kMask, typename scalar_t>
PROCRUSTES_HD double gpa_frame_centroid(const scalar_t* S, const scalar_t* w, int64_t P, bool center, int64_t i,
                                        const GpaScratch& sc) {
  double W = 0.0, sum[D], largest[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) sum[k] = 0.0, largest[k] = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    const scalar_t* x = S + D * (P * i + p);
    W += wp;
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      const double v = masked_if<kMask>(wp, static_cast<double>(x[k]));
      sum[k] += wp * v;
      // Plain compares, not std::fmax (a libm call per coordinate at -O3), and one running
      // maximum per coordinate, so no chain of dependent compares; NaN is ignored here and
      // caught by the returned sum.
      const double a = std::fabs(v);
      largest[k] = a > largest[k] ? a : largest[k];
    }
  }
  double top = 0.0, total = W;
  const double inv = (center && W > 0.0) ? 1.0 / W : 0.0;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) {
    top = largest[k] > top ? largest[k] : top;
    sc.c[D * i + k] = sum[k] * inv;
    total += sc.c[D * i + k];
  }
  sc.norm2[i] = top;
  return total;
}

// Second pass: frame i centred and times `down` (the sequence's exact power of two) into sc.X,
// 0 at masked points; records and returns |x~_i|^2_w in those scaled units.
template <int D, bool kMask, typename scalar_t>
PROCRUSTES_HD double gpa_centre_frame(const scalar_t* S, const scalar_t* w, int64_t P, double down, int64_t i,
                                      const GpaScratch& sc) {
  double n2 = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      const double v = masked_if<kMask>(wp, (static_cast<double>(S[D * (P * i + p) + k]) - sc.c[D * i + k]) * down);
      sc.X[D * (P * i + p) + k] = v;
      n2 += wp * v * v;
    }
  }
  sc.norm2[i] = n2;
  return n2;
}

// W_p and the initial reference at point p (frame 1, 0 where frame 1 masks it, or the weighted
// mean of the frames); returns W_p.
template <int D, typename scalar_t>
PROCRUSTES_HD double gpa_init_point(const scalar_t* w, int64_t F, int64_t P, bool init_mean, int64_t p,
                                    const GpaScratch& sc) {
  double W = 0.0, acc[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) acc[k] = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    const double wp = gpa_weight(w, P, i, p);
    const double* x = sc.X + D * (P * i + p);
    W += wp;
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) acc[k] += wp * x[k];
  }
  sc.W_point[p] = W;
  const double inv = W > 0.0 ? 1.0 / W : 0.0;
  // sc.X is already 0 where frame 1 masks the point.
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) sc.M[D * p + k] = init_mean ? acc[k] * inv : sc.X[D * p + k];
  return W;
}

// The stopping test, shared by both drivers and mirrored by reference_gpa.gpa_loop: the mean
// squared change of the reference per coordinate (`change`) against tol times the squared size
// of the data, size2 = sum_ip w_ip |x~_ip|^2 / (D sum_ip w_ip), both in the same (scaled) units.
// tol = 0 never stops early; data of size 0 (all points equal) stops at once for tol > 0.
template <int D>
PROCRUSTES_HD double gpa_threshold(double tol, double sum_norm2, double sum_weights) {
  return sum_weights > 0.0 ? tol * (sum_norm2 / (static_cast<double>(D) * sum_weights)) : 0.0;
}

PROCRUSTES_HD bool gpa_stop(double change, double tol, double threshold) { return tol > 0.0 && change <= threshold; }

template <int D>
PROCRUSTES_HD double gpa_mean_change(double change, double seen) {
  return seen > 0.0 ? change / (static_cast<double>(D) * seen) : 0.0;
}

// sum_p w_ip m_p x~_ip^T for frame i against the reference sc.M.
template <int D, typename scalar_t>
PROCRUSTES_HD SmallMat<D> gpa_frame_covariance(const scalar_t* w, int64_t P, int64_t i, const GpaScratch& sc) {
  // 3-D with nine named accumulators: from the array form below gcc 12 -O3 builds a different
  // SLP vectorisation of this loop (the hottest of the iteration after the SVD), and a 3-D GPA
  // ran 4-5 % slower (measured A/B, B=256, F=32, P=17). Same sums in the same order.
  if constexpr (D == 3) {
    double c00 = 0, c01 = 0, c02 = 0, c10 = 0, c11 = 0, c12 = 0, c20 = 0, c21 = 0, c22 = 0;
    const double* x = sc.X + 3 * P * i;
    for (int64_t p = 0; p < P; ++p) {
      const double wp = gpa_weight(w, P, i, p);
      const double m0 = wp * sc.M[3 * p], m1 = wp * sc.M[3 * p + 1], m2 = wp * sc.M[3 * p + 2];
      const double x0 = x[3 * p], x1 = x[3 * p + 1], x2 = x[3 * p + 2];
      c00 += m0 * x0, c01 += m0 * x1, c02 += m0 * x2;
      c10 += m1 * x0, c11 += m1 * x1, c12 += m1 * x2;
      c20 += m2 * x0, c21 += m2 * x1, c22 += m2 * x2;
    }
    SmallMat<D> C;
    C.a[0][0] = c00, C.a[0][1] = c01, C.a[0][2] = c02, C.a[1][0] = c10, C.a[1][1] = c11, C.a[1][2] = c12;
    C.a[2][0] = c20, C.a[2][1] = c21, C.a[2][2] = c22;
    return C;
  }
  // Accumulators in a local array, not in the returned struct, which gcc keeps in memory.
  double c[D * D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) c[k] = 0.0;
  const double* x = sc.X + D * P * i;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    double m[D], xp[D];
    PROCRUSTES_UNROLL
    for (int r = 0; r < D; ++r) m[r] = wp * sc.M[D * p + r], xp[r] = x[D * p + r];
    PROCRUSTES_UNROLL
    for (int r = 0; r < D; ++r) {
      PROCRUSTES_UNROLL
      for (int k = 0; k < D; ++k) c[D * r + k] += m[r] * xp[k];
    }
  }
  SmallMat<D> C;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) C.a[k / D][k % D] = c[k];
  return C;
}

// Records the fit of frame i: R_i (D x D, row-major) and the (not yet Gower-normalised) scale
// from tr(R_i^T C_i).
template <int D>
PROCRUSTES_HD void gpa_store_fit(const SmallMat<D>& R, double trace, bool scale, int64_t i, const GpaScratch& sc) {
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) sc.R[D * D * i + k] = R.a[k / D][k % D];
  sc.s[i] = (scale && sc.norm2[i] > 0.0) ? trace / sc.norm2[i] : 1.0;
}

PROCRUSTES_HD void gpa_store_fit(const Polar3& polar, bool scale, int64_t i, const GpaScratch& sc) {
  SmallMat<3> R;
  for (int k = 0; k < 9; ++k) R.a[k / 3][k % 3] = polar.R(k / 3, k % 3);
  gpa_store_fit<3>(R, polar.sigma_p.sum(), scale, i, sc);
}

PROCRUSTES_HD Mat3 as_mat3(const SmallMat<3>& C) {
  Mat3 M;
  M << C.a[0][0], C.a[0][1], C.a[0][2], C.a[1][0], C.a[1][1], C.a[1][2], C.a[2][0], C.a[2][1], C.a[2][2];
  return M;
}

// The 2-D fit in closed form: the rotation rot(atan2(C10 - C01, C00 + C11)), tr(R^T C) its
// hypotenuse (kabsch2d.h, the same routine as the 2-D Kabsch op).
PROCRUSTES_HD void gpa_store_fit_2d(const SmallMat<2>& C, bool scale, int64_t i, const GpaScratch& sc) {
  Kabsch2dState m;
  m.m00 = C.a[0][0], m.m01 = C.a[0][1], m.m10 = C.a[1][0], m.m11 = C.a[1][1];
  const Kabsch2dRotation rot = kabsch2d_rotation(m, false);
  SmallMat<2> R;
  rot.matrix(R.a);
  gpa_store_fit<2>(R, rot.trace, scale, i, sc);
}

// The fit of one frame on its own (the CUDA driver's unit of work; the CPU driver interleaves
// the 3-D SVDs in lanes instead, gpa_fit_frames).
template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_fit_frame(const scalar_t* w, int64_t P, bool scale, int64_t i, const GpaScratch& sc) {
  const SmallMat<D> C = gpa_frame_covariance<D>(w, P, i, sc);
  if constexpr (D == 2) {
    gpa_store_fit_2d(C, scale, i, sc);
  } else {
    gpa_store_fit(polar3(as_mat3(C), false), scale, i, sc);
  }
}

// Gower's constraint: the common factor that makes sum_i s_i^2 |x~_i|^2 = sum_i |x~_i|^2.
PROCRUSTES_HD double gower_factor(double sum_norm2, double sum_scaled_norm2) {
  return sum_scaled_norm2 > 0.0 ? std::sqrt(sum_norm2 / sum_scaled_norm2) : 1.0;
}

// New reference at point p into sc.M_next; returns its squared change, or -1 for a point absent
// from every frame (which keeps its value).
template <int D, typename scalar_t>
PROCRUSTES_HD double gpa_update_point(const scalar_t* w, int64_t F, int64_t P, int64_t p, const GpaScratch& sc) {
  if (!(sc.W_point[p] > 0.0)) {
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) sc.M_next[D * p + k] = sc.M[D * p + k];
    return -1.0;
  }
  double acc[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) acc[k] = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    const double ws = sc.s[i] * gpa_weight(w, P, i, p);
    const double* r = sc.R + D * D * i;
    const double* x = sc.X + D * (P * i + p);
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      double v = r[D * k] * x[0];
      PROCRUSTES_UNROLL
      for (int j = 1; j < D; ++j) v += r[D * k + j] * x[j];
      acc[k] += ws * v;
    }
  }
  const double inv = 1.0 / sc.W_point[p];
  double change = 0.0;
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) {
    const double next = acc[k] * inv;
    const double d = next - sc.M[D * p + k];
    change += d * d;
    sc.M_next[D * p + k] = next;
  }
  return change;
}

// The posed points of one frame, a_p = s R (x_p - c) for every given point (masked ones
// included, so NaN where they are NaN), and t = -s R c: shared by the GPA outputs and the
// one-step op (gpa_step.h, with s = 1).
template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_write_pose(const scalar_t* x, const double* c_in, const SmallMat<D>& R, double s, int64_t P,
                                  scalar_t* aligned, scalar_t* t) {
  // Plain scalars throughout: an Eigen Vec3 here went through the stack, and the failed store
  // forwarding made this loop 11 % of a one-iteration GPA (perf). c is copied so that the
  // stores to aligned (which may alias it for double) do not force a reload per point.
  double c[D];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) c[k] = c_in[k];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) {
    double v = R.a[k][0] * c[0];
    PROCRUSTES_UNROLL
    for (int j = 1; j < D; ++j) v += R.a[k][j] * c[j];
    t[k] = static_cast<scalar_t>(-s * v);
  }
  for (int64_t p = 0; p < P; ++p) {
    double xc[D];
    PROCRUSTES_UNROLL
    for (int j = 0; j < D; ++j) xc[j] = static_cast<double>(x[D * p + j]) - c[j];
    PROCRUSTES_UNROLL
    for (int k = 0; k < D; ++k) {
      double v = R.a[k][0] * xc[0];
      PROCRUSTES_UNROLL
      for (int j = 1; j < D; ++j) v += R.a[k][j] * xc[j];
      aligned[D * p + k] = static_cast<scalar_t>(s * v);
    }
  }
}

// Outputs of frame i in the gauge Q = R_1^T: R_i' = Q R_i, aligned = s_i R_i' (x_i - c_i),
// t_i = -s_i R_i' c_i, in the data's units. `R1` is frame 1's rotation.
template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_write_frame(const SmallMat<D>& R1, const scalar_t* S, int64_t P, int64_t i,
                                   const GpaScratch& sc, scalar_t* aligned, scalar_t* rotations,
                                   scalar_t* translations, scalar_t* scales) {
  const SmallMat<D> Ri = mul_tn<D>(R1, load_rotation<D>(sc.R + D * D * i));
  const double si = sc.s[i];
  PROCRUSTES_UNROLL
  for (int k = 0; k < D * D; ++k) rotations[D * D * i + k] = static_cast<scalar_t>(Ri.a[k / D][k % D]);
  scales[i] = static_cast<scalar_t>(si);
  gpa_write_pose<D>(S + D * P * i, sc.c + D * i, Ri, si, P, aligned + D * P * i, translations + D * i);
}

// The reference at point p in the gauge Q = R_1^T, back in the data's units (`up` undoes the
// scaling).
template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_write_point(const SmallMat<D>& R1, const double* M, double up, int64_t p, scalar_t* mean) {
  PROCRUSTES_UNROLL
  for (int k = 0; k < D; ++k) {
    double v = R1.a[0][k] * M[D * p];
    PROCRUSTES_UNROLL
    for (int j = 1; j < D; ++j) v += R1.a[j][k] * M[D * p + j];
    mean[D * p + k] = static_cast<scalar_t>(up * v);
  }
}

template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_fill_nan(int64_t F, int64_t P, scalar_t* aligned, scalar_t* rotations, scalar_t* translations,
                                scalar_t* scales, scalar_t* mean) {
  const scalar_t nan = std::numeric_limits<scalar_t>::quiet_NaN();
  for (int64_t k = 0; k < D * F * P; ++k) aligned[k] = nan;
  for (int64_t k = 0; k < D * D * F; ++k) rotations[k] = nan;
  for (int64_t k = 0; k < D * F; ++k) translations[k] = nan;
  for (int64_t k = 0; k < F; ++k) scales[k] = nan;
  for (int64_t k = 0; k < D * P; ++k) mean[k] = nan;
}

// ---------------------------------------------------------------------------------------------
// CPU driver: one sequence on one thread, the 3-D frame SVDs interleaved kGpaLanes at a time.
// ---------------------------------------------------------------------------------------------
template <int D, typename scalar_t>
PROCRUSTES_HD void gpa_fit_frames(const scalar_t* w, const GpaScratch& sc, int64_t F, int64_t P, bool scale) {
  if constexpr (D == 3) {
    for (int64_t i0 = 0; i0 < F; i0 += kGpaLanes) {
      Mat3 C[kGpaLanes];
      for (int l = 0; l < kGpaLanes; ++l)
        C[l] = i0 + l < F ? as_mat3(gpa_frame_covariance<3>(w, P, i0 + l, sc)) : Mat3::Zero();
      Polar3 polar[kGpaLanes];
      polar3<kGpaLanes>(C, false, polar);
      for (int l = 0; l < kGpaLanes && i0 + l < F; ++l) gpa_store_fit(polar[l], scale, i0 + l, sc);
    }
  } else {
    for (int64_t i = 0; i < F; ++i) gpa_fit_frame<D>(w, P, scale, i, sc);
  }
  if (scale) {
    double before = 0.0, after = 0.0;
    for (int64_t i = 0; i < F; ++i) {
      before += sc.norm2[i];
      after += sc.s[i] * sc.s[i] * sc.norm2[i];
    }
    const double k = gower_factor(before, after);
    for (int64_t i = 0; i < F; ++i) sc.s[i] *= k;
  }
}

template <int D, typename scalar_t>
PROCRUSTES_HD double gpa_update_reference(const scalar_t* w, const GpaScratch& sc, int64_t F, int64_t P) {
  double change = 0.0;
  int64_t seen = 0;
  for (int64_t p = 0; p < P; ++p) {
    const double d = gpa_update_point<D>(w, F, P, p, sc);
    if (d >= 0.0) {
      change += d;
      ++seen;
    }
  }
  return gpa_mean_change<D>(change, static_cast<double>(seen));
}

// The two passes over the input (csrc/ops/*/gpa.*: `masks` is whether the sequence holds a
// zero weight): centroids and the largest coordinate, then the centred, scaled frames. Returns
// the sum that is non-finite iff the sequence is, and sets sum_norm2 and the scale.
template <int D, bool kMask, typename scalar_t>
PROCRUSTES_HD double gpa_prepare(const scalar_t* S, const scalar_t* w, int64_t F, int64_t P, bool center,
                                 const GpaScratch& sc, double& sum_norm2, ExactScale& unit) {
  double total = 0.0, largest = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    total += gpa_frame_centroid<D, kMask>(S, w, P, center, i, sc);
    largest = sc.norm2[i] > largest ? sc.norm2[i] : largest;
  }
  unit = exact_scale(largest);
  sum_norm2 = 0.0;
  for (int64_t i = 0; i < F; ++i) sum_norm2 += gpa_centre_frame<D, kMask>(S, w, P, unit.down, i, sc);
  return total + sum_norm2;
}

// Runs GPA on one sequence and writes its outputs: aligned (F, P, D), rotations (F, D, D),
// translations (F, D), scales (F), mean (P, D), with aligned_ip = s_i R_i x_ip + t_i. `masks`:
// the sequence holds a zero weight (the launchers find out in their scan for negative weights).
template <int D, typename scalar_t>
PROCRUSTES_HD GpaStatus gpa_sequence(const scalar_t* S, const scalar_t* w, int64_t F, int64_t P, bool masks,
                                     const GpaOptions& opt, const GpaScratch& sc, scalar_t* aligned,
                                     scalar_t* rotations, scalar_t* translations, scalar_t* scales,
                                     scalar_t* mean) {
  GpaStatus status;
  double sum_norm2 = 0.0;
  ExactScale unit;
  const double total = masks ? gpa_prepare<D, true>(S, w, F, P, opt.center, sc, sum_norm2, unit)
                             : gpa_prepare<D, false>(S, w, F, P, opt.center, sc, sum_norm2, unit);
  if (!std::isfinite(total)) {
    gpa_fill_nan<D>(F, P, aligned, rotations, translations, scales, mean);
    return status;  // n_iter 0, not converged
  }
  double sum_weights = 0.0;
  for (int64_t p = 0; p < P; ++p) sum_weights += gpa_init_point<D>(w, F, P, opt.init_mean, p, sc);
  const double threshold = gpa_threshold<D>(opt.tol, sum_norm2, sum_weights);
  GpaScratch cur = sc;
  for (int64_t it = 1; it <= opt.max_iter; ++it) {
    gpa_fit_frames<D>(w, cur, F, P, opt.scale);
    const double change = gpa_update_reference<D>(w, cur, F, P);
    double* tmp = cur.M;
    cur.M = cur.M_next;
    cur.M_next = tmp;
    status.n_iter = it;
    if (gpa_stop(change, opt.tol, threshold)) {
      status.converged = true;
      break;
    }
  }
  // A last fit against the final reference, so the outputs are exactly one Procrustes step
  // from the returned mean (what the one_step backward differentiates).
  gpa_fit_frames<D>(w, cur, F, P, opt.scale);
  // Gauge: rotate the solution by Q = R_1^T so that frame 1 keeps its orientation.
  const SmallMat<D> R1 = load_rotation<D>(cur.R);
  for (int64_t i = 0; i < F; ++i) gpa_write_frame<D>(R1, S, P, i, cur, aligned, rotations, translations, scales);
  for (int64_t p = 0; p < P; ++p) gpa_write_point<D>(R1, cur.M, unit.up, p, mean);
  return status;
}

}  // namespace core
}  // namespace procrustes
