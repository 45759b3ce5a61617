"""Sensors of the virtual robot: motor encoders, joint-torque sensors, the link-4 accelerometer.

All randomness comes from one seeded ``numpy.random.Generator``, so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.robot_description import AccelerometerKinematics, AccelerometerSpec, RobotDescription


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

    def __init__(self, desc: RobotDescription, seed: int = 0, noise: bool = True) -> None:
        self.desc = desc
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self._accelerometer = AccelerometerKinematics(desc.model, desc.accel_frame_id)
        self.acc_bias = desc.accelerometer.bias_mps2 if noise else np.zeros(3)
        self.tau_offset = desc.torque_offset_nm if noise else np.zeros(desc.n)

    def specific_force(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        return self._accelerometer.specific_force(q, dq, ddq)

    def sample(self, cycle: int, t_s: float, q: np.ndarray, theta: np.ndarray, dq: np.ndarray, dtheta: np.ndarray,
               ddq: np.ndarray, tau_j: np.ndarray, tau_m: np.ndarray,
               acc_range_mps2: float | None = None) -> tuple[Truth, Readings]:
        d = self.desc
        f = self.specific_force(q, dq, ddq)
        truth = Truth(cycle, t_s, theta.copy(), q.copy(), dtheta.copy(), dq.copy(), ddq.copy(), tau_j.copy(),
                      tau_m.copy(), f)
        if self.noise:
            acc_noise = self.rng.normal(0.0, d.accelerometer.noise_rms_mps2, 3)
            tau_noise = self.rng.normal(0.0, 1.0, d.n) * d.torque_noise_nm
        else:
            acc_noise, tau_noise = np.zeros(3), np.zeros(d.n)
        acc, sat = accelerometer_output(f, d.accelerometer, self.acc_bias, acc_noise, acc_range_mps2)
        theta_meas = quantize_encoder(theta, d.gear_ratio, d.encoder_counts_per_rev)
        return truth, Readings(theta_meas, tau_j + self.tau_offset + tau_noise, acc, sat)
