// CUDA kernel of gpa_implicit_backward: one thread per sequence over csrc/core/gpa_implicit.h
// (the math the CPU tests exercise), each with its scratch in one workspace tensor. A sequence
// the chosen solve cannot vouch for comes back unsolved (0) without a dense retry here (the
// dense solve's 3F x 3F scratch for every sequence would dwarf the rest); the Python code
// redoes those, as it does the CPU kernel's. 2-D points run csrc/core/gpa_implicit2d.h (the
// iterative solve only), as on the CPU.
#include "../../core/gpa_implicit.h"
#include "../../core/gpa_implicit2d.h"
#include "../gpa_implicit_buffers.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

using core::ImplicitInputs;
using core::ImplicitScratch;

template <typename T>
__device__ const T* sequence_at(const T* p, int64_t stride, int64_t b) {
  return p == nullptr ? nullptr : p + stride * b;
}

template <typename T>
__global__ void gpa_implicit_kernel(ImplicitInputs<T> batch, int64_t B, int64_t F, int64_t P, bool center, int solve,
                                    double* workspace, int64_t common, int64_t matrix, T* grad_S, int8_t* solved) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  double* base = workspace + (common + matrix) * b;
  ImplicitScratch s;
  core::implicit_scratch_at(base, base + common, F, P, s);
  const ImplicitInputs<T> in{sequence_at(batch.aligned, 3 * F * P, b), sequence_at(batch.w, F * P, b),
                             sequence_at(batch.R, 9 * F, b),           sequence_at(batch.t, 3 * F, b),
                             sequence_at(batch.mean, 3 * P, b),        sequence_at(batch.g_aligned, 3 * F * P, b),
                             sequence_at(batch.g_R, 9 * F, b),         sequence_at(batch.g_t, 3 * F, b),
                             sequence_at(batch.g_mean, 3 * P, b)};
  solved[b] = static_cast<int8_t>(core::gpa_implicit_sequence(in, F, P, center, solve, s, grad_S + 3 * F * P * b));
}

template <typename T>
__global__ void gpa_implicit2d_kernel(ImplicitInputs<T> batch, int64_t B, int64_t F, int64_t P, bool center,
                                      double* workspace, int64_t doubles, T* grad_S, int8_t* solved) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  ImplicitScratch s;
  core::implicit2d_scratch_at(workspace + doubles * b, F, P, s);
  const ImplicitInputs<T> in{sequence_at(batch.aligned, 2 * F * P, b), sequence_at(batch.w, F * P, b),
                             sequence_at(batch.R, 4 * F, b),           sequence_at(batch.t, 2 * F, b),
                             sequence_at(batch.mean, 2 * P, b),        sequence_at(batch.g_aligned, 2 * F * P, b),
                             sequence_at(batch.g_R, 4 * F, b),         sequence_at(batch.g_t, 2 * F, b),
                             sequence_at(batch.g_mean, 2 * P, b)};
  solved[b] = static_cast<int8_t>(core::gpa_implicit2d_sequence(in, F, P, center, s, grad_S + 2 * F * P * b));
}

std::tuple<Tensor, Tensor> gpa_implicit_backward(const Tensor& aligned_in, const OptionalTensor& w_in,
                                                 const Tensor& R_in, const Tensor& t_in, const Tensor& mean_in,
                                                 const OptionalTensor& grad_aligned_in,
                                                 const OptionalTensor& grad_R_in, const OptionalTensor& grad_t_in,
                                                 const OptionalTensor& grad_mean_in, bool center, int64_t solve) {
  constexpr const char* op = "gpa_implicit_backward";
  const DeviceScope scope(aligned_in);
  const ImplicitBackwardBuffers io = prepare_gpa_implicit_backward(op, aligned_in, w_in, R_in, t_in, mean_in,
                                                                   grad_aligned_in, grad_R_in, grad_t_in,
                                                                   grad_mean_in, solve);
  const int64_t B = io.B, F = io.F, P = io.P;
  if (B == 0) return io.outputs();
  if (io.D == 2) {
    const int64_t doubles = core::implicit2d_doubles(F, P);
    Tensor workspace = empty_like_device(io.aligned, {B, doubles}, ScalarType::Double);
    dispatch_floating(io.aligned.scalar_type(), op, [&](auto tag) {
      using T = decltype(tag);
      const ImplicitInputs<T> batch{const_data<T>(io.aligned), const_data<T>(io.w),         const_data<T>(io.R),
                                    const_data<T>(io.t),       const_data<T>(io.mean),      const_data<T>(io.grad_aligned),
                                    const_data<T>(io.grad_R),  const_data<T>(io.grad_t),    const_data<T>(io.grad_mean)};
      gpa_implicit2d_kernel<T><<<blocks_for(B), kThreads, 0, current_stream(io.aligned)>>>(
          batch, B, F, P, center, mutable_data<double>(workspace), doubles, mutable_data<T>(io.grad_S),
          mutable_data<int8_t>(io.solved));
    });
    check_launch(op);
    return io.outputs();
  }
  const int picked = core::implicit_pick_solve(static_cast<int>(solve), F, P);
  const int64_t common = core::implicit_common_doubles(F, P), matrix = core::implicit_matrix_doubles(F, P, picked);
  Tensor workspace = empty_like_device(io.aligned, {B, common + matrix}, ScalarType::Double);
  dispatch_floating(io.aligned.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const ImplicitInputs<T> batch{const_data<T>(io.aligned), const_data<T>(io.w),         const_data<T>(io.R),
                                  const_data<T>(io.t),       const_data<T>(io.mean),      const_data<T>(io.grad_aligned),
                                  const_data<T>(io.grad_R),  const_data<T>(io.grad_t),    const_data<T>(io.grad_mean)};
    gpa_implicit_kernel<T><<<blocks_for(B), kThreads, 0, current_stream(io.aligned)>>>(
        batch, B, F, P, center, picked, mutable_data<double>(workspace), common, matrix, mutable_data<T>(io.grad_S),
        mutable_data<int8_t>(io.solved));
  });
  check_launch(op);
  return io.outputs();
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("gpa_implicit_backward", TORCH_BOX(&procrustes::ops::cuda::gpa_implicit_backward));
}
