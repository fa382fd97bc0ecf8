// CPU launchers for special_procrustes and its backward: a parallel loop over the batch that
// calls the shared core (csrc/core/polar3.h) once per matrix.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <tuple>

#include "../core/polar3.h"
#include "tensor_io.h"

namespace procrustes {
namespace cpu {
namespace {

std::tuple<at::Tensor, at::Tensor> special_procrustes_cpu(const at::Tensor& M_in, bool allow_reflection) {
  constexpr const char* op = "special_procrustes";
  check_float_tensor(M_in, op, "M");
  TORCH_CHECK_VALUE(M_in.dim() == 3 && M_in.size(1) == 3 && M_in.size(2) == 3, op,
                    ": M must have shape (B, 3, 3); got ", M_in.sizes());
  const at::Tensor M = M_in.contiguous();
  const int64_t B = M.size(0);
  at::Tensor R = at::empty({B, 3, 3}, M.options());
  at::Tensor factors = at::empty({B, 4, 3}, M.options());
  AT_DISPATCH_FLOATING_TYPES(M.scalar_type(), op, [&] {
    const scalar_t* m = M.data_ptr<scalar_t>();
    scalar_t* r = R.data_ptr<scalar_t>();
    scalar_t* f = factors.data_ptr<scalar_t>();
    at::parallel_for(0, B, kItemsPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t b0 = begin; b0 < end; b0 += kLanes) {
        const int n = static_cast<int>(std::min<int64_t>(kLanes, end - b0));
        Mat3 A[kLanes];
        bool finite[kLanes];
        for (int l = 0; l < kLanes; ++l) {
          A[l] = l < n ? load_mat3(m + 9 * (b0 + l)) : Mat3::Zero();
          finite[l] = std::isfinite(A[l].sum());
          if (!finite[l]) A[l].setZero();  // keeps the interleaved solve cheap; output is NaN
        }
        core::Polar3 polar[kLanes];
        core::polar3<kLanes>(A, allow_reflection, polar);
        for (int l = 0; l < n; ++l) {
          const int64_t b = b0 + l;
          if (!finite[l]) {
            fill_nan(r + 9 * b, 9);
            fill_nan(f + 12 * b, 12);
            continue;
          }
          store_mat3(polar[l].R, r + 9 * b);
          store_factors(polar[l].V, polar[l].sigma_p, f + 12 * b);
        }
      }
    });
  });
  return {R, factors};
}

// M and allow_reflection are unused here: the factors carry all the kernel needs (see ops.cpp).
at::Tensor special_procrustes_backward_cpu(const at::Tensor& grad_R_in, const at::Tensor& M, const at::Tensor& R_in,
                                           const at::Tensor& factors_in, bool /*allow_reflection*/) {
  constexpr const char* op = "special_procrustes_backward";
  check_float_tensor(R_in, op, "R");
  const int64_t B = R_in.size(0);
  check_shape(R_in, {B, 3, 3}, op, "R");
  check_shape(grad_R_in, {B, 3, 3}, op, "grad_R");
  check_shape(M, {B, 3, 3}, op, "M");
  check_shape(factors_in, {B, 4, 3}, op, "factors");
  const at::Tensor grad_R = grad_R_in.to(R_in.scalar_type()).contiguous();
  const at::Tensor R = R_in.contiguous();
  const at::Tensor factors = factors_in.contiguous();
  at::Tensor grad_M = at::empty({B, 3, 3}, R.options());
  AT_DISPATCH_FLOATING_TYPES(R.scalar_type(), op, [&] {
    const scalar_t* g = grad_R.data_ptr<scalar_t>();
    const scalar_t* r = R.data_ptr<scalar_t>();
    const scalar_t* f = factors.data_ptr<scalar_t>();
    scalar_t* out = grad_M.data_ptr<scalar_t>();
    at::parallel_for(0, B, kItemsPerTask, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        Mat3 V;
        Vec3 sigma_p;
        load_factors(f + 12 * b, V, sigma_p);
        store_mat3(core::polar3_vjp(load_mat3(g + 9 * b), load_mat3(r + 9 * b), V, sigma_p), out + 9 * b);
      }
    });
  });
  return grad_M;
}

}  // namespace

TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("special_procrustes", &special_procrustes_cpu);
  m.impl("special_procrustes_backward", &special_procrustes_backward_cpu);
}

}  // namespace cpu
}  // namespace procrustes
