// Access to point weights shared by the Kabsch, GPA and GPA-step routines.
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

}  // namespace core
}  // namespace procrustes
