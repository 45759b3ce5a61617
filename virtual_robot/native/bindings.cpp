// nanobind module virtual_robot._native: the plant's cycle and the sensors' deterministic part,
// one call each per cycle, with the GIL released while they run. The caller passes every buffer
// (inputs and a preallocated output), so nothing is allocated on the native side of a cycle.
#include <cmath>
#include <nanobind/eigen/dense.h>
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>

#include <string>

#include "plant_kernel.hpp"

namespace nb = nanobind;
using namespace nb::literals;
using elastic_hil::plant::Mat;
using elastic_hil::plant::PlantKernel;
using elastic_hil::plant::PlantParams;
using elastic_hil::plant::SensorKernel;
using elastic_hil::plant::Vec;

using In = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Out = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

namespace {

template <typename A>
const A& sized(const A& a, size_t size, const char* what) {
  if (a.shape(0) != size)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(size) + " values, got " +
                           std::to_string(a.shape(0))).c_str());
  return a;
}

// as the Python engine: a NaN would stick a motor or poison the state (both step bindings, before any substep)
void refuse_non_finite_torque(const double* tau_nm, size_t n) {
  for (size_t i = 0; i < n; ++i)
    if (!std::isfinite(tau_nm[i]))
      throw nb::value_error(("plant: motor torque command of joint " + std::to_string(i + 1) +
                             " is not finite; the plant refuses it (state unchanged)").c_str());
}

}  // namespace

NB_MODULE(_native, m) {
  m.doc() = "Native plant cycle of the virtual robot: De Luca (1)/(2) by RK4, Albu-Schaeffer (4), De Luca (9).";

  nb::class_<PlantKernel>(m, "PlantKernel", "ElasticJointPlant.step_cycle in C++ (virtual_robot/native/plant_kernel.cpp).")
      .def("__init__",
           [](PlantKernel* self, const std::string& model_text, const Vec& B, const Vec& K, const Vec& D, const Mat& S,
              const Vec& torque_limit_nm, const Vec& coulomb_nm, const Vec& torque_coeff,
              const Vec& viscous_nms_per_rad, const Vec& stiction_nm, const Vec& stribeck_velocity_rad_s,
              double cycle_hz, int substeps, bool gravity, bool friction_enabled, bool friction_events) {
             PlantParams p;
             p.model_text = model_text;
             p.B = B; p.K = K; p.D = D; p.S = S;
             p.torque_limit_nm = torque_limit_nm;
             p.friction = {coulomb_nm, torque_coeff, viscous_nms_per_rad, stiction_nm, stribeck_velocity_rad_s};
             p.cycle_hz = cycle_hz;
             p.substeps = substeps;
             p.gravity = gravity;
             p.friction_enabled = friction_enabled;
             p.friction_events = friction_events;
             new (self) PlantKernel(p);
           },
           "model_text"_a, "B"_a, "K"_a, "D"_a, "S"_a, "torque_limit_nm"_a, "coulomb_nm"_a, "torque_coeff"_a,
           "viscous_nms_per_rad"_a, "stiction_nm"_a, "stribeck_velocity_rad_s"_a, "cycle_hz"_a, "substeps"_a,
           "gravity"_a, "friction_enabled"_a, "friction_events"_a = true)
      .def("step_cycle",
           [](PlantKernel& k, In q, In theta, In dq, In dtheta, In tau_cmd_nm, Out out) {
             const size_t n = static_cast<size_t>(k.n());
             const double* qp = sized(q, n, "q").data();
             const double* thp = sized(theta, n, "theta").data();
             const double* dqp = sized(dq, n, "dq").data();
             const double* dthp = sized(dtheta, n, "dtheta").data();
             const double* tp = sized(tau_cmd_nm, n, "tau_cmd_nm").data();
             double* op = sized(out, 8 * n, "out").data();
             refuse_non_finite_torque(tp, n);
             nb::gil_scoped_release release;
             k.step_cycle(qp, thp, dqp, dthp, tp, op);
           },
           "q"_a, "theta"_a, "dq"_a, "dtheta"_a, "tau_cmd_nm"_a, "out"_a,
           "One control cycle from the state (q, theta, q', theta'); writes out = (q, theta, q', theta', q'', "
           "theta'', tau_F, tau_m applied). The state comes as four arrays: no concatenation in Python.")
      .def("step_state",
           [](PlantKernel& k, In state, In tau_cmd_nm, Out out) {
             const size_t n = static_cast<size_t>(k.n());
             if (state.shape(0) < 4 * n)
               throw nb::value_error(("state: expected at least " + std::to_string(4 * n) + " values, got " +
                                      std::to_string(state.shape(0))).c_str());
             const double* sp = state.data();
             const double* tp = sized(tau_cmd_nm, n, "tau_cmd_nm").data();
             double* op = sized(out, 8 * n, "out").data();
             if (sp == op) throw nb::value_error("state and out must be different buffers");
             refuse_non_finite_torque(tp, n);
             nb::gil_scoped_release release;
             k.step_cycle(sp, sp + n, sp + 2 * n, sp + 3 * n, tp, op);
           },
           "state"_a, "tau_cmd_nm"_a, "out"_a,
           "step_cycle with the state as one array whose first 4n values are (q, theta, q', theta'): the "
           "previous cycle's out, so 3 arrays cross (state, torque, out) instead of 6.")
      .def_prop_ro("n", &PlantKernel::n)
      .def_prop_ro("coupled", &PlantKernel::coupled)
      .def_prop_ro("diagonal_schur", &PlantKernel::diagonal_schur);

  nb::class_<SensorKernel>(m, "SensorKernel", "SensorModel.sample's deterministic part in C++.")
      .def(nb::init<const std::string&, int, const Vec&, const Vec&, double, const Vec&, const Vec&>(),
           "model_text"_a, "accel_frame_id"_a, "gear_ratio"_a, "encoder_counts_per_rev"_a, "lsb_mps2"_a, "K"_a,
           "D"_a)
      .def("sample",
           [](SensorKernel& k, In q, In theta, In dq, In dtheta, In ddq, In tau_j, In tau_m, In acc_noise,
              In tau_noise, In acc_bias, In tau_offset, double range_mps2, Out out) {
             const size_t n = static_cast<size_t>(k.n());
             const double* qp = sized(q, n, "q").data();
             const double* thp = sized(theta, n, "theta").data();
             const double* dqp = sized(dq, n, "dq").data();
             const double* dthp = sized(dtheta, n, "dtheta").data();
             const double* ap = sized(ddq, n, "ddq").data();
             // None: the kernel computes the state's tau_J (1) itself
             const double* tjp = tau_j.is_valid() ? sized(tau_j, n, "tau_j").data() : nullptr;
             const double* tmp = sized(tau_m, n, "tau_m").data();
             const double* anp = sized(acc_noise, 3, "acc_noise").data();
             const double* tnp = sized(tau_noise, n, "tau_noise").data();
             const double* abp = sized(acc_bias, 3, "acc_bias").data();
             const double* top = sized(tau_offset, n, "tau_offset").data();
             double* op = sized(out, 9 * n + 7, "out").data();
             nb::gil_scoped_release release;
             k.sample(qp, thp, dqp, dthp, ap, tjp, tmp, anp, tnp, abp, top, range_mps2, op);
           },
           "q"_a, "theta"_a, "dq"_a, "dtheta"_a, "ddq"_a, "tau_j"_a.none(), "tau_m"_a, "acc_noise"_a, "tau_noise"_a,
           "acc_bias"_a, "tau_offset"_a, "range_mps2"_a, "out"_a,
           "Writes out = (theta, q, theta', q', q'', tau_J, tau_m (the truth's copies), f_true (3), acc (3), "
           "theta_meas (n), tau_meas (n), saturated (1)), 9n + 7. tau_j None: tau_J = K (theta - q) + "
           "D (theta' - q') of the state, De Luca (1).")
      .def("set_offsets",
           [](SensorKernel& k, In acc_bias, In tau_offset) {
             k.set_offsets(sized(acc_bias, 3, "acc_bias").data(),
                           sized(tau_offset, static_cast<size_t>(k.n()), "tau_offset").data());
           },
           "acc_bias"_a, "tau_offset"_a, "The accelerometer bias (3) and torque offsets (n) sample_state adds.")
      .def("set_noise",
           [](SensorKernel& k, nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu> acc_noise,
              nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu> tau_noise) {
             const size_t rows = acc_noise.shape(0);
             if (acc_noise.shape(1) != 3 || tau_noise.shape(0) != rows ||
                 tau_noise.shape(1) != static_cast<size_t>(k.n()))
               throw nb::value_error("set_noise: expected rows x 3 and rows x n arrays");
             k.set_noise(acc_noise.data(), tau_noise.data(), static_cast<long>(rows));
           },
           "acc_noise"_a, "tau_noise"_a, "A block of noise rows (copied) that sample_state's row indexes.")
      .def("sample_state",
           [](SensorKernel& k, In plant_out, long row, double range_mps2, Out out) {
             const size_t n = static_cast<size_t>(k.n());
             const double* pp = sized(plant_out, 8 * n, "plant_out").data();
             if (row >= k.noise_rows())
               throw nb::value_error(("row " + std::to_string(row) + ": the noise block has " +
                                      std::to_string(k.noise_rows()) + " rows").c_str());
             double* op = sized(out, 9 * n + 7, "out").data();
             nb::gil_scoped_release release;
             k.sample_state(pp, row, range_mps2, op);
           },
           "plant_out"_a, "row"_a, "range_mps2"_a, "out"_a,
           "sample() from the plant's cycle output (8n: q, theta, q', theta', q'', theta'', tau_F, tau_m), "
           "tau_J the state's, the set offsets, noise row `row` of the set block (< 0: none).")
      .def_prop_ro("n", &SensorKernel::n);
}
