// Exact rescaling by powers of two, so 3x3 problems of any finite magnitude stay inside
// double's range. Multiplying by a power of two changes only the exponent: no rounding, and
// every later operation rounds exactly as it would have at unit scale.
#pragma once

#include <cmath>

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
  int e = 0;
  std::frexp(m, &e);
  e = e < -1020 ? -1020 : (e > 1020 ? 1020 : e);
  s.down = std::ldexp(1.0, -e);
  s.up = std::ldexp(1.0, e);
  return s;
}

PROCRUSTES_HD double max_abs_entry(const Mat3& M) {
  double m = 0.0;
  for (int k = 0; k < 9; ++k) m = std::fmax(m, std::fabs(M(k / 3, k % 3)));
  return m;
}

}  // namespace core
}  // namespace procrustes
