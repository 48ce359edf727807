// Function multiversioning for the hot passes.  The module is built for plain x86-64
// (SSE2: two doubles per instruction); on x86-64 with GCC or Clang the offline evaluator
// is compiled a second time for AVX2 (four doubles), and the CPU is asked once which one
// to run (cpu_has_avx2).  STLROB_AVX2 marks that second copy: `target("avx2")` and
// `flatten`, which inlines what it calls, so that the kernels it runs are compiled for
// AVX2 too.  Only AVX2 is enabled, not FMA (and CMakeLists.txt turns contraction off), and
// neither -ffast-math nor any other change of the arithmetic: both copies give the same
// bits.  Elsewhere, with -DSTLROB_NO_MULTIVERSION, or when the whole build already targets
// AVX2, there is one copy.
//
// (Not GCC's target_clones: with GCC 12 an exception thrown in a cloned function called
// from a frame with cleanups ended in std::terminate.)
#pragma once

#if defined(__GNUC__) || defined(__clang__)
#define STLROB_ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define STLROB_ALWAYS_INLINE inline
#endif

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__)) && !defined(__AVX2__) && \
    !defined(STLROB_NO_MULTIVERSION)
#define STLROB_MULTIVERSION 1
#define STLROB_AVX2 __attribute__((target("avx2"), flatten))
namespace stlrob {
inline bool cpu_has_avx2() {
  static const bool yes = [] {
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") != 0;
  }();
  return yes;
}
}  // namespace stlrob
#else
#define STLROB_MULTIVERSION 0
#endif
