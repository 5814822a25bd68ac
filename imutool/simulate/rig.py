"""Several IMUs on one rigid body, simulated with exact truth: extrinsics, time offsets, faults.

    from imutool.simulate.rig import simulate_rig
    sim = simulate_rig("figure8", imus=4, seed=1, faults=["2:stuck@30"])
    sim.rig, sim.truth, sim.rotations, sim.offsets, sim.calibrations

IMU 0 is the reference and the body frame (exactly :func:`imutool.simulate.simulate`). IMU i is turned by
``rotations[i]`` (sensor i → reference, a few degrees about a random axis) and samples late or early: the
sample it stamps k / rate is taken at reference time k / rate + ``offsets[i]`` (a fraction of a sample
period). Its true readings are ω_i = R_iᵀ ω and f_i = R_iᵀ f (the sensors sit at one point: no lever
arm). Each IMU has its own noise and bias draws, and its offsets and gyro biases drawn uniformly within ±
the magnitudes of ``errors``; only IMU 0 has a magnetometer.

Faults ``IMU:KIND[=A[,B]]@START[:END]`` (s; no END: to the end), applied to the raw samples:
``stuck`` (every axis of both sensors holds its value at START), ``stuck-x|y|z`` (that axis only),
``clipped=A,G`` (accelerometer clipped at ±A m/s², default 8; gyroscope at ±G rad/s, default 1),
``biased=G,A`` (G rad/s added to every gyro axis, default 0.05; A m/s² to every accelerometer axis,
default 0.5), ``vibration=A,F`` (an A m/s² sinusoid, default 5, at F Hz, default 0.37 × rate, on the
accelerometer, and A/25 rad/s on the gyroscope).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError

FAULT_KINDS = ("stuck", "stuck-x", "stuck-y", "stuck-z", "clipped", "biased", "vibration")
_DEFAULTS = {"clipped": (8.0, 1.0), "biased": (0.05, 0.5), "vibration": (5.0, None)}


@dataclass(frozen=True)
class Fault:
    """One fault of IMU ``imu`` from ``start`` to ``end`` s (None: the end); ``values`` per kind (see module)."""
    imu: int
    kind: str
    start: float
    end: float | None = None
    values: tuple = ()

    def window(self, time) -> np.ndarray:
        time = np.asarray(time)
        return (time >= self.start) & (time < (np.inf if self.end is None else self.end))


def parse_fault(text) -> Fault:
    """``2:stuck@30``, ``1:stuck-z@10:20``, ``1:clipped=6,0.8@5s``, ``3:vibration@12`` → :class:`Fault`."""
    if isinstance(text, Fault):
        return text
    found = re.fullmatch(r"\s*(\d+):([a-z-]+)(?:=([^@]+))?@([0-9.eE+-]+)s?(?::([0-9.eE+-]+)s?)?\s*", str(text))
    if not found or found[2] not in FAULT_KINDS:
        raise ImutoolError(f"--imu-fault {text!r}: expected IMU:KIND[=A[,B]]@START[:END] with KIND one of "
                           f"{', '.join(FAULT_KINDS)}, e.g. 2:stuck@30")
    try:
        start, end = float(found[4]), (float(found[5]) if found[5] else None)
        values = tuple(float(v) for v in found[3].split(",")) if found[3] else ()
    except ValueError:
        raise ImutoolError(f"--imu-fault {text!r}: START, END and the values are numbers") from None
    if end is not None and not end > start:
        raise ImutoolError(f"--imu-fault {text!r}: END must be after START")
    if values and (found[2].startswith("stuck") or len(values) > 2):
        allowed = "no" if found[2].startswith("stuck") else "at most two"
        raise ImutoolError(f"--imu-fault {text!r}: {found[2]} takes {allowed} values")
    defaults = _DEFAULTS.get(found[2], ())
    values = values + tuple(defaults[len(values):])
    return Fault(int(found[1]), found[2], start, end, values)


@dataclass(eq=False)
class RigSimulation:
    """A simulated rig and its truth. ``rig``: IMUs ``imu0`` … (raw samples); ``truth``: body (= IMU 0)
    → earth; ``reference``: IMU 0's full :class:`~imutool.simulate.Simulation`; per IMU: ``rotations``
    (N,3,3) sensor → reference, ``offsets`` (N,) s, ``calibrations`` (true, as in ``Simulation``),
    ``gyr_true``/``acc_true`` (n,3) in its own frame at its sampling instants, ``faulty`` (n,) bool."""
    rig: object
    truth: object
    reference: object
    rotations: np.ndarray
    offsets: np.ndarray
    calibrations: list
    gyr_true: list
    acc_true: list
    faulty: list
    faults: list = field(default_factory=list)

    def sensor_truth(self, i: int):
        """IMU i's own orientation (sensor i → earth) at its samples, an :class:`~imutool.Orientation`."""
        from imutool.orientation import Orientation
        time = self.rig[f"imu{i}"].time
        body = self.reference.truth_at(time + self.offsets[i])
        from scipy.spatial.transform import Rotation
        quat = rotations.to_scipy(body.quat) * Rotation.from_matrix(self.rotations[i])
        return Orientation(time, rotations.from_scipy(quat), body.frame)

    def truth_calibration(self) -> dict:
        """The truth calibration YAML document: IMU 0's sections at the top level (a single-IMU file), each
        further IMU's under ``sensors``, and ``extrinsics`` (rotation sensor → reference, quaternion
        [w, x, y, z], time_offset s) of every IMU."""
        doc = self.calibrations[0].to_dict()
        head = ("format", "version", "created")
        doc["sensors"] = {f"imu{i}": {k: v for k, v in cal.to_dict().items() if k not in head}
                          for i, cal in enumerate(self.calibrations) if i}
        doc["extrinsics"] = {f"imu{i}": {"rotation": self.rotations[i].tolist(),
                                         "quaternion": _quaternion(self.rotations[i]).tolist(),
                                         "time_offset": float(self.offsets[i])}
                             for i in range(len(self.offsets))}
        return doc

    def truth_yaml(self) -> str:
        """:meth:`truth_calibration` as YAML text (IMU 0's sections with their equations, as a single IMU's)."""
        import yaml
        doc = self.truth_calibration()
        extra = {key: doc[key] for key in ("sensors", "extrinsics")}
        return (self.calibrations[0].to_yaml() + "# extrinsics: v_reference = rotation @ v_sensor; a sample stamped "
                "t was taken at reference time t + time_offset\n"
                + yaml.safe_dump(extra, sort_keys=False, default_flow_style=None, width=120))


def simulate_rig(scenario: str, imus: int = 2, *, faults=(), tilt_deg: float = 3.0, offset_periods: float = 0.4,
                 rate: float = 100.0, seed: int = 0, errors=None, **options) -> RigSimulation:
    """``imus`` IMUs on one body moving through ``scenario``; ``faults``: :class:`Fault` or their text.
    IMU i ≥ 1 is turned by ``tilt_deg``/2 … ``tilt_deg`` about a random axis and offset by up to
    ± ``offset_periods`` sample periods; ``options`` are :func:`imutool.simulate.simulate`'s."""
    from scipy.spatial.transform import Rotation

    from imutool.recording import Recording
    from imutool.rig import Rig
    from imutool.simulate import SensorErrors, _imu, _kept, _true_calibration, simulate

    if not isinstance(imus, (int, np.integer)) or imus < 1:
        raise ImutoolError(f"simulate: imus must be a positive integer, got {imus!r}")
    faults = [parse_fault(f) for f in faults]
    for fault in faults:
        if not 0 <= fault.imu < imus:
            raise ImutoolError(f"--imu-fault: no IMU {fault.imu} (IMUs 0 … {imus - 1})")
    errors = SensorErrors() if errors is None else errors
    reference = simulate(scenario, rate=rate, seed=seed, errors=errors, **options)
    gaps = options.get("gaps", ())
    draw = np.random.default_rng([int(seed), 20])
    mats, offsets, cals = [np.eye(3)], [0.0], [reference.calibration]
    sensors = {"imu0": reference.recording}
    gyr_true, acc_true = [reference.gyr_true], [reference.acc_true]
    for i in range(1, imus):
        axis = draw.normal(size=3)
        angle = np.radians(tilt_deg) * draw.uniform(0.5, 1.0)
        mats.append(Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix())
        offsets.append(draw.uniform(-offset_periods, offset_periods) / rate)
        own = replace(errors, gyro_bias=draw.uniform(-1, 1, 3) * np.abs(errors.gyro_bias).max(),
                      acc_offset=draw.uniform(-1, 1, 3) * np.abs(errors.acc_offset).max())
        imu = _imu(reference.trajectory, own, rate, lambda part, i=i: np.random.default_rng([int(seed), 100 * i + {
            "acc": 1, "gyro": 2}[part]]), mats[-1], offsets[-1])
        keep = _kept(imu["time"], gaps)
        sensors[f"imu{i}"] = Recording(imu["time"][keep], imu["acc"][keep], imu["gyr"][keep],
                                       meta=dict(reference.recording.meta, sensor=f"imu{i}"))
        gyr_true.append(imu["gyr_true"][keep])
        acc_true.append(imu["acc_true"][keep])
        cals.append(_true_calibration(own, imu["bias"][keep], scenario, seed))
        cals[-1].magnetometer = None
    faulty = []
    for i, name in enumerate(sensors):
        sensors[name], mask = _with_faults(sensors[name], [f for f in faults if f.imu == i], rate)
        faulty.append(mask)
    return RigSimulation(Rig(sensors, {"source": f"imutool simulate {scenario} --imus {imus}"}), reference.truth,
                         reference, np.array(mats), np.array(offsets), cals, gyr_true, acc_true, faulty, faults)


def _quaternion(matrix) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return rotations.from_scipy(Rotation.from_matrix(matrix))


def _with_faults(recording, faults, rate):
    """The recording with ``faults`` applied to its raw samples, and the mask of the samples they touch."""
    from imutool.recording import Recording

    acc, gyr, time = recording.acc.copy(), recording.gyr.copy(), recording.time
    mask = np.zeros(len(time), bool)
    for fault in faults:
        window = fault.window(time)
        mask |= window
        if not window.any():
            continue
        first = np.flatnonzero(window)[0]
        if fault.kind.startswith("stuck"):
            axes = slice(None) if fault.kind == "stuck" else "xyz".index(fault.kind[-1])
            acc[window, axes], gyr[window, axes] = acc[first, axes], gyr[first, axes]
        elif fault.kind == "clipped":
            acc[window] = np.clip(acc[window], -fault.values[0], fault.values[0])
            gyr[window] = np.clip(gyr[window], -fault.values[1], fault.values[1])
        elif fault.kind == "biased":
            gyr[window] += fault.values[0]
            acc[window] += fault.values[1]
        else:     # vibration
            amplitude, frequency = fault.values[0], fault.values[1] or 0.37 * rate
            wave = np.sin(2 * np.pi * frequency * time[window])[:, None] * np.array([1.0, 0.8, 0.6])
            acc[window] += amplitude * wave
            gyr[window] += amplitude / 25 * wave[:, ::-1]
    return Recording(time, acc, gyr, recording.mag, recording.mag_time, recording.temperature, recording.meta), mask
