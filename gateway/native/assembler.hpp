// Mirrors gateway/runtime/assembler.py: CycleAssembler.feed / poll / _close, the gateway's per-frame
// path, for both layouts, with drivers/motor_wire.py's MotorUnwrapper; tested against the reference
// frame by frame (tests/parity/test_native_assembler.py), through gateway._native.CycleAssemblerCore
// (bindings.cpp) and gateway/runtime/native_assembler.py's NativeCycleAssembler, its Python face.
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
//
// Plain C++: no Python. What the reference keeps in Python objects (its FrameErrorCounts, the Samples
// it closes, the open cycle) reaches the caller through AssemblerEvents, at the points the reference
// touches them; a frame is read through the caller's accessor (feed's Frame), in the reference's order.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace elastic_hil::gateway {

constexpr int kMaxFrameJoints = 8;  // the most joints a layout's frames carry
constexpr int kMaxSignals = 40;

// what a frame's fields mean; the plan names each codec's role (0: decoded and checked, then ignored)
enum Role : int { OTHER = 0, SYNC = 1, POSITION = 2, TORQUE = 3, ACCEL = 4, ABSOLUTE = 5, STATUS = 6, FD_SENSORS = 7 };

// the counters of gateway.runtime.assembler.FrameErrorCounts the assembler counts into, in this order
enum FrameError : int {
  BAD_CRC = 0, BAD_LENGTH, UNKNOWN_ID, LATE, REPEATED, MISSING, CYCLE_JUMPS, INVALID, BAD_FLAGS, SYNC_REJECTED,
  ABS_MISMATCH
};
constexpr int kFrameErrors = ABS_MISMATCH + 1;
constexpr int DECODED = 100;  // decode_bytes: the frame decoded (else the FrameError that refused it)

// FrameErrorCounts' field of each FrameError
inline const char* frame_error_name(int e) {
  static const char* const names[kFrameErrors] = {"bad_crc",     "bad_length", "unknown_id", "late",
                                                  "repeated",    "missing",    "cycle_jumps", "invalid",
                                                  "bad_flags",   "sync_rejected", "abs_mismatch"};
  return names[e];
}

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
  bool sensor = false;  // one of the layout's sensor frames (the plan's "sensor")
  std::vector<Signal> signals;  // AliveCounter, then the fields' signals in _FIELD_SIGNALS order
  std::vector<Check> checks;
  // set by CycleAssembler from the plan:
  int sensor_bit = -1;   // the layout's sensor frames: their bit in the cycle's got-mask
  uint8_t id_state = 0;  // the CRC register after the 2 ID bytes
};

// SampleFlag's values (gateway.runtime.assembler), as the plan hands them over
struct SampleFlags {
  int64_t missing_position = 0, missing_torque = 0, missing_accel = 0, late = 0, repeated = 0, bad = 0, jump = 0,
          timeout = 0, robot_fault = 0, accel_saturated = 0, unreferenced = 0;
};

// gateway/runtime/native_assembler.py's assembler_plan, as C++ values
struct AssemblerPlan {
  int joints = 0;
  double timeout_s = 0.0;
  int64_t max_sync_gap = 1, resync_run = 20, alive_modulo = 16, sync_modulo = 65536;
  double theta_lsb_rad = 1e-6, coarse_lsb_rad = 0.0;
  int64_t robot_fault_bits = 0, fault_accel_bits = 0;
  SampleFlags flags;
  std::array<uint8_t, 256> crc_table{};
  uint8_t crc_init = 0xFF, crc_xorout = 0xFF;
  std::vector<uint32_t> own_ids;
  std::vector<Codec> codecs;
  int bridge_cycles = 0, abs_mismatch_limit = 0, coarse_shift = 0;  // MotorUnwrapper's
  int64_t wrap_counts = 0;
};

// ---- the plan's checks (each throws std::invalid_argument; the constructor makes them all, the
// ---- bindings each one as they read the plan, so a bad plan fails at its first bad entry) -------

inline void check_joints(int joints) {
  if (joints < 1 || joints > kMaxFrameJoints) throw std::invalid_argument("CycleAssemblerCore: joints out of range");
}

inline void check_signal(const Signal& s, int frame_length) {
  if (s.length < 1 || s.length > 63 || s.start < 0 || s.start + s.length > 8 * frame_length)
    throw std::invalid_argument("CycleAssemblerCore: a signal outside its frame");
}

inline void check_signal_count(const Codec& c) {
  if (c.signals.empty() || c.signals.size() > size_t(kMaxSignals))
    throw std::invalid_argument("CycleAssemblerCore: a frame without signals or with too many");
}

inline void check_enum(const Check& k, const Codec& c) {
  if (k.index < 1 || k.index >= int(c.signals.size()) || !c.signals[k.index].is_int)
    throw std::invalid_argument("CycleAssemblerCore: an enum check on no integer signal");
}

inline void check_widths(const Codec& c) {
  const size_t n = c.signals.size();
  bool ok = true;
  switch (c.role) {
    case SYNC: case STATUS: ok = n == 4; break;
    case ABSOLUTE: ok = n == 3; break;
    case ACCEL: ok = n == 4; break;
    case POSITION: case TORQUE: ok = n >= 2 && n - 1 <= size_t(kMaxFrameJoints); break;
    case FD_SENSORS: ok = n >= 6 && (n - 4) % 2 == 0 && (n - 4) / 2 <= size_t(kMaxFrameJoints); break;
    default: break;
  }
  if (!ok) throw std::invalid_argument("CycleAssemblerCore: a frame's fields do not fit its role");
  if ((c.role == SYNC && !(c.signals[1].is_int && c.signals[2].is_int && c.signals[3].is_int)) ||
      (c.role == STATUS && !c.signals[2].is_int) || (c.role == ABSOLUTE && !c.signals[1].is_int) ||
      !c.signals[0].is_int)
    throw std::invalid_argument("CycleAssemblerCore: an integer field on a scaled signal");
}

// one codec: its signals, its enum checks, its fields against its role
inline void check_codec(const Codec& c) {
  for (const Signal& s : c.signals) check_signal(s, c.length);
  check_signal_count(c);
  for (const Check& k : c.checks) check_enum(k, c);
  check_widths(c);
}

inline void check_sensor_frames(int sensor_frames) {
  if (sensor_frames == 0 || sensor_frames > 31) throw std::invalid_argument("CycleAssemblerCore: no sensor frames");
}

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
  double theta[kMaxFrameJoints] = {}, tau[kMaxFrameJoints] = {}, acc[3] = {};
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

// What the assembler reports as it goes, at the points where the reference touches its Python
// objects: the bindings count into the shared FrameErrorCounts and build the reference's Samples
class AssemblerEvents {
 public:
  virtual void count(FrameError e) = 0;                 // errors.<frame_error_name(e)> += 1
  virtual void opened(const OpenCycle& current) = 0;    // a SYNC opened a cycle (CycleAssembler.current)
  virtual void closed(const Cycle& s, double t_s) = 0;  // the open cycle closed at t_s: its Sample

 protected:
  ~AssemblerEvents() = default;
};

// A frame as feed reads it; the bindings read python-can's Message through the same interface
struct RawFrame {
  int64_t arbitration_id = -1;  // -1: no ID a frame of the DBC can have
  bool is_remote = false, is_extended = false, is_fd = false;
  const uint8_t* bytes = nullptr;
  std::ptrdiff_t size = 0;

  int64_t id() const { return arbitration_id; }
  bool remote() const { return is_remote; }
  bool extended() const { return is_extended; }
  bool fd() const { return is_fd; }
  template <class Decode>
  int data(Decode&& decode) const {
    return decode(bytes, size);
  }
};

class CycleAssembler {
 public:
  // events: kept by reference, must outlive the assembler (it is told nothing while constructed)
  CycleAssembler(AssemblerPlan plan, AssemblerEvents& events) : events_(&events) {
    check_joints(plan.joints);
    joints_ = plan.joints;
    timeout_s = plan.timeout_s;
    max_sync_gap_ = plan.max_sync_gap;
    resync_run_ = plan.resync_run;
    alive_modulo_ = plan.alive_modulo;
    sync_modulo_ = plan.sync_modulo;
    theta_lsb_rad_ = plan.theta_lsb_rad;
    coarse_lsb_rad_ = plan.coarse_lsb_rad;
    robot_fault_bits_ = plan.robot_fault_bits;
    fault_accel_bits_ = plan.fault_accel_bits;
    f_ = plan.flags;
    crc_table_ = plan.crc_table;
    crc_init_ = plan.crc_init;
    crc_xorout_ = plan.crc_xorout;
    own_ids_ = std::move(plan.own_ids);
    for (auto& v : by_std_id_) v = -1;
    int sensor_bits = 0;
    for (Codec& c : plan.codecs) {
      c.sensor_bit = c.sensor ? sensor_bits++ : -1;
      check_codec(c);
      uint8_t crc = crc_init_;
      crc = crc_table_[crc ^ (c.id & 0xFF)];
      crc = crc_table_[crc ^ ((c.id >> 8) & 0xFF)];
      c.id_state = crc;
      const int index = int(codecs_.size());
      if (c.id < 2048) by_std_id_[c.id] = int16_t(index);
      codecs_.push_back(std::move(c));
    }
    check_sensor_frames(sensor_bits);
    all_sensors_ = (uint32_t(1) << sensor_bits) - 1;

    u_.joints = joints_;
    u_.bridge_cycles = plan.bridge_cycles;
    u_.mismatch_limit = plan.abs_mismatch_limit;
    u_.coarse_shift = plan.coarse_shift;
    u_.wrap = plan.wrap_counts;
    u_.position.assign(joints_, std::nullopt);
    u_.last_low.assign(joints_, std::nullopt);
    u_.mismatches_in_row.assign(joints_, 0);
  }

  CycleAssembler(const CycleAssembler&) = delete;
  CycleAssembler& operator=(const CycleAssembler&) = delete;

  // CycleAssembler.feed: one received frame; the samples it closed go to events.closed. Frame: see
  // RawFrame (id(), remote(), extended(), fd(), data(decode)), each read only where the reference reads it
  template <class Frame>
  void feed(const Frame& msg, double t_s) {
    const int64_t cid = msg.id();  // -1: no ID a frame of the DBC can have (unknown, as the reference finds)
    for (uint32_t own : own_ids_)
      if (cid == int64_t(own)) return;  // our own IDs: the runtime tells its own echoes from a second master's
    const Codec* c = cid >= 0 ? find(uint32_t(cid)) : nullptr;
    if (c == nullptr) {
      count(UNKNOWN_ID);  // FrameDatabase.decode's UnknownFrameError: counted, not flagged
      return;
    }
    if (msg.remote() || msg.extended() != c->is_extended || msg.fd() != c->is_fd) {
      count(BAD_FLAGS);  // e.g. an extended 0x080 is not our SYNC
      flag(f_.bad);
      return;
    }
    double fv[kMaxSignals];
    int64_t iv[kMaxSignals];
    const int res =
        msg.data([&](const uint8_t* d, std::ptrdiff_t n) { return decode_bytes(*c, d, n, fv, iv); });
    if (res != DECODED) {
      count(FrameError(res));
      flag(f_.bad);
      return;
    }
    if (c->sensor_bit >= 0) {
      if (!cur_ || iv[0] != py_mod(cur_c_.cycle, alive_modulo_)) {
        count(LATE);
        flag(f_.late);
        return;
      }
      const uint32_t bit = uint32_t(1) << c->sensor_bit;
      if (cur_c_.got & bit) {
        count(REPEATED);
        cur_c_.flags |= f_.repeated;
        return;
      }
      cur_c_.got |= bit;
      store(*c, fv);
      if (cur_c_.got == all_sensors_) close(t_s);
      return;
    }
    switch (c->role) {
      case SYNC: {
        const int64_t step = sync_step(iv[1], iv[0]);
        if (step < 0) return;  // rejected: the open cycle stays open (a duplicate is not a new cycle)
        if (cur_) close(t_s);
        open(iv[1], step, t_s, iv[2] != 0, iv[3] != 0);
        return;
      }
      case STATUS:
        robot_fault_bits_ = iv[2];
        return;
      case ABSOLUTE:
        absolute(iv[1], iv[0], fv[2]);  // classical only (the plan's role)
        return;
      default:
        return;
    }
  }

  void feed(const RawFrame& msg, double t_s) { feed<RawFrame>(msg, t_s); }

  // CycleAssembler.poll: close the open cycle if its timeout has passed
  void poll(double t_s) {
    if (cur_ && t_s - cur_c_.t_sync_s > timeout_s) {
      cur_c_.flags |= f_.timeout;  // ORed after _close's flags in the reference: the same bits
      close(t_s);
    }
  }

  bool is_open() const { return cur_; }
  OpenCycle current() const { return OpenCycle{cur_c_.cycle, cur_c_.t_sync_s}; }  // while is_open()

  std::optional<int64_t> last_rejected_alive() const { return last_rejected_alive_; }
  void set_last_rejected_alive(std::optional<int64_t> v) { last_rejected_alive_ = v; }

  const Unwrapper& unwrapper() const { return u_; }  // classical layout; untouched on FD
  int joints() const { return joints_; }
  int64_t robot_fault_bits() const { return robot_fault_bits_; }

  // the strict decode of FrameDatabase.decode: exact length, CRC-8 over ID and data bytes 1..n-1,
  // every signal raw * scale + offset, enum fields' members checked; DECODED or the FrameError
  int decode_bytes(const Codec& c, const uint8_t* d, std::ptrdiff_t n, double* fv, int64_t* iv) const {
    if (n != c.length) return BAD_LENGTH;
    uint8_t crc = c.id_state;
    for (std::ptrdiff_t i = 1; i < n; ++i) crc = crc_table_[crc ^ d[i]];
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

  double timeout_s = 0.0;
  int64_t sync_rejects_in_row = 0;
  std::string last_sync_rejection, last_position_loss;

 private:
  const Codec* find(uint32_t cid) const {
    if (cid < 2048) {
      const int i = by_std_id_[cid];
      return i >= 0 ? &codecs_[i] : nullptr;
    }
    for (const auto& c : codecs_)
      if (c.id == cid) return &c;
    return nullptr;
  }

  void count(FrameError e) { events_->count(e); }  // errors.<name> += 1 (errors are rare)

  void flag(int64_t f) {
    if (cur_) cur_c_.flags |= f;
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
    count(SYNC_REJECTED);
    sync_rejects_in_row += 1;
    last_rejected_alive_ = alive;
    const std::string what =
        step == 0 ? "repeated" : "went from " + std::to_string(*last_cycle16_) + " to " + std::to_string(c16);
    last_sync_rejection = "SYNC counter " + what + " (allowed: +1..+" + std::to_string(max_sync_gap_) + ")";
    flag(step == 0 ? f_.repeated : f_.jump);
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
        count(CYCLE_JUMPS);
        flags |= f_.jump;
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
    events_->opened(OpenCycle{cycle_, t_s});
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
      count(ABS_MISMATCH);
      const bool lost = joint <= joints_ && !u_.position[size_t(joint - 1)] && u_.ever_referenced;
      if (lost)
        last_position_loss = "joint " + std::to_string(joint) +
                             ": ROBOT_MOTOR_ABS disagreed twice in a row with the unwrapped position";
      if (cur_)
        cur_c_.flags |= f_.bad;
      else
        pending_flags_ |= f_.bad;
    }
  }

  void store(const Codec& c, const double* fv) {
    const int n = joints_;
    Cycle& s = cur_c_;
    switch (c.role) {
      case POSITION: {  // classical only (the plan makes it a sensor frame of that layout alone)
        int64_t lows[kMaxFrameJoints];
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
            count(LATE);  // no position frame of its cycle came to compare it with
            s.flags |= f_.late;
          }
        }
        s.has_theta = u_.referenced();
        if (s.has_theta)
          for (int j = 0; j < n; ++j) s.theta[j] = double(*u_.position[j]) * theta_lsb_rad_;
        if (!s.has_theta && !u_.ever_referenced) s.flags |= f_.unreferenced;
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

  // CycleAssembler._close: the missing frames flagged and counted, the robot's fault bits; the
  // Sample goes to events.closed
  void close(double t_s) {
    Cycle& s = cur_c_;
    if (!s.has_theta || !s.has_tau || !s.has_acc) {
      const bool unreferenced = (s.flags & f_.unreferenced) != 0;
      if (!s.has_theta && !unreferenced) {
        s.flags |= f_.missing_position;
        count(MISSING);
      }
      if (!s.has_tau) {
        s.flags |= f_.missing_torque;
        count(MISSING);
      }
      if (!s.has_acc) {
        s.flags |= f_.missing_accel;
        count(MISSING);
      }
    }
    if (robot_fault_bits_) {
      s.flags |= f_.robot_fault;
      if (robot_fault_bits_ & fault_accel_bits_) s.flags |= f_.accel_saturated;
    }
    cur_ = false;
    events_->closed(s, t_s);
  }

  AssemblerEvents* events_;
  int joints_ = 0;
  int64_t max_sync_gap_ = 1, resync_run_ = 20, alive_modulo_ = 16, sync_modulo_ = 65536;
  double theta_lsb_rad_ = 1e-6, coarse_lsb_rad_ = 0.0;
  int64_t robot_fault_bits_ = 0, fault_accel_bits_ = 0;
  SampleFlags f_;
  std::array<uint8_t, 256> crc_table_{};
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
  std::optional<int64_t> last_cycle16_;
  int64_t cycle_ = -1;
  std::optional<std::pair<int64_t, int64_t>> rejected_run_;  // (last rejected counter, consistent run length)
  std::optional<int64_t> last_rejected_alive_;
};

}  // namespace elastic_hil::gateway
