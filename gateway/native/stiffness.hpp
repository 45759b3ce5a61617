// Mirrors gateway/estimation/stiffness.py: StiffnessEstimator, the online stiffness estimate of
// fused_k ((K3)/(K4) and its gate), per cycle inside GatewayCycle (cycle.hpp); its reference is the
// Python class (tests/parity/test_native_fused_parity.py). The block map of the regressor filters
// and the gate's parameters come from Python (StiffnessEstimator.native_parameters); here the
// samples, the block's product, the sums and the gate, preallocated in the constructor: nothing is
// allocated in a cycle. Plain C++: no Python.
#pragma once

#include "row_product.hpp"
#include "types.hpp"

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <stdexcept>
#include <vector>

namespace elastic_hil::gateway {

// StiffnessEstimator (gateway/estimation/stiffness.py): samples (q'', theta, tau_J of the identified joints)
// stored per cycle; every block the filters over the block (native_forms.block_maps, one product), the sums of
// (K4) with their forgetting weights, and the gate (excitation, fit, steady ring, dead band, clamp)
class StiffCore {
 public:
  StiffCore(const Mat& block_map, int m, int n, int block, double c0, const Vec& weights, double lam_block,
            const Vec& noise_block, const Vec& K_nom, const Vec& lo, const Vec& hi, double kappa, double fit_min,
            double tol, double deadband, int settle, int steady)
      : m_(m), n_(n), block_(block), c0_(c0), w_(weights), lam_block_(lam_block),
        noise_block_(noise_block), K_nom_(K_nom), lo_(lo), hi_(hi), kappa_(kappa), fit_min_(fit_min), tol_(tol),
        deadband_(deadband), settle_(settle), steady_(steady) {
    cols_ = 3 * m;
    nx_ = 5 * cols_;
    map_.set(block_map);
    if (map_.rows() != nx_ + block * 2 * m || map_.cols() != nx_ + block * cols_)
      throw std::invalid_argument("stiffness: the block map has the wrong shape");
    if (w_.size() != block || noise_block_.size() != m || K_nom_.size() != n || lo_.size() != n || hi_.size() != n)
      throw std::invalid_argument("stiffness: parameter sizes");
    buf_ = Vec::Zero(nx_ + block * cols_);
    out_ = Vec::Zero(map_.rows());
    sums_ = Vec::Zero(4 * m);
    K_hat_ = K_nom_;
    excited_.assign(n, 0);
    ever_.assign(n, 0);
    rejected_.assign(n, 0);
    streak_.assign(m, 0);
    ring_.assign(static_cast<size_t>(steady_) * m, 0.0);
    Eb_.assign(m, 0.0);
  }

  // StiffnessEstimator.update: one sample; true when K_hat changed
  // (at most once per block)
  bool update(const Vec& a, const CMap& theta, const CMap& tj, bool measured) {
    const int m = m_;
    double* u = buf_.data() + nx_ + i_ * cols_;
    for (int j = 0; j < m; ++j) {
      u[j] = a[j];
      u[m + j] = theta[j];
      u[2 * m + j] = tj[j];
    }
    if (!started_) {  // the filters start at rest on the first sample
      started_ = true;
      for (int c = 0; c < cols_; ++c) buf_[c] = u[c] / c0_;
    }
    block_measured_ = block_measured_ && measured;
    if (++i_ < block_) return false;
    i_ = 0;
    return end_of_block();
  }

  const Vec& sums() const { return sums_; }
  const Vec& K_hat() const { return K_hat_; }
  const std::vector<char>& excited() const { return excited_; }
  const std::vector<char>& ever() const { return ever_; }
  const std::vector<char>& rejected() const { return rejected_; }

 private:
  bool end_of_block() {
    const int m = m_;
    map_.apply(buf_.data(), out_.data());
    buf_.head(nx_) = out_.head(nx_);  // the filters' state at the block's end starts the next one
    const bool measured = block_measured_;
    block_measured_ = true;
    quiet_ = measured ? quiet_ + 1 : 0;
    if (quiet_ <= settle_) {
      std::fill(excited_.begin(), excited_.end(), 0);
      std::fill(streak_.begin(), streak_.end(), 0);
      return false;
    }
    const double* reads = out_.data() + nx_;  // block x 2m, row-major
    sums_ *= lam_block_;
    for (int j = 0; j < m; ++j) {
      double E = 0.0, r = 0.0, Y = 0.0;
      for (int i = 0; i < block_; ++i) {
        const double phi = reads[i * 2 * m + j], y = reads[i * 2 * m + m + j], w = w_[i];
        E += phi * (w * phi);
        r += phi * (w * y);
        Y += y * (w * y);
      }
      sums_[j] += E;
      sums_[m + j] += r;
      sums_[2 * m + j] += Y;
      sums_[3 * m + j] += noise_block_[j];
    }
    double* ring = ring_.data() + static_cast<size_t>(blocks_ % steady_) * m;
    ++blocks_;
    std::fill(excited_.begin(), excited_.end(), 0);
    bool changed = false;
    for (int j = 0; j < m; ++j) {
      const double E = sums_[j], r = sums_[m + j], Y = sums_[2 * m + j], N = sums_[3 * m + j];
      if (!(E > 0.0 && E >= kappa_ * N && r * r >= fit_min_ * E * Y)) {
        streak_[j] = 0;
        continue;
      }
      ++streak_[j];
      const double k_ls = r / E;
      const double old = ring[j];
      ring[j] = k_ls;
      const double k_nom = K_nom_[j];
      if (streak_[j] <= steady_ || std::abs(k_ls - old) > tol_ * k_nom) continue;
      excited_[j] = ever_[j] = 1;
      if (std::abs(k_ls / k_nom - 1.0) > deadband_) rejected_[j] = 1;
      if (rejected_[j]) {
        const double k_new = std::min(std::max(k_ls, lo_[j]), hi_[j]);
        changed = changed || k_new != K_hat_[j];
        K_hat_[j] = k_new;
      }
    }
    return changed;
  }

  RowProduct map_;
  int m_, n_, block_, cols_ = 0, nx_ = 0;
  double c0_;
  Vec w_;
  double lam_block_;
  Vec noise_block_, K_nom_, lo_, hi_;
  double kappa_, fit_min_, tol_, deadband_;
  int settle_, steady_;
  Vec buf_, out_, sums_, K_hat_;
  std::vector<char> excited_, ever_, rejected_;
  std::vector<int> streak_;
  std::vector<double> ring_, Eb_;
  int i_ = 0, quiet_ = 0;
  long blocks_ = 0;
  bool started_ = false, block_measured_ = true;
};

}  // namespace elastic_hil::gateway
