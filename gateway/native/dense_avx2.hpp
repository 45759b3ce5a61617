// The dense kernel of RowProduct (row_product.hpp): the matrix products that gateway/estimation/fused.py
// and gateway/estimation/stiffness.py do in numpy (no Python module of its own). Plain C++: no Python.
// y = M x for a constant dense M (column-major, rows padded to a multiple of 4) with AVX2 + FMA,
// picked at run time (RowProduct::set) where the CPU has them: the module itself stays built for
// baseline x86-64 (-O2, no -march=native: its Eigen types must keep the alignment ABI of
// libpinocchio_default.so), only this function is compiled for AVX2. Why: the fused estimator's
// posterior on six joints is 42 x 72..75 and 56-93 % nonzero; with SSE2 (two doubles an instruction,
// a multiply and an add) or row-wise CSR (two loads an entry) the arithmetic bounds it, with four
// doubles a fused multiply-add and up to 12 independent accumulators (48 rows in registers) the
// loads bound it: per column one load a 4-row vector (11 at 42 rows) and the broadcast. Rounding: each
// row is one FMA chain over the columns in order (deterministic on one machine; differs from the SSE2
// path and numpy in the last bits only).
#pragma once

#include <algorithm>
#include <cstdlib>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define ELASTIC_HIL_HAVE_AVX2_KERNEL 1

namespace elastic_hil::gateway::dense_avx2 {

// ELASTIC_HIL_NO_AVX2 set to anything but empty or 0 (read when a product is set up: a cycle built, a
// fused_k re-design applied; not per cycle) keeps the baseline kernels: the A/B of bench_fused.py in one
// session, and a way round a CPU that misreports
inline bool cpu_supports() {
  const char* off = std::getenv("ELASTIC_HIL_NO_AVX2");
  if (off != nullptr && off[0] != '\0' && off[0] != '0') return false;
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
}

// NV vectors of 4 rows (NV <= 12: 12 accumulators and the broadcast stay in the 16 ymm registers)
template <int NV>
__attribute__((target("avx2,fma"))) inline void chunk(const double* M, long ld, long cols, const double* x,
                                                        double* y) {
  __m256d acc[NV];
#pragma GCC unroll 12
  for (int v = 0; v < NV; ++v) acc[v] = _mm256_setzero_pd();
  for (long j = 0; j < cols; ++j) {
    const __m256d xj = _mm256_broadcast_sd(x + j);
    const double* c = M + j * ld;
#pragma GCC unroll 12
    for (int v = 0; v < NV; ++v) acc[v] = _mm256_fmadd_pd(_mm256_load_pd(c + 4 * v), xj, acc[v]);
  }
#pragma GCC unroll 12
  for (int v = 0; v < NV; ++v) _mm256_store_pd(y + 4 * v, acc[v]);
}

// M: 32-byte aligned, column j at M + j * ld, ld = rows_padded (a multiple of 4); y: rows_padded
// entries, 32-byte aligned (the padding rows come out zero)
__attribute__((target("avx2,fma"))) inline void gemv(const double* M, long ld, long cols, const double* x, double* y) {
  for (long r0 = 0; r0 < ld; r0 += 48) {
    const long nv = std::min<long>(48, ld - r0) / 4;
    const double* Mr = M + r0;
    double* yr = y + r0;
    switch (nv) {
      case 1: chunk<1>(Mr, ld, cols, x, yr); break;
      case 2: chunk<2>(Mr, ld, cols, x, yr); break;
      case 3: chunk<3>(Mr, ld, cols, x, yr); break;
      case 4: chunk<4>(Mr, ld, cols, x, yr); break;
      case 5: chunk<5>(Mr, ld, cols, x, yr); break;
      case 6: chunk<6>(Mr, ld, cols, x, yr); break;
      case 7: chunk<7>(Mr, ld, cols, x, yr); break;
      case 8: chunk<8>(Mr, ld, cols, x, yr); break;
      case 9: chunk<9>(Mr, ld, cols, x, yr); break;
      case 10: chunk<10>(Mr, ld, cols, x, yr); break;
      case 11: chunk<11>(Mr, ld, cols, x, yr); break;
      default: chunk<12>(Mr, ld, cols, x, yr); break;
    }
  }
}

}  // namespace elastic_hil::gateway::dense_avx2

#endif
