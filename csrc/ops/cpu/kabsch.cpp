// CPU kernels of kabsch and its backward (math: csrc/core/kabsch.h).
#include "../../core/kabsch.h"
#include "../../core/layout.h"
#include "../buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using core::KabschFactors;
using core::Mat3;

std::tuple<Tensor, Tensor, Tensor, Tensor> kabsch(const Tensor& X_in, const Tensor& Y_in, const OptionalTensor& w_in,
                                                  bool scale, bool allow_reflection) {
  constexpr const char* op = "kabsch";
  const KabschBuffers io = prepare_kabsch(op, X_in, Y_in, w_in);
  const int64_t B = io.B, P = io.P;
  ErrorFlag negative_weight;
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* x = const_data<T>(io.X);
    const T* y = const_data<T>(io.Y);
    const T* wp = const_data<T>(io.w);
    T* r = mutable_data<T>(io.R);
    T* tt = mutable_data<T>(io.t);
    T* ss = mutable_data<T>(io.s);
    double* f = mutable_data<double>(io.factors);
    constexpr int64_t kF = 3 * KabschFactors::kRows;
    for_each_lane_block(B, [&](int64_t b0, int n) {
      core::KabschMoments moments[kLanes];
      Mat3 cov[kLanes];
      for (int l = 0; l < kLanes; ++l) {
        const int64_t b = b0 + l;
        if (l < n) {
          moments[l] = core::kabsch_moments(x + 3 * P * b, y + 3 * P * b, wp == nullptr ? nullptr : wp + P * b, P);
          if (moments[l].negative_weight) negative_weight.raise();
        }
        // Padding lanes and non-finite items solve the zero matrix (immediate convergence).
        cov[l] = (l < n && moments[l].finite) ? moments[l].cov : Mat3::Zero();
      }
      core::Polar3 polar[kLanes];
      core::polar3<kLanes>(cov, allow_reflection, polar);
      for (int l = 0; l < n; ++l) {
        const int64_t b = b0 + l;
        if (!moments[l].finite) {
          core::fill_nan(r + 9 * b, 9);
          core::fill_nan(tt + 3 * b, 3);
          core::fill_nan(ss + b, 1);
          core::fill_nan(f + kF * b, kF);
          continue;
        }
        const core::KabschSolution sol = core::kabsch_finish(moments[l], polar[l], scale);
        core::store_mat3(sol.polar.R, r + 9 * b);
        core::store_vec3(sol.t, tt + 3 * b);
        ss[b] = static_cast<T>(sol.s);
        KabschFactors{{sol.polar.V, sol.polar.sigma_p}, moments[l]}.store(f + kF * b);
      }
    });
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return io.outputs();
}

std::tuple<Tensor, Tensor, Tensor> kabsch_backward(const Tensor& grad_R_in, const Tensor& grad_t_in,
                                                   const Tensor& grad_s_in, const Tensor& X_in, const Tensor& Y_in,
                                                   const OptionalTensor& w_in, const Tensor& R_in, const Tensor& s_in,
                                                   const Tensor& factors_in, bool scale,
                                                   bool /*allow_reflection: encoded in the factors*/) {
  constexpr const char* op = "kabsch_backward";
  const KabschBackwardBuffers io =
      prepare_kabsch_backward(op, grad_R_in, grad_t_in, grad_s_in, X_in, Y_in, w_in, R_in, s_in, factors_in);
  const int64_t B = io.B, P = io.P;
  dispatch_floating(io.X.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* x = const_data<T>(io.X);
    const T* y = const_data<T>(io.Y);
    const T* wp = const_data<T>(io.w);
    const T* gr = const_data<T>(io.grad_R);
    const T* gt = const_data<T>(io.grad_t);
    const T* gs = const_data<T>(io.grad_s);
    const T* r = const_data<T>(io.R);
    const T* sv = const_data<T>(io.s);
    const double* f = const_data<double>(io.factors);
    T* gx = mutable_data<T>(io.grad_X);
    T* gy = mutable_data<T>(io.grad_Y);
    T* gw = has_value(io.w) ? mutable_data<T>(io.grad_w) : nullptr;
    for_each_item(B, kItemsPerTask, [&](int64_t b) {
      const KabschFactors kf = KabschFactors::load(f + 3 * KabschFactors::kRows * b);
      core::kabsch_backward_item(x + 3 * P * b, y + 3 * P * b, wp == nullptr ? nullptr : wp + P * b, P,
                                 core::load_mat3(gr + 9 * b), core::load_vec3(gt + 3 * b), static_cast<double>(gs[b]),
                                 core::load_mat3(r + 9 * b), static_cast<double>(sv[b]), kf.polar.V, kf.polar.sigma_p,
                                 kf.stats, scale, gx + 3 * P * b, gy + 3 * P * b, gw == nullptr ? nullptr : gw + P * b);
    });
  });
  return io.outputs();
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("kabsch", TORCH_BOX(&procrustes::ops::cpu::kabsch));
  m.impl("kabsch_backward", TORCH_BOX(&procrustes::ops::cpu::kabsch_backward));
}
