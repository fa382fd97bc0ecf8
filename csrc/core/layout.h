// The saved state ("factors") that each forward op returns for its backward: the one
// definition of every layout. procrustes/_layout.py mirrors these row numbers for the fake
// kernels and the pure-PyTorch fallback; tests/test_layout.py checks the two agree on real
// kernel output.
//
// Every layout is (rows, 3) per item, but gpa_step's for D = 2 (Step2dFactors, (rows, 2));
// float64 whatever the op's dtype (csrc/ops/buffers.h).
#pragma once

#include "io.h"
#include "kabsch.h"
#include "macros.h"
#include "polar3.h"

namespace procrustes {
namespace core {

// special_procrustes: rows 0-2 V (right singular vectors, as rows of V), row 3 sigma' (the
// det-corrected singular values): all that polar3_vjp needs.
struct PolarFactors {
  static constexpr int kRows = 4;
  static constexpr int kV = 0, kSigma = 3;
  Mat3 V;
  Vec3 sigma_p;

  template <typename T>
  PROCRUSTES_HD void store(T* p) const {
    store_mat3(V, p + 3 * kV);
    store_vec3(sigma_p, p + 3 * kSigma);
  }
  template <typename T>
  PROCRUSTES_HD static PolarFactors load(const T* p) {
    PolarFactors f;
    f.V = load_mat3(p + 3 * kV);
    f.sigma_p = load_vec3(p + 3 * kSigma);
    return f;
  }
};

// kabsch: the polar rows, then xbar, ybar and (W, var(X), masked), so the backward makes a
// single pass over the points; masked = 1 where the item holds a zero weight (its backward
// then runs the masked point loop, points.h), else 0.
struct KabschFactors {
  static constexpr int kRows = 7;
  static constexpr int kXMean = 4, kYMean = 5, kStats = 6;
  PolarFactors polar;
  KabschStats stats;

  template <typename T>
  PROCRUSTES_HD void store(T* p) const {
    polar.store(p);
    store_vec3(stats.x_mean, p + 3 * kXMean);
    store_vec3(stats.y_mean, p + 3 * kYMean);
    p[3 * kStats + 0] = static_cast<T>(stats.weight_sum);
    p[3 * kStats + 1] = static_cast<T>(stats.x_var);
    p[3 * kStats + 2] = static_cast<T>(stats.masked ? 1 : 0);
  }
  template <typename T>
  PROCRUSTES_HD static KabschFactors load(const T* p) {
    KabschFactors f;
    f.polar = PolarFactors::load(p);
    f.stats.x_mean = load_vec3(p + 3 * kXMean);
    f.stats.y_mean = load_vec3(p + 3 * kYMean);
    f.stats.weight_sum = static_cast<double>(p[3 * kStats + 0]);
    f.stats.x_var = static_cast<double>(p[3 * kStats + 1]);
    f.stats.masked = static_cast<double>(p[3 * kStats + 2]) != 0.0;
    return f;
  }
  PROCRUSTES_HD static bool masked(const double* p) { return p[3 * kStats + 2] != 0.0; }

  // The backward's inputs of one item (kabsch.h), as doubles or lane vectors: `at(buffer, k)`
  // reads element k of the item's grad_R (9), grad_t (3), grad_s (1), R (9), s (1) or factors
  // (these rows), in the order of the enum.
  enum Buffer { kGradR, kGradT, kGradS, kR, kS, kFactors };
  template <typename T, typename Load>
  PROCRUSTES_HD static void load_backward_inputs(const Load& at, KabschBackwardInputsOf<T>& in) {
    const int V = 3 * PolarFactors::kV, sigma = 3 * PolarFactors::kSigma;
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) {
        in.grad_R[i][j] = at(kGradR, 3 * i + j);
        in.R[i][j] = at(kR, 3 * i + j);
        in.V[i][j] = at(kFactors, V + 3 * i + j);
      }
      in.grad_t[i] = at(kGradT, i);
      in.sigma_p[i] = at(kFactors, sigma + i);
      in.x_mean[i] = at(kFactors, 3 * kXMean + i);
      in.y_mean[i] = at(kFactors, 3 * kYMean + i);
    }
    in.grad_s = at(kGradS, 0);
    in.s = at(kS, 0);
    in.W = at(kFactors, 3 * kStats + 0);
    in.x_var = at(kFactors, 3 * kStats + 1);
  }
};

// gpa_step, per frame: the polar rows, the frame's weighted centroid c, and (W, masked, 0),
// masked = 1 where the frame holds a zero weight, else 0.
struct StepFactors {
  static constexpr int kRows = 6;
  static constexpr int kCentroid = 4, kStats = 5;
  PolarFactors polar;
  Vec3 centroid;
  double weight_sum = 0.0;
  bool masked = false;

  template <typename T>
  PROCRUSTES_HD void store(T* p) const {
    polar.store(p);
    store_vec3(centroid, p + 3 * kCentroid);
    p[3 * kStats + 0] = static_cast<T>(weight_sum);
    p[3 * kStats + 1] = static_cast<T>(masked ? 1 : 0);
    p[3 * kStats + 2] = static_cast<T>(0);
  }
  template <typename T>
  PROCRUSTES_HD static StepFactors load(const T* p) {
    StepFactors f;
    f.polar = PolarFactors::load(p);
    f.centroid = load_vec3(p + 3 * kCentroid);
    f.weight_sum = static_cast<double>(p[3 * kStats + 0]);
    f.masked = static_cast<double>(p[3 * kStats + 1]) != 0.0;
    return f;
  }
};

// gpa_step for D = 2, per frame, (kRows, 2): rows 0-1 the covariance C (row-major; the backward
// recomputes kabsch2d_rotation from it, bit for bit the forward's R), row 2 the centroid c, row 3
// (W, masked), masked as in StepFactors.
struct Step2dFactors {
  static constexpr int kRows = 4;
  static constexpr int kCols = 2;
  static constexpr int kCovariance = 0, kCentroid = 2, kStats = 3;
  double C[2][2] = {{0.0, 0.0}, {0.0, 0.0}};
  double centroid[2] = {0.0, 0.0};
  double weight_sum = 0.0;
  bool masked = false;

  PROCRUSTES_HD void store(double* p) const {
    p[0] = C[0][0], p[1] = C[0][1], p[2] = C[1][0], p[3] = C[1][1];
    p[kCols * kCentroid] = centroid[0], p[kCols * kCentroid + 1] = centroid[1];
    p[kCols * kStats] = weight_sum;
    p[kCols * kStats + 1] = masked ? 1.0 : 0.0;
  }
  PROCRUSTES_HD static Step2dFactors load(const double* p) {
    Step2dFactors f;
    f.C[0][0] = p[0], f.C[0][1] = p[1], f.C[1][0] = p[2], f.C[1][1] = p[3];
    f.centroid[0] = p[kCols * kCentroid], f.centroid[1] = p[kCols * kCentroid + 1];
    f.weight_sum = p[kCols * kStats];
    f.masked = p[kCols * kStats + 1] != 0.0;  // NaN (a non-finite frame's) reads as masked: the safe loop
    return f;
  }
};

}  // namespace core
}  // namespace procrustes
