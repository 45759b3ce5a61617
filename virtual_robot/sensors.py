"""Sensors of the virtual robot: motor encoders, joint-torque sensors, the link-4 accelerometer.

All randomness comes from one seeded ``numpy.random.Generator``, so a run is reproducible. The
noise stays drawn here, in Python, on both engines (the same draws in the same order); with
``engine="native"`` the deterministic rest (specific force (9), bias, range and LSB, encoder
counts, torque offset) is one C++ call (virtual_robot/native/plant_kernel.cpp, SensorKernel).

The noise is drawn ``NOISE_BLOCK_CYCLES`` cycles at a time (one call of the Generator instead of
two per cycle): row k of a block is cycle k's 3 accelerometer values, then its n torque values,
which is the order in which one cycle at a time has always drawn them, so a seed gives the same
numbers bit for bit whatever the block size (tests/test_plant.py checks it across a block edge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.robot_description import AccelerometerKinematics, AccelerometerSpec, RobotDescription
from virtual_robot.plant import joint_torque, native_module, resolve_engine


# Truth and Readings are built once per cycle: slots=True, not frozen (frozen's __init__ goes through
# object.__setattr__ field by field, about 5 times the cost). They are still values nobody writes
# to after the sensors made them (no code in the project assigns a field; the node builds a new
# Readings for its faults); slots also refuse a field that is not there.
@dataclass(slots=True)
class Truth:
    """Ground truth of one cycle (the HIL's optical tracker and gyroscopes), SI units."""

    cycle: int
    t_s: float
    theta: np.ndarray
    q: np.ndarray
    dtheta: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    tau_j: np.ndarray
    tau_m: np.ndarray
    acc_true: np.ndarray  # noiseless specific force in the sensor frame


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
        self.acc_bias = np.ascontiguousarray(desc.accelerometer.bias_mps2 if noise else np.zeros(3), dtype=float)
        self.tau_offset = np.ascontiguousarray(desc.torque_offset_nm if noise else np.zeros(desc.n), dtype=float)
        self._zero_acc, self._zero_tau = np.zeros(3), np.zeros(desc.n)
        self._acc_noise, self._tau_noise = np.empty((0, 3)), np.empty((0, desc.n))  # the block being used
        self._noise_row = 0
        self._kernel = None
        # the native kernel's output buffer, (theta, q, theta', q', q'', tau_J, tau_m, f_true (3), acc (3),
        # theta_meas, tau_meas, saturated): slice objects made once (slicing is faster than unpacking rows)
        n = desc.n
        bounds = np.cumsum([0, *[n] * 7, 3, 3, n, n, 1])
        self._out_slices = tuple(slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]))
        if self.engine == "native":
            self._kernel = native_module().SensorKernel(  # type: ignore[union-attr]
                desc.model.saveToString(), int(desc.accel_frame_id), np.asarray(desc.gear_ratio, dtype=float),
                np.asarray(desc.encoder_counts_per_rev, dtype=float), float(desc.accelerometer.lsb_mps2),
                np.asarray(desc.K, dtype=float), np.asarray(desc.D, dtype=float))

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
        truth = Truth(cycle, t_s, theta.copy(), q.copy(), dtheta.copy(), dq.copy(), ddq.copy(), tau_j.copy(),
                      tau_m.copy(), f)
        acc_noise, tau_noise = self._noise()
        acc, sat = accelerometer_output(f, d.accelerometer, self.acc_bias, acc_noise, acc_range_mps2)
        theta_meas = quantize_encoder(theta, d.gear_ratio, d.encoder_counts_per_rev)
        return truth, Readings(theta_meas, tau_j + self.tau_offset + tau_noise, acc, sat)

    def _noise(self) -> tuple[np.ndarray, np.ndarray]:
        """This sample's noise draws, in the order the Python engine has always drawn them."""
        if not self.noise:
            return self._zero_acc, self._zero_tau
        i = self._noise_row
        if i == len(self._acc_noise):
            d = self.desc
            self._acc_noise, self._tau_noise = noise_block(self.rng, NOISE_BLOCK_CYCLES, d.accelerometer.noise_rms_mps2,
                                                           d.torque_noise_nm)
            i = 0
        self._noise_row = i + 1
        return self._acc_noise[i], self._tau_noise[i]

    def _sample_native(self, cycle: int, t_s: float, q: np.ndarray, theta: np.ndarray, dq: np.ndarray,
                       dtheta: np.ndarray, ddq: np.ndarray, tau_j: np.ndarray | None, tau_m: np.ndarray,
                       acc_range_mps2: float | None) -> tuple[Truth, Readings]:
        n = self.desc.n
        acc_noise, tau_noise = self._noise()
        rng_limit = self.desc.accelerometer.range_mps2 if acc_range_mps2 is None else float(acc_range_mps2)
        # one buffer per cycle: the truth's copies of the inputs (as Truth has always held them), then
        # the readings; the kernel writes all of it and Python only slices
        out = np.empty(9 * n + 7)
        inputs = (q, theta, dq, dtheta, ddq, tau_j, tau_m)
        try:
            self._kernel.sample(*inputs, acc_noise, tau_noise, self.acc_bias, self.tau_offset, rng_limit, out)
        except TypeError:  # not contiguous float64 (a list, a strided view): convert, as the Python engine would
            inputs = tuple(None if a is None else np.ascontiguousarray(a, dtype=float) for a in inputs)
            self._kernel.sample(*inputs, acc_noise, tau_noise, self.acc_bias, self.tau_offset, rng_limit, out)
        th, q_, dth, dq_, ddq_, tj, tm, f, acc, th_meas, tau_meas, sat = self._out_slices  # views: no copies
        truth = Truth(cycle, t_s, out[th], out[q_], out[dth], out[dq_], out[ddq_], out[tj], out[tm], out[f])
        return truth, Readings(out[th_meas], out[tau_meas], out[acc], bool(out[sat]))
