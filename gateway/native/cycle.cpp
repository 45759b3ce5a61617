// gateway._native: the gateway's cycle, observer (12) + controller + friction compensation (4), as
// ONE call per cycle that releases the GIL and allocates nothing. It mirrors, operation for
// operation where it can, the Python reference engine it is tested against (tests/parity/test_native_parity.py):
//   gateway/estimation/observer.py       AccelerationObserver.update, ddq_from_accelerometer (De Luca et al. (11), (12))
//   gateway/estimation/least_squares.py  damped_least_squares (sigma_min and the damped solve of (11))
//   gateway/control/controllers.py        FrictionCompensation ((4)), MotorPD / FullStateController ((13)),
//                             AlbuSchaefferController ((6)/(14), the Fig. 7 schedule GainSchedule.at)
//   gateway/runtime/update.py     EstimationControl.step (what is fed back from one cycle to the next)
// The design (observer gains, the exact discretization, pole placement, the gain search) stays in
// Python: the matrices it computes are passed in.
// This is the gateway's side of the bus: nothing here may call the plant's kernels (virtual_robot/native).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/eigen/dense.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>

#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/serialization/model.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>

namespace nb = nanobind;
using Eigen::Index;
using Mat = Eigen::MatrixXd;
using Vec = Eigen::VectorXd;
using RowMat = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Out1 = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using CMap = Eigen::Map<const Vec>;

namespace {

constexpr double kPi = 3.141592653589793;  // math.pi

Mat to_mat(const In2& a) {
  return Eigen::Map<const RowMat>(a.data(), static_cast<Index>(a.shape(0)), static_cast<Index>(a.shape(1)));
}

Vec to_vec(const In1& a) { return CMap(a.data(), static_cast<Index>(a.shape(0))); }

void need(const In1& a, Index n, const char* what) {
  if (static_cast<Index>(a.shape(0)) != n)
    throw std::invalid_argument(std::string(what) + ": expected " + std::to_string(n) + " numbers, got " +
                                std::to_string(a.shape(0)));
}

void need(const In2& a, Index rows, Index cols, const char* what) {
  if (static_cast<Index>(a.shape(0)) != rows || static_cast<Index>(a.shape(1)) != cols)
    throw std::invalid_argument(std::string(what) + ": expected a " + std::to_string(rows) + " x " +
                                std::to_string(cols) + " matrix, got " + std::to_string(a.shape(0)) + " x " +
                                std::to_string(a.shape(1)));
}

// ---- least_squares.py, for n <= 3 unknowns: the same operations in the same order ------------

// N = T^T T, b = T^T r of an m x n T (row-major, Tr[i * n + j]); normal_equations
void normal_equations(const double* T, const double* r, int m, int n, double N[3][3], double b[3]) {
  if (n == 3 && m == 3) {  // unrolled as in Python (the association order matters to the last bit)
    const double a = T[0], bb = T[1], c = T[2], d = T[3], e = T[4], f = T[5], g = T[6], h = T[7], i = T[8];
    const double r0 = r[0], r1 = r[1], r2 = r[2];
    const double n01 = a * bb + d * e + g * h, n02 = a * c + d * f + g * i, n12 = bb * c + e * f + h * i;
    N[0][0] = a * a + d * d + g * g; N[0][1] = n01; N[0][2] = n02;
    N[1][0] = n01; N[1][1] = bb * bb + e * e + h * h; N[1][2] = n12;
    N[2][0] = n02; N[2][1] = n12; N[2][2] = c * c + f * f + i * i;
    b[0] = a * r0 + d * r1 + g * r2;
    b[1] = bb * r0 + e * r1 + h * r2;
    b[2] = c * r0 + f * r1 + i * r2;
    return;
  }
  for (int i = 0; i < n; ++i) {
    b[i] = 0.0;
    for (int j = 0; j < n; ++j) N[i][j] = 0.0;
  }
  for (int row = 0; row < m; ++row) {
    const double* t = T + row * n;
    const double ri = r[row];
    for (int i = 0; i < n; ++i) {
      const double ti = t[i];
      b[i] += ti * ri;
      for (int j = i; j < n; ++j) N[i][j] += ti * t[j];
    }
  }
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < i; ++j) N[i][j] = N[j][i];
}

// smallest eigenvalue of a symmetric PSD n x n matrix, n <= 3 (Smith's trigonometric solution); smallest_eigenvalue_sym
double smallest_eigenvalue_sym(const double N[3][3], int n) {
  if (n == 1) return N[0][0];
  if (n == 2) {
    const double a = N[0][0], b = N[0][1], c = N[1][1];
    const double lam_max = 0.5 * (a + c) + std::hypot(0.5 * (a - c), b);
    const double det = a * c - b * b;
    return lam_max > 0.0 ? det / lam_max : 0.0;
  }
  const double a00 = N[0][0], a01 = N[0][1], a02 = N[0][2], a11 = N[1][1], a12 = N[1][2], a22 = N[2][2];
  const double p1 = a01 * a01 + a02 * a02 + a12 * a12;
  if (p1 == 0.0) return std::min(a00, std::min(a11, a22));
  const double m = (a00 + a11 + a22) / 3.0;
  const double d0 = a00 - m, d1 = a11 - m, d2 = a22 - m;
  const double p = std::sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0);
  const double det = d0 * (d1 * d2 - a12 * a12) - a01 * (a01 * d2 - a12 * a02) + a02 * (a01 * a12 - d1 * a02);
  const double h = std::max(-1.0, std::min(1.0, det / (2.0 * p * p * p)));
  const double phi = std::acos(h) / 3.0;
  return m + 2.0 * p * std::cos(phi + 2.0 * kPi / 3.0);
}

// x with (N + shift I) x = b by the adjugate; solve_sym
void solve_sym(const double N[3][3], const double b[3], double shift, int n, double x[3]) {
  if (n == 1) {
    x[0] = b[0] / (N[0][0] + shift);
    return;
  }
  if (n == 2) {
    const double a = N[0][0] + shift, c = N[1][1] + shift, o = N[0][1];
    const double det = a * c - o * o;
    x[0] = (c * b[0] - o * b[1]) / det;
    x[1] = (a * b[1] - o * b[0]) / det;
    return;
  }
  const double a00 = N[0][0] + shift, a11 = N[1][1] + shift, a22 = N[2][2] + shift;
  const double a01 = N[0][1], a02 = N[0][2], a12 = N[1][2];
  const double c00 = a11 * a22 - a12 * a12, c01 = a02 * a12 - a01 * a22, c02 = a01 * a12 - a02 * a11;
  const double c11 = a00 * a22 - a02 * a02, c12 = a01 * a02 - a00 * a12, c22 = a00 * a11 - a01 * a01;
  const double det = a00 * c00 + a01 * c01 + a02 * c02;
  const double b0 = b[0], b1 = b[1], b2 = b[2];
  x[0] = (c00 * b0 + c01 * b1 + c02 * b2) / det;
  x[1] = (c01 * b0 + c11 * b1 + c12 * b2) / det;
  x[2] = (c02 * b0 + c12 * b1 + c22 * b2) / det;
}

// np.interp(x, xp, fp) for one x (numpy's arr_interp, the same formula and fall-backs)
double interp(double x, const double* xp, const double* fp, int len) {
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

// (10)'s kinematics at (q, q'): W_A (the sensor frame's classical acceleration at q'' = 0 less gravity,
// in the sensor frame) and J (the frame's LOCAL Jacobian, whose linear rows are T_A); observer (12) and
// the fused estimators both take them from here
void accelerometer_kinematics(const pinocchio::Model& model, pinocchio::Data& data, pinocchio::FrameIndex frame,
                              const Eigen::Vector3d& gravity, const Vec& q, const Vec& dq, const Vec& zero,
                              pinocchio::Data::Matrix6x& J, Eigen::Vector3d& W) {
  pinocchio::forwardKinematics(model, data, q, dq, zero);
  pinocchio::updateFramePlacement(model, data, frame);
  const auto R = data.oMf[frame].rotation();
  W = pinocchio::getFrameClassicalAcceleration(model, data, frame, pinocchio::LOCAL).linear() -
      R.transpose() * gravity;
  pinocchio::computeJointJacobians(model, data);
  J.setZero();
  pinocchio::getFrameJacobian(model, data, frame, pinocchio::LOCAL, J);
}

// (11) for a T_A of m <= 3 columns (row-major 3 x m): x from the damped least squares of
// least_squares.py (damped by threshold^2 where sigma_min < threshold); false where x or sigma_min
// is not finite
bool damped_least_squares_3(const double* T, const double* r, int m, double threshold, double x[3], double& smin,
                            bool& singular) {
  double N[3][3], b[3];
  normal_equations(T, r, 3, m, N, b);
  smin = std::sqrt(std::max(smallest_eigenvalue_sym(N, m), 0.0));
  singular = smin < threshold;
  solve_sym(N, b, singular ? threshold * threshold : 0.0, m, x);
  double s = 0.0;
  for (int j = 0; j < m; ++j) s += x[j];
  return std::isfinite(smin) && std::isfinite(s);
}

enum class Law { None, StateFeedback, AlbuSchaeffer };

}  // namespace

#include "fused.hpp"

class GatewayCycle {
 public:
  // model_text: pin.Model.saveToString() of the gateway's nominal model (with the accelerometer frame)
  // transition: [Phi Gu G0 G1] (4n x 9n), g1_y2: G1's q'' columns (4n x n), of AccelerationObserver
  GatewayCycle(const std::string& model_text, int accel_frame_id, int n, const In2& transition, const In2& g1_y2,
               double sigma_min_threshold, const In1& coulomb, const In1& torque_coeff, const In1& viscous,
               const In1& K, double velocity_band, bool friction_compensation)
      : n_(n), frame_(static_cast<pinocchio::FrameIndex>(accel_frame_id)), thr_(sigma_min_threshold),
        band_(velocity_band), friction_on_(friction_compensation) {
    model_.loadFromString(model_text);
    if (n < 1 || n > 16) throw std::invalid_argument("the native cycle takes 1 to 16 joints, got " + std::to_string(n));
    if (model_.nv != n || model_.nq != n)
      throw std::invalid_argument("the model has nq = " + std::to_string(model_.nq) + ", nv = " +
                                  std::to_string(model_.nv) + "; the cycle observes n = " + std::to_string(n) +
                                  " joints (revolute, one coordinate each)");
    if (frame_ >= model_.frames.size()) throw std::invalid_argument("accel_frame_id: no such frame in the model");
    need(transition, 4 * n, 9 * n, "transition");
    need(g1_y2, 4 * n, n, "G1_y2");
    for (const In1* a : {&coulomb, &torque_coeff, &viscous, &K}) need(*a, n, "friction parameter");
    data_obs_ = pinocchio::Data(model_);
    data_ctl_ = pinocchio::Data(model_);
    data_bench_ = pinocchio::Data(model_);
    transition_ = to_mat(transition);
    g1_y2_ = to_mat(g1_y2);
    fc_ = to_vec(coulomb); fa_ = to_vec(torque_coeff); fv_ = to_vec(viscous); K_ = to_vec(K);
    gravity_ = model_.gravity.linear();
    xi_ = Vec::Zero(4 * n); pred_ = Vec::Zero(4 * n); z_ = Vec::Zero(9 * n); v_prev_ = Vec::Zero(2 * n);
    zero_ = Vec::Zero(n); ddq_ = Vec::Zero(n); dy2_ = Vec::Zero(n); q_ = Vec::Zero(n); dq_ = Vec::Zero(n);
    J_ = pinocchio::Data::Matrix6x::Zero(6, n);
    u_obs_prev_ = Vec::Zero(n); tau_f_prev_ = Vec::Zero(n); u_obs_ = Vec::Zero(n);
    tau_ = Vec::Zero(n); tau_f_ = Vec::Zero(n); err_ = Vec::Zero(4 * n);
    F_ = Mat::Zero(n, 4 * n); offset_ = Vec::Zero(n); tau_gain_ = Vec::Zero(n);
    kP_ = Vec::Zero(n); kD_ = Vec::Zero(n); kT_ = Vec::Zero(n); kS_ = Vec::Zero(n);
    q2d_key_ = Vec::Zero(n); g_d_ = Vec::Zero(n); q1d_ = Vec::Zero(n); mdiag_ = Vec::Zero(n);
    p_theta_ = Vec::Zero(n); p_tau_j_ = Vec::Zero(n); p_xd_ = Vec::Zero(4 * n); p_taud_ = Vec::Zero(n);
  }

  int n() const { return n_; }
  long singular_cycles() const { return fused_ ? fused_->singular_cycles() : singular_cycles_; }
  const char* law() const {
    return law_ == Law::None ? "none" : law_ == Law::StateFeedback ? "state_feedback" : "albu_schaeffer";
  }

  // AccelerationObserver.reset: xi at rest, no previous sample
  void reset(const In1& xi0) {
    need(xi0, 4 * n_, "xi0");
    xi_ = to_vec(xi0);
    have_prev_ = false;
    if (fused_) fused_->reset(xi_);
    pending_ = false;
  }

  // The fused estimator (issue 12) instead of observer (12): FusedEstimator's design (_design_for),
  // handed in at the start and again after every re-design (the state is not touched here)
  void set_fused(const In2& prior_w, const In2& fast_accel, const In2& fast_model, const In2& L_accel,
                 const In2& H_accel, const In2& L_model, const In2& H_model, const In2& M0, const In2& SB,
                 const In2& ST, bool has_S, int link_rows, int accel_joints, bool rest_calibration) {
    if (!fused_) fused_ = std::make_unique<FusedCore>(model_, frame_, n_, thr_);
    fused_->set_design(to_mat(prior_w), to_mat(fast_accel), to_mat(fast_model), to_mat(L_accel), to_mat(H_accel),
                       to_mat(L_model), to_mat(H_model), to_mat(M0), to_mat(SB), to_mat(ST), has_S, link_rows,
                       accel_joints, rest_calibration);
  }

  // the fused state z (7n), handed back after a re-design's shift of q (and q of xi with it)
  void set_fused_state(const In1& z) {
    need_fused();
    need(z, 7 * n_, "z");
    fused_->set_state(to_vec(z));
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
  void set_stiffness(const In2& block_map, int joints, int block, double c0, const In1& weights, double lam_block,
                     const In1& noise_block, const In1& K_nom, const In1& lo, const In1& hi, double kappa,
                     double fit_min, double tol, double deadband, int settle, int steady) {
    need_fused();
    stiff_ = std::make_unique<StiffCore>(to_mat(block_map), joints, n_, block, c0, to_vec(weights), lam_block,
                                         to_vec(noise_block), to_vec(K_nom), to_vec(lo), to_vec(hi), kappa, fit_min,
                                         tol, deadband, settle, steady);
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
  // engine does before its controller runs): the controller and friction of that cycle
  void finish(Out1 out) {
    if (!pending_) throw std::logic_error("finish: no cycle is waiting for its controller");
    if (static_cast<Index>(out.shape(0)) != 8 * n_ + 2) throw std::invalid_argument("out: expected 8 n + 2 numbers");
    nb::gil_scoped_release released;
    const int n = n_;
    const CMap th(p_theta_.data(), n), tj(p_tau_j_.data(), n), xd(p_xd_.data(), 4 * n), taud(p_taud_.data(), n);
    pending_ = false;
    finish_cycle(th, tj, xd, taud, out.data(), p_smin_, p_singular_);
  }

  void set_no_controller() { law_ = Law::None; }

  // MotorPD and FullStateController ((13)): tau = F (x_d - xi) + tau_d, F = state_feedback_matrix(k_rows)
  void set_state_feedback(const In2& F) {
    need(F, n_, 4 * n_, "F");
    F_ = to_mat(F);
    law_ = Law::StateFeedback;
  }

  // AlbuSchaefferController._apply with these gains (a new design or a run-time change); the
  // schedule, the cycle counter and the cached reference q2d survive it, as in Python
  void set_albu_gains(const In1& K, const In1& kP, const In1& kD, const In1& kT, const In1& kS, bool torque_sensor) {
    for (const In1* a : {&K, &kP, &kD, &kT, &kS}) need(*a, n_, "gain");
    if (law_ != Law::AlbuSchaeffer) {  // a fresh controller: its reference cache starts empty
      have_q2d_ = false;
      albu_calls_ = 0;
    }
    law_ = Law::AlbuSchaeffer;
    Ka_ = to_vec(K);
    sensor_ = torque_sensor;
    apply_albu(to_vec(kP), to_vec(kD), to_vec(kT), to_vec(kS));
  }

  // GainSchedule (Fig. 7): m_grid (n x G), gains (n x 4G: per joint, G rows of (k_P, k_D, k_T, k_S)
  // flattened); evaluated every 10th controller call at m_ii of the estimated link position
  void set_schedule(const In2& m_grid, const In2& gains) {
    const Index G = static_cast<Index>(m_grid.shape(1));
    need(m_grid, n_, G, "m_grid");
    need(gains, n_, 4 * G, "schedule gains");
    if (G < 1) throw std::invalid_argument("a gain schedule needs at least one grid point");
    grid_ = Eigen::Map<const RowMat>(m_grid.data(), n_, G);
    sched_ = Eigen::Map<const RowMat>(gains.data(), n_, 4 * G);
    // per joint and gain, the G values contiguous (np.interp's fp)
    sched_fp_.resize(n_ * 4, G);
    for (int i = 0; i < n_; ++i)
      for (int j = 0; j < 4; ++j)
        for (Index g = 0; g < G; ++g) sched_fp_(i * 4 + j, g) = sched_(i, g * 4 + j);
    sched_x_ = RowMat(grid_);
    scheduled_ = true;
  }

  void clear_schedule() { scheduled_ = false; }

  std::tuple<Vec, Vec, Vec, Vec> albu_gains() const { return {kP_, kD_, kT_, kS_}; }

  // One cycle, EstimationControl.step: out = (xi 4n, ddq n, tau_cmd n, tau n, tau_f n, sigma_min, singular)
  // flags: 1 = tau_applied_prev given (else the last controller torque), 2 = ddq given (the ideal observer),
  // 4 = the accelerometer flagged or absent (fused kinds: encoder and torque alone this cycle).
  // Returns why the cycle stopped before its controller (out holds the estimate) until Python
  // re-designs and calls finish: 1 = fused_k's K_hat moved at this block's end, 2 = the cycle that
  // stop_after named (an off-cycle re-design is due), 0 = it ran to the end.
  int step(const In1& theta, const In1& tau_j, const In1& acc, const In1& x_d, const In1& tau_d,
            const In1& tau_applied_prev, const In1& ddq_given, Out1 out, int flags) {
    const int n = n_;
    need(theta, n, "theta");
    need(tau_j, n, "tau_j");
    need(acc, 3, "acc");
    need(x_d, 4 * n, "x_d");
    need(tau_d, n, "tau_d");
    need(tau_applied_prev, n, "tau_applied_prev");
    need(ddq_given, n, "ddq");
    if (static_cast<Index>(out.shape(0)) != 8 * n + 2) throw std::invalid_argument("out: expected 8 n + 2 numbers");
    if (pending_) throw std::logic_error("step: the last cycle waits for finish (its controller)");
    nb::gil_scoped_release released;
    const CMap th(theta.data(), n), tj(tau_j.data(), n), a(acc.data(), 3), xd(x_d.data(), 4 * n),
        taud(tau_d.data(), n), applied(tau_applied_prev.data(), n), ddq_in(ddq_given.data(), n);
    return cycle(th, tj, a, xd, taud, applied, ddq_in, out.data(), flags, true);
  }

  // The cycle itself, timed in the native harness with the given inputs repeated (ns per cycle,
  // mean of reps): what ``step`` costs without the call from Python. It runs the engine on: its
  // state is not the one it had (benchmarks only).
  double time_step_ns(const In1& theta, const In1& tau_j, const In1& acc, const In1& x_d, const In1& tau_d,
                      long reps) {
    const int n = n_;
    need(theta, n, "theta");
    need(tau_j, n, "tau_j");
    need(acc, 3, "acc");
    need(x_d, 4 * n, "x_d");
    need(tau_d, n, "tau_d");
    const CMap th(theta.data(), n), tj(tau_j.data(), n), a(acc.data(), 3), xd(x_d.data(), 4 * n),
        taud(tau_d.data(), n), z(zero_.data(), n);
    Vec out(8 * n + 2), applied = Vec::Zero(n);
    const CMap ap(applied.data(), n);
    nb::gil_scoped_release released;
    const auto t0 = std::chrono::steady_clock::now();
    for (long r = 0; r < reps; ++r) cycle(th, tj, a, xd, taud, ap, z, out.data(), 1, false);
    const auto t1 = std::chrono::steady_clock::now();
    return std::chrono::duration<double, std::nano>(t1 - t0).count() / static_cast<double>(reps);
  }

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
      observe(th, a, (flags & 2) ? &ddq_in : nullptr, smin, singular);
    }
    finish_cycle(th, tj, xd, taud, o, smin, singular);
    return 0;
  }

  void finish_cycle(const CMap& th, const CMap& tj, const CMap& xd, const CMap& taud, double* o, double smin,
                    bool singular) {
    const int n = n_;
    control(th, tj, xd, taud);
    if (friction_on_) {
      friction(xi_, tau_f_);
    } else {
      tau_f_.setZero();
    }
    tau_f_prev_ = tau_f_;
    u_obs_prev_ = tau_;
    Eigen::Map<Vec>(o, 4 * n) = xi_;
    Eigen::Map<Vec>(o + 4 * n, n) = ddq_;
    Eigen::Map<Vec>(o + 5 * n, n) = tau_ + tau_f_;
    Eigen::Map<Vec>(o + 6 * n, n) = tau_;
    Eigen::Map<Vec>(o + 7 * n, n) = tau_f_;
    o[8 * n] = smin;
    o[8 * n + 1] = singular ? 1.0 : 0.0;
  }

  // The bare Pinocchio calls a cycle needs, timed here (ns per call, mean of reps): (10)'s kinematics
  // (forward kinematics with q'' = 0, the frame placement, its classical acceleration, the joint
  // Jacobians, the frame Jacobian); with gravity: g(q) as Albu-Schaeffer's reference needs it
  // during a move; with crba: M(q) as the schedule needs it (every 10th cycle: counted as 1/10)
  double time_pinocchio_ns(const In1& q, const In1& dq, long reps, bool gravity, bool crba) {
    need(q, n_, "q");
    need(dq, n_, "dq");
    const Vec qv = to_vec(q), dqv = to_vec(dq);
    nb::gil_scoped_release released;
    double sink = 0.0;
    const auto t0 = std::chrono::steady_clock::now();
    for (long r = 0; r < reps; ++r) {
      pinocchio::forwardKinematics(model_, data_bench_, qv, dqv, zero_);
      pinocchio::updateFramePlacement(model_, data_bench_, frame_);
      const auto acc = pinocchio::getFrameClassicalAcceleration(model_, data_bench_, frame_, pinocchio::LOCAL);
      pinocchio::computeJointJacobians(model_, data_bench_);
      J_.setZero();
      pinocchio::getFrameJacobian(model_, data_bench_, frame_, pinocchio::LOCAL, J_);
      sink += acc.linear()[0] + J_(0, 0);
      if (gravity) sink += pinocchio::computeGeneralizedGravity(model_, data_bench_, qv)[0];
      if (crba && r % 10 == 0) sink += pinocchio::crba(model_, data_bench_, qv)(0, 0);
    }
    const auto t1 = std::chrono::steady_clock::now();
    sink_ = sink;
    return std::chrono::duration<double, std::nano>(t1 - t0).count() / static_cast<double>(reps);
  }

 private:
  // (10): W_A = (9) at q'' = 0 (specific force: classical acceleration minus R^T g), T_A the linear
  // rows of the frame Jacobian, both in the sensor frame (AccelerometerKinematics.jacobians)
  void kinematics(const Vec& q, const Vec& dq, Eigen::Vector3d& W) {
    accelerometer_kinematics(model_, data_obs_, frame_, gravity_, q, dq, zero_, J_, W);
  }

  // (11): q'' = T_A^+ (y2' - W_A), damped least squares below sigma_min_threshold
  void ddq_from_accelerometer(const CMap& acc, const Vec& q, const Vec& dq, double& smin, bool& singular) {
    const int n = n_;
    Eigen::Vector3d W;
    kinematics(q, dq, W);
    double r[3] = {acc[0] - W[0], acc[1] - W[1], acc[2] - W[2]};
    double x[6] = {0, 0, 0, 0, 0, 0};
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

  // AccelerationObserver.update: the prediction with last cycle's q'' (T_A, W_A at the predicted
  // state), corrected by the FOH input of the q'' measured now
  void observe(const CMap& theta, const CMap& acc, const CMap* ddq_given, double& smin, bool& singular) {
    const int n = n_;
    if (have_prev_) {
      z_ << xi_, u_obs_, v_prev_, theta, v_prev_.tail(n);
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

  // FrictionCompensation ((4), smoothed): tau_F = (c + a |K (theta - q)|) tanh(theta' / band) + v theta'
  void friction(const Vec& xi, Vec& out) const {
    const int n = n_;
    for (int i = 0; i < n; ++i) {
      const double w = xi[2 * n + i], th = xi[i], qq = xi[n + i];
      out[i] = (fc_[i] + fa_[i] * std::abs(K_[i] * (th - qq))) * std::tanh(w / band_) + fv_[i] * w;
    }
  }

  // AlbuSchaefferController._apply: (14) as one matrix on (q1, q2, q1', q2'), tau = K (q1 - q2)
  using VecRef = Eigen::Ref<const Vec>;  // a view: the schedule's gains go in without a temporary
  void apply_albu(const VecRef& kP, const VecRef& kD, const VecRef& kT, const VecRef& kS) {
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

  void control(const CMap& theta, const CMap& tau_j, const CMap& x_d, const CMap& tau_d) {
    (void)theta;
    const int n = n_;
    if (law_ == Law::None) {
      tau_.setZero();
      return;
    }
    if (law_ == Law::StateFeedback) {
      err_ = x_d - xi_;
      tau_ = tau_d;
      tau_.noalias() += F_ * err_;
      return;
    }
    // Albu-Schaeffer (14); the schedule of Fig. 7 every 10th call, at m_ii(q) of the estimate
    if (scheduled_ && albu_calls_ % 10 == 0) {
      q_ = xi_.segment(n, n);
      const auto& M = pinocchio::crba(model_, data_ctl_, q_);
      for (int i = 0; i < n; ++i) mdiag_[i] = M(i, i);
      const int G = static_cast<int>(sched_x_.cols());
      for (int i = 0; i < n; ++i) {
        const double* xp = sched_x_.row(i).data();
        sg_[0][i] = interp(mdiag_[i], xp, sched_fp_.row(i * 4 + 0).data(), G);
        sg_[1][i] = interp(mdiag_[i], xp, sched_fp_.row(i * 4 + 1).data(), G);
        sg_[2][i] = interp(mdiag_[i], xp, sched_fp_.row(i * 4 + 2).data(), G);
        sg_[3][i] = interp(mdiag_[i], xp, sched_fp_.row(i * 4 + 3).data(), G);
      }
      apply_albu(Eigen::Map<const Vec>(sg_[0], n), Eigen::Map<const Vec>(sg_[1], n),
                 Eigen::Map<const Vec>(sg_[2], n), Eigen::Map<const Vec>(sg_[3], n));
    }
    ++albu_calls_;
    // reference (17): q1d = q2d + K^-1 g(q2d), cached while q2d is unchanged (compared exactly)
    const auto q2d = x_d.segment(n, n);
    if (!have_q2d_ || !(q2d.array() == q2d_key_.array()).all()) {
      q2d_key_ = q2d;
      have_q2d_ = true;
      g_d_ = pinocchio::computeGeneralizedGravity(model_, data_ctl_, q2d_key_);
      q1d_ = q2d_key_ + (g_d_.array() / Ka_.array()).matrix();
      offset_valid_ = false;
    }
    if (!offset_valid_) {
      offset_ = (kP_.array() * q1d_.array() + (Ka_.array() + kT_.array()) / Ka_.array() * g_d_.array()).matrix();
      offset_valid_ = true;
    }
    tau_ = offset_;
    tau_.noalias() += F_ * xi_;
    if (sensor_) tau_ += (tau_gain_.array() * tau_j.array()).matrix();
  }

  void need_fused() const {
    if (!fused_) throw std::logic_error("the cycle runs observer (12): no fused estimator set (set_fused)");
  }
  void need_stiff() const {
    if (!stiff_) throw std::logic_error("no stiffness estimate set (set_stiffness)");
  }

  int n_;
  pinocchio::Model model_;
  pinocchio::Data data_obs_, data_ctl_, data_bench_;
  pinocchio::FrameIndex frame_;
  double thr_, band_;
  bool friction_on_;
  Eigen::Vector3d gravity_;
  Mat transition_, g1_y2_;
  Vec fc_, fa_, fv_, K_;
  Vec xi_, pred_, z_, v_prev_, zero_, ddq_, dy2_, q_, dq_, u_obs_prev_, tau_f_prev_, u_obs_, tau_, tau_f_, err_;
  pinocchio::Data::Matrix6x J_;
  bool have_prev_ = false;
  long singular_cycles_ = 0;
  Law law_ = Law::None;
  Mat F_;
  // Albu-Schaeffer
  Vec Ka_, kP_, kD_, kT_, kS_, offset_, tau_gain_, q2d_key_, g_d_, q1d_, mdiag_;
  bool sensor_ = false, offset_valid_ = false, have_q2d_ = false, scheduled_ = false;
  long albu_calls_ = 0;
  RowMat grid_, sched_, sched_x_, sched_fp_;
  double sg_[4][16] = {};  // the scheduled (k_P, k_D, k_T, k_S), n <= 16
  double sink_ = 0.0;
  // the fused estimator (issue 12) and fused_k's stiffness estimate, where set
  std::unique_ptr<FusedCore> fused_;
  std::unique_ptr<StiffCore> stiff_;
  bool pending_ = false, p_singular_ = false;
  int stop_in_ = 0;
  double p_smin_ = 0.0;
  Vec p_theta_, p_tau_j_, p_xd_, p_taud_;
};

NB_MODULE(_native, m) {
  m.doc() = "The gateway's cycle: observer (12) + controller + friction compensation (4), one call per cycle";
  nb::class_<GatewayCycle>(m, "GatewayCycle")
      .def(nb::init<const std::string&, int, int, const In2&, const In2&, double, const In1&, const In1&,
                    const In1&, const In1&, double, bool>(),
           nb::arg("model_text"), nb::arg("accel_frame_id"), nb::arg("n"), nb::arg("transition"), nb::arg("g1_y2"),
           nb::arg("sigma_min_threshold"), nb::arg("coulomb"), nb::arg("torque_coeff"), nb::arg("viscous"),
           nb::arg("K"), nb::arg("velocity_band"), nb::arg("friction_compensation"))
      .def_prop_ro("n", &GatewayCycle::n)
      .def_prop_ro("singular_cycles", &GatewayCycle::singular_cycles)
      .def_prop_ro("law", &GatewayCycle::law)
      .def_prop_ro("model_cycles", &GatewayCycle::model_cycles)
      .def_prop_ro("fused", &GatewayCycle::fused)
      .def("set_fused", &GatewayCycle::set_fused, nb::arg("prior_w"), nb::arg("fast_accel"), nb::arg("fast_model"),
           nb::arg("L_accel"), nb::arg("H_accel"), nb::arg("L_model"), nb::arg("H_model"), nb::arg("M0"),
           nb::arg("SB"), nb::arg("ST"), nb::arg("has_S"), nb::arg("link_rows"), nb::arg("accel_joints"),
           nb::arg("rest_calibration"))
      .def("set_fused_state", &GatewayCycle::set_fused_state, nb::arg("z"))
      .def("fused_state", &GatewayCycle::fused_state)
      .def("stop_after", &GatewayCycle::stop_after, nb::arg("cycles"))
      .def("set_stiffness", &GatewayCycle::set_stiffness, nb::arg("block_map"), nb::arg("joints"), nb::arg("block"),
           nb::arg("c0"), nb::arg("weights"), nb::arg("lam_block"), nb::arg("noise_block"), nb::arg("K_nom"),
           nb::arg("lo"), nb::arg("hi"), nb::arg("kappa"), nb::arg("fit_min"), nb::arg("tol"), nb::arg("deadband"),
           nb::arg("settle"), nb::arg("steady"))
      .def("stiffness_sums", &GatewayCycle::stiffness_sums)
      .def("stiffness_K_hat", &GatewayCycle::stiffness_K_hat)
      .def("stiffness_flags", &GatewayCycle::stiffness_flags)
      .def("finish", &GatewayCycle::finish, nb::arg("out").noconvert())
      .def("reset", &GatewayCycle::reset, nb::arg("xi0"))
      .def("set_no_controller", &GatewayCycle::set_no_controller)
      .def("set_state_feedback", &GatewayCycle::set_state_feedback, nb::arg("F"))
      .def("set_albu_gains", &GatewayCycle::set_albu_gains, nb::arg("K"), nb::arg("kP"), nb::arg("kD"), nb::arg("kT"),
           nb::arg("kS"), nb::arg("torque_sensor"))
      .def("set_schedule", &GatewayCycle::set_schedule, nb::arg("m_grid"), nb::arg("gains"))
      .def("clear_schedule", &GatewayCycle::clear_schedule)
      .def("albu_gains", &GatewayCycle::albu_gains)
      .def("step", &GatewayCycle::step, nb::arg("theta"), nb::arg("tau_j"), nb::arg("acc"), nb::arg("x_d"),
           nb::arg("tau_d"), nb::arg("tau_applied_prev"), nb::arg("ddq"), nb::arg("out").noconvert(), nb::arg("flags"))
      .def("time_step_ns", &GatewayCycle::time_step_ns, nb::arg("theta"), nb::arg("tau_j"), nb::arg("acc"),
           nb::arg("x_d"), nb::arg("tau_d"), nb::arg("reps"))
      .def("time_pinocchio_ns", &GatewayCycle::time_pinocchio_ns, nb::arg("q"), nb::arg("dq"), nb::arg("reps"),
           nb::arg("gravity") = false, nb::arg("crba") = false);
  { void bind_assembler(nb::module_&); bind_assembler(m); }  // gateway/native/assembler.cpp: CycleAssemblerCore
}
