// CPU kernels of gpa_step (one Procrustes step of every frame against a fixed reference,
// csrc/core/gpa_step.h) and its backward, for D = 2 or 3: a parallel loop over all frames of
// all sequences.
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
using core::SmallMat;
using core::StepFactors;
using core::Vec3;

// Every frame's step. 3-D interleaves the frames' SVDs kLanes at a time (polar3.h); 2-D has the
// closed form of kabsch2d.h per frame, nothing to interleave.
template <int D, typename T>
void gpa_step_frames(const StepBuffers& io, ErrorFlag& negative_weight) {
  const int64_t F = io.F, P = io.P, N = io.B * io.F;
  const T* s_ptr = const_data<T>(io.S);
  const T* w_ptr = const_data<T>(io.w);
  const T* m_ptr = const_data<T>(io.mean);
  T* a_ptr = mutable_data<T>(io.aligned);
  T* r_ptr = mutable_data<T>(io.R);
  T* t_ptr = mutable_data<T>(io.t);
  double* f_ptr = mutable_data<double>(io.factors);
  if constexpr (D == 2) {
    for_each_item(N, kItemsPerTask, [&](int64_t n) {
      if (any_negative(w_ptr == nullptr ? nullptr : w_ptr + P * n, P)) negative_weight.raise();
      core::gpa_step_forward_item<2>(s_ptr, w_ptr, m_ptr, n, F, P, a_ptr, r_ptr, t_ptr, f_ptr);
    });
  } else {
    constexpr int64_t kF = 3 * StepFactors::kRows;
    for_each_lane_block(N, [&](int64_t n0, int lanes) {
      Mat3 C[kLanes];
      double c[kLanes][3];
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
        const SmallMat<3> Cl = core::gpa_step_covariance<3>(s_ptr + 3 * P * n, wn, m_ptr + 3 * P * (n / F), P, c[l],
                                                            W[l], masked[l], finite[l]);
        // A non-finite frame solves C = 0: keeps the interleaved solve cheap; its outputs are NaN.
        if (finite[l]) C[l] = core::as_mat3(Cl);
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
        SmallMat<3> R;
        for (int k = 0; k < 9; ++k) R.a[k / 3][k % 3] = polar[l].R(k / 3, k % 3);
        core::store_mat3(polar[l].R, r_ptr + 9 * n);
        core::gpa_write_pose<3>(s_ptr + 3 * P * n, c[l], R, 1.0, P, a_ptr + 3 * P * n, t_ptr + 3 * n);
        StepFactors{{polar[l].V, polar[l].sigma_p}, Vec3(c[l][0], c[l][1], c[l][2]), W[l], masked[l]}.store(
            f_ptr + kF * n);
      }
    });
  }
}

std::tuple<Tensor, Tensor, Tensor, Tensor> gpa_step(const Tensor& S_in, const OptionalTensor& w_in,
                                                    const Tensor& mean_in) {
  constexpr const char* op = "gpa_step";
  const StepBuffers io = prepare_gpa_step(op, S_in, w_in, mean_in);
  ErrorFlag negative_weight;
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    if (io.D == 2)
      gpa_step_frames<2, T>(io, negative_weight);
    else
      gpa_step_frames<3, T>(io, negative_weight);
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return io.outputs();
}

template <int D, typename T>
void gpa_step_backward_frames(const StepBackwardBuffers& io) {
  const int64_t F = io.F, P = io.P, N = io.B * io.F;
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
    core::gpa_step_backward_item<D>(ga_ptr, gr_ptr, gt_ptr, s_ptr, w_ptr, m_ptr, r_ptr, f_ptr, n, F, P, gs_ptr, gw_ptr);
  });
}

std::tuple<Tensor, Tensor> gpa_step_backward(const Tensor& grad_aligned_in, const Tensor& grad_R_in,
                                             const Tensor& grad_t_in, const Tensor& S_in, const OptionalTensor& w_in,
                                             const Tensor& mean_in, const Tensor& R_in, const Tensor& factors_in) {
  constexpr const char* op = "gpa_step_backward";
  const StepBackwardBuffers io =
      prepare_gpa_step_backward(op, grad_aligned_in, grad_R_in, grad_t_in, S_in, w_in, mean_in, R_in, factors_in);
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    if (io.D == 2)
      gpa_step_backward_frames<2, T>(io);
    else
      gpa_step_backward_frames<3, T>(io);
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
