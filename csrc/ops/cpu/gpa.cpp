// CPU kernel of gpa: sequences handed out one by one, each running the whole iteration
// (csrc/core/gpa.h) in one call, with scratch memory allocated once per task.
#include <vector>

#include "../../core/gpa.h"
#include "../checks.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using GpaOutputs = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>;

GpaOutputs gpa(const Tensor& S_in, const OptionalTensor& w_in, double tol, int64_t max_iter, bool scale, bool center,
               bool init_mean) {
  constexpr const char* op = "gpa";
  const auto [B, F, P] = check_gpa(op, S_in, w_in, max_iter);
  const Tensor S = torch::stable::contiguous(S_in);
  const OptionalTensor w = has_value(w_in) ? OptionalTensor(torch::stable::contiguous(*w_in)) : std::nullopt;
  Tensor aligned = empty_like_device(S, {B, F, P, 3}), rotations = empty_like_device(S, {B, F, 3, 3});
  Tensor translations = empty_like_device(S, {B, F, 3}), scales = empty_like_device(S, {B, F});
  Tensor mean = empty_like_device(S, {B, P, 3});
  Tensor n_iter = empty_like_device(S, {B}, ScalarType::Long), converged = empty_like_device(S, {B}, ScalarType::Bool);
  core::GpaOptions options;
  options.tol = tol;
  options.max_iter = max_iter;
  options.scale = scale;
  options.center = center;
  options.init_mean = init_mean;
  ErrorFlag negative_weight;
  dispatch_floating(S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* s_ptr = const_data<T>(S);
    const T* w_ptr = const_data<T>(w);
    T* a_ptr = mutable_data<T>(aligned);
    T* r_ptr = mutable_data<T>(rotations);
    T* t_ptr = mutable_data<T>(translations);
    T* sc_ptr = mutable_data<T>(scales);
    T* m_ptr = mutable_data<T>(mean);
    int64_t* n_ptr = mutable_data<int64_t>(n_iter);
    bool* c_ptr = mutable_data<bool>(converged);
    // One sequence is tens of microseconds of work: hand them out one by one.
    torch::stable::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
      std::vector<double> buffer(core::gpa_scratch_doubles(F, P));
      const core::GpaScratch sc = core::gpa_scratch_at(buffer.data(), F, P);
      for (int64_t b = begin; b < end; ++b) {
        const T* wb = w_ptr == nullptr ? nullptr : w_ptr + F * P * b;
        if (any_negative(wb, F * P)) negative_weight.raise();
        const core::GpaStatus status =
            core::gpa_sequence(s_ptr + 3 * F * P * b, wb, F, P, options, sc, a_ptr + 3 * F * P * b, r_ptr + 9 * F * b,
                               t_ptr + 3 * F * b, sc_ptr + F * b, m_ptr + 3 * P * b);
        n_ptr[b] = status.n_iter;
        c_ptr[b] = status.converged;
      }
    });
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return {aligned, rotations, translations, scales, mean, n_iter, converged};
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) { m.impl("gpa", TORCH_BOX(&procrustes::ops::cpu::gpa)); }
