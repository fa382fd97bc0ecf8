// CPU kernels of special_procrustes and its backward (math: csrc/core/polar3.h).
#include <cmath>

#include "../../core/layout.h"
#include "../../core/polar3.h"
#include "../buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using core::Mat3;
using core::PolarFactors;

std::tuple<Tensor, Tensor> special_procrustes(const Tensor& M_in, bool allow_reflection) {
  constexpr const char* op = "special_procrustes";
  const PolarBuffers io = prepare_special_procrustes(op, M_in);
  dispatch_floating(io.M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* m = const_data<T>(io.M);
    T* r = mutable_data<T>(io.R);
    double* f = mutable_data<double>(io.factors);
    constexpr int64_t kF = 3 * PolarFactors::kRows;
    for_each_lane_block(io.B, [&](int64_t b0, int n) {
      Mat3 A[kLanes];
      bool finite[kLanes];
      for (int l = 0; l < kLanes; ++l) {
        A[l] = l < n ? core::load_mat3(m + 9 * (b0 + l)) : Mat3::Zero();
        finite[l] = std::isfinite(A[l].sum());
        if (!finite[l]) A[l].setZero();  // keeps the interleaved solve cheap; the output is NaN
      }
      core::Polar3 polar[kLanes];
      core::polar3<kLanes>(A, allow_reflection, polar);
      for (int l = 0; l < n; ++l) {
        const int64_t b = b0 + l;
        if (!finite[l]) {
          core::fill_nan(r + 9 * b, 9);
          core::fill_nan(f + kF * b, kF);
          continue;
        }
        core::store_mat3(polar[l].R, r + 9 * b);
        PolarFactors{polar[l].V, polar[l].sigma_p}.store(f + kF * b);
      }
    });
  });
  return io.outputs();
}

// M and allow_reflection are unused: the factors carry all the kernel needs. They are in the
// schema for the double backward (procrustes/ops/special_procrustes.py).
Tensor special_procrustes_backward(const Tensor& grad_R_in, const Tensor& M, const Tensor& R_in,
                                   const Tensor& factors_in, bool /*allow_reflection*/) {
  constexpr const char* op = "special_procrustes_backward";
  const PolarBackwardBuffers io = prepare_special_procrustes_backward(op, grad_R_in, M, R_in, factors_in);
  dispatch_floating(M.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* g = const_data<T>(io.grad_R);
    const T* r = const_data<T>(io.R);
    const double* f = const_data<double>(io.factors);
    T* out = mutable_data<T>(io.grad_M);
    for_each_item(io.B, kItemsPerTask, [&](int64_t b) {
      const PolarFactors pf = PolarFactors::load(f + 3 * PolarFactors::kRows * b);
      core::store_mat3(core::polar3_vjp(core::load_mat3(g + 9 * b), core::load_mat3(r + 9 * b), pf.V, pf.sigma_p),
                       out + 9 * b);
    });
  });
  return io.grad_M;
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("special_procrustes", TORCH_BOX(&procrustes::ops::cpu::special_procrustes));
  m.impl("special_procrustes_backward", TORCH_BOX(&procrustes::ops::cpu::special_procrustes_backward));
}
