// CUDA kernels of kabsch2d and its backward: one thread per point-set pair, the math of
// csrc/core/kabsch2d.h (the same code the CPU tests exercise).
#include "../../core/kabsch2d.h"
#include "../kabsch2d_buffers.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

using core::Kabsch2dState;

template <typename T>
__global__ void kabsch2d_kernel(const T* X, const T* Y, const T* w, int64_t B, int64_t P, bool scale,
                                bool allow_reflection, T* R, T* t, T* s, double* state, int* negative_weight) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  core::Kabsch2dMoments m =
      core::kabsch2d_moments(X + 2 * P * b, Y + 2 * P * b, w == nullptr ? nullptr : w + P * b, P);
  if (m.negative_weight) {
    atomicOr(negative_weight, 1);
    m.finite = false;  // the launcher raises; the outputs are NaN meanwhile
  }
  core::kabsch2d_forward_item(m, scale, allow_reflection, R + 4 * b, t + 2 * b, s + b, state + Kabsch2dState::kSize * b);
}

template <typename T>
__global__ void kabsch2d_backward_kernel(const T* gR, const T* gt, const T* gs, const T* X, const T* Y, const T* w,
                                         const double* state, int64_t B, int64_t P, bool scale, bool allow_reflection,
                                         T* gX, T* gY, T* gw) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  core::kabsch2d_backward_item(gR, gt, gs, X, Y, w, state, b, P, scale, allow_reflection, gX, gY, gw);
}

std::tuple<Tensor, Tensor, Tensor, Tensor> kabsch2d(const Tensor& X_in, const Tensor& Y_in, const OptionalTensor& w_in,
                                                    bool scale, bool allow_reflection) {
  constexpr const char* op = "kabsch2d";
  const DeviceScope scope(X_in);
  const Kabsch2dBuffers io = prepare_kabsch2d(op, X_in, Y_in, w_in);
  if (io.B == 0) return io.outputs();
  const NegativeWeightFlag negative_weight(io.X, has_value(io.w));
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    kabsch2d_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(io.X)>>>(
        const_data<T>(io.X), const_data<T>(io.Y), const_data<T>(io.w), io.B, io.P, scale, allow_reflection,
        mutable_data<T>(io.R), mutable_data<T>(io.t), mutable_data<T>(io.s), mutable_data<double>(io.state),
        negative_weight.device_ptr());
  });
  check_launch(op);
  negative_weight.raise_if_set(op);
  return io.outputs();
}

std::tuple<Tensor, Tensor, Tensor> kabsch2d_backward(const Tensor& grad_R_in, const Tensor& grad_t_in,
                                                     const Tensor& grad_s_in, const Tensor& X_in, const Tensor& Y_in,
                                                     const OptionalTensor& w_in, const Tensor& state_in, bool scale,
                                                     bool allow_reflection) {
  constexpr const char* op = "kabsch2d_backward";
  const DeviceScope scope(X_in);
  const Kabsch2dBackwardBuffers io =
      prepare_kabsch2d_backward(op, grad_R_in, grad_t_in, grad_s_in, X_in, Y_in, w_in, state_in);
  if (io.B == 0) return io.outputs();
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    kabsch2d_backward_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(io.X)>>>(
        const_data<T>(io.grad_R), const_data<T>(io.grad_t), const_data<T>(io.grad_s), const_data<T>(io.X),
        const_data<T>(io.Y), const_data<T>(io.w), const_data<double>(io.state), io.B, io.P, scale, allow_reflection,
        mutable_data<T>(io.grad_X), mutable_data<T>(io.grad_Y),
        has_value(io.w) ? mutable_data<T>(io.grad_w) : nullptr);
  });
  check_launch(op);
  return io.outputs();
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("kabsch2d", TORCH_BOX(&procrustes::ops::cuda::kabsch2d));
  m.impl("kabsch2d_backward", TORCH_BOX(&procrustes::ops::cuda::kabsch2d_backward));
}
