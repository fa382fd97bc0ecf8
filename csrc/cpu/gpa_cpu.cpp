// CPU launcher for gpa: a parallel loop over sequences, each running the whole iteration
// (csrc/core/gpa.h) in one call with scratch memory allocated once per task.
#include <ATen/Parallel.h>
#include <c10/util/Optional.h>
#include <torch/library.h>

#include <atomic>
#include <tuple>
#include <vector>

#include "../core/gpa.h"
#include "tensor_io.h"

namespace procrustes {
namespace cpu {
namespace {

using GpaOutputs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

GpaOutputs gpa_cpu(const at::Tensor& S_in, const c10::optional<at::Tensor>& w_in, double tol, int64_t max_iter,
                   bool scale, bool center, bool init_mean) {
  constexpr const char* op = "gpa";
  check_float_tensor(S_in, op, "S");
  TORCH_CHECK_VALUE(S_in.dim() == 4 && S_in.size(3) == 3, op, ": S must have shape (B, F, P, 3); got ",
                    S_in.sizes());
  TORCH_CHECK_VALUE(max_iter >= 1, op, ": max_iter must be >= 1; got ", max_iter);
  const at::Tensor S = S_in.contiguous();
  const int64_t B = S.size(0), F = S.size(1), P = S.size(2);
  TORCH_CHECK_VALUE(F >= 1 && P >= 1, op, ": S needs at least one frame and one point; got ", S.sizes());
  at::Tensor weights;
  if (w_in.has_value() && w_in->defined()) {
    check_shape(*w_in, {B, F, P}, op, "weights");
    TORCH_CHECK_TYPE(w_in->scalar_type() == S.scalar_type(), op, ": weights must have the dtype of S (",
                     S.scalar_type(), "); got ", w_in->scalar_type());
    weights = w_in->contiguous();
  }
  const auto opts = S.options();
  at::Tensor aligned = at::empty({B, F, P, 3}, opts);
  at::Tensor rotations = at::empty({B, F, 3, 3}, opts);
  at::Tensor translations = at::empty({B, F, 3}, opts);
  at::Tensor scales = at::empty({B, F}, opts);
  at::Tensor mean = at::empty({B, P, 3}, opts);
  at::Tensor n_iter = at::empty({B}, opts.dtype(at::kLong));
  at::Tensor converged = at::empty({B}, opts.dtype(at::kBool));
  core::GpaOptions options;
  options.tol = tol;
  options.max_iter = max_iter;
  options.scale = scale;
  options.center = center;
  options.init_mean = init_mean;
  std::atomic<bool> negative_weight{false};
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), op, [&] {
    const scalar_t* s_ptr = S.data_ptr<scalar_t>();
    const scalar_t* w_ptr = weights.defined() ? weights.data_ptr<scalar_t>() : nullptr;
    scalar_t* a_ptr = aligned.data_ptr<scalar_t>();
    scalar_t* r_ptr = rotations.data_ptr<scalar_t>();
    scalar_t* t_ptr = translations.data_ptr<scalar_t>();
    scalar_t* sc_ptr = scales.data_ptr<scalar_t>();
    scalar_t* m_ptr = mean.data_ptr<scalar_t>();
    int64_t* n_ptr = n_iter.data_ptr<int64_t>();
    bool* c_ptr = converged.data_ptr<bool>();
    // One sequence is tens of microseconds of work: hand them out one by one.
    at::parallel_for(0, B, 1, [&](int64_t begin, int64_t end) {
      std::vector<double> buffer(core::gpa_scratch_doubles(F, P));
      const core::GpaScratch sc = core::gpa_scratch_at(buffer.data(), F, P);
      for (int64_t b = begin; b < end; ++b) {
        const scalar_t* w = w_ptr == nullptr ? nullptr : w_ptr + F * P * b;
        if (w != nullptr) {
          for (int64_t k = 0; k < F * P; ++k)
            if (w[k] < 0) negative_weight.store(true, std::memory_order_relaxed);
        }
        const core::GpaStatus status =
            core::gpa_sequence(s_ptr + 3 * F * P * b, w, F, P, options, sc, a_ptr + 3 * F * P * b,
                               r_ptr + 9 * F * b, t_ptr + 3 * F * b, sc_ptr + F * b, m_ptr + 3 * P * b);
        n_ptr[b] = status.n_iter;
        c_ptr[b] = status.converged;
      }
    });
  });
  TORCH_CHECK_VALUE(!negative_weight.load(), op, ": weights must be non-negative; got a negative weight");
  return {aligned, rotations, translations, scales, mean, n_iter, converged};
}

}  // namespace

TORCH_LIBRARY_IMPL(procrustes, CPU, m) { m.impl("gpa", &gpa_cpu); }

}  // namespace cpu
}  // namespace procrustes
