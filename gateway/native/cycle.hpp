// Mirrors gateway/runtime/update.py EstimationControl.step: the gateway's cycle, estimation (observer
// (12), observer.hpp, or the fused estimators, fused.hpp, with fused_k's stiffness estimate,
// stiffness.hpp) + controller (controllers.hpp) + friction compensation (4) (friction.hpp), as ONE
// call per cycle that allocates nothing (gateway._native.GatewayCycle; bindings.cpp releases the GIL
// around it). It mirrors, operation for operation where it can, the Python reference engine it is
// tested against (tests/parity/test_native_parity.py, tests/parity/test_native_fused_parity.py):
//   gateway/estimation/observer.py       AccelerationObserver.update, ddq_from_accelerometer (De Luca et al. (11), (12))
//   gateway/estimation/least_squares.py  damped_least_squares (sigma_min and the damped solve of (11))
//   gateway/control/controllers.py       FrictionCompensation ((4)), MotorPD / FullStateController ((13)),
//                                        AlbuSchaefferController ((6)/(14), the Fig. 7 schedule GainSchedule.at)
//   gateway/runtime/update.py            EstimationControl.step (what is fed back from one cycle to the next)
// The design (observer gains, the exact discretization, pole placement, the gain search) stays in
// Python: the matrices it computes are passed in.
// This is the gateway's side of the bus: nothing here may call the plant's kernels (virtual_robot/native).
// Plain C++: no Python.
#pragma once

#include "controllers.hpp"
#include "friction.hpp"
#include "fused.hpp"
#include "observer.hpp"
#include "stiffness.hpp"
#include "types.hpp"

#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/serialization/model.hpp>

#include <chrono>
#include <memory>
#include <stdexcept>
#include <string>
#include <tuple>

namespace elastic_hil::gateway {

class GatewayCycle {
 public:
  // model_text: pin.Model.saveToString() of the gateway's nominal model (with the accelerometer frame)
  // transition: [Phi Gu G0 G1] (4n x 9n), g1_y2: G1's q'' columns (4n x n), of AccelerationObserver
  GatewayCycle(const std::string& model_text, int accel_frame_id, int n, const Mat& transition, const Mat& g1_y2,
               double sigma_min_threshold, const Vec& coulomb, const Vec& torque_coeff, const Vec& viscous,
               const Vec& K, double velocity_band, bool friction_compensation)
      : n_(n), frame_(static_cast<pinocchio::FrameIndex>(accel_frame_id)), thr_(sigma_min_threshold),
        friction_on_(friction_compensation) {
    model_.loadFromString(model_text);
    if (n < 1 || n > kMaxJoints)
      throw std::invalid_argument("the native cycle takes 1 to 16 joints, got " + std::to_string(n));
    if (model_.nv != n || model_.nq != n)
      throw std::invalid_argument("the model has nq = " + std::to_string(model_.nq) + ", nv = " +
                                  std::to_string(model_.nv) + "; the cycle observes n = " + std::to_string(n) +
                                  " joints (revolute, one coordinate each)");
    if (frame_ >= model_.frames.size()) throw std::invalid_argument("accel_frame_id: no such frame in the model");
    observer_ = AccelerationObserver(model_, frame_, n, transition, g1_y2, sigma_min_threshold);
    friction_ = FrictionCompensation(n, coulomb, torque_coeff, viscous, K, velocity_band);
    controller_ = Controller(model_, n);
    data_bench_ = pinocchio::Data(model_);
    xi_ = Vec::Zero(4 * n); ddq_ = Vec::Zero(n); zero_ = Vec::Zero(n);
    J_ = pinocchio::Data::Matrix6x::Zero(6, n);
    u_obs_prev_ = Vec::Zero(n); tau_f_prev_ = Vec::Zero(n); u_obs_ = Vec::Zero(n);
    tau_ = Vec::Zero(n); tau_f_ = Vec::Zero(n);
    p_theta_ = Vec::Zero(n); p_tau_j_ = Vec::Zero(n); p_xd_ = Vec::Zero(4 * n); p_taud_ = Vec::Zero(n);
  }

  // the estimators and the controller keep references to model_
  GatewayCycle(const GatewayCycle&) = delete;
  GatewayCycle& operator=(const GatewayCycle&) = delete;

  int n() const { return n_; }
  long singular_cycles() const { return fused_ ? fused_->singular_cycles() : observer_.singular_cycles(); }
  const char* law() const { return controller_.law_name(); }

  // AccelerationObserver.reset: xi at rest, no previous sample
  void reset(const Vec& xi0) {
    observer_.reset(xi0);
    xi_ = xi0;
    if (fused_) fused_->reset(xi_);
    pending_ = false;
  }

  // The fused estimator instead of observer (12): the design of fused_design.fused_design in its native form (native_forms.fused_native_design), handed in
  // at the start and again after every re-design (the state is not touched here)
  void set_fused(const Mat& prior_w, const Mat& fast_accel, const Mat& fast_model, const Mat& L_accel,
                 const Mat& H_accel, const Mat& L_model, const Mat& H_model, const Mat& M0, const Mat& SB,
                 const Mat& ST, bool has_S, int link_rows, int accel_joints, bool rest_calibration) {
    if (!fused_) {
      fused_ = std::make_unique<FusedCore>(model_, frame_, n_, thr_);
      xi_ = observer_.xi();  // the estimate the cycle held so far, until the fused update replaces it
      ddq_ = observer_.ddq();
    }
    fused_->set_design(prior_w, fast_accel, fast_model, L_accel, H_accel, L_model, H_model, M0, SB, ST, has_S,
                       link_rows, accel_joints, rest_calibration);
  }

  // the fused state z (7n), handed back after a re-design's shift of q (and q of xi with it)
  void set_fused_state(const Vec& z) {
    need_fused();
    need(z, 7 * n_, "z");
    fused_->set_state(z);
    xi_ = fused_->state().head(4 * n_);
  }

  Vec fused_state() const { need_fused(); return fused_->state(); }

  // the cycle ``cycles`` from now (1: the next) stops before its controller (step returns 2): where
  // fused_k applies a re-design computed off the cycle, at a fixed offset (deterministic in lock-step)
  void stop_after(int cycles) {
    if (cycles < 1) throw std::invalid_argument("stop_after: at least 1 cycle");
    stop_in_ = cycles;
  }
  long model_cycles() const { return fused_ ? fused_->model_cycles() : 0; }
  bool fused() const { return static_cast<bool>(fused_); }

  // fused_k: StiffnessEstimator's block map and gate parameters (gateway/estimation/stiffness.py)
  void set_stiffness(const Mat& block_map, int joints, int block, double c0, const Vec& weights, double lam_block,
                     const Vec& noise_block, const Vec& K_nom, const Vec& lo, const Vec& hi, double kappa,
                     double fit_min, double tol, double deadband, int settle, int steady) {
    need_fused();
    stiff_ = std::make_unique<StiffCore>(block_map, joints, n_, block, c0, weights, lam_block, noise_block, K_nom, lo,
                                         hi, kappa, fit_min, tol, deadband, settle, steady);
  }

  Vec stiffness_sums() const { need_stiff(); return stiff_->sums(); }
  Vec stiffness_K_hat() const { need_stiff(); return stiff_->K_hat(); }
  // (excited, ever_excited, rejected) per joint, as 0 / 1
  std::tuple<Vec, Vec, Vec> stiffness_flags() const {
    need_stiff();
    Vec e(n_), v(n_), r(n_);
    for (int i = 0; i < n_; ++i) {
      e[i] = stiff_->excited()[i];
      v[i] = stiff_->ever()[i];
      r[i] = stiff_->rejected()[i];
    }
    return {e, v, r};
  }

  // After a step that returned true (fused_k: K_hat moved; Python re-designs first, as the python
  // engine does before its controller runs): the controller and friction of that cycle, into out
  // (out_size numbers: 8 n + 2)
  void finish(double* out, Index out_size) {
    if (!pending_) throw std::logic_error("finish: no cycle is waiting for its controller");
    if (out_size != 8 * n_ + 2) throw std::invalid_argument("out: expected 8 n + 2 numbers");
    const int n = n_;
    const CMap th(p_theta_.data(), n), tj(p_tau_j_.data(), n), xd(p_xd_.data(), 4 * n), taud(p_taud_.data(), n);
    pending_ = false;
    finish_cycle(th, tj, xd, taud, out, p_smin_, p_singular_);
  }

  void set_no_controller() { controller_.set_none(); }

  // MotorPD and FullStateController ((13)): tau = F (x_d - xi) + tau_d, F = state_feedback_matrix(k_rows)
  void set_state_feedback(const Mat& F) { controller_.set_state_feedback(F); }

  // AlbuSchaefferController._apply with these gains (a new design or a run-time change); the
  // schedule, the cycle counter and the cached reference q2d survive it, as in Python
  void set_albu_gains(const Vec& K, const Vec& kP, const Vec& kD, const Vec& kT, const Vec& kS, bool torque_sensor) {
    controller_.set_albu_gains(K, kP, kD, kT, kS, torque_sensor);
  }

  // GainSchedule (Fig. 7): m_grid (n x G), gains (n x 4G: per joint, G rows of (k_P, k_D, k_T, k_S)
  // flattened); evaluated every 10th controller call at m_ii of the estimated link position
  void set_schedule(const Mat& m_grid, const Mat& gains) { controller_.set_schedule(m_grid, gains); }

  void clear_schedule() { controller_.clear_schedule(); }

  std::tuple<Vec, Vec, Vec, Vec> albu_gains() const { return controller_.albu_gains(); }

  // One cycle, EstimationControl.step: out = (xi 4n, ddq n, tau_cmd n, tau n, tau_f n, sigma_min, singular)
  // (out_size numbers: 8 n + 2).
  // flags: 1 = tau_applied_prev given (else the last controller torque), 2 = ddq given (the ideal observer),
  // 4 = the accelerometer flagged or absent (fused kinds: encoder and torque alone this cycle).
  // Returns why the cycle stopped before its controller (out holds the estimate) until Python
  // re-designs and calls finish: 1 = fused_k's K_hat moved at this block's end, 2 = the cycle that
  // stop_after named (an off-cycle re-design is due), 0 = it ran to the end.
  int step(const CMap& theta, const CMap& tau_j, const CMap& acc, const CMap& x_d, const CMap& tau_d,
           const CMap& tau_applied_prev, const CMap& ddq_given, double* out, Index out_size, int flags) {
    const int n = n_;
    need(theta, n, "theta");
    need(tau_j, n, "tau_j");
    need(acc, 3, "acc");
    need(x_d, 4 * n, "x_d");
    need(tau_d, n, "tau_d");
    need(tau_applied_prev, n, "tau_applied_prev");
    need(ddq_given, n, "ddq");
    if (out_size != 8 * n + 2) throw std::invalid_argument("out: expected 8 n + 2 numbers");
    if (pending_) throw std::logic_error("step: the last cycle waits for finish (its controller)");
    return cycle(theta, tau_j, acc, x_d, tau_d, tau_applied_prev, ddq_given, out, flags, true);
  }

  // The cycle itself, timed here with the given inputs repeated (ns per cycle, mean of reps): what
  // ``step`` costs without the call from Python. It runs the engine on: its state is not the one it
  // had (benchmarks only).
  double time_step_ns(const CMap& theta, const CMap& tau_j, const CMap& acc, const CMap& x_d, const CMap& tau_d,
                      long reps) {
    const int n = n_;
    need(theta, n, "theta");
    need(tau_j, n, "tau_j");
    need(acc, 3, "acc");
    need(x_d, 4 * n, "x_d");
    need(tau_d, n, "tau_d");
    const CMap z(zero_.data(), n);
    Vec out(8 * n + 2), applied = Vec::Zero(n);
    const CMap ap(applied.data(), n);
    const auto t0 = std::chrono::steady_clock::now();
    for (long r = 0; r < reps; ++r) cycle(theta, tau_j, acc, x_d, tau_d, ap, z, out.data(), 1, false);
    const auto t1 = std::chrono::steady_clock::now();
    return std::chrono::duration<double, std::nano>(t1 - t0).count() / static_cast<double>(reps);
  }

  // The bare Pinocchio calls a cycle needs, timed here (ns per call, mean of reps): (10)'s kinematics
  // (forward kinematics with q'' = 0, the frame placement, its classical acceleration, the joint
  // Jacobians, the frame Jacobian); with gravity: g(q) as Albu-Schaeffer's reference needs it
  // during a move; with crba: M(q) as the schedule needs it (every 10th cycle: counted as 1/10)
  double time_pinocchio_ns(const Vec& q, const Vec& dq, long reps, bool gravity, bool crba) {
    need(q, n_, "q");
    need(dq, n_, "dq");
    double sink = 0.0;
    const auto t0 = std::chrono::steady_clock::now();
    for (long r = 0; r < reps; ++r) {
      pinocchio::forwardKinematics(model_, data_bench_, q, dq, zero_);
      pinocchio::updateFramePlacement(model_, data_bench_, frame_);
      const auto acc = pinocchio::getFrameClassicalAcceleration(model_, data_bench_, frame_, pinocchio::LOCAL);
      pinocchio::computeJointJacobians(model_, data_bench_);
      J_.setZero();
      pinocchio::getFrameJacobian(model_, data_bench_, frame_, pinocchio::LOCAL, J_);
      sink += acc.linear()[0] + J_(0, 0);
      if (gravity) sink += pinocchio::computeGeneralizedGravity(model_, data_bench_, q)[0];
      if (crba && r % 10 == 0) sink += pinocchio::crba(model_, data_bench_, q)(0, 0);
    }
    const auto t1 = std::chrono::steady_clock::now();
    sink_ = sink;
    return std::chrono::duration<double, std::nano>(t1 - t0).count() / static_cast<double>(reps);
  }

 private:
  // the estimate xi (theta, q, theta', q') and q'' of this cycle, of the estimator that runs
  const Vec& xi() const { return fused_ ? xi_ : observer_.xi(); }
  const Vec& ddq() const { return fused_ ? ddq_ : observer_.ddq(); }

  // defer: a K_hat that moved (fused_k) or a stop_after that is due stops the cycle before its
  // controller (returns the reason; finish)
  int cycle(const CMap& th, const CMap& tj, const CMap& a, const CMap& xd, const CMap& taud, const CMap& applied,
            const CMap& ddq_in, double* o, int flags, bool defer) {
    const int n = n_;
    if (flags & 1)
      u_obs_ = applied - tau_f_prev_;  // what performed work on theta: applied minus its friction compensation
    else
      u_obs_ = u_obs_prev_;
    double smin = 0.0;
    bool singular = false;
    if (fused_) {
      bool measured = true;
      // flags 4: the accelerometer is flagged or absent: q'' from encoder and torque alone this cycle
      fused_->update(th, u_obs_, tj, a, (flags & 2) ? &ddq_in : nullptr, !(flags & 4), smin, singular, measured);
      xi_ = fused_->state().head(4 * n);
      ddq_ = fused_->ddq();
      int reason = stiff_ && stiff_->update(ddq_, th, tj, measured) ? 1 : 0;
      if (stop_in_ > 0 && --stop_in_ == 0) reason |= 2;
      if (reason && defer) {
        pending_ = true;
        p_theta_ = th; p_tau_j_ = tj; p_xd_ = xd; p_taud_ = taud;
        p_smin_ = smin; p_singular_ = singular;
        Eigen::Map<Vec>(o, 4 * n) = xi_;
        Eigen::Map<Vec>(o + 4 * n, n) = ddq_;
        Eigen::Map<Vec>(o + 5 * n, 3 * n).setZero();
        o[8 * n] = smin;
        o[8 * n + 1] = singular ? 1.0 : 0.0;
        return reason;
      }
    } else {
      observer_.update(th, u_obs_, a, (flags & 2) ? &ddq_in : nullptr, smin, singular);
    }
    finish_cycle(th, tj, xd, taud, o, smin, singular);
    return 0;
  }

  void finish_cycle(const CMap& th, const CMap& tj, const CMap& xd, const CMap& taud, double* o, double smin,
                    bool singular) {
    (void)th;
    const int n = n_;
    const Vec& xi = this->xi();
    controller_.compute(xi, tj, xd, taud, tau_);
    if (friction_on_) {
      friction_.apply(xi, tau_f_);
    } else {
      tau_f_.setZero();
    }
    tau_f_prev_ = tau_f_;
    u_obs_prev_ = tau_;
    Eigen::Map<Vec>(o, 4 * n) = xi;
    Eigen::Map<Vec>(o + 4 * n, n) = ddq();
    Eigen::Map<Vec>(o + 5 * n, n) = tau_ + tau_f_;
    Eigen::Map<Vec>(o + 6 * n, n) = tau_;
    Eigen::Map<Vec>(o + 7 * n, n) = tau_f_;
    o[8 * n] = smin;
    o[8 * n + 1] = singular ? 1.0 : 0.0;
  }

  void need_fused() const {
    if (!fused_) throw std::logic_error("the cycle runs observer (12): no fused estimator set (set_fused)");
  }
  void need_stiff() const {
    if (!stiff_) throw std::logic_error("no stiffness estimate set (set_stiffness)");
  }

  int n_;
  pinocchio::Model model_;
  pinocchio::Data data_bench_;
  pinocchio::FrameIndex frame_;
  double thr_;
  bool friction_on_;
  // observer (12), the controller, friction (4); the fused estimator and fused_k's stiffness
  // estimate, where set (the fused estimator then runs instead of observer (12))
  AccelerationObserver observer_;
  Controller controller_;
  FrictionCompensation friction_;
  std::unique_ptr<FusedCore> fused_;
  std::unique_ptr<StiffCore> stiff_;
  // xi_, ddq_: the fused estimator's estimate, copied out of its state each cycle
  Vec xi_, ddq_, zero_, u_obs_prev_, tau_f_prev_, u_obs_, tau_, tau_f_;
  pinocchio::Data::Matrix6x J_;
  double sink_ = 0.0;
  // a cycle stopped before its controller (finish): its inputs
  bool pending_ = false, p_singular_ = false;
  int stop_in_ = 0;
  double p_smin_ = 0.0;
  Vec p_theta_, p_tau_j_, p_xd_, p_taud_;
};

}  // namespace elastic_hil::gateway
