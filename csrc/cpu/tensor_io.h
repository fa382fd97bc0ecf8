// Small helpers shared by the CPU launchers: argument checks and 3x3 loads/stores.
#pragma once

#include <ATen/ATen.h>

#include <limits>

#include "../core/kabsch.h"
#include "../core/macros.h"

namespace procrustes {
namespace cpu {

using core::Mat3;
using core::Vec3;

inline void check_float_tensor(const at::Tensor& t, const char* op, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op, ": ", name,
                   " must be float32 or float64 (the Python API casts half precision); got ",
                   t.scalar_type());
  TORCH_CHECK_VALUE(t.device().is_cpu(), op, ": ", name, " must be a CPU tensor for this kernel; got ",
                    t.device());
}

inline void check_shape(const at::Tensor& t, at::IntArrayRef expected, const char* op, const char* name) {
  TORCH_CHECK_VALUE(t.sizes() == expected, op, ": ", name, " must have shape ", expected, "; got ",
                    t.sizes());
}

template <typename scalar_t>
inline Mat3 load_mat3(const scalar_t* p) {
  Mat3 A;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) A(i, j) = static_cast<double>(p[3 * i + j]);
  return A;
}

template <typename scalar_t>
inline void store_mat3(const Mat3& A, scalar_t* p) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p[3 * i + j] = static_cast<scalar_t>(A(i, j));
}

template <typename scalar_t>
inline void store_vec3(const Vec3& v, scalar_t* p) {
  for (int i = 0; i < 3; ++i) p[i] = static_cast<scalar_t>(v(i));
}

template <typename scalar_t>
inline void fill_nan(scalar_t* p, int64_t n) {
  for (int64_t i = 0; i < n; ++i) p[i] = std::numeric_limits<scalar_t>::quiet_NaN();
}

// Factors layout (B, 4, 3): rows 0..2 are V, row 3 is sigma'.
template <typename scalar_t>
inline void store_factors(const Mat3& V, const Vec3& sigma_p, scalar_t* p) {
  store_mat3(V, p);
  store_vec3(sigma_p, p + 9);
}

template <typename scalar_t>
inline void load_factors(const scalar_t* p, Mat3& V, Vec3& sigma_p) {
  V = load_mat3(p);
  sigma_p = Vec3(static_cast<double>(p[9]), static_cast<double>(p[10]), static_cast<double>(p[11]));
}

// kabsch's factors (B, 7, 3): rows 0..3 as above, then xbar, ybar and (W, var(X), 0), so the
// backward needs a single pass over the points.
constexpr int64_t kKabschFactorRows = 7;

template <typename scalar_t>
inline void store_kabsch_factors(const Mat3& V, const Vec3& sigma_p, const core::KabschStats& st, scalar_t* p) {
  store_factors(V, sigma_p, p);
  store_vec3(st.x_mean, p + 12);
  store_vec3(st.y_mean, p + 15);
  p[18] = static_cast<scalar_t>(st.weight_sum);
  p[19] = static_cast<scalar_t>(st.x_var);
  p[20] = static_cast<scalar_t>(0);
}

template <typename scalar_t>
inline void load_kabsch_factors(const scalar_t* p, Mat3& V, Vec3& sigma_p, core::KabschStats& st) {
  load_factors(p, V, sigma_p);
  st.x_mean = Vec3(static_cast<double>(p[12]), static_cast<double>(p[13]), static_cast<double>(p[14]));
  st.y_mean = Vec3(static_cast<double>(p[15]), static_cast<double>(p[16]), static_cast<double>(p[17]));
  st.weight_sum = static_cast<double>(p[18]);
  st.x_var = static_cast<double>(p[19]);
}

// Items per task: one item costs a few hundred ns, so this amortises the scheduling.
constexpr int64_t kItemsPerTask = 256;

// Items whose SVDs are interleaved on one core (see csrc/core/svd3.h).
constexpr int kLanes = 4;

}  // namespace cpu
}  // namespace procrustes
