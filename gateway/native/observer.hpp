// Mirrors gateway/estimation/observer.py: AccelerationObserver.update and ddq_from_accelerometer,
// De Luca et al. (11) (q'' from the accelerometer by the damped least squares of
// least_squares.py) and (12) (the observer's exact discretization, its FOH input of the measured
// q''), operation for operation (tests/parity/test_native_parity.py). The design (the observer
// gains, the discretization) stays in Python: its matrices are handed in. Plain C++: no Python.
#pragma once

#include "accelerometer.hpp"
#include "least_squares.hpp"
#include "types.hpp"

#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>

namespace elastic_hil::gateway {

class AccelerationObserver {
 public:
  AccelerationObserver() = default;

  // model: the gateway's nominal model (kept by reference: it must outlive the observer), with the
  // accelerometer frame; transition: [Phi Gu G0 G1] (4n x 9n), g1_y2: G1's q'' columns (4n x n),
  // of AccelerationObserver; sigma_min_threshold: where (11) is damped
  AccelerationObserver(const pinocchio::Model& model, pinocchio::FrameIndex frame, int n, const Mat& transition,
                       const Mat& g1_y2, double sigma_min_threshold)
      : model_(&model), n_(n), frame_(frame), thr_(sigma_min_threshold) {
    if (n < 1 || n > kMaxJoints)
      throw std::invalid_argument("the native cycle takes 1 to 16 joints, got " + std::to_string(n));
    need(transition, 4 * n, 9 * n, "transition");
    need(g1_y2, 4 * n, n, "G1_y2");
    data_ = pinocchio::Data(model);
    transition_ = transition;
    g1_y2_ = g1_y2;
    gravity_ = model.gravity.linear();
    xi_ = Vec::Zero(4 * n); pred_ = Vec::Zero(4 * n); z_ = Vec::Zero(9 * n); v_prev_ = Vec::Zero(2 * n);
    zero_ = Vec::Zero(n); ddq_ = Vec::Zero(n); dy2_ = Vec::Zero(n); q_ = Vec::Zero(n); dq_ = Vec::Zero(n);
    J_ = pinocchio::Data::Matrix6x::Zero(6, n);
  }

  // AccelerationObserver.reset: xi at rest, no previous sample
  void reset(const Vec& xi0) {
    need(xi0, 4 * n_, "xi0");
    xi_ = xi0;
    have_prev_ = false;
  }

  // AccelerationObserver.update: the prediction with last cycle's q'' (T_A, W_A at the predicted
  // state), corrected by the FOH input of the q'' measured now; u_prev: what performed work on theta
  // last cycle. ddq_given: q'' handed in (the ideal observer) instead of (11) from acc
  void update(const CMap& theta, const Vec& u_prev, const CMap& acc, const CMap* ddq_given, double& smin,
              bool& singular) {
    const int n = n_;
    if (have_prev_) {
      z_ << xi_, u_prev, v_prev_, theta, v_prev_.tail(n);
      pred_.noalias() = transition_ * z_;
    } else {
      pred_ = xi_;
    }
    smin = std::numeric_limits<double>::infinity();
    singular = false;
    if (ddq_given == nullptr) {
      q_ = pred_.segment(n, n);
      dq_ = pred_.segment(3 * n, n);
      ddq_from_accelerometer(acc, q_, dq_, smin, singular);
      if (singular) ++singular_cycles_;
    } else {
      ddq_ = *ddq_given;
    }
    if (have_prev_) {
      dy2_ = ddq_ - v_prev_.tail(n);
      xi_ = pred_;
      xi_.noalias() += g1_y2_ * dy2_;
    }
    v_prev_ << theta, ddq_;
    have_prev_ = true;
  }

  const Vec& xi() const { return xi_; }    // the estimate (theta, q, theta', q'), 4n
  const Vec& ddq() const { return ddq_; }  // this cycle's q'' (from (11), or the one given)
  long singular_cycles() const { return singular_cycles_; }

 private:
  // (10): W_A = (9) at q'' = 0 (specific force: classical acceleration minus R^T g), T_A the linear
  // rows of the frame Jacobian, both in the sensor frame (AccelerometerKinematics.jacobians)
  void kinematics(const Vec& q, const Vec& dq, Eigen::Vector3d& W) {
    accelerometer_kinematics(*model_, data_, frame_, gravity_, q, dq, zero_, J_, W);
  }

  // (11): q'' = T_A^+ (y2' - W_A), damped least squares below sigma_min_threshold
  void ddq_from_accelerometer(const CMap& acc, const Vec& q, const Vec& dq, double& smin, bool& singular) {
    const int n = n_;
    Eigen::Vector3d W;
    kinematics(q, dq, W);
    double r[3] = {acc[0] - W[0], acc[1] - W[1], acc[2] - W[2]};
    double x[kMaxJoints] = {};  // one per joint (the cycle takes up to kMaxJoints)
    bool finite;
    if (n <= 3) {
      double T[9];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < n; ++j) T[i * n + j] = J_(i, j);
      finite = damped_least_squares_3(T, r, n, thr_, x, smin, singular);
    } else {
      // more joints than the sensor has axes: the minimum-norm (damped) solution
      // V diag(s / (s^2 + l^2)) U^T r = T^T (T T^T + l^2 I)^-1 r, sigma_min^2 the smallest
      // eigenvalue of T T^T (Python takes both from numpy's SVD: equal to rounding)
      double M[3][3];
      for (int i = 0; i < 3; ++i)
        for (int k = 0; k < 3; ++k) {
          double s = 0.0;
          for (int j = 0; j < n; ++j) s += J_(i, j) * J_(k, j);
          M[i][k] = s;
        }
      smin = std::sqrt(std::max(smallest_eigenvalue_sym(M, 3), 0.0));
      singular = smin < thr_;
      double y[3];
      solve_sym(M, r, singular ? thr_ * thr_ : 0.0, 3, y);
      finite = std::isfinite(smin);
      for (int j = 0; j < n; ++j) {
        x[j] = J_(0, j) * y[0] + J_(1, j) * y[1] + J_(2, j) * y[2];
        finite = finite && std::isfinite(x[j]);
      }
    }
    if (!finite) {  // a diverged estimate or a non-finite reading: flagged, the gateway faults on it
      ddq_.setZero();
      smin = 0.0;
      singular = true;
      return;
    }
    for (int j = 0; j < n; ++j) ddq_[j] = x[j];
  }

  const pinocchio::Model* model_ = nullptr;
  pinocchio::Data data_;
  int n_ = 0;
  pinocchio::FrameIndex frame_ = 0;
  double thr_ = 0.0;
  Eigen::Vector3d gravity_ = Eigen::Vector3d::Zero();
  Mat transition_, g1_y2_;
  Vec xi_, pred_, z_, v_prev_, zero_, ddq_, dy2_, q_, dq_;
  pinocchio::Data::Matrix6x J_;
  bool have_prev_ = false;
  long singular_cycles_ = 0;
};

}  // namespace elastic_hil::gateway
