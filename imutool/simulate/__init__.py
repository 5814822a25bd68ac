"""Simulated IMU recordings with exact ground truth (orientation, calibration, biases, still periods).

    from imutool.simulate import simulate, SensorErrors
    sim = simulate("six-pose", seed=1)                 # default MEMS errors
    sim.recording, sim.truth, sim.calibration          # raw data, body→earth truth, TRUE calibration
    ideal = simulate("figure8", errors=SensorErrors.ideal(), frame="enu")

Physics: the trajectory gives the orientation q(t) (body→NED) in closed form together with its exact
body angular velocity ω(t) and the earth-frame linear acceleration a(t). The true sensor readings are
ω, the specific force f = R(q)ᵀ (a − g) with g = (0, 0, +g) in NED (lying flat, z up, reads +g on z),
and the field m = R(q)ᵀ B(position) (+ disturbances) + an attached magnet's body-fixed field. The error
models of :mod:`.sensors` turn them into raw samples. Sensor readings do not depend on ``frame``; only the
truth is expressed in it.
Random streams are separate per part (trajectory, accelerometer, gyroscope, magnetometer), so the same
seed gives the same motion whatever the error settings (mag-dance also follows the field direction).
"""

from __future__ import annotations

import sys
import types
from dataclasses import dataclass, field

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.simulate.sensors import SensorErrors
from imutool.simulate.trajectories import SCENARIOS, Pose, Trajectory

__all__ = ["simulate", "Simulation", "SensorErrors", "SCENARIOS", "Pose"]

_STREAMS = {"trajectory": 0, "acc": 1, "gyro": 2, "mag": 3, "field": 4}


@dataclass(eq=False)
class Simulation:
    """A simulated recording and its truth.

    - ``recording``: raw sensor output with errors (:class:`~imutool.Recording`).
    - ``truth``: body→earth orientation in ``frame`` at the IMU times (:class:`~imutool.Orientation`).
    - ``calibration``: the TRUE correction (:class:`~imutool.calibration.model.Calibration`), in the file's
      convention: accelerometer matrix @ (raw − offset) = true specific force; gyroscope matrix @ (raw −
      offset) = true rate, offset = the MEAN of the true bias over the recording (see ``gyro_bias`` for
      every sample), matrix None for a perfect scale; magnetometer
      soft_iron @ (raw − hard_iron) = true field in the sensor frame, |·| = field_strength.
    - per IMU sample: ``gyro_bias`` (N,3) rad/s, ``still`` (N,) bool (exactly no motion), ``acc_true``
      (N,3) m/s² specific force, ``gyr_true`` (N,3) rad/s.
    - per mag sample: ``mag_true`` (M,3) µT true sensor-frame field (including disturbances),
      ``mag_outlier`` (M,) bool, ``mag_disturbed`` (M,) bool.
    - per mag sample: ``mag_world`` (M,3) µT the field around the device in ``frame`` (earth field, indoor
      variation at its position, ``mag_disturbances``), ``mag_attached`` (M,3) µT sensor frame (the
      attached magnet): ``mag_true`` = R(q)ᵀ·mag_world + mag_attached.
    - ``poses``: still poses (six-pose, static) with time window, face, sensor-frame up vector and
      orientation (in ``frame``). ``earth_field`` (µT) and ``gravity`` (m/s², pointing down) in ``frame``.
    """

    recording: object
    truth: object
    calibration: object
    scenario: str
    seed: int
    frame: str
    errors: SensorErrors
    trajectory: Trajectory
    gyro_bias: np.ndarray
    still: np.ndarray
    acc_true: np.ndarray
    gyr_true: np.ndarray
    mag_true: np.ndarray | None
    mag_outlier: np.ndarray | None
    mag_disturbed: np.ndarray | None
    poses: list = field(default_factory=list)
    earth_field: np.ndarray | None = None
    gravity: np.ndarray | None = None
    mag_world: np.ndarray | None = None
    mag_attached: np.ndarray | None = None

    def truth_at(self, time):
        """The true orientation at any times (s) as an :class:`~imutool.Orientation` in ``frame``."""
        from imutool.orientation import Orientation

        time = np.asarray(time, float)
        quat, _ = self.trajectory.orientation.evaluate(time)
        return Orientation(time, rotations.change_frame(_continuous(quat), "ned", self.frame), self.frame)


def simulate(scenario: str, *, duration: float | None = None, rate: float = 100.0, mag_rate: float | None = None,
             seed: int = 0, errors: SensorErrors | None = None, frame: str = "ned", gaps=(),
             **scenario_options) -> Simulation:
    """Simulate ``scenario`` (one of :data:`SCENARIOS`) and return the recording with its truth.

    ``duration`` s (None: the scenario's default; six-pose: from its schedule, ≈ 35 s for six poses),
    IMU ``rate`` Hz, magnetometer ``mag_rate`` Hz (None: the IMU rate, same timestamps; 0: no
    magnetometer), ``seed`` (≥ 0), ``errors`` (default :class:`SensorErrors`()), truth ``frame``
    ("ned" or "enu"), ``gaps``: ((start, end) s, …) windows whose samples are lost (a dropped link: the
    sensor and its bias walk go on, the samples are missing from the recording and from every per-sample
    truth). Scenario options: see :mod:`imutool.simulate.trajectories` (``poses``, ``pose_error_deg``,
    ``coverage``, …). Samples are at k / rate s, k = 0 … round(duration·rate) − 1.
    """
    from imutool.orientation import Orientation
    from imutool.recording import Recording
    from imutool.simulate import trajectories

    errors = SensorErrors() if errors is None else errors
    frame = str(frame).lower()
    if frame not in ("ned", "enu"):
        raise ImutoolError(f"simulate: frame must be 'ned' or 'enu', got {frame!r}")
    rate = _positive("rate", rate)
    mag_rate = rate if mag_rate is None else float(mag_rate)
    if not (np.isfinite(mag_rate) and mag_rate >= 0):
        raise ImutoolError(f"simulate: mag_rate must be >= 0 Hz, got {mag_rate!r}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ImutoolError(f"simulate: seed must be a non-negative integer, got {seed!r}")
    gaps = _gaps(gaps)

    def rng(part):
        return np.random.default_rng([int(seed), _STREAMS[part]])

    trajectory = trajectories.build(scenario, rng("trajectory"), duration, errors.field_ned(), **scenario_options)
    imu = _imu(trajectory, errors, rate, rng)
    mag = _mag(trajectory, errors, mag_rate, rng, imu) if mag_rate > 0 else None
    imu = {key: value[_kept(imu["time"], gaps)] for key, value in imu.items()}
    mag = {key: value[_kept(mag["time"], gaps)] for key, value in mag.items()} if mag else {}
    if not len(imu["time"]):
        raise ImutoolError("simulate: the gaps leave no IMU samples")

    meta = {"device": "imutool simulate", "protocol": "simulated", "scenario": scenario, "seed": str(seed),
            "notes": f"imutool simulate {scenario}: rate {rate:g} Hz, mag rate {mag_rate:g} Hz, seed {seed}"}
    recording = Recording(imu["time"], imu["acc"], imu["gyr"], mag.get("raw"), mag.get("time"), meta=meta)
    truth = Orientation(imu["time"], rotations.change_frame(imu["quat"], "ned", frame), frame,
                        meta={"scenario": scenario, "seed": seed, "source": "imutool simulate truth"})
    poses = [Pose(p.start, p.end, p.face, p.up, rotations.change_frame(p.quat, "ned", frame))
             for p in trajectory.poses]
    to_frame = _vector_frame(frame)
    return Simulation(recording, truth, _true_calibration(errors, imu["bias"], scenario, seed), scenario, int(seed),
                      frame, errors, trajectory, imu["bias"], imu["still"], imu["acc_true"], imu["gyr_true"],
                      mag.get("true"), mag.get("outlier"), mag.get("disturbed"), poses,
                      to_frame @ errors.field_ned(), to_frame @ _gravity_ned(errors),
                      mag["world"] @ to_frame.T if mag else None, mag.get("attached"))


def _imu(trajectory, errors, rate, rng, rotation=None, offset=0.0) -> dict:
    """True and raw IMU samples stamped k / rate (NED truth of the body). ``rotation`` (3×3, sensor →
    body frame) and ``offset`` (s): a further IMU on the body, whose sample stamped t measures at t + offset."""
    from imutool.simulate import sensors

    time = np.arange(max(1, int(round(trajectory.duration * rate)))) / rate
    quat, omega, accel = trajectory.evaluate(time + offset)
    quat = _continuous(quat)
    acc_true = rotations.to_scipy(quat).apply(accel - _gravity_ned(errors), inverse=True)
    if rotation is not None:       # row vectors: v_sensor = Rᵀ v_body
        omega, acc_true = omega @ rotation, acc_true @ rotation
    gyr, bias = sensors.gyroscope(omega, time, errors, rate, rng("gyro"))
    drift = sensors.gyro_drift(time, errors)
    gyr, bias = np.clip(gyr + drift, -errors.gyro_range, errors.gyro_range), bias + drift
    return {"time": time, "quat": quat, "acc_true": acc_true, "gyr_true": omega, "bias": bias, "gyr": gyr,
            "acc": sensors.accelerometer(acc_true, errors, rate, rng("acc")), "still": trajectory.still_mask(time)}


def _mag(trajectory, errors, mag_rate, rng, imu) -> dict:
    """True and raw magnetometer samples at k / mag_rate."""
    from imutool.simulate import sensors

    time = np.arange(max(1, int(round(trajectory.duration * mag_rate)))) / mag_rate
    same = len(time) == len(imu["time"]) and np.array_equal(time, imu["time"])
    quat = imu["quat"] if same else trajectory.orientation.evaluate(time)[0]
    added, disturbed = sensors.disturbance(time, errors)
    world = sensors.indoor_field(trajectory.positions(time), errors, rng("field")) + added
    attached = sensors.attached_field(time, errors, trajectory.duration)
    true = rotations.to_scipy(quat).apply(world, inverse=True) + attached
    raw, outlier = sensors.magnetometer(true, errors, rng("mag"))
    return {"time": time, "true": true, "raw": raw, "outlier": outlier,
            "disturbed": disturbed | attached.any(axis=1), "world": world, "attached": attached}


def _true_calibration(errors, bias, scenario, seed):
    """The correction that undoes ``errors`` exactly, in the calibration file's convention."""
    from imutool.calibration.model import AccelCalibration, Calibration, GyroCalibration, MagCalibration

    quality = {"source": "imutool simulate: the true parameters"}
    return Calibration(
        accelerometer=AccelCalibration(errors.acc_offset.copy(), np.linalg.inv(errors.acc_matrix), "truth",
                                       dict(quality)),
        gyroscope=GyroCalibration(bias.mean(axis=0), dict(quality, offset="mean of the true bias"),
                                  None if np.array_equal(errors.gyro_matrix, np.eye(3)) else
                                  np.linalg.inv(errors.gyro_matrix)),
        magnetometer=MagCalibration(errors.mag_hard_iron.copy(), np.linalg.inv(errors.mag_soft_iron),
                                    float(errors.field_strength), dict(quality)),
        sensor={"name": f"simulated {scenario}, seed {seed}"})


def _gravity_ned(errors) -> np.ndarray:
    return np.array([0.0, 0.0, errors.gravity])


def _gaps(gaps) -> list:
    windows = []
    for item in gaps or ():
        try:
            start, end = (float(v) for v in item)
        except (TypeError, ValueError):
            raise ImutoolError(f"simulate: a gap is (start, end) in seconds, got {item!r}") from None
        if not end > start:
            raise ImutoolError(f"simulate: gap end must be after its start, got {item!r}")
        windows.append((start, end))
    return windows


def _kept(time, gaps) -> np.ndarray:
    keep = np.ones(len(time), dtype=bool)
    for start, end in gaps:
        keep &= ~((time >= start) & (time < end))
    return keep


def _positive(name, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ImutoolError(f"simulate: {name} must be a number, got {value!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ImutoolError(f"simulate: {name} must be > 0, got {value!r}")
    return value


def _continuous(quat) -> np.ndarray:
    """Flip signs so consecutive quaternions lie in the same hemisphere (q and −q are one rotation)."""
    quat = np.array(quat, float)
    if len(quat) == 0:
        return quat
    flips = np.concatenate([[quat[0, 0] < 0], np.einsum("ij,ij->i", quat[1:], quat[:-1]) < 0])
    sign = np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)
    return quat * sign[:, None]


def _vector_frame(frame) -> np.ndarray:
    """Matrix taking NED vectors to ``frame`` vectors."""
    return np.eye(3) if frame == "ned" else np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])


class _CallableModule(types.ModuleType):
    """``imutool.simulate`` is both this package and the function exported by ``imutool``: importing the
    package rebinds the name, so the package itself calls :func:`simulate`."""

    def __call__(self, *args, **kwargs) -> Simulation:
        return simulate(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
