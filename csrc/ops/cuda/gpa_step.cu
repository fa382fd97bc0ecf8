// CUDA kernels of gpa_step and its backward (D = 2 or 3): one thread per frame, the math of
// csrc/core/gpa_step.h (the same code the CPU tests exercise).
#include "../../core/gpa_step.h"
#include "../../core/layout.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

template <int D, typename T>
__global__ void gpa_step_kernel(const T* S, const T* w, const T* mean, int64_t N, int64_t F, int64_t P, T* aligned,
                                T* R, T* t, double* factors, int* negative_weight) {
  const int64_t n = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n >= N) return;
  flag_if_negative(w == nullptr ? nullptr : w + P * n, P, negative_weight);
  core::gpa_step_forward_item<D>(S, w, mean, n, F, P, aligned, R, t, factors);
}

template <int D, typename T>
__global__ void gpa_step_backward_kernel(const T* ga, const T* gR, const T* gt, const T* S, const T* w, const T* mean,
                                         const T* R, const double* factors, int64_t N, int64_t F, int64_t P, T* gS, T* gw) {
  const int64_t n = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n >= N) return;
  core::gpa_step_backward_item<D>(ga, gR, gt, S, w, mean, R, factors, n, F, P, gS, gw);
}

std::tuple<Tensor, Tensor, Tensor, Tensor> gpa_step(const Tensor& S_in, const OptionalTensor& w_in,
                                                    const Tensor& mean_in) {
  constexpr const char* op = "gpa_step";
  const DeviceScope scope(S_in);
  const StepBuffers io = prepare_gpa_step(op, S_in, w_in, mean_in);
  const int64_t N = io.B * io.F;
  if (N == 0) return io.outputs();
  const NegativeWeightFlag negative_weight(io.S, has_value(io.w));
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    auto kernel = io.D == 2 ? gpa_step_kernel<2, T> : gpa_step_kernel<3, T>;
    kernel<<<blocks_for(N), kThreads, 0, current_stream(io.S)>>>(
        const_data<T>(io.S), const_data<T>(io.w), const_data<T>(io.mean), N, io.F, io.P, mutable_data<T>(io.aligned),
        mutable_data<T>(io.R), mutable_data<T>(io.t), mutable_data<double>(io.factors), negative_weight.device_ptr());
  });
  check_launch(op);
  negative_weight.raise_if_set(op);
  return io.outputs();
}

std::tuple<Tensor, Tensor> gpa_step_backward(const Tensor& grad_aligned_in, const Tensor& grad_R_in,
                                             const Tensor& grad_t_in, const Tensor& S_in, const OptionalTensor& w_in,
                                             const Tensor& mean_in, const Tensor& R_in, const Tensor& factors_in) {
  constexpr const char* op = "gpa_step_backward";
  const DeviceScope scope(S_in);
  const StepBackwardBuffers io =
      prepare_gpa_step_backward(op, grad_aligned_in, grad_R_in, grad_t_in, S_in, w_in, mean_in, R_in, factors_in);
  const int64_t N = io.B * io.F;
  if (N == 0) return io.outputs();
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    auto kernel = io.D == 2 ? gpa_step_backward_kernel<2, T> : gpa_step_backward_kernel<3, T>;
    kernel<<<blocks_for(N), kThreads, 0, current_stream(io.S)>>>(
        const_data<T>(io.grad_aligned), const_data<T>(io.grad_R), const_data<T>(io.grad_t), const_data<T>(io.S),
        const_data<T>(io.w), const_data<T>(io.mean), const_data<T>(io.R), const_data<double>(io.factors), N, io.F, io.P,
        mutable_data<T>(io.grad_S), has_value(io.w) ? mutable_data<T>(io.grad_w) : nullptr);
  });
  check_launch(op);
  return io.outputs();
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("gpa_step", TORCH_BOX(&procrustes::ops::cuda::gpa_step));
  m.impl("gpa_step_backward", TORCH_BOX(&procrustes::ops::cuda::gpa_step_backward));
}
