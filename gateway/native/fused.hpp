// Mirrors gateway/estimation/fused.py: FusedEstimator.update, the fused estimator run instead of
// observer (12) by the fused observer kinds, per cycle inside GatewayCycle (cycle.hpp). The design
// (the DAREs, the folded matrices _prior_w / _fast_w) stays in Python and is handed in; here only the
// per-cycle products, the Pinocchio calls ((10), (11), the link row of (1)) and the finiteness check,
// preallocated in the setters: nothing is allocated in a cycle. Plain C++: no Python.
#pragma once

#include "accelerometer.hpp"
#include "least_squares.hpp"
#include "row_product.hpp"
#include "types.hpp"

#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>

#include <algorithm>
#include <cmath>
#include <iterator>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

namespace elastic_hil::gateway {

// The joints whose motion subspace S is constant in the joint's own frame and whose bias c is zero
// (1-dof revolute and prismatic): for them d/dt (world S) = ov x (world S), so the velocities and
// the q'' = 0 accelerations of the whole tree follow from the world placements and Jacobian
// columns (data.oMi, data.J) that Pinocchio's world-convention CRBA / ABA / computeJointJacobians
// leave at q, without a second forward kinematics (tree_pass)
inline bool tree_pass_applies(const pinocchio::Model& model) {
  static const char* const kinds[] = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
                                      "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"};
  for (pinocchio::JointIndex i = 1; i < static_cast<pinocchio::JointIndex>(model.njoints); ++i) {
    const std::string name = model.joints[i].shortname();
    if (model.joints[i].nv() != 1 || model.joints[i].nq() != 1 ||
        std::find(std::begin(kinds), std::end(kinds), name) == std::end(kinds))
      return false;
  }
  return true;
}

// One pass over the tree at (q, q') from data.oMi and data.J (world) at q, in Pinocchio's world
// convention: ov_i = ov_p + S_i q'_i, oa_gf_i = oa_gf_p + ov_p x ov_i (q'' = 0, gravity as an
// acceleration of the base: oa_gf_0 = -g), as AbaWorldConventionForwardStep1 does; with nle also
// n(q, q') = S^T f (f_i = I_i oa_gf_i + ov_i x* I_i ov_i summed over the subtree: RNEA at q'' = 0,
// what pinocchio::nonLinearEffects gives, rounding apart); with M (and nle) also the joint-space
// inertia matrix by the composite rigid bodies in the world frame, from the same world inertias:
// Ic_i = sum of I_k over i's subtree (in one frame the sum is plain addition) and
// M(j, i) = S_j^T Ic_i S_i for i and every j on its support (Featherstone's CRBA; what
// pinocchio::crba gives, rounding apart, without its second forward kinematics and visitor calls)
inline void tree_pass(const pinocchio::Model& model, pinocchio::Data& data, const Vec& dq, bool nle, Vec& n_out,
                      Mat* M = nullptr) {
  using Motion = pinocchio::Data::Motion;
  const auto nj = static_cast<pinocchio::JointIndex>(model.njoints);
  data.ov[0].setZero();
  data.oa_gf[0] = -model.gravity;
  for (pinocchio::JointIndex i = 1; i < nj; ++i) {
    const pinocchio::JointIndex p = model.parents[i];
    const int k = model.joints[i].idx_v();
    const Motion s(data.J.col(k));
    data.ov[i] = data.ov[p] + s * dq[k];
    data.oa_gf[i] = data.oa_gf[p] + data.ov[p].cross(data.ov[i]);
    if (nle) {
      auto& I = data.oYcrb[i];
      I = data.oMi[i].act(model.inertias[i]);
      data.of[i] = I * data.oa_gf[i] + data.ov[i].cross(I * data.ov[i]);
    }
  }
  if (!nle) return;
  for (pinocchio::JointIndex i = nj - 1; i > 0; --i) {
    const int k = model.joints[i].idx_v();
    n_out[k] = data.J.col(k).dot(data.of[i].toVector());
    if (M != nullptr) {  // oYcrb[i] holds i's whole subtree here: its children came before it
      const auto F = (data.oYcrb[i] * Motion(data.J.col(k))).toVector();
      for (pinocchio::JointIndex j = i; j > 0; j = model.parents[j]) {
        const int c = model.joints[j].idx_v();
        (*M)(c, k) = (*M)(k, c) = data.J.col(c).dot(F);
      }
    }
    const pinocchio::JointIndex p = model.parents[i];
    if (p > 0) {
      data.of[p] += data.of[i];
      if (M != nullptr) data.oYcrb[p] += data.oYcrb[i];
    }
  }
}

// x <- A^-1 x for a symmetric positive definite A = L L^T (Cholesky, L lower, into L; A kept): plain
// loops for the few joints of an arm (Eigen's dynamic-size LLT and its two triangular solves spend
// their time mostly on their own overhead at these sizes). A pivot that is not positive (a matrix that is not
// an inertia matrix, or a NaN in it) makes x NaN, and the state's finiteness check flags the cycle.
inline void cholesky_solve(const Mat& A, Mat& L, Vec& x) {
  const Index n = A.rows();
  for (Index j = 0; j < n; ++j) {
    double d = A(j, j);
    for (Index k = 0; k < j; ++k) d -= L(j, k) * L(j, k);
    const double ljj = d > 0.0 ? std::sqrt(d) : std::numeric_limits<double>::quiet_NaN();
    L(j, j) = ljj;
    for (Index i = j + 1; i < n; ++i) {
      double s = A(i, j);
      for (Index k = 0; k < j; ++k) s -= L(i, k) * L(j, k);
      L(i, j) = s / ljj;
    }
  }
  for (Index i = 0; i < n; ++i) {  // L y = x
    double s = x[i];
    for (Index k = 0; k < i; ++k) s -= L(i, k) * x[k];
    x[i] = s / L(i, i);
  }
  for (Index i = n - 1; i >= 0; --i) {  // L^T x = y
    double s = x[i];
    for (Index k = i + 1; k < n; ++k) s -= L(k, i) * x[k];
    x[i] = s / L(i, i);
  }
}

// (10) from a tree_pass: W_A (the frame's classical acceleration at q'' = 0 less gravity, in the
// frame) and the linear rows of its LOCAL Jacobian (T_A; the other rows are not read), the
// quantities of accelerometer_kinematics, rounding apart; J's columns off the frame's support stay zero
inline void frame_from_tree(const pinocchio::Model& model, const pinocchio::Data& data, pinocchio::FrameIndex frame,
                            const std::vector<int>& support, pinocchio::Data::Matrix6x& J, Eigen::Vector3d& W) {
  const auto& f = model.frames[frame];
  const pinocchio::SE3 oMf = data.oMi[f.parentJoint] * f.placement;
  const auto v = oMf.actInv(data.ov[f.parentJoint]);
  const auto a = oMf.actInv(data.oa_gf[f.parentJoint]);
  W = a.linear() + v.angular().cross(v.linear());
  const auto Rt = oMf.rotation().transpose();
  const Eigen::Vector3d p = oMf.translation();
  for (const int k : support) {  // the linear part of oMf^-1 S_k: R^T (v_k + w_k x p)
    const auto c = data.J.col(k);
    J.col(k).head<3>().noalias() = Rt * (c.head<3>() + c.tail<3>().cross(p));
  }
}

class FusedCore {
 public:
  FusedCore(const pinocchio::Model& model, pinocchio::FrameIndex frame, int n, double thr)
      : model_(&model), data_(model), frame_(frame), n_(n), thr_(thr) {
    zero_ = Vec::Zero(n);
    J_ = pinocchio::Data::Matrix6x::Zero(6, n);
    gravity_ = model.gravity.linear();
    q_ = Vec::Zero(n); dq_ = Vec::Zero(n); a_ = Vec::Zero(n); a_prev_ = Vec::Zero(n); a_model_ = Vec::Zero(n);
    tmp_ = Vec::Zero(n); tau_ = Vec::Zero(n); d_ = Vec::Zero(n); b_ = Vec::Zero(n); o_ = Vec::Zero(n);
    z_ = Vec::Zero(7 * n); zn_ = Vec::Zero(7 * n); prior_ = Vec::Zero(5 * n);
    tree_ = tree_pass_applies(model);
    for (const auto j : model.supports[model.frames[frame].parentJoint])
      if (j > 0) support_.push_back(model.joints[j].idx_v());
  }

  // The design of fused_design.fused_design in native_forms.fused_native_design's form: prior_w (5n x 9n: q, q', d, b, o of the prior over
  // (z, u_prev, a_prev)), fast_w per mode (7n x (12n + r): the posterior over the input w), the
  // first cycle's L, H per mode, M0, S B^-1 and S^T (zero without S), r link rows in accel mode
  void set_design(const Mat& prior_w, const Mat& fast_accel, const Mat& fast_model, const Mat& L_accel,
                  const Mat& H_accel, const Mat& L_model, const Mat& H_model, const Mat& M0, const Mat& SB,
                  const Mat& ST, bool has_S, int link_rows, int accel_joints, bool rest_calibration) {
    const int n = n_, ns = 7 * n_;
    if (accel_joints < 1 || accel_joints > 3 || accel_joints > n)
      throw std::invalid_argument("fused: accel_joints must be 1 .. min(n, 3)");
    if (link_rows < 0 || link_rows > accel_joints) throw std::invalid_argument("fused: link_rows out of range");
    r_ = link_rows;
    m_ = accel_joints;
    auto check = [](const Mat& M, Index rows, Index cols, const char* what) {
      if (M.rows() != rows || M.cols() != cols)
        throw std::invalid_argument(std::string("fused: ") + what + ": expected " + std::to_string(rows) + " x " +
                                    std::to_string(cols) + ", got " + std::to_string(M.rows()) + " x " +
                                    std::to_string(M.cols()));
    };
    check(prior_w, 5 * n, ns + 2 * n, "prior_w");
    check(fast_accel, ns, ns + 5 * n + r_, "fast_w accel");
    check(fast_model, ns, ns + 5 * n + r_, "fast_w model");
    check(L_accel, ns, 2 * n + r_, "L accel");
    check(H_accel, 2 * n + r_, ns, "H accel");
    check(L_model, ns, 2 * n, "L model");
    check(H_model, 2 * n, ns, "H model");
    check(M0, n, n, "M0");
    check(SB, n, n, "S B^-1");
    check(ST, n, n, "S^T");
    prior_w_.set(prior_w); fast_[0].set(fast_accel); fast_[1].set(fast_model);
    L_[0] = L_accel; H_[0] = H_accel; L_[1] = L_model; H_[1] = H_model;
    M0_ = M0; SB_ = SB; ST_ = ST; has_S_ = has_S; rest_ = rest_calibration;
    w_ = Vec::Zero(ns + 5 * n + r_);
    y_ = Vec::Zero(2 * n + r_);
    res_ = Vec::Zero(n);
    scratch_ = Vec::Zero(n);
    innov_[0] = Vec::Zero(2 * n + r_);
    innov_[1] = Vec::Zero(2 * n);
    // the model q'' of the joints beyond the accelerometer's by M(q), n(q, q') and a Cholesky solve
    // where the link row's RNEA follows in the same cycle (from the same M and n: cheaper than ABA +
    // RNEA from 6 dof), and with the tree pass also where it does not: M, n(q, q') and (10)'s
    // kinematics come from one pass over the world placements (cheaper than ABA + the pass)
    crba_ = n > m_ && (r_ > 0 || tree_);
    M_ = Mat::Zero(n, n);
    nle_ = Vec::Zero(n);
    chol_ = Mat::Zero(n, n);
    designed_ = true;
  }

  bool designed() const { return designed_; }

  // FusedEstimator.reset: z = (xi0, d = 0, b = 0, o = 0), no previous sample
  void reset(const Vec& xi0) {
    z_.setZero();
    z_.head(4 * n_) = xi0;
    have_prev_ = false;
  }

  // the state (and q'' of the last cycle) handed over exactly: after a re-design's shift of q
  void set_state(const Vec& z) { z_ = z; }

  const Vec& state() const { return z_; }
  const Vec& ddq() const { return a_; }
  long singular_cycles() const { return singular_cycles_; }
  long model_cycles() const { return model_cycles_; }

  // FusedEstimator.update: theta_k, tau_J,k, the accelerometer (usable or not) or a given q'';
  // u_prev the torque of cycle k-1. measured: q'' came from (11) (or was given) this cycle.
  void update(const CMap& theta, const Vec& u_prev, const CMap& tj, const CMap& acc, const CMap* ddq_given,
              bool acc_usable, double& smin, bool& singular, bool& measured) {
    const int n = n_, ns = 7 * n_;
    have_Mn_ = placed_ = moved_ = false;
    if (have_prev_) {
      w_.head(ns) = z_;
      w_.segment(ns, n) = u_prev;
      w_.segment(ns + n, n) = a_prev_;
      prior_w_.apply(w_.data(), prior_.data());  // over w's first 9n: (z, u_prev, a_prev)
      q_ = prior_.segment(0, n);
      dq_ = prior_.segment(n, n);
      d_ = prior_.segment(2 * n, n);
      b_ = prior_.segment(3 * n, n);
      o_ = prior_.segment(4 * n, n);
    } else {
      q_ = z_.segment(n, n);
      dq_ = z_.segment(3 * n, n);
      if (rest_) {
        // at rest (the start-up's premise): q'' = 0 and tau_J = g(q): the offset on every joint
        const auto& g = pinocchio::computeGeneralizedGravity(*model_, data_, q_);
        z_.segment(6 * n, n) = tj - g;
      }
      d_ = z_.segment(4 * n, n);
      b_ = z_.segment(5 * n, n);
      o_ = z_.segment(6 * n, n);
    }
    smin = std::numeric_limits<double>::infinity();
    singular = false;
    int mode = 0;  // 0 accel, 1 model
    if (ddq_given == nullptr) {
      const bool need_model = n > m_ || !acc_usable;
      if (need_model) model_ddq(tj);
      if (acc_usable) {
        accel_ddq(acc, smin, singular);
        if (singular) {
          ++singular_cycles_;
          model_ddq(tj);
          a_ = a_model_;
        }
      } else {
        a_ = a_model_;
      }
      if (!acc_usable || singular) {
        mode = 1;
        ++model_cycles_;
      }
    } else {
      a_ = *ddq_given;
    }
    if (!have_prev_) {
      if (rest_) {
        z_.segment(5 * n, n) = a_;
        b_ = a_;
      }
      const int rows = mode == 0 ? r_ : 0;
      y_.head(n) = theta;
      y_.segment(n, n) = tj;
      if (rows) {
        link_row_residual(tj, u_prev);
        y_.segment(2 * n, rows) = res_.head(rows);
      }
      const auto yv = y_.head(2 * n + rows);
      // z + L (y - H z)
      Vec& innov = innov_[mode];
      innov.noalias() = yv - H_[mode] * z_;
      zn_ = z_;
      zn_.noalias() += L_[mode] * innov;
    } else {
      w_.segment(ns + 2 * n, n) = a_;
      w_.segment(ns + 3 * n, n) = theta;
      w_.segment(ns + 4 * n, n) = tj;
      if (mode == 0 && r_) {  // y3's linear terms are in the folded product: only the RNEA part here
        tmp_ = a_ - b_;
        const Vec& tau = link_torque(tmp_);
        for (int i = 0; i < r_; ++i) w_[ns + 5 * n + i] = tj[i] - tau[i];
      } else {
        w_.tail(r_).setZero();
      }
      fast_[mode].apply(w_.data(), zn_.data());
    }
    z_.swap(zn_);
    if (!std::isfinite(z_.sum())) {  // a NaN reading: flagged, the gateway faults on it
      singular = true;
      smin = 0.0;
    }
    measured = mode == 0;
    a_prev_ = a_;
    have_prev_ = true;
  }

 private:
  // q'' = M(q)^-1 (tau_J - o - n(q, q')): the link row of (1) driven by the measured torque (ABA,
  // Pinocchio's world convention: cheaper than its local one). With crba_ (set_design: the link row
  // follows in the same cycle, or the tree pass serves): M(q) and n(q, q') from the tree pass over
  // computeJointJacobians' placements (else Pinocchio's CRBA and NLE) and a Cholesky solve, M and n
  // kept for link_torque (CRBA + NLE + LLT is cheaper than ABA + RNEA; the tree pass's M and the
  // plain Cholesky cheaper still)
  void model_ddq(const CMap& tj) {
    tmp_ = tj - o_;
    if (!crba_) {
      a_model_ = pinocchio::aba(*model_, data_, q_, dq_, tmp_, pinocchio::Convention::WORLD);
      placed_ = true;  // data_.oMi and data_.J (world) at q_
      return;
    }
    if (tree_) {  // M and n(q, q') from one pass over the world placements and Jacobian columns
      pinocchio::computeJointJacobians(*model_, data_, q_);
      tree_pass(*model_, data_, dq_, true, nle_, &M_);
      placed_ = moved_ = true;
    } else {
      M_ = pinocchio::crba(*model_, data_, q_, pinocchio::Convention::WORLD).selfadjointView<Eigen::Upper>();
      nle_ = pinocchio::nonLinearEffects(*model_, data_, q_, dq_);
    }
    a_model_ = tmp_ - nle_;
    cholesky_solve(M_, chol_, a_model_);
    have_Mn_ = true;
  }

  // RNEA(q, q', ddq) = M(q) ddq + n(q, q') (the same quantity; from model_ddq's M and n where this
  // cycle computed them at the prior's q, q', else Pinocchio's RNEA)
  const Vec& link_torque(const Vec& ddq) {
    if (!have_Mn_) return pinocchio::rnea(*model_, data_, q_, dq_, ddq);
    tau_ = nle_;
    tau_.noalias() += M_ * ddq;
    return tau_;
  }

  // (11) for the accelerometer joints (T_A, W_A of (10) at the prior), the other joints' q''
  // (model) moved to the right side; the damped least squares with sigma_min (least_squares.py)
  void accel_ddq(const CMap& acc, double& smin, bool& singular) {
    const int n = n_, m = m_;
    Eigen::Vector3d W;
    if (tree_) {  // from the world placements of this cycle's model q'' where it ran, else one pass here
      if (!placed_) pinocchio::computeJointJacobians(*model_, data_, q_);
      if (!moved_) tree_pass(*model_, data_, dq_, false, nle_);
      placed_ = moved_ = true;
      frame_from_tree(*model_, data_, frame_, support_, J_, W);
    } else {
      accelerometer_kinematics(*model_, data_, frame_, gravity_, q_, dq_, zero_, J_, W);
    }
    double r[3];
    for (int i = 0; i < 3; ++i) {
      r[i] = acc[i] - W[i];
      if (n > m) {
        double s = 0.0;
        for (int j = m; j < n; ++j) s += J_(i, j) * a_model_[j];
        r[i] -= s;
      }
    }
    double T[9];
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < m; ++j) T[i * m + j] = J_(i, j);
    double x[3] = {0, 0, 0};
    if (!damped_least_squares_3(T, r, m, thr_, x, smin, singular)) {
      smin = 0.0;
      singular = true;
      return;
    }
    if (n > m) a_ = a_model_;
    for (int j = 0; j < m; ++j) a_[j] = x[j];
  }

  // y3 = tau_J,meas - (M(q) (a - b) + c + g + S theta'') - M0 b (FusedEstimator.link_row_residual)
  void link_row_residual(const CMap& tj, const Vec& u_prev) {
    tmp_ = a_ - b_;
    const Vec& tau = link_torque(tmp_);
    res_ = tj - tau;
    res_.noalias() -= M0_ * b_;
    if (has_S_) {
      Vec& v = scratch_;
      v = u_prev + d_ - tj + o_;
      v.noalias() -= ST_ * tmp_;
      res_.noalias() -= SB_ * v;
    }
  }

  const pinocchio::Model* model_;
  pinocchio::Data data_;
  pinocchio::FrameIndex frame_;
  int n_, m_ = 1, r_ = 0;
  double thr_;
  bool has_S_ = false, rest_ = false, have_prev_ = false, designed_ = false, crba_ = false, have_Mn_ = false;
  // tree_: the model takes tree_pass; placed_: data_.oMi, data_.J (world) are at this cycle's q_;
  // moved_: data_.ov, data_.oa_gf at its q_' (q'' = 0) too
  bool tree_ = false, placed_ = false, moved_ = false;
  std::vector<int> support_;  // the velocity indices of the joints that move the accelerometer's frame
  Eigen::Vector3d gravity_;
  pinocchio::Data::Matrix6x J_;
  RowProduct prior_w_, fast_[2];
  Mat L_[2], H_[2], M0_, SB_, ST_, M_;
  Mat chol_;  // M's Cholesky factor (lower) of this cycle
  Vec nle_, tau_;
  Vec zero_, q_, dq_, a_, a_prev_, a_model_, tmp_, d_, b_, o_, z_, zn_, prior_, w_, y_, res_, innov_[2], scratch_;
  long singular_cycles_ = 0, model_cycles_ = 0;
};

}  // namespace elastic_hil::gateway
