// CUDA kernels of kabsch and its backward: one thread per point-set pair, the math of
// csrc/core/kabsch.h (the same code the CPU tests exercise).
#include "../../core/kabsch.h"
#include "../../core/layout.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

using core::KabschFactors;

template <typename T>
__global__ void kabsch_kernel(const T* X, const T* Y, const T* w, int64_t B, int64_t P, bool scale,
                              bool allow_reflection, T* R, T* t, T* s, T* factors, int* negative_weight) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const core::KabschMoments m =
      core::kabsch_moments(X + 3 * P * b, Y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P);
  constexpr int64_t kF = 3 * KabschFactors::kRows;
  T* f = factors + kF * b;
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
                                       const T* R, const T* s, const T* factors, int64_t B, int64_t P, bool scale,
                                       T* gX, T* gY, T* gw) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const KabschFactors f = KabschFactors::load(factors + 3 * KabschFactors::kRows * b);
  core::kabsch_backward_item(X + 3 * P * b, Y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P,
                             core::load_mat3(gR + 9 * b), core::load_vec3(gt + 3 * b), static_cast<double>(gs[b]),
                             core::load_mat3(R + 9 * b), static_cast<double>(s[b]), f.polar.V, f.polar.sigma_p,
                             f.stats, scale, gX + 3 * P * b, gY + 3 * P * b, gw == nullptr ? nullptr : gw + P * b);
}

std::tuple<Tensor, Tensor, Tensor, Tensor> kabsch(const Tensor& X_in, const Tensor& Y_in, const OptionalTensor& w_in,
                                                  bool scale, bool allow_reflection) {
  constexpr const char* op = "kabsch";
  const auto [B, P] = check_kabsch(op, X_in, Y_in, w_in);
  const DeviceScope scope(X_in);
  const Tensor X = torch::stable::contiguous(X_in), Y = torch::stable::contiguous(Y_in);
  const OptionalTensor w = has_value(w_in) ? OptionalTensor(torch::stable::contiguous(*w_in)) : std::nullopt;
  Tensor R = empty_like_device(X, {B, 3, 3}), t = empty_like_device(X, {B, 3}), s = empty_like_device(X, {B});
  Tensor factors = empty_like_device(X, {B, KabschFactors::kRows, 3});
  if (B == 0) return {R, t, s, factors};
  const NegativeWeightFlag negative_weight(X, has_value(w));
  dispatch_floating(X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    kabsch_kernel<T><<<blocks_for(B), kThreads, 0, current_stream(X)>>>(
        const_data<T>(X), const_data<T>(Y), const_data<T>(w), B, P, scale, allow_reflection, mutable_data<T>(R),
        mutable_data<T>(t), mutable_data<T>(s), mutable_data<T>(factors), negative_weight.device_ptr());
  });
  check_launch(op);
  negative_weight.raise_if_set(op);
  return {R, t, s, factors};
}

std::tuple<Tensor, Tensor, Tensor> kabsch_backward(const Tensor& grad_R_in, const Tensor& grad_t_in,
                                                   const Tensor& grad_s_in, const Tensor& X_in, const Tensor& Y_in,
                                                   const OptionalTensor& w_in, const Tensor& R_in, const Tensor& s_in,
                                                   const Tensor& factors_in, bool scale, bool /*allow_reflection*/) {
  constexpr const char* op = "kabsch_backward";
  const auto [B, P] =
      check_kabsch_backward(op, grad_R_in, grad_t_in, grad_s_in, X_in, Y_in, w_in, R_in, s_in, factors_in);
  const DeviceScope scope(X_in);
  const ScalarType dtype = X_in.scalar_type();
  const Tensor X = torch::stable::contiguous(X_in), Y = torch::stable::contiguous(Y_in);
  const OptionalTensor w = has_value(w_in) ? OptionalTensor(torch::stable::contiguous(*w_in)) : std::nullopt;
  const Tensor gR = contiguous_as(grad_R_in, dtype), gt = contiguous_as(grad_t_in, dtype),
               gs = contiguous_as(grad_s_in, dtype), R = contiguous_as(R_in, dtype), s = contiguous_as(s_in, dtype),
               factors = contiguous_as(factors_in, dtype);
  Tensor gX = empty_like_device(X, {B, P, 3}), gY = empty_like_device(X, {B, P, 3});
  Tensor gw = has_value(w) ? empty_like_device(X, {B, P}) : empty_like_device(X, {0});
  if (B == 0) return {gX, gY, gw};
  dispatch_floating(dtype, op, [&](auto tag) {
    using T = decltype(tag);
    kabsch_backward_kernel<T><<<blocks_for(B), kThreads, 0, current_stream(X)>>>(
        const_data<T>(gR), const_data<T>(gt), const_data<T>(gs), const_data<T>(X), const_data<T>(Y), const_data<T>(w),
        const_data<T>(R), const_data<T>(s), const_data<T>(factors), B, P, scale, mutable_data<T>(gX),
        mutable_data<T>(gY), has_value(w) ? mutable_data<T>(gw) : nullptr);
  });
  check_launch(op);
  return {gX, gY, gw};
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("kabsch", TORCH_BOX(&procrustes::ops::cuda::kabsch));
  m.impl("kabsch_backward", TORCH_BOX(&procrustes::ops::cuda::kabsch_backward));
}
