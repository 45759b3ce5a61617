// The virtual robot's plant cycle in C++17 on Pinocchio's C++ API: the mirror of
// virtual_robot/plant.py (ElasticJointPlant.step_cycle) and of the deterministic part of
// virtual_robot/sensors.py (SensorModel.sample). The Python code stays the readable reference;
// every formula here carries the number it has there, and tests/parity/test_native_plant_parity.py holds
// the two engines to 1e-9 relative.
//
// Robot side only: nothing in here knows the gateway (the HIL boundary is the CAN bus).
#pragma once

#include <Eigen/Core>
#include <Eigen/LU>
#include <string>
#include <vector>

#include <pinocchio/multibody.hpp>

namespace elastic_hil::plant {

using Vec = Eigen::VectorXd;
using Mat = Eigen::MatrixXd;

// Albu-Schaeffer (4) parameters per joint, link-side units (robot_model.description.Friction).
struct Friction {
  Vec coulomb_nm, torque_coeff, viscous_nms_per_rad, stiction_nm, stribeck_velocity_rad_s;
};

// What ElasticJointPlant reads from the RobotDescription.
struct PlantParams {
  std::string model_text;  // the description's Pinocchio model as a boost text archive (pin.Model.saveToString)
  Vec B, K, D, torque_limit_nm;
  Mat S;  // constant coupling of De Luca (2), n x n
  Friction friction;
  double cycle_hz = 1000.0;
  int substeps = 2;
  bool gravity = true;
  bool friction_enabled = true;
  bool friction_events = true;  // the event scheme of plant.py ("Substeps"); false: friction held per substep
};

// Loads a model saved by pin.Model.saveToString (exact: the archive keeps 17 digits).
pinocchio::Model model_from_text(const std::string& text);

// One plant: its own Pinocchio models and data, every buffer allocated in the constructor, so a
// cycle allocates nothing.
class PlantKernel {
 public:
  explicit PlantKernel(const PlantParams& p);

  // One control cycle from state (q, theta, q', theta') (n each) with command tau_cmd (n):
  // torque saturation, `substeps` RK4 substeps of De Luca (2) (of (1) when S = 0) with motor
  // friction (4) (the event scheme, or held over each substep), the accelerations at the new state. Writes
  // out = (q, theta, q', theta', q'', theta'', tau_F, tau_m applied), 8n.
  void step_cycle(const double* q, const double* theta, const double* dq, const double* dtheta,
                  const double* tau_cmd_nm, double* out);

  int n() const { return n_; }
  bool coupled() const { return coupled_; }
  bool diagonal_schur() const { return diagonal_schur_; }

 private:
  void friction_torque(const double* dtheta, const double* tau_j, const double* tau_drive);
  void derivative(const Vec& xs, double* k);  // one RK4 stage, ABA path
  void accelerations(const Vec& xs, const double* tau_motor, double* ddq_out, double* ddth_out);
  void rk4(double h);
  // the event scheme (plant.py: _derivative, _contact, _rk4_stages, _substep_events)
  void derivative_events(const double* x, double* k, double* tau_c);
  void contact(const double* x);
  void rk4_stages(const double* x, double h, double* x_end);
  void substep_events(double h);

  int n_;
  PlantParams p_;
  pinocchio::Model model_, aba_model_;
  pinocchio::Data data_, aba_data_;
  bool coupled_ = false, diagonal_schur_ = true;
  double h_ = 0.0;
  Vec Binv_;
  Mat SB_, ST_;
  // state and work buffers
  Vec x_, tau_f_, tau_m_, tau_motor_, b_m_, c_, xs_, k_, q_, v_, tau_, ddq_w_, tj_, r_m_;
  Mat M_, A_;
  // event scheme: free mask and sliding direction per motor, located break-aways, the stuck set the
  // ABA armature is set for, stage buffers (k1 at the step start, k2..k4), step points, holding torques
  Eigen::Array<bool, Eigen::Dynamic, 1> free_, armature_free_;
  bool armature_set_ = false;
  Vec direction_, breakaway_, base_armature_, SBf_col_, k1_, kw_, k2_, k3_, xw_, xe_, x4_, tau_c0_, tau_c4_, tf_w_;
  Eigen::PartialPivLU<Mat> lu_;
};

// The sensors' deterministic part: encoder quantization, torque sensor, the accelerometer's
// specific force (9) with its bias, range and LSB. Noise is drawn (seeded) in Python and passed in.
class SensorKernel {
 public:
  SensorKernel(const std::string& model_text, int accel_frame_id, const Vec& gear_ratio,
               const Vec& encoder_counts_per_rev, double lsb_mps2, const Vec& K, const Vec& D);

  // Writes out = (theta, q, theta', q', q'', tau_J, tau_m (n each: the truth's copies of the inputs),
  // f_true (3), acc (3), theta_meas (n), tau_meas (n), saturated (1)), 9n + 7: one buffer the
  // caller slices, instead of seven copies made one by one in Python. tau_j == nullptr: tau_J is the
  // state's, K (theta - q) + D (theta' - q') (De Luca (1)), computed here in numpy's order (no FMA:
  // -O2 on baseline x86-64), the same bits as virtual_robot.plant.joint_torque.
  void sample(const double* q, const double* theta, const double* dq, const double* dtheta, const double* ddq,
              const double* tau_j, const double* tau_m, const double* acc_noise, const double* tau_noise,
              const double* acc_bias, const double* tau_offset, double range_mps2, double* out);

  // The deterministic part alone (sample's second half): out = (f_true (3), acc (3), theta_meas (n),
  // tau_meas (n), saturated (1)), 2n + 7.
  void measure(const double* q, const double* theta, const double* dq, const double* ddq, const double* tau_j,
               const double* acc_noise, const double* tau_noise, const double* acc_bias, const double* tau_offset,
               double range_mps2, double* out);

  // sample() with the state read from the plant's cycle output (PlantKernel::step_cycle's out: q,
  // theta, q', theta', q'', theta'', tau_F, tau_m; 8n), tau_J the state's, the bias and offset of
  // set_offsets and the noise row `row` of the block given to set_noise (row < 0: no noise). The
  // same arithmetic as sample(): the robot node's call, 2 arrays crossing (it and out) instead of 11.
  void sample_state(const double* plant_out, long row, double range_mps2, double* out);
  void set_offsets(const double* acc_bias, const double* tau_offset);
  void set_noise(const double* acc_noise, const double* tau_noise, long rows);  // rows x 3, rows x n, C order
  long noise_rows() const { return noise_rows_; }

  int n() const { return n_; }

 private:
  int n_;
  long noise_rows_ = 0;
  std::vector<double> acc_noise_, tau_noise_, acc_bias_, tau_offset_, zeros_;
  pinocchio::Model model_;
  pinocchio::Data data_;
  pinocchio::FrameIndex frame_;
  Vec rad_per_count_, gravity_, q_, v_, a_, K_, D_;
  double lsb_;
};

}  // namespace elastic_hil::plant
