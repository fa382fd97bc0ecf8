// Loads and stores between a tensor's storage dtype and the core's double-precision types.
// Written once for both compilers, so the CPU and CUDA launchers cannot drift apart.
#pragma once

#include <cstdint>
#include <limits>

#include "macros.h"

namespace procrustes {
namespace core {

template <typename scalar_t>
PROCRUSTES_HD Mat3 load_mat3(const scalar_t* p) {
  Mat3 A;
  for (int k = 0; k < 9; ++k) A(k / 3, k % 3) = static_cast<double>(p[k]);
  return A;
}

template <typename scalar_t>
PROCRUSTES_HD Vec3 load_vec3(const scalar_t* p) {
  return Vec3(static_cast<double>(p[0]), static_cast<double>(p[1]), static_cast<double>(p[2]));
}

template <typename scalar_t>
PROCRUSTES_HD void store_mat3(const Mat3& A, scalar_t* p) {
  for (int k = 0; k < 9; ++k) p[k] = static_cast<scalar_t>(A(k / 3, k % 3));
}

template <typename scalar_t>
PROCRUSTES_HD void store_vec3(const Vec3& v, scalar_t* p) {
  for (int k = 0; k < 3; ++k) p[k] = static_cast<scalar_t>(v(k));
}

template <typename scalar_t>
PROCRUSTES_HD void fill_nan(scalar_t* p, int64_t n) {
  for (int64_t k = 0; k < n; ++k) p[k] = std::numeric_limits<scalar_t>::quiet_NaN();
}

}  // namespace core
}  // namespace procrustes
