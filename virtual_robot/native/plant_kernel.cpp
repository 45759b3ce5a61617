// The plant cycle of virtual_robot/plant.py and the deterministic sensor model of
// virtual_robot/sensors.py, operation for operation (see plant_kernel.hpp).
#include "plant_kernel.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>

#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>

namespace elastic_hil::plant {

namespace {

constexpr int kMaxEventsPerSubstepPerJoint = 2;  // plant.MAX_EVENTS_PER_SUBSTEP_PER_JOINT
// plant.ABA_CONVENTION: Pinocchio's ABA with the spatial quantities in the world frame, the same
// algorithm as LOCAL to rounding and 20-25 % fewer ns on these chains (fused.hpp does the same)
constexpr pinocchio::Convention kAbaConvention = pinocchio::Convention::WORLD;

double sign(double v) { return v > 0.0 ? 1.0 : (v < 0.0 ? -1.0 : 0.0); }  // np.sign (0 at 0)

void check_size(const Vec& v, int n, const char* what) {
  if (v.size() != n) throw std::invalid_argument(std::string(what) + ": expected " + std::to_string(n) + " values, got " + std::to_string(v.size()));
}

}  // namespace

PlantKernel::PlantKernel(const PlantParams& p) : p_(p) {
  model_ = model_from_text(p.model_text);
  n_ = model_.nv;
  const int n = n_;
  for (auto [v, what] : {std::pair{&p.B, "B"}, {&p.K, "K"}, {&p.D, "D"}, {&p.torque_limit_nm, "torque_limit_nm"},
                         {&p.friction.coulomb_nm, "coulomb_nm"}, {&p.friction.torque_coeff, "torque_coeff"},
                         {&p.friction.viscous_nms_per_rad, "viscous_nms_per_rad"}, {&p.friction.stiction_nm, "stiction_nm"},
                         {&p.friction.stribeck_velocity_rad_s, "stribeck_velocity_rad_s"}})
    check_size(*v, n, what);
  if (p.S.rows() != n || p.S.cols() != n) throw std::invalid_argument("S: expected an n x n matrix");
  if (p.substeps < 1 || !(p.cycle_hz > 0.0)) throw std::invalid_argument("substeps >= 1 and cycle_hz > 0 required");
  if (!p.gravity) model_.gravity.linear().setZero();
  Binv_ = p.B.cwiseInverse();
  coupled_ = (p.S.array() != 0.0).any();
  // S B^-1 (B diagonal) and S B^-1 S^T; the latter diagonal -> ABA with a negative "armature"
  // solves (M - S B^-1 S^T) q'' = ... in O(n) (plant.py: np.allclose, atol 1e-8, off the diagonal)
  SB_ = p.S * Binv_.asDiagonal();
  ST_ = p.S.transpose();
  const Mat SBS = SB_ * p.S.transpose();
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < n; ++j)
      if (i != j && std::abs(SBS(i, j)) > 1e-8) diagonal_schur_ = false;
  aba_model_ = model_;
  if (coupled_ && diagonal_schur_) aba_model_.armature = model_.armature - SBS.diagonal();
  data_ = pinocchio::Data(model_);
  aba_data_ = pinocchio::Data(aba_model_);
  h_ = 1.0 / (p.cycle_hz * p.substeps);
  x_ = xs_ = Vec::Zero(4 * n);
  tau_f_ = tau_m_ = tau_motor_ = b_m_ = c_ = q_ = v_ = tau_ = ddq_w_ = tj_ = r_m_ = Vec::Zero(n);
  k_ = Vec::Zero(16 * n);
  M_ = A_ = Mat::Zero(n, n);
  lu_ = Eigen::PartialPivLU<Mat>(n);
  free_ = armature_free_ = Eigen::Array<bool, Eigen::Dynamic, 1>::Constant(n, true);
  direction_ = breakaway_ = SBf_col_ = tau_c0_ = tau_c4_ = tf_w_ = Vec::Zero(n);
  base_armature_ = model_.armature;
  k1_ = kw_ = k2_ = k3_ = xw_ = xe_ = x4_ = Vec::Zero(4 * n);
}

void PlantKernel::friction_torque(const double* dtheta, const double* tj, const double* tau_drive) {
  // Albu-Schaeffer (4) with the stick band of friction.friction_torque, element for element.
  const Friction& fr = p_.friction;
  for (int i = 0; i < n_; ++i) {
    const double abs_tj = std::abs(tj[i]);
    const double coulomb = fr.coulomb_nm[i] + fr.torque_coeff[i] * abs_tj;
    const double static_max = fr.stiction_nm[i] + fr.torque_coeff[i] * abs_tj;
    const double vs = std::max(fr.stribeck_velocity_rad_s[i], 1e-9);
    const double r = dtheta[i] / vs;
    const double sliding = (coulomb + (fr.stiction_nm[i] - fr.coulomb_nm[i]) * std::exp(-(r * r))) * sign(dtheta[i]) +
                           fr.viscous_nms_per_rad[i] * dtheta[i];
    const double stop = tau_drive[i] + p_.B[i] * dtheta[i] / h_;  // friction that zeroes theta' after h
    const double eps = static_max * h_ / p_.B[i];
    const bool in_band = std::abs(dtheta[i]) <= eps;
    const double stick = std::min(std::max(stop, -static_max), static_max);
    tau_f_[i] = in_band ? stick : sliding;
  }
}

void PlantKernel::derivative(const Vec& xs, double* k) {
  // One RK4 stage of plant._rk4: x' = (q', theta', q'', theta'') of De Luca (2) ((1) when S = 0).
  const int n = n_;
  const double* q = xs.data();
  const double* th = q + n;
  const double* dq = q + 2 * n;
  const double* dth = q + 3 * n;
  for (int i = 0; i < n; ++i) {
    // tau_J = K (theta - q) + D (theta' - q'), as the row block Kx acting on x
    tj_[i] = ((-p_.K[i] * q[i] + p_.K[i] * th[i]) + -p_.D[i] * dq[i]) + p_.D[i] * dth[i];
    q_[i] = q[i];
    v_[i] = dq[i];
  }
  std::copy(dq, dq + 2 * n, k);  // (q', theta')
  if (coupled_) {
    // (M - S B^-1 S^T) q'' = (I + S B^-1) tau_J - S B^-1 tau_motor - n(q, q')
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int j = 0; j < n; ++j) s += SB_(i, j) * tj_[j];
      tau_[i] = (tj_[i] + s) - c_[i];
    }
    const Vec& a = pinocchio::aba(aba_model_, aba_data_, q_, v_, tau_, kAbaConvention);
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int j = 0; j < n; ++j) s += ST_(i, j) * a[j];
      k[2 * n + i] = a[i];
      k[3 * n + i] = (b_m_[i] - Binv_[i] * tj_[i]) - Binv_[i] * s;
    }
  } else {
    const Vec& a = pinocchio::aba(aba_model_, aba_data_, q_, v_, tj_, kAbaConvention);
    for (int i = 0; i < n; ++i) {
      k[2 * n + i] = a[i];
      k[3 * n + i] = b_m_[i] - Binv_[i] * tj_[i];
    }
  }
}

void PlantKernel::accelerations(const Vec& xs, const double* tau_motor, double* ddq_out, double* ddth_out) {
  // plant.accelerations: (q'', theta'') of De Luca (2) ((1) when S = 0); tau_motor = tau_m - tau_F.
  const int n = n_;
  const double* q = xs.data();
  const double* th = q + n;
  const double* dq = q + 2 * n;
  const double* dth = q + 3 * n;
  for (int i = 0; i < n; ++i) {
    tj_[i] = p_.K[i] * (th[i] - q[i]) + p_.D[i] * (dth[i] - dq[i]);
    r_m_[i] = tau_motor[i] - tj_[i];
    q_[i] = q[i];
    v_[i] = dq[i];
  }
  if (!coupled_) {
    const Vec& a = pinocchio::aba(model_, data_, q_, v_, tj_, kAbaConvention);
    for (int i = 0; i < n; ++i) {
      ddq_out[i] = a[i];
      ddth_out[i] = r_m_[i] * Binv_[i];
    }
    return;
  }
  if (diagonal_schur_) {
    // (M - S B^-1 S^T) q'' = tau_J - n(q, q') - S B^-1 r_m
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int j = 0; j < n; ++j) s += SB_(i, j) * r_m_[j];
      tau_[i] = tj_[i] - s;
    }
    const Vec& a = pinocchio::aba(aba_model_, aba_data_, q_, v_, tau_, kAbaConvention);
    for (int i = 0; i < n; ++i) ddq_w_[i] = a[i];
  } else {
    pinocchio::crba(model_, data_, q_);
    M_ = data_.M.triangularView<Eigen::Upper>();
    M_.triangularView<Eigen::StrictlyLower>() = M_.transpose();
    const Vec& nle = pinocchio::nonLinearEffects(model_, data_, q_, v_);
    A_.noalias() = SB_ * p_.S.transpose();
    A_ = M_ - A_;
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int j = 0; j < n; ++j) s += SB_(i, j) * r_m_[j];
      tau_[i] = (tj_[i] - nle[i]) - s;
    }
    lu_.compute(A_);
    ddq_w_ = lu_.solve(tau_);
  }
  for (int i = 0; i < n; ++i) {
    double s = 0.0;
    for (int j = 0; j < n; ++j) s += ST_(i, j) * ddq_w_[j];
    ddq_out[i] = ddq_w_[i];
    ddth_out[i] = Binv_[i] * (r_m_[i] - s);
  }
}

void PlantKernel::rk4(double h) {
  // Classical RK4 on x = (q, theta, q', theta') with tau_motor held (zero-order hold), plant._rk4.
  const int m = 4 * n_;
  const bool generic = coupled_ && !diagonal_schur_;
  if (!generic) {
    for (int i = 0; i < n_; ++i) b_m_[i] = Binv_[i] * tau_motor_[i];
    for (int i = 0; i < n_; ++i) {
      double s = 0.0;
      for (int j = 0; j < n_; ++j) s += SB_(i, j) * tau_motor_[j];
      c_[i] = s;
    }
  }
  const double steps[4] = {0.5 * h, 0.5 * h, h, 0.0};
  xs_ = x_;
  for (int s = 0; s < 4; ++s) {
    double* ks = k_.data() + s * m;
    if (generic) {  // _rk4_generic: f(z) = (z[2n:], accelerations(z))
      std::copy(xs_.data() + 2 * n_, xs_.data() + 4 * n_, ks);
      accelerations(xs_, tau_motor_.data(), ks + 2 * n_, ks + 3 * n_);
    } else {
      derivative(xs_, ks);
    }
    if (steps[s] != 0.0)
      for (int i = 0; i < m; ++i) xs_[i] = x_[i] + steps[s] * ks[i];
  }
  const double* k0 = k_.data();
  const double* k1 = k0 + m;
  const double* k2 = k1 + m;
  const double* k3 = k2 + m;
  const double w = h / 6.0;
  for (int i = 0; i < m; ++i) x_[i] = x_[i] + w * (((k0[i] + 2.0 * k1[i]) + 2.0 * k2[i]) + k3[i]);
}

void PlantKernel::derivative_events(const double* x, double* k, double* tau_c) {
  // plant._derivative: x' of (2) ((1) when S = 0), sliding friction (4) in direction_ on the free
  // motors, the stuck ones held (theta'' = 0); tau_c = the torque that holds each motor still.
  const int n = n_;
  const Friction& fr = p_.friction;
  const double* q = x;
  const double* th = x + n;
  const double* dq = x + 2 * n;
  const double* dth = x + 3 * n;
  for (int i = 0; i < n; ++i) {
    tj_[i] = ((-p_.K[i] * q[i] + p_.K[i] * th[i]) + -p_.D[i] * dq[i]) + p_.D[i] * dth[i];
    double tau_f = 0.0;
    if (p_.friction_enabled) {  // friction.sliding_friction
      const double vs = std::max(fr.stribeck_velocity_rad_s[i], 1e-9);
      const double r = dth[i] / vs;
      const double level = (fr.coulomb_nm[i] + fr.torque_coeff[i] * std::abs(tj_[i])) +
                           (fr.stiction_nm[i] - fr.coulomb_nm[i]) * std::exp(-(r * r));
      tau_f = level * direction_[i] + fr.viscous_nms_per_rad[i] * dth[i];
    }
    r_m_[i] = free_[i] ? (tau_m_[i] - tau_f) - tj_[i] : 0.0;
    q_[i] = q[i];
    v_[i] = dq[i];
  }
  std::copy(dq, dq + 2 * n, k);
  if (!coupled_) {
    const Vec& a = pinocchio::aba(model_, data_, q_, v_, tj_, kAbaConvention);
    for (int i = 0; i < n; ++i) {
      k[2 * n + i] = a[i];
      k[3 * n + i] = Binv_[i] * r_m_[i];
      tau_c[i] = tau_m_[i] - tj_[i];
    }
    return;
  }
  // S B^-1 with the stuck motors' columns zeroed: S_F B^-1; the Schur complement M - S_F B^-1 S_F^T
  if (diagonal_schur_) {
    if (!armature_set_ || (armature_free_ != free_).any()) {
      for (int i = 0; i < n; ++i) {
        double s = 0.0;
        for (int j = 0; j < n; ++j) s += (free_[j] ? SB_(i, j) : 0.0) * p_.S(i, j);
        aba_model_.armature[i] = base_armature_[i] - s;
      }
      armature_free_ = free_;
      armature_set_ = true;
    }
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int j = 0; j < n; ++j) s += (free_[j] ? SB_(i, j) : 0.0) * r_m_[j];
      tau_[i] = tj_[i] - s;
    }
    const Vec& a = pinocchio::aba(aba_model_, aba_data_, q_, v_, tau_, kAbaConvention);
    for (int i = 0; i < n; ++i) ddq_w_[i] = a[i];
  } else {
    pinocchio::crba(model_, data_, q_);
    M_ = data_.M.triangularView<Eigen::Upper>();
    M_.triangularView<Eigen::StrictlyLower>() = M_.transpose();
    const Vec& nle = pinocchio::nonLinearEffects(model_, data_, q_, v_);
    for (int i = 0; i < n; ++i) {
      double s = 0.0;
      for (int j = 0; j < n; ++j) {
        double sbs = 0.0;
        for (int l = 0; l < n; ++l) sbs += (free_[l] ? SB_(i, l) : 0.0) * p_.S(j, l);
        A_(i, j) = M_(i, j) - sbs;
        s += (free_[j] ? SB_(i, j) : 0.0) * r_m_[j];
      }
      tau_[i] = (tj_[i] - nle[i]) - s;
    }
    lu_.compute(A_);
    ddq_w_ = lu_.solve(tau_);
  }
  for (int i = 0; i < n; ++i) {
    double s = 0.0;
    for (int j = 0; j < n; ++j) s += ST_(i, j) * ddq_w_[j];
    k[2 * n + i] = ddq_w_[i];
    k[3 * n + i] = free_[i] ? Binv_[i] * (r_m_[i] - s) : 0.0;
    tau_c[i] = (tau_m_[i] - tj_[i]) - s;
  }
}

void PlantKernel::contact(const double* x) {
  // plant._contact: the stick/slip decision of (4) at x into free_, direction_, k1_, tau_c0_.
  const int n = n_;
  const Friction& fr = p_.friction;
  const double* dth = x + 3 * n;
  for (int i = 0; i < n; ++i) {
    direction_[i] = breakaway_[i] != 0.0 ? breakaway_[i] : sign(dth[i]);
    free_[i] = !p_.friction_enabled || dth[i] != 0.0 || breakaway_[i] != 0.0;
  }
  derivative_events(x, k1_.data(), tau_c0_.data());
  for (int it = 0; it < n; ++it) {  // release the stuck motors whose holding torque exceeds the limit
    if (free_.all()) break;
    bool any = false;
    for (int i = 0; i < n; ++i) {
      // tj_ still holds tau_J at x (derivative_events at x was the last call)
      const double limit = fr.stiction_nm[i] + fr.torque_coeff[i] * std::abs(tj_[i]);
      if (!free_[i] && std::abs(tau_c0_[i]) > limit) {
        free_[i] = true;
        direction_[i] = sign(tau_c0_[i]);
        any = true;
      }
    }
    if (!any) break;
    derivative_events(x, k1_.data(), tau_c0_.data());
  }
}

void PlantKernel::rk4_stages(const double* x, double h, double* x_end) {
  // plant._rk4_stages: RK4 from k1_ (x' at x); x4_ = x + h k3 and tau_c4_ there (the break-away test).
  const int m = 4 * n_;
  for (int i = 0; i < m; ++i) xw_[i] = x[i] + (0.5 * h) * k1_[i];
  derivative_events(xw_.data(), k2_.data(), tau_c4_.data());
  for (int i = 0; i < m; ++i) xw_[i] = x[i] + (0.5 * h) * k2_[i];
  derivative_events(xw_.data(), k3_.data(), tau_c4_.data());
  for (int i = 0; i < m; ++i) x4_[i] = x[i] + h * k3_[i];
  derivative_events(x4_.data(), kw_.data(), tau_c4_.data());
  const double w = h / 6.0;
  for (int i = 0; i < m; ++i) x_end[i] = x[i] + w * (((k1_[i] + 2.0 * k2_[i]) + 2.0 * k3_[i]) + kw_[i]);
}

namespace {

double first_zero_crossing(double v0, double a0, double v1, double span) {
  // friction.first_zero_crossing: first root in (0, span] of the quadratic through v0, a0 (slope) and v1
  const double c = (v1 - v0 - a0 * span) / (span * span);
  const double best = v0 != v1 ? span * v0 / (v0 - v1) : span;
  if (c != 0.0) {
    const double disc = a0 * a0 - 4.0 * c * v0;
    if (disc >= 0.0) {
      const double r = std::sqrt(disc);
      double t0 = (-a0 - r) / (2.0 * c), t1 = (-a0 + r) / (2.0 * c);
      if (t1 < t0) std::swap(t0, t1);
      if (0.0 < t0 && t0 <= span) return t0;
      if (0.0 < t1 && t1 <= span) return t1;
    }
  } else if (a0 != 0.0 && 0.0 < -v0 / a0 && -v0 / a0 <= span) {
    return -v0 / a0;
  }
  return std::min(std::max(best, 0.0), span);
}

}  // namespace

void PlantKernel::substep_events(double h) {
  // plant._substep_events: RK4 with sliding friction in every stage, split at the first located event
  const int n = n_;
  const Friction& fr = p_.friction;
  double remaining = h;
  for (int ev = 0; ev < kMaxEventsPerSubstepPerJoint * n; ++ev) {
    for (int i = 0; i < n; ++i)
      if (x_[3 * n + i] != 0.0) breakaway_[i] = 0.0;  // a break-away is over once the motor moves
    contact(x_.data());
    rk4_stages(x_.data(), remaining, xe_.data());
    if (!p_.friction_enabled) {
      x_ = xe_;
      return;
    }
    double t_event = remaining, breakaway_sign = 0.0;
    int joint = -1, kind = 0;
    for (int j = 0; j < n; ++j) {  // reversal: theta' changed sign
      if (free_[j] && direction_[j] * xe_[3 * n + j] < 0.0) {
        const double t = first_zero_crossing(x_[3 * n + j], k1_[3 * n + j], xe_[3 * n + j], remaining);
        if (t < t_event) { t_event = t; joint = j; kind = 1; }
      }
    }
    if (!free_.all()) {  // break-away: the holding torque at the last stage over the limit
      for (int j = 0; j < n; ++j) {
        if (free_[j]) continue;
        const double tj0 = ((-p_.K[j] * x_[j] + p_.K[j] * x_[n + j]) + -p_.D[j] * x_[2 * n + j]) + p_.D[j] * x_[3 * n + j];
        const double tj4 = ((-p_.K[j] * x4_[j] + p_.K[j] * x4_[n + j]) + -p_.D[j] * x4_[2 * n + j]) + p_.D[j] * x4_[3 * n + j];
        const double e0 = std::abs(tau_c0_[j]) - (fr.stiction_nm[j] + fr.torque_coeff[j] * std::abs(tj0));
        const double e1 = std::abs(tau_c4_[j]) - (fr.stiction_nm[j] + fr.torque_coeff[j] * std::abs(tj4));
        if (e1 > 0.0) {
          const double t = remaining * (-e0 / (e1 - e0));  // linear in the holding torque
          if (t < t_event) { t_event = t; joint = j; kind = 2; breakaway_sign = sign(tau_c4_[j]); }
        }
      }
    }
    if (joint < 0 || !(t_event < remaining)) {
      x_ = xe_;
      return;
    }
    rk4_stages(x_.data(), t_event, xe_.data());
    x_ = xe_;
    if (kind == 1)
      x_[3 * n + joint] = 0.0;  // at the reversal: theta' = 0, (4) decides at the next start
    else
      breakaway_[joint] = breakaway_sign;
    remaining -= t_event;
  }
  contact(x_.data());
  rk4_stages(x_.data(), remaining, xe_.data());
  x_ = xe_;
}

void PlantKernel::step_cycle(const double* q, const double* theta, const double* dq, const double* dtheta,
                             const double* tau_cmd_nm, double* out) {
  const int n = n_;
  std::copy(q, q + n, x_.data());
  std::copy(theta, theta + n, x_.data() + n);
  std::copy(dq, dq + n, x_.data() + 2 * n);
  std::copy(dtheta, dtheta + n, x_.data() + 3 * n);
  for (int i = 0; i < n; ++i)  // np.clip(tau, -limit, limit)
    tau_m_[i] = std::min(std::max(tau_cmd_nm[i], -p_.torque_limit_nm[i]), p_.torque_limit_nm[i]);
  if (p_.friction_events) {
    breakaway_.setZero();
    for (int s = 0; s < p_.substeps; ++s) substep_events(h_);
    std::copy(x_.data(), x_.data() + 4 * n, out);
    breakaway_.setZero();
    contact(x_.data());  // the accelerations and friction (4) at the new state
    const Friction& fr = p_.friction;
    for (int i = 0; i < n; ++i) {
      out[4 * n + i] = k1_[2 * n + i];
      out[5 * n + i] = k1_[3 * n + i];
      double tau_f = 0.0;
      if (p_.friction_enabled) {
        if (free_[i]) {
          const double dth = x_[3 * n + i];
          const double tj = ((-p_.K[i] * x_[i] + p_.K[i] * x_[n + i]) + -p_.D[i] * x_[2 * n + i]) + p_.D[i] * dth;
          const double vs = std::max(fr.stribeck_velocity_rad_s[i], 1e-9);
          const double r = dth / vs;
          const double level = (fr.coulomb_nm[i] + fr.torque_coeff[i] * std::abs(tj)) +
                               (fr.stiction_nm[i] - fr.coulomb_nm[i]) * std::exp(-(r * r));
          tau_f = level * direction_[i] + fr.viscous_nms_per_rad[i] * dth;
        } else {
          tau_f = tau_c0_[i];
        }
      }
      tau_f_[i] = tau_f;
      out[6 * n + i] = tau_f;
    }
    std::copy(tau_m_.data(), tau_m_.data() + n, out + 7 * n);
    return;
  }
  for (int s = 0; s < p_.substeps; ++s) {
    if (p_.friction_enabled) {
      const double* q = x_.data();
      for (int i = 0; i < n; ++i) {
        tj_[i] = ((-p_.K[i] * q[i] + p_.K[i] * q[n + i]) + -p_.D[i] * q[2 * n + i]) + p_.D[i] * q[3 * n + i];
        r_m_[i] = tau_m_[i] - tj_[i];
      }
      friction_torque(x_.data() + 3 * n, tj_.data(), r_m_.data());
    }
    for (int i = 0; i < n; ++i) tau_motor_[i] = tau_m_[i] - tau_f_[i];
    rk4(h_);
  }
  std::copy(x_.data(), x_.data() + 4 * n, out);
  accelerations(x_, tau_motor_.data(), out + 4 * n, out + 5 * n);
  std::copy(tau_f_.data(), tau_f_.data() + n, out + 6 * n);
  std::copy(tau_m_.data(), tau_m_.data() + n, out + 7 * n);
}

SensorKernel::SensorKernel(const std::string& model_text, int accel_frame_id, const Vec& gear_ratio,
                           const Vec& encoder_counts_per_rev, double lsb_mps2, const Vec& K, const Vec& D)
    : model_(model_from_text(model_text)), K_(K), D_(D), lsb_(lsb_mps2) {
  n_ = model_.nv;
  check_size(gear_ratio, n_, "gear_ratio");
  check_size(K, n_, "K");
  check_size(D, n_, "D");
  check_size(encoder_counts_per_rev, n_, "encoder_counts_per_rev");
  if (accel_frame_id < 0 || accel_frame_id >= static_cast<int>(model_.nframes))
    throw std::invalid_argument("accel_frame_id: no such frame in the model");
  if (!(lsb_mps2 > 0.0)) throw std::invalid_argument("lsb_mps2 must be > 0");
  frame_ = static_cast<pinocchio::FrameIndex>(accel_frame_id);
  data_ = pinocchio::Data(model_);
  rad_per_count_ = Vec(n_);
  for (int i = 0; i < n_; ++i) rad_per_count_[i] = 2.0 * M_PI / (gear_ratio[i] * encoder_counts_per_rev[i]);
  gravity_ = model_.gravity.linear();
  q_ = v_ = a_ = Vec::Zero(n_);
  acc_bias_.assign(3, 0.0);
  tau_offset_.assign(n_, 0.0);
  zeros_.assign(std::max(n_, 3), 0.0);
}

void SensorKernel::set_offsets(const double* acc_bias, const double* tau_offset) {
  std::copy(acc_bias, acc_bias + 3, acc_bias_.begin());
  std::copy(tau_offset, tau_offset + n_, tau_offset_.begin());
}

void SensorKernel::set_noise(const double* acc_noise, const double* tau_noise, long rows) {
  // once per noise block (sensors.NOISE_BLOCK_CYCLES cycles), not per cycle
  acc_noise_.assign(acc_noise, acc_noise + 3 * rows);
  tau_noise_.assign(tau_noise, tau_noise + n_ * rows);
  noise_rows_ = rows;
}

void SensorKernel::sample_state(const double* plant_out, long row, double range_mps2, double* out) {
  const int n = n_;
  const double* acc_noise = row < 0 ? zeros_.data() : acc_noise_.data() + 3 * row;
  const double* tau_noise = row < 0 ? zeros_.data() : tau_noise_.data() + n * row;
  sample(plant_out, plant_out + n, plant_out + 2 * n, plant_out + 3 * n, plant_out + 4 * n, nullptr,
         plant_out + 7 * n, acc_noise, tau_noise, acc_bias_.data(), tau_offset_.data(), range_mps2, out);
}

void SensorKernel::sample(const double* q, const double* theta, const double* dq, const double* dtheta,
                          const double* ddq, const double* tau_j, const double* tau_m, const double* acc_noise,
                          const double* tau_noise, const double* acc_bias, const double* tau_offset,
                          double range_mps2, double* out) {
  const int n = n_;
  double* tau_j_out = out + 5 * n;
  if (tau_j == nullptr) {  // the state's tau_J, De Luca (1)
    for (int i = 0; i < n; ++i) tau_j_out[i] = K_[i] * (theta[i] - q[i]) + D_[i] * (dtheta[i] - dq[i]);
    tau_j = tau_j_out;
  }
  // the truth's copies (sensors.Truth: theta, q, theta', q', q'', tau_J, tau_m)
  for (const double* a : {theta, q, dtheta, dq, ddq, tau_j, tau_m}) {
    if (a != out) std::copy(a, a + n, out);  // tau_J computed above is in place already
    out += n;
  }
  measure(q, theta, dq, ddq, tau_j, acc_noise, tau_noise, acc_bias, tau_offset, range_mps2, out);
}

void SensorKernel::measure(const double* q, const double* theta, const double* dq, const double* ddq,
                           const double* tau_j, const double* acc_noise, const double* tau_noise,
                           const double* acc_bias, const double* tau_offset, double range_mps2, double* out) {
  const int n = n_;
  std::copy(q, q + n, q_.data());
  std::copy(dq, dq + n, v_.data());
  std::copy(ddq, ddq + n, a_.data());
  // De Luca (9): S_R_W (W_p_A'' + W_g0) with g0 = -model.gravity (AccelerometerKinematics.specific_force)
  pinocchio::forwardKinematics(model_, data_, q_, v_, a_);
  pinocchio::updateFramePlacement(model_, data_, frame_);
  const pinocchio::Motion acc = pinocchio::getFrameClassicalAcceleration(model_, data_, frame_, pinocchio::LOCAL);
  const auto& R = data_.oMf[frame_].rotation();
  bool saturated = false;
  for (int r = 0; r < 3; ++r) {
    double s = 0.0;
    for (int c = 0; c < 3; ++c) s += R(c, r) * gravity_[c];
    const double f = acc.linear()[r] - s;
    out[r] = f;
    // accelerometer_output: + bias + noise, saturated at the range, quantized to the LSB
    const double raw = (f + acc_bias[r]) + acc_noise[r];
    saturated = saturated || std::abs(raw) > range_mps2;
    const double clipped = std::min(std::max(raw, -range_mps2), range_mps2);
    out[3 + r] = std::nearbyint(clipped / lsb_) * lsb_;  // np.round: half to even
  }
  for (int i = 0; i < n; ++i) {
    // quantize_encoder: whole counts of the motor angle, reported on the link side
    out[6 + i] = std::floor(theta[i] / rad_per_count_[i]) * rad_per_count_[i];
    out[6 + n + i] = (tau_j[i] + tau_offset[i]) + tau_noise[i];
  }
  out[6 + 2 * n] = saturated ? 1.0 : 0.0;
}

}  // namespace elastic_hil::plant
