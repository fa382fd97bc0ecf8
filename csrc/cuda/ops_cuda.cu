// CUDA launchers for every op, in one translation unit to keep the build light. All the math
// is the shared header-only core (csrc/core), the same code the CPU tests exercise:
//   special_procrustes, kabsch, gpa_step (and their backwards): one thread per matrix / item / frame;
//   gpa: one block per sequence, frames and points spread over the block's threads, the whole
//        iteration in one launch, reductions through shared memory (docs/cuda.md).
// No host synchronisation: errors that the CPU raises (negative weights) give NaN items here.
#include <ATen/ATen.h>
#include <ATen/cuda/CUDAContext.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/util/Optional.h>
#include <torch/library.h>

#include <limits>
#include <tuple>

#include "../core/gpa.h"
#include "../core/gpa_step.h"
#include "../core/kabsch.h"
#include "../core/polar3.h"

namespace procrustes {
namespace cuda {
namespace {

using core::Mat3;
using core::Vec3;

constexpr int kThreads = 128;         // per block, for the per-item kernels
constexpr int kGpaThreads = 128;      // per sequence (a power of two: the block reduction halves it)
constexpr int kKabschFactorRows = 7;  // as csrc/cpu/tensor_io.h
constexpr int kStepFactorRows = 6;    // as csrc/cpu/gpa_step_cpu.cpp

int blocks_for(int64_t n) { return static_cast<int>((n + kThreads - 1) / kThreads); }

template <typename T>
__device__ Mat3 load_mat3(const T* p) {
  Mat3 A;
  for (int k = 0; k < 9; ++k) A(k / 3, k % 3) = static_cast<double>(p[k]);
  return A;
}

template <typename T>
__device__ void store_mat3(const Mat3& A, T* p) {
  for (int k = 0; k < 9; ++k) p[k] = static_cast<T>(A(k / 3, k % 3));
}

template <typename T>
__device__ void store_vec3(const Vec3& v, T* p) {
  for (int k = 0; k < 3; ++k) p[k] = static_cast<T>(v(k));
}

template <typename T>
__device__ Vec3 load_vec3(const T* p) {
  return Vec3(static_cast<double>(p[0]), static_cast<double>(p[1]), static_cast<double>(p[2]));
}

template <typename T>
__device__ void fill_nan(T* p, int64_t n) {
  for (int64_t k = 0; k < n; ++k) p[k] = std::numeric_limits<T>::quiet_NaN();
}

void check_cuda(const at::Tensor& t, const char* op, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op, ": ", name,
                   " must be float32 or float64 (the Python API casts half precision); got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.is_cuda(), op, ": ", name, " must be a CUDA tensor for this kernel; got ", t.device());
}

// ---------------------------------------------------------------------------------------------
// special_procrustes
// ---------------------------------------------------------------------------------------------
template <typename T>
__global__ void special_procrustes_kernel(const T* M, T* R, T* factors, int64_t B, bool allow_reflection) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const Mat3 A = load_mat3(M + 9 * b);
  if (!isfinite(A.sum())) {
    fill_nan(R + 9 * b, 9);
    fill_nan(factors + 12 * b, 12);
    return;
  }
  const core::Polar3 polar = core::polar3(A, allow_reflection);
  store_mat3(polar.R, R + 9 * b);
  store_mat3(polar.V, factors + 12 * b);
  store_vec3(polar.sigma_p, factors + 12 * b + 9);
}

template <typename T>
__global__ void special_procrustes_backward_kernel(const T* G, const T* R, const T* factors, T* grad_M, int64_t B) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const T* f = factors + 12 * b;
  store_mat3(core::polar3_vjp(load_mat3(G + 9 * b), load_mat3(R + 9 * b), load_mat3(f), load_vec3(f + 9)),
             grad_M + 9 * b);
}

std::tuple<at::Tensor, at::Tensor> special_procrustes_cuda(const at::Tensor& M_in, bool allow_reflection) {
  check_cuda(M_in, "special_procrustes", "M");
  TORCH_CHECK_VALUE(M_in.dim() == 3 && M_in.size(1) == 3 && M_in.size(2) == 3,
                    "special_procrustes: M must have shape (B, 3, 3); got ", M_in.sizes());
  const c10::cuda::CUDAGuard guard(M_in.device());
  const at::Tensor M = M_in.contiguous();
  const int64_t B = M.size(0);
  at::Tensor R = at::empty({B, 3, 3}, M.options());
  at::Tensor factors = at::empty({B, 4, 3}, M.options());
  if (B == 0) return {R, factors};
  AT_DISPATCH_FLOATING_TYPES(M.scalar_type(), "special_procrustes", [&] {
    special_procrustes_kernel<scalar_t><<<blocks_for(B), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        M.data_ptr<scalar_t>(), R.data_ptr<scalar_t>(), factors.data_ptr<scalar_t>(), B, allow_reflection);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {R, factors};
}

at::Tensor special_procrustes_backward_cuda(const at::Tensor& grad_R, const at::Tensor& M, const at::Tensor& R_in,
                                            const at::Tensor& factors_in, bool /*allow_reflection*/) {
  check_cuda(R_in, "special_procrustes_backward", "R");
  const c10::cuda::CUDAGuard guard(R_in.device());
  const at::Tensor R = R_in.contiguous(), factors = factors_in.contiguous();
  const at::Tensor G = grad_R.to(R.scalar_type()).contiguous();
  const int64_t B = R.size(0);
  at::Tensor grad_M = at::empty({B, 3, 3}, R.options());
  if (B == 0) return grad_M;
  AT_DISPATCH_FLOATING_TYPES(R.scalar_type(), "special_procrustes_backward", [&] {
    special_procrustes_backward_kernel<scalar_t><<<blocks_for(B), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        G.data_ptr<scalar_t>(), R.data_ptr<scalar_t>(), factors.data_ptr<scalar_t>(), grad_M.data_ptr<scalar_t>(), B);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return grad_M;
}

// ---------------------------------------------------------------------------------------------
// kabsch
// ---------------------------------------------------------------------------------------------
template <typename T>
__global__ void kabsch_kernel(const T* X, const T* Y, const T* w, int64_t B, int64_t P, bool scale,
                              bool allow_reflection, T* R, T* t, T* s, T* factors) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const core::KabschMoments m = core::kabsch_moments(X + 3 * P * b, Y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P);
  T* f = factors + 3 * kKabschFactorRows * b;
  if (!m.finite || m.negative_weight) {
    fill_nan(R + 9 * b, 9);
    fill_nan(t + 3 * b, 3);
    fill_nan(s + b, 1);
    fill_nan(f, 3 * kKabschFactorRows);
    return;
  }
  const core::KabschSolution sol = core::kabsch_solve(m, scale, allow_reflection);
  store_mat3(sol.polar.R, R + 9 * b);
  store_vec3(sol.t, t + 3 * b);
  s[b] = static_cast<T>(sol.s);
  store_mat3(sol.polar.V, f);
  store_vec3(sol.polar.sigma_p, f + 9);
  store_vec3(m.x_mean, f + 12);
  store_vec3(m.y_mean, f + 15);
  f[18] = static_cast<T>(m.weight_sum), f[19] = static_cast<T>(m.x_var), f[20] = T(0);
}

template <typename T>
__global__ void kabsch_backward_kernel(const T* gR, const T* gt, const T* gs, const T* X, const T* Y, const T* w,
                                       const T* R, const T* s, const T* factors, int64_t B, int64_t P, bool scale,
                                       T* gX, T* gY, T* gw) {
  const int64_t b = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (b >= B) return;
  const T* f = factors + 3 * kKabschFactorRows * b;
  core::KabschStats stats;
  stats.x_mean = load_vec3(f + 12);
  stats.y_mean = load_vec3(f + 15);
  stats.weight_sum = static_cast<double>(f[18]);
  stats.x_var = static_cast<double>(f[19]);
  core::kabsch_backward_item(X + 3 * P * b, Y + 3 * P * b, w == nullptr ? nullptr : w + P * b, P,
                             load_mat3(gR + 9 * b), load_vec3(gt + 3 * b), static_cast<double>(gs[b]),
                             load_mat3(R + 9 * b), static_cast<double>(s[b]), load_mat3(f), load_vec3(f + 9), stats,
                             scale, gX + 3 * P * b, gY + 3 * P * b, gw == nullptr ? nullptr : gw + P * b);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> kabsch_cuda(const at::Tensor& X_in, const at::Tensor& Y_in,
                                                                       const c10::optional<at::Tensor>& w_in,
                                                                       bool scale, bool allow_reflection) {
  check_cuda(X_in, "kabsch", "X");
  check_cuda(Y_in, "kabsch", "Y");
  TORCH_CHECK_VALUE(X_in.dim() == 3 && X_in.size(2) == 3 && Y_in.sizes() == X_in.sizes(),
                    "kabsch: X and Y must have the same shape (B, P, 3); got ", X_in.sizes(), " and ", Y_in.sizes());
  const c10::cuda::CUDAGuard guard(X_in.device());
  const at::Tensor X = X_in.contiguous(), Y = Y_in.to(X.scalar_type()).contiguous();
  const bool weighted = w_in.has_value() && w_in->defined();
  const at::Tensor w = weighted ? w_in->to(X.scalar_type()).contiguous() : at::Tensor();
  const int64_t B = X.size(0), P = X.size(1);
  const auto opts = X.options();
  at::Tensor R = at::empty({B, 3, 3}, opts), t = at::empty({B, 3}, opts), s = at::empty({B}, opts);
  at::Tensor factors = at::empty({B, kKabschFactorRows, 3}, opts);
  if (B == 0) return {R, t, s, factors};
  AT_DISPATCH_FLOATING_TYPES(X.scalar_type(), "kabsch", [&] {
    kabsch_kernel<scalar_t><<<blocks_for(B), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        X.data_ptr<scalar_t>(), Y.data_ptr<scalar_t>(), weighted ? w.data_ptr<scalar_t>() : nullptr, B, P, scale,
        allow_reflection, R.data_ptr<scalar_t>(), t.data_ptr<scalar_t>(), s.data_ptr<scalar_t>(),
        factors.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {R, t, s, factors};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> kabsch_backward_cuda(
    const at::Tensor& grad_R, const at::Tensor& grad_t, const at::Tensor& grad_s, const at::Tensor& X_in,
    const at::Tensor& Y_in, const c10::optional<at::Tensor>& w_in, const at::Tensor& R_in, const at::Tensor& s_in,
    const at::Tensor& factors_in, bool scale, bool /*allow_reflection*/) {
  check_cuda(X_in, "kabsch_backward", "X");
  const c10::cuda::CUDAGuard guard(X_in.device());
  const auto dtype = X_in.scalar_type();
  const at::Tensor X = X_in.contiguous(), Y = Y_in.to(dtype).contiguous();
  const bool weighted = w_in.has_value() && w_in->defined();
  const at::Tensor w = weighted ? w_in->to(dtype).contiguous() : at::Tensor();
  const at::Tensor gR = grad_R.to(dtype).contiguous(), gt = grad_t.to(dtype).contiguous(),
                   gs = grad_s.to(dtype).contiguous(), R = R_in.to(dtype).contiguous(), s = s_in.to(dtype).contiguous(),
                   factors = factors_in.to(dtype).contiguous();
  const int64_t B = X.size(0), P = X.size(1);
  at::Tensor gX = at::empty_like(X), gY = at::empty_like(Y);
  at::Tensor gw = weighted ? at::empty_like(w) : at::empty({0}, X.options());
  if (B == 0) return {gX, gY, gw};
  AT_DISPATCH_FLOATING_TYPES(dtype, "kabsch_backward", [&] {
    kabsch_backward_kernel<scalar_t><<<blocks_for(B), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        gR.data_ptr<scalar_t>(), gt.data_ptr<scalar_t>(), gs.data_ptr<scalar_t>(), X.data_ptr<scalar_t>(),
        Y.data_ptr<scalar_t>(), weighted ? w.data_ptr<scalar_t>() : nullptr, R.data_ptr<scalar_t>(),
        s.data_ptr<scalar_t>(), factors.data_ptr<scalar_t>(), B, P, scale, gX.data_ptr<scalar_t>(),
        gY.data_ptr<scalar_t>(), weighted ? gw.data_ptr<scalar_t>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {gX, gY, gw};
}

// ---------------------------------------------------------------------------------------------
// gpa: one block per sequence
// ---------------------------------------------------------------------------------------------
// Sum over the block, returned to every thread. `buffer` holds blockDim.x doubles.
__device__ double block_sum(double v, double* buffer) {
  buffer[threadIdx.x] = v;
  __syncthreads();
  for (int stride = blockDim.x / 2; stride > 0; stride >>= 1) {
    if (threadIdx.x < stride) buffer[threadIdx.x] += buffer[threadIdx.x + stride];
    __syncthreads();
  }
  const double total = buffer[0];
  __syncthreads();
  return total;
}

template <typename T>
__device__ void gpa_fit_frames_block(const T* w, const core::GpaScratch& sc, int64_t F, int64_t P, bool scale,
                                     double* buffer) {
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x)
    core::gpa_store_fit(core::polar3(core::gpa_frame_covariance(w, P, i, sc), false), scale, i, sc);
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

template <typename T>
__global__ void gpa_kernel(const T* S, const T* w, int64_t F, int64_t P, core::GpaOptions opt, double* scratch,
                           T* aligned, T* rotations, T* translations, T* scales, T* mean, int64_t* n_iter,
                           bool* converged) {
  __shared__ double buffer[kGpaThreads];
  const int64_t b = blockIdx.x;
  const T* Sb = S + 3 * F * P * b;
  const T* wb = w == nullptr ? nullptr : w + F * P * b;
  T* ab = aligned + 3 * F * P * b;
  T* rb = rotations + 9 * F * b;
  T* tb = translations + 3 * F * b;
  T* sb = scales + F * b;
  T* mb = mean + 3 * P * b;
  core::GpaScratch sc = core::gpa_scratch_at(scratch + core::gpa_scratch_doubles(F, P) * b, F, P);

  double local = 0.0;
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x) local += core::gpa_centre_frame(Sb, wb, P, opt.center, i, sc);
  bool bad_weight = false;
  if (wb != nullptr)
    for (int64_t k = threadIdx.x; k < F * P; k += blockDim.x) bad_weight = bad_weight || wb[k] < T(0);
  const double total = block_sum(local + (bad_weight ? std::numeric_limits<double>::quiet_NaN() : 0.0), buffer);
  if (!isfinite(total)) {  // block-uniform: every thread leaves here together
    if (threadIdx.x == 0) {
      core::gpa_fill_nan(F, P, ab, rb, tb, sb, mb);
      n_iter[b] = 0;
      converged[b] = false;
    }
    return;
  }
  for (int64_t p = threadIdx.x; p < P; p += blockDim.x) core::gpa_init_point(wb, F, P, opt.init_mean, p, sc);
  __syncthreads();

  int64_t iterations = 0;
  bool done = false;
  for (int64_t it = 1; it <= opt.max_iter; ++it) {
    gpa_fit_frames_block(wb, sc, F, P, opt.scale, buffer);
    double change = 0.0, seen = 0.0;
    for (int64_t p = threadIdx.x; p < P; p += blockDim.x) {
      const double d = core::gpa_update_point(wb, F, P, p, sc);
      if (d >= 0.0) change += d, seen += 1.0;
    }
    change = block_sum(change, buffer);
    seen = block_sum(seen, buffer);
    double* tmp = sc.M;  // every thread swaps its own copy of the pointers
    sc.M = sc.M_next;
    sc.M_next = tmp;
    iterations = it;
    if ((seen > 0.0 ? change / (3.0 * seen) : 0.0) < opt.tol) {
      done = true;
      break;
    }
  }
  gpa_fit_frames_block(wb, sc, F, P, opt.scale, buffer);  // the last fit against the final mean
  const Mat3 Q = core::load_rotation(sc.R).transpose();
  for (int64_t i = threadIdx.x; i < F; i += blockDim.x) core::gpa_write_frame(Q, P, i, sc, ab, rb, tb, sb);
  for (int64_t p = threadIdx.x; p < P; p += blockDim.x) core::gpa_write_point(Q, sc.M, p, mb);
  if (threadIdx.x == 0) {
    n_iter[b] = iterations;
    converged[b] = done;
  }
}

using GpaOutputs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

GpaOutputs gpa_cuda(const at::Tensor& S_in, const c10::optional<at::Tensor>& w_in, double tol, int64_t max_iter,
                    bool scale, bool center, bool init_mean) {
  check_cuda(S_in, "gpa", "S");
  TORCH_CHECK_VALUE(S_in.dim() == 4 && S_in.size(3) == 3, "gpa: S must have shape (B, F, P, 3); got ", S_in.sizes());
  TORCH_CHECK_VALUE(max_iter >= 1, "gpa: max_iter must be >= 1; got ", max_iter);
  const c10::cuda::CUDAGuard guard(S_in.device());
  const at::Tensor S = S_in.contiguous();
  const bool weighted = w_in.has_value() && w_in->defined();
  const at::Tensor w = weighted ? w_in->to(S.scalar_type()).contiguous() : at::Tensor();
  const int64_t B = S.size(0), F = S.size(1), P = S.size(2);
  const auto opts = S.options();
  at::Tensor aligned = at::empty({B, F, P, 3}, opts), rotations = at::empty({B, F, 3, 3}, opts);
  at::Tensor translations = at::empty({B, F, 3}, opts), scales = at::empty({B, F}, opts), mean = at::empty({B, P, 3}, opts);
  at::Tensor n_iter = at::empty({B}, opts.dtype(at::kLong)), converged = at::empty({B}, opts.dtype(at::kBool));
  if (B == 0) return {aligned, rotations, translations, scales, mean, n_iter, converged};
  at::Tensor scratch = at::empty({B, core::gpa_scratch_doubles(F, P)}, opts.dtype(at::kDouble));
  core::GpaOptions options;
  options.tol = tol, options.max_iter = max_iter, options.scale = scale, options.center = center;
  options.init_mean = init_mean;
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), "gpa", [&] {
    gpa_kernel<scalar_t><<<static_cast<unsigned>(B), kGpaThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        S.data_ptr<scalar_t>(), weighted ? w.data_ptr<scalar_t>() : nullptr, F, P, options,
        scratch.data_ptr<double>(), aligned.data_ptr<scalar_t>(), rotations.data_ptr<scalar_t>(),
        translations.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(), mean.data_ptr<scalar_t>(),
        n_iter.data_ptr<int64_t>(), converged.data_ptr<bool>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {aligned, rotations, translations, scales, mean, n_iter, converged};
}

// ---------------------------------------------------------------------------------------------
// gpa_step: one thread per frame
// ---------------------------------------------------------------------------------------------
template <typename T>
__global__ void gpa_step_kernel(const T* S, const T* w, const T* mean, int64_t N, int64_t F, int64_t P, T* aligned,
                                T* R, T* t, T* factors) {
  const int64_t n = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n >= N) return;
  Vec3 c;
  double W;
  const Mat3 C = core::gpa_step_covariance(S + 3 * P * n, w == nullptr ? nullptr : w + P * n, mean + 3 * P * (n / F), P,
                                           c, W);
  T* f = factors + 3 * kStepFactorRows * n;
  if (!isfinite(C.sum() + c.sum() + W)) {
    fill_nan(R + 9 * n, 9);
    fill_nan(aligned + 3 * P * n, 3 * P);
    fill_nan(t + 3 * n, 3);
    fill_nan(f, 3 * kStepFactorRows);
    return;
  }
  const core::Polar3 polar = core::polar3(C, false);
  store_mat3(polar.R, R + 9 * n);
  core::gpa_step_write(S + 3 * P * n, c, polar.R, P, aligned + 3 * P * n, t + 3 * n);
  store_mat3(polar.V, f);
  store_vec3(polar.sigma_p, f + 9);
  store_vec3(c, f + 12);
  f[15] = static_cast<T>(W), f[16] = T(0), f[17] = T(0);
}

template <typename T>
__global__ void gpa_step_backward_kernel(const T* ga, const T* gR, const T* gt, const T* S, const T* w, const T* mean,
                                         const T* R, const T* factors, int64_t N, int64_t F, int64_t P, T* gS, T* gw) {
  const int64_t n = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (n >= N) return;
  const T* f = factors + 3 * kStepFactorRows * n;
  core::gpa_step_backward_frame(S + 3 * P * n, w == nullptr ? nullptr : w + P * n, mean + 3 * P * (n / F), P,
                                ga + 3 * P * n, load_mat3(gR + 9 * n), load_vec3(gt + 3 * n), load_mat3(R + 9 * n),
                                load_mat3(f), load_vec3(f + 9), load_vec3(f + 12), static_cast<double>(f[15]),
                                gS + 3 * P * n, gw == nullptr ? nullptr : gw + P * n);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> gpa_step_cuda(const at::Tensor& S_in,
                                                                         const c10::optional<at::Tensor>& w_in,
                                                                         const at::Tensor& mean_in) {
  check_cuda(S_in, "gpa_step", "S");
  const c10::cuda::CUDAGuard guard(S_in.device());
  const at::Tensor S = S_in.contiguous(), mean = mean_in.to(S.scalar_type()).contiguous();
  const bool weighted = w_in.has_value() && w_in->defined();
  const at::Tensor w = weighted ? w_in->to(S.scalar_type()).contiguous() : at::Tensor();
  const int64_t B = S.size(0), F = S.size(1), P = S.size(2), N = B * F;
  const auto opts = S.options();
  at::Tensor aligned = at::empty({B, F, P, 3}, opts), R = at::empty({B, F, 3, 3}, opts), t = at::empty({B, F, 3}, opts);
  at::Tensor factors = at::empty({B, F, kStepFactorRows, 3}, opts);
  if (N == 0) return {aligned, R, t, factors};
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), "gpa_step", [&] {
    gpa_step_kernel<scalar_t><<<blocks_for(N), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        S.data_ptr<scalar_t>(), weighted ? w.data_ptr<scalar_t>() : nullptr, mean.data_ptr<scalar_t>(), N, F, P,
        aligned.data_ptr<scalar_t>(), R.data_ptr<scalar_t>(), t.data_ptr<scalar_t>(), factors.data_ptr<scalar_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {aligned, R, t, factors};
}

std::tuple<at::Tensor, at::Tensor> gpa_step_backward_cuda(const at::Tensor& grad_aligned, const at::Tensor& grad_R,
                                                          const at::Tensor& grad_t, const at::Tensor& S_in,
                                                          const c10::optional<at::Tensor>& w_in,
                                                          const at::Tensor& mean_in, const at::Tensor& R_in,
                                                          const at::Tensor& factors_in) {
  check_cuda(S_in, "gpa_step_backward", "S");
  const c10::cuda::CUDAGuard guard(S_in.device());
  const auto dtype = S_in.scalar_type();
  const at::Tensor S = S_in.contiguous(), mean = mean_in.to(dtype).contiguous();
  const bool weighted = w_in.has_value() && w_in->defined();
  const at::Tensor w = weighted ? w_in->to(dtype).contiguous() : at::Tensor();
  const at::Tensor ga = grad_aligned.to(dtype).contiguous(), gR = grad_R.to(dtype).contiguous(),
                   gt = grad_t.to(dtype).contiguous(), R = R_in.to(dtype).contiguous(),
                   factors = factors_in.to(dtype).contiguous();
  const int64_t B = S.size(0), F = S.size(1), P = S.size(2), N = B * F;
  at::Tensor gS = at::empty_like(S);
  at::Tensor gw = weighted ? at::empty_like(w) : at::empty({0}, S.options());
  if (N == 0) return {gS, gw};
  AT_DISPATCH_FLOATING_TYPES(dtype, "gpa_step_backward", [&] {
    gpa_step_backward_kernel<scalar_t><<<blocks_for(N), kThreads, 0, at::cuda::getCurrentCUDAStream()>>>(
        ga.data_ptr<scalar_t>(), gR.data_ptr<scalar_t>(), gt.data_ptr<scalar_t>(), S.data_ptr<scalar_t>(),
        weighted ? w.data_ptr<scalar_t>() : nullptr, mean.data_ptr<scalar_t>(), R.data_ptr<scalar_t>(),
        factors.data_ptr<scalar_t>(), N, F, P, gS.data_ptr<scalar_t>(), weighted ? gw.data_ptr<scalar_t>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {gS, gw};
}

}  // namespace

TORCH_LIBRARY_IMPL(procrustes, CUDA, m) {
  m.impl("special_procrustes", &special_procrustes_cuda);
  m.impl("special_procrustes_backward", &special_procrustes_backward_cuda);
  m.impl("kabsch", &kabsch_cuda);
  m.impl("kabsch_backward", &kabsch_backward_cuda);
  m.impl("gpa", &gpa_cuda);
  m.impl("gpa_step", &gpa_step_cuda);
  m.impl("gpa_step_backward", &gpa_step_backward_cuda);
}

}  // namespace cuda
}  // namespace procrustes
