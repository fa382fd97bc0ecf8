// CPU launchers for kabsch and its backward: a parallel loop over the batch that calls the
// shared core (csrc/core/kabsch.h) once per point-set pair.
#include <ATen/Parallel.h>
#include <c10/util/Optional.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <tuple>

#include "../core/kabsch.h"
#include "tensor_io.h"

namespace procrustes {
namespace cpu {
namespace {

struct PointSets {
  at::Tensor X, Y, weights;  // contiguous; weights undefined when absent
  int64_t B, P;
};

PointSets check_point_sets(const char* op, const at::Tensor& X, const at::Tensor& Y,
                           const c10::optional<at::Tensor>& weights) {
  check_float_tensor(X, op, "X");
  TORCH_CHECK_VALUE(X.dim() == 3 && X.size(2) == 3, op, ": X must have shape (B, P, 3); got ", X.sizes());
  PointSets s;
  s.B = X.size(0);
  s.P = X.size(1);
  check_shape(Y, X.sizes(), op, "Y");
  TORCH_CHECK_TYPE(Y.scalar_type() == X.scalar_type(), op, ": Y must have the dtype of X (", X.scalar_type(),
                   "); got ", Y.scalar_type());
  s.X = X.contiguous();
  s.Y = Y.contiguous();
  if (weights.has_value() && weights->defined()) {
    check_shape(*weights, {s.B, s.P}, op, "weights");
    TORCH_CHECK_TYPE(weights->scalar_type() == X.scalar_type(), op, ": weights must have the dtype of X (",
                     X.scalar_type(), "); got ", weights->scalar_type());
    s.weights = weights->contiguous();
  }
  return s;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> kabsch_cpu(const at::Tensor& X_in,
                                                                      const at::Tensor& Y_in,
                                                                      const c10::optional<at::Tensor>& w_in,
                                                                      bool scale, bool allow_reflection) {
  constexpr const char* op = "kabsch";
  const PointSets ps = check_point_sets(op, X_in, Y_in, w_in);
  const int64_t B = ps.B, P = ps.P;
  const auto opts = ps.X.options();
  at::Tensor R = at::empty({B, 3, 3}, opts);
  at::Tensor t = at::empty({B, 3}, opts);
  at::Tensor s = at::empty({B}, opts);
  at::Tensor factors = at::empty({B, kKabschFactorRows, 3}, opts);
  std::atomic<bool> negative_weight{false};
  AT_DISPATCH_FLOATING_TYPES(ps.X.scalar_type(), op, [&] {
    const scalar_t* x = ps.X.data_ptr<scalar_t>();
    const scalar_t* y = ps.Y.data_ptr<scalar_t>();
    const scalar_t* w = ps.weights.defined() ? ps.weights.data_ptr<scalar_t>() : nullptr;
    scalar_t* r = R.data_ptr<scalar_t>();
    scalar_t* tt = t.data_ptr<scalar_t>();
    scalar_t* ss = s.data_ptr<scalar_t>();
    scalar_t* f = factors.data_ptr<scalar_t>();
    at::parallel_for(0, B, kItemsPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t b0 = begin; b0 < end; b0 += kLanes) {
        const int n = static_cast<int>(std::min<int64_t>(kLanes, end - b0));
        core::KabschMoments moments[kLanes];
        Mat3 cov[kLanes];
        for (int l = 0; l < kLanes; ++l) {
          const int64_t b = b0 + l;
          if (l < n) {
            moments[l] = core::kabsch_moments(x + 3 * P * b, y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P);
            if (moments[l].negative_weight) negative_weight.store(true, std::memory_order_relaxed);
          }
          // Padding lanes and non-finite items solve the zero matrix (immediate convergence).
          cov[l] = (l < n && moments[l].finite) ? moments[l].cov : Mat3::Zero();
        }
        core::Polar3 polar[kLanes];
        core::polar3<kLanes>(cov, allow_reflection, polar);
        for (int l = 0; l < n; ++l) {
          const int64_t b = b0 + l;
          if (!moments[l].finite) {
            fill_nan(r + 9 * b, 9);
            fill_nan(tt + 3 * b, 3);
            fill_nan(ss + b, 1);
            fill_nan(f + 3 * kKabschFactorRows * b, 3 * kKabschFactorRows);
            continue;
          }
          const core::KabschSolution sol = core::kabsch_finish(moments[l], polar[l], scale);
          store_mat3(sol.polar.R, r + 9 * b);
          store_vec3(sol.t, tt + 3 * b);
          ss[b] = static_cast<scalar_t>(sol.s);
          store_kabsch_factors(sol.polar.V, sol.polar.sigma_p, moments[l], f + 3 * kKabschFactorRows * b);
        }
      }
    });
  });
  TORCH_CHECK_VALUE(!negative_weight.load(), op, ": weights must be non-negative; got a negative weight");
  return {R, t, s, factors};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> kabsch_backward_cpu(
    const at::Tensor& grad_R_in, const at::Tensor& grad_t_in, const at::Tensor& grad_s_in, const at::Tensor& X_in,
    const at::Tensor& Y_in, const c10::optional<at::Tensor>& w_in, const at::Tensor& R_in, const at::Tensor& s_in,
    const at::Tensor& factors_in, bool scale, bool /*allow_reflection: encoded in factors*/) {
  constexpr const char* op = "kabsch_backward";
  const PointSets ps = check_point_sets(op, X_in, Y_in, w_in);
  const int64_t B = ps.B, P = ps.P;
  check_shape(grad_R_in, {B, 3, 3}, op, "grad_R");
  check_shape(grad_t_in, {B, 3}, op, "grad_t");
  check_shape(grad_s_in, {B}, op, "grad_s");
  check_shape(R_in, {B, 3, 3}, op, "R");
  check_shape(s_in, {B}, op, "s");
  check_shape(factors_in, {B, kKabschFactorRows, 3}, op, "factors");
  const auto dtype = ps.X.scalar_type();
  const at::Tensor grad_R = grad_R_in.to(dtype).contiguous();
  const at::Tensor grad_t = grad_t_in.to(dtype).contiguous();
  const at::Tensor grad_s = grad_s_in.to(dtype).contiguous();
  const at::Tensor R = R_in.to(dtype).contiguous();
  const at::Tensor s = s_in.to(dtype).contiguous();
  const at::Tensor factors = factors_in.to(dtype).contiguous();
  at::Tensor grad_X = at::empty_like(ps.X);
  at::Tensor grad_Y = at::empty_like(ps.Y);
  at::Tensor grad_w = ps.weights.defined() ? at::empty_like(ps.weights) : at::empty({0}, ps.X.options());
  AT_DISPATCH_FLOATING_TYPES(dtype, op, [&] {
    const scalar_t* x = ps.X.data_ptr<scalar_t>();
    const scalar_t* y = ps.Y.data_ptr<scalar_t>();
    const scalar_t* w = ps.weights.defined() ? ps.weights.data_ptr<scalar_t>() : nullptr;
    const scalar_t* gr = grad_R.data_ptr<scalar_t>();
    const scalar_t* gt = grad_t.data_ptr<scalar_t>();
    const scalar_t* gs = grad_s.data_ptr<scalar_t>();
    const scalar_t* r = R.data_ptr<scalar_t>();
    const scalar_t* sv = s.data_ptr<scalar_t>();
    const scalar_t* f = factors.data_ptr<scalar_t>();
    scalar_t* gx = grad_X.data_ptr<scalar_t>();
    scalar_t* gy = grad_Y.data_ptr<scalar_t>();
    scalar_t* gw = ps.weights.defined() ? grad_w.data_ptr<scalar_t>() : nullptr;
    at::parallel_for(0, B, kItemsPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        Mat3 V;
        Vec3 sigma_p;
        core::KabschStats stats;
        load_kabsch_factors(f + 3 * kKabschFactorRows * b, V, sigma_p, stats);
        const Vec3 g_t(static_cast<double>(gt[3 * b]), static_cast<double>(gt[3 * b + 1]),
                       static_cast<double>(gt[3 * b + 2]));
        core::kabsch_backward_item(x + 3 * P * b, y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P,
                                   load_mat3(gr + 9 * b), g_t, static_cast<double>(gs[b]), load_mat3(r + 9 * b),
                                   static_cast<double>(sv[b]), V, sigma_p, stats, scale, gx + 3 * P * b,
                                   gy + 3 * P * b, gw == nullptr ? nullptr : gw + P * b);
      }
    });
  });
  return {grad_X, grad_Y, grad_w};
}

}  // namespace

TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("kabsch", &kabsch_cpu);
  m.impl("kabsch_backward", &kabsch_backward_cpu);
}

}  // namespace cpu
}  // namespace procrustes
