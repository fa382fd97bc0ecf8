// Exact rescaling by powers of two, so 3x3 problems of any finite magnitude stay inside
// double's range. Multiplying by a power of two changes only the exponent: no rounding, and
// every later operation rounds exactly as it would have at unit scale.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#include "macros.h"

namespace procrustes {
namespace core {

struct ExactScale {
  double down = 1.0;  // x * down is O(1)
  double up = 1.0;    // = 1 / down, exactly
};

// The power of two 2^-e with m * 2^-e in [0.5, 1); the identity for zero, NaN or Inf. e is
// clamped to +-1020 so that both factors are normal doubles: a subnormal m then maps to a
// value near 2^-50 or above, still far from underflow when squared twice.
PROCRUSTES_HD ExactScale exact_scale(double m) {
  ExactScale s;
  if (!(m > 0.0) || !std::isfinite(m)) return s;
#if defined(__CUDA_ARCH__) || defined(__HIP_DEVICE_COMPILE__)
  int e = 0;
  std::frexp(m, &e);
  e = e < -1020 ? -1020 : (e > 1020 ? 1020 : e);
  s.down = std::ldexp(1.0, -e);
  s.up = std::ldexp(1.0, e);
#else
  // The same powers from the exponent bits (frexp and ldexp are library calls on the host):
  // with m clamped to [2^-1021, 2^1019] (e to +-1020), m with its mantissa cleared is 2^(e-1).
  const double c = m < 0x1p-1021 ? 0x1p-1021 : (m > 0x1p1019 ? 0x1p1019 : m);
  uint64_t bits;
  std::memcpy(&bits, &c, sizeof bits);
  const uint64_t up_bits = (bits & (UINT64_C(0x7ff) << 52)) + (UINT64_C(1) << 52);
  const uint64_t down_bits = (UINT64_C(2046) << 52) - up_bits;
  std::memcpy(&s.up, &up_bits, sizeof bits);
  std::memcpy(&s.down, &down_bits, sizeof bits);
#endif
  return s;
}

// std::fmax (a library call on the host) for the values it is used on here: NaN is ignored.
PROCRUSTES_HD double fmax_nan_ignored(double a, double b) { return a != a ? b : (b > a ? b : a); }

PROCRUSTES_HD double max_abs_entry(const Mat3& M) {
  double m = 0.0;
  for (int k = 0; k < 9; ++k) m = fmax_nan_ignored(m, std::fabs(M(k / 3, k % 3)));
  return m;
}

}  // namespace core
}  // namespace procrustes
