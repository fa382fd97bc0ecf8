// kabsch2d's argument contract and host-side preparation, shared by the CPU and the CUDA
// launcher (as checks.h and buffers.h for the other ops): check the arguments, make the inputs
// contiguous in the op's dtype, and allocate the outputs on the inputs' device.
#pragma once

#include "../core/kabsch2d.h"
#include "buffers.h"

namespace procrustes {
namespace ops {

inline PointSetSizes check_kabsch2d(const char* op, const Tensor& X, const Tensor& Y, const OptionalTensor& w) {
  return check_point_sets(op, X, Y, w, 2, 2);
}

inline PointSetSizes check_kabsch2d_backward(const char* op, const Tensor& grad_R, const Tensor& grad_t,
                                             const Tensor& grad_s, const Tensor& X, const Tensor& Y,
                                             const OptionalTensor& w, const Tensor& state) {
  const PointSetSizes n = check_kabsch2d(op, X, Y, w);
  check_pose_cotangents(op, grad_R, grad_t, grad_s, X, n, 2);
  check_on_device_of(op, "factors", state, X);
  check_sizes(op, "factors", state, {n.B, core::Kabsch2dState::kSize});
  return n;
}

struct Kabsch2dBuffers {
  int64_t B, P;
  Tensor X, Y;
  OptionalTensor w;
  Tensor R, t, s, state;
  std::tuple<Tensor, Tensor, Tensor, Tensor> outputs() const { return {R, t, s, state}; }
};

inline Kabsch2dBuffers prepare_kabsch2d(const char* op, const Tensor& X_in, const Tensor& Y_in,
                                        const OptionalTensor& w) {
  const auto [B, P] = check_kabsch2d(op, X_in, Y_in, w);
  const Tensor X = torch::stable::contiguous(X_in);
  return {B, P, X, torch::stable::contiguous(Y_in), contiguous_optional(w), empty_like_device(X, {B, 2, 2}),
          empty_like_device(X, {B, 2}), empty_like_device(X, {B}),
          empty_like_device(X, {B, core::Kabsch2dState::kSize}, kFactorDtype)};
}

struct Kabsch2dBackwardBuffers {
  int64_t B, P;
  Tensor X, Y;
  OptionalTensor w;
  Tensor grad_R, grad_t, grad_s, state;
  Tensor grad_X, grad_Y, grad_w;  // grad_w is (0,) without weights: the schema returns a Tensor
  std::tuple<Tensor, Tensor, Tensor> outputs() const { return {grad_X, grad_Y, grad_w}; }
};

inline Kabsch2dBackwardBuffers prepare_kabsch2d_backward(const char* op, const Tensor& grad_R, const Tensor& grad_t,
                                                         const Tensor& grad_s, const Tensor& X_in, const Tensor& Y_in,
                                                         const OptionalTensor& w, const Tensor& state) {
  const auto [B, P] = check_kabsch2d_backward(op, grad_R, grad_t, grad_s, X_in, Y_in, w, state);
  const ScalarType dtype = X_in.scalar_type();
  const Tensor X = torch::stable::contiguous(X_in);
  return {B, P, X, torch::stable::contiguous(Y_in), contiguous_optional(w),
          contiguous_as(grad_R, dtype), contiguous_as(grad_t, dtype), contiguous_as(grad_s, dtype),
          contiguous_as(state, kFactorDtype),
          empty_like_device(X, {B, P, 2}), empty_like_device(X, {B, P, 2}),
          has_value(w) ? empty_like_device(X, {B, P}) : empty_like_device(X, {0})};
}

}  // namespace ops
}  // namespace procrustes
