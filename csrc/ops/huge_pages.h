// Transparent huge pages for the large CPU outputs the kernels allocate.
//
// An output of B = 1e5 point sets is a fresh mmap'd region of up to hundreds of MB, which the
// kernel then writes once from start to end. With 4 KiB pages the first touch of every page
// is a page fault: at P = 100 the faults cost the Kabsch backward about 40 % of its time
// (kabsch_backward 1,850 -> 1,110 ns per item with huge pages, measured; docs/cpu.md). Where
// the system leaves huge pages to the program (transparent_hugepage=madvise, the common
// default), advising them on the region's 2 MiB-aligned interior makes each first touch fault
// in 2 MiB at once. This is what torch itself does for every allocation when its
// THP_MEM_ALLOC_ENABLE is set, here only for the kernels' own large outputs. Advice only: it
// changes no value, and nothing happens where the kernel refuses it or it does not exist.
#pragma once

#include <cstddef>
#include <cstdint>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include <torch/csrc/stable/tensor.h>

namespace procrustes {
namespace ops {

// Below this an output spans too few huge pages to be worth a system call.
constexpr size_t kHugePageAdviceMinBytes = size_t(8) << 20;

inline void advise_huge_pages(const torch::stable::Tensor& t) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  if (!t.is_cpu()) return;
  const size_t bytes = static_cast<size_t>(t.numel()) * t.element_size();
  if (bytes < kHugePageAdviceMinBytes) return;
  constexpr uintptr_t kHuge = uintptr_t(2) << 20;
  const uintptr_t begin = reinterpret_cast<uintptr_t>(t.mutable_data_ptr());
  const uintptr_t first = (begin + kHuge - 1) & ~(kHuge - 1);
  const uintptr_t last = (begin + bytes) & ~(kHuge - 1);
  if (last > first) madvise(reinterpret_cast<void*>(first), last - first, MADV_HUGEPAGE);
#else
  (void)t;
#endif
}

}  // namespace ops
}  // namespace procrustes
