// The CPU launchers' shared loop: items handed out in tasks over torch's thread pool (through
// the stable shim), and within a task in blocks of kLanes items whose 3x3 solves the core
// runs in the lanes of vectors (csrc/core/svd3.h, lanes.h).
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>

#include "../stable.h"

namespace procrustes {
namespace ops {
namespace cpu {

// Items per task: one item costs a few hundred ns, so this amortises the scheduling.
constexpr int64_t kItemsPerTask = 256;

// Items per block, whose 3x3 SVDs share the instructions of one core (csrc/core/lanes.h): one
// AVX2 group of 16 lanes, or two SSE2 groups of 8 on a CPU without AVX2 (polar3.h).
constexpr int kLanes = 16;

// Calls block(first, count) for consecutive blocks of at most kLanes items covering [0, n).
template <typename F>
void for_each_lane_block(int64_t n, const F& block) {
  torch::stable::parallel_for(0, n, kItemsPerTask, [&](int64_t begin, int64_t end) {
    for (int64_t first = begin; first < end; first += kLanes)
      block(first, static_cast<int>(std::min<int64_t>(kLanes, end - first)));
  });
}

// Calls item(b) for every b in [0, n), `grain` items per task at least.
template <typename F>
void for_each_item(int64_t n, int64_t grain, const F& item) {
  torch::stable::parallel_for(0, n, grain, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) item(b);
  });
}

// Exceptions must not cross the thread pool's C shim: workers raise this flag and the
// launcher throws after the loop.
struct ErrorFlag {
  std::atomic<bool> raised{false};
  void raise() { raised.store(true, std::memory_order_relaxed); }
  bool get() const { return raised.load(); }
};

// One scan of a block of weights: is any negative (an error), is any exactly zero (a mask).
struct WeightScan {
  bool negative = false, zero = false;
};

template <typename T>
WeightScan scan_weights(const T* w, int64_t n) {
  WeightScan scan;
  if (w == nullptr) return scan;
  bool negative = false, zero = false;
  for (int64_t k = 0; k < n; ++k) {
    negative = negative || w[k] < T(0);
    zero = zero || w[k] == T(0);
  }
  scan.negative = negative, scan.zero = zero;
  return scan;
}

template <typename T>
bool any_negative(const T* w, int64_t n) {
  if (w == nullptr) return false;
  for (int64_t k = 0; k < n; ++k)
    if (w[k] < T(0)) return true;
  return false;
}

}  // namespace cpu
}  // namespace ops
}  // namespace procrustes
