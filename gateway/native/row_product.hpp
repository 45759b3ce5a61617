// y = M x for a constant M, the products of the fused estimators (fused.hpp) and of the stiffness
// estimate's regressor filters (stiffness.hpp): the design matrices gateway/estimation/fused.py and
// gateway/estimation/stiffness.py hand in, multiplied per cycle (no Python module of its own). Plain
// C++: no Python.
#pragma once

#include "dense_avx2.hpp"
#include "types.hpp"

#include <algorithm>
#include <cstddef>
#include <cstdlib>
#include <memory>
#include <new>
#include <vector>

namespace elastic_hil::gateway {

// y = M x for a constant M (the prior's rows are 4-7 % nonzero, the posterior 18-56 % on three joints
// and 56-93 % on six, the regressor filters' block map 14 %: the model is decentralized up to S and
// M0): the AVX2 dense kernel above a quarter nonzero where the CPU has it (dense_avx2.hpp), else its
// nonzero entries row by row (CSR) up to 75 % nonzero and Eigen's dense product above.
// Skipping the exact zeros changes nothing but 0 * inf / NaN: a non-finite input still makes the
// rows that use it non-finite, and the state's finiteness check flags the cycle as before.
class RowProduct {
 public:
  void set(const Mat& M) {
    rows_ = M.rows();
    cols_ = M.cols();
    const Index nz = (M.array() != 0.0).count();
    // CSR costs about two loads an entry; Eigen's SSE2 gemv pays for the zeros but not the indices
    // (CSR is the faster up to 75 % nonzero); the AVX2 kernel loads 4 entries at once and wins
    // from about a quarter nonzero (bench_fused.py, six joints)
    avx2_ = false;
#ifdef ELASTIC_HIL_HAVE_AVX2_KERNEL
    avx2_ = dense_avx2::cpu_supports() && 4 * nz > rows_ * cols_;
#endif
    dense_ = !avx2_ && 4 * nz > 3 * rows_ * cols_;  // Eigen's dense product
    ptr_.assign(static_cast<size_t>(rows_) + 1, 0);
    col_.clear();
    val_.clear();
    M_.resize(0, 0);
    Mp_.reset();
    yp_.reset();
    if (avx2_) {
      ld_ = (rows_ + 3) / 4 * 4;
      // 32-byte aligned (Eigen's own storage is only 16-byte aligned at SSE2), the padding rows zero
      Mp_ = aligned_zeros(ld_ * cols_);
      yp_ = aligned_zeros(ld_);
      for (Index j = 0; j < cols_; ++j)
        for (Index i = 0; i < rows_; ++i) Mp_[j * ld_ + i] = M(i, j);
      return;
    }
    if (dense_) {
      M_ = M;
      return;
    }
    col_.reserve(static_cast<size_t>(nz));
    val_.reserve(static_cast<size_t>(nz));
    for (Index i = 0; i < rows_; ++i) {
      for (Index j = 0; j < cols_; ++j)
        if (M(i, j) != 0.0) {
          col_.push_back(static_cast<int>(j));
          val_.push_back(M(i, j));
        }
      ptr_[static_cast<size_t>(i) + 1] = static_cast<int>(col_.size());
    }
  }

  Index rows() const { return rows_; }
  Index cols() const { return cols_; }

  void apply(const double* x, double* y) const {
#ifdef ELASTIC_HIL_HAVE_AVX2_KERNEL
    if (avx2_) {
      dense_avx2::gemv(Mp_.get(), ld_, cols_, x, yp_.get());
      std::copy(yp_.get(), yp_.get() + rows_, y);
      return;
    }
#endif
    if (dense_) {
      Eigen::Map<Vec>(y, rows_).noalias() = M_ * Eigen::Map<const Vec>(x, cols_);
      return;
    }
    const int* col = col_.data();
    const double* val = val_.data();
    for (Index i = 0; i < rows_; ++i) {
      // four partial sums: one running sum waits on its previous add for every entry (the latency
      // of the add bounds the loop, not its throughput); only the rounding's order differs
      double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
      int k = ptr_[static_cast<size_t>(i)];
      const int end = ptr_[static_cast<size_t>(i) + 1];
      for (; k + 4 <= end; k += 4) {
        s0 += val[k] * x[col[k]];
        s1 += val[k + 1] * x[col[k + 1]];
        s2 += val[k + 2] * x[col[k + 2]];
        s3 += val[k + 3] * x[col[k + 3]];
      }
      for (; k < end; ++k) s0 += val[k] * x[col[k]];
      y[i] = (s0 + s1) + (s2 + s3);
    }
  }

 private:
  struct Free {
    void operator()(double* p) const { std::free(p); }
  };
  using Buffer = std::unique_ptr<double[], Free>;
  static Buffer aligned_zeros(Index count) {
    const size_t bytes = (static_cast<size_t>(count) * sizeof(double) + 31) / 32 * 32;
    Buffer b(static_cast<double*>(std::aligned_alloc(32, bytes)));
    if (!b) throw std::bad_alloc();
    std::fill(b.get(), b.get() + bytes / sizeof(double), 0.0);
    return b;
  }

  Index rows_ = 0, cols_ = 0, ld_ = 0;
  bool dense_ = true, avx2_ = false;
  Mat M_;
  // the AVX2 kernel's column-major copy of M (ld_ rows) and its output
  Buffer Mp_, yp_;
  std::vector<int> ptr_, col_;
  std::vector<double> val_;
};

}  // namespace elastic_hil::gateway
