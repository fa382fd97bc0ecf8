// CPU kernel of gpa, for 2-D and 3-D points: sequences handed out one by one, each running the
// whole iteration (csrc/core/gpa.h) in one call, with scratch memory allocated once per task.
#include <vector>

#include "../../core/gpa.h"
#include "../buffers.h"
#include "launch.h"

namespace procrustes {
namespace ops {
namespace cpu {
namespace {

using GpaOutputs = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>;

// One sequence is tens of microseconds of work: hand them out one by one.
template <int D, typename T>
void gpa_batch(const GpaBuffers& io, const core::GpaOptions& options, ErrorFlag& negative_weight) {
  const int64_t B = io.B, F = io.F, P = io.P;
  const T* s_ptr = const_data<T>(io.S);
  const T* w_ptr = const_data<T>(io.w);
  T* a_ptr = mutable_data<T>(io.aligned);
  T* r_ptr = mutable_data<T>(io.rotations);
  T* t_ptr = mutable_data<T>(io.translations);
  T* sc_ptr = mutable_data<T>(io.scales);
  T* m_ptr = mutable_data<T>(io.mean);
  int64_t* n_ptr = mutable_data<int64_t>(io.n_iter);
  bool* c_ptr = mutable_data<bool>(io.converged);
  torch::stable::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
    std::vector<double> buffer(core::gpa_scratch_doubles<D>(F, P));
    const core::GpaScratch sc = core::gpa_scratch_at<D>(buffer.data(), F, P);
    for (int64_t b = begin; b < end; ++b) {
      const T* wb = w_ptr == nullptr ? nullptr : w_ptr + F * P * b;
      const WeightScan scan = scan_weights(wb, F * P);
      if (scan.negative) negative_weight.raise();
      const core::GpaStatus status =
          core::gpa_sequence<D>(s_ptr + D * F * P * b, wb, F, P, scan.zero, options, sc, a_ptr + D * F * P * b,
                                r_ptr + D * D * F * b, t_ptr + D * F * b, sc_ptr + F * b, m_ptr + D * P * b);
      n_ptr[b] = status.n_iter;
      c_ptr[b] = status.converged;
    }
  });
}

GpaOutputs gpa(const Tensor& S_in, const OptionalTensor& w_in, double tol, int64_t max_iter, bool scale, bool center,
               bool init_mean) {
  constexpr const char* op = "gpa";
  const GpaBuffers io = prepare_gpa(op, S_in, w_in, max_iter);
  core::GpaOptions options;
  options.tol = tol;
  options.max_iter = max_iter;
  options.scale = scale;
  options.center = center;
  options.init_mean = init_mean;
  ErrorFlag negative_weight;
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    if (io.D == 2)
      gpa_batch<2, T>(io, options, negative_weight);
    else
      gpa_batch<3, T>(io, options, negative_weight);
  });
  if (negative_weight.get()) fail_negative_weight(op);
  return io.outputs();
}

}  // namespace
}  // namespace cpu
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CPU, m) { m.impl("gpa", TORCH_BOX(&procrustes::ops::cpu::gpa)); }
