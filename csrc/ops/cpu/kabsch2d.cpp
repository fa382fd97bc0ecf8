// CPU kernels of kabsch2d and its backward (math: csrc/core/kabsch2d.h): the scalar closed
// form, items in parallel over torch's thread pool.
#include "../../core/kabsch2d.h"
#include "../kabsch2d_buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using core::Kabsch2dState;

std::tuple<Tensor, Tensor, Tensor, Tensor> kabsch2d(const Tensor& X_in, const Tensor& Y_in, const OptionalTensor& w_in,
                                                    bool scale, bool allow_reflection) {
  constexpr const char* op = "kabsch2d";
  const Kabsch2dBuffers io = prepare_kabsch2d(op, X_in, Y_in, w_in);
  const int64_t P = io.P;
  ErrorFlag negative_weight;
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* x = const_data<T>(io.X);
    const T* y = const_data<T>(io.Y);
    const T* w = const_data<T>(io.w);
    T* R = mutable_data<T>(io.R);
    T* t = mutable_data<T>(io.t);
    T* s = mutable_data<T>(io.s);
    double* f = mutable_data<double>(io.state);
    for_each_item(io.B, kItemsPerTask, [&](int64_t b) {
      const core::Kabsch2dMoments m =
          core::kabsch2d_moments(x + 2 * P * b, y + 2 * P * b, w == nullptr ? nullptr : w + P * b, P);
      if (m.negative_weight) negative_weight.raise();
      core::kabsch2d_forward_item(m, scale, allow_reflection, R + 4 * b, t + 2 * b, s + b,
                                  f + Kabsch2dState::kSize * b);
    });
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return io.outputs();
}

std::tuple<Tensor, Tensor, Tensor> kabsch2d_backward(const Tensor& grad_R_in, const Tensor& grad_t_in,
                                                     const Tensor& grad_s_in, const Tensor& X_in, const Tensor& Y_in,
                                                     const OptionalTensor& w_in, const Tensor& state_in, bool scale,
                                                     bool allow_reflection) {
  constexpr const char* op = "kabsch2d_backward";
  const Kabsch2dBackwardBuffers io =
      prepare_kabsch2d_backward(op, grad_R_in, grad_t_in, grad_s_in, X_in, Y_in, w_in, state_in);
  const int64_t P = io.P;
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* x = const_data<T>(io.X);
    const T* y = const_data<T>(io.Y);
    const T* w = const_data<T>(io.w);
    const T* gR = const_data<T>(io.grad_R);
    const T* gt = const_data<T>(io.grad_t);
    const T* gs = const_data<T>(io.grad_s);
    const double* f = const_data<double>(io.state);
    T* gX = mutable_data<T>(io.grad_X);
    T* gY = mutable_data<T>(io.grad_Y);
    T* gw = has_value(io.w) ? mutable_data<T>(io.grad_w) : nullptr;
    for_each_item(io.B, kItemsPerTask, [&](int64_t b) {
      core::kabsch2d_backward_item(gR, gt, gs, x, y, w, f, b, P, scale, allow_reflection, gX, gY, gw);
    });
  });
  return io.outputs();
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("kabsch2d", TORCH_BOX(&procrustes::ops::cpu::kabsch2d));
  m.impl("kabsch2d_backward", TORCH_BOX(&procrustes::ops::cpu::kabsch2d_backward));
}
