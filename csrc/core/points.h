// Access to point weights shared by the Kabsch, GPA and GPA-step routines.
//
// A zero weight is a mask: the point must not reach any sum, even when its coordinates are
// NaN or Inf (0 * NaN is NaN, so multiplying by the weight is not enough). Every load of a
// coordinate that enters a weighted sum goes through `masked`, a branch-free select.
#pragma once

#include <cstdint>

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
PROCRUSTES_HD double masked(double weight, double v) { return weight == 0.0 ? 0.0 : v; }

}  // namespace core
}  // namespace procrustes
