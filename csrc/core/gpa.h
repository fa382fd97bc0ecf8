// Generalized Procrustes Analysis of one sequence of F frames of P points, fully in-kernel.
//
// Frames are rows of points, x_ip. Each frame is centred on its weighted centroid c_i, then
//   repeat: R_i = Pi(sum_p w_ip m_p x~_ip^T)            (rotation of frame i onto the reference)
//           m_p = sum_i w_ip s_i R_i x~_ip / sum_i w_ip  (new reference: weighted mean shape)
//   until mean_p |m_new - m_old|^2 / 3 < tol (points seen in some frame), or max_iter,
// followed by one last fit of every frame to the final reference (not counted in n_iter).
// With scale, s_i = tr(R_i^T C_i) / |x~_i|^2_w, rescaled jointly so that the total sum of
// squares of the scaled frames equals that of the inputs (Gower's constraint; without it the
// scales collapse to zero). Gauge: at the end everything is rotated by R_1^T, so frame 1 is
// never rotated (R_1 = I). Derivations and backward modes: docs/gpa.md.
#pragma once

#include <cmath>
#include <cstdint>
#include <limits>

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
  double* X;       // F*P*3  centred frames
  double* M;       // P*3    reference
  double* M_next;  // P*3
  double* W_point; // P      sum over frames of the weights of point p
  double* R;       // F*9    current rotations, row-major
  double* s;       // F      current scales
  double* norm2;   // F      |x~_i|^2_w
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

// Centres frame i into sc.X and records c_i and |x~_i|^2_w; returns a sum that is non-finite
// iff the frame's points or weights are.
template <typename scalar_t>
PROCRUSTES_HD double gpa_centre_frame(const scalar_t* S, const scalar_t* w, int64_t P, bool center, int64_t i,
                                      const GpaScratch& sc) {
  double W = 0.0, s0 = 0.0, s1 = 0.0, s2 = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    const scalar_t* x = S + 3 * (P * i + p);
    W += wp;
    s0 += wp * static_cast<double>(x[0]);
    s1 += wp * static_cast<double>(x[1]);
    s2 += wp * static_cast<double>(x[2]);
  }
  const double inv = (center && W > 0.0) ? 1.0 / W : 0.0;
  sc.c[3 * i] = s0 * inv, sc.c[3 * i + 1] = s1 * inv, sc.c[3 * i + 2] = s2 * inv;
  double n2 = 0.0;
  for (int64_t p = 0; p < P; ++p) {
    const double wp = gpa_weight(w, P, i, p);
    for (int k = 0; k < 3; ++k) {
      const double v = static_cast<double>(S[3 * (P * i + p) + k]) - sc.c[3 * i + k];
      sc.X[3 * (P * i + p) + k] = v;
      n2 += wp * v * v;
    }
  }
  sc.norm2[i] = n2;
  return W + n2 + sc.c[3 * i] + sc.c[3 * i + 1] + sc.c[3 * i + 2];
}

// W_p and the initial reference at point p (frame 1, or the weighted mean of the frames).
template <typename scalar_t>
PROCRUSTES_HD void gpa_init_point(const scalar_t* w, int64_t F, int64_t P, bool init_mean, int64_t p,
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
  for (int k = 0; k < 3; ++k) sc.M[3 * p + k] = init_mean ? (k == 0 ? a0 : k == 1 ? a1 : a2) * inv : sc.X[3 * p + k];
}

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

// Outputs of frame i in the gauge Q: R_i' = Q R_i, aligned = s_i R_i' x~_i, t_i = -s_i R_i' c_i.
template <typename scalar_t>
PROCRUSTES_HD void gpa_write_frame(const Mat3& Q, int64_t P, int64_t i, const GpaScratch& sc, scalar_t* aligned,
                                   scalar_t* rotations, scalar_t* translations, scalar_t* scales) {
  const Mat3 Ri = mul(Q, load_rotation(sc.R + 9 * i));
  const double si = sc.s[i];
  for (int k = 0; k < 9; ++k) rotations[9 * i + k] = static_cast<scalar_t>(Ri(k / 3, k % 3));
  scales[i] = static_cast<scalar_t>(si);
  const Vec3 ti = -si * mul(Ri, Vec3(sc.c[3 * i], sc.c[3 * i + 1], sc.c[3 * i + 2]));
  for (int k = 0; k < 3; ++k) translations[3 * i + k] = static_cast<scalar_t>(ti(k));
  const double* x = sc.X + 3 * P * i;
  for (int64_t p = 0; p < P; ++p) {
    const Vec3 a = si * mul(Ri, Vec3(x[3 * p], x[3 * p + 1], x[3 * p + 2]));
    for (int k = 0; k < 3; ++k) aligned[3 * (P * i + p) + k] = static_cast<scalar_t>(a(k));
  }
}

template <typename scalar_t>
PROCRUSTES_HD void gpa_write_point(const Mat3& Q, const double* M, int64_t p, scalar_t* mean) {
  const Vec3 m = mul(Q, Vec3(M[3 * p], M[3 * p + 1], M[3 * p + 2]));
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
  return seen > 0 ? change / (3.0 * static_cast<double>(seen)) : 0.0;
}

// Runs GPA on one sequence and writes its outputs: aligned (F, P, 3), rotations (F, 3, 3),
// translations (F, 3), scales (F), mean (P, 3), with aligned_ip = s_i R_i x_ip + t_i.
template <typename scalar_t>
PROCRUSTES_HD GpaStatus gpa_sequence(const scalar_t* S, const scalar_t* w, int64_t F, int64_t P,
                                     const GpaOptions& opt, const GpaScratch& sc, scalar_t* aligned,
                                     scalar_t* rotations, scalar_t* translations, scalar_t* scales,
                                     scalar_t* mean) {
  GpaStatus status;
  double total = 0.0;
  for (int64_t i = 0; i < F; ++i) total += gpa_centre_frame(S, w, P, opt.center, i, sc);
  if (!std::isfinite(total)) {
    gpa_fill_nan(F, P, aligned, rotations, translations, scales, mean);
    return status;  // n_iter 0, not converged
  }
  for (int64_t p = 0; p < P; ++p) gpa_init_point(w, F, P, opt.init_mean, p, sc);
  GpaScratch cur = sc;
  for (int64_t it = 1; it <= opt.max_iter; ++it) {
    gpa_fit_frames(w, cur, F, P, opt.scale);
    const double change = gpa_update_reference(w, cur, F, P);
    double* tmp = cur.M;
    cur.M = cur.M_next;
    cur.M_next = tmp;
    status.n_iter = it;
    if (change < opt.tol) {
      status.converged = true;
      break;
    }
  }
  // A last fit against the final reference, so the outputs are exactly one Procrustes step
  // from the returned mean (what the one_step backward differentiates).
  gpa_fit_frames(w, cur, F, P, opt.scale);
  // Gauge: rotate the solution by Q = R_1^T so that frame 1 keeps its orientation.
  const Mat3 Q = load_rotation(cur.R).transpose();
  for (int64_t i = 0; i < F; ++i) gpa_write_frame(Q, P, i, cur, aligned, rotations, translations, scales);
  for (int64_t p = 0; p < P; ++p) gpa_write_point(Q, cur.M, p, mean);
  return status;
}

}  // namespace core
}  // namespace procrustes
