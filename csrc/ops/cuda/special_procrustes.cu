// CUDA kernels of special_procrustes and its backward: one thread per matrix, the math of
// csrc/core/polar3.h (the same code the CPU tests exercise).
#include "../../core/layout.h"
#include "../../core/polar3.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

using core::Mat3;
using core::PolarFactors;

template <typename T>
__global__ void special_procrustes_kernel(const T* M, T* R, double* factors, int64_t B, bool allow_reflection) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  constexpr int64_t kF = 3 * PolarFactors::kRows;
  const Mat3 A = core::load_mat3(M + 9 * b);
  if (!isfinite(A.sum())) {
    core::fill_nan(R + 9 * b, 9);
    core::fill_nan(factors + kF * b, kF);
    return;
  }
  const core::Polar3 polar = core::polar3(A, allow_reflection);
  core::store_mat3(polar.R, R + 9 * b);
  PolarFactors{polar.V, polar.sigma_p}.store(factors + kF * b);
}

template <typename T>
__global__ void special_procrustes_backward_kernel(const T* G, const T* R, const double* factors, T* grad_M, int64_t B) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const PolarFactors f = PolarFactors::load(factors + 3 * PolarFactors::kRows * b);
  core::store_mat3(core::polar3_vjp(core::load_mat3(G + 9 * b), core::load_mat3(R + 9 * b), f.V, f.sigma_p),
                   grad_M + 9 * b);
}

std::tuple<Tensor, Tensor> special_procrustes(const Tensor& M_in, bool allow_reflection) {
  constexpr const char* op = "special_procrustes";
  const DeviceScope scope(M_in);
  const PolarBuffers io = prepare_special_procrustes(op, M_in);
  if (io.B == 0) return io.outputs();
  dispatch_floating(io.M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    special_procrustes_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(io.M)>>>(
        const_data<T>(io.M), mutable_data<T>(io.R), mutable_data<double>(io.factors), io.B, allow_reflection);
  });
  check_launch(op);
  return io.outputs();
}

Tensor special_procrustes_backward(const Tensor& grad_R_in, const Tensor& M, const Tensor& R_in,
                                   const Tensor& factors_in, bool /*allow_reflection*/) {
  constexpr const char* op = "special_procrustes_backward";
  const DeviceScope scope(M);
  const PolarBackwardBuffers io = prepare_special_procrustes_backward(op, grad_R_in, M, R_in, factors_in);
  if (io.B == 0) return io.grad_M;
  dispatch_floating(M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    special_procrustes_backward_kernel<T><<<blocks_for(io.B), kThreads, 0, current_stream(M)>>>(
        const_data<T>(io.grad_R), const_data<T>(io.R), const_data<double>(io.factors), mutable_data<T>(io.grad_M), io.B);
  });
  check_launch(op);
  return io.grad_M;
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("special_procrustes", TORCH_BOX(&procrustes::ops::cuda::special_procrustes));
  m.impl("special_procrustes_backward", TORCH_BOX(&procrustes::ops::cuda::special_procrustes_backward));
}
