// CUDA kernels of gpa_step and its backward: one thread per frame, the math of
// csrc/core/gpa_step.h (the same code the CPU tests exercise).
#include "../../core/gpa_step.h"
#include "../../core/layout.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

using core::Mat3;
using core::StepFactors;
using core::Vec3;

template <typename T>
__global__ void gpa_step_kernel(const T* S, const T* w, const T* mean, int64_t N, int64_t F, int64_t P, T* aligned,
                                T* R, T* t, T* factors, int* negative_weight) {
  const int64_t n = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n >= N) return;
  const T* wn = w == nullptr ? nullptr : w + P * n;
  flag_if_negative(wn, P, negative_weight);
  Vec3 c;
  double W;
  const Mat3 C = core::gpa_step_covariance(S + 3 * P * n, wn, mean + 3 * P * (n / F), P, c, W);
  constexpr int64_t kF = 3 * StepFactors::kRows;
  T* f = factors + kF * n;
  if (!isfinite(C.sum() + c.sum() + W)) {
    core::fill_nan(R + 9 * n, 9);
    core::fill_nan(aligned + 3 * P * n, 3 * P);
    core::fill_nan(t + 3 * n, 3);
    core::fill_nan(f, kF);
    return;
  }
  const core::Polar3 polar = core::polar3(C, false);
  core::store_mat3(polar.R, R + 9 * n);
  core::gpa_step_write(S + 3 * P * n, c, polar.R, P, aligned + 3 * P * n, t + 3 * n);
  StepFactors{{polar.V, polar.sigma_p}, c, W}.store(f);
}

template <typename T>
__global__ void gpa_step_backward_kernel(const T* ga, const T* gR, const T* gt, const T* S, const T* w, const T* mean,
                                         const T* R, const T* factors, int64_t N, int64_t F, int64_t P, T* gS, T* gw) {
  const int64_t n = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n >= N) return;
  const StepFactors f = StepFactors::load(factors + 3 * StepFactors::kRows * n);
  core::gpa_step_backward_frame(S + 3 * P * n, w == nullptr ? nullptr : w + P * n, mean + 3 * P * (n / F), P,
                                ga + 3 * P * n, core::load_mat3(gR + 9 * n), core::load_vec3(gt + 3 * n),
                                core::load_mat3(R + 9 * n), f.polar.V, f.polar.sigma_p, f.centroid, f.weight_sum,
                                gS + 3 * P * n, gw == nullptr ? nullptr : gw + P * n);
}

std::tuple<Tensor, Tensor, Tensor, Tensor> gpa_step(const Tensor& S_in, const OptionalTensor& w_in,
                                                    const Tensor& mean_in) {
  constexpr const char* op = "gpa_step";
  const auto [B, F, P] = check_gpa_step(op, S_in, w_in, mean_in);
  const int64_t N = B * F;
  const DeviceScope scope(S_in);
  const Tensor S = torch::stable::contiguous(S_in), mean = torch::stable::contiguous(mean_in);
  const OptionalTensor w = has_value(w_in) ? OptionalTensor(torch::stable::contiguous(*w_in)) : std::nullopt;
  Tensor aligned = empty_like_device(S, {B, F, P, 3}), R = empty_like_device(S, {B, F, 3, 3});
  Tensor t = empty_like_device(S, {B, F, 3}), factors = empty_like_device(S, {B, F, StepFactors::kRows, 3});
  if (N == 0) return {aligned, R, t, factors};
  const NegativeWeightFlag negative_weight(S, has_value(w));
  dispatch_floating(S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    gpa_step_kernel<T><<<blocks_for(N), kThreads, 0, current_stream(S)>>>(
        const_data<T>(S), const_data<T>(w), const_data<T>(mean), N, F, P, mutable_data<T>(aligned), mutable_data<T>(R),
        mutable_data<T>(t), mutable_data<T>(factors), negative_weight.device_ptr());
  });
  check_launch(op);
  negative_weight.raise_if_set(op);
  return {aligned, R, t, factors};
}

std::tuple<Tensor, Tensor> gpa_step_backward(const Tensor& grad_aligned_in, const Tensor& grad_R_in,
                                             const Tensor& grad_t_in, const Tensor& S_in, const OptionalTensor& w_in,
                                             const Tensor& mean_in, const Tensor& R_in, const Tensor& factors_in) {
  constexpr const char* op = "gpa_step_backward";
  const auto [B, F, P] =
      check_gpa_step_backward(op, grad_aligned_in, grad_R_in, grad_t_in, S_in, w_in, mean_in, R_in, factors_in);
  const int64_t N = B * F;
  const DeviceScope scope(S_in);
  const ScalarType dtype = S_in.scalar_type();
  const Tensor S = torch::stable::contiguous(S_in), mean = torch::stable::contiguous(mean_in);
  const OptionalTensor w = has_value(w_in) ? OptionalTensor(torch::stable::contiguous(*w_in)) : std::nullopt;
  const Tensor ga = contiguous_as(grad_aligned_in, dtype), gR = contiguous_as(grad_R_in, dtype),
               gt = contiguous_as(grad_t_in, dtype), R = contiguous_as(R_in, dtype),
               factors = contiguous_as(factors_in, dtype);
  Tensor gS = empty_like_device(S, {B, F, P, 3});
  Tensor gw = has_value(w) ? empty_like_device(S, {B, F, P}) : empty_like_device(S, {0});
  if (N == 0) return {gS, gw};
  dispatch_floating(dtype, op, [&](auto tag) {
    using T = decltype(tag);
    gpa_step_backward_kernel<T><<<blocks_for(N), kThreads, 0, current_stream(S)>>>(
        const_data<T>(ga), const_data<T>(gR), const_data<T>(gt), const_data<T>(S), const_data<T>(w),
        const_data<T>(mean), const_data<T>(R), const_data<T>(factors), N, F, P, mutable_data<T>(gS),
        has_value(w) ? mutable_data<T>(gw) : nullptr);
  });
  check_launch(op);
  return {gS, gw};
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("gpa_step", TORCH_BOX(&procrustes::ops::cuda::gpa_step));
  m.impl("gpa_step_backward", TORCH_BOX(&procrustes::ops::cuda::gpa_step_backward));
}
