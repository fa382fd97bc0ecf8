// Access to point weights shared by the Kabsch, GPA and GPA-step routines.
//
// A zero weight is a mask: the point must not reach any sum, even when its coordinates are
// NaN or Inf (0 * NaN is NaN, so multiplying by the weight is not enough). The loops that sum
// over points are templates on kMask: with kMask every coordinate that enters a weighted sum
// goes through `masked`, a branch-free select; without it they are the plain loops. An item
// (a point set, a frame, a sequence) runs the masked loops only where it holds a zero weight,
// so unweighted problems and weights without zeros pay nothing for the masks.
#pragma once

#include <cstdint>

#if defined(__SSE2__) && !defined(__CUDA_ARCH__)
#include <emmintrin.h>
#endif

#include "macros.h"

namespace procrustes {
namespace core {

// Weight of point p, or 1 when the problem is unweighted (w == nullptr).
template <typename scalar_t>
PROCRUSTES_HD double load_weight(const scalar_t* w, int64_t p) {
  return w == nullptr ? 1.0 : static_cast<double>(w[p]);
}

// v, or 0 where the weight is exactly zero (the point is masked). A NaN weight is not zero:
// it still poisons its item, as any other non-finite input does.
//
// Branch-free on the host: written as a plain `weight == 0.0 ? 0.0 : v`, gcc -O3 turned the
// point loops into a branch around a masked point's work, which mispredicts on random masks,
// and a bitwise AND through integer registers cost up to 20 % of a Kabsch forward (measured).
// With SSE2 it is a compare and an AND in vector registers; nvcc emits a predicated select.
PROCRUSTES_HD double masked(double weight, double v) {
#if defined(__CUDA_ARCH__) || !defined(__SSE2__)
  return weight == 0.0 ? 0.0 : v;
#else
  const __m128d keep = _mm_cmpneq_sd(_mm_set_sd(weight), _mm_setzero_pd());
  return _mm_cvtsd_f64(_mm_and_pd(keep, _mm_set_sd(v)));
#endif
}

// masked(weight, v) with kMask, v itself without (the plain loops).
template <bool kMask>
PROCRUSTES_HD double masked_if(double weight, double v) {
  return kMask ? masked(weight, v) : v;
}

}  // namespace core
}  // namespace procrustes
