// CPU launchers for gpa_step (one Procrustes step of every frame against a fixed reference,
// csrc/core/gpa_step.h) and its backward: a parallel loop over all frames of all sequences.
#include <ATen/Parallel.h>
#include <c10/util/Optional.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <tuple>

#include "../core/gpa_step.h"
#include "tensor_io.h"

namespace procrustes {
namespace cpu {
namespace {

// factors (B, F, 6, 3): V (3 rows), sigma' (1), the centroid c (1), (W, 0, 0) (1).
constexpr int64_t kStepFactorRows = 6;

struct StepInputs {
  at::Tensor S, weights, mean;
  int64_t B, F, P;
};

StepInputs check_step_inputs(const char* op, const at::Tensor& S, const c10::optional<at::Tensor>& weights,
                             const at::Tensor& mean) {
  check_float_tensor(S, op, "S");
  TORCH_CHECK_VALUE(S.dim() == 4 && S.size(3) == 3, op, ": S must have shape (B, F, P, 3); got ", S.sizes());
  StepInputs in;
  in.B = S.size(0), in.F = S.size(1), in.P = S.size(2);
  check_shape(mean, {in.B, in.P, 3}, op, "mean");
  TORCH_CHECK_TYPE(mean.scalar_type() == S.scalar_type(), op, ": mean must have the dtype of S");
  in.S = S.contiguous();
  in.mean = mean.contiguous();
  if (weights.has_value() && weights->defined()) {
    check_shape(*weights, {in.B, in.F, in.P}, op, "weights");
    TORCH_CHECK_TYPE(weights->scalar_type() == S.scalar_type(), op, ": weights must have the dtype of S");
    in.weights = weights->contiguous();
  }
  return in;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> gpa_step_cpu(const at::Tensor& S_in,
                                                                        const c10::optional<at::Tensor>& w_in,
                                                                        const at::Tensor& mean_in) {
  constexpr const char* op = "gpa_step";
  const StepInputs in = check_step_inputs(op, S_in, w_in, mean_in);
  const int64_t B = in.B, F = in.F, P = in.P, N = B * F;
  const auto opts = in.S.options();
  at::Tensor aligned = at::empty({B, F, P, 3}, opts);
  at::Tensor R = at::empty({B, F, 3, 3}, opts);
  at::Tensor t = at::empty({B, F, 3}, opts);
  at::Tensor factors = at::empty({B, F, kStepFactorRows, 3}, opts);
  AT_DISPATCH_FLOATING_TYPES(in.S.scalar_type(), op, [&] {
    const scalar_t* s_ptr = in.S.data_ptr<scalar_t>();
    const scalar_t* w_ptr = in.weights.defined() ? in.weights.data_ptr<scalar_t>() : nullptr;
    const scalar_t* m_ptr = in.mean.data_ptr<scalar_t>();
    scalar_t* a_ptr = aligned.data_ptr<scalar_t>();
    scalar_t* r_ptr = R.data_ptr<scalar_t>();
    scalar_t* t_ptr = t.data_ptr<scalar_t>();
    scalar_t* f_ptr = factors.data_ptr<scalar_t>();
    at::parallel_for(0, N, kItemsPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t n0 = begin; n0 < end; n0 += kLanes) {
        const int lanes = static_cast<int>(std::min<int64_t>(kLanes, end - n0));
        Mat3 C[kLanes];
        Vec3 c[kLanes];
        double W[kLanes];
        bool finite[kLanes];
        for (int l = 0; l < kLanes; ++l) {
          C[l].setZero();
          finite[l] = true;
          if (l >= lanes) continue;
          const int64_t n = n0 + l;
          C[l] = core::gpa_step_covariance(s_ptr + 3 * P * n, w_ptr == nullptr ? nullptr : w_ptr + P * n,
                                           m_ptr + 3 * P * (n / F), P, c[l], W[l]);
          finite[l] = std::isfinite(C[l].sum() + c[l].sum() + W[l]);
          if (!finite[l]) C[l].setZero();  // keeps the interleaved solve cheap; outputs are NaN
        }
        core::Polar3 polar[kLanes];
        core::polar3<kLanes>(C, false, polar);
        for (int l = 0; l < lanes; ++l) {
          const int64_t n = n0 + l;
          if (!finite[l]) {
            fill_nan(r_ptr + 9 * n, 9);
            fill_nan(a_ptr + 3 * P * n, 3 * P);
            fill_nan(t_ptr + 3 * n, 3);
            fill_nan(f_ptr + 3 * kStepFactorRows * n, 3 * kStepFactorRows);
            continue;
          }
          store_mat3(polar[l].R, r_ptr + 9 * n);
          core::gpa_step_write(s_ptr + 3 * P * n, c[l], polar[l].R, P, a_ptr + 3 * P * n, t_ptr + 3 * n);
          scalar_t* f = f_ptr + 3 * kStepFactorRows * n;
          store_factors(polar[l].V, polar[l].sigma_p, f);
          store_vec3(c[l], f + 12);
          f[15] = static_cast<scalar_t>(W[l]), f[16] = 0, f[17] = 0;
        }
      }
    });
  });
  return {aligned, R, t, factors};
}

std::tuple<at::Tensor, at::Tensor> gpa_step_backward_cpu(const at::Tensor& grad_aligned_in, const at::Tensor& grad_R_in,
                                                         const at::Tensor& grad_t_in, const at::Tensor& S_in,
                                                         const c10::optional<at::Tensor>& w_in,
                                                         const at::Tensor& mean_in, const at::Tensor& R_in,
                                                         const at::Tensor& factors_in) {
  constexpr const char* op = "gpa_step_backward";
  const StepInputs in = check_step_inputs(op, S_in, w_in, mean_in);
  const int64_t B = in.B, F = in.F, P = in.P, N = B * F;
  check_shape(grad_aligned_in, {B, F, P, 3}, op, "grad_aligned");
  check_shape(grad_R_in, {B, F, 3, 3}, op, "grad_R");
  check_shape(grad_t_in, {B, F, 3}, op, "grad_t");
  check_shape(R_in, {B, F, 3, 3}, op, "R");
  check_shape(factors_in, {B, F, kStepFactorRows, 3}, op, "factors");
  const auto dtype = in.S.scalar_type();
  const at::Tensor ga = grad_aligned_in.to(dtype).contiguous(), gR = grad_R_in.to(dtype).contiguous(),
                   gt = grad_t_in.to(dtype).contiguous(), R = R_in.to(dtype).contiguous(),
                   factors = factors_in.to(dtype).contiguous();
  at::Tensor grad_S = at::empty_like(in.S);
  at::Tensor grad_w = in.weights.defined() ? at::empty_like(in.weights) : at::empty({0}, in.S.options());
  AT_DISPATCH_FLOATING_TYPES(dtype, op, [&] {
    const scalar_t* s_ptr = in.S.data_ptr<scalar_t>();
    const scalar_t* w_ptr = in.weights.defined() ? in.weights.data_ptr<scalar_t>() : nullptr;
    const scalar_t* m_ptr = in.mean.data_ptr<scalar_t>();
    const scalar_t* ga_ptr = ga.data_ptr<scalar_t>();
    const scalar_t* gr_ptr = gR.data_ptr<scalar_t>();
    const scalar_t* gt_ptr = gt.data_ptr<scalar_t>();
    const scalar_t* r_ptr = R.data_ptr<scalar_t>();
    const scalar_t* f_ptr = factors.data_ptr<scalar_t>();
    scalar_t* gs_ptr = grad_S.data_ptr<scalar_t>();
    scalar_t* gw_ptr = in.weights.defined() ? grad_w.data_ptr<scalar_t>() : nullptr;
    at::parallel_for(0, N, kItemsPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t n = begin; n < end; ++n) {
        const scalar_t* f = f_ptr + 3 * kStepFactorRows * n;
        Mat3 V;
        Vec3 sigma_p;
        load_factors(f, V, sigma_p);
        const Vec3 c(static_cast<double>(f[12]), static_cast<double>(f[13]), static_cast<double>(f[14]));
        const Vec3 g_t(static_cast<double>(gt_ptr[3 * n]), static_cast<double>(gt_ptr[3 * n + 1]),
                       static_cast<double>(gt_ptr[3 * n + 2]));
        core::gpa_step_backward_frame(s_ptr + 3 * P * n, w_ptr == nullptr ? nullptr : w_ptr + P * n,
                                      m_ptr + 3 * P * (n / F), P, ga_ptr + 3 * P * n, load_mat3(gr_ptr + 9 * n), g_t,
                                      load_mat3(r_ptr + 9 * n), V, sigma_p, c, static_cast<double>(f[15]),
                                      gs_ptr + 3 * P * n, gw_ptr == nullptr ? nullptr : gw_ptr + P * n);
      }
    });
  });
  return {grad_S, grad_w};
}

}  // namespace

TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("gpa_step", &gpa_step_cpu);
  m.impl("gpa_step_backward", &gpa_step_backward_cpu);
}

}  // namespace cpu
}  // namespace procrustes
