// The Kabsch backward of one item straight from the ops' buffers: the scalar code, run by the
// CUDA kernel (one item per thread) and by the CPU launcher where no lane kernel applies
// (float64, the SSE2 baseline, items holding a zero weight). kabsch_lanes.h runs the same
// templates over four items at once.
#pragma once

#include <cstdint>

#include "kabsch.h"
#include "layout.h"
#include "macros.h"

namespace procrustes {
namespace core {

// Item b of the backward's buffers: the cotangents grad_R (B, 3, 3), grad_t (B, 3), grad_s (B),
// the points X, Y (B, P, 3), the weights w (B, P) or null, the outputs R, s and the saved
// factors (KabschFactors rows); writes grad_X, grad_Y and, with weights, grad_w.
template <typename T>
PROCRUSTES_HD void kabsch_backward_item(const T* grad_R, const T* grad_t, const T* grad_s, const T* X, const T* Y,
                                        const T* w, const T* R, const T* s, const double* factors, int64_t b,
                                        int64_t P, bool with_scale, T* grad_X, T* grad_Y, T* grad_w) {
  const T* item[] = {grad_R + 9 * b, grad_t + 3 * b, grad_s + b, R + 9 * b, s + b};
  const double* f = factors + 3 * KabschFactors::kRows * b;
  KabschBackwardInputsOf<double> in;
  KabschFactors::load_backward_inputs<double>(
      [&](int buffer, int k) { return buffer == KabschFactors::kFactors ? f[k] : static_cast<double>(item[buffer][k]); },
      in);
  KabschPointGradients c;
  kabsch_point_gradients_of(in, with_scale, c);
  const bool weighted = w != nullptr;
  kabsch_backward_item_points(X + 3 * P * b, Y + 3 * P * b, weighted ? w + P * b : nullptr, P, c,
                              KabschFactors::masked(f), grad_X + 3 * P * b, grad_Y + 3 * P * b,
                              weighted ? grad_w + P * b : nullptr);
}

}  // namespace core
}  // namespace procrustes
