// nanobind module gateway._native: every binding of the module, and the only file of gateway/native
// that includes nanobind or Python. The algorithms are the plain C++ headers beside it:
//   cycle.hpp      GatewayCycle: estimation (observer (12), observer.hpp; the fused estimators, fused.hpp,
//                  with fused_k's stiffness estimate, stiffness.hpp) + controller (controllers.hpp) +
//                  friction compensation (4) (friction.hpp), one call per cycle
//   assembler.hpp  CycleAssembler: the gateway's per-frame path (CycleAssemblerCore here)
// What is Python's stays here: the numpy arrays in and out (read in place, no copy per cycle), the
// GIL (released around each cycle), and the assembler's Python objects (its FrameErrorCounts, the
// Samples it closes, the open cycle), which CycleAssemblerCore keeps and fills from the assembler's
// events. The Python-visible API (names, arguments, return values, flags) is what gateway/ calls.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/eigen/dense.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>

#include "assembler.hpp"
#include "cycle.hpp"
#include "types.hpp"

#include <cstdint>
#include <cstring>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace nb = nanobind;
namespace gw = elastic_hil::gateway;

using gw::CMap;
using gw::Index;
using gw::Mat;
using gw::RowMat;
using gw::Vec;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Out1 = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

namespace {

// ---- GatewayCycle's arrays --------------------------------------------------------------------------

Mat to_mat(const In2& a) {  // a copy (the design's matrices, handed in once)
  return Eigen::Map<const RowMat>(a.data(), static_cast<Index>(a.shape(0)), static_cast<Index>(a.shape(1)));
}

Vec to_vec(const In1& a) { return CMap(a.data(), static_cast<Index>(a.shape(0))); }  // a copy

CMap view(const In1& a) { return CMap(a.data(), static_cast<Index>(a.shape(0))); }  // in place (per cycle)

// ---- CycleAssemblerCore: gw::CycleAssembler with the reference's Python objects ----------------------

nb::object optional_int(const std::optional<int64_t>& v) {
  return v ? nb::object(nb::int_(*v)) : nb::none();
}

// the plan of gateway/runtime/native_assembler.py's assembler_plan, read in its order and checked as
// read (a bad plan fails at its first bad entry); its Python objects are read by CycleAssemblerCore
gw::AssemblerPlan read_plan(nb::dict plan) {
  gw::AssemblerPlan p;
  p.joints = nb::cast<int>(plan["joints"]);
  gw::check_joints(p.joints);
  p.timeout_s = nb::cast<double>(plan["timeout_s"]);
  p.max_sync_gap = nb::cast<int64_t>(plan["max_sync_gap"]);
  p.resync_run = nb::cast<int64_t>(plan["resync_run"]);
  p.alive_modulo = nb::cast<int64_t>(plan["alive_modulo"]);
  p.sync_modulo = nb::cast<int64_t>(plan["sync_modulo"]);
  p.theta_lsb_rad = nb::cast<double>(plan["theta_lsb_rad"]);
  p.coarse_lsb_rad = nb::cast<double>(plan["coarse_lsb_rad"]);
  p.robot_fault_bits = nb::cast<int64_t>(plan["robot_fault_bits"]);
  p.fault_accel_bits = nb::cast<int64_t>(plan["fault_accel_bits"]);
  nb::dict flags = nb::cast<nb::dict>(plan["flags"]);
  auto flag = [&](const char* name) { return nb::cast<int64_t>(flags[name]); };
  p.flags.missing_position = flag("MISSING_POSITION");
  p.flags.missing_torque = flag("MISSING_TORQUE");
  p.flags.missing_accel = flag("MISSING_ACCEL");
  p.flags.late = flag("LATE_FRAME");
  p.flags.repeated = flag("REPEATED_FRAME");
  p.flags.bad = flag("BAD_FRAME");
  p.flags.jump = flag("CYCLE_JUMP");
  p.flags.timeout = flag("TIMEOUT");
  p.flags.robot_fault = flag("ROBOT_FAULT");
  p.flags.accel_saturated = flag("ACCEL_SATURATED");
  p.flags.unreferenced = flag("POSITION_UNREFERENCED");

  nb::list table = nb::cast<nb::list>(plan["crc_table"]);
  if (table.size() != 256) throw std::invalid_argument("CycleAssemblerCore: the CRC table needs 256 entries");
  for (size_t i = 0; i < 256; ++i) p.crc_table[i] = nb::cast<uint8_t>(table[i]);
  p.crc_init = nb::cast<uint8_t>(plan["crc_init"]);
  p.crc_xorout = nb::cast<uint8_t>(plan["crc_xorout"]);

  for (nb::handle id : nb::cast<nb::list>(plan["own_ids"])) p.own_ids.push_back(nb::cast<uint32_t>(id));
  int sensor_frames = 0;
  for (nb::handle h : nb::cast<nb::list>(plan["codecs"])) {
    nb::dict d = nb::cast<nb::dict>(h);
    gw::Codec c;
    c.id = nb::cast<uint32_t>(d["frame_id"]);
    c.length = nb::cast<int>(d["length"]);
    c.is_extended = nb::cast<bool>(d["is_extended"]);
    c.is_fd = nb::cast<bool>(d["is_fd"]);
    c.role = nb::cast<int>(d["role"]);
    c.sensor = nb::cast<bool>(d["sensor"]);
    if (c.sensor) ++sensor_frames;
    for (nb::handle sh : nb::cast<nb::list>(d["signals"])) {
      nb::tuple t = nb::cast<nb::tuple>(sh);
      gw::Signal s;
      s.start = nb::cast<int>(t[0]);
      s.length = nb::cast<int>(t[1]);
      s.is_signed = nb::cast<bool>(t[2]);
      s.scale = nb::cast<double>(t[3]);
      s.offset = nb::cast<double>(t[4]);
      s.is_int = nb::cast<bool>(t[5]);
      if (s.is_int) {
        s.iscale = static_cast<int64_t>(s.scale);
        s.ioffset = static_cast<int64_t>(s.offset);
      }
      gw::check_signal(s, c.length);
      c.signals.push_back(s);
    }
    gw::check_signal_count(c);
    for (nb::handle ch : nb::cast<nb::list>(d["checks"])) {
      nb::tuple t = nb::cast<nb::tuple>(ch);
      gw::Check k;
      k.index = nb::cast<int>(t[0]);
      for (nb::handle a : nb::cast<nb::list>(t[1])) k.allowed.push_back(nb::cast<bool>(a) ? 1 : 0);
      gw::check_enum(k, c);
      c.checks.push_back(std::move(k));
    }
    gw::check_widths(c);
    p.codecs.push_back(std::move(c));
  }
  gw::check_sensor_frames(sensor_frames);

  p.bridge_cycles = nb::cast<int>(plan["bridge_cycles"]);
  p.abs_mismatch_limit = nb::cast<int>(plan["abs_mismatch_limit"]);
  p.coarse_shift = nb::cast<int>(plan["coarse_shift"]);
  p.wrap_counts = nb::cast<int64_t>(plan["wrap_counts"]);
  return p;
}

class CycleAssemblerCore;

// python-can's Message as gw::CycleAssembler::feed reads it (RawFrame's interface): each attribute
// read where the reference reads it
struct PyFrame {
  PyObject* m;
  const CycleAssemblerCore* a;

  int64_t id() const;
  bool remote() const;
  bool extended() const;
  bool fd() const;
  template <class Decode>
  int data(Decode&& decode) const;
};

// gateway._native.CycleAssemblerCore: gw::CycleAssembler (the frame path, plain C++) with the Python
// objects the reference shares with the runtime: errors (a gateway.runtime.assembler.FrameErrorCounts,
// errors.foreign += 1 from Python), the Samples it closes (numpy float64 arrays, a SampleFlag), the
// open cycle (an OpenCycle)
class CycleAssemblerCore : private gw::AssemblerEvents, public gw::CycleAssembler {
 public:
  explicit CycleAssemblerCore(nb::dict plan) : gw::CycleAssembler(read_plan(plan), *this) {
    errors = nb::borrow(plan["errors"]);
    sample_cls_ = nb::borrow(plan["sample"]);
    if (!PyType_Check(sample_cls_.ptr())) throw std::invalid_argument("CycleAssemblerCore: sample is not a class");
    for (nb::handle f : nb::cast<nb::list>(plan["sample_fields"])) sample_fields_.push_back(nb::borrow<nb::str>(f));
    if (sample_fields_.size() != 9) throw std::invalid_argument("CycleAssemblerCore: a Sample has 9 fields");
    flag_cls_ = nb::borrow(plan["flag"]);
    flag_cache_.assign(size_t(1) << 12, nb::object());
    np_empty_ = nb::borrow(plan["np_empty"]);
    for (int e = 0; e < gw::kFrameErrors; ++e) names_.push_back(nb::str(gw::frame_error_name(e)));
  }

  // CycleAssembler.feed: one received frame; the samples it closed
  nb::object feed(nb::handle msg, double t_s) {
    Collecting out(*this);
    gw::CycleAssembler::feed(PyFrame{msg.ptr(), this}, t_s);
    return out.take();
  }

  // CycleAssembler.poll: close the open cycle if its timeout has passed
  nb::object poll(double t_s) {
    Collecting out(*this);
    gw::CycleAssembler::poll(t_s);
    return out.take();
  }

  nb::object current() const { return is_open() ? current_obj_ : nb::none(); }

  nb::object last_rejected_alive() const { return optional_int(gw::CycleAssembler::last_rejected_alive()); }

  // MotorUnwrapper's fields (position, last_low, last_cycle, ever_referenced, mismatches_in_row)
  nb::tuple unwrapper_state() const {
    const gw::Unwrapper& u = unwrapper();
    nb::list pos, low, mis;
    for (int j = 0; j < joints(); ++j) {
      pos.append(optional_int(u.position[j]));
      low.append(optional_int(u.last_low[j]));
      mis.append(nb::int_(u.mismatches_in_row[j]));
    }
    return nb::make_tuple(pos, low, optional_int(u.last_cycle), u.ever_referenced, mis);
  }

  nb::object errors;  // a gateway.runtime.assembler.FrameErrorCounts, shared with Python (errors.foreign += 1)

 private:
  friend struct PyFrame;

  // the list feed / poll return: the samples closed while it runs
  class Collecting {
   public:
    explicit Collecting(CycleAssemblerCore& a) : a_(a), list_(nb::steal(PyList_New(0))), prev_(a.out_) {
      a_.out_ = list_.ptr();
    }
    ~Collecting() { a_.out_ = prev_; }
    nb::object take() { return std::move(list_); }

   private:
    CycleAssemblerCore& a_;
    nb::object list_;
    PyObject* prev_;
  };

  // errors.<name> += 1 on the shared Python object (errors are rare)
  void count(gw::FrameError e) override {
    const nb::str& name = names_[size_t(e)];
    nb::object v = nb::steal(PyObject_GetAttr(errors.ptr(), name.ptr()));
    if (!v.is_valid()) throw nb::python_error();
    nb::object v1 = nb::steal(PyNumber_Add(v.ptr(), one_.ptr()));
    if (!v1.is_valid() || PyObject_SetAttr(errors.ptr(), name.ptr(), v1.ptr()) != 0) throw nb::python_error();
  }

  void opened(const gw::OpenCycle& c) override { current_obj_ = nb::cast(c); }

  // CycleAssembler._close's Sample
  void closed(const gw::Cycle& s, double t_s) override {
    current_obj_ = nb::none();
    nb::object none = nb::none();
    const int n = joints();
    // the dataclass's own __init__ only sets its fields in order (the plan checks it has no
    // __post_init__, no slots, no frozen): set them on a bare instance, which is cheaper
    nb::object values[9] = {nb::int_(s.cycle), nb::float_(s.t_sync_s),
                            s.has_theta ? array(s.theta, n) : none, s.has_tau ? array(s.tau, n) : none,
                            s.has_acc ? array(s.acc, 3) : none, flag_object(s.flags), nb::float_(t_s),
                            nb::bool_(s.prev_applied), nb::bool_(s.prev_fresh)};
    PyTypeObject* type = reinterpret_cast<PyTypeObject*>(sample_cls_.ptr());
    nb::object obj = nb::steal(type->tp_alloc(type, 0));
    if (!obj.is_valid()) throw nb::python_error();
    for (int i = 0; i < 9; ++i)
      if (PyObject_GenericSetAttr(obj.ptr(), sample_fields_[size_t(i)].ptr(), values[i].ptr()) != 0)
        throw nb::python_error();
    if (PyList_Append(out_, obj.ptr()) != 0) throw nb::python_error();
  }

  nb::object array(const double* v, int n) const {  // a fresh float64 numpy array, as np.asarray of a tuple
    nb::object a = np_empty_(n);
    Py_buffer view;
    if (PyObject_GetBuffer(a.ptr(), &view, PyBUF_CONTIG) != 0) throw nb::python_error();
    std::memcpy(view.buf, v, sizeof(double) * size_t(n));
    PyBuffer_Release(&view);
    return a;
  }

  nb::object flag_object(int64_t flags) {  // SampleFlag(flags), one object per value (an enum call is dear)
    if (flags < 0 || flags >= int64_t(flag_cache_.size())) return flag_cls_(flags);
    nb::object& f = flag_cache_[size_t(flags)];
    if (!f.is_valid()) f = flag_cls_(flags);
    return f;
  }

  PyObject* out_ = nullptr;  // the list of the feed / poll that runs (Collecting)
  nb::object current_obj_ = nb::none();
  nb::object sample_cls_, flag_cls_, np_empty_;
  std::vector<nb::str> sample_fields_;
  std::vector<nb::object> flag_cache_;
  nb::object one_ = nb::int_(1);
  std::vector<nb::str> names_;  // FrameErrorCounts' fields, by gw::FrameError
  nb::str a_id_{"arbitration_id"}, a_ext_{"is_extended_id"}, a_fd_{"is_fd"}, a_remote_{"is_remote_frame"},
      a_data_{"data"};
};

bool attr_true(PyObject* m, const nb::str& name) {
  PyObject* v = PyObject_GetAttr(m, name.ptr());
  if (v == nullptr) throw nb::python_error();
  const int t = PyObject_IsTrue(v);
  Py_DECREF(v);
  if (t < 0) throw nb::python_error();
  return t != 0;
}

// -1: no ID a frame of the DBC can have (not an int of 0 .. 2^32 - 1)
int64_t PyFrame::id() const {
  PyObject* v = PyObject_GetAttr(m, a->a_id_.ptr());
  if (v == nullptr) throw nb::python_error();
  int overflow = 0;
  const long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
  Py_DECREF(v);
  if (x == -1 && PyErr_Occurred()) throw nb::python_error();
  return overflow != 0 || x < 0 || x > 0xFFFFFFFFLL ? -1 : x;
}

bool PyFrame::remote() const { return attr_true(m, a->a_remote_); }
bool PyFrame::extended() const { return attr_true(m, a->a_ext_); }
bool PyFrame::fd() const { return attr_true(m, a->a_fd_); }

// msg.data's bytes (bytes, bytearray or any buffer), decoded in place
template <class Decode>
int PyFrame::data(Decode&& decode) const {
  nb::object obj = nb::steal(PyObject_GetAttr(m, a->a_data_.ptr()));
  if (!obj.is_valid()) throw nb::python_error();
  PyObject* data = obj.ptr();
  const uint8_t* d;
  Py_ssize_t n;
  Py_buffer view;
  bool have_view = false;
  if (PyByteArray_CheckExact(data)) {
    d = reinterpret_cast<const uint8_t*>(PyByteArray_AS_STRING(data));
    n = PyByteArray_GET_SIZE(data);
  } else if (PyBytes_CheckExact(data)) {
    d = reinterpret_cast<const uint8_t*>(PyBytes_AS_STRING(data));
    n = PyBytes_GET_SIZE(data);
  } else {
    if (PyObject_GetBuffer(data, &view, PyBUF_SIMPLE) != 0) throw nb::python_error();
    have_view = true;
    d = static_cast<const uint8_t*>(view.buf);
    n = view.len;
  }
  const int res = decode(d, static_cast<std::ptrdiff_t>(n));
  if (have_view) PyBuffer_Release(&view);
  return res;
}

}  // namespace

NB_MODULE(_native, m) {
  m.doc() = "The gateway's cycle: observer (12) + controller + friction compensation (4), one call per cycle";

  // ---- GatewayCycle (cycle.hpp): the arrays are read in place, the GIL released while it runs -------
  using gw::GatewayCycle;
  nb::class_<GatewayCycle>(m, "GatewayCycle")
      .def("__init__",
           [](GatewayCycle* self, const std::string& model_text, int accel_frame_id, int n, const In2& transition,
              const In2& g1_y2, double sigma_min_threshold, const In1& coulomb, const In1& torque_coeff,
              const In1& viscous, const In1& K, double velocity_band, bool friction_compensation) {
             new (self) GatewayCycle(model_text, accel_frame_id, n, to_mat(transition), to_mat(g1_y2),
                                     sigma_min_threshold, to_vec(coulomb), to_vec(torque_coeff), to_vec(viscous),
                                     to_vec(K), velocity_band, friction_compensation);
           },
           nb::arg("model_text"), nb::arg("accel_frame_id"), nb::arg("n"), nb::arg("transition"), nb::arg("g1_y2"),
           nb::arg("sigma_min_threshold"), nb::arg("coulomb"), nb::arg("torque_coeff"), nb::arg("viscous"),
           nb::arg("K"), nb::arg("velocity_band"), nb::arg("friction_compensation"))
      .def_prop_ro("n", &GatewayCycle::n)
      .def_prop_ro("singular_cycles", &GatewayCycle::singular_cycles)
      .def_prop_ro("law", &GatewayCycle::law)
      .def_prop_ro("model_cycles", &GatewayCycle::model_cycles)
      .def_prop_ro("fused", &GatewayCycle::fused)
      .def("set_fused",
           [](GatewayCycle& c, const In2& prior_w, const In2& fast_accel, const In2& fast_model, const In2& L_accel,
              const In2& H_accel, const In2& L_model, const In2& H_model, const In2& M0, const In2& SB,
              const In2& ST, bool has_S, int link_rows, int accel_joints, bool rest_calibration) {
             c.set_fused(to_mat(prior_w), to_mat(fast_accel), to_mat(fast_model), to_mat(L_accel), to_mat(H_accel),
                         to_mat(L_model), to_mat(H_model), to_mat(M0), to_mat(SB), to_mat(ST), has_S, link_rows,
                         accel_joints, rest_calibration);
           },
           nb::arg("prior_w"), nb::arg("fast_accel"), nb::arg("fast_model"), nb::arg("L_accel"), nb::arg("H_accel"),
           nb::arg("L_model"), nb::arg("H_model"), nb::arg("M0"), nb::arg("SB"), nb::arg("ST"), nb::arg("has_S"),
           nb::arg("link_rows"), nb::arg("accel_joints"), nb::arg("rest_calibration"))
      .def("set_fused_state", [](GatewayCycle& c, const In1& z) { c.set_fused_state(to_vec(z)); }, nb::arg("z"))
      .def("fused_state", &GatewayCycle::fused_state)
      .def("stop_after", &GatewayCycle::stop_after, nb::arg("cycles"))
      .def("set_stiffness",
           [](GatewayCycle& c, const In2& block_map, int joints, int block, double c0, const In1& weights,
              double lam_block, const In1& noise_block, const In1& K_nom, const In1& lo, const In1& hi, double kappa,
              double fit_min, double tol, double deadband, int settle, int steady) {
             c.set_stiffness(to_mat(block_map), joints, block, c0, to_vec(weights), lam_block, to_vec(noise_block),
                             to_vec(K_nom), to_vec(lo), to_vec(hi), kappa, fit_min, tol, deadband, settle, steady);
           },
           nb::arg("block_map"), nb::arg("joints"), nb::arg("block"), nb::arg("c0"), nb::arg("weights"),
           nb::arg("lam_block"), nb::arg("noise_block"), nb::arg("K_nom"), nb::arg("lo"), nb::arg("hi"),
           nb::arg("kappa"), nb::arg("fit_min"), nb::arg("tol"), nb::arg("deadband"), nb::arg("settle"),
           nb::arg("steady"))
      .def("stiffness_sums", &GatewayCycle::stiffness_sums)
      .def("stiffness_K_hat", &GatewayCycle::stiffness_K_hat)
      .def("stiffness_flags", &GatewayCycle::stiffness_flags)
      .def("finish",
           [](GatewayCycle& c, Out1 out) {
             nb::gil_scoped_release released;
             c.finish(out.data(), static_cast<Index>(out.shape(0)));
           },
           nb::arg("out").noconvert())
      .def("reset", [](GatewayCycle& c, const In1& xi0) { c.reset(to_vec(xi0)); }, nb::arg("xi0"))
      .def("set_no_controller", &GatewayCycle::set_no_controller)
      .def("set_state_feedback", [](GatewayCycle& c, const In2& F) { c.set_state_feedback(to_mat(F)); },
           nb::arg("F"))
      .def("set_albu_gains",
           [](GatewayCycle& c, const In1& K, const In1& kP, const In1& kD, const In1& kT, const In1& kS,
              bool torque_sensor) {
             c.set_albu_gains(to_vec(K), to_vec(kP), to_vec(kD), to_vec(kT), to_vec(kS), torque_sensor);
           },
           nb::arg("K"), nb::arg("kP"), nb::arg("kD"), nb::arg("kT"), nb::arg("kS"), nb::arg("torque_sensor"))
      .def("set_schedule",
           [](GatewayCycle& c, const In2& m_grid, const In2& gains) { c.set_schedule(to_mat(m_grid), to_mat(gains)); },
           nb::arg("m_grid"), nb::arg("gains"))
      .def("clear_schedule", &GatewayCycle::clear_schedule)
      .def("albu_gains", &GatewayCycle::albu_gains)
      .def("step",
           [](GatewayCycle& c, const In1& theta, const In1& tau_j, const In1& acc, const In1& x_d, const In1& tau_d,
              const In1& tau_applied_prev, const In1& ddq_given, Out1 out, int flags) {
             nb::gil_scoped_release released;
             return c.step(view(theta), view(tau_j), view(acc), view(x_d), view(tau_d), view(tau_applied_prev),
                           view(ddq_given), out.data(), static_cast<Index>(out.shape(0)), flags);
           },
           nb::arg("theta"), nb::arg("tau_j"), nb::arg("acc"), nb::arg("x_d"), nb::arg("tau_d"),
           nb::arg("tau_applied_prev"), nb::arg("ddq"), nb::arg("out").noconvert(), nb::arg("flags"))
      .def("time_step_ns",
           [](GatewayCycle& c, const In1& theta, const In1& tau_j, const In1& acc, const In1& x_d, const In1& tau_d,
              long reps) {
             nb::gil_scoped_release released;
             return c.time_step_ns(view(theta), view(tau_j), view(acc), view(x_d), view(tau_d), reps);
           },
           nb::arg("theta"), nb::arg("tau_j"), nb::arg("acc"), nb::arg("x_d"), nb::arg("tau_d"), nb::arg("reps"))
      .def("time_pinocchio_ns",
           [](GatewayCycle& c, const In1& q, const In1& dq, long reps, bool gravity, bool crba) {
             const Vec qv = to_vec(q), dqv = to_vec(dq);
             nb::gil_scoped_release released;
             return c.time_pinocchio_ns(qv, dqv, reps, gravity, crba);
           },
           nb::arg("q"), nb::arg("dq"), nb::arg("reps"), nb::arg("gravity") = false, nb::arg("crba") = false);

  // ---- CycleAssemblerCore (assembler.hpp) -------------------------------------------------------------
  nb::class_<gw::OpenCycle>(m, "OpenCycle")
      .def_ro("cycle", &gw::OpenCycle::cycle)
      .def_ro("t_sync_s", &gw::OpenCycle::t_sync_s);
  nb::class_<CycleAssemblerCore>(m, "CycleAssemblerCore")
      .def(nb::init<nb::dict>(), nb::arg("plan"))
      .def("feed", &CycleAssemblerCore::feed, nb::arg("msg"), nb::arg("t_s"))
      .def("poll", &CycleAssemblerCore::poll, nb::arg("t_s"))
      .def_prop_ro("current", &CycleAssemblerCore::current)
      .def_ro("timeout_s", &CycleAssemblerCore::timeout_s)
      .def_rw("sync_rejects_in_row", &CycleAssemblerCore::sync_rejects_in_row)
      .def_rw("last_sync_rejection", &CycleAssemblerCore::last_sync_rejection)
      .def_rw("last_position_loss", &CycleAssemblerCore::last_position_loss)
      .def_prop_rw("last_rejected_alive", &CycleAssemblerCore::last_rejected_alive,
                   &CycleAssemblerCore::set_last_rejected_alive)
      .def_rw("errors", &CycleAssemblerCore::errors)
      .def_prop_ro("robot_fault_bits", &CycleAssemblerCore::robot_fault_bits)
      .def("unwrapper_state", &CycleAssemblerCore::unwrapper_state);
}
