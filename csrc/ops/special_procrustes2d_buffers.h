// special_procrustes2d's argument contract and host-side preparation, shared by the CPU and the
// CUDA launcher (as kabsch2d_buffers.h for kabsch2d): check the arguments, make the inputs
// contiguous in the op's dtype, and allocate the outputs on the inputs' device.
#pragma once

#include "../core/special_procrustes2d.h"
#include "buffers.h"

namespace procrustes {
namespace ops {

inline int64_t check_special_procrustes2d(const char* op, const Tensor& M) {
  check_on_device_of(op, "M", M, M);
  if (!(M.dim() == 3 && M.size(1) == 2 && M.size(2) == 2))
    fail(op, "M must have shape (B, 2, 2); got ", shape_string(M));
  return M.size(0);
}

inline int64_t check_special_procrustes2d_backward(const char* op, const Tensor& grad_R, const Tensor& M,
                                                   const Tensor& factors) {
  const int64_t B = check_special_procrustes2d(op, M);
  check_on_device_of(op, "grad_R", grad_R, M);
  check_sizes(op, "grad_R", grad_R, {B, 2, 2});
  check_on_device_of(op, "factors", factors, M);
  check_sizes(op, "factors", factors, {B, core::Rotation2dFactors::kSize});
  return B;
}

// The 3x3 op's buffer set (M, R, factors), with the 2-D shapes.
inline PolarBuffers prepare_special_procrustes2d(const char* op, const Tensor& M_in) {
  const int64_t B = check_special_procrustes2d(op, M_in);
  const Tensor M = torch::stable::contiguous(M_in);
  return {B, M, empty_like_device(M, {B, 2, 2}),
          empty_like_device(M, {B, core::Rotation2dFactors::kSize}, kFactorDtype)};
}

struct Rotation2dBackwardBuffers {
  int64_t B;
  Tensor grad_R, factors, grad_M;
};

inline Rotation2dBackwardBuffers prepare_special_procrustes2d_backward(const char* op, const Tensor& grad_R,
                                                                      const Tensor& M, const Tensor& factors) {
  const int64_t B = check_special_procrustes2d_backward(op, grad_R, M, factors);
  return {B, contiguous_as(grad_R, M.scalar_type()), contiguous_as(factors, kFactorDtype),
          empty_like_device(M, {B, 2, 2})};
}

}  // namespace ops
}  // namespace procrustes
