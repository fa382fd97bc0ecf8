// Argument contracts of every op, checked on the host by the CPU and the CUDA launchers alike,
// so both devices accept and refuse exactly the same calls. The Python API validates first
// (with TypeError/ValueError naming the public argument); these checks guard direct
// torch.ops.procrustes.* calls, where a wrong shape would otherwise read out of bounds.
#pragma once

#include <initializer_list>
#include <utility>

#include "../core/layout.h"
#include "stable.h"

namespace procrustes {
namespace ops {

// A floating tensor on the device of `primary` (the dispatcher picks one kernel for all
// arguments, so a CPU kernel can be handed a CUDA tensor and vice versa).
inline void check_on_device_of(const char* op, const char* name, const Tensor& t, const Tensor& primary) {
  if (!t.defined()) fail(op, name, " is an undefined tensor");
  const ScalarType d = t.scalar_type();
  if (d != ScalarType::Float && d != ScalarType::Double)
    fail(op, name, " must be float32 or float64 (the Python API computes half precision in float32); got ",
         dtype_name(d));
  if (!(t.device() == primary.device())) fail(op, name, " must be on the device of the first tensor argument");
}

inline void check_sizes(const char* op, const char* name, const Tensor& t, std::initializer_list<int64_t> sizes) {
  bool same = t.dim() == static_cast<int64_t>(sizes.size());
  int64_t d = 0;
  for (int64_t n : sizes) same = same && t.size(d++) == n;
  if (!same) fail(op, name, " must have shape ", shape_string(sizes), "; got ", shape_string(t));
}

inline void check_dtype_of(const char* op, const char* name, const Tensor& t, const Tensor& primary,
                           const char* primary_name) {
  if (t.scalar_type() != primary.scalar_type())
    fail(op, name, " must have the dtype of ", primary_name, " (", dtype_name(primary.scalar_type()), "); got ",
         dtype_name(t.scalar_type()));
}

[[noreturn]] inline void fail_negative_weight(const char* op) {
  fail(op, "weights must be non-negative; got a negative weight");
}

// ---------------------------------------------------------------------------------------------
// special_procrustes(M) and its backward
// ---------------------------------------------------------------------------------------------
inline int64_t check_special_procrustes(const char* op, const Tensor& M) {
  check_on_device_of(op, "M", M, M);
  if (!(M.dim() == 3 && M.size(1) == 3 && M.size(2) == 3))
    fail(op, "M must have shape (B, 3, 3); got ", shape_string(M));
  return M.size(0);
}

inline int64_t check_special_procrustes_backward(const char* op, const Tensor& grad_R, const Tensor& M,
                                                 const Tensor& R, const Tensor& factors) {
  const int64_t B = check_special_procrustes(op, M);
  for (auto [name, t] : {std::pair<const char*, const Tensor*>{"grad_R", &grad_R}, {"R", &R}}) {
    check_on_device_of(op, name, *t, M);
    check_sizes(op, name, *t, {B, 3, 3});
  }
  check_on_device_of(op, "factors", factors, M);
  check_sizes(op, "factors", factors, {B, core::PolarFactors::kRows, 3});
  return B;
}

// ---------------------------------------------------------------------------------------------
// kabsch(X, Y, weights) and its backward
// ---------------------------------------------------------------------------------------------
struct PointSetSizes {
  int64_t B, P;
};

// X, Y (B, P, D) and weights (B, P) of the Kabsch ops (kabsch: D = 3; kabsch2d: D = 2, which
// also checks P >= min_points itself; kabsch leaves that to the Python API).
inline PointSetSizes check_point_sets(const char* op, const Tensor& X, const Tensor& Y, const OptionalTensor& w,
                                      int64_t D, int64_t min_points = 0) {
  check_on_device_of(op, "X", X, X);
  if (!(X.dim() == 3 && X.size(2) == D)) fail(op, "X must have shape (B, P, ", D, "); got ", shape_string(X));
  const PointSetSizes n{X.size(0), X.size(1)};
  if (n.P < min_points)
    fail(op, "X needs at least ", min_points, " points (shape (B, P, ", D, ") with P >= ", min_points, "); got ",
         shape_string(X));
  check_on_device_of(op, "Y", Y, X);
  check_sizes(op, "Y", Y, {n.B, n.P, D});
  check_dtype_of(op, "Y", Y, X, "X");
  if (has_value(w)) {
    check_on_device_of(op, "weights", *w, X);
    check_sizes(op, "weights", *w, {n.B, n.P});
    check_dtype_of(op, "weights", *w, X, "X");
  }
  return n;
}

// The cotangents (grad_R (B, D, D), grad_t (B, D), grad_s (B)) of a Kabsch op's outputs.
inline void check_pose_cotangents(const char* op, const Tensor& grad_R, const Tensor& grad_t, const Tensor& grad_s,
                                  const Tensor& X, PointSetSizes n, int64_t D) {
  check_on_device_of(op, "grad_R", grad_R, X);
  check_sizes(op, "grad_R", grad_R, {n.B, D, D});
  check_on_device_of(op, "grad_t", grad_t, X);
  check_sizes(op, "grad_t", grad_t, {n.B, D});
  check_on_device_of(op, "grad_s", grad_s, X);
  check_sizes(op, "grad_s", grad_s, {n.B});
}

inline PointSetSizes check_kabsch(const char* op, const Tensor& X, const Tensor& Y, const OptionalTensor& w) {
  return check_point_sets(op, X, Y, w, 3);
}

inline PointSetSizes check_kabsch_backward(const char* op, const Tensor& grad_R, const Tensor& grad_t,
                                           const Tensor& grad_s, const Tensor& X, const Tensor& Y,
                                           const OptionalTensor& w, const Tensor& R, const Tensor& s,
                                           const Tensor& factors) {
  const PointSetSizes n = check_kabsch(op, X, Y, w);
  check_pose_cotangents(op, grad_R, grad_t, grad_s, X, n, 3);
  check_on_device_of(op, "R", R, X);
  check_sizes(op, "R", R, {n.B, 3, 3});
  check_on_device_of(op, "s", s, X);
  check_sizes(op, "s", s, {n.B});
  check_on_device_of(op, "factors", factors, X);
  check_sizes(op, "factors", factors, {n.B, core::KabschFactors::kRows, 3});
  return n;
}

// ---------------------------------------------------------------------------------------------
// gpa(S, weights, ...) and gpa_step(S, weights, mean) with its backward
// ---------------------------------------------------------------------------------------------
struct SequenceSizes {
  int64_t B, F, P;
};

// planar: 2-D sequences (B, F, P, 2) are accepted beside 3-D ones (the ops templated on D).
inline SequenceSizes check_sequences(const char* op, const Tensor& S, const OptionalTensor& w, bool planar = false) {
  check_on_device_of(op, "S", S, S);
  const bool dims_ok = S.dim() == 4 && (S.size(3) == 3 || (planar && S.size(3) == 2));
  if (!dims_ok)
    fail(op, planar ? "S must have shape (B, F, P, D) with D = 2 or 3; got " : "S must have shape (B, F, P, 3); got ",
         shape_string(S));
  const SequenceSizes n{S.size(0), S.size(1), S.size(2)};
  if (has_value(w)) {
    check_on_device_of(op, "weights", *w, S);
    check_sizes(op, "weights", *w, {n.B, n.F, n.P});
    check_dtype_of(op, "weights", *w, S, "S");
  }
  return n;
}

struct GpaSizes {
  int64_t B, F, P, D;
};

inline GpaSizes check_gpa(const char* op, const Tensor& S, const OptionalTensor& w, int64_t max_iter) {
  const SequenceSizes n = check_sequences(op, S, w, true);
  if (max_iter < 1) fail(op, "max_iter must be >= 1; got ", max_iter);
  if (n.F < 1 || n.P < 1) fail(op, "S needs at least one frame and one point; got ", shape_string(S));
  return {n.B, n.F, n.P, S.size(3)};
}

struct StepSizes {
  int64_t B, F, P, D;
};

// S (B, F, P, D) with D = 2 or 3, and mean (B, P, D).
inline StepSizes check_gpa_step(const char* op, const Tensor& S, const OptionalTensor& w, const Tensor& mean) {
  const SequenceSizes n = check_sequences(op, S, w, true);
  const int64_t D = S.size(3);
  check_on_device_of(op, "mean", mean, S);
  check_sizes(op, "mean", mean, {n.B, n.P, D});
  check_dtype_of(op, "mean", mean, S, "S");
  return {n.B, n.F, n.P, D};
}

// The factors of gpa_step for points of dimension D: (rows, 3), or (rows, 2) for D = 2.
inline std::pair<int64_t, int64_t> step_factor_shape(int64_t D) {
  if (D == 2) return {core::Step2dFactors::kRows, core::Step2dFactors::kCols};
  return {core::StepFactors::kRows, 3};
}

inline StepSizes check_gpa_step_backward(const char* op, const Tensor& grad_aligned, const Tensor& grad_R,
                                         const Tensor& grad_t, const Tensor& S, const OptionalTensor& w,
                                         const Tensor& mean, const Tensor& R, const Tensor& factors) {
  const StepSizes n = check_gpa_step(op, S, w, mean);
  check_on_device_of(op, "grad_aligned", grad_aligned, S);
  check_sizes(op, "grad_aligned", grad_aligned, {n.B, n.F, n.P, n.D});
  check_on_device_of(op, "grad_R", grad_R, S);
  check_sizes(op, "grad_R", grad_R, {n.B, n.F, n.D, n.D});
  check_on_device_of(op, "grad_t", grad_t, S);
  check_sizes(op, "grad_t", grad_t, {n.B, n.F, n.D});
  check_on_device_of(op, "R", R, S);
  check_sizes(op, "R", R, {n.B, n.F, n.D, n.D});
  check_on_device_of(op, "factors", factors, S);
  const auto [rows, cols] = step_factor_shape(n.D);
  check_sizes(op, "factors", factors, {n.B, n.F, rows, cols});
  return n;
}

// ---------------------------------------------------------------------------------------------
// gpa_implicit_backward(aligned, weights, R, t, mean, grad_aligned, grad_R, grad_t, grad_mean,
// center, solve)
// ---------------------------------------------------------------------------------------------
inline void check_optional_sizes(const char* op, const char* name, const OptionalTensor& t, const Tensor& primary,
                                 std::initializer_list<int64_t> sizes) {
  if (!has_value(t)) return;
  check_on_device_of(op, name, *t, primary);
  check_sizes(op, name, *t, sizes);
}

inline SequenceSizes check_gpa_implicit_backward(const char* op, const Tensor& aligned, const OptionalTensor& w,
                                                 const Tensor& R, const Tensor& t, const Tensor& mean,
                                                 const OptionalTensor& grad_aligned, const OptionalTensor& grad_R,
                                                 const OptionalTensor& grad_t, const OptionalTensor& grad_mean,
                                                 int64_t solve) {
  check_on_device_of(op, "aligned", aligned, aligned);
  if (!(aligned.dim() == 4 && (aligned.size(3) == 3 || aligned.size(3) == 2)))
    fail(op, "aligned must have shape (B, F, P, 3) or (B, F, P, 2); got ", shape_string(aligned));
  const SequenceSizes n{aligned.size(0), aligned.size(1), aligned.size(2)};
  const int64_t D = aligned.size(3);
  if (n.F < 1 || n.P < 1) fail(op, "aligned needs at least one frame and one point; got ", shape_string(aligned));
  if (has_value(w)) {
    check_on_device_of(op, "weights", *w, aligned);
    check_sizes(op, "weights", *w, {n.B, n.F, n.P});
    check_dtype_of(op, "weights", *w, aligned, "aligned");
  }
  check_on_device_of(op, "R", R, aligned);
  check_sizes(op, "R", R, {n.B, n.F, D, D});
  check_on_device_of(op, "t", t, aligned);
  check_sizes(op, "t", t, {n.B, n.F, D});
  check_on_device_of(op, "mean", mean, aligned);
  check_sizes(op, "mean", mean, {n.B, n.P, D});
  check_optional_sizes(op, "grad_aligned", grad_aligned, aligned, {n.B, n.F, n.P, D});
  check_optional_sizes(op, "grad_R", grad_R, aligned, {n.B, n.F, D, D});
  check_optional_sizes(op, "grad_t", grad_t, aligned, {n.B, n.F, D});
  check_optional_sizes(op, "grad_mean", grad_mean, aligned, {n.B, n.P, D});
  if (solve < 0 || solve > 3)
    fail(op, "solve must be 0 (auto), 1 (dense), 2 (structured) or 3 (iterative); got ", solve);
  return n;
}

}  // namespace ops
}  // namespace procrustes
