// CPU kernels of special_procrustes2d and its backward (math: csrc/core/special_procrustes2d.h):
// the scalar closed form, items in parallel over torch's thread pool.
#include "../../core/special_procrustes2d.h"
#include "../special_procrustes2d_buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

// An item costs a few ns (one sqrt, no loop): a larger task than the other ops' amortises the
// thread pool's scheduling.
constexpr int64_t kItemsPerRotationTask = 16 * kItemsPerTask;

std::tuple<Tensor, Tensor> special_procrustes2d(const Tensor& M_in, bool allow_reflection) {
  constexpr const char* op = "special_procrustes2d";
  const PolarBuffers io = prepare_special_procrustes2d(op, M_in);
  dispatch_floating(io.M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* m = const_data<T>(io.M);
    T* r = mutable_data<T>(io.R);
    double* f = mutable_data<double>(io.factors);
    for_each_item(io.B, kItemsPerRotationTask,
                  [&](int64_t b) { core::special_procrustes2d_forward_item(m, allow_reflection, b, r, f); });
  });
  return io.outputs();
}

// M and allow_reflection are unused: the factors carry all the kernel needs. They are in the
// schema for the double backward (procrustes/ops/special_procrustes2d.py).
Tensor special_procrustes2d_backward(const Tensor& grad_R_in, const Tensor& M, const Tensor& factors_in,
                                     bool /*allow_reflection*/) {
  constexpr const char* op = "special_procrustes2d_backward";
  const Rotation2dBackwardBuffers io = prepare_special_procrustes2d_backward(op, grad_R_in, M, factors_in);
  dispatch_floating(M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* g = const_data<T>(io.grad_R);
    const double* f = const_data<double>(io.factors);
    T* out = mutable_data<T>(io.grad_M);
    for_each_item(io.B, kItemsPerRotationTask,
                  [&](int64_t b) { core::special_procrustes2d_backward_item(g, f, b, out); });
  });
  return io.grad_M;
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("special_procrustes2d", TORCH_BOX(&procrustes::ops::cpu::special_procrustes2d));
  m.impl("special_procrustes2d_backward", TORCH_BOX(&procrustes::ops::cpu::special_procrustes2d_backward));
}
