// CUDA kernels of kabsch and its backward: one thread per point-set pair, the math of
// csrc/core/kabsch.h (the same code the CPU tests exercise).
#include "../../core/kabsch.h"
#include "../../core/kabsch_backward.h"
#include "../../core/layout.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

using core::KabschFactors;

template <typename T>
__global__ void kabsch_kernel(const T* X, const T* Y, const T* w, int64_t B, int64_t P, bool scale,
                              bool allow_reflection, T* R, T* t, T* s, double* factors, int* negative_weight) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const core::KabschMoments m =
      core::kabsch_moments(X + 3 * P * b, Y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P);
  constexpr int64_t kF = 3 * KabschFactors::kRows;
  double* f = factors + kF * b;
  if (m.negative_weight) atomicOr(negative_weight, 1);
  if (!m.finite || m.negative_weight) {
    core::fill_nan(R + 9 * b, 9);
    core::fill_nan(t + 3 * b, 3);
    core::fill_nan(s + b, 1);
    core::fill_nan(f, kF);
    return;
  }
  const core::KabschSolution sol = core::kabsch_solve(m, scale, allow_reflection);
  core::store_mat3(sol.polar.R, R + 9 * b);
  core::store_vec3(sol.t, t + 3 * b);
  s[b] = static_cast<T>(sol.s);
  KabschFactors{{sol.polar.V, sol.polar.sigma_p}, m}.store(f);
}

template <typename T>
__global__ void kabsch_backward_kernel(const T* gR, const T* gt, const T* gs, const T* X, const T* Y, const T* w,
                                       const T* R, const T* s, const double* factors, int64_t B, int64_t P, bool scale,
                                       T* gX, T* gY, T* gw) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  core::kabsch_backward_item(gR, gt, gs, X, Y, w, R, s, factors, b, P, scale, gX, gY, gw);
}

std::tuple<Tensor, Tensor, Tensor, Tensor> kabsch(const Tensor& X_in, const Tensor& Y_in, const OptionalTensor& w_in,
                                                  bool scale, bool allow_reflection) {
  constexpr const char* op = "kabsch";
  const DeviceScope scope(X_in);
  const KabschBuffers io = prepare_kabsch(op, X_in, Y_in, w_in);
  if (io.B == 0) return io.outputs();
  const NegativeWeightFlag negative_weight(io.X, has_value(io.w));
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    kabsch_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(io.X)>>>(
        const_data<T>(io.X), const_data<T>(io.Y), const_data<T>(io.w), io.B, io.P, scale, allow_reflection,
        mutable_data<T>(io.R), mutable_data<T>(io.t), mutable_data<T>(io.s), mutable_data<double>(io.factors),
        negative_weight.device_ptr());
  });
  check_launch(op);
  negative_weight.raise_if_set(op);
  return io.outputs();
}

std::tuple<Tensor, Tensor, Tensor> kabsch_backward(const Tensor& grad_R_in, const Tensor& grad_t_in,
                                                   const Tensor& grad_s_in, const Tensor& X_in, const Tensor& Y_in,
                                                   const OptionalTensor& w_in, const Tensor& R_in, const Tensor& s_in,
                                                   const Tensor& factors_in, bool scale, bool /*allow_reflection*/) {
  constexpr const char* op = "kabsch_backward";
  const DeviceScope scope(X_in);
  const KabschBackwardBuffers io =
      prepare_kabsch_backward(op, grad_R_in, grad_t_in, grad_s_in, X_in, Y_in, w_in, R_in, s_in, factors_in);
  if (io.B == 0) return io.outputs();
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    kabsch_backward_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(io.X)>>>(
        const_data<T>(io.grad_R), const_data<T>(io.grad_t), const_data<T>(io.grad_s), const_data<T>(io.X),
        const_data<T>(io.Y), const_data<T>(io.w), const_data<T>(io.R), const_data<T>(io.s), const_data<double>(io.factors),
        io.B, io.P, scale, mutable_data<T>(io.grad_X), mutable_data<T>(io.grad_Y),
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
  m.impl("kabsch", TORCH_BOX(&procrustes::ops::cuda::kabsch));
  m.impl("kabsch_backward", TORCH_BOX(&procrustes::ops::cuda::kabsch_backward));
}
