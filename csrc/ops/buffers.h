// Each op's host-side preparation, shared by the CPU and the CUDA launcher: check the
// arguments (checks.h), make the inputs contiguous in the op's dtype, and allocate the outputs
// on the inputs' device. A launcher then only runs its loop or its kernel over these buffers.
//
// The saved factors are float64 whatever the op's dtype: the core computes in double, and in
// float32 a covariance of coordinates of 1e19 (or var(X) of coordinates of 1e-22) over- or
// underflows, which made float32 gradients NaN or zero where the forward was right.
#pragma once

#include "checks.h"

namespace procrustes {
namespace ops {

constexpr ScalarType kFactorDtype = ScalarType::Double;

inline OptionalTensor contiguous_optional(const OptionalTensor& t) {
  return has_value(t) ? OptionalTensor(torch::stable::contiguous(*t)) : std::nullopt;
}

struct PolarBuffers {
  int64_t B;
  Tensor M, R, factors;
  std::tuple<Tensor, Tensor> outputs() const { return {R, factors}; }
};

inline PolarBuffers prepare_special_procrustes(const char* op, const Tensor& M_in) {
  const int64_t B = check_special_procrustes(op, M_in);
  const Tensor M = torch::stable::contiguous(M_in);
  return {B, M, empty_like_device(M, {B, 3, 3}), empty_like_device(M, {B, core::PolarFactors::kRows, 3}, kFactorDtype)};
}

struct PolarBackwardBuffers {
  int64_t B;
  Tensor grad_R, R, factors, grad_M;
};

inline PolarBackwardBuffers prepare_special_procrustes_backward(const char* op, const Tensor& grad_R, const Tensor& M,
                                                                const Tensor& R, const Tensor& factors) {
  const int64_t B = check_special_procrustes_backward(op, grad_R, M, R, factors);
  const ScalarType dtype = M.scalar_type();
  return {B, contiguous_as(grad_R, dtype), contiguous_as(R, dtype), contiguous_as(factors, kFactorDtype),
          empty_like_device(M, {B, 3, 3})};
}

struct KabschBuffers {
  int64_t B, P;
  Tensor X, Y;
  OptionalTensor w;
  Tensor R, t, s, factors;
  std::tuple<Tensor, Tensor, Tensor, Tensor> outputs() const { return {R, t, s, factors}; }
};

inline KabschBuffers prepare_kabsch(const char* op, const Tensor& X_in, const Tensor& Y_in, const OptionalTensor& w) {
  const auto [B, P] = check_kabsch(op, X_in, Y_in, w);
  const Tensor X = torch::stable::contiguous(X_in);
  return {B, P, X, torch::stable::contiguous(Y_in), contiguous_optional(w), empty_like_device(X, {B, 3, 3}),
          empty_like_device(X, {B, 3}), empty_like_device(X, {B}),
          empty_like_device(X, {B, core::KabschFactors::kRows, 3}, kFactorDtype)};
}

struct KabschBackwardBuffers {
  int64_t B, P;
  Tensor X, Y;
  OptionalTensor w;
  Tensor grad_R, grad_t, grad_s, R, s, factors;
  Tensor grad_X, grad_Y, grad_w;  // grad_w is (0,) without weights: the schema returns a Tensor
  std::tuple<Tensor, Tensor, Tensor> outputs() const { return {grad_X, grad_Y, grad_w}; }
};

inline KabschBackwardBuffers prepare_kabsch_backward(const char* op, const Tensor& grad_R, const Tensor& grad_t,
                                                     const Tensor& grad_s, const Tensor& X_in, const Tensor& Y_in,
                                                     const OptionalTensor& w, const Tensor& R, const Tensor& s,
                                                     const Tensor& factors) {
  const auto [B, P] = check_kabsch_backward(op, grad_R, grad_t, grad_s, X_in, Y_in, w, R, s, factors);
  const ScalarType dtype = X_in.scalar_type();
  const Tensor X = torch::stable::contiguous(X_in);
  return {B, P, X, torch::stable::contiguous(Y_in), contiguous_optional(w),
          contiguous_as(grad_R, dtype), contiguous_as(grad_t, dtype), contiguous_as(grad_s, dtype),
          contiguous_as(R, dtype), contiguous_as(s, dtype), contiguous_as(factors, kFactorDtype),
          empty_like_device(X, {B, P, 3}), empty_like_device(X, {B, P, 3}),
          has_value(w) ? empty_like_device(X, {B, P}) : empty_like_device(X, {0})};
}

struct GpaBuffers {
  int64_t B, F, P, D;
  Tensor S;
  OptionalTensor w;
  Tensor aligned, rotations, translations, scales, mean, n_iter, converged;
  std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> outputs() const {
    return {aligned, rotations, translations, scales, mean, n_iter, converged};
  }
};

inline GpaBuffers prepare_gpa(const char* op, const Tensor& S_in, const OptionalTensor& w, int64_t max_iter) {
  const auto [B, F, P, D] = check_gpa(op, S_in, w, max_iter);
  const Tensor S = torch::stable::contiguous(S_in);
  return {B, F, P, D, S, contiguous_optional(w),
          empty_like_device(S, {B, F, P, D}), empty_like_device(S, {B, F, D, D}), empty_like_device(S, {B, F, D}),
          empty_like_device(S, {B, F}), empty_like_device(S, {B, P, D}),
          empty_like_device(S, {B}, ScalarType::Long), empty_like_device(S, {B}, ScalarType::Bool)};
}

struct StepBuffers {
  int64_t B, F, P, D;
  Tensor S, mean;
  OptionalTensor w;
  Tensor aligned, R, t, factors;
  std::tuple<Tensor, Tensor, Tensor, Tensor> outputs() const { return {aligned, R, t, factors}; }
};

inline StepBuffers prepare_gpa_step(const char* op, const Tensor& S_in, const OptionalTensor& w, const Tensor& mean) {
  const auto [B, F, P, D] = check_gpa_step(op, S_in, w, mean);
  const Tensor S = torch::stable::contiguous(S_in);
  const auto [rows, cols] = step_factor_shape(D);
  return {B, F, P, D, S, torch::stable::contiguous(mean), contiguous_optional(w),
          empty_like_device(S, {B, F, P, D}), empty_like_device(S, {B, F, D, D}), empty_like_device(S, {B, F, D}),
          empty_like_device(S, {B, F, rows, cols}, kFactorDtype)};
}

struct StepBackwardBuffers {
  int64_t B, F, P, D;
  Tensor S, mean;
  OptionalTensor w;
  Tensor grad_aligned, grad_R, grad_t, R, factors;
  Tensor grad_S, grad_w;  // grad_w is (0,) without weights, as in KabschBackwardBuffers
  std::tuple<Tensor, Tensor> outputs() const { return {grad_S, grad_w}; }
};

inline StepBackwardBuffers prepare_gpa_step_backward(const char* op, const Tensor& grad_aligned, const Tensor& grad_R,
                                                     const Tensor& grad_t, const Tensor& S_in, const OptionalTensor& w,
                                                     const Tensor& mean, const Tensor& R, const Tensor& factors) {
  const auto [B, F, P, D] = check_gpa_step_backward(op, grad_aligned, grad_R, grad_t, S_in, w, mean, R, factors);
  const ScalarType dtype = S_in.scalar_type();
  const Tensor S = torch::stable::contiguous(S_in);
  return {B, F, P, D, S, torch::stable::contiguous(mean), contiguous_optional(w),
          contiguous_as(grad_aligned, dtype), contiguous_as(grad_R, dtype), contiguous_as(grad_t, dtype),
          contiguous_as(R, dtype), contiguous_as(factors, kFactorDtype),
          empty_like_device(S, {B, F, P, D}), has_value(w) ? empty_like_device(S, {B, F, P}) : empty_like_device(S, {0})};
}

}  // namespace ops
}  // namespace procrustes
