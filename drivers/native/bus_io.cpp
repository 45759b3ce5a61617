// drivers._native: the per-frame recv/send on the sockets python-can opened (drivers/fast_io.py).
//
// python-can keeps opening the bus, its configuration, filters and error handling; this module only
// replaces the per-frame work on two interfaces whose socket format is fixed:
//   - SocketCAN CAN_RAW: struct can_frame / canfd_frame, SO_TIMESTAMPNS ancillary data
//     (can/interfaces/socketcan/socketcan.py: capture_message, build_can_frame);
//   - udp_multicast: one msgpack map per datagram (can/interfaces/udp_multicast/utils.py
//     pack_message/unpack_message, bus.py GeneralPurposeUdpMulticastBus.recv/send).
// The frames returned are real can.Message objects (their slots written directly: what
// Message.__init__ would store), so every consumer sees what python-can would have given it.
// A udp datagram that is not exactly the shape python-can packs is handed back raw, for python-can's
// own unpack (which raises where it must): nothing is guessed at. A SocketCAN frame of a length or
// payload length the kernel never delivers raises CanOperationError instead of becoming a frame.
#include <nanobind/nanobind.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/optional.h>

#include <Python.h>
#include <structmember.h>

#include <arpa/inet.h>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <optional>
#include <ctime>
#include <netinet/in.h>
#include <poll.h>
#include <string>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <tuple>
#include <vector>

namespace nb = nanobind;

namespace {

// <linux/can.h>, spelled out: the host that builds this may have no CAN headers
constexpr uint32_t CAN_EFF_FLAG = 0x80000000U, CAN_RTR_FLAG = 0x40000000U, CAN_ERR_FLAG = 0x20000000U;
constexpr uint32_t CAN_EFF_MASK = 0x1FFFFFFFU, CAN_SFF_MASK = 0x7FFU;
constexpr uint8_t CANFD_BRS = 0x01, CANFD_ESI = 0x02, CANFD_FDF = 0x04;
constexpr size_t CAN_MTU = 16, CANFD_MTU = 72;
constexpr int SO_TIMESTAMPNS_ = 35;       // python-can's constant (SO_TIMESTAMPNS_OLD on x86-64)
constexpr unsigned long SIOCGSTAMP_ = 0x8906;
constexpr size_t UDP_MAX_BUFFER = 4096;   // GeneralPurposeUdpMulticastBus.max_buffer
constexpr uint8_t CAN_FD_DLC[16] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64};

// ---- can.Message, built as Message.__init__ would leave it ----------------------------------------
enum Slot { TIMESTAMP, ARBITRATION_ID, IS_EXTENDED_ID, IS_REMOTE_FRAME, IS_ERROR_FRAME, CHANNEL, DLC, DATA,
            IS_FD, IS_RX, BITRATE_SWITCH, ERROR_STATE_INDICATOR, N_SLOTS };
const char* const SLOT_NAMES[N_SLOTS] = {"timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                                         "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx",
                                         "bitrate_switch", "error_state_indicator"};
PyTypeObject* g_message = nullptr;
Py_ssize_t g_offset[N_SLOTS];
PyObject* g_empty_tuple = nullptr;
PyObject* g_operation_error = nullptr;  // can.CanOperationError
PyObject* g_timeout_error = nullptr;    // can.CanTimeoutError
PyObject* g_attr[N_SLOTS];              // interned slot names, for reading a Message to send

void init(nb::handle message_type, nb::handle operation_error, nb::handle timeout_error) {
    if (!PyType_Check(message_type.ptr()))
        throw nb::type_error("init: can.Message expected");
    auto* t = reinterpret_cast<PyTypeObject*>(message_type.ptr());
    for (int i = 0; i < N_SLOTS; ++i) {
        // each field must be a plain __slots__ member (an object pointer at a fixed offset): then
        // writing it directly is what `msg.field = value` does on a fresh object
        PyObject* d = PyDict_GetItemString(t->tp_dict, SLOT_NAMES[i]);
        if (d == nullptr || !Py_IS_TYPE(d, &PyMemberDescr_Type))
            throw nb::type_error((std::string("can.Message.") + SLOT_NAMES[i] + " is not a __slots__ member").c_str());
        auto* m = reinterpret_cast<PyMemberDescrObject*>(d)->d_member;
        if (m->type != T_OBJECT_EX || (m->flags & READONLY))
            throw nb::type_error((std::string("can.Message.") + SLOT_NAMES[i] + " is not a writable object slot").c_str());
        g_offset[i] = m->offset;
        g_attr[i] = PyUnicode_InternFromString(SLOT_NAMES[i]);
    }
    if (t->tp_new != PyBaseObject_Type.tp_new)
        throw nb::type_error("can.Message has its own __new__: its slots cannot be filled directly");
    Py_INCREF(t);
    g_message = t;
    g_empty_tuple = PyTuple_New(0);
    g_operation_error = operation_error.inc_ref().ptr();
    g_timeout_error = timeout_error.inc_ref().ptr();
}

struct Fields {
    double timestamp = 0.0;
    uint32_t arbitration_id = 0;
    bool is_extended_id = true, is_remote_frame = false, is_error_frame = false;
    PyObject* channel = nullptr;  // borrowed or owned by the caller; nullptr: None
    int dlc = 0;
    const uint8_t* data = nullptr;
    size_t n_data = 0;
    bool is_fd = false, is_rx = true, bitrate_switch = false, error_state_indicator = false;
};

inline void put(PyObject* obj, Slot s, PyObject* value) {  // steals value
    *reinterpret_cast<PyObject**>(reinterpret_cast<char*>(obj) + g_offset[s]) = value;
}
inline PyObject* boolean(bool b) { return Py_NewRef(b ? Py_True : Py_False); }

nb::object make_message(const Fields& f) {
    if (g_message == nullptr) throw std::runtime_error("drivers._native.init was not called");
    PyObject* m = g_message->tp_new(g_message, g_empty_tuple, nullptr);
    if (m == nullptr) throw nb::python_error();
    nb::object msg = nb::steal(m);
    PyObject* ts = PyFloat_FromDouble(f.timestamp);
    PyObject* id = PyLong_FromUnsignedLong(f.arbitration_id);
    PyObject* dlc = PyLong_FromLong(f.dlc);
    // Message.__init__: a remote frame's data is always empty
    PyObject* data = PyByteArray_FromStringAndSize(reinterpret_cast<const char*>(f.data),
                                                   f.is_remote_frame ? 0 : static_cast<Py_ssize_t>(f.n_data));
    if (!ts || !id || !dlc || !data) {
        Py_XDECREF(ts); Py_XDECREF(id); Py_XDECREF(dlc); Py_XDECREF(data);
        throw nb::python_error();
    }
    put(m, TIMESTAMP, ts);
    put(m, ARBITRATION_ID, id);
    put(m, IS_EXTENDED_ID, boolean(f.is_extended_id));
    put(m, IS_REMOTE_FRAME, boolean(f.is_remote_frame));
    put(m, IS_ERROR_FRAME, boolean(f.is_error_frame));
    put(m, CHANNEL, Py_NewRef(f.channel ? f.channel : Py_None));
    put(m, DLC, dlc);
    put(m, DATA, data);
    put(m, IS_FD, boolean(f.is_fd));
    put(m, IS_RX, boolean(f.is_rx));
    put(m, BITRATE_SWITCH, boolean(f.bitrate_switch));
    put(m, ERROR_STATE_INDICATOR, boolean(f.error_state_indicator));
    return msg;
}

// Message._check (python-can 4.6.1), on what a frame carries: false where python-can's
// Message(check=True) would raise ValueError
bool message_valid(const Fields& f) {
    if (!(f.timestamp >= 0.0) || std::isinf(f.timestamp)) return false;
    if (f.is_remote_frame && (f.is_error_frame || f.is_fd)) return false;
    if (f.is_extended_id ? f.arbitration_id >= 0x20000000U : f.arbitration_id >= 0x800U) return false;
    if (f.dlc < 0 || f.dlc > (f.is_fd ? 64 : 8)) return false;
    if (f.is_remote_frame ? f.n_data != 0 : static_cast<size_t>(f.dlc) != f.n_data) return false;
    if (!f.is_fd && (f.bitrate_switch || f.error_state_indicator)) return false;
    return true;
}

[[noreturn]] void raise(PyObject* type, const std::string& text, int err = 0) {
    PyObject* exc = err ? PyObject_CallFunction(type, "si", text.c_str(), err)
                        : PyObject_CallFunction(type, "s", text.c_str());
    if (exc != nullptr) {
        PyErr_SetObject(type, exc);
        Py_DECREF(exc);
    }
    throw nb::python_error();
}
std::string os_text(const char* what, int err) { return std::string(what) + ": " + std::strerror(err); }

// ---- filters: BusABC._matches_filters ------------------------------------------------------------
struct Filter { uint32_t can_id, can_mask; int extended; };  // extended: -1 when the filter has no key

struct Filters {
    bool none = true;  // BusABC._filters is None: everything matches
    std::vector<Filter> list;
    void set(std::optional<std::vector<std::tuple<uint32_t, uint32_t, int>>> f) {
        list.clear();
        none = !f.has_value();
        if (f) for (auto& [id, mask, ext] : *f) list.push_back({id, mask, ext});
    }
    bool matches(uint32_t id, bool extended) const {
        if (none) return true;
        for (const Filter& f : list) {
            if (f.extended >= 0 && static_cast<bool>(f.extended) != extended) continue;
            if (((f.can_id ^ id) & f.can_mask) == 0) return true;
        }
        return false;
    }
};

// ---- waiting: ppoll with the GIL released, EINTR handled as CPython's select does (PEP 475) --------
double now_s() {
    timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return static_cast<double>(t.tv_sec) + t.tv_nsec * 1e-9;
}

// 1 readable/writable, 0 timeout, -errno on failure; timeout_s < 0: wait for ever
int wait_fd(int fd, short events, double timeout_s) {
    const double deadline = timeout_s < 0 ? 0.0 : now_s() + timeout_s;
    for (;;) {
        pollfd p{fd, events, 0};
        timespec ts{}, *tsp = nullptr;
        if (timeout_s >= 0) {
            double left = deadline - now_s();
            if (left < 0) left = 0;
            ts.tv_sec = static_cast<time_t>(left);
            ts.tv_nsec = static_cast<long>((left - static_cast<double>(ts.tv_sec)) * 1e9);
            tsp = &ts;
        }
        int r;
        {
            nb::gil_scoped_release nogil;
            r = ppoll(&p, 1, tsp, nullptr);
        }
        if (r < 0) {
            if (errno == EINTR) {
                if (PyErr_CheckSignals() != 0) throw nb::python_error();
                continue;
            }
            return -errno;
        }
        if (r == 0) return 0;
        if (p.revents & POLLNVAL) return -EBADF;  // select raises EBADF on a closed descriptor
        return 1;  // POLLERR/POLLHUP too: select calls it ready, and the read then reports the error
    }
}

// the remaining time of BusABC.recv's loop after a frame it did not return; < 0 stops (None)
inline bool time_left(double timeout_s, double t0, double& left) {
    if (timeout_s < 0) return true;
    left = timeout_s - (now_s() - t0);
    return left > 0;
}

// One frame for BusABC.recv's loop: read_one() takes a queued frame without waiting (false: none
// queued); only the wait between reads releases the GIL (see UdpMulticastIO::receive). False: the
// timeout passed. A wake-up with nothing to read waits again for what is left of the timeout.
template <class ReadOne>
bool next_frame(int fd, double timeout_s, double t0, double& left, const char* wait_error, ReadOne&& read_one) {
    for (;;) {
        if (read_one()) return true;
        int w = wait_fd(fd, POLLIN, left);
        if (w < 0) raise(g_operation_error, os_text(wait_error, -w), -w);
        if (w == 0) return false;
        if (read_one()) return true;
        if (!time_left(timeout_s, t0, left)) return false;
    }
}

// ---- msgpack, as python-can packs a Message (use_bin_type=True) and unpacks it (raw=False) --------
struct Reader {
    const uint8_t* p;
    const uint8_t* end;
    bool ok = true;
    bool need(size_t n) { if (static_cast<size_t>(end - p) < n) ok = false; return ok; }
    uint64_t be(int n) {
        if (!need(n)) return 0;
        uint64_t v = 0;
        for (int i = 0; i < n; ++i) v = (v << 8) | p[i];
        p += n;
        return v;
    }
};

enum class Kind { NIL, BOOL, UINT, FLOAT, STR, BIN, OTHER };
struct Value { Kind kind = Kind::OTHER; bool b = false; uint64_t u = 0; double f = 0; const uint8_t* s = nullptr; size_t n = 0; };

Value read_value(Reader& r) {
    Value v;
    if (!r.need(1)) return v;
    uint8_t t = *r.p++;
    auto bytes = [&](Kind k, size_t n) { if (r.need(n)) { v.kind = k; v.s = r.p; v.n = n; r.p += n; } };
    if (t <= 0x7f) { v.kind = Kind::UINT; v.u = t; }
    else if (t >= 0xa0 && t <= 0xbf) bytes(Kind::STR, t & 0x1f);
    else switch (t) {
        case 0xc0: v.kind = Kind::NIL; break;
        case 0xc2: v.kind = Kind::BOOL; v.b = false; break;
        case 0xc3: v.kind = Kind::BOOL; v.b = true; break;
        case 0xcc: v.kind = Kind::UINT; v.u = r.be(1); break;
        case 0xcd: v.kind = Kind::UINT; v.u = r.be(2); break;
        case 0xce: v.kind = Kind::UINT; v.u = r.be(4); break;
        case 0xcf: v.kind = Kind::UINT; v.u = r.be(8); break;
        case 0xca: { uint32_t u = static_cast<uint32_t>(r.be(4)); float x; std::memcpy(&x, &u, 4); v.kind = Kind::FLOAT; v.f = x; break; }
        case 0xcb: { uint64_t u = r.be(8); double x; std::memcpy(&x, &u, 8); v.kind = Kind::FLOAT; v.f = x; break; }
        case 0xd9: { size_t n = r.be(1); bytes(Kind::STR, n); break; }
        case 0xda: { size_t n = r.be(2); bytes(Kind::STR, n); break; }
        case 0xdb: { size_t n = r.be(4); bytes(Kind::STR, n); break; }
        case 0xc4: { size_t n = r.be(1); bytes(Kind::BIN, n); break; }
        case 0xc5: { size_t n = r.be(2); bytes(Kind::BIN, n); break; }
        case 0xc6: { size_t n = r.be(4); bytes(Kind::BIN, n); break; }
        default: break;  // negative ints, arrays, maps, ext: not what python-can packs here
    }
    if (!r.ok) v.kind = Kind::OTHER;
    return v;
}

// The fields of one datagram; false: not exactly python-can's shape (the slow path decides).
// channel_out: a new reference (a str) or nullptr for None.
bool parse_datagram(const uint8_t* buf, size_t n, Fields& f, PyObject*& channel_out) {
    channel_out = nullptr;
    Reader r{buf, buf + n};
    if (!r.need(1)) return false;
    uint8_t t = *r.p++;
    size_t entries;
    if (t >= 0x80 && t <= 0x8f) entries = t & 0x0f;
    else if (t == 0xde) entries = r.be(2);
    else if (t == 0xdf) entries = r.be(4);
    else return false;
    if (!r.ok || entries > N_SLOTS) return false;
    bool have_dlc = false, have_data = false;
    uint64_t dlc = 0;
    unsigned seen = 0;
    for (size_t i = 0; i < entries; ++i) {
        Value key = read_value(r);
        if (key.kind != Kind::STR) return false;
        int slot = -1;
        for (int s = 0; s < N_SLOTS; ++s)
            if (s != IS_RX && std::strlen(SLOT_NAMES[s]) == key.n && std::memcmp(SLOT_NAMES[s], key.s, key.n) == 0) slot = s;
        if (slot < 0 || (seen & (1u << slot))) return false;  // another key (TypeError there) or a duplicate
        seen |= 1u << slot;
        Value v = read_value(r);
        switch (slot) {
            case TIMESTAMP:  // replaced by the receive time; only its shape matters
                if (v.kind != Kind::FLOAT && v.kind != Kind::UINT && v.kind != Kind::NIL) return false;
                break;
            case ARBITRATION_ID:
                if (v.kind != Kind::UINT || v.u > 0xFFFFFFFFULL) return false;
                f.arbitration_id = static_cast<uint32_t>(v.u);
                break;
            case DLC:
                if (v.kind == Kind::NIL) break;
                if (v.kind != Kind::UINT) return false;
                have_dlc = true; dlc = v.u;
                break;
            case DATA:
                if (v.kind == Kind::NIL) break;
                if (v.kind != Kind::BIN) return false;
                have_data = true; f.data = v.s; f.n_data = v.n;
                break;
            case CHANNEL:
                if (v.kind == Kind::NIL) break;
                if (v.kind != Kind::STR) return false;
                Py_XDECREF(channel_out);
                channel_out = PyUnicode_DecodeUTF8(reinterpret_cast<const char*>(v.s), static_cast<Py_ssize_t>(v.n), "strict");
                if (channel_out == nullptr) { PyErr_Clear(); return false; }
                break;
            default: {
                if (v.kind != Kind::BOOL) { Py_CLEAR(channel_out); return false; }
                if (slot == IS_EXTENDED_ID) f.is_extended_id = v.b;
                else if (slot == IS_REMOTE_FRAME) f.is_remote_frame = v.b;
                else if (slot == IS_ERROR_FRAME) f.is_error_frame = v.b;
                else if (slot == IS_FD) f.is_fd = v.b;
                else if (slot == BITRATE_SWITCH) f.bitrate_switch = v.b;
                else if (slot == ERROR_STATE_INDICATOR) f.error_state_indicator = v.b;
            }
        }
    }
    if (r.p != r.end) { Py_CLEAR(channel_out); return false; }  // msgpack's unpackb: ExtraData
    if (!have_data || f.is_remote_frame) f.n_data = 0;       // Message.__init__: data None or RTR -> empty
    if (dlc > 64) { Py_CLEAR(channel_out); return false; }
    f.dlc = have_dlc ? static_cast<int>(dlc) : static_cast<int>(f.n_data);
    return true;
}

// msgpack writer, byte for byte what msgpack.packb(pack_message's dict, use_bin_type=True) gives
struct Writer {
    uint8_t* p;
    uint8_t* end;
    bool ok = true;
    void raw(const void* s, size_t n) {
        if (static_cast<size_t>(end - p) < n) { ok = false; return; }
        std::memcpy(p, s, n); p += n;
    }
    void byte(uint8_t b) { raw(&b, 1); }
    void be(uint64_t v, int n) { uint8_t b[8]; for (int i = 0; i < n; ++i) b[i] = static_cast<uint8_t>(v >> (8 * (n - 1 - i))); raw(b, n); }
    void key(const char* s) { size_t n = std::strlen(s); byte(static_cast<uint8_t>(0xa0 | n)); raw(s, n); }
    void boolean(bool b) { byte(b ? 0xc3 : 0xc2); }
    void uint(uint64_t v) {
        if (v <= 0x7f) byte(static_cast<uint8_t>(v));
        else if (v <= 0xff) { byte(0xcc); be(v, 1); }
        else if (v <= 0xffff) { byte(0xcd); be(v, 2); }
        else if (v <= 0xffffffffULL) { byte(0xce); be(v, 4); }
        else { byte(0xcf); be(v, 8); }
    }
    void float64(double x) { uint64_t u; std::memcpy(&u, &x, 8); byte(0xcb); be(u, 8); }
    void str(const char* s, size_t n) {
        if (n <= 31) byte(static_cast<uint8_t>(0xa0 | n));
        else if (n <= 0xff) { byte(0xd9); be(n, 1); }
        else if (n <= 0xffff) { byte(0xda); be(n, 2); }
        else { byte(0xdb); be(n, 4); }
        raw(s, n);
    }
    void bin(const uint8_t* s, size_t n) {
        if (n <= 0xff) { byte(0xc4); be(n, 1); }
        else if (n <= 0xffff) { byte(0xc5); be(n, 2); }
        else { byte(0xc6); be(n, 4); }
        raw(s, n);
    }
};

// pack_message's dict, in its order; channel: nullptr (None) or a str
size_t pack_datagram(uint8_t* out, size_t cap, double timestamp, uint64_t id, bool ext, bool rtr, bool err,
                     PyObject* channel, uint64_t dlc, const uint8_t* data, size_t n, bool fd, bool brs, bool esi) {
    Writer w{out, out + cap};
    w.byte(0x8b);
    w.key("timestamp"); w.float64(timestamp);
    w.key("arbitration_id"); w.uint(id);
    w.key("is_extended_id"); w.boolean(ext);
    w.key("is_remote_frame"); w.boolean(rtr);
    w.key("is_error_frame"); w.boolean(err);
    w.key("channel");
    if (channel == nullptr) w.byte(0xc0);
    else {
        Py_ssize_t len;
        const char* s = PyUnicode_AsUTF8AndSize(channel, &len);
        if (s == nullptr) { PyErr_Clear(); return 0; }
        w.str(s, static_cast<size_t>(len));
    }
    w.key("dlc"); w.uint(dlc);
    w.key("data"); w.bin(data, n);
    w.key("is_fd"); w.boolean(fd);
    w.key("bitrate_switch"); w.boolean(brs);
    w.key("error_state_indicator"); w.boolean(esi);
    return w.ok ? static_cast<size_t>(w.p - out) : 0;
}

// a Message's fields for sending, where they have exactly the types python-can's packers expect;
// false: leave it to python-can (an int channel, a memoryview, a float dlc...)
struct Outgoing {
    double timestamp; uint64_t id, dlc; bool ext, rtr, err, fd, brs, esi;
    PyObject* channel;  // borrowed; nullptr for None
    nb::object data_ref, channel_keep; const uint8_t* data; size_t n;
};
bool exact_bool(PyObject* o, bool& out) {
    if (o == Py_True) { out = true; return true; }
    if (o == Py_False) { out = false; return true; }
    return false;
}
bool read_outgoing(nb::handle msg, Outgoing& o) {
    nb::object v[N_SLOTS];
    for (int i = 0; i < N_SLOTS; ++i) {
        PyObject* x = PyObject_GetAttr(msg.ptr(), g_attr[i]);
        if (x == nullptr) { PyErr_Clear(); return false; }
        v[i] = nb::steal(x);
    }
    if (!PyFloat_CheckExact(v[TIMESTAMP].ptr())) return false;
    o.timestamp = PyFloat_AS_DOUBLE(v[TIMESTAMP].ptr());
    for (Slot s : {ARBITRATION_ID, DLC}) {
        if (!PyLong_CheckExact(v[s].ptr())) return false;
        unsigned long long u = PyLong_AsUnsignedLongLong(v[s].ptr());
        if (PyErr_Occurred()) { PyErr_Clear(); return false; }  // negative: python-can's own error
        (s == ARBITRATION_ID ? o.id : o.dlc) = u;
    }
    if (!exact_bool(v[IS_EXTENDED_ID].ptr(), o.ext) || !exact_bool(v[IS_REMOTE_FRAME].ptr(), o.rtr) ||
        !exact_bool(v[IS_ERROR_FRAME].ptr(), o.err) || !exact_bool(v[IS_FD].ptr(), o.fd) ||
        !exact_bool(v[BITRATE_SWITCH].ptr(), o.brs) || !exact_bool(v[ERROR_STATE_INDICATOR].ptr(), o.esi))
        return false;
    PyObject* ch = v[CHANNEL].ptr();
    if (ch != Py_None && !PyUnicode_CheckExact(ch)) return false;
    o.channel = ch == Py_None ? nullptr : ch;
    PyObject* d = v[DATA].ptr();
    if (PyByteArray_CheckExact(d)) { o.data = reinterpret_cast<const uint8_t*>(PyByteArray_AS_STRING(d)); o.n = PyByteArray_GET_SIZE(d); }
    else if (PyBytes_CheckExact(d)) { o.data = reinterpret_cast<const uint8_t*>(PyBytes_AS_STRING(d)); o.n = PyBytes_GET_SIZE(d); }
    else return false;
    o.data_ref = std::move(v[DATA]);
    o.channel_keep = std::move(v[CHANNEL]);
    return true;
}

// ---- udp_multicast --------------------------------------------------------------------------------
class UdpMulticastIO {
public:
    UdpMulticastIO(int fd, bool fd_enabled, const std::string& group, int port, bool ns_timestamps)
        : fd_(fd), fd_enabled_(fd_enabled), ns_timestamps_(ns_timestamps) {
        std::memset(&dest_, 0, sizeof dest_);
        auto* a4 = reinterpret_cast<sockaddr_in*>(&dest_);
        auto* a6 = reinterpret_cast<sockaddr_in6*>(&dest_);
        if (inet_pton(AF_INET, group.c_str(), &a4->sin_addr) == 1) {
            a4->sin_family = AF_INET; a4->sin_port = htons(static_cast<uint16_t>(port)); dest_len_ = sizeof *a4;
        } else if (inet_pton(AF_INET6, group.c_str(), &a6->sin6_addr) == 1) {
            a6->sin6_family = AF_INET6; a6->sin6_port = htons(static_cast<uint16_t>(port)); dest_len_ = sizeof *a6;
        } else {
            throw nb::value_error(("not a numeric IPv4/IPv6 group address: " + group).c_str());
        }
    }

    void set_filters(std::optional<std::vector<std::tuple<uint32_t, uint32_t, int>>> f) { filters_.set(std::move(f)); }

    // BusABC.recv over UdpMulticastBus._recv_internal: a Message, None (timeout), or (bytes, timestamp)
    // for a datagram python-can's unpack must judge (the caller goes on with the time that is left)
    nb::object recv(double timeout_s) {
        const double t0 = now_s();
        double left = timeout_s;
        for (;;) {
            uint8_t buf[UDP_MAX_BUFFER];
            double ts;
            ssize_t n = -1;
            if (!next_frame(fd_, timeout_s, t0, left, "Failed to wait for IP/UDP socket",
                            [&] { return (n = receive(buf, ts)) >= 0; }))
                return nb::none();
            Fields f;
            PyObject* channel = nullptr;
            if (!parse_datagram(buf, static_cast<size_t>(n), f, channel) || (f.timestamp = ts, !message_valid(f))) {
                Py_XDECREF(channel);
                return nb::make_tuple(nb::bytes(reinterpret_cast<const char*>(buf), static_cast<size_t>(n)), ts);
            }
            nb::object keep = nb::steal(channel ? channel : Py_NewRef(Py_None));
            f.channel = channel;
            // UdpMulticastBus drops an FD frame on a classical bus (None from _recv_internal)
            bool pass = (fd_enabled_ || !f.is_fd) && filters_.matches(f.arbitration_id, f.is_extended_id);
            if (pass) return make_message(f);
            if (!time_left(timeout_s, t0, left)) return nb::none();
        }
    }

    // the frame TxMessages.fresh(cid, data) makes, packed: (id, data, is_fd) without a Message
    void send_frame(uint32_t cid, nb::bytes data, bool is_fd) {
        if (is_fd && !fd_enabled_) raise(g_operation_error, "cannot send FD message over bus with CAN FD disabled");
        uint8_t buf[UDP_MAX_BUFFER];
        size_t n = pack_datagram(buf, sizeof buf, 0.0, cid, false, false, false, nullptr, data.size(),
                                 reinterpret_cast<const uint8_t*>(data.c_str()), data.size(), is_fd, is_fd, false);
        transmit(buf, n);
    }

    // UdpMulticastBus.send(msg); false: its fields are not of the plain types, python-can sends it
    bool send_message(nb::handle msg) {
        Outgoing o;
        if (!read_outgoing(msg, o)) return false;
        if (o.fd && !fd_enabled_) raise(g_operation_error, "cannot send FD message over bus with CAN FD disabled");
        uint8_t buf[UDP_MAX_BUFFER];
        size_t n = pack_datagram(buf, sizeof buf, o.timestamp, o.id, o.ext, o.rtr, o.err, o.channel, o.dlc,
                                 o.data, o.n, o.fd, o.brs, o.esi);
        if (n == 0) return false;
        transmit(buf, n);
        return true;
    }

    // for tests: what send_frame / send_message put on the wire, and what recv makes of a datagram
    nb::bytes pack_frame(uint32_t cid, nb::bytes data, bool is_fd) {
        uint8_t buf[UDP_MAX_BUFFER];
        size_t n = pack_datagram(buf, sizeof buf, 0.0, cid, false, false, false, nullptr, data.size(),
                                 reinterpret_cast<const uint8_t*>(data.c_str()), data.size(), is_fd, is_fd, false);
        return nb::bytes(reinterpret_cast<const char*>(buf), n);
    }
    nb::object parse(nb::bytes datagram, double timestamp) {
        Fields f;
        PyObject* channel = nullptr;
        if (!parse_datagram(reinterpret_cast<const uint8_t*>(datagram.c_str()), datagram.size(), f, channel)) {
            Py_XDECREF(channel);
            return nb::none();
        }
        nb::object keep = nb::steal(channel ? channel : Py_NewRef(Py_None));
        f.timestamp = timestamp;
        f.channel = channel;
        if (!message_valid(f)) return nb::none();
        return make_message(f);
    }

private:
    // one queued datagram, read without blocking and with the GIL held (a release for a call that
    // does not wait would hand the GIL to a sink thread, to be had back only at its switch interval);
    // -1: none queued
    ssize_t receive(uint8_t* buf, double& ts) {
        alignas(cmsghdr) char control[CMSG_SPACE(sizeof(timespec))];
        msghdr mh{};
        iovec iov{buf, UDP_MAX_BUFFER};
        mh.msg_iov = &iov; mh.msg_iovlen = 1;
        if (ns_timestamps_) { mh.msg_control = control; mh.msg_controllen = sizeof control; }
        ssize_t n = recvmsg(fd_, &mh, MSG_DONTWAIT);
        const int err = n < 0 ? errno : 0;
        const int flags = mh.msg_flags;
        if (n < 0 && (err == EAGAIN || err == EWOULDBLOCK)) return -1;
        if (n < 0) raise(g_operation_error, os_text("Failed to receive via IP/UDP socket", err), err);
        if (ns_timestamps_) {
            // python-can: exactly one control message, SOL_SOCKET/SO_TIMESTAMPNS, else CanOperationError
            cmsghdr* c = CMSG_FIRSTHDR(&mh);
            if (c == nullptr || (flags & MSG_CTRUNC) || CMSG_NXTHDR(&mh, c) != nullptr)
                raise(g_operation_error, "Only requested a single extra field but got a different amount");
            if (c->cmsg_level != SOL_SOCKET || c->cmsg_type != SO_TIMESTAMPNS_)
                raise(g_operation_error, "received control message type that was not requested");
            timespec t;
            std::memcpy(&t, CMSG_DATA(c), sizeof t);
            if (t.tv_nsec >= 1000000000L)
                raise(g_operation_error, "Timestamp nanoseconds field was out of range: " + std::to_string(t.tv_nsec) + " not less than 1e9");
            ts = static_cast<double>(t.tv_sec) + static_cast<double>(t.tv_nsec) * 1.0e-9;
        } else {
            timeval tv{};
            if (ioctl(fd_, SIOCGSTAMP_, &tv) < 0) raise(g_operation_error, os_text("SIOCGSTAMP", errno), errno);
            if (tv.tv_usec >= 1000000L)
                raise(g_operation_error, "Timestamp microseconds field was out of range: " + std::to_string(tv.tv_usec) + " not less than 1e6");
            ts = static_cast<double>(tv.tv_sec) + static_cast<double>(tv.tv_usec) * 1e-6;
        }
        return n;  // a datagram over max_buffer arrives cut, as python-can reads it (its unpack then fails)
    }

    void transmit(const uint8_t* buf, size_t n) {
        if (n == 0) raise(g_operation_error, "failed to send via socket: the frame does not fit one datagram");
        ssize_t sent;
        int err = 0;
        // with the GIL held (see receive); a full send buffer is python-can's timeout, not a wait
        sent = sendto(fd_, buf, n, MSG_DONTWAIT, reinterpret_cast<const sockaddr*>(&dest_), dest_len_);
        if (sent < 0) err = errno;
        if (sent < 0 && (err == EAGAIN || err == EWOULDBLOCK)) raise(g_timeout_error, "");
        if (sent < 0) raise(g_operation_error, os_text("failed to send via socket", err), err);
        if (static_cast<size_t>(sent) < n) raise(g_timeout_error, "");
    }

    int fd_;
    bool fd_enabled_, ns_timestamps_;
    sockaddr_storage dest_;
    socklen_t dest_len_ = 0;
    Filters filters_;
};

// ---- SocketCAN ------------------------------------------------------------------------------------
inline uint8_t fd_len(size_t n) {  // min(i for i in CAN_FD_DLC if i >= n)
    for (uint8_t d : CAN_FD_DLC) if (d >= n) return d;
    return 0xff;
}

class SocketcanIO {
public:
    SocketcanIO(int fd, nb::object channel) : fd_(fd), channel_(std::move(channel)) {}

    // software filters only where python-can applies them (its kernel filters failed: _is_filtered False)
    void set_filters(std::optional<std::vector<std::tuple<uint32_t, uint32_t, int>>> f) { filters_.set(std::move(f)); }

    nb::object recv(double timeout_s) {
        const double t0 = now_s();
        double left = timeout_s;
        for (;;) {
            Fields f;
            uint8_t frame[CANFD_MTU];
            if (!next_frame(fd_, timeout_s, t0, left, "Failed to receive", [&] { return capture(frame, f); }))
                return nb::none();
            f.channel = channel_.ptr();
            if (filters_.matches(f.arbitration_id, f.is_extended_id)) return make_message(f);
            if (!time_left(timeout_s, t0, left)) return nb::none();
        }
    }

    void send_frame(uint32_t cid, nb::bytes data, bool is_fd) {
        // TxMessages.fresh: 11-bit, FD frames with bit-rate switch, dlc = len(data)
        uint8_t flags = is_fd ? (CANFD_FDF | CANFD_BRS) : 0;
        size_t n = data.size();
        uint8_t len = fd_len(n);
        transmit(cid, len, flags, static_cast<uint8_t>(n), reinterpret_cast<const uint8_t*>(data.c_str()), n, is_fd);
    }

    bool send_message(nb::handle msg) {
        Outgoing o;
        if (!read_outgoing(msg, o)) return false;
        if (o.id > 0xFFFFFFFFULL || o.dlc > 0xff || o.n > 64) return false;  // python-can's struct.error/ValueError
        uint32_t can_id = static_cast<uint32_t>(o.id) | (o.ext ? CAN_EFF_FLAG : 0) | (o.rtr ? CAN_RTR_FLAG : 0) |
                          (o.err ? CAN_ERR_FLAG : 0);
        uint8_t flags = (o.fd ? CANFD_FDF : 0) | (o.brs ? CANFD_BRS : 0) | (o.esi ? CANFD_ESI : 0);
        uint8_t len = o.rtr ? static_cast<uint8_t>(o.dlc) : fd_len(o.n);
        transmit(can_id, len, flags, static_cast<uint8_t>(o.dlc), o.data, o.n, o.fd);
        return true;
    }

    // for tests: build_can_frame's bytes, and what capture makes of a frame
    static nb::bytes build(uint32_t can_id, uint8_t len, uint8_t flags, uint8_t len8_dlc, nb::bytes data, bool is_fd) {
        uint8_t frame[CANFD_MTU];
        size_t n = layout(frame, can_id, len, flags, len8_dlc, reinterpret_cast<const uint8_t*>(data.c_str()), data.size(), is_fd);
        return nb::bytes(reinterpret_cast<const char*>(frame), n);
    }
    nb::object dissect(nb::bytes frame, double timestamp, bool is_rx) {
        Fields f;
        dissect_frame(reinterpret_cast<const uint8_t*>(frame.c_str()), frame.size(), f);
        f.timestamp = timestamp; f.is_rx = is_rx; f.channel = channel_.ptr();
        return make_message(f);
    }

private:
    static size_t layout(uint8_t* frame, uint32_t can_id, uint8_t len, uint8_t flags, uint8_t len8_dlc,
                         const uint8_t* data, size_t n, bool is_fd) {
        size_t mtu = is_fd ? CANFD_MTU : CAN_MTU;
        std::memset(frame, 0, CANFD_MTU);
        std::memcpy(frame, &can_id, 4);  // "=IBB1xB": native byte order
        frame[4] = len; frame[5] = flags; frame[7] = len8_dlc;
        std::memcpy(frame + 8, data, n < mtu - 8 ? n : mtu - 8);
        return mtu;
    }

    // dissect_can_frame + capture_message's flag handling; a frame the kernel never delivers raises
    static void dissect_frame(const uint8_t* cf, size_t n, Fields& f) {
        if (n != CAN_MTU && n != CANFD_MTU)
            raise(g_operation_error, "Error receiving: a frame of " + std::to_string(n) + " bytes (neither can_frame nor canfd_frame)");
        uint32_t can_id;
        std::memcpy(&can_id, cf, 4);
        uint8_t data_len = cf[4], flags = cf[5], len8_dlc = cf[7];
        f.is_fd = n == CANFD_MTU;
        if (data_len > (f.is_fd ? 64 : 8))
            raise(g_operation_error, "Error receiving: payload length " + std::to_string(data_len) + " in a " +
                                         (f.is_fd ? "canfd_frame (at most 64)" : "can_frame (at most 8)"));
        data_len = fd_len(data_len);  // FD: rounded up to a valid length, as python-can does
        int dlc = data_len;
        if (!f.is_fd) {
            flags = 0;  // flags are not valid in a classical frame
            if (data_len == 8 && len8_dlc > 8 && len8_dlc <= 15) dlc = len8_dlc;
        }
        f.is_extended_id = can_id & CAN_EFF_FLAG;
        f.is_remote_frame = can_id & CAN_RTR_FLAG;
        f.is_error_frame = can_id & CAN_ERR_FLAG;
        f.bitrate_switch = flags & CANFD_BRS;
        f.error_state_indicator = flags & CANFD_ESI;
        f.arbitration_id = can_id & (f.is_extended_id ? CAN_EFF_MASK : CAN_SFF_MASK);
        f.dlc = dlc;
        f.data = cf + 8;
        f.n_data = data_len;
    }

    // one queued frame, read without blocking and with the GIL held (UdpMulticastIO::receive says why);
    // false: none queued
    bool capture(uint8_t* frame, Fields& f) {
        alignas(cmsghdr) char control[CMSG_SPACE(sizeof(timespec))];
        msghdr mh{};
        iovec iov{frame, CANFD_MTU};
        mh.msg_iov = &iov; mh.msg_iovlen = 1;
        mh.msg_control = control; mh.msg_controllen = sizeof control;
        ssize_t n = recvmsg(fd_, &mh, MSG_DONTWAIT);
        const int err = n < 0 ? errno : 0;
        if (n < 0 && (err == EAGAIN || err == EWOULDBLOCK)) return false;
        if (n < 0) raise(g_operation_error, os_text("Error receiving", err), err);
        if (mh.msg_flags & MSG_TRUNC) raise(g_operation_error, "Error receiving: a frame longer than canfd_frame");
        dissect_frame(frame, static_cast<size_t>(n), f);
        cmsghdr* c = CMSG_FIRSTHDR(&mh);
        if (c == nullptr || CMSG_NXTHDR(&mh, c) != nullptr || c->cmsg_level != SOL_SOCKET || c->cmsg_type != SO_TIMESTAMPNS_)
            raise(g_operation_error, "Error receiving: no SO_TIMESTAMPNS timestamp with the frame");
        timespec t;
        std::memcpy(&t, CMSG_DATA(c), sizeof t);
        if (t.tv_nsec >= 1000000000L)
            raise(g_operation_error, "Timestamp nanoseconds field was out of range: " + std::to_string(t.tv_nsec) + " not less than 1e9");
        f.timestamp = static_cast<double>(t.tv_sec) + static_cast<double>(t.tv_nsec) * 1e-9;
        f.is_rx = !(mh.msg_flags & MSG_DONTROUTE);  // set on frames this host sent
        return true;
    }

    void transmit(uint32_t can_id, uint8_t len, uint8_t flags, uint8_t len8_dlc, const uint8_t* data, size_t n, bool is_fd) {
        if (n > (is_fd ? 64u : 8u))  // python-can writes the longer buffer and the kernel refuses it
            raise(g_operation_error, os_text("Failed to transmit", EINVAL), EINVAL);
        uint8_t frame[CANFD_MTU];
        size_t mtu = layout(frame, can_id, len, flags, len8_dlc, data, n, is_fd);
        // SocketcanBus.send with timeout None: select for writing with timeout 0, then one send
        pollfd p{fd_, POLLOUT, 0};
        int r = poll(&p, 1, 0);
        if (r < 0) raise(g_operation_error, os_text("Failed to transmit", errno), errno);
        if (r == 0 || !(p.revents & (POLLOUT | POLLERR | POLLHUP | POLLNVAL))) raise(g_operation_error, "Transmit buffer full");
        if (p.revents & POLLNVAL) raise(g_operation_error, os_text("Failed to transmit", EBADF), EBADF);
        ssize_t sent = send(fd_, frame, mtu, 0);
        if (sent < 0) { int e = errno; raise(g_operation_error, os_text("Failed to transmit", e), e); }
        if (static_cast<size_t>(sent) != mtu) raise(g_operation_error, "Transmit buffer full");
    }

    int fd_;
    nb::object channel_;
    Filters filters_;
};

}  // namespace

void bind_frame_pack(nb::module_& m);  // frame_pack.cpp

NB_MODULE(_native, m) {
    m.doc() = ("Per-frame recv/send on the sockets python-can opened (SocketCAN, udp_multicast), see drivers/fast_io.py; "
               "the per-cycle frames' packer, see drivers/fast_frames.py");
    bind_frame_pack(m);
    m.def("init", &init, nb::arg("message_type"), nb::arg("operation_error"), nb::arg("timeout_error"),
          "Give the module can.Message and python-can's error classes (once, before any recv/send)");
    nb::class_<UdpMulticastIO>(m, "UdpMulticastIO")
        .def(nb::init<int, bool, const std::string&, int, bool>(), nb::arg("fd"), nb::arg("fd_enabled"),
             nb::arg("group"), nb::arg("port"), nb::arg("ns_timestamps"))
        .def("set_filters", &UdpMulticastIO::set_filters, nb::arg("filters").none())
        .def("recv", &UdpMulticastIO::recv, nb::arg("timeout_s"))
        .def("send_frame", &UdpMulticastIO::send_frame, nb::arg("cid"), nb::arg("data"), nb::arg("is_fd"))
        .def("send_message", &UdpMulticastIO::send_message, nb::arg("msg"))
        .def("pack_frame", &UdpMulticastIO::pack_frame, nb::arg("cid"), nb::arg("data"), nb::arg("is_fd"))
        .def("parse", &UdpMulticastIO::parse, nb::arg("datagram"), nb::arg("timestamp"));
    nb::class_<SocketcanIO>(m, "SocketcanIO")
        .def(nb::init<int, nb::object>(), nb::arg("fd"), nb::arg("channel"))
        .def("set_filters", &SocketcanIO::set_filters, nb::arg("filters").none())
        .def("recv", &SocketcanIO::recv, nb::arg("timeout_s"))
        .def("send_frame", &SocketcanIO::send_frame, nb::arg("cid"), nb::arg("data"), nb::arg("is_fd"))
        .def("send_message", &SocketcanIO::send_message, nb::arg("msg"))
        .def_static("build", &SocketcanIO::build)
        .def("dissect", &SocketcanIO::dissect, nb::arg("frame"), nb::arg("timestamp"), nb::arg("is_rx"));
}
