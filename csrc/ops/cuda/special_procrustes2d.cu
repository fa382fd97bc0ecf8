// CUDA kernels of special_procrustes2d and its backward: one thread per matrix, the math of
// csrc/core/special_procrustes2d.h (the same code the CPU tests exercise).
#include "../../core/special_procrustes2d.h"
#include "../special_procrustes2d_buffers.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

template <typename T>
__global__ void special_procrustes2d_kernel(const T* M, T* R, double* factors, int64_t B, bool allow_reflection) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  core::special_procrustes2d_forward_item(M, allow_reflection, b, R, factors);
}

template <typename T>
__global__ void special_procrustes2d_backward_kernel(const T* G, const double* factors, T* grad_M, int64_t B) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  core::special_procrustes2d_backward_item(G, factors, b, grad_M);
}

std::tuple<Tensor, Tensor> special_procrustes2d(const Tensor& M_in, bool allow_reflection) {
  constexpr const char* op = "special_procrustes2d";
  const DeviceScope scope(M_in);
  const PolarBuffers io = prepare_special_procrustes2d(op, M_in);
  if (io.B == 0) return io.outputs();
  dispatch_floating(io.M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    special_procrustes2d_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(io.M)>>>(
        const_data<T>(io.M), mutable_data<T>(io.R), mutable_data<double>(io.factors), io.B, allow_reflection);
  });
  check_launch(op);
  return io.outputs();
}

Tensor special_procrustes2d_backward(const Tensor& grad_R_in, const Tensor& M, const Tensor& factors_in,
                                     bool /*allow_reflection*/) {
  constexpr const char* op = "special_procrustes2d_backward";
  const DeviceScope scope(M);
  const Rotation2dBackwardBuffers io = prepare_special_procrustes2d_backward(op, grad_R_in, M, factors_in);
  if (io.B == 0) return io.grad_M;
  dispatch_floating(M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    special_procrustes2d_backward_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(M)>>>(
        const_data<T>(io.grad_R), const_data<double>(io.factors), mutable_data<T>(io.grad_M), io.B);
  });
  check_launch(op);
  return io.grad_M;
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("special_procrustes2d", TORCH_BOX(&procrustes::ops::cuda::special_procrustes2d));
  m.impl("special_procrustes2d_backward", TORCH_BOX(&procrustes::ops::cuda::special_procrustes2d_backward));
}
