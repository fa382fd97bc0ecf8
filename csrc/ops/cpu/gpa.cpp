// CPU kernel of gpa: sequences handed out one by one, each running the whole iteration
// (csrc/core/gpa.h) in one call, with scratch memory allocated once per task.
#include <vector>

#include "../../core/gpa.h"
#include "../buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using GpaOutputs = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>;

GpaOutputs gpa(const Tensor& S_in, const OptionalTensor& w_in, double tol, int64_t max_iter, bool scale, bool center,
               bool init_mean) {
  constexpr const char* op = "gpa";
  const GpaBuffers io = prepare_gpa(op, S_in, w_in, max_iter);
  const int64_t B = io.B, F = io.F, P = io.P;
  core::GpaOptions options;
  options.tol = tol;
  options.max_iter = max_iter;
  options.scale = scale;
  options.center = center;
  options.init_mean = init_mean;
  ErrorFlag negative_weight;
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    const T* s_ptr = const_data<T>(io.S);
    const T* w_ptr = const_data<T>(io.w);
    T* a_ptr = mutable_data<T>(io.aligned);
    T* r_ptr = mutable_data<T>(io.rotations);
    T* t_ptr = mutable_data<T>(io.translations);
    T* sc_ptr = mutable_data<T>(io.scales);
    T* m_ptr = mutable_data<T>(io.mean);
    int64_t* n_ptr = mutable_data<int64_t>(io.n_iter);
    bool* c_ptr = mutable_data<bool>(io.converged);
    // One sequence is tens of microseconds of work: hand them out one by one.
    torch::stable::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
      std::vector<double> buffer(core::gpa_scratch_doubles(F, P));
      const core::GpaScratch sc = core::gpa_scratch_at(buffer.data(), F, P);
      for (int64_t b = begin; b < end; ++b) {
        const T* wb = w_ptr == nullptr ? nullptr : w_ptr + F * P * b;
        const WeightScan scan = scan_weights(wb, F * P);
        if (scan.negative) negative_weight.raise();
        const core::GpaStatus status =
            core::gpa_sequence(s_ptr + 3 * F * P * b, wb, F, P, scan.zero, options, sc, a_ptr + 3 * F * P * b,
                               r_ptr + 9 * F * b, t_ptr + 3 * F * b, sc_ptr + F * b, m_ptr + 3 * P * b);
        n_ptr[b] = status.n_iter;
        c_ptr[b] = status.converged;
      }
    });
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return io.outputs();
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) { m.impl("gpa", TORCH_BOX(&procrustes::ops::cpu::gpa)); }
