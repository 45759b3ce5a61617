"""Sensors of the virtual robot: motor encoders, joint-torque sensors, the link-4 accelerometer.

All randomness comes from one seeded ``numpy.random.Generator``, so a run is reproducible. The
noise stays drawn here, in Python, on both engines (the same draws in the same order); with
``engine="native"`` the deterministic rest (specific force (9), bias, range and LSB, encoder
counts, torque offset) is one C++ call (virtual_robot/native/plant_kernel.cpp, SensorKernel); the
robot node's ``sample_plant`` hands that call the plant's last cycle output as one array and the
noise as a row index into the block the kernel holds.

The noise is drawn ``NOISE_BLOCK_CYCLES`` cycles at a time (one call of the Generator instead of
two per cycle): row k of a block is cycle k's 3 accelerometer values, then its n torque values,
which is the order in which one cycle at a time has always drawn them, so a seed gives the same
numbers bit for bit whatever the block size (tests/unit/test_plant.py checks it across a block edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot_model.accelerometer import AccelerometerKinematics
from robot_model.description import AccelerometerSpec, RobotDescription
from virtual_robot.plant import ElasticJointPlant, joint_torque, native_module, resolve_engine


class Truth:
    """Ground truth of one cycle (the HIL's optical tracker and gyroscopes), SI units.

    Held as one array ``values``: (theta, q, theta', q', q'', tau_J, tau_m), n values each, then
    acc_true (3), the layout the native sensor kernel's output starts with. Each field is a view made
    when it is read, so a cycle whose truth nobody reads (no truth sink) makes none of the eight. The
    values are the cycle's own (copies of the state it was sampled from); nobody writes to them.
    """

    __slots__ = ("cycle", "t_s", "values", "_n")

    def __init__(self, cycle: int, t_s: float, values: np.ndarray, n: int) -> None:
        self.cycle, self.t_s, self.values, self._n = cycle, t_s, values, n

    @classmethod
    def of(cls, cycle: int, t_s: float, theta: np.ndarray, q: np.ndarray, dtheta: np.ndarray, dq: np.ndarray,
           ddq: np.ndarray, tau_j: np.ndarray, tau_m: np.ndarray, acc_true: np.ndarray) -> "Truth":
        """A Truth of copies of these arrays (the Python engine's)."""
        values = np.concatenate([theta, q, dtheta, dq, ddq, tau_j, tau_m, acc_true]).astype(float, copy=False)
        return cls(cycle, t_s, values, len(q))

    def _field(self, i: int) -> np.ndarray:
        n = self._n
        return self.values[i * n:(i + 1) * n]

    theta = property(lambda self: self._field(0), doc="motor positions, rad")
    q = property(lambda self: self._field(1), doc="link positions, rad")
    dtheta = property(lambda self: self._field(2), doc="motor velocities, rad/s")
    dq = property(lambda self: self._field(3), doc="link velocities, rad/s")
    ddq = property(lambda self: self._field(4), doc="link accelerations, rad/s^2")
    tau_j = property(lambda self: self._field(5), doc="joint torques, N m")
    tau_m = property(lambda self: self._field(6), doc="motor torques applied, N m")
    acc_true = property(lambda self: self.values[7 * self._n:7 * self._n + 3],
                        doc="noiseless specific force in the sensor frame, m/s^2")


# Readings are built once per cycle: slots=True, not frozen (frozen's __init__ goes through
# object.__setattr__ field by field, about 5 times the cost). They are still values nobody writes
# to after the sensors made them (no code in the project assigns a field; the node builds a new
# Readings for its faults); slots also refuse a field that is not there.
@dataclass(slots=True)
class Readings:
    """What the sensors report in one cycle, before the wire's own quantization."""

    theta: np.ndarray
    tau_j: np.ndarray
    acc: np.ndarray
    acc_saturated: bool


def quantize_encoder(theta_rad: np.ndarray, gear_ratio: np.ndarray, counts_per_rev: np.ndarray) -> np.ndarray:
    """Motor encoder: whole counts of the motor angle (gear * theta), reported back on the link side."""
    rad_per_count = 2.0 * np.pi / (gear_ratio * counts_per_rev)
    return np.floor(theta_rad / rad_per_count) * rad_per_count


def accelerometer_output(f_true: np.ndarray, spec: AccelerometerSpec, bias: np.ndarray, noise: np.ndarray,
                         range_mps2: float | None = None) -> tuple[np.ndarray, bool]:
    """MEMS output: true specific force + bias + white noise, saturated at the range, quantized to the LSB."""
    rng_limit = spec.range_mps2 if range_mps2 is None else range_mps2
    raw = f_true + bias + noise
    sat = bool(np.any(np.abs(raw) > rng_limit))
    clipped = np.clip(raw, -rng_limit, rng_limit)
    return np.round(clipped / spec.lsb_mps2) * spec.lsb_mps2, sat


def _read_only(values: np.ndarray) -> np.ndarray:
    a = np.array(values, dtype=float)  # a copy: the caller's array stays writable
    a.setflags(write=False)
    return a


NOISE_BLOCK_CYCLES = 1024  # cycles of sensor noise drawn in one call of the Generator


def noise_block(rng: np.random.Generator, cycles: int, acc_rms_mps2: float, tau_rms_nm: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """``cycles`` rows of (accelerometer noise (3), torque noise (n)), white and Gaussian.

    One standard-normal draw of cycles x (3 + n) values, filled row by row: the same numbers, in the
    same order, as ``rng.normal(0, acc_rms, 3)`` then ``rng.normal(0, 1, n) * tau_rms`` once per cycle
    (numpy's normal(loc, scale) is loc + scale * standard_normal, one value after the other).
    """
    z = rng.standard_normal((cycles, 3 + len(tau_rms_nm)))
    return np.ascontiguousarray(z[:, :3] * acc_rms_mps2), np.ascontiguousarray(z[:, 3:] * tau_rms_nm)


class SensorModel:
    """Samples truth and readings from the plant; ``noise=False`` gives ideal sensors."""

    def __init__(self, desc: RobotDescription, seed: int = 0, noise: bool = True, engine: str = "native") -> None:
        self.desc = desc
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.engine = resolve_engine(engine)
        self._accelerometer = AccelerometerKinematics(desc.model, desc.accel_frame_id)
        self._kernel = None
        self._zero_acc, self._zero_tau = np.zeros(3), np.zeros(desc.n)
        self._acc_noise, self._tau_noise = np.empty((0, 3)), np.empty((0, desc.n))  # the block being used
        self._noise_row = 0
        # the native kernel's output buffer: the truth (Truth's layout: theta, q, theta', q', q'', tau_J,
        # tau_m, f_true (3)), then the readings (acc (3), theta_meas, tau_meas, saturated): the readings'
        # slice objects made once (slicing is faster than unpacking rows)
        n = desc.n
        self._out_slices = (slice(7 * n + 3, 7 * n + 6), slice(7 * n + 6, 8 * n + 6), slice(8 * n + 6, 9 * n + 6))
        if self.engine == "native":
            self._kernel = native_module().SensorKernel(  # type: ignore[union-attr]
                desc.model.saveToString(), int(desc.accel_frame_id), np.asarray(desc.gear_ratio, dtype=float),
                np.asarray(desc.encoder_counts_per_rev, dtype=float), float(desc.accelerometer.lsb_mps2),
                np.asarray(desc.K, dtype=float), np.asarray(desc.D, dtype=float))
        self._set_offsets(desc.accelerometer.bias_mps2 if noise else np.zeros(3),
                          desc.torque_offset_nm if noise else np.zeros(desc.n))

    # The bias and offsets are copied into the kernel too (sample_plant's call passes neither), so they
    # are read-only arrays: a new array assigned is how a test or a user changes them, and that goes
    # through here (a write in place would reach one of the two paths only, so it is refused)
    def _set_offsets(self, acc_bias: np.ndarray, tau_offset: np.ndarray) -> None:
        bias, offset = _read_only(acc_bias), _read_only(tau_offset)
        for name, v, size in (("acc_bias", bias, 3), ("tau_offset", offset, self.desc.n)):
            if v.shape != (size,):  # refused before either path holds it: both keep the old values
                raise ValueError(f"sensors: {name} needs {size} values, got shape {v.shape}")
        if self._kernel is not None:
            self._kernel.set_offsets(bias, offset)
        self._acc_bias, self._tau_offset = bias, offset

    acc_bias = property(lambda self: self._acc_bias, lambda self, v: self._set_offsets(v, self._tau_offset),
                        doc="accelerometer bias, m/s^2 (3), read-only: assign a new array to change it")
    tau_offset = property(lambda self: self._tau_offset, lambda self, v: self._set_offsets(self._acc_bias, v),
                          doc="torque sensor offsets, N m (n), read-only: assign a new array to change them")

    def specific_force(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        return self._accelerometer.specific_force(q, dq, ddq)

    def sample(self, cycle: int, t_s: float, q: np.ndarray, theta: np.ndarray, dq: np.ndarray, dtheta: np.ndarray,
               ddq: np.ndarray, tau_j: np.ndarray | None, tau_m: np.ndarray,
               acc_range_mps2: float | None = None) -> tuple[Truth, Readings]:
        """Truth and readings of one cycle. ``tau_j`` None: the state's own tau_J = K (theta - q) +
        D (theta' - q'), De Luca (1) (``plant.joint_torque``; native: computed in the kernel's call,
        the same bits), which is what the robot node samples."""
        d = self.desc
        if self._kernel is not None:
            return self._sample_native(cycle, t_s, q, theta, dq, dtheta, ddq, tau_j, tau_m, acc_range_mps2)
        if tau_j is None:
            tau_j = joint_torque(d.K, d.D, q, theta, dq, dtheta)
        f = self.specific_force(q, dq, ddq)
        truth = Truth.of(cycle, t_s, theta, q, dtheta, dq, ddq, tau_j, tau_m, f)
        acc_noise, tau_noise = self._noise()
        acc, sat = accelerometer_output(f, d.accelerometer, self.acc_bias, acc_noise, acc_range_mps2)
        theta_meas = quantize_encoder(theta, d.gear_ratio, d.encoder_counts_per_rev)
        return truth, Readings(theta_meas, tau_j + self.tau_offset + tau_noise, acc, sat)

    def _noise(self) -> tuple[np.ndarray, np.ndarray]:
        """This sample's noise draws, in the order the Python engine has always drawn them."""
        if not self.noise:
            return self._zero_acc, self._zero_tau
        i = self._next_noise_row()
        return self._acc_noise[i], self._tau_noise[i]

    def _next_noise_row(self) -> int:
        """The row of the noise block this sample uses; a new block drawn (and handed to the native
        kernel, which indexes it in sample_plant) when the last one is used up."""
        i = self._noise_row
        if i == len(self._acc_noise):
            d = self.desc
            self._acc_noise, self._tau_noise = noise_block(self.rng, NOISE_BLOCK_CYCLES, d.accelerometer.noise_rms_mps2,
                                                           d.torque_noise_nm)
            if self._kernel is not None:
                self._kernel.set_noise(self._acc_noise, self._tau_noise)
            i = 0
        self._noise_row = i + 1
        return i

    def sample_plant(self, cycle: int, plant: ElasticJointPlant,
                     acc_range_mps2: float | None = None) -> tuple[Truth, Readings]:
        """``sample`` of the plant's present state, tau_J the state's (what the robot node samples).
        Native engine on both: the kernel reads the plant's last cycle output in place (two arrays
        cross into C++, it and the output, instead of eleven; ``ElasticJointPlant.cycle_buffer``); the
        same bits as ``sample`` (tests/parity/test_native_plant_parity.py). Otherwise it is ``sample``."""
        buf = plant.cycle_buffer() if self._kernel is not None else None
        s = plant.state
        if buf is None:
            return self.sample(cycle, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, None, plant.tau_m_applied,
                               acc_range_mps2)
        row = self._next_noise_row() if self.noise else -1
        out = np.empty(9 * self.desc.n + 7)
        self._kernel.sample_state(buf, row, self._range(acc_range_mps2), out)
        return self._results(cycle, s.t_s, out)

    def _range(self, acc_range_mps2: float | None) -> float:
        """The accelerometer's range this sample (a fault's, or the spec's)."""
        return self.desc.accelerometer.range_mps2 if acc_range_mps2 is None else float(acc_range_mps2)

    def _results(self, cycle: int, t_s: float, out: np.ndarray) -> tuple[Truth, Readings]:
        """Truth and readings as views of the native kernel's one output buffer (no copies)."""
        n = self.desc.n
        acc, th_meas, tau_meas = self._out_slices
        truth = Truth(cycle, t_s, out[:7 * n + 3], n)  # the truth's part only, as the Python engine's
        return truth, Readings(out[th_meas], out[tau_meas], out[acc], bool(out[9 * n + 6]))

    def _sample_native(self, cycle: int, t_s: float, q: np.ndarray, theta: np.ndarray, dq: np.ndarray,
                       dtheta: np.ndarray, ddq: np.ndarray, tau_j: np.ndarray | None, tau_m: np.ndarray,
                       acc_range_mps2: float | None) -> tuple[Truth, Readings]:
        n = self.desc.n
        acc_noise, tau_noise = self._noise()
        rng_limit = self._range(acc_range_mps2)
        # one buffer per cycle: the truth's copies of the inputs (as Truth has always held them), then
        # the readings; the kernel writes all of it and Python only slices
        out = np.empty(9 * n + 7)
        inputs = (q, theta, dq, dtheta, ddq, tau_j, tau_m)
        try:
            self._kernel.sample(*inputs, acc_noise, tau_noise, self.acc_bias, self.tau_offset, rng_limit, out)
        except TypeError:  # not contiguous float64 (a list, a strided view): convert, as the Python engine would
            inputs = tuple(None if a is None else np.ascontiguousarray(a, dtype=float) for a in inputs)
            self._kernel.sample(*inputs, acc_noise, tau_noise, self.acc_bias, self.tau_offset, rng_limit, out)
        return self._results(cycle, t_s, out)
