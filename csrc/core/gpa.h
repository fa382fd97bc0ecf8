// Generalized Procrustes Analysis of one sequence of F frames of P points, fully in-kernel.
//
// Frames are rows of points, x_ip. Each frame is centred on its weighted centroid c_i, then
//   repeat: R_i = Pi(sum_p w_ip m_p x~_ip^T)            (rotation of frame i onto the reference)
//           m_p = sum_i w_ip s_i R_i x~_ip / sum_i w_ip  (new reference: weighted mean shape)
//   until mean_p |m_new - m_old|^2 / 3 <= tol * size2 (points seen in some frame), or max_iter,
//   where size2 = sum_ip w_ip |x~_ip|^2 / (3 sum_ip w_ip) is the squared size of the data, so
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
  double* X;       // F*P*3  centred frames, times the sequence's power of two; 0 where masked
  double* M;       // P*3    reference
  double* M_next;  // P*3
  double* W_point; // P      sum over frames of the weights of point p
  double* R;       // F*9    current rotations, row-major
  double* s;       // F      current scales
  double* norm2;   // F      |x~_i|^2_w (scaled); first the frame's largest |x_ip|
  double* c;       // F*3    centroids
};

// Layout of a sequence's scratch inside one block of gpa_scratch_doubles(F, P) doubles.
PROCRUSTES_HD int64_t gpa_scratch_doubles(int64_t F, int64_t P) { return 3 * F * P + 7 * P + 14 * F; }

PROCRUSTES_HD GpaScratch gpa_scratch_at(double* base, int64_t F, int64_t P) {
  GpaScratch sc;
  sc.X = base;
  sc.M = sc.X + 3 * F * P;
  sc.M_next = sc.M + 3 * P;
  sc.W_point = sc.M_next + 3 * P;
  sc.R = sc.W_point + P;
  sc.s = sc.R + 9 * F;
  sc.norm2 = sc.s + F;
  sc.c = sc.norm2 + F;
  return sc;
}

struct GpaStatus {
  int64_t n_iter = 0;
  bool converged = false;
};

constexpr int kGpaLanes = 4;

PROCRUSTES_HD Mat3 load_rotation(const double* r) {
  Mat3 R;
  for (int k = 0; k < 9; ++k) R(k / 3, k % 3) = r[k];
  return R;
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
template <bool kMask, typename scalar_t>
PROCRUSTES_HD double gpa_frame_centroid(const scalar_t* S, const scalar_t* w, int64_t P, bool center, int64_t i,
                                        const GpaScratch& sc) {
  double W = 0.0, s0 = 0.0, s1 = 0.0, s2 = 0.0, l0 = 0.0, l1 = 0.0, l2 = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    const scalar_t* x = S + 3 * (P * i + p);
    const double x0 = masked_if<kMask>(wp, static_cast<double>(x[0])),
                 x1 = masked_if<kMask>(wp, static_cast<double>(x[1])),
                 x2 = masked_if<kMask>(wp, static_cast<double>(x[2]));
    W += wp;
    s0 += wp * x0;
    s1 += wp * x1;
    s2 += wp * x2;
    // Plain compares, not std::fmax (a libm call per coordinate at -O3), and one running
    // maximum per coordinate, so no chain of dependent compares; NaN is ignored here and caught
    // by the returned sum.
    const double a0 = std::fabs(x0), a1 = std::fabs(x1), a2 = std::fabs(x2);
    l0 = a0 > l0 ? a0 : l0;
    l1 = a1 > l1 ? a1 : l1;
    l2 = a2 > l2 ? a2 : l2;
  }
  const double l01 = l0 > l1 ? l0 : l1, largest = l2 > l01 ? l2 : l01;
  const double inv = (center && W > 0.0) ? 1.0 / W : 0.0;
  sc.c[3 * i] = s0 * inv, sc.c[3 * i + 1] = s1 * inv, sc.c[3 * i + 2] = s2 * inv;
  sc.norm2[i] = largest;
  return W + sc.c[3 * i] + sc.c[3 * i + 1] + sc.c[3 * i + 2];
}

// Second pass: frame i centred and times `down` (the sequence's exact power of two) into sc.X,
// 0 at masked points; records and returns |x~_i|^2_w in those scaled units.
template <bool kMask, typename scalar_t>
PROCRUSTES_HD double gpa_centre_frame(const scalar_t* S, const scalar_t* w, int64_t P, double down, int64_t i,
                                      const GpaScratch& sc) {
  double n2 = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    for (int k = 0; k < 3; ++k) {
      const double v = masked_if<kMask>(wp, (static_cast<double>(S[3 * (P * i + p) + k]) - sc.c[3 * i + k]) * down);
      sc.X[3 * (P * i + p) + k] = v;
      n2 += wp * v * v;
    }
  }
  sc.norm2[i] = n2;
  return n2;
}

// W_p and the initial reference at point p (frame 1, 0 where frame 1 masks it, or the weighted
// mean of the frames); returns W_p.
template <typename scalar_t>
PROCRUSTES_HD double gpa_init_point(const scalar_t* w, int64_t F, int64_t P, bool init_mean, int64_t p,
                                    const GpaScratch& sc) {
  double W = 0.0, a0 = 0.0, a1 = 0.0, a2 = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    const double wp = gpa_weight(w, P, i, p);
    const double* x = sc.X + 3 * (P * i + p);
    W += wp;
    a0 += wp * x[0], a1 += wp * x[1], a2 += wp * x[2];
  }
  sc.W_point[p] = W;
  const double inv = W > 0.0 ? 1.0 / W : 0.0;
  // sc.X is already 0 where frame 1 masks the point.
  for (int k = 0; k < 3; ++k) sc.M[3 * p + k] = init_mean ? (k == 0 ? a0 : k == 1 ? a1 : a2) * inv : sc.X[3 * p + k];
  return W;
}

// The stopping test, shared by both drivers and mirrored by reference_gpa.gpa_loop: the mean
// squared change of the reference per coordinate (`change`) against tol times the squared size
// of the data, size2 = sum_ip w_ip |x~_ip|^2 / (3 sum_ip w_ip), both in the same (scaled) units.
// tol = 0 never stops early; data of size 0 (all points equal) stops at once for tol > 0.
PROCRUSTES_HD double gpa_threshold(double tol, double sum_norm2, double sum_weights) {
  return sum_weights > 0.0 ? tol * (sum_norm2 / (3.0 * sum_weights)) : 0.0;
}

PROCRUSTES_HD bool gpa_stop(double change, double tol, double threshold) { return tol > 0.0 && change <= threshold; }

PROCRUSTES_HD double gpa_mean_change(double change, double seen) { return seen > 0.0 ? change / (3.0 * seen) : 0.0; }

// sum_p w_ip m_p x~_ip^T for frame i against the reference sc.M.
template <typename scalar_t>
PROCRUSTES_HD Mat3 gpa_frame_covariance(const scalar_t* w, int64_t P, int64_t i, const GpaScratch& sc) {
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
  Mat3 C;
  C << c00, c01, c02, c10, c11, c12, c20, c21, c22;
  return C;
}

// Records the fit of frame i: R_i and the (not yet Gower-normalised) scale.
PROCRUSTES_HD void gpa_store_fit(const Polar3& polar, bool scale, int64_t i, const GpaScratch& sc) {
  for (int k = 0; k < 9; ++k) sc.R[9 * i + k] = polar.R(k / 3, k % 3);
  sc.s[i] = (scale && sc.norm2[i] > 0.0) ? polar.sigma_p.sum() / sc.norm2[i] : 1.0;
}

// Gower's constraint: the common factor that makes sum_i s_i^2 |x~_i|^2 = sum_i |x~_i|^2.
PROCRUSTES_HD double gower_factor(double sum_norm2, double sum_scaled_norm2) {
  return sum_scaled_norm2 > 0.0 ? std::sqrt(sum_norm2 / sum_scaled_norm2) : 1.0;
}

// New reference at point p into sc.M_next; returns its squared change, or -1 for a point absent
// from every frame (which keeps its value).
template <typename scalar_t>
PROCRUSTES_HD double gpa_update_point(const scalar_t* w, int64_t F, int64_t P, int64_t p, const GpaScratch& sc) {
  if (!(sc.W_point[p] > 0.0)) {
    for (int k = 0; k < 3; ++k) sc.M_next[3 * p + k] = sc.M[3 * p + k];
    return -1.0;
  }
  double a0 = 0.0, a1 = 0.0, a2 = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    const double ws = sc.s[i] * gpa_weight(w, P, i, p);
    const double* r = sc.R + 9 * i;
    const double* x = sc.X + 3 * (P * i + p);
    a0 += ws * (r[0] * x[0] + r[1] * x[1] + r[2] * x[2]);
    a1 += ws * (r[3] * x[0] + r[4] * x[1] + r[5] * x[2]);
    a2 += ws * (r[6] * x[0] + r[7] * x[1] + r[8] * x[2]);
  }
  const double inv = 1.0 / sc.W_point[p];
  double change = 0.0;
  const double next[3] = {a0 * inv, a1 * inv, a2 * inv};
  for (int k = 0; k < 3; ++k) {
    const double d = next[k] - sc.M[3 * p + k];
    change += d * d;
    sc.M_next[3 * p + k] = next[k];
  }
  return change;
}

// Outputs of frame i in the gauge Q: R_i' = Q R_i, aligned = s_i R_i' (x_i - c_i), t_i = -s_i R_i' c_i,
// in the data's units. aligned is computed from the given points, masked ones included (so it
// is NaN there if they are).
template <typename scalar_t>
PROCRUSTES_HD void gpa_write_frame(const Mat3& Q, const scalar_t* S, int64_t P, int64_t i, const GpaScratch& sc,
                                   scalar_t* aligned, scalar_t* rotations, scalar_t* translations, scalar_t* scales) {
  const Mat3 Ri = mul(Q, load_rotation(sc.R + 9 * i));
  const double si = sc.s[i];
  for (int k = 0; k < 9; ++k) rotations[9 * i + k] = static_cast<scalar_t>(Ri(k / 3, k % 3));
  scales[i] = static_cast<scalar_t>(si);
  const Vec3 ti = -si * mul(Ri, Vec3(sc.c[3 * i], sc.c[3 * i + 1], sc.c[3 * i + 2]));
  for (int k = 0; k < 3; ++k) translations[3 * i + k] = static_cast<scalar_t>(ti(k));
  const scalar_t* x = S + 3 * P * i;
  scalar_t* a = aligned + 3 * P * i;
  // Plain scalars: an Eigen Vec3 here went through the stack, and the failed store forwarding
  // made this loop 11 % of a one-iteration GPA (perf).
  const double c0 = sc.c[3 * i], c1 = sc.c[3 * i + 1], c2 = sc.c[3 * i + 2];
  const double r00 = Ri(0, 0), r01 = Ri(0, 1), r02 = Ri(0, 2), r10 = Ri(1, 0), r11 = Ri(1, 1), r12 = Ri(1, 2),
               r20 = Ri(2, 0), r21 = Ri(2, 1), r22 = Ri(2, 2);
  for (int64_t p = 0; p < P; ++p) {
    const double x0 = static_cast<double>(x[3 * p]) - c0, x1 = static_cast<double>(x[3 * p + 1]) - c1,
                 x2 = static_cast<double>(x[3 * p + 2]) - c2;
    a[3 * p] = static_cast<scalar_t>(si * (r00 * x0 + r01 * x1 + r02 * x2));
    a[3 * p + 1] = static_cast<scalar_t>(si * (r10 * x0 + r11 * x1 + r12 * x2));
    a[3 * p + 2] = static_cast<scalar_t>(si * (r20 * x0 + r21 * x1 + r22 * x2));
  }
}

// The reference at point p in the gauge Q, back in the data's units (`up` undoes the scaling).
template <typename scalar_t>
PROCRUSTES_HD void gpa_write_point(const Mat3& Q, const double* M, double up, int64_t p, scalar_t* mean) {
  const Vec3 m = up * mul(Q, Vec3(M[3 * p], M[3 * p + 1], M[3 * p + 2]));
  for (int k = 0; k < 3; ++k) mean[3 * p + k] = static_cast<scalar_t>(m(k));
}

template <typename scalar_t>
PROCRUSTES_HD void gpa_fill_nan(int64_t F, int64_t P, scalar_t* aligned, scalar_t* rotations, scalar_t* translations,
                                scalar_t* scales, scalar_t* mean) {
  const scalar_t nan = std::numeric_limits<scalar_t>::quiet_NaN();
  for (int64_t k = 0; k < 3 * F * P; ++k) aligned[k] = nan;
  for (int64_t k = 0; k < 9 * F; ++k) rotations[k] = nan;
  for (int64_t k = 0; k < 3 * F; ++k) translations[k] = nan;
  for (int64_t k = 0; k < F; ++k) scales[k] = nan;
  for (int64_t k = 0; k < 3 * P; ++k) mean[k] = nan;
}

// ---------------------------------------------------------------------------------------------
// CPU driver: one sequence on one thread, the frame SVDs interleaved kGpaLanes at a time.
// ---------------------------------------------------------------------------------------------
template <typename scalar_t>
PROCRUSTES_HD void gpa_fit_frames(const scalar_t* w, const GpaScratch& sc, int64_t F, int64_t P, bool scale) {
  for (int64_t i0 = 0; i0 < F; i0 += kGpaLanes) {
    Mat3 C[kGpaLanes];
    for (int l = 0; l < kGpaLanes; ++l) C[l] = i0 + l < F ? gpa_frame_covariance(w, P, i0 + l, sc) : Mat3::Zero();
    Polar3 polar[kGpaLanes];
    polar3<kGpaLanes>(C, false, polar);
    for (int l = 0; l < kGpaLanes && i0 + l < F; ++l) gpa_store_fit(polar[l], scale, i0 + l, sc);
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

template <typename scalar_t>
PROCRUSTES_HD double gpa_update_reference(const scalar_t* w, const GpaScratch& sc, int64_t F, int64_t P) {
  double change = 0.0;
  int64_t seen = 0;
  for (int64_t p = 0; p < P; ++p) {
    const double d = gpa_update_point(w, F, P, p, sc);
    if (d >= 0.0) {
      change += d;
      ++seen;
    }
  }
  return gpa_mean_change(change, static_cast<double>(seen));
}

// The two passes over the input (csrc/ops/*/gpa.*: `masks` is whether the sequence holds a
// zero weight): centroids and the largest coordinate, then the centred, scaled frames. Returns
// the sum that is non-finite iff the sequence is, and sets sum_norm2 and the scale.
template <bool kMask, typename scalar_t>
PROCRUSTES_HD double gpa_prepare(const scalar_t* S, const scalar_t* w, int64_t F, int64_t P, bool center,
                                 const GpaScratch& sc, double& sum_norm2, ExactScale& unit) {
  double total = 0.0, largest = 0.0;
  for (int64_t i = 0; i < F; ++i) {
    total += gpa_frame_centroid<kMask>(S, w, P, center, i, sc);
    largest = sc.norm2[i] > largest ? sc.norm2[i] : largest;
  }
  unit = exact_scale(largest);
  sum_norm2 = 0.0;
  for (int64_t i = 0; i < F; ++i) sum_norm2 += gpa_centre_frame<kMask>(S, w, P, unit.down, i, sc);
  return total + sum_norm2;
}

// Runs GPA on one sequence and writes its outputs: aligned (F, P, 3), rotations (F, 3, 3),
// translations (F, 3), scales (F), mean (P, 3), with aligned_ip = s_i R_i x_ip + t_i. `masks`:
// the sequence holds a zero weight (the launchers find out in their scan for negative weights).
template <typename scalar_t>
PROCRUSTES_HD GpaStatus gpa_sequence(const scalar_t* S, const scalar_t* w, int64_t F, int64_t P, bool masks,
                                     const GpaOptions& opt, const GpaScratch& sc, scalar_t* aligned,
                                     scalar_t* rotations, scalar_t* translations, scalar_t* scales,
                                     scalar_t* mean) {
  GpaStatus status;
  double sum_norm2 = 0.0;
  ExactScale unit;
  const double total = masks ? gpa_prepare<true>(S, w, F, P, opt.center, sc, sum_norm2, unit)
                             : gpa_prepare<false>(S, w, F, P, opt.center, sc, sum_norm2, unit);
  if (!std::isfinite(total)) {
    gpa_fill_nan(F, P, aligned, rotations, translations, scales, mean);
    return status;  // n_iter 0, not converged
  }
  double sum_weights = 0.0;
  for (int64_t p = 0; p < P; ++p) sum_weights += gpa_init_point(w, F, P, opt.init_mean, p, sc);
  const double threshold = gpa_threshold(opt.tol, sum_norm2, sum_weights);
  GpaScratch cur = sc;
  for (int64_t it = 1; it <= opt.max_iter; ++it) {
    gpa_fit_frames(w, cur, F, P, opt.scale);
    const double change = gpa_update_reference(w, cur, F, P);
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
  gpa_fit_frames(w, cur, F, P, opt.scale);
  // Gauge: rotate the solution by Q = R_1^T so that frame 1 keeps its orientation.
  const Mat3 Q = load_rotation(cur.R).transpose();
  for (int64_t i = 0; i < F; ++i) gpa_write_frame(Q, S, P, i, cur, aligned, rotations, translations, scales);
  for (int64_t p = 0; p < P; ++p) gpa_write_point(Q, cur.M, unit.up, p, mean);
  return status;
}

}  // namespace core
}  // namespace procrustes
