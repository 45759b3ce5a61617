"""Sensors of the virtual robot: motor encoders, joint-torque sensors, the link-4 accelerometer.

All randomness comes from one seeded ``numpy.random.Generator``, so a run is reproducible. The
noise stays drawn here, in Python, on both engines (the same draws in the same order); with
``engine="native"`` the deterministic rest (specific force (9), bias, range and LSB, encoder
counts, torque offset) is one C++ call (virtual_robot/native/plant_kernel.cpp, SensorKernel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.robot_description import AccelerometerKinematics, AccelerometerSpec, RobotDescription
from virtual_robot.plant import native_module, resolve_engine


@dataclass(frozen=True)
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


@dataclass(frozen=True)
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
        self._kernel = None
        if self.engine == "native":
            self._kernel = native_module().SensorKernel(  # type: ignore[union-attr]
                desc.model.saveToString(), int(desc.accel_frame_id), np.asarray(desc.gear_ratio, dtype=float),
                np.asarray(desc.encoder_counts_per_rev, dtype=float), float(desc.accelerometer.lsb_mps2))

    def specific_force(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        return self._accelerometer.specific_force(q, dq, ddq)

    def sample(self, cycle: int, t_s: float, q: np.ndarray, theta: np.ndarray, dq: np.ndarray, dtheta: np.ndarray,
               ddq: np.ndarray, tau_j: np.ndarray, tau_m: np.ndarray,
               acc_range_mps2: float | None = None) -> tuple[Truth, Readings]:
        d = self.desc
        if self._kernel is not None:
            return self._sample_native(cycle, t_s, q, theta, dq, dtheta, ddq, tau_j, tau_m, acc_range_mps2)
        f = self.specific_force(q, dq, ddq)
        truth = Truth(cycle, t_s, theta.copy(), q.copy(), dtheta.copy(), dq.copy(), ddq.copy(), tau_j.copy(),
                      tau_m.copy(), f)
        acc_noise, tau_noise = self._noise()
        acc, sat = accelerometer_output(f, d.accelerometer, self.acc_bias, acc_noise, acc_range_mps2)
        theta_meas = quantize_encoder(theta, d.gear_ratio, d.encoder_counts_per_rev)
        return truth, Readings(theta_meas, tau_j + self.tau_offset + tau_noise, acc, sat)

    def _noise(self) -> tuple[np.ndarray, np.ndarray]:
        """This sample's noise draws, in the order the Python engine has always drawn them."""
        d = self.desc
        if not self.noise:
            return self._zero_acc, self._zero_tau
        return self.rng.normal(0.0, d.accelerometer.noise_rms_mps2, 3), self.rng.normal(0.0, 1.0, d.n) * d.torque_noise_nm

    def _sample_native(self, cycle: int, t_s: float, q: np.ndarray, theta: np.ndarray, dq: np.ndarray,
                       dtheta: np.ndarray, ddq: np.ndarray, tau_j: np.ndarray, tau_m: np.ndarray,
                       acc_range_mps2: float | None) -> tuple[Truth, Readings]:
        d = self.desc
        n = d.n
        acc_noise, tau_noise = self._noise()
        # copies, as Truth has always held them (the kernel wants contiguous float64 anyway)
        theta, q, dtheta, dq, ddq, tau_j = (np.array(a, dtype=float) for a in (theta, q, dtheta, dq, ddq, tau_j))
        out = np.empty(2 * n + 7)
        rng_limit = d.accelerometer.range_mps2 if acc_range_mps2 is None else float(acc_range_mps2)
        self._kernel.sample(q, theta, dq, ddq, tau_j, acc_noise, tau_noise, self.acc_bias, self.tau_offset,
                            rng_limit, out)
        truth = Truth(cycle, t_s, theta, q, dtheta, dq, ddq, tau_j, np.array(tau_m, dtype=float), out[0:3])
        return truth, Readings(out[6:6 + n], out[6 + n:6 + 2 * n], out[3:6], bool(out[6 + 2 * n]))
