// Mirrors gateway/control/controllers.py: MotorPD and FullStateController (the state feedback of
// (13)), AlbuSchaefferController ((6)/(14) with the reference (17)) and its GainSchedule (Fig. 7),
// per cycle, operation for operation (tests/parity/test_native_parity.py). The design (pole
// placement, the gain search, the schedule's grid) stays in Python: the gains it computes are
// handed in. Plain C++: no Python.
#pragma once

#include "types.hpp"

#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>

#include <algorithm>
#include <cmath>
#include <initializer_list>
#include <stdexcept>
#include <tuple>

namespace elastic_hil::gateway {

// np.interp(x, xp, fp) for one x (numpy's arr_interp, the same formula and fall-backs)
inline double interp(double x, const double* xp, const double* fp, int len) {
  if (len == 1) return fp[0];
  if (x < xp[0]) return fp[0];
  if (x > xp[len - 1]) return fp[len - 1];
  if (x == xp[len - 1]) return fp[len - 1];
  int j = static_cast<int>(std::upper_bound(xp, xp + len, x) - xp) - 1;  // xp[j] <= x < xp[j + 1]
  if (j >= len - 1) return fp[len - 1];
  const double slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
  double y = slope * (x - xp[j]) + fp[j];
  if (std::isnan(y)) {
    y = slope * (x - xp[j + 1]) + fp[j + 1];
    if (std::isnan(y) && fp[j] == fp[j + 1]) y = fp[j];
  }
  return y;
}

// MotorPD and FullStateController ((13)): tau = F (x_d - xi) + tau_d, F = state_feedback_matrix(k_rows)
class StateFeedback {
 public:
  StateFeedback() = default;
  explicit StateFeedback(int n) : n_(n), F_(Mat::Zero(n, 4 * n)), err_(Vec::Zero(4 * n)) {}

  void set(const Mat& F) {
    need(F, n_, 4 * n_, "F");
    F_ = F;
  }

  void apply(const Vec& xi, const CMap& x_d, const CMap& tau_d, Vec& tau) {
    err_ = x_d - xi;
    tau = tau_d;
    tau.noalias() += F_ * err_;
  }

 private:
  int n_ = 0;
  Mat F_;
  Vec err_;
};

// GainSchedule (Fig. 7): per joint, (k_P, k_D, k_T, k_S) interpolated in m_ii(q) over a grid
// (GainSchedule.at)
class GainSchedule {
 public:
  // m_grid (n x G), gains (n x 4G: per joint, G rows of (k_P, k_D, k_T, k_S) flattened)
  void set(int n, const Mat& m_grid, const Mat& gains) {
    const Index G = m_grid.cols();
    need(m_grid, n, G, "m_grid");
    need(gains, n, 4 * G, "schedule gains");
    if (G < 1) throw std::invalid_argument("a gain schedule needs at least one grid point");
    grid_ = m_grid;
    sched_ = gains;
    // per joint and gain, the G values contiguous (np.interp's fp)
    sched_fp_.resize(n * 4, G);
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < 4; ++j)
        for (Index g = 0; g < G; ++g) sched_fp_(i * 4 + j, g) = sched_(i, g * 4 + j);
    sched_x_ = RowMat(grid_);
    active_ = true;
  }

  void clear() { active_ = false; }
  bool active() const { return active_; }

  // sg[k][i]: gain k (k_P, k_D, k_T, k_S) of joint i at its m_ii = mdiag[i]
  void at(const Vec& mdiag, int n, double sg[4][kMaxJoints]) const {
    const int G = static_cast<int>(sched_x_.cols());
    for (int i = 0; i < n; ++i) {
      const double* xp = sched_x_.row(i).data();
      sg[0][i] = interp(mdiag[i], xp, sched_fp_.row(i * 4 + 0).data(), G);
      sg[1][i] = interp(mdiag[i], xp, sched_fp_.row(i * 4 + 1).data(), G);
      sg[2][i] = interp(mdiag[i], xp, sched_fp_.row(i * 4 + 2).data(), G);
      sg[3][i] = interp(mdiag[i], xp, sched_fp_.row(i * 4 + 3).data(), G);
    }
  }

 private:
  RowMat grid_, sched_, sched_x_, sched_fp_;
  bool active_ = false;
};

// AlbuSchaefferController: (14) as one matrix on (q1, q2, q1', q2') = xi, the reference (17), the
// torque from the sensor or from K (q1 - q2), the schedule of Fig. 7 every 10th call
class AlbuSchaeffer {
 public:
  AlbuSchaeffer() = default;

  // model: the gateway's nominal model (kept by reference: it must outlive the controller)
  AlbuSchaeffer(const pinocchio::Model& model, int n) : model_(&model), n_(n) {
    data_ = pinocchio::Data(model);
    F_ = Mat::Zero(n, 4 * n); offset_ = Vec::Zero(n); tau_gain_ = Vec::Zero(n);
    kP_ = Vec::Zero(n); kD_ = Vec::Zero(n); kT_ = Vec::Zero(n); kS_ = Vec::Zero(n);
    q2d_key_ = Vec::Zero(n); g_d_ = Vec::Zero(n); q1d_ = Vec::Zero(n); mdiag_ = Vec::Zero(n); q_ = Vec::Zero(n);
  }

  // AlbuSchaefferController._apply with these gains (a new design or a run-time change). fresh: a
  // new controller, whose reference cache and call counter start empty; else the schedule, the
  // cycle counter and the cached reference q2d survive it, as in Python
  void set_gains(const Vec& K, const Vec& kP, const Vec& kD, const Vec& kT, const Vec& kS, bool torque_sensor,
                 bool fresh) {
    for (const Vec* a : {&K, &kP, &kD, &kT, &kS}) need(*a, n_, "gain");
    if (fresh) {
      have_q2d_ = false;
      calls_ = 0;
    }
    Ka_ = K;
    sensor_ = torque_sensor;
    apply_gains(kP, kD, kT, kS);
  }

  GainSchedule& schedule() { return schedule_; }

  std::tuple<Vec, Vec, Vec, Vec> gains() const { return {kP_, kD_, kT_, kS_}; }

  // Albu-Schaeffer (14); the schedule of Fig. 7 every 10th call, at m_ii(q) of the estimate
  void apply(const Vec& xi, const CMap& tau_j, const CMap& x_d, Vec& tau) {
    const int n = n_;
    if (schedule_.active() && calls_ % 10 == 0) {
      q_ = xi.segment(n, n);
      const auto& M = pinocchio::crba(*model_, data_, q_);
      for (int i = 0; i < n; ++i) mdiag_[i] = M(i, i);
      schedule_.at(mdiag_, n, sg_);
      apply_gains(Eigen::Map<const Vec>(sg_[0], n), Eigen::Map<const Vec>(sg_[1], n),
                  Eigen::Map<const Vec>(sg_[2], n), Eigen::Map<const Vec>(sg_[3], n));
    }
    ++calls_;
    // reference (17): q1d = q2d + K^-1 g(q2d), cached while q2d is unchanged (compared exactly)
    const auto q2d = x_d.segment(n, n);
    if (!have_q2d_ || !(q2d.array() == q2d_key_.array()).all()) {
      q2d_key_ = q2d;
      have_q2d_ = true;
      g_d_ = pinocchio::computeGeneralizedGravity(*model_, data_, q2d_key_);
      q1d_ = q2d_key_ + (g_d_.array() / Ka_.array()).matrix();
      offset_valid_ = false;
    }
    if (!offset_valid_) {
      offset_ = (kP_.array() * q1d_.array() + (Ka_.array() + kT_.array()) / Ka_.array() * g_d_.array()).matrix();
      offset_valid_ = true;
    }
    tau = offset_;
    tau.noalias() += F_ * xi;
    if (sensor_) tau += (tau_gain_.array() * tau_j.array()).matrix();
  }

 private:
  // AlbuSchaefferController._apply: (14) as one matrix on (q1, q2, q1', q2'), tau = K (q1 - q2)
  using VecRef = Eigen::Ref<const Vec>;  // a view: the schedule's gains go in without a temporary
  void apply_gains(const VecRef& kP, const VecRef& kD, const VecRef& kT, const VecRef& kS) {
    const int n = n_;
    kP_ = kP; kD_ = kD; kT_ = kT; kS_ = kS;
    F_.setZero();
    for (int i = 0; i < n; ++i) {
      double r0 = kP[i] + kT[i], r1 = -kT[i], r2 = kD[i] + kS[i], r3 = -kS[i];
      if (sensor_) {  // -k_T K^-1 tau from the torque sensor instead of from K (q1 - q2)
        r0 -= kT[i];
        r1 += kT[i];
      }
      F_(i, i) = -r0;
      F_(i, n + i) = -r1;
      F_(i, 2 * n + i) = -r2;
      F_(i, 3 * n + i) = -r3;
      tau_gain_[i] = sensor_ ? -kT[i] / Ka_[i] : 0.0;
    }
    offset_valid_ = false;
  }

  const pinocchio::Model* model_ = nullptr;
  pinocchio::Data data_;
  int n_ = 0;
  Mat F_;
  Vec Ka_, kP_, kD_, kT_, kS_, offset_, tau_gain_, q2d_key_, g_d_, q1d_, mdiag_, q_;
  bool sensor_ = false, offset_valid_ = false, have_q2d_ = false;
  long calls_ = 0;
  GainSchedule schedule_;
  double sg_[4][kMaxJoints] = {};  // the scheduled (k_P, k_D, k_T, k_S)
};

// The gateway's controller: none, a state feedback (13) or Albu-Schaeffer (14), as bound from
// Python (EstimationControl._bind_controller); Albu-Schaeffer's gains, schedule and reference
// cache survive a change of law
class Controller {
 public:
  enum class Law { None, StateFeedback, AlbuSchaeffer };

  Controller() = default;
  Controller(const pinocchio::Model& model, int n) : n_(n), feedback_(n), albu_(model, n) {}

  Law law() const { return law_; }
  const char* law_name() const {
    return law_ == Law::None ? "none" : law_ == Law::StateFeedback ? "state_feedback" : "albu_schaeffer";
  }

  void set_none() { law_ = Law::None; }

  void set_state_feedback(const Mat& F) {
    feedback_.set(F);
    law_ = Law::StateFeedback;
  }

  // a fresh Albu-Schaeffer controller where the law was another: its reference cache starts empty
  void set_albu_gains(const Vec& K, const Vec& kP, const Vec& kD, const Vec& kT, const Vec& kS, bool torque_sensor) {
    albu_.set_gains(K, kP, kD, kT, kS, torque_sensor, law_ != Law::AlbuSchaeffer);
    law_ = Law::AlbuSchaeffer;
  }

  // GainSchedule (Fig. 7): evaluated every 10th controller call at m_ii of the estimated link position
  void set_schedule(const Mat& m_grid, const Mat& gains) { albu_.schedule().set(n_, m_grid, gains); }
  void clear_schedule() { albu_.schedule().clear(); }
  std::tuple<Vec, Vec, Vec, Vec> albu_gains() const { return albu_.gains(); }

  // tau of this cycle from the estimate xi, the measured tau_J and the reference (x_d, tau_d)
  void compute(const Vec& xi, const CMap& tau_j, const CMap& x_d, const CMap& tau_d, Vec& tau) {
    if (law_ == Law::None) {
      tau.setZero();
      return;
    }
    if (law_ == Law::StateFeedback) {
      feedback_.apply(xi, x_d, tau_d, tau);
      return;
    }
    albu_.apply(xi, tau_j, x_d, tau);
  }

 private:
  int n_ = 0;
  Law law_ = Law::None;
  StateFeedback feedback_;
  AlbuSchaeffer albu_;
};

}  // namespace elastic_hil::gateway
