// CUDA kernel of gpa, for 2-D and 3-D points: one block per sequence, frames and points spread over the block's
// threads, the whole iteration in one launch, reductions through shared memory
// (docs/cuda.md). The per-frame and per-point math is csrc/core/gpa.h, as on the CPU.
#include <limits>

#include "../../core/gpa.h"
#include "launch.cuh"

namespace procrustes {
namespace ops {
namespace cuda {
namespace {

constexpr int kGpaThreads = 128;  // per sequence (a power of two: the block reduction halves it)

template <int D, typename T>
__device__ void gpa_fit_frames_block(const T* w, const core::GpaScratch& sc, int64_t F, int64_t P, bool scale,
                                     double* buffer) {
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x)
    core::gpa_fit_frame<D>(w, P, scale, i, sc);
  __syncthreads();
  if (scale) {
    double local_before = 0.0, local_after = 0.0;
    for (int64_t i = threadIdx.x; i < F; i += blockDim.x) {
      local_before += sc.norm2[i];
      local_after += sc.s[i] * sc.s[i] * sc.norm2[i];
    }
    const double before = block_sum(local_before, buffer);
    const double after = block_sum(local_after, buffer);
    const double k = core::gower_factor(before, after);
    for (int64_t i = threadIdx.x; i < F; i += blockDim.x) sc.s[i] *= k;
    __syncthreads();
  }
}

template <int D, typename T>
__global__ void gpa_kernel(const T* S, const T* w, int64_t F, int64_t P, core::GpaOptions opt, double* scratch,
                           T* aligned, T* rotations, T* translations, T* scales, T* mean, int64_t* n_iter,
                           bool* converged, int* negative_weight) {
  __shared__ double buffer[kGpaThreads];
  const int64_t b = blockIdx.x;
  const T* Sb = S + D * F * P * b;
  const T* wb = w == nullptr ? nullptr : w + F * P * b;
  T* ab = aligned + D * F * P * b;
  T* rb = rotations + D * D * F * b;
  T* tb = translations + D * F * b;
  T* sb = scales + F * b;
  T* mb = mean + D * P * b;
  core::GpaScratch sc = core::gpa_scratch_at<D>(scratch + core::gpa_scratch_doubles<D>(F, P) * b, F, P);

  bool bad_weight = false, zero_weight = false;
  if (wb != nullptr)
    for (int64_t k = threadIdx.x; k < F * P; k += blockDim.x) {
      bad_weight = bad_weight || wb[k] < T(0);
      zero_weight = zero_weight || wb[k] == T(0);
    }
  if (bad_weight) atomicOr(negative_weight, 1);
  // Block-uniform: the sequence holds a zero weight, so its input passes mask (csrc/core/gpa.h).
  const bool masks = __syncthreads_or(zero_weight) != 0;
  double local = 0.0, local_largest = 0.0;
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x) {
    local += masks ? core::gpa_frame_centroid<D, true>(Sb, wb, P, opt.center, i, sc)
                   : core::gpa_frame_centroid<D, false>(Sb, wb, P, opt.center, i, sc);
    local_largest = fmax(local_largest, sc.norm2[i]);
  }
  // One exact power of two for the whole sequence (csrc/core/gpa.h), then the centring pass.
  const core::ExactScale unit = core::exact_scale(block_max(local_largest, buffer));
  double local_norm2 = 0.0;
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x)
    local_norm2 += masks ? core::gpa_centre_frame<D, true>(Sb, wb, P, unit.down, i, sc)
                         : core::gpa_centre_frame<D, false>(Sb, wb, P, unit.down, i, sc);
  const double total =
      block_sum(local + local_norm2 + (bad_weight ? std::numeric_limits<double>::quiet_NaN() : 0.0), buffer);
  if (!isfinite(total)) {  // block-uniform: every thread leaves here together
    if (threadIdx.x == 0) {
      core::gpa_fill_nan<D>(F, P, ab, rb, tb, sb, mb);
      n_iter[b] = 0;
      converged[b] = false;
    }
    return;
  }
  const double sum_norm2 = block_sum(local_norm2, buffer);
  double local_weights = 0.0;
  for (int64_t p = threadIdx.x; p < P; p += blockDim.x)
    local_weights += core::gpa_init_point<D>(wb, F, P, opt.init_mean, p, sc);
  const double threshold = core::gpa_threshold<D>(opt.tol, sum_norm2, block_sum(local_weights, buffer));

  int64_t iterations = 0;
  bool done = false;
  for (int64_t it = 1; it <= opt.max_iter; ++it) {
    gpa_fit_frames_block<D>(wb, sc, F, P, opt.scale, buffer);
    double change = 0.0, seen = 0.0;
    for (int64_t p = threadIdx.x; p < P; p += blockDim.x) {
      const double d = core::gpa_update_point<D>(wb, F, P, p, sc);
      if (d >= 0.0) change += d, seen += 1.0;
    }
    change = block_sum(change, buffer);
    seen = block_sum(seen, buffer);
    double* tmp = sc.M;  // every thread swaps its own copy of the pointers
    sc.M = sc.M_next;
    sc.M_next = tmp;
    iterations = it;
    if (core::gpa_stop(core::gpa_mean_change<D>(change, seen), opt.tol, threshold)) {
      done = true;
      break;
    }
  }
  gpa_fit_frames_block<D>(wb, sc, F, P, opt.scale, buffer);  // the last fit against the final mean
  const core::SmallMat<D> R1 = core::load_rotation<D>(sc.R);
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x) core::gpa_write_frame<D>(R1, Sb, P, i, sc, ab, rb, tb, sb);
  for (int64_t p = threadIdx.x; p < P; p += blockDim.x) core::gpa_write_point<D>(R1, sc.M, unit.up, p, mb);
  if (threadIdx.x == 0) {
    n_iter[b] = iterations;
    converged[b] = done;
  }
}

using GpaOutputs = std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor>;

GpaOutputs gpa(const Tensor& S_in, const OptionalTensor& w_in, double tol, int64_t max_iter, bool scale, bool center,
               bool init_mean) {
  constexpr const char* op = "gpa";
  const DeviceScope scope(S_in);
  const GpaBuffers io = prepare_gpa(op, S_in, w_in, max_iter);
  const int64_t B = io.B, F = io.F, P = io.P;
  if (B == 0) return io.outputs();
  const int64_t scratch_doubles = io.D == 2 ? core::gpa_scratch_doubles<2>(F, P) : core::gpa_scratch_doubles<3>(F, P);
  Tensor scratch = empty_like_device(io.S, {B, scratch_doubles}, ScalarType::Double);
  core::GpaOptions options;
  options.tol = tol, options.max_iter = max_iter, options.scale = scale, options.center = center;
  options.init_mean = init_mean;
  const NegativeWeightFlag negative_weight(io.S, has_value(io.w));
  dispatch_floating(io.S.scalar_type(), op, [&](auto tag) {
    using T = decltype(tag);
    auto kernel = io.D == 2 ? gpa_kernel<2, T> : gpa_kernel<3, T>;
    kernel<<<static_cast<unsigned>(B), kGpaThreads, 0, current_stream(io.S)>>>(
        const_data<T>(io.S), const_data<T>(io.w), F, P, options, mutable_data<double>(scratch),
        mutable_data<T>(io.aligned), mutable_data<T>(io.rotations), mutable_data<T>(io.translations),
        mutable_data<T>(io.scales), mutable_data<T>(io.mean), mutable_data<int64_t>(io.n_iter),
        mutable_data<bool>(io.converged), negative_weight.device_ptr());
  });
  check_launch(op);
  negative_weight.raise_if_set(op);
  return io.outputs();
}

}  // namespace
}  // namespace cuda
}  // namespace ops
}  // namespace procrustes

STABLE_TORCH_LIBRARY_IMPL(procrustes, CUDA, m) { m.impl("gpa", TORCH_BOX(&procrustes::ops::cuda::gpa)); }
