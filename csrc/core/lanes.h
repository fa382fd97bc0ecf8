// A CPU-only vector of N doubles, one per interleaved item ("lane"), for the 3x3 Jacobi SVD
// (svd3.h): the same rotation formulas as the scalar code, applied to N matrices at once.
//
// Every operation is the IEEE operation of the scalar code, lane by lane: +, -, *, / and sqrt
// are correctly rounded in both, copysign and the selects are exact bit operations, and
// nothing is contracted into fused multiply-adds (setup.py builds with -ffp-contract=off). So a
// lane's result is bit-identical to the scalar code on that matrix alone, whatever its
// neighbours hold.
//
// Built on GCC/Clang vector extensions: a vector wider than the machine's registers is split
// by the compiler into register-sized pieces (two SSE2 registers for N = 4), which are
// independent instruction chains. Nothing here needs more than the x86-64 baseline (SSE2), so
// a wheel built with it runs on any x86-64; other targets use the compiler's generic lowering.
#pragma once

#if !defined(__CUDACC__) && !defined(__HIPCC__)

#include <cmath>
#include <cstdint>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "macros.h"

namespace procrustes {
namespace core {

// The vector types, one pair per width (gcc does not accept a vector_size that depends on a
// template parameter).
template <int N>
struct LaneTypes;
#define PROCRUSTES_LANE_TYPES(n)                                                 \
  template <>                                                                    \
  struct LaneTypes<n> {                                                          \
    typedef double D __attribute__((vector_size(8 * n)));                        \
    typedef int64_t I __attribute__((vector_size(8 * n))); /* masks: 0 or -1 */ \
  };
PROCRUSTES_LANE_TYPES(2)
PROCRUSTES_LANE_TYPES(4)
PROCRUSTES_LANE_TYPES(8)
PROCRUSTES_LANE_TYPES(16)
#undef PROCRUSTES_LANE_TYPES

template <int N>
struct Lanes {
  typedef typename LaneTypes<N>::D D;
  typedef typename LaneTypes<N>::I I;
  D v;

  PROCRUSTES_HD Lanes() = default;
  PROCRUSTES_HD explicit Lanes(double x) { v = D{} + x; }
  PROCRUSTES_HD static Lanes from(D d) {
    Lanes r;
    r.v = d;
    return r;
  }
  PROCRUSTES_HD double operator[](int l) const { return v[l]; }
  PROCRUSTES_HD void set(int l, double x) { v[l] = x; }
};

template <int N>
PROCRUSTES_HD Lanes<N> operator+(Lanes<N> a, Lanes<N> b) {
  return Lanes<N>::from(a.v + b.v);
}
template <int N>
PROCRUSTES_HD Lanes<N> operator-(Lanes<N> a, Lanes<N> b) {
  return Lanes<N>::from(a.v - b.v);
}
template <int N>
PROCRUSTES_HD Lanes<N> operator*(Lanes<N> a, Lanes<N> b) {
  return Lanes<N>::from(a.v * b.v);
}
template <int N>
PROCRUSTES_HD Lanes<N> operator/(Lanes<N> a, Lanes<N> b) {
  return Lanes<N>::from(a.v / b.v);
}
template <int N>
PROCRUSTES_HD Lanes<N> operator*(double a, Lanes<N> b) {
  return Lanes<N>(a) * b;
}
template <int N>
PROCRUSTES_HD Lanes<N> operator+(double a, Lanes<N> b) {
  return Lanes<N>(a) + b;
}
template <int N>
PROCRUSTES_HD Lanes<N>& operator+=(Lanes<N>& a, Lanes<N> b) {
  a.v += b.v;
  return a;
}

// Per-lane masks: all bits set where the comparison holds.
template <int N>
struct LaneMask {
  typename Lanes<N>::I m;
};
template <int N>
PROCRUSTES_HD LaneMask<N> operator>(Lanes<N> a, Lanes<N> b) {
  return {a.v > b.v};
}
template <int N>
PROCRUSTES_HD LaneMask<N> operator==(Lanes<N> a, Lanes<N> b) {
  return {a.v == b.v};
}
template <int N>
PROCRUSTES_HD LaneMask<N> operator||(LaneMask<N> a, LaneMask<N> b) {
  return {a.m | b.m};
}
template <int N>
PROCRUSTES_HD bool lane_set(LaneMask<N> a, int l) {
  return a.m[l] != 0;
}
template <int N>
PROCRUSTES_HD bool any_lane(LaneMask<N> a) {
  int64_t r = 0;
  for (int l = 0; l < N; ++l) r |= a.m[l];
  return r != 0;
}

// where ? a : b, lane by lane.
template <int N>
PROCRUSTES_HD Lanes<N> select(LaneMask<N> where, Lanes<N> a, Lanes<N> b) {
  typedef typename Lanes<N>::I I;
  typedef typename Lanes<N>::D D;
  return Lanes<N>::from((D)(((I)a.v & where.m) | ((I)b.v & ~where.m)));
}

// Bitwise copysign, as std::copysign.
template <int N>
PROCRUSTES_HD Lanes<N> copysign(Lanes<N> magnitude, Lanes<N> sign) {
  typedef typename Lanes<N>::I I;
  typedef typename Lanes<N>::D D;
  const I sign_bit = (I){} + static_cast<int64_t>(UINT64_C(1) << 63);
  return Lanes<N>::from((D)(((I)magnitude.v & ~sign_bit) | ((I)sign.v & sign_bit)));
}

// 1.0 where x == 0 (either sign), else 0.0: static_cast<double>(x == 0.0).
template <int N>
PROCRUSTES_HD Lanes<N> one_where_zero(Lanes<N> x) {
  return select(x == Lanes<N>(0.0), Lanes<N>(1.0), Lanes<N>(0.0));
}

// Correctly rounded square root (sqrtpd on x86-64, two lanes per instruction).
template <int N>
PROCRUSTES_HD Lanes<N> sqrt(Lanes<N> x) {
  Lanes<N> r;
#if defined(__SSE2__)
  __m128d piece[N / 2];
  __builtin_memcpy(piece, &x.v, sizeof piece);
  for (int k = 0; k < N / 2; ++k) piece[k] = _mm_sqrt_pd(piece[k]);
  __builtin_memcpy(&r.v, piece, sizeof piece);
#else
  for (int l = 0; l < N; ++l) r.v[l] = std::sqrt(x.v[l]);
#endif
  return r;
}

}  // namespace core
}  // namespace procrustes

#endif  // !__CUDACC__
