// Which of the CPU kernels' instruction sets this process may use.
#pragma once

#include <cstdlib>
#include <cstring>

namespace procrustes {
namespace ops {
namespace cpu {

// AVX2 where the CPU has it, unless PROCRUSTES_CPU_SIMD=sse2 asks for the x86-64 baseline
// (tests/test_cpu_simd.py compares the two builds' results bit for bit).
inline bool avx2_allowed() {
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
  const char* env = std::getenv("PROCRUSTES_CPU_SIMD");
  if (env != nullptr && std::strcmp(env, "sse2") == 0) return false;
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2");
#else
  return false;
#endif
}

}  // namespace cpu
}  // namespace ops
}  // namespace procrustes
