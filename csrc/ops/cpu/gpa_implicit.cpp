// CPU kernel of gpa_implicit_backward (csrc/core/gpa_implicit.h): sequences handed out one by
// one (each is tens of microseconds of work), with scratch memory allocated once per task.
// A sequence the structured solve cannot vouch for (tried after the iterative one where that
// comes first) is solved densely here; one the dense
// solve cannot factor either is reported unsolved (status 0) for the Python code to redo. The
// core runs as compiled for AVX2 where gpa_implicit_avx2.cpp registered it (same results).
// 2-D points (aligned (B, F, P, 2)) run csrc/core/gpa_implicit2d.h: the iterative solve only,
// whatever `solve` asks; what it cannot vouch for is left unsolved for the Python code.
#include <vector>

#include "../../core/gpa_implicit.h"
#include "../../core/gpa_implicit2d.h"
#include "../gpa_implicit_buffers.h"
#include "gpa_implicit_kernels.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using core::ImplicitInputs;
using core::ImplicitScratch;

template <typename T>
int implicit_sequence_baseline(const ImplicitInputs<T>& in, int64_t F, int64_t P, bool center, int solve,
                               const ImplicitScratch& s, T* grad_S) {
  return core::gpa_implicit_sequence(in, F, P, center, solve, s, grad_S);
}

template <typename T>
int implicit2d_sequence_baseline(const ImplicitInputs<T>& in, int64_t F, int64_t P, bool center,
                                 const ImplicitScratch& s, T* grad_S) {
  return core::gpa_implicit2d_sequence(in, F, P, center, s, grad_S);
}

std::tuple<Tensor, Tensor> gpa_implicit_backward(const Tensor& aligned_in, const OptionalTensor& w_in,
                                                 const Tensor& R_in, const Tensor& t_in, const Tensor& mean_in,
                                                 const OptionalTensor& grad_aligned_in,
                                                 const OptionalTensor& grad_R_in, const OptionalTensor& grad_t_in,
                                                 const OptionalTensor& grad_mean_in, bool center, int64_t solve) {
  constexpr const char* op = "gpa_implicit_backward";
  const ImplicitBackwardBuffers io = prepare_gpa_implicit_backward(op, aligned_in, w_in, R_in, t_in, mean_in,
                                                                   grad_aligned_in, grad_R_in, grad_t_in,
                                                                   grad_mean_in, solve);
  const int64_t F = io.F, P = io.P;
  const int picked = core::implicit_pick_solve(static_cast<int>(solve), F, P);
  // The last solve the core tries: the iterative one falls back to the cheaper direct one.
  const int direct = picked == core::kImplicitIterative ? core::implicit_direct_solve(F, P) : picked;
  int8_t* solved = mutable_data<int8_t>(io.solved);
  dispatch_floating(io.aligned.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* a_ptr = const_data<T>(io.aligned);
    const T* w_ptr = const_data<T>(io.w);
    const T* r_ptr = const_data<T>(io.R);
    const T* t_ptr = const_data<T>(io.t);
    const T* m_ptr = const_data<T>(io.mean);
    const T* ga_ptr = const_data<T>(io.grad_aligned);
    const T* gr_ptr = const_data<T>(io.grad_R);
    const T* gt_ptr = const_data<T>(io.grad_t);
    const T* gm_ptr = const_data<T>(io.grad_mean);
    T* gs_ptr = mutable_data<T>(io.grad_S);
    const int64_t D = io.D;
    const auto at = [](const T* p, int64_t stride, int64_t b) { return p == nullptr ? nullptr : p + stride * b; };
    const auto inputs = [&](int64_t b) {
      return ImplicitInputs<T>{at(a_ptr, D * F * P, b),  at(w_ptr, F * P, b), at(r_ptr, D * D * F, b),
                               at(t_ptr, D * F, b),      at(m_ptr, D * P, b), at(ga_ptr, D * F * P, b),
                               at(gr_ptr, D * D * F, b), at(gt_ptr, D * F, b), at(gm_ptr, D * P, b)};
    };
    if (D == 2) {
      const Implicit2dSequenceFn<T> avx2 = implicit2d_avx2_kernel<T>();
      const Implicit2dSequenceFn<T> sequence = avx2 != nullptr ? avx2 : &implicit2d_sequence_baseline<T>;
      torch::stable::parallel_for(0, io.B, 1, [&](int64_t begin, int64_t end) {
        std::vector<double> scratch(core::implicit2d_doubles(F, P));
        ImplicitScratch s;
        core::implicit2d_scratch_at(scratch.data(), F, P, s);
        for (int64_t b = begin; b < end; ++b)
          solved[b] = static_cast<int8_t>(sequence(inputs(b), F, P, center, s, gs_ptr + 2 * F * P * b));
      });
      return;
    }
    const ImplicitSequenceFn<T> avx2 = implicit_avx2_kernel<T>();
    const ImplicitSequenceFn<T> sequence = avx2 != nullptr ? avx2 : &implicit_sequence_baseline<T>;
    torch::stable::parallel_for(0, io.B, 1, [&](int64_t begin, int64_t end) {
      std::vector<double> common(core::implicit_common_doubles(F, P));
      std::vector<double> matrix(core::implicit_matrix_doubles(F, P, picked));
      std::vector<double> dense;  // the structured solve's fallback, allocated where first needed
      ImplicitScratch s;
      for (int64_t b = begin; b < end; ++b) {
        const ImplicitInputs<T> in = inputs(b);
        core::implicit_scratch_at(common.data(), matrix.data(), F, P, s);
        int status = sequence(in, F, P, center, picked, s, gs_ptr + 3 * F * P * b);
        if (status == core::kImplicitUnsolved && direct == core::kImplicitStructured) {
          if (dense.empty()) dense.resize(core::implicit_matrix_doubles(F, P, core::kImplicitDense));
          s.matrix = dense.data();
          status = sequence(in, F, P, center, core::kImplicitDense, s, gs_ptr + 3 * F * P * b);
        }
        solved[b] = static_cast<int8_t>(status);
      }
    });
  });
  return io.outputs();
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) {
  m.impl("gpa_implicit_backward", TORCH_BOX(&procrustes::ops::cpu::gpa_implicit_backward));
}
