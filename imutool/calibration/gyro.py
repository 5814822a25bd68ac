"""Gyroscope calibration: corrected = matrix @ (raw − offset), rad/s.

- :func:`calibrate` (bias only, matrix = identity): the longest still segment
  (:mod:`~imutool.calibration.stillness`) gives the bias (its mean) and the noise (its per-axis standard
  deviation). A recording without a long enough still period is refused. With a magnetometer, a slow
  steady turn (which the gyro alone cannot tell from a bias) is refused as well.
- :func:`from_rotations` (bias + scale + misalignment, imu_tk / Tedaldi et al. 2014): the bias from the
  still poses (interpolated in time between them), and the 3×3 matrix from the rotations between them.
  The corrected rate integrated from one still pose to the next must turn the gravity direction measured
  by the calibrated accelerometer at the first pose into the one measured at the next; the matrix is
  relative to the accelerometer's body frame (body x = accelerometer x, body y in its x–y plane).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imutool.calibration import stillness
from imutool.calibration.model import GyroCalibration
from imutool.calibration.quality import FAIR, POOR, Verdict, check_samples
from imutool.errors import ImutoolError

MIN_DURATION = 2.0        # s of stillness needed
MAX_MAG_TURN = 2.0        # degrees the field direction may turn during the still period
MIN_POSES = 12            # still poses needed for the matrix (11 rotations between them)
#: gravity-direction residual RMS (degrees) above which the rotations are not explained: (fair, poor)
RESIDUAL_DEG = (0.2, 1.0)
#: largest standard error of a matrix entry: (fair, poor); 1e-3 is 0.1 % of scale or 0.057° of misalignment
MATRIX_STD = (5e-4, 5e-3)


@dataclass
class GyroFit:
    calibration: GyroCalibration
    verdict: Verdict
    segment: stillness.Segment


def calibrate(recording, min_duration: float = MIN_DURATION) -> GyroFit:
    """Bias and noise of ``recording``'s gyroscope from its longest still period."""
    time = recording.time
    gyr = check_samples(recording.gyr, "gyroscope", time, minimum=3)
    acc = check_samples(recording.acc, "accelerometer", time, minimum=3)
    segments = stillness.still_segments(time, acc, gyr, min_duration=0.0)
    return _fit(segments, recording.duration, lambda seg: _mag_turn_deg(recording, seg), min_duration)


def calibrate_file(path, read_options, min_duration: float = MIN_DURATION) -> GyroFit | None:
    """:func:`calibrate` of a large MCAP or CSV file read block by block (memory: a few blocks) — or None
    when it is to be read whole (:func:`~imutool.calibration.stillness.file_blocks`)."""
    found = stillness.file_blocks(path, read_options, ("acc", "gyr"))
    if found is None:
        return None
    blocks, stream = found
    span = []

    def timed():                          # the blocks, noting the first and last IMU time
        for block in blocks():
            if len(block[0]):
                span[:] = [span[0] if span else block[0][0], block[0][-1]]
            yield block

    def work():
        segments = stillness.still_segments_streamed(timed, min_duration=0.0)
        duration = float(span[1] - span[0]) if span else 0.0
        turn = (lambda seg: _streamed_mag_turn_deg(path, read_options, seg)) if stream.has_mag else lambda seg: None
        return _fit(segments, duration, turn, min_duration)

    return stillness.held(work)


def _fit(segments, duration: float, mag_turn, min_duration: float) -> GyroFit:
    """The fit on the longest of the still ``segments`` of a recording lasting ``duration`` s;
    ``mag_turn(segment)``: the field's turn during it (degrees, None without a magnetometer)."""
    if not segments or max(s.duration for s in segments) < min_duration:
        longest = max(segments, key=lambda s: s.duration) if segments else None
        seen = (f"the longest still period is {longest.duration:.1f} s at t = {longest.t0:.1f} s"
                if longest else "it never stood still")
        raise ImutoolError(f"gyroscope: the device moved: {seen}; at least {min_duration:g} s without "
                           f"motion are needed: put it down on a solid surface and record again")
    seg = max(segments, key=lambda s: s.duration)
    verdict = Verdict()
    turn = mag_turn(seg)
    if turn is not None and turn > MAX_MAG_TURN:
        raise ImutoolError(f"gyroscope: the device turned slowly during the still period t = {seg.t0:.1f}–"
                           f"{seg.t1:.1f} s (the magnetic field turned by {turn:.1f}°): keep it still")
    if seg.duration < 0.5 * duration:
        verdict.add(FAIR, f"used the still period t = {seg.t0:.1f}–{seg.t1:.1f} s; the device moved during "
                          f"the rest of the recording")
    quality = {
        "samples": seg.samples,
        "duration": round(seg.duration, 3),
        "t0": round(seg.t0, 3),
        "t1": round(seg.t1, 3),
        "noise_std": seg.gyr_std.tolist(),
        "bias_std": (seg.gyr_std / np.sqrt(seg.samples)).tolist(),
    }
    if turn is not None:
        quality["mag_turn_deg"] = round(turn, 3)
    quality.update(verdict.to_dict())
    return GyroFit(GyroCalibration(seg.gyr_mean.copy(), quality), verdict, seg)


def _mag_turn_deg(recording, seg):
    """Angle (degrees) between the mean field direction in the first and last fifth of the segment."""
    if not recording.has_mag:
        return None
    inside = (recording.mag_time >= seg.t0) & (recording.mag_time <= seg.t1)
    mag = recording.mag[inside]
    mag = mag[np.all(np.isfinite(mag), axis=1)]
    if len(mag) < 10:
        return None
    fifth = max(2, len(mag) // 5)
    first, last = mag[:fifth].mean(axis=0), mag[-fifth:].mean(axis=0)
    cosine = first @ last / (np.linalg.norm(first) * np.linalg.norm(last))
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


def _streamed_mag_turn_deg(path, read_options, seg):
    """:func:`_mag_turn_deg` of a file read block by block up to the segment's end, twice (the field
    samples in it are counted, then the first and last fifth summed; a fresh ``formats.stream`` Stream
    each time: one iterated again after a stop part-way keeps the pages it reads)."""
    from imutool.formats.stream import open_stream

    def inside():
        for block in open_stream(path, read_options):
            if len(block.mag_time) and block.mag_time[0] > seg.t1:
                break
            keep = (block.mag_time >= seg.t0) & (block.mag_time <= seg.t1)
            mag = block.mag[keep]
            yield mag[np.all(np.isfinite(mag), axis=1)]

    count = sum(len(mag) for mag in inside())
    if count < 10:
        return None
    fifth, seen = max(2, count // 5), 0
    first, last = np.zeros(3), np.zeros(3)
    for mag in inside():
        index = seen + np.arange(len(mag))
        first += mag[index < fifth].sum(axis=0)
        last += mag[index >= count - fifth].sum(axis=0)
        seen += len(mag)
    first, last = first / fifth, last / fifth
    cosine = first @ last / (np.linalg.norm(first) * np.linalg.norm(last))
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


# ------------------------------------------------------------------------------------ scale and misalignment

def from_rotations(recording, accel_calibration, poses, min_poses: int = MIN_POSES) -> GyroFit:
    """Bias, scale and misalignment from ``poses`` (the still accel ``Pose`` list of ``recording``,
    ≥ ``min_poses``) and the rotations between them; ``accel_calibration`` gives the
    gravity direction at each pose. Returns a fit whose calibration has ``matrix`` set."""
    from scipy.optimize import least_squares

    time = recording.time
    gyr = check_samples(recording.gyr, "gyroscope", time, minimum=3)
    poses = sorted(poses, key=lambda p: p.t0)
    if len(poses) < min_poses:
        raise ImutoolError(f"gyroscope: {len(poses)} still poses, at least {min_poses} are needed for scale and "
                           f"misalignment: rotate the device to a new face or tilt, hold it still for 2 s, and "
                           f"repeat")
    spans = [(int(np.searchsorted(time, p.t0)), int(np.searchsorted(time, p.t1, side="right"))) for p in poses]
    bias = _bias(time, gyr, spans)
    up = accel_calibration.apply(np.array([p.mean for p in poses]))
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    moves = [(stop - 1, start + 1) for (_, stop), (start, _) in zip(spans[:-1], spans[1:])]
    rates, steps = _padded(gyr - bias, time, moves)

    def residuals(theta):
        turn = _integrate(rates @ theta.reshape(3, 3).T, steps)
        return (_rotate_back(turn, up[:-1]) - up[1:]).ravel()

    result = least_squares(residuals, np.eye(3).ravel(), x_scale="jac")
    matrix = result.x.reshape(3, 3)
    rms = float(np.sqrt(np.mean(np.sum(result.fun.reshape(-1, 3) ** 2, axis=1))))
    still = np.concatenate([np.arange(a, b) for a, b in spans])
    offset = bias[still].mean(axis=0)
    std, condition = _matrix_std(result.jac, result.fun)
    quality = {
        "method": "rotations",
        "poses": len(poses),
        "rotations": len(moves),
        "residual_rms_deg": round(float(np.degrees(rms)), 5),
        "residual_max_deg": round(float(np.degrees(np.linalg.norm(result.fun.reshape(-1, 3), axis=1).max())), 5),
        "matrix_std": round(std, 7),
        "condition": round(condition, 2),
        "samples": int(len(still)),
        "noise_std": np.std(gyr[still] - bias[still], axis=0).tolist(),
        "bias_drift": (np.ptp(bias[still], axis=0)).tolist(),
    }
    verdict = _judge_rotations(quality, std, condition)
    quality.update(verdict.to_dict())
    longest = max(stillness.still_segments(time, recording.acc, gyr, min_duration=0.0) or [None],
                  key=lambda s: s.duration if s else 0)
    return GyroFit(GyroCalibration(offset, quality, matrix), verdict, longest)


def _bias(time, gyr, spans) -> np.ndarray:
    """(N, 3) bias: the mean of each still span, linear in time between the spans' centres."""
    centres = np.array([(time[a] + time[b - 1]) / 2 for a, b in spans])
    means = np.array([gyr[a:b].mean(axis=0) for a, b in spans])
    return np.column_stack([np.interp(time, centres, means[:, k]) for k in range(3)])


def _padded(rates, time, moves):
    """(K, L, 3) rates and (K, L − 1) steps (s) of each move ``(first, last)`` sample, zero-padded to one L."""
    length = max(last - first + 1 for first, last in moves)
    out = np.zeros((len(moves), length, 3))
    steps = np.zeros((len(moves), length - 1))
    for k, (first, last) in enumerate(moves):
        n = last - first + 1
        out[k, :n] = rates[first:last + 1]
        steps[k, :n - 1] = np.diff(time[first:last + 1])
    return out, steps


def _integrate(omega, steps) -> np.ndarray:
    """(K, 4) body rotation over each row of ``omega`` (K, L, 3) rad/s sampled with ``steps`` (K, L − 1) s.

    Each step is the rotation vector of a linearly varying rate, (ω₀ + ω₁)/2 Δt + (ω₀ × ω₁) Δt²/12
    (Bortz's coning term), and the steps are multiplied in time order, pairwise (a balanced product tree).
    """
    from imutool.rotations import multiply
    from imutool.simulate.signals import quat_exp

    dt = steps[..., None]
    vector = (omega[:, :-1] + omega[:, 1:]) / 2 * dt + np.cross(omega[:, :-1], omega[:, 1:]) * dt ** 2 / 12
    quat = quat_exp(vector)
    while quat.shape[1] > 1:
        if quat.shape[1] % 2:
            quat = np.concatenate([quat, np.tile([1.0, 0, 0, 0], (len(quat), 1, 1))], axis=1)
        quat = multiply(quat[:, 0::2], quat[:, 1::2])
    return quat[:, 0]


def _rotate_back(quat, vectors) -> np.ndarray:
    """q* ⊗ v ⊗ q: a vector fixed in the world, seen in the body frame after the body turned by q."""
    from imutool.rotations import to_scipy
    return to_scipy(quat).apply(vectors, inverse=True)


def _matrix_std(jac, residual):
    """(largest standard error of a matrix entry, condition of the column-scaled normal matrix)."""
    normal = jac.T @ jac
    column = np.sqrt(np.diag(normal))
    if not np.all(column > 0):
        return float("inf"), float("inf")
    condition = float(np.linalg.cond(normal / np.outer(column, column)))
    dof = max(1, len(residual) - jac.shape[1])
    try:
        covariance = (residual @ residual / dof) * np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        return float("inf"), condition
    return float(np.sqrt(np.max(np.diag(covariance)))), condition


def _judge_rotations(quality, std, condition) -> Verdict:
    verdict = Verdict()
    residual = quality["residual_rms_deg"]
    if not np.isfinite(std) or std > MATRIX_STD[1]:
        verdict.add(POOR, f"the rotations do not determine the matrix (standard error {std:.2g}, condition "
                          f"{condition:.2g}): turn the device about all three axes between the poses")
    elif std > MATRIX_STD[0]:
        verdict.add(FAIR, f"the matrix is determined to ±{std:.1e} only: more poses, turned about all three "
                          f"axes, make it better")
    if residual > RESIDUAL_DEG[1]:
        verdict.add(POOR, f"the rotations between the poses disagree with the gravity directions by "
                          f"{residual:.2f}° RMS: the gyroscope clipped, samples were lost, or a pose was not still")
    elif residual > RESIDUAL_DEG[0]:
        verdict.add(FAIR, f"the rotations disagree with the gravity directions by {residual:.2f}° RMS")
    return verdict
