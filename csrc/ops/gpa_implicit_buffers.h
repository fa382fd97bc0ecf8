// gpa_implicit_backward's host-side preparation, shared by the CPU and the CUDA launcher (as
// buffers.h for the other ops): check the arguments (checks.h), make every input contiguous in
// the op's dtype, and allocate the outputs.
#pragma once

#include "checks.h"

namespace procrustes {
namespace ops {

struct ImplicitBackwardBuffers {
  int64_t B, F, P, D;  // D: 3, or 2 (csrc/core/gpa_implicit2d.h)
  Tensor aligned, R, t, mean;
  OptionalTensor w, grad_aligned, grad_R, grad_t, grad_mean;
  Tensor grad_S, solved;  // solved: (B,) int8, the core's ImplicitStatus per sequence
  std::tuple<Tensor, Tensor> outputs() const { return {grad_S, solved}; }
};

inline OptionalTensor contiguous_optional_as(const OptionalTensor& t, ScalarType dtype) {
  return has_value(t) ? OptionalTensor(contiguous_as(*t, dtype)) : std::nullopt;
}

inline ImplicitBackwardBuffers prepare_gpa_implicit_backward(const char* op, const Tensor& aligned,
                                                             const OptionalTensor& w, const Tensor& R, const Tensor& t,
                                                             const Tensor& mean, const OptionalTensor& grad_aligned,
                                                             const OptionalTensor& grad_R, const OptionalTensor& grad_t,
                                                             const OptionalTensor& grad_mean, int64_t solve) {
  const auto [B, F, P] =
      check_gpa_implicit_backward(op, aligned, w, R, t, mean, grad_aligned, grad_R, grad_t, grad_mean, solve);
  const ScalarType dtype = aligned.scalar_type();
  const Tensor a = torch::stable::contiguous(aligned);
  const int64_t D = a.size(3);
  return {B, F, P, D, a, contiguous_as(R, dtype), contiguous_as(t, dtype), contiguous_as(mean, dtype),
          contiguous_optional_as(w, dtype), contiguous_optional_as(grad_aligned, dtype),
          contiguous_optional_as(grad_R, dtype), contiguous_optional_as(grad_t, dtype),
          contiguous_optional_as(grad_mean, dtype), empty_like_device(a, {B, F, P, D}),
          empty_like_device(a, {B}, ScalarType::Char)};
}

}  // namespace ops
}  // namespace procrustes
