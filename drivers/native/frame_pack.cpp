// drivers._native FramePacker: drivers/fast_frames.py's generated pack_<NAME>(alive, *fields) in C, for
// the frames that both sides send every cycle (the robot's SYNC and sensor frames, the gateway's torque
// command): the same range checks, the same double arithmetic and rounding, the same bits and CRC-8.
//
// What it takes is the generated packer's fast path only: alive an int; a tuple field a tuple or list of
// the signal count whose items are exact floats, ints or bools; a scalar field an exact int, float or bool; every value
// within its plan's [lo, hi] (NaN is not). Anything else (an enum, a numpy scalar as a scalar field, a
// value out of range, a wrong length) calls the generated Python packer with the same arguments, which
// goes on to the reference FrameDatabase.encode exactly as before: so every result is the generated
// packer's, byte for byte (tests/unit/test_fast_frames.py), and every error is raised by the same code.
#include <nanobind/nanobind.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include <Python.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <tuple>
#include <vector>

namespace nb = nanobind;

namespace {

// one signal of MessageCodec._pack_plan: start bit, mask of its length, the range within which the fast
// path packs (outside: the reference saturates or raises), scale and offset
struct PackSlot {
    int start_bit;
    uint64_t mask;
    double lo, hi, scale, offset;
};
using SlotSpec = std::tuple<int, uint64_t, double, double, double, double>;  // (start, mask, lo, hi, scale, offset)

class FramePacker {
public:
    // alive: the AliveCounter's slot; fields: per field of the frame type after alive, 0 for a scalar or
    // the signal count of a tuple; slots: the fields' signals in order; const_data: the bits of the
    // signals no field sets (length = the frame's); crc_table: drivers.crc's 256-byte CRC-8 table;
    // id_state: the CRC register after the frame ID's two bytes; crc_xorout: drivers.crc.CRC8_XOROUT
    // (no bus constant is written here); fallback: the generated pack_<NAME>
    FramePacker(uint32_t can_id, nb::bytes const_data, SlotSpec alive,
                std::vector<int> fields, std::vector<SlotSpec> slots, nb::bytes crc_table,
                int id_state, int crc_xorout, int alive_modulo, nb::object fallback)
        : can_id_(can_id), length_(static_cast<int>(const_data.size())), alive_(slot_of(alive)),
          fields_(std::move(fields)), id_state_(static_cast<uint8_t>(id_state)),
          xorout_(static_cast<uint8_t>(crc_xorout)), alive_modulo_(alive_modulo), fallback_(std::move(fallback)) {
        if (id_state < 0 || id_state > 255 || crc_xorout < 0 || crc_xorout > 255)
            throw nb::value_error("FramePacker: id_state and crc_xorout are bytes (0..255)");
        if (length_ < 1 || length_ > 64) throw nb::value_error("FramePacker: a frame of 1..64 bytes");
        if (crc_table.size() != 256) throw nb::value_error("FramePacker: a 256-byte CRC table");
        if (alive_modulo_ < 1) throw nb::value_error("FramePacker: alive modulo >= 1");
        std::memcpy(const_, const_data.c_str(), length_);
        std::memcpy(table_, crc_table.c_str(), 256);
        size_t need = 0;
        for (int f : fields_) need += f == 0 ? 1 : static_cast<size_t>(f);
        if (need != slots.size()) throw nb::value_error("FramePacker: fields and slots disagree");
        for (const auto& s : slots) slots_.push_back(slot_of(s));
        cid_ = nb::steal(PyLong_FromUnsignedLong(can_id_));
    }

    // pack(alive, *fields) -> (CAN ID, data): the generated packer's result
    nb::object call(nb::args args) {
        uint8_t out[64];
        if (pack(args, out)) {
            PyObject* data = PyBytes_FromStringAndSize(reinterpret_cast<const char*>(out), length_);
            if (data == nullptr) throw nb::python_error();
            PyObject* tup = PyTuple_New(2);
            if (tup == nullptr) {
                Py_DECREF(data);
                throw nb::python_error();
            }
            PyTuple_SET_ITEM(tup, 0, cid_.inc_ref().ptr());
            PyTuple_SET_ITEM(tup, 1, data);
            return nb::steal(tup);
        }
        if (!fallback_.is_valid()) throw nb::type_error("FramePacker: cleared (its frame codec was freed)");
        return fallback_(*args);
    }

    // the collector's view of the one reference that can close a cycle: fallback -> its namespace ->
    // the frame database -> its FastFrames -> this packer
    static int traverse(PyObject* self, visitproc visit, void* arg) {
        Py_VISIT(Py_TYPE(self));
        if (!nb::inst_ready(self)) return 0;  // during __init__: no C++ state yet
        Py_VISIT(nb::inst_ptr<FramePacker>(self)->fallback_.ptr());
        return 0;
    }

    static int clear(PyObject* self) {
        nb::inst_ptr<FramePacker>(self)->fallback_ = nb::object();
        return 0;
    }

    int length() const { return length_; }

private:
    static PackSlot slot_of(const SlotSpec& s) {
        const auto& [start, mask, lo, hi, scale, offset] = s;
        if (start < 0 || start > 511) throw nb::value_error("FramePacker: a slot's start bit out of range");
        return {start, mask, lo, hi, scale, offset};
    }

    // the generated packer's `packed`: range check (False for NaN), then _int(_round((v - offset) / scale)),
    // each step only where the generated code has it (offset 0.0: no subtraction, scale 1.0: no division)
    bool put(const PackSlot& s, double v, uint8_t* out) const {
        if (!(s.lo <= v && v <= s.hi)) return false;
        double x = s.offset == 0.0 ? v : v - s.offset;
        if (s.scale != 1.0) x = x / s.scale;
        x = std::nearbyint(x);  // round half to even, as Python's round() of a float
        if (!(std::fabs(x) < 9.2e18)) return false;  // not an int64: the Python path decides
        const uint64_t raw = static_cast<uint64_t>(static_cast<int64_t>(x)) & s.mask;
        // OR raw << start_bit into the little-endian data (a Python int's to_bytes)
        const int byte0 = s.start_bit >> 3, shift = s.start_bit & 7;
        unsigned __int128 word = static_cast<unsigned __int128>(raw) << shift;
        for (int b = byte0; word != 0; ++b, word >>= 8) {
            if (b >= length_) return false;  // bits beyond the frame: not a plan the generator makes
            out[b] |= static_cast<uint8_t>(word & 0xFF);
        }
        return true;
    }

    // a scalar field: bool as 0/1, an exact int or float as it is; anything else (an enum, a subclass)
    // is the Python path's (the generated code converts enums and refuses other classes)
    static bool scalar(PyObject* o, double& v) {
        if (o == Py_True || o == Py_False) {
            v = o == Py_True ? 1.0 : 0.0;
            return true;
        }
        if (PyFloat_CheckExact(o)) {
            v = PyFloat_AS_DOUBLE(o);
            return true;
        }
        if (PyLong_CheckExact(o)) {
            int overflow = 0;
            const long long i = PyLong_AsLongLongAndOverflow(o, &overflow);
            if (overflow != 0 || (i == -1 && PyErr_Occurred())) {
                PyErr_Clear();
                return false;
            }
            if (i > (1LL << 53) || i < -(1LL << 53)) return false;  // beyond exact doubles: Python's
            v = static_cast<double>(i);
            return true;
        }
        return false;
    }

    bool pack(const nb::args& args, uint8_t* out) const {
        const Py_ssize_t n = static_cast<Py_ssize_t>(args.size());
        if (n != static_cast<Py_ssize_t>(fields_.size()) + 1) return false;
        std::memcpy(out, const_, length_);
        PyObject* a = PyTuple_GET_ITEM(args.ptr(), 0);
        if (!PyLong_CheckExact(a)) return false;
        int overflow = 0;
        const long long alive = PyLong_AsLongLongAndOverflow(a, &overflow);
        if (overflow != 0 || (alive == -1 && PyErr_Occurred())) {
            PyErr_Clear();
            return false;
        }
        const long long m = alive_modulo_;
        const long long alive_mod = ((alive % m) + m) % m;  // Python's % (the sign of the divisor)
        if (!put(alive_, static_cast<double>(alive_mod), out)) return false;
        size_t k = 0;
        for (size_t f = 0; f < fields_.size(); ++f) {
            PyObject* o = PyTuple_GET_ITEM(args.ptr(), static_cast<Py_ssize_t>(f) + 1);
            const int count = fields_[f];
            if (count == 0) {
                double v;
                if (!scalar(o, v) || !put(slots_[k++], v, out)) return false;
                continue;
            }
            PyObject** items;
            Py_ssize_t size;
            if (PyTuple_CheckExact(o)) {
                items = &PyTuple_GET_ITEM(o, 0);
                size = PyTuple_GET_SIZE(o);
            } else if (PyList_CheckExact(o)) {
                items = &PyList_GET_ITEM(o, 0);
                size = PyList_GET_SIZE(o);
            } else {
                return false;
            }
            if (size != count) return false;
            for (int i = 0; i < count; ++i) {
                PyObject* item = items[i];
                double v;
                if (PyFloat_CheckExact(item)) {
                    v = PyFloat_AS_DOUBLE(item);
                } else if (!scalar(item, v)) {  // float() of an int is the same double for |i| <= 2**53
                    return false;
                }
                if (!put(slots_[k++], v, out)) return false;
            }
        }
        // CRC-8 over the ID's two bytes (the register after them: id_state) and data bytes 1..n-1
        uint8_t crc = id_state_;
        for (int b = 1; b < length_; ++b) crc = table_[crc ^ out[b]];
        out[0] = static_cast<uint8_t>(crc ^ xorout_);
        return true;
    }

    uint32_t can_id_;
    int length_;
    PackSlot alive_;
    std::vector<int> fields_;
    std::vector<PackSlot> slots_;
    uint8_t const_[64];
    uint8_t table_[256];
    uint8_t id_state_;
    uint8_t xorout_;
    int alive_modulo_;
    nb::object fallback_;
    nb::object cid_;
};

}  // namespace

PyType_Slot frame_packer_slots[] = {{Py_tp_traverse, reinterpret_cast<void*>(&FramePacker::traverse)},
                                     {Py_tp_clear, reinterpret_cast<void*>(&FramePacker::clear)},
                                     {0, nullptr}};

void bind_frame_pack(nb::module_& m) {
    nb::class_<FramePacker>(m, "FramePacker", nb::type_slots(frame_packer_slots))
        .def(nb::init<uint32_t, nb::bytes, SlotSpec, std::vector<int>, std::vector<SlotSpec>,
                      nb::bytes, int, int, int, nb::object>(),
             nb::arg("can_id"), nb::arg("const_data"), nb::arg("alive"), nb::arg("fields"), nb::arg("slots"),
             nb::arg("crc_table"), nb::arg("id_state"), nb::arg("crc_xorout"), nb::arg("alive_modulo"),
             nb::arg("fallback"))
        .def("__call__", &FramePacker::call, "pack(alive, *fields) -> (CAN ID, data), as the generated packer")
        .def_prop_ro("length", &FramePacker::length);
}
