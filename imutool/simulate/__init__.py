"""Simulated IMU recordings with exact ground truth (orientation, calibration, biases, still periods).

    from imutool.simulate import simulate, SensorErrors
    sim = simulate("six-pose", seed=1)                 # default MEMS errors
    sim.recording, sim.truth, sim.calibration          # raw data, body→earth truth, TRUE calibration
    ideal = simulate("figure8", errors=SensorErrors.ideal(), frame="enu")

Physics: the trajectory gives the orientation q(t) (body→NED) in closed form together with its exact
body angular velocity ω(t) and the earth-frame linear acceleration a(t). The true sensor readings are
ω, the specific force f = R(q)ᵀ (a − g) with g = (0, 0, +g) in NED (lying flat, z up, reads +g on z),
and the field m = R(q)ᵀ B (plus any disturbance). The error models of :mod:`.sensors` turn them into
raw samples. Sensor readings do not depend on ``frame``; only the truth is expressed in it.
Random streams are separate per part (trajectory, accelerometer, gyroscope, magnetometer), so the same
seed gives the same motion whatever the error settings (mag-dance also follows the field direction).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.simulate.sensors import SensorErrors
from imutool.simulate.trajectories import SCENARIOS, Pose, Trajectory

__all__ = ["simulate", "Simulation", "SensorErrors", "SCENARIOS", "Pose"]

_STREAMS = {"trajectory": 0, "acc": 1, "gyro": 2, "mag": 3}


@dataclass(eq=False)
class Simulation:
    """A simulated recording and its truth.

    - ``recording``: raw sensor output with errors (:class:`~imutool.Recording`).
    - ``truth``: body→earth orientation in ``frame`` at the IMU times (:class:`~imutool.Orientation`).
    - ``calibration``: the TRUE correction (:class:`~imutool.calibration.model.Calibration`), in the file's
      convention: accelerometer matrix @ (raw − offset) = true specific force; gyroscope offset = the
      MEAN of the true bias over the recording (see ``gyro_bias`` for every sample); magnetometer
      soft_iron @ (raw − hard_iron) = true field in the sensor frame, |·| = field_strength.
    - per IMU sample: ``gyro_bias`` (N,3) rad/s, ``still`` (N,) bool (exactly no motion), ``acc_true``
      (N,3) m/s² specific force, ``gyr_true`` (N,3) rad/s.
    - per mag sample: ``mag_true`` (M,3) µT true sensor-frame field (including disturbances),
      ``mag_outlier`` (M,) bool, ``mag_disturbed`` (M,) bool.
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

    def truth_at(self, time):
        """The true orientation at any times (s) as an :class:`~imutool.Orientation` in ``frame``."""
        from imutool.orientation import Orientation

        time = np.asarray(time, float)
        quat, _ = self.trajectory.orientation.evaluate(time)
        return Orientation(time, rotations.change_frame(_continuous(quat), "ned", self.frame), self.frame)


def simulate(scenario: str, *, duration: float | None = None, rate: float = 100.0, mag_rate: float | None = None,
             seed: int = 0, errors: SensorErrors | None = None, frame: str = "ned", **scenario_options) -> Simulation:
    """Simulate ``scenario`` (one of :data:`SCENARIOS`) and return the recording with its truth.

    ``duration`` s (None: the scenario's default; six-pose: from its schedule, ≈ 35 s for six poses),
    IMU ``rate`` Hz, magnetometer ``mag_rate`` Hz (None: the IMU rate, same timestamps; 0: no
    magnetometer), ``seed`` (≥ 0), ``errors`` (default :class:`SensorErrors`()), truth ``frame``
    ("ned" or "enu"). Scenario options: see :mod:`imutool.simulate.trajectories` (``poses``,
    ``pose_error_deg``, ``coverage``, …). Samples are at k / rate s, k = 0 … round(duration·rate) − 1.
    """
    from imutool.calibration.model import AccelCalibration, Calibration, GyroCalibration, MagCalibration
    from imutool.orientation import Orientation
    from imutool.recording import Recording
    from imutool.simulate import sensors, trajectories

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

    def rng(part):
        return np.random.default_rng([int(seed), _STREAMS[part]])

    trajectory = trajectories.build(scenario, rng("trajectory"), duration, errors.field_ned(), **scenario_options)
    time = np.arange(max(1, int(round(trajectory.duration * rate)))) / rate
    quat, omega, accel = trajectory.evaluate(time)
    quat = _continuous(quat)
    gravity_ned = np.array([0.0, 0.0, errors.gravity])
    acc_true = rotations.to_scipy(quat).apply(accel - gravity_ned, inverse=True)
    acc = sensors.accelerometer(acc_true, errors, rate, rng("acc"))
    gyr, bias = sensors.gyroscope(omega, time, errors, rate, rng("gyro"))

    mag = mag_time = mag_true = outlier = disturbed = None
    if mag_rate > 0:
        mag_time = np.arange(max(1, int(round(trajectory.duration * mag_rate)))) / mag_rate
        same = len(mag_time) == len(time) and np.array_equal(mag_time, time)
        mag_quat = quat if same else trajectory.orientation.evaluate(mag_time)[0]
        added, disturbed = sensors.disturbance(mag_time, errors)
        mag_true = rotations.to_scipy(mag_quat).apply(errors.field_ned() + added, inverse=True)
        mag, outlier = sensors.magnetometer(mag_true, errors, rng("mag"))

    meta = {"device": "imutool simulate", "protocol": "simulated", "scenario": scenario, "seed": str(seed),
            "notes": f"imutool simulate {scenario}: rate {rate:g} Hz, mag rate {mag_rate:g} Hz, seed {seed}"}
    recording = Recording(time, acc, gyr, mag, mag_time, meta=meta)
    truth = Orientation(time, rotations.change_frame(quat, "ned", frame), frame,
                        meta={"scenario": scenario, "seed": seed, "source": "imutool simulate truth"})
    quality = {"source": "imutool simulate: the true parameters"}
    calibration = Calibration(
        accelerometer=AccelCalibration(errors.acc_offset.copy(), np.linalg.inv(errors.acc_matrix), "truth",
                                       dict(quality)),
        gyroscope=GyroCalibration(bias.mean(axis=0), dict(quality, offset="mean of the true bias")),
        magnetometer=MagCalibration(errors.mag_hard_iron.copy(), np.linalg.inv(errors.mag_soft_iron),
                                    float(errors.field_strength), dict(quality)),
        sensor={"name": f"simulated {scenario}, seed {seed}"})
    poses = [Pose(p.start, p.end, p.face, p.up, rotations.change_frame(p.quat, "ned", frame))
             for p in trajectory.poses]
    to_frame = _vector_frame(frame)
    return Simulation(recording, truth, calibration, scenario, int(seed), frame, errors, trajectory, bias,
                      trajectory.still_mask(time), acc_true, omega, mag_true, outlier, disturbed, poses,
                      to_frame @ errors.field_ned(), to_frame @ gravity_ned)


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
