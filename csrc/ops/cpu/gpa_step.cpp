// CPU kernels of gpa_step (one Procrustes step of every frame against a fixed reference,
// csrc/core/gpa_step.h) and its backward: a parallel loop over all frames of all sequences.
#include <cmath>

#include "../../core/gpa_step.h"
#include "../../core/layout.h"
#include "../buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using core::Mat3;
using core::StepFactors;
using core::Vec3;

std::tuple<Tensor, Tensor, Tensor, Tensor> gpa_step(const Tensor& S_in, const OptionalTensor& w_in,
                                                    const Tensor& mean_in) {
  constexpr const char* op = "gpa_step";
  const StepBuffers io = prepare_gpa_step(op, S_in, w_in, mean_in);
  const int64_t F = io.F, P = io.P, N = io.B * io.F;
  ErrorFlag negative_weight;
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* s_ptr = const_data<T>(io.S);
    const T* w_ptr = const_data<T>(io.w);
    const T* m_ptr = const_data<T>(io.mean);
    T* a_ptr = mutable_data<T>(io.aligned);
    T* r_ptr = mutable_data<T>(io.R);
    T* t_ptr = mutable_data<T>(io.t);
    double* f_ptr = mutable_data<double>(io.factors);
    constexpr int64_t kF = 3 * StepFactors::kRows;
    for_each_lane_block(N, [&](int64_t n0, int lanes) {
      Mat3 C[kLanes];
      Vec3 c[kLanes];
      double W[kLanes];
      bool finite[kLanes], masked[kLanes];
      for (int l = 0; l < kLanes; ++l) {
        C[l].setZero();
        finite[l] = true;
        masked[l] = false;
        if (l >= lanes) continue;
        const int64_t n = n0 + l;
        const T* wn = w_ptr == nullptr ? nullptr : w_ptr + P * n;
        if (any_negative(wn, P)) negative_weight.raise();
        C[l] = core::gpa_step_covariance(s_ptr + 3 * P * n, wn, m_ptr + 3 * P * (n / F), P, c[l], W[l], masked[l],
                                         finite[l]);
        if (!finite[l]) C[l].setZero();  // keeps the interleaved solve cheap; the outputs are NaN
      }
      core::Polar3 polar[kLanes];
      core::polar3<kLanes>(C, false, polar);
      for (int l = 0; l < lanes; ++l) {
        const int64_t n = n0 + l;
        if (!finite[l]) {
          core::fill_nan(r_ptr + 9 * n, 9);
          core::fill_nan(a_ptr + 3 * P * n, 3 * P);
          core::fill_nan(t_ptr + 3 * n, 3);
          core::fill_nan(f_ptr + kF * n, kF);
          continue;
        }
        core::store_mat3(polar[l].R, r_ptr + 9 * n);
        core::gpa_step_write(s_ptr + 3 * P * n, c[l], polar[l].R, P, a_ptr + 3 * P * n, t_ptr + 3 * n);
        StepFactors{{polar[l].V, polar[l].sigma_p}, c[l], W[l], masked[l]}.store(f_ptr + kF * n);
      }
    });
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return io.outputs();
}

std::tuple<Tensor, Tensor> gpa_step_backward(const Tensor& grad_aligned_in, const Tensor& grad_R_in,
                                             const Tensor& grad_t_in, const Tensor& S_in, const OptionalTensor& w_in,
                                             const Tensor& mean_in, const Tensor& R_in, const Tensor& factors_in) {
  constexpr const char* op = "gpa_step_backward";
  const StepBackwardBuffers io =
      prepare_gpa_step_backward(op, grad_aligned_in, grad_R_in, grad_t_in, S_in, w_in, mean_in, R_in, factors_in);
  const int64_t F = io.F, P = io.P, N = io.B * io.F;
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* s_ptr = const_data<T>(io.S);
    const T* w_ptr = const_data<T>(io.w);
    const T* m_ptr = const_data<T>(io.mean);
    const T* ga_ptr = const_data<T>(io.grad_aligned);
    const T* gr_ptr = const_data<T>(io.grad_R);
    const T* gt_ptr = const_data<T>(io.grad_t);
    const T* r_ptr = const_data<T>(io.R);
    const double* f_ptr = const_data<double>(io.factors);
    T* gs_ptr = mutable_data<T>(io.grad_S);
    T* gw_ptr = has_value(io.w) ? mutable_data<T>(io.grad_w) : nullptr;
    for_each_item(N, kItemsPerTask, [&](int64_t n) {
      const StepFactors sf = StepFactors::load(f_ptr + 3 * StepFactors::kRows * n);
      core::gpa_step_backward_frame(s_ptr + 3 * P * n, w_ptr == nullptr ? nullptr : w_ptr + P * n,
                                    m_ptr + 3 * P * (n / F), P, ga_ptr + 3 * P * n, core::load_mat3(gr_ptr + 9 * n),
                                    core::load_vec3(gt_ptr + 3 * n), core::load_mat3(r_ptr + 9 * n), sf.polar.V,
                                    sf.polar.sigma_p, sf.centroid, sf.weight_sum, sf.masked, gs_ptr + 3 * P * n,
                                    gw_ptr == nullptr ? nullptr : gw_ptr + P * n);
    });
  });
  return io.outputs();
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("gpa_step", TORCH_BOX(&procrustes::ops::cpu::gpa_step));
  m.impl("gpa_step_backward", TORCH_BOX(&procrustes::ops::cpu::gpa_step_backward));
}
