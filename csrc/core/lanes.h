// A CPU-only vector of N doubles, one per interleaved item ("lane"), for the 3x3 Jacobi SVD
// (svd3.h): the same formulas as the scalar code, applied to N matrices at once.
//
// Every operation is the IEEE operation of the scalar code, lane by lane: +, -, *, / and sqrt
// are correctly rounded in both, copysign, negation and the selects are exact bit operations,
// and nothing is contracted into fused multiply-adds (setup.py builds with -ffp-contract=off).
// So a lane's result is bit-identical to the scalar code on that matrix alone, whatever its
// neighbours hold, and whichever instruction set ran it.
//
// Storage: N / W pieces of W doubles, each a GCC/Clang vector of a native register width.
// Every operation loops over the pieces, which are independent instruction chains. Pieces,
// not one wide vector: gcc lowers a comparison or select on a vector wider than the target's
// registers to scalar code.
//   W = 2: one SSE2 register, the x86-64 baseline (the library is built for it, so it runs on
//          any x86-64); other targets lower 16-byte vectors to their own SIMD or to scalars.
//   W = 4: one AVX register. Used only in csrc/ops/cpu/polar3_avx2.cpp, compiled for AVX2 and
//          called only after a run-time CPU check (polar3.h), never in baseline code.
#pragma once

#if !defined(__CUDACC__) && !defined(__HIPCC__)

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <utility>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "macros.h"

namespace procrustes {
namespace core {

// The native vector types (gcc does not accept a vector_size that depends on a template
// parameter, hence one specialisation per width).
template <int W>
struct LanePiece;
// I, the type of a comparison of two D (0 or -1 per lane), is a vector of 64-bit integers.
template <>
struct LanePiece<2> {
  typedef double D __attribute__((vector_size(16)));
  typedef decltype(D{} < D{}) I;
};

template <>
struct LanePiece<4> {
  typedef double D __attribute__((vector_size(32)));
  typedef decltype(D{} < D{}) I;
};

// Runs the statement for k = 0, 1, ..., count - 1 with k a constant: the pieces are then
// separate values that gcc keeps in registers (scalar replacement gives up on an array indexed
// by a loop variable and copies the whole aggregate through memory instead).
#define PROCRUSTES_EACH_PIECE(count, k, ...)           \
  do {                                                  \
    if constexpr ((count) > 0) {                        \
      constexpr int k = 0;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 1) {                        \
      constexpr int k = 1;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 2) {                        \
      constexpr int k = 2;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 3) {                        \
      constexpr int k = 3;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 4) {                        \
      constexpr int k = 4;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 5) {                        \
      constexpr int k = 5;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 6) {                        \
      constexpr int k = 6;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    if constexpr ((count) > 7) {                        \
      constexpr int k = 7;                              \
      __VA_ARGS__;                                      \
    }                                                   \
    static_assert((count) <= 8, "at most 8 pieces");    \
  } while (0)

template <int N, int W = 2>
struct Lanes {
  static_assert(N % W == 0, "N must be a multiple of the piece width");
  static constexpr int kLanes = N;
  static constexpr int kPieces = N / W;
  typedef typename LanePiece<W>::D D;
  typedef typename LanePiece<W>::I I;
  D p[kPieces];

  PROCRUSTES_HD Lanes() = default;
  PROCRUSTES_HD explicit Lanes(double x) {
    PROCRUSTES_EACH_PIECE(kPieces, k, p[k] = D{} + x);
  }
  PROCRUSTES_HD double operator[](int l) const { return p[l / W][l % W]; }
  PROCRUSTES_HD void set(int l, double x) { p[l / W][l % W] = x; }
};

template <int N, int W>
struct LaneMask {
  typename Lanes<N, W>::I m[Lanes<N, W>::kPieces];
};

#define PROCRUSTES_LANE_BINARY(op)                                        \
  template <int N, int W>                                                 \
  PROCRUSTES_HD Lanes<N, W> operator op(Lanes<N, W> a, Lanes<N, W> b) {   \
    Lanes<N, W> r;                                                        \
    PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.p[k] = a.p[k] op b.p[k]); \
    return r;                                                             \
  }                                                                       \
  template <int N, int W>                                                 \
  PROCRUSTES_HD Lanes<N, W> operator op(double a, Lanes<N, W> b) {        \
    return Lanes<N, W>(a) op b;                                           \
  }
PROCRUSTES_LANE_BINARY(+)
PROCRUSTES_LANE_BINARY(-)
PROCRUSTES_LANE_BINARY(*)
PROCRUSTES_LANE_BINARY(/)
#undef PROCRUSTES_LANE_BINARY

template <int N, int W>
PROCRUSTES_HD Lanes<N, W>& operator+=(Lanes<N, W>& a, Lanes<N, W> b) {
  a = a + b;
  return a;
}

// Flips the sign bit, as scalar negation.
template <int N, int W>
PROCRUSTES_HD Lanes<N, W> operator-(Lanes<N, W> a) {
  Lanes<N, W> r;
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.p[k] = -a.p[k]);
  return r;
}

#define PROCRUSTES_LANE_COMPARE(op)                                          \
  template <int N, int W>                                                    \
  PROCRUSTES_HD LaneMask<N, W> operator op(Lanes<N, W> a, Lanes<N, W> b) {   \
    LaneMask<N, W> r;                                                        \
    PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.m[k] = a.p[k] op b.p[k]); \
    return r;                                                                \
  }
PROCRUSTES_LANE_COMPARE(<)
PROCRUSTES_LANE_COMPARE(>)
PROCRUSTES_LANE_COMPARE(==)
#undef PROCRUSTES_LANE_COMPARE

// Lane-wise logic on masks; both operands are always evaluated (no short circuit).
#define PROCRUSTES_MASK_BINARY(op, bitop)                                          \
  template <int N, int W>                                                          \
  PROCRUSTES_HD LaneMask<N, W> operator op(LaneMask<N, W> a, LaneMask<N, W> b) {   \
    LaneMask<N, W> r;                                                              \
    PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.m[k] = a.m[k] bitop b.m[k]);   \
    return r;                                                                      \
  }
PROCRUSTES_MASK_BINARY(||, |)
PROCRUSTES_MASK_BINARY(&&, &)
#undef PROCRUSTES_MASK_BINARY

template <int N, int W>
PROCRUSTES_HD LaneMask<N, W> operator!(LaneMask<N, W> a) {
  LaneMask<N, W> r;
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.m[k] = ~a.m[k]);
  return r;
}

template <int N, int W>
PROCRUSTES_HD bool lane_set(const LaneMask<N, W>& a, int l) {
  return a.m[l / W][l % W] != 0;
}

template <int N, int W>
PROCRUSTES_HD bool any_lane(const LaneMask<N, W>& a) {
  typename Lanes<N, W>::I r = a.m[0];
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, if constexpr (k > 0) r |= a.m[k]);
  int64_t any = 0;
  for (int l = 0; l < W; ++l) any |= r[l];
  return any != 0;
}

// where ? a : b, lane by lane.
template <int N, int W>
PROCRUSTES_HD Lanes<N, W> select(const LaneMask<N, W>& where, Lanes<N, W> a, Lanes<N, W> b) {
  typedef typename Lanes<N, W>::I I;
  typedef typename Lanes<N, W>::D D;
  Lanes<N, W> r;
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k,
                        r.p[k] = (D)(((I)a.p[k] & where.m[k]) | ((I)b.p[k] & ~where.m[k])));
  return r;
}

// Bitwise copysign, as std::copysign.
template <int N, int W>
PROCRUSTES_HD Lanes<N, W> copysign(Lanes<N, W> magnitude, Lanes<N, W> sign) {
  typedef typename Lanes<N, W>::I I;
  typedef typename Lanes<N, W>::D D;
  const I sign_bit = (I){} + static_cast<int64_t>(UINT64_C(1) << 63);
  Lanes<N, W> r;
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k,
                        r.p[k] = (D)(((I)magnitude.p[k] & ~sign_bit) | ((I)sign.p[k] & sign_bit)));
  return r;
}

// Bitwise fabs, as std::fabs.
template <int N, int W>
PROCRUSTES_HD Lanes<N, W> fabs(Lanes<N, W> a) {
  typedef typename Lanes<N, W>::I I;
  typedef typename Lanes<N, W>::D D;
  const I magnitude_bits = (I){} + static_cast<int64_t>(~(UINT64_C(1) << 63));
  Lanes<N, W> r;
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.p[k] = (D)((I)a.p[k] & magnitude_bits));
  return r;
}

// 1.0 where x == 0 (either sign), else 0.0: static_cast<double>(x == 0.0).
template <int N, int W>
PROCRUSTES_HD Lanes<N, W> one_where_zero(Lanes<N, W> x) {
  return select(x == Lanes<N, W>(0.0), Lanes<N, W>(1.0), Lanes<N, W>(0.0));
}

// Correctly rounded square root: sqrtpd (SSE2) on each 16-byte piece; vsqrtpd on each 32-byte
// piece where this is compiled for AVX (polar3_avx2.cpp includes immintrin.h and defines
// PROCRUSTES_LANES_AVX: gcc's target pragma does not define __AVX__ in C++).
template <int W>
PROCRUSTES_HD typename LanePiece<W>::D sqrt_piece(typename LanePiece<W>::D x) {
  if constexpr (W == 2) {
    return _mm_sqrt_pd(x);
  } else {
    static_assert(W == 4, "pieces of 2 or 4 doubles");
#if defined(__AVX__) || defined(PROCRUSTES_LANES_AVX)
    return _mm256_sqrt_pd(x);
#else
    typedef typename LanePiece<2>::D Half;
    const Half lo = _mm_sqrt_pd(Half{x[0], x[1]});
    const Half hi = _mm_sqrt_pd(Half{x[2], x[3]});
    return typename LanePiece<4>::D{lo[0], lo[1], hi[0], hi[1]};
#endif
  }
}

template <int N, int W>
PROCRUSTES_HD Lanes<N, W> sqrt(Lanes<N, W> x) {
  Lanes<N, W> r;
#if defined(__SSE2__)
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.p[k] = sqrt_piece<W>(x.p[k]));
#else
  for (int l = 0; l < N; ++l) r.set(l, std::sqrt(x[l]));
#endif
  return r;
}

template <int N, int W>
PROCRUSTES_HD double lane(const Lanes<N, W>& x, int l) {
  return x[l];
}

// The lanes f(0), ..., f(N - 1), built in registers (inserting lanes one by one through memory
// would stall on store forwarding).
template <int N, int W, typename F, size_t... L>
PROCRUSTES_HD typename Lanes<N, W>::D gather_piece(const F& f, int k, std::index_sequence<L...>) {
  return typename Lanes<N, W>::D{f(k * W + static_cast<int>(L))...};
}
template <int N, int W = 2, typename F>
PROCRUSTES_HD Lanes<N, W> gather_lanes(const F& f) {
  Lanes<N, W> r;
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, r.p[k] = gather_piece<N, W>(f, k, std::make_index_sequence<W>{}));
  return r;
}

// max_abs_entry (exact_scale.h) of the matrix in each lane: fmax(m, |a|) keeps m when a is
// NaN, as this select does; the order of the entries does not change a maximum.
template <int N, int W>
PROCRUSTES_HD Lanes<N, W> max_abs_entry(const Lanes<N, W> (&A)[3][3]) {
  Lanes<N, W> m(0.0);
  for (int j = 0; j < 3; ++j)
    for (int i = 0; i < 3; ++i) {
      const Lanes<N, W> a = fabs(A[j][i]);
      m = select(a > m, a, m);
    }
  return m;
}

// exact_scale (exact_scale.h) in each lane, from the exponent bits instead of frexp/ldexp
// (library calls): with m clamped to [2^-1021, 2^1019] (e clamped to +-1020), 2^(e-1) is m
// with its mantissa cleared; up = 2^e and down = 2^-e then follow by integer arithmetic on
// the exponent field. Lanes with m = 0, NaN or Inf get the identity.
template <int N, int W>
PROCRUSTES_HD void exact_scale(Lanes<N, W> m, Lanes<N, W>& down, Lanes<N, W>& up) {
  typedef typename Lanes<N, W>::I I;
  typedef typename Lanes<N, W>::D D;
  const Lanes<N, W> lo(0x1p-1021), hi(0x1p1019);
  Lanes<N, W> c = select(m < lo, lo, m);
  c = select(c > hi, hi, c);
  const I exponent_bits = (I){} + static_cast<int64_t>(UINT64_C(0x7ff) << 52);
  const I one_exponent = (I){} + (static_cast<int64_t>(1) << 52);
  const I bias_twice = (I){} + (static_cast<int64_t>(2046) << 52);
  Lanes<N, W> u, d;
  // 2^(e-1) -> 2^e (up), and 2^-e (down)
  PROCRUSTES_EACH_PIECE((Lanes<N, W>::kPieces), k, const I up_bits = ((I)c.p[k] & exponent_bits) + one_exponent;
                        u.p[k] = (D)up_bits; d.p[k] = (D)(bias_twice - up_bits));
  const LaneMask<N, W> scaled = m > Lanes<N, W>(0.0) && !(m > Lanes<N, W>(1.7976931348623157e308));
  up = select(scaled, u, Lanes<N, W>(1.0));
  down = select(scaled, d, Lanes<N, W>(1.0));
}


}  // namespace core
}  // namespace procrustes

#endif  // !__CUDACC__
