"""Accelerometer calibration from still poses: corrected = matrix @ (raw − offset), m/s².

- ``six-pose``: the classic per-axis formulas on the pose *means* of the six faces (DESIGN §5):
  offset = (max + min)/2, scale = 1/(max − offset), matrix = g · diag(scale).
- ``multi-pose``: least squares of offset + a lower-triangular 3×3 matrix (3 scales, 3 misalignments) so
  that |matrix (mean − offset)| = g over ≥ 9 distinct still poses: the Tedaldi et al. (2014) / imu_tk
  convention. A rotation of the matrix leaves |·| unchanged, so only 6 of its 9 entries are observable;
  the triangular shape fixes the frame: body x = the accelerometer's x axis, body y in its x–y plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imutool.calibration import stillness
from imutool.calibration.model import AccelCalibration
from imutool.calibration.quality import FAIR, POOR, Verdict, check_samples, check_stuck
from imutool.errors import ImutoolError
from imutool.units import STANDARD_GRAVITY

METHODS = ("six-pose", "multi-pose", "multi-pose-symmetric")
FACE_TOLERANCE = 25.0    # degrees: a pose this close to an axis counts as that face
DISTINCT_ANGLE = 10.0    # degrees: multi-pose poses closer than this are the same pose
MIN_POSES = 9


@dataclass
class Pose:
    """A still pose: mean and std of the raw specific force (m/s²), its samples and time span (s)."""
    mean: np.ndarray
    std: np.ndarray
    samples: int
    t0: float
    t1: float

    @property
    def face(self) -> str:
        return stillness.face_of(self.mean)[0]

    @property
    def face_angle(self) -> float:
        return stillness.face_of(self.mean)[1]


@dataclass
class AccelFit:
    calibration: AccelCalibration
    verdict: Verdict
    poses: list


def find_poses(time, acc, gyr=None, min_duration: float = 1.0) -> list[Pose]:
    """Still poses of a recording (see :mod:`~imutool.calibration.stillness`); errors for NaN/clipped data."""
    acc = check_samples(acc, "accelerometer", time, minimum=3)
    poses = []
    for seg in stillness.still_segments(time, acc, gyr, min_duration=min_duration):
        check_stuck(acc[seg.start:seg.stop], "accelerometer", "m/s²")
        poses.append(Pose(seg.acc_mean, seg.acc_std, seg.samples, seg.t0, seg.t1))
    return poses


def find_poses_file(path, read_options, min_duration: float = 1.0) -> list[Pose] | None:
    """:func:`find_poses` of a large MCAP or CSV file read block by block
    (:func:`~imutool.calibration.stillness.still_segments_streamed`; memory: a few blocks) — or None when
    it is to be read whole (:func:`~imutool.calibration.stillness.file_blocks`)."""
    found = stillness.file_blocks(path, read_options, ("acc",))
    segments = None if found is None else stillness.held(
        lambda: stillness.still_segments_streamed(found[0], min_duration=min_duration))
    if segments is None:
        return None
    return [Pose(seg.acc_mean, seg.acc_std, seg.samples, seg.t0, seg.t1) for seg in segments
            if _not_stuck(seg)]


def _not_stuck(seg) -> bool:
    """check_stuck of a streamed segment: an axis without noise (std 0) beside one with noise (clipped)."""
    if seg.samples >= 20 and seg.acc_std.max() > 0:
        for axis, label in enumerate("xyz"):
            if seg.acc_std[axis] == 0:
                raise ImutoolError(f"accelerometer {label} is saturated: constant {seg.acc_mean[axis]:.6g} m/s² "
                                   f"over {seg.samples} still samples; use a larger sensor range")
    return True


def calibrate(recording, method: str = "six-pose", gravity: float = STANDARD_GRAVITY,
              min_duration: float = 1.0, poses=None) -> AccelFit:
    """Find the still poses of ``recording`` (or take ``poses``: :func:`find_poses_file`) and fit them
    with ``method``."""
    if method not in METHODS:
        raise ImutoolError(f"unknown accelerometer method {method!r} (choose from {', '.join(METHODS)})")
    if poses is None:
        gyr = recording.gyr if np.all(np.isfinite(recording.gyr)) else None
        poses = find_poses(recording.time, recording.acc, gyr, min_duration)
    if not poses:
        raise ImutoolError(f"accelerometer: no still segments found (each pose must be held still for "
                           f"≥ {min_duration:g} s): put the device down on each face in turn")
    if method == "six-pose":
        return six_pose(poses, gravity)
    return multi_pose(poses, gravity, "symmetric" if method == "multi-pose-symmetric" else "triangular")


def faces(poses) -> dict:
    """The best pose for each face found: {face: Pose} (the pose closest to the axis wins)."""
    best = {}
    for pose in poses:
        if pose.face_angle <= FACE_TOLERANCE and (pose.face not in best or
                                                  pose.face_angle < best[pose.face].face_angle):
            best[pose.face] = pose
    return best


def missing_faces(found) -> list[str]:
    return [face for face in stillness.FACES if face not in found]


def six_pose(poses, gravity: float = STANDARD_GRAVITY) -> AccelFit:
    """The classic per-axis six-pose calibration from the still ``poses`` (one per face needed)."""
    _check_gravity(gravity)
    found = faces(poses)
    missing = missing_faces(found)
    if missing:
        have = ", ".join(f for f in stillness.FACES if f in found) or "none"
        raise ImutoolError(f"accelerometer: found {len(found)} of the six faces ({have}); missing "
                           f"{', '.join(missing)}: hold the device still on each missing face for 2 s")
    top = np.array([found[f"+{axis}"].mean[i] for i, axis in enumerate("XYZ")])
    bottom = np.array([found[f"-{axis}"].mean[i] for i, axis in enumerate("XYZ")])
    offset = (top + bottom) / 2
    if np.any(top - offset <= 0):
        raise ImutoolError("accelerometer: a +face reads less than its -face: are the axes wired as labelled?")
    scale = 1.0 / (top - offset)
    matrix = gravity * np.diag(scale)
    used = [found[f] for f in stillness.FACES]
    return _finish(offset, matrix, "six-pose", used, poses, gravity)


def multi_pose(poses, gravity: float = STANDARD_GRAVITY, shape: str = "triangular") -> AccelFit:
    """Offset + lower-triangular (``shape="symmetric"``: symmetric) 3×3 matrix fitted to |g| over ≥ 9
    distinct still poses. Triangular: corrected = L (raw − offset), L[0, 1] = L[0, 2] = L[1, 2] = 0."""
    from scipy.optimize import least_squares

    _check_gravity(gravity)
    distinct = _distinct(poses)
    found = faces(distinct)
    if len(distinct) < MIN_POSES or missing_faces(found):
        missing = missing_faces(found)
        hint = f"; missing faces {', '.join(missing)}" if missing else ""
        raise ImutoolError(f"accelerometer multi-pose: {len(distinct)} distinct still poses (poses closer than "
                           f"{DISTINCT_ANGLE:g}° count once), at least {MIN_POSES} are needed, including all six "
                           f"faces{hint}: add tilted poses (edges, corners) held still for 2 s")
    means = np.array([p.mean for p in distinct])
    start = six_pose(distinct, gravity).calibration
    matrix = _SHAPES[shape]

    def residuals(theta):
        return np.linalg.norm((means - theta[:3]) @ matrix(theta[3:]).T, axis=1) - gravity

    theta0 = np.concatenate([start.offset, np.diag(start.matrix), [0, 0, 0]])
    result = least_squares(residuals, theta0, x_scale="jac")
    method = "multi-pose" if shape == "triangular" else "multi-pose-symmetric"
    return _finish(result.x[:3], matrix(result.x[3:]), method, distinct, poses, gravity)


def _triangular(p):
    """(xx, yy, zz, yx, zx, zy) → the lower-triangular matrix."""
    return np.array([[p[0], 0.0, 0.0], [p[3], p[1], 0.0], [p[4], p[5], p[2]]])


def _symmetric(p):
    """(xx, yy, zz, xy, xz, yz) → the symmetric matrix."""
    return np.array([[p[0], p[3], p[4]], [p[3], p[1], p[5]], [p[4], p[5], p[2]]])


_SHAPES = {"triangular": _triangular, "symmetric": _symmetric}


def _distinct(poses):
    """Poses whose directions differ by at least DISTINCT_ANGLE (the longer of two close poses is kept)."""
    kept = []
    for pose in sorted(poses, key=lambda p: -p.samples):
        unit = pose.mean / np.linalg.norm(pose.mean)
        if all(np.degrees(np.arccos(np.clip(unit @ (k.mean / np.linalg.norm(k.mean)), -1, 1))) >= DISTINCT_ANGLE
               for k in kept):
            kept.append(pose)
    return sorted(kept, key=lambda p: p.t0)


def _check_gravity(gravity):
    if not np.isfinite(gravity) or not 9.7 <= gravity <= 9.9:
        raise ImutoolError(f"gravity {gravity:g} m/s² is not Earth's (9.78–9.83 m/s²)")


def _finish(offset, matrix, method, used, poses, gravity) -> AccelFit:
    means = np.array([p.mean for p in poses])
    norms = np.linalg.norm((means - offset) @ matrix.T, axis=1)
    residual = float(np.sqrt(np.mean((norms - gravity) ** 2)))
    quality = {
        "poses": len(used),
        "still_segments": len(poses),
        "residual_rms": round(residual, 6),
        "residual_max": round(float(np.abs(norms - gravity).max()), 6),
        "max_face_angle_deg": round(max(p.face_angle for p in used if p.face_angle <= FACE_TOLERANCE), 3),
        "gravity": gravity,
    }
    verdict = Verdict()
    scale = np.linalg.svd(matrix, compute_uv=False)
    if np.any(scale < 0.8) or np.any(scale > 1.25):
        verdict.add(POOR, f"scale factors {scale.min():.3f}–{scale.max():.3f} are far from 1: is --acc-unit right?")
    if np.abs(offset).max() > 2.0:
        verdict.add(FAIR, f"offset up to {np.abs(offset).max():.2f} m/s² is large for a MEMS accelerometer")
    if residual > 0.05 * gravity:
        verdict.add(POOR, f"residuals {residual:.3f} m/s²: a pose was not still or the device was not resting "
                          f"on a solid surface")
    elif residual > 0.002 * gravity:
        hint = "; use --method multi-pose with tilted poses" if method == "six-pose" else ""
        verdict.add(FAIR, f"residuals {residual:.3f} m/s² over {len(poses)} still poses: the axes are "
                          f"misaligned or not linear{hint}")
    quality.update(verdict.to_dict())
    return AccelFit(AccelCalibration(np.asarray(offset, float), np.asarray(matrix, float), method, quality),
                    verdict, list(used))


def tilt_errors_deg(calibration: AccelCalibration, truth: AccelCalibration, rotations) -> np.ndarray:
    """Angle (degrees) between the corrected specific force and the true one at each orientation.

    The exact raw reading at body→NED rotation R is raw = truth.matrix⁻¹ · Rᵀ (0, 0, −g) + truth.offset
    (no noise); the error is the angle between ``calibration.apply(raw)`` and Rᵀ (0, 0, −g).
    """
    true = rotations.inv().apply([0.0, 0.0, -STANDARD_GRAVITY])
    raw = np.linalg.solve(truth.matrix, true.T).T + truth.offset
    corrected = calibration.apply(raw)
    cosine = np.einsum("ij,ij->i", corrected, true) / (np.linalg.norm(corrected, axis=1) * STANDARD_GRAVITY)
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
