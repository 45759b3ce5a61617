// gateway._native.CycleAssemblerCore: the gateway's per-frame path (issue 10), what
// gateway/runtime/assembler.py's CycleAssembler.feed / poll / _close do, for both layouts, tested against it
// frame by frame (tests/parity/test_native_assembler.py). gateway/runtime/assembler.py's NativeCycleAssembler is the
// Python face of this class.
//
// Nothing of the bus contract is written here: the frame IDs, lengths, flags, signal places, scales,
// offsets, signedness, enum member sets and the CRC-8 table come in a plan built in Python from the
// same compiled DBC codecs the reference decodes with (drivers/frames.py MessageCodec / SignalLayout,
// drivers/crc.py). What this file knows is which field of a frame means what (the roles), in the
// field order of drivers/frames.py's _FIELD_SIGNALS, and the assembler's rules.
//
// Bit-identical numbers: a value is raw * scale + offset in doubles, in that order (MessageCodec.unpack;
// the top-level CMakeLists builds ISO C++17 at -O2 for baseline x86-64: no FMA contraction), an
// integer signal raw * scale + offset in integers; Python's round() of a float is std::nearbyint in the
// default rounding mode (half to even); Python's % and >> floor, C++'s truncate: py_mod and floor_shift.
#include <nanobind/nanobind.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace nb = nanobind;

namespace {

constexpr int kMaxJoints = 8;
constexpr int kMaxSignals = 40;

// what a frame's fields mean; the plan names each codec's role (0: decoded and checked, then ignored)
enum Role : int { OTHER = 0, SYNC = 1, POSITION = 2, TORQUE = 3, ACCEL = 4, ABSOLUTE = 5, STATUS = 6, FD_SENSORS = 7 };

inline int64_t py_mod(int64_t a, int64_t m) {  // Python's a % m for m > 0: never negative
  const int64_t r = a % m;
  return r < 0 ? r + m : r;
}

inline int64_t floor_shift(int64_t a, int s) {  // Python's a >> s: floors negative numbers too
  return a >= 0 ? (a >> s) : -(((-a) - 1) >> s) - 1;
}

struct Signal {
  int start = 0, length = 0;
  bool is_signed = false, is_int = false;
  double scale = 1.0, offset = 0.0;
  int64_t iscale = 1, ioffset = 0;
};

struct Check {  // an enum field: the raw values that are members
  int index = 0;
  std::vector<uint8_t> allowed;
};

struct Codec {
  uint32_t id = 0;
  int length = 0;
  bool is_extended = false, is_fd = false;
  int role = OTHER;
  int sensor_bit = -1;  // the layout's sensor frames: their bit in the cycle's got-mask
  uint8_t id_state = 0;  // the CRC register after the 2 ID bytes
  std::vector<Signal> signals;  // AliveCounter, then the fields' signals in _FIELD_SIGNALS order
  std::vector<Check> checks;
};

struct OpenCycle {  // what the runtime reads of the open cycle (CycleAssembler.current)
  int64_t cycle;
  double t_sync_s;
};

struct Cycle {  // the open cycle's sample, filled frame by frame
  int64_t cycle = 0;
  double t_sync_s = 0.0;
  int64_t flags = 0;
  bool prev_applied = false, prev_fresh = false;
  bool has_theta = false, has_tau = false, has_acc = false;
  double theta[kMaxJoints] = {}, tau[kMaxJoints] = {}, acc[3] = {};
  uint32_t got = 0;
};

// drivers/motor_wire.py MotorUnwrapper, on int64 micro-radians (std::nullopt: Python's None)
struct Unwrapper {
  int joints = 0, bridge_cycles = 0, mismatch_limit = 0, coarse_shift = 0;
  int64_t wrap = 0;
  std::vector<std::optional<int64_t>> position, last_low;
  std::optional<int64_t> last_cycle;
  bool ever_referenced = false;
  std::vector<int64_t> mismatches_in_row;

  bool referenced() const {
    for (const auto& p : position)
      if (!p) return false;
    return true;
  }
  int64_t unwrap(int64_t u_prev, int64_t low) const {
    return u_prev + (py_mod(low - u_prev + wrap / 2, wrap) - wrap / 2);
  }
  std::optional<int64_t> reference(int64_t coarse, int64_t low) const {
    const int64_t base = coarse * (int64_t(1) << coarse_shift);
    const int64_t rest = py_mod(low - base, wrap);
    if (rest < (int64_t(1) << coarse_shift)) return base + rest;
    return std::nullopt;
  }
  bool feed_low(int64_t cycle, const int64_t* lows) {
    bool kept = true;
    const bool has_gap = last_cycle.has_value();
    const int64_t gap = has_gap ? cycle - *last_cycle : 0;
    for (int j = 0; j < joints; ++j) {
      if (position[j]) {
        if (has_gap && 1 <= gap && gap <= bridge_cycles) {
          position[j] = unwrap(*position[j], lows[j]);
        } else {
          position[j].reset();
          kept = false;
        }
      }
      last_low[j] = lows[j];
    }
    last_cycle = cycle;
    return kept;
  }
  // 1: agrees (or references), 0: disagrees, -1: no position frame of that cycle (MotorUnwrapper's None)
  int feed_abs(int64_t cycle, int64_t joint, int64_t coarse) {
    const int64_t j = joint - 1;
    if (j < 0 || j >= joints) return 1;  // the plan's enum check keeps joint in 1..3; never an index below 0
    const auto& low = last_low[j];
    if (last_cycle != cycle || !low) return -1;
    if (!position[j]) {
      const auto ref = reference(coarse, *low);
      if (!ref) return 0;
      position[j] = *ref;
      mismatches_in_row[j] = 0;
      ever_referenced = ever_referenced || referenced();
      return 1;
    }
    if (floor_shift(*position[j], coarse_shift) == coarse) {
      mismatches_in_row[j] = 0;
      return 1;
    }
    mismatches_in_row[j] += 1;
    if (mismatches_in_row[j] >= mismatch_limit) {
      position[j].reset();
      mismatches_in_row[j] = 0;
    }
    return 0;
  }
};

struct PendingAbs {  // a ROBOT_MOTOR_ABS that came before its cycle's position frame
  int64_t joint, alive;
  double theta_coarse_rad;
};

nb::object optional_int(const std::optional<int64_t>& v) {
  return v ? nb::object(nb::int_(*v)) : nb::none();
}

class CycleAssemblerCore {
 public:
  explicit CycleAssemblerCore(nb::dict plan) {
    joints_ = nb::cast<int>(plan["joints"]);
    if (joints_ < 1 || joints_ > kMaxJoints) throw std::invalid_argument("CycleAssemblerCore: joints out of range");
    timeout_s = nb::cast<double>(plan["timeout_s"]);
    max_sync_gap_ = nb::cast<int64_t>(plan["max_sync_gap"]);
    resync_run_ = nb::cast<int64_t>(plan["resync_run"]);
    alive_modulo_ = nb::cast<int64_t>(plan["alive_modulo"]);
    sync_modulo_ = nb::cast<int64_t>(plan["sync_modulo"]);
    theta_lsb_rad_ = nb::cast<double>(plan["theta_lsb_rad"]);
    coarse_lsb_rad_ = nb::cast<double>(plan["coarse_lsb_rad"]);
    robot_fault_bits_ = nb::cast<int64_t>(plan["robot_fault_bits"]);
    fault_accel_bits_ = nb::cast<int64_t>(plan["fault_accel_bits"]);
    nb::dict flags = nb::cast<nb::dict>(plan["flags"]);
    auto flag = [&](const char* name) { return nb::cast<int64_t>(flags[name]); };
    f_missing_position_ = flag("MISSING_POSITION");
    f_missing_torque_ = flag("MISSING_TORQUE");
    f_missing_accel_ = flag("MISSING_ACCEL");
    f_late_ = flag("LATE_FRAME");
    f_repeated_ = flag("REPEATED_FRAME");
    f_bad_ = flag("BAD_FRAME");
    f_jump_ = flag("CYCLE_JUMP");
    f_timeout_ = flag("TIMEOUT");
    f_robot_fault_ = flag("ROBOT_FAULT");
    f_accel_saturated_ = flag("ACCEL_SATURATED");
    f_unreferenced_ = flag("POSITION_UNREFERENCED");

    nb::list table = nb::cast<nb::list>(plan["crc_table"]);
    if (table.size() != 256) throw std::invalid_argument("CycleAssemblerCore: the CRC table needs 256 entries");
    for (size_t i = 0; i < 256; ++i) crc_table_[i] = nb::cast<uint8_t>(table[i]);
    crc_init_ = nb::cast<uint8_t>(plan["crc_init"]);
    crc_xorout_ = nb::cast<uint8_t>(plan["crc_xorout"]);

    for (nb::handle id : nb::cast<nb::list>(plan["own_ids"])) own_ids_.push_back(nb::cast<uint32_t>(id));
    for (auto& v : by_std_id_) v = -1;
    int sensor_bits = 0;
    for (nb::handle h : nb::cast<nb::list>(plan["codecs"])) {
      nb::dict d = nb::cast<nb::dict>(h);
      Codec c;
      c.id = nb::cast<uint32_t>(d["frame_id"]);
      c.length = nb::cast<int>(d["length"]);
      c.is_extended = nb::cast<bool>(d["is_extended"]);
      c.is_fd = nb::cast<bool>(d["is_fd"]);
      c.role = nb::cast<int>(d["role"]);
      if (nb::cast<bool>(d["sensor"])) c.sensor_bit = sensor_bits++;
      for (nb::handle sh : nb::cast<nb::list>(d["signals"])) {
        nb::tuple t = nb::cast<nb::tuple>(sh);
        Signal s;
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
        if (s.length < 1 || s.length > 63 || s.start < 0 || s.start + s.length > 8 * c.length)
          throw std::invalid_argument("CycleAssemblerCore: a signal outside its frame");
        c.signals.push_back(s);
      }
      if (c.signals.empty() || c.signals.size() > size_t(kMaxSignals))
        throw std::invalid_argument("CycleAssemblerCore: a frame without signals or with too many");
      for (nb::handle ch : nb::cast<nb::list>(d["checks"])) {
        nb::tuple t = nb::cast<nb::tuple>(ch);
        Check k;
        k.index = nb::cast<int>(t[0]);
        for (nb::handle a : nb::cast<nb::list>(t[1])) k.allowed.push_back(nb::cast<bool>(a) ? 1 : 0);
        if (k.index < 1 || k.index >= int(c.signals.size()) || !c.signals[k.index].is_int)
          throw std::invalid_argument("CycleAssemblerCore: an enum check on no integer signal");
        c.checks.push_back(std::move(k));
      }
      check_widths(c);
      uint8_t crc = crc_init_;
      crc = crc_table_[crc ^ (c.id & 0xFF)];
      crc = crc_table_[crc ^ ((c.id >> 8) & 0xFF)];
      c.id_state = crc;
      const int index = int(codecs_.size());
      if (c.id < 2048) by_std_id_[c.id] = int16_t(index);
      codecs_.push_back(std::move(c));
    }
    if (sensor_bits == 0 || sensor_bits > 31) throw std::invalid_argument("CycleAssemblerCore: no sensor frames");
    all_sensors_ = (uint32_t(1) << sensor_bits) - 1;

    u_.joints = joints_;
    u_.bridge_cycles = nb::cast<int>(plan["bridge_cycles"]);
    u_.mismatch_limit = nb::cast<int>(plan["abs_mismatch_limit"]);
    u_.coarse_shift = nb::cast<int>(plan["coarse_shift"]);
    u_.wrap = nb::cast<int64_t>(plan["wrap_counts"]);
    u_.position.assign(joints_, std::nullopt);
    u_.last_low.assign(joints_, std::nullopt);
    u_.mismatches_in_row.assign(joints_, 0);

    errors = nb::borrow(plan["errors"]);
    sample_cls_ = nb::borrow(plan["sample"]);
    if (!PyType_Check(sample_cls_.ptr())) throw std::invalid_argument("CycleAssemblerCore: sample is not a class");
    for (nb::handle f : nb::cast<nb::list>(plan["sample_fields"])) sample_fields_.push_back(nb::borrow<nb::str>(f));
    if (sample_fields_.size() != 9) throw std::invalid_argument("CycleAssemblerCore: a Sample has 9 fields");
    flag_cls_ = nb::borrow(plan["flag"]);
    flag_cache_.assign(size_t(1) << 12, nb::object());
    np_empty_ = nb::borrow(plan["np_empty"]);
    for (const char* n : {"bad_crc", "bad_length", "unknown_id", "late", "repeated", "missing", "cycle_jumps",
                          "invalid", "bad_flags", "sync_rejected", "abs_mismatch"})
      names_.push_back(nb::str(n));
    a_id_ = nb::str("arbitration_id");
    a_ext_ = nb::str("is_extended_id");
    a_fd_ = nb::str("is_fd");
    a_remote_ = nb::str("is_remote_frame");
    a_data_ = nb::str("data");
  }

  // CycleAssembler.feed: one received frame; the samples it closed
  nb::object feed(nb::handle msg, double t_s) {
    PyObject* m = msg.ptr();
    const int64_t cid = attr_id(m);  // -1: no ID a frame of the DBC can have (unknown, as the reference finds)
    for (uint32_t own : own_ids_)
      if (cid == int64_t(own)) return empty();  // our own IDs: the runtime tells its own echoes from a second master's
    const Codec* c = cid >= 0 ? find(uint32_t(cid)) : nullptr;
    if (c == nullptr) {
      bump(UNKNOWN_ID);  // FrameDatabase.decode's UnknownFrameError: counted, not flagged
      return empty();
    }
    if (attr_true(m, a_remote_) || attr_true(m, a_ext_) != c->is_extended || attr_true(m, a_fd_) != c->is_fd) {
      bump(BAD_FLAGS);  // e.g. an extended 0x080 is not our SYNC
      flag(f_bad_);
      return empty();
    }
    double fv[kMaxSignals];
    int64_t iv[kMaxSignals];
    int res;
    {
      nb::object data = nb::steal(PyObject_GetAttr(m, a_data_.ptr()));
      if (!data.is_valid()) throw nb::python_error();
      res = decode_data(*c, data.ptr(), fv, iv);
    }
    if (res != DECODED) {
      bump(res);
      flag(f_bad_);
      return empty();
    }
    if (c->sensor_bit >= 0) {
      if (!cur_ || iv[0] != py_mod(cur_c_.cycle, alive_modulo_)) {
        bump(LATE);
        flag(f_late_);
        return empty();
      }
      const uint32_t bit = uint32_t(1) << c->sensor_bit;
      if (cur_c_.got & bit) {
        bump(REPEATED);
        cur_c_.flags |= f_repeated_;
        return empty();
      }
      cur_c_.got |= bit;
      store(*c, fv);
      if (cur_c_.got == all_sensors_) return one(close(t_s));
      return empty();
    }
    switch (c->role) {
      case SYNC: {
        const int64_t step = sync_step(iv[1], iv[0]);
        if (step < 0) return empty();  // rejected: the open cycle stays open (a duplicate is not a new cycle)
        nb::object out = nb::steal(PyList_New(0));
        if (cur_) {
          nb::object s = close(t_s);
          PyList_Append(out.ptr(), s.ptr());
        }
        open(iv[1], step, t_s, iv[2] != 0, iv[3] != 0);
        return out;
      }
      case STATUS:
        robot_fault_bits_ = iv[2];
        return empty();
      case ABSOLUTE:
        absolute(iv[1], iv[0], fv[2]);  // classical only (the plan's role)
        return empty();
      default:
        return empty();
    }
  }

  // CycleAssembler.poll: close the open cycle if its timeout has passed
  nb::object poll(double t_s) {
    if (cur_ && t_s - cur_c_.t_sync_s > timeout_s) {
      cur_c_.flags |= f_timeout_;  // ORed after _close's flags in the reference: the same bits
      return one(close(t_s));
    }
    return empty();
  }

  nb::object current() const { return cur_ ? current_obj_ : nb::none(); }

  nb::object last_rejected_alive() const { return optional_int(last_rejected_alive_); }
  void set_last_rejected_alive(std::optional<int64_t> v) { last_rejected_alive_ = v; }

  // MotorUnwrapper's fields (position, last_low, last_cycle, ever_referenced, mismatches_in_row)
  nb::tuple unwrapper_state() const {
    nb::list pos, low, mis;
    for (int j = 0; j < joints_; ++j) {
      pos.append(optional_int(u_.position[j]));
      low.append(optional_int(u_.last_low[j]));
      mis.append(nb::int_(u_.mismatches_in_row[j]));
    }
    return nb::make_tuple(pos, low, optional_int(u_.last_cycle), u_.ever_referenced, mis);
  }

  int64_t robot_fault_bits() const { return robot_fault_bits_; }

  double timeout_s = 0.0;
  int64_t sync_rejects_in_row = 0;
  std::string last_sync_rejection, last_position_loss;
  nb::object errors;  // a gateway.runtime.assembler.FrameErrorCounts, shared with Python (errors.foreign += 1)

 private:
  enum Counter : int {
    BAD_CRC = 0, BAD_LENGTH, UNKNOWN_ID, LATE, REPEATED, MISSING, CYCLE_JUMPS, INVALID, BAD_FLAGS, SYNC_REJECTED,
    ABS_MISMATCH, DECODED = 100
  };

  static void check_widths(const Codec& c) {
    const size_t n = c.signals.size();
    bool ok = true;
    switch (c.role) {
      case SYNC: case STATUS: ok = n == 4; break;
      case ABSOLUTE: ok = n == 3; break;
      case ACCEL: ok = n == 4; break;
      case POSITION: case TORQUE: ok = n >= 2 && n - 1 <= size_t(kMaxJoints); break;
      case FD_SENSORS: ok = n >= 6 && (n - 4) % 2 == 0 && (n - 4) / 2 <= size_t(kMaxJoints); break;
      default: break;
    }
    if (!ok) throw std::invalid_argument("CycleAssemblerCore: a frame's fields do not fit its role");
    if ((c.role == SYNC && !(c.signals[1].is_int && c.signals[2].is_int && c.signals[3].is_int)) ||
        (c.role == STATUS && !c.signals[2].is_int) || (c.role == ABSOLUTE && !c.signals[1].is_int) ||
        !c.signals[0].is_int)
      throw std::invalid_argument("CycleAssemblerCore: an integer field on a scaled signal");
  }

  const Codec* find(uint32_t cid) const {
    if (cid < 2048) {
      const int i = by_std_id_[cid];
      return i >= 0 ? &codecs_[i] : nullptr;
    }
    for (const auto& c : codecs_)
      if (c.id == cid) return &c;
    return nullptr;
  }

  int64_t attr_id(PyObject* m) const {
    PyObject* v = PyObject_GetAttr(m, a_id_.ptr());
    if (v == nullptr) throw nb::python_error();
    int overflow = 0;
    const long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
    Py_DECREF(v);
    if (x == -1 && PyErr_Occurred()) throw nb::python_error();
    return overflow != 0 || x < 0 || x > 0xFFFFFFFFLL ? -1 : x;
  }

  static bool attr_true(PyObject* m, const nb::str& name) {
    PyObject* v = PyObject_GetAttr(m, name.ptr());
    if (v == nullptr) throw nb::python_error();
    const int t = PyObject_IsTrue(v);
    Py_DECREF(v);
    if (t < 0) throw nb::python_error();
    return t != 0;
  }

  // the strict decode of FrameDatabase.decode: exact length, CRC-8 over ID and data bytes 1..n-1,
  // every signal raw * scale + offset, enum fields' members checked
  int decode_data(const Codec& c, PyObject* data, double* fv, int64_t* iv) const {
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
    const int res = decode_bytes(c, d, n, fv, iv);
    if (have_view) PyBuffer_Release(&view);
    return res;
  }

  int decode_bytes(const Codec& c, const uint8_t* d, Py_ssize_t n, double* fv, int64_t* iv) const {
    if (n != c.length) return BAD_LENGTH;
    uint8_t crc = c.id_state;
    for (Py_ssize_t i = 1; i < n; ++i) crc = crc_table_[crc ^ d[i]];
    if (uint8_t(crc ^ crc_xorout_) != d[0]) return BAD_CRC;
    for (size_t k = 0; k < c.signals.size(); ++k) {
      const Signal& s = c.signals[k];
      uint64_t raw = 0;
      int got = 0, pos = s.start;
      while (got < s.length) {
        const int bit = pos & 7;
        const int take = std::min(8 - bit, s.length - got);
        raw |= uint64_t((d[pos >> 3] >> bit) & ((1u << take) - 1)) << got;
        got += take;
        pos += take;
      }
      int64_t r = int64_t(raw);
      if (s.is_signed && (raw >> (s.length - 1)) & 1) r -= int64_t(1) << s.length;
      if (s.is_int) {
        iv[k] = r * s.iscale + s.ioffset;
        fv[k] = double(iv[k]);  // float(v) of an integer field
      } else {
        iv[k] = 0;
        fv[k] = double(r) * s.scale + s.offset;
      }
    }
    for (const auto& k : c.checks) {
      const int64_t v = iv[k.index];
      if (v < 0 || v >= int64_t(k.allowed.size()) || !k.allowed[size_t(v)]) return INVALID;
    }
    return DECODED;
  }

  void bump(int counter) {  // errors.<name> += 1 on the shared Python object (errors are rare)
    const nb::str& name = names_[size_t(counter)];
    nb::object v = nb::steal(PyObject_GetAttr(errors.ptr(), name.ptr()));
    if (!v.is_valid()) throw nb::python_error();
    nb::object v1 = nb::steal(PyNumber_Add(v.ptr(), one_.ptr()));
    if (!v1.is_valid() || PyObject_SetAttr(errors.ptr(), name.ptr(), v1.ptr()) != 0) throw nb::python_error();
  }

  void flag(int64_t f) {
    if (cur_) cur_c_.flags |= f;
  }

  static nb::object empty() { return nb::steal(PyList_New(0)); }

  static nb::object one(nb::object s) {
    nb::object out = nb::steal(PyList_New(1));
    PyList_SET_ITEM(out.ptr(), 0, s.release().ptr());
    return out;
  }

  // CycleAssembler._sync_step: the step (1..max_sync_gap, 0 for the first SYNC), or -1: rejected
  int64_t sync_step(int64_t c16, int64_t alive) {
    if (!last_cycle16_) return 0;
    const int64_t step = py_mod(c16 - *last_cycle16_, sync_modulo_);
    if (1 <= step && step <= max_sync_gap_) {
      sync_rejects_in_row = 0;
      rejected_run_.reset();
      return step;
    }
    bump(SYNC_REJECTED);
    sync_rejects_in_row += 1;
    last_rejected_alive_ = alive;
    const std::string what =
        step == 0 ? "repeated" : "went from " + std::to_string(*last_cycle16_) + " to " + std::to_string(c16);
    last_sync_rejection = "SYNC counter " + what + " (allowed: +1..+" + std::to_string(max_sync_gap_) + ")";
    flag(step == 0 ? f_repeated_ : f_jump_);
    const int64_t n =
        rejected_run_ && py_mod(c16 - rejected_run_->first, sync_modulo_) == 1 ? rejected_run_->second + 1 : 1;
    rejected_run_ = std::make_pair(c16, n);
    if (n >= resync_run_) {  // a robot that restarted: followed forward
      rejected_run_.reset();
      sync_rejects_in_row = 0;
      const int64_t forward = py_mod(c16 - cycle_, sync_modulo_);
      return forward != 0 ? forward : sync_modulo_;
    }
    return -1;
  }

  void open(int64_t c16, int64_t step, double t_s, bool prev_applied, bool prev_fresh) {
    int64_t flags = 0;
    if (!last_cycle16_) {
      cycle_ = c16;
    } else {
      if (step > 1) {
        bump(CYCLE_JUMPS);
        flags |= f_jump_;
      }
      cycle_ += step;
    }
    last_cycle16_ = c16;
    cur_c_ = Cycle();
    cur_c_.cycle = cycle_;
    cur_c_.t_sync_s = t_s;
    cur_c_.flags = flags | pending_flags_;
    cur_c_.prev_applied = prev_applied;
    cur_c_.prev_fresh = prev_fresh;
    pending_flags_ = 0;
    cur_ = true;
    current_obj_ = nb::cast(OpenCycle{cycle_, t_s});
  }

  void absolute(int64_t joint, int64_t alive, double theta_coarse_rad) {
    if (!u_.last_cycle || py_mod(*u_.last_cycle, alive_modulo_) != alive) {
      for (auto& p : pending_abs_)  // a dict keyed by joint: a later frame replaces, in its place
        if (p.joint == joint) {
          p = PendingAbs{joint, alive, theta_coarse_rad};
          return;
        }
      pending_abs_.push_back(PendingAbs{joint, alive, theta_coarse_rad});
      return;
    }
    check_absolute(*u_.last_cycle, joint, theta_coarse_rad);
  }

  void check_absolute(int64_t cycle, int64_t joint, double theta_coarse_rad) {
    const int64_t coarse = int64_t(std::nearbyint(theta_coarse_rad / coarse_lsb_rad_));
    if (u_.feed_abs(cycle, joint, coarse) == 0) {
      bump(ABS_MISMATCH);
      const bool lost = joint <= joints_ && !u_.position[size_t(joint - 1)] && u_.ever_referenced;
      if (lost)
        last_position_loss = "joint " + std::to_string(joint) +
                             ": ROBOT_MOTOR_ABS disagreed twice in a row with the unwrapped position";
      if (cur_)
        cur_c_.flags |= f_bad_;
      else
        pending_flags_ |= f_bad_;
    }
  }

  void store(const Codec& c, const double* fv) {
    const int n = joints_;
    Cycle& s = cur_c_;
    switch (c.role) {
      case POSITION: {  // classical only (the plan makes it a sensor frame of that layout alone)
        int64_t lows[kMaxJoints];
        for (int j = 0; j < n; ++j) lows[j] = int64_t(std::nearbyint(fv[1 + j] / theta_lsb_rad_));
        if (!u_.feed_low(s.cycle, lows))
          last_position_loss = "cycle " + std::to_string(s.cycle) + ": ROBOT_MOTOR_POS gap past the unwrap bridge of " +
                               std::to_string(u_.bridge_cycles) + " cycles";
        std::vector<PendingAbs> pending;
        pending.swap(pending_abs_);
        for (const auto& ab : pending) {
          if (ab.alive == py_mod(s.cycle, alive_modulo_)) {
            check_absolute(s.cycle, ab.joint, ab.theta_coarse_rad);
          } else {
            bump(LATE);  // no position frame of its cycle came to compare it with
            s.flags |= f_late_;
          }
        }
        s.has_theta = u_.referenced();
        if (s.has_theta)
          for (int j = 0; j < n; ++j) s.theta[j] = double(*u_.position[j]) * theta_lsb_rad_;
        if (!s.has_theta && !u_.ever_referenced) s.flags |= f_unreferenced_;
        return;
      }
      case TORQUE:
        for (int j = 0; j < n; ++j) s.tau[j] = fv[1 + j];
        s.has_tau = true;
        return;
      case ACCEL:
        for (int j = 0; j < 3; ++j) s.acc[j] = fv[1 + j];
        s.has_acc = true;
        return;
      case FD_SENSORS: {
        const int k = int(c.signals.size() - 4) / 2;
        for (int j = 0; j < n; ++j) {
          s.theta[j] = fv[1 + j];
          s.tau[j] = fv[1 + k + j];
        }
        for (int j = 0; j < 3; ++j) s.acc[j] = fv[1 + 2 * k + j];
        s.has_theta = s.has_tau = s.has_acc = true;
        return;
      }
      default:
        return;
    }
  }

  nb::object array(const double* v, int n) const {  // a fresh float64 numpy array, as np.asarray of a tuple
    nb::object a = np_empty_(n);
    Py_buffer view;
    if (PyObject_GetBuffer(a.ptr(), &view, PyBUF_CONTIG) != 0) throw nb::python_error();
    std::memcpy(view.buf, v, sizeof(double) * size_t(n));
    PyBuffer_Release(&view);
    return a;
  }

  nb::object flag_object(int64_t flags) {  // SampleFlag(flags), one object per value (an enum call costs ~1 us)
    if (flags < 0 || flags >= int64_t(flag_cache_.size())) return flag_cls_(flags);
    nb::object& f = flag_cache_[size_t(flags)];
    if (!f.is_valid()) f = flag_cls_(flags);
    return f;
  }

  // CycleAssembler._close: the missing frames flagged and counted, the robot's fault bits; a Sample
  nb::object close(double t_s) {
    Cycle& s = cur_c_;
    if (!s.has_theta || !s.has_tau || !s.has_acc) {
      const bool unreferenced = (s.flags & f_unreferenced_) != 0;
      if (!s.has_theta && !unreferenced) {
        s.flags |= f_missing_position_;
        bump(MISSING);
      }
      if (!s.has_tau) {
        s.flags |= f_missing_torque_;
        bump(MISSING);
      }
      if (!s.has_acc) {
        s.flags |= f_missing_accel_;
        bump(MISSING);
      }
    }
    if (robot_fault_bits_) {
      s.flags |= f_robot_fault_;
      if (robot_fault_bits_ & fault_accel_bits_) s.flags |= f_accel_saturated_;
    }
    cur_ = false;
    current_obj_ = nb::none();
    nb::object none = nb::none();
    // the dataclass's own __init__ only sets its fields in order (the plan checks it has no
    // __post_init__, no slots, no frozen): set them on a bare instance, a third of its cost
    nb::object values[9] = {nb::int_(s.cycle), nb::float_(s.t_sync_s),
                            s.has_theta ? array(s.theta, joints_) : none, s.has_tau ? array(s.tau, joints_) : none,
                            s.has_acc ? array(s.acc, 3) : none, flag_object(s.flags), nb::float_(t_s),
                            nb::bool_(s.prev_applied), nb::bool_(s.prev_fresh)};
    PyTypeObject* type = reinterpret_cast<PyTypeObject*>(sample_cls_.ptr());
    nb::object obj = nb::steal(type->tp_alloc(type, 0));
    if (!obj.is_valid()) throw nb::python_error();
    for (int i = 0; i < 9; ++i)
      if (PyObject_GenericSetAttr(obj.ptr(), sample_fields_[size_t(i)].ptr(), values[i].ptr()) != 0)
        throw nb::python_error();
    return obj;
  }

  int joints_ = 0;
  int64_t max_sync_gap_ = 1, resync_run_ = 20, alive_modulo_ = 16, sync_modulo_ = 65536;
  double theta_lsb_rad_ = 1e-6, coarse_lsb_rad_ = 0.0;
  int64_t robot_fault_bits_ = 0, fault_accel_bits_ = 0;
  int64_t f_missing_position_ = 0, f_missing_torque_ = 0, f_missing_accel_ = 0, f_late_ = 0, f_repeated_ = 0,
          f_bad_ = 0, f_jump_ = 0, f_timeout_ = 0, f_robot_fault_ = 0, f_accel_saturated_ = 0, f_unreferenced_ = 0;
  uint8_t crc_table_[256] = {};
  uint8_t crc_init_ = 0xFF, crc_xorout_ = 0xFF;
  std::vector<uint32_t> own_ids_;
  std::vector<Codec> codecs_;
  int16_t by_std_id_[2048];
  uint32_t all_sensors_ = 0;

  Unwrapper u_;
  std::vector<PendingAbs> pending_abs_;
  int64_t pending_flags_ = 0;
  bool cur_ = false;
  Cycle cur_c_;
  nb::object current_obj_ = nb::none();
  std::optional<int64_t> last_cycle16_;
  int64_t cycle_ = -1;
  std::optional<std::pair<int64_t, int64_t>> rejected_run_;  // (last rejected counter, consistent run length)
  std::optional<int64_t> last_rejected_alive_;

  nb::object sample_cls_, flag_cls_, np_empty_;
  std::vector<nb::str> sample_fields_;
  std::vector<nb::object> flag_cache_;
  nb::object one_ = nb::int_(1);
  std::vector<nb::str> names_;
  nb::str a_id_{"arbitration_id"}, a_ext_{"is_extended_id"}, a_fd_{"is_fd"}, a_remote_{"is_remote_frame"},
      a_data_{"data"};
};

}  // namespace

void bind_assembler(nb::module_& m) {
  nb::class_<OpenCycle>(m, "OpenCycle")
      .def_ro("cycle", &OpenCycle::cycle)
      .def_ro("t_sync_s", &OpenCycle::t_sync_s);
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
