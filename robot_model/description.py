"""The robot behind the bus, as a file both sides read: URDF + elastic joint data + sensors.

The virtual robot loads the "true" description; the gateway loads its own nominal one (which may
differ on purpose, as on a real robot). Pinocchio holds the rigid links; everything elastic is
here: per joint the reflected motor inertia B, stiffness K, damping D (De Luca et al. (1)), the
constant motor-link coupling S (De Luca et al. (2)) and the friction of Albu-Schaeffer (4).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from plumbing.validation import ConfigError, check_keys, get_int, get_number, get_str, get_vector, load_yaml

TOP_KEYS = frozenset({"name", "urdf", "gravity_mps2", "joints_simulated", "initial_q_rad",
                      "joints", "friction", "coupling", "accelerometer", "torque_sensor"})
JOINT_KEYS = frozenset({"motor_inertia_kgm2", "stiffness_nm_per_rad", "damping_nms_per_rad", "gear_ratio",
                        "encoder_counts_per_rev", "torque_limit_nm"})
FRICTION_KEYS = frozenset({"coulomb_nm", "torque_coeff", "viscous_nms_per_rad", "stiction_nm",
                           "stribeck_velocity_rad_s"})
ACCEL_KEYS = frozenset({"link", "xyz_m", "rpy_rad", "range_mps2", "noise_density_ug_per_sqrt_hz", "bias_mps2",
                        "sample_rate_hz", "resolution_bits"})
TORQUE_SENSOR_KEYS = frozenset({"noise_nm", "offset_nm"})
ACCEL_FRAME = "accelerometer"
G0_MPS2 = 9.80665


@dataclass(frozen=True)
class Friction:
    """Albu-Schaeffer (4) friction parameters per joint (link-side units)."""

    coulomb_nm: np.ndarray
    torque_coeff: np.ndarray
    viscous_nms_per_rad: np.ndarray
    stiction_nm: np.ndarray
    stribeck_velocity_rad_s: np.ndarray

    def scaled(self, factor: float | np.ndarray) -> "Friction":
        return Friction(*(getattr(self, f) * factor for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class AccelerometerSpec:
    link: str
    xyz_m: np.ndarray
    rpy_rad: np.ndarray
    range_mps2: float
    noise_density_ug_per_sqrt_hz: float
    bias_mps2: np.ndarray
    sample_rate_hz: float
    resolution_bits: int

    @property
    def lsb_mps2(self) -> float:
        return 2.0 * self.range_mps2 / (1 << self.resolution_bits)

    @property
    def noise_rms_mps2(self) -> float:
        """White-noise RMS per sample: density times sqrt of the Nyquist bandwidth."""
        return self.noise_density_ug_per_sqrt_hz * 1e-6 * G0_MPS2 * np.sqrt(self.sample_rate_hz / 2.0)


@dataclass(frozen=True)
class RobotDescription:
    """Immutable description; ``model`` is the (reduced) Pinocchio model of the simulated joints."""

    name: str
    source: Path
    model: pin.Model
    n: int
    joint_names: tuple[str, ...]
    B: np.ndarray  # reflected motor inertia, kg m^2
    K: np.ndarray  # joint stiffness, N m/rad
    D: np.ndarray  # spring damping, N m s/rad
    S: np.ndarray  # constant motor-link inertial coupling of De Luca (2), kg m^2 (n x n, strictly upper)
    gear_ratio: np.ndarray
    encoder_counts_per_rev: np.ndarray
    torque_limit_nm: np.ndarray
    friction: Friction
    q_initial_rad: np.ndarray
    q_lower_rad: np.ndarray
    q_upper_rad: np.ndarray
    accelerometer: AccelerometerSpec
    accel_frame_id: int
    torque_noise_nm: np.ndarray
    torque_offset_nm: np.ndarray
    gravity_mps2: np.ndarray
    urdf_path: Path | None = None  # the URDF the links came from (shown by Foxglove, attached to MCAPs)

    def with_changes(self, **kw: Any) -> "RobotDescription":
        from dataclasses import replace
        return replace(self, **kw)


def _vec6(block: dict, key: str, where: str, full: int, n: int, **kw: Any) -> np.ndarray:
    return np.asarray(get_vector(block, key, where, full, **kw)[:n])


def _coupling(data: dict, w: str, n: int, nfull: int) -> np.ndarray:
    """S of De Luca (2) from the file's sparse ``coupling`` entries (strictly upper triangular)."""
    S = np.zeros((n, n))
    coupling = data.get("coupling") or []
    if not isinstance(coupling, list):
        raise ConfigError(f"{w}.coupling: expected a list of {{row, col, value_kgm2}}, got {coupling!r}")
    for i, entry in enumerate(coupling):
        cw = f"{w}: coupling[{i}]"
        check_keys(entry, {"row", "col", "value_kgm2"}, cw, required={"row", "col", "value_kgm2"})
        r, c = get_int(entry, "row", cw), get_int(entry, "col", cw)
        if not 1 <= r < c <= nfull:
            raise ConfigError(f"{cw}: S is strictly upper triangular (De Luca (2)): need 1 <= row < col <= {nfull}")
        if c <= n:
            S[r - 1, c - 1] = get_number(entry, "value_kgm2", cw)
    return S


def _accelerometer(ab: dict, aw: str, model: pin.Model, urdf_name: str) -> tuple[AccelerometerSpec, int]:
    """The accelerometer's spec, and its frame added to ``model`` on its link (the mount's rpy, xyz)."""
    check_keys(ab, ACCEL_KEYS, aw, required=ACCEL_KEYS)
    acc = AccelerometerSpec(
        link=str(ab["link"]), xyz_m=np.asarray(get_vector(ab, "xyz_m", aw, 3)),
        rpy_rad=np.asarray(get_vector(ab, "rpy_rad", aw, 3)),
        range_mps2=get_number(ab, "range_mps2", aw, positive=True),
        noise_density_ug_per_sqrt_hz=get_number(ab, "noise_density_ug_per_sqrt_hz", aw, minimum=0),
        bias_mps2=np.asarray(get_vector(ab, "bias_mps2", aw, 3)),
        sample_rate_hz=get_number(ab, "sample_rate_hz", aw, positive=True),
        resolution_bits=int(get_number(ab, "resolution_bits", aw, minimum=4, maximum=32)),
    )
    if not model.existFrame(acc.link):
        raise ConfigError(f"{aw}.link: no link {acc.link!r} in {urdf_name}")
    parent = model.getFrameId(acc.link)
    pf = model.frames[parent]
    mount = pin.SE3(pin.rpy.rpyToMatrix(*acc.rpy_rad), acc.xyz_m)
    accel_frame_id = model.addFrame(pin.Frame(ACCEL_FRAME, pf.parentJoint, parent, pf.placement * mount,
                                              pin.FrameType.OP_FRAME))
    return acc, accel_frame_id


def load_robot_description(path: str | Path, joints_simulated: int | None = None) -> RobotDescription:
    """Load and validate a robot description YAML; errors name the file and field."""
    path = Path(path)
    data = load_yaml(path)
    w = str(path)
    check_keys(data, TOP_KEYS, w, required={"name", "urdf", "joints", "friction", "accelerometer", "torque_sensor"})
    urdf = (path.parent / str(data["urdf"])).resolve()
    if not urdf.is_file():
        raise ConfigError(f"{w}: urdf: no such file {urdf}")
    try:
        full = pin.buildModelFromUrdf(str(urdf))
    except Exception as exc:  # Pinocchio raises plain RuntimeError/ValueError on a bad URDF
        raise ConfigError(f"{w}: urdf {urdf.name}: Pinocchio cannot load it: {exc}") from None
    nfull = full.nq
    n = int(joints_simulated) if joints_simulated is not None else get_int(data, "joints_simulated", w, nfull)
    if not 1 <= n <= nfull:
        raise ConfigError(f"{w}: joints_simulated must be 1..{nfull}, got {n}")
    # joints beyond the simulated ones are locked at their initial positions
    q_all = np.asarray(get_vector(data, "initial_q_rad", w, nfull, default=[0.0] * nfull))
    q_ref = q_all.copy()
    model = pin.buildReducedModel(full, list(range(n + 1, nfull + 1)), q_ref) if n < nfull else full
    g = np.asarray(get_vector(data, "gravity_mps2", w, 3, default=[0.0, 0.0, -G0_MPS2]))
    model.gravity.linear = g

    jb = data["joints"]
    jw = f"{w}: joints"
    check_keys(jb, JOINT_KEYS, jw, required=JOINT_KEYS)
    B = _vec6(jb, "motor_inertia_kgm2", jw, nfull, n, positive=True)
    K = _vec6(jb, "stiffness_nm_per_rad", jw, nfull, n, positive=True)
    D = _vec6(jb, "damping_nms_per_rad", jw, nfull, n, nonnegative=True)
    gear = _vec6(jb, "gear_ratio", jw, nfull, n, positive=True)
    counts = _vec6(jb, "encoder_counts_per_rev", jw, nfull, n, positive=True)
    tau_max = _vec6(jb, "torque_limit_nm", jw, nfull, n, positive=True)

    fb = data["friction"]
    fw = f"{w}: friction"
    check_keys(fb, FRICTION_KEYS, fw, required=FRICTION_KEYS)
    fr = Friction(*(_vec6(fb, k, fw, nfull, n, nonnegative=True) for k in
                    ("coulomb_nm", "torque_coeff", "viscous_nms_per_rad", "stiction_nm", "stribeck_velocity_rad_s")))
    if np.any(fr.stiction_nm < fr.coulomb_nm):
        raise ConfigError(f"{fw}: stiction_nm must be >= coulomb_nm per joint")

    S = _coupling(data, w, n, nfull)

    acc, accel_frame_id = _accelerometer(data["accelerometer"], f"{w}: accelerometer", model, urdf.name)

    tb = data["torque_sensor"]
    tw = f"{w}: torque_sensor"
    check_keys(tb, TORQUE_SENSOR_KEYS, tw, required=TORQUE_SENSOR_KEYS)
    q0 = q_all[:n].copy()
    lower, upper = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
    if np.any(q0 < lower) or np.any(q0 > upper):
        raise ConfigError(f"{w}: initial_q_rad outside the URDF joint limits")
    return RobotDescription(
        name=get_str(data, "name", w, ""), source=path, model=model, n=n,
        joint_names=tuple(model.names[1:]), B=B, K=K, D=D, S=S, gear_ratio=gear,
        encoder_counts_per_rev=counts, torque_limit_nm=tau_max, friction=fr, q_initial_rad=q0,
        q_lower_rad=lower, q_upper_rad=upper, accelerometer=acc, accel_frame_id=accel_frame_id,
        torque_noise_nm=_vec6(tb, "noise_nm", tw, nfull, n, nonnegative=True),
        torque_offset_nm=_vec6(tb, "offset_nm", tw, nfull, n), gravity_mps2=g, urdf_path=urdf,
    )


def scaled_description(desc: RobotDescription, link_mass: float | np.ndarray = 1.0,
                       stiffness: float | np.ndarray = 1.0, motor_inertia: float | np.ndarray = 1.0,
                       damping: float | np.ndarray = 1.0, friction: float | np.ndarray = 1.0,
                       coupling: float | np.ndarray = 1.0) -> RobotDescription:
    """A description with scaled parameters: how a gateway's nominal model may differ from the truth.

    Each scale is a scalar (all joints) or one factor per joint. ``link_mass`` scales mass and
    rotational inertia of link i (with any locked links merged into it); ``coupling`` scales column
    j of S (the rotor of motor j carried by an earlier link), independently of B.
    """
    n = desc.n
    per_joint = {k: np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy() for k, v in
                 dict(link_mass=link_mass, stiffness=stiffness, motor_inertia=motor_inertia, damping=damping,
                      friction=friction, coupling=coupling).items()}
    model = desc.model.copy()
    mass = per_joint["link_mass"]
    if np.any(mass != 1.0):
        for i in range(1, min(len(model.inertias), n + 1)):
            I = model.inertias[i]
            f = float(mass[i - 1])
            model.inertias[i] = pin.Inertia(I.mass * f, I.lever, I.inertia * f)
    return desc.with_changes(model=model, K=desc.K * per_joint["stiffness"], B=desc.B * per_joint["motor_inertia"],
                             D=desc.D * per_joint["damping"], friction=desc.friction.scaled(per_joint["friction"]),
                             S=desc.S * per_joint["coupling"][None, :])
