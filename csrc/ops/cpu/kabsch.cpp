// CPU kernels of kabsch and its backward (math: csrc/core/kabsch.h).
#include "../../core/kabsch.h"
#include "../../core/kabsch_backward.h"
#include "../../core/kabsch_lanes.h"
#include "../../core/layout.h"
#include "../buffers.h"
#include "launch.h"

#include <algorithm>
#include <type_traits>

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using core::KabschFactors;
using core::Mat3;

// The lane kernels' group (kabsch_lanes.h).
constexpr int kGroup = core::kKabschGroup;

// Row pointers of the items first, ..., first + count - 1, the last one repeated into the
// padding lanes (whose results are dropped or rewritten with the same values).
template <typename T>
void group_rows(T* base, int64_t row, int64_t first, int count, T* (&rows)[kGroup]) {
  for (int l = 0; l < kGroup; ++l) rows[l] = base == nullptr ? nullptr : base + row * (first + std::min(l, count - 1));
}

// kabsch_moments of the block's items b0, ..., b0 + n - 1: in the lane kernels where they
// exist for T, else item by item.
template <typename T>
void kabsch_moments_block(const T* x, const T* y, const T* w, int64_t P, int64_t b0, int n,
                          core::KabschMoments (&moments)[kLanes]) {
  if constexpr (std::is_same_v<T, float>) {
    const auto kernel = core::kabsch_lane_kernels.moments4f[w != nullptr];
    if (kernel != nullptr) {
      for (int g = 0; g < n; g += kGroup) {
        const int count = std::min(kGroup, n - g);
        const T *xs[kGroup], *ys[kGroup], *ws[kGroup];
        group_rows(x, 3 * P, b0 + g, count, xs);
        group_rows(y, 3 * P, b0 + g, count, ys);
        group_rows(w, P, b0 + g, count, ws);
        core::KabschMoments group[kGroup];
        kernel(xs, ys, ws, P, group);
        for (int l = 0; l < count; ++l) moments[g + l] = group[l];
      }
      return;
    }
  }
  for (int l = 0; l < n; ++l) {
    const int64_t b = b0 + l;
    moments[l] = core::kabsch_moments(x + 3 * P * b, y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P);
  }
}

// The backward's buffers: points, weights (null without), cotangents, outputs R and s, saved
// factors and the gradients (grad_w null without weights).
template <typename T>
struct Buffers {
  const T *x, *y, *w, *grad_R, *grad_t, *grad_s, *R, *s;
  const double* factors;
  T *grad_X, *grad_Y, *grad_w;
};

// The backward of one item alone, in the scalar code.
template <typename T>
void kabsch_backward_one(const Buffers<T>& io, int64_t P, bool scale, int64_t b) {
  core::kabsch_backward_item(io.grad_R, io.grad_t, io.grad_s, io.x, io.y, io.w, io.R, io.s, io.factors, b, P, scale,
                             io.grad_X, io.grad_Y, io.grad_w);
}

// The backward of the block's items b0, ..., b0 + n - 1: in the lane kernels where they exist
// for T (then the items holding a zero weight run alone after them, over what the lanes wrote
// there), else item by item.
template <typename T>
void kabsch_backward_block(const Buffers<T>& io, int64_t P, bool scale, int64_t b0, int n) {
  if constexpr (std::is_same_v<T, float>) {
    const auto kernel = core::kabsch_lane_kernels.backward4f[io.w != nullptr];
    if (kernel != nullptr) {
      constexpr int64_t kF = 3 * KabschFactors::kRows;
      for (int g = 0; g < n; g += kGroup) {
        const int count = std::min(kGroup, n - g);
        core::KabschBackwardRows<kGroup, T> rows;
        group_rows(io.x, 3 * P, b0 + g, count, rows.X);
        group_rows(io.y, 3 * P, b0 + g, count, rows.Y);
        group_rows(io.w, P, b0 + g, count, rows.w);
        group_rows(io.grad_R, 9, b0 + g, count, rows.grad_R);
        group_rows(io.grad_t, 3, b0 + g, count, rows.grad_t);
        group_rows(io.grad_s, 1, b0 + g, count, rows.grad_s);
        group_rows(io.R, 9, b0 + g, count, rows.R);
        group_rows(io.s, 1, b0 + g, count, rows.s);
        group_rows(io.factors, kF, b0 + g, count, rows.factors);
        group_rows(io.grad_X, 3 * P, b0 + g, count, rows.grad_X);
        group_rows(io.grad_Y, 3 * P, b0 + g, count, rows.grad_Y);
        group_rows(io.grad_w, P, b0 + g, count, rows.grad_w);
        kernel(rows, P, scale);
      }
      for (int l = 0; l < n; ++l)
        if (KabschFactors::masked(io.factors + kF * (b0 + l))) kabsch_backward_one(io, P, scale, b0 + l);
      return;
    }
  }
  for (int l = 0; l < n; ++l) kabsch_backward_one(io, P, scale, b0 + l);
}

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
      kabsch_moments_block(x, y, wp, P, b0, n, moments);
      Mat3 cov[kLanes];
      for (int l = 0; l < kLanes; ++l) {
        if (l < n && moments[l].negative_weight) negative_weight.raise();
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
    const Buffers<T> buffers{x, y, wp, gr, gt, gs, r, sv, f, gx, gy, gw};
    for_each_lane_block(B, [&](int64_t b0, int n) { kabsch_backward_block(buffers, P, scale, b0, n); });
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
