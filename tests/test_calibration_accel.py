"""Accelerometer six-pose / multi-pose and gyroscope bias on synthetic recordings with known truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imutool.calibration import accel, gyro, stillness
from imutool.calibration.model import AccelCalibration
from imutool.errors import ImutoolError
from imutool.recording import Recording
from imutool.simulate import SensorErrors, simulate
from imutool.units import STANDARD_GRAVITY as G

RATE = 100.0
FACES = {"+X": [1, 0, 0], "-X": [-1, 0, 0], "+Y": [0, 1, 0], "-Y": [0, -1, 0], "+Z": [0, 0, 1], "-Z": [0, 0, -1]}
OFFSET = np.array([0.12, -0.08, 0.25])
SCALE = np.diag([1.02, 0.985, 1.01])


def misaligned(degrees, shape="triangular"):
    """Correction for axes ``degrees`` off orthogonal: in the Tedaldi/imu_tk frame (body x = sensor x, body
    y in the sensor x–y plane: the inverse of the lower-triangular matrix of the sensing axes), or the older
    symmetric shape."""
    s = np.sin(np.radians(degrees))
    if shape == "symmetric":
        return np.array([[1, s, -s], [s, 1, s], [-s, s, 1]]) / 2 + np.eye(3) / 2
    axes = np.array([[1, 0, 0], [s, np.sqrt(1 - s * s), 0], [-s, s, np.sqrt(1 - 2 * s * s)]])
    return np.linalg.inv(axes)


def truth(misalignment_deg=0.0, shape="triangular"):
    return AccelCalibration(OFFSET, misaligned(misalignment_deg, shape) @ SCALE)


def tilt(up, degrees, rng):
    """``up`` tilted by exactly ``degrees`` about a random axis perpendicular to it."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    axis = np.cross(up, rng.normal(size=3))
    return Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).apply(up)


def pose_recording(ups, cal, hold=2.0, move=1.0, noise=0.01, gyro_bias=(0.01, -0.02, 0.005), seed=0,
                   with_gyro=True):
    """Still poses (true specific force g·up in the body frame) joined by 1 s of hand motion."""
    rng = np.random.default_rng(seed)
    chunks_f, chunks_w = [], []
    for k, up in enumerate(ups):
        up = np.asarray(up, float) / np.linalg.norm(up)
        n = int(hold * RATE)
        chunks_f.append(np.tile(G * up, (n, 1)))
        chunks_w.append(np.zeros((n, 3)))
        if k + 1 < len(ups):
            m = int(move * RATE)
            nxt = np.asarray(ups[k + 1], float) / np.linalg.norm(ups[k + 1])
            s = np.linspace(0, 1, m)[:, None]
            path = (1 - s) * up + s * nxt + 0.3 * np.sin(np.pi * s) * rng.normal(size=3)
            chunks_f.append(G * path / np.linalg.norm(path, axis=1)[:, None] + rng.normal(0, 0.5, (m, 3)))
            chunks_w.append(rng.normal(0, 1.0, (m, 3)))
    force = np.vstack(chunks_f)
    raw = np.linalg.solve(cal.matrix, force.T).T + cal.offset + rng.normal(0, noise, force.shape)
    gyr = np.vstack(chunks_w) + gyro_bias + rng.normal(0, 0.002, force.shape)
    if not with_gyro:
        gyr[:] = np.nan
    time = np.arange(len(raw)) / RATE
    return Recording(time, raw, gyr)


def random_faces(error_deg, seed):
    rng = np.random.default_rng(seed)
    return [tilt(up, error_deg, rng) for up in FACES.values()]


def extras():
    """Twelve tilted extras: the edges of a cube (45° between two faces)."""
    out = []
    for i in range(3):
        for j in range(i + 1, 3):
            for si in (1, -1):
                for sj in (1, -1):
                    v = np.zeros(3)
                    v[i], v[j] = si, sj
                    out.append(v)
    return out


def max_tilt_error(cal, truth_cal):
    return accel.tilt_errors_deg(cal, truth_cal, Rotation.random(2000, random_state=0)).max()


def test_stillness_finds_each_pose():
    rec = pose_recording(list(FACES.values()), truth())
    segments = stillness.still_segments(rec.time, rec.acc, rec.gyr)
    assert len(segments) == 6
    assert [stillness.face_of(s.acc_mean)[0] for s in segments] == list(FACES)
    for k, s in enumerate(segments):   # inside the 2 s hold, at most the window trimmed off
        assert 3.0 * k - 0.01 <= s.t0 < 3.0 * k + 0.3 and 3.0 * k + 1.7 < s.t1 <= 3.0 * k + 2.0


def test_six_pose_exact_on_perfect_faces():
    cal_true = truth()
    fit = accel.calibrate(pose_recording(list(FACES.values()), cal_true, noise=0.0))
    cal = fit.calibration
    assert np.allclose(cal.offset, OFFSET, atol=1e-9)
    assert np.allclose(cal.matrix, cal_true.matrix, atol=1e-9)
    assert fit.verdict.level == "good" and cal.quality["poses"] == 6


def test_six_pose_target_with_misalignment_and_faces_off():
    # symmetric: each axis ≈ 0.7° off; a triangular 1° skew puts one axis 1.4° off, beyond any diagonal model
    cal_true = truth(1.0, "symmetric")
    fit = accel.calibrate(pose_recording(random_faces(2.0, 1), cal_true, seed=1))
    assert max_tilt_error(fit.calibration, cal_true) <= 1.0
    assert fit.calibration.method == "six-pose"


def eighteen_poses(cal_true, seed=2):
    ups = random_faces(2.0, seed) + [tilt(e, 2.0, np.random.default_rng(k)) for k, e in enumerate(extras())]
    return pose_recording(ups, cal_true, seed=seed)


def test_multi_pose_removes_misalignment_in_the_imu_tk_frame():
    cal_true = truth(1.0)
    rec = eighteen_poses(cal_true)
    fit = accel.calibrate(rec, method="multi-pose")
    assert fit.calibration.quality["poses"] == 18
    assert np.all(np.triu(fit.calibration.matrix, 1) == 0)           # lower triangular, as documented
    assert max_tilt_error(fit.calibration, cal_true) <= 0.05
    assert np.allclose(fit.calibration.matrix, cal_true.matrix, atol=2e-3)
    six = accel.calibrate(rec, method="six-pose")
    assert max_tilt_error(six.calibration, cal_true) > 3 * max_tilt_error(fit.calibration, cal_true)
    # the symmetric shape fits |g| as well but puts the body frame elsewhere: ≈ 1° off this truth
    symmetric = accel.calibrate(rec, method="multi-pose-symmetric")
    assert symmetric.calibration.quality["residual_rms"] < 2 * fit.calibration.quality["residual_rms"]
    assert max_tilt_error(symmetric.calibration, cal_true) > 0.3


def test_multi_pose_symmetric_recovers_a_symmetric_matrix():
    cal_true = truth(1.0, "symmetric")
    fit = accel.calibrate(eighteen_poses(cal_true, seed=3), method="multi-pose-symmetric")
    assert fit.calibration.method == "multi-pose-symmetric"
    assert np.allclose(fit.calibration.matrix, fit.calibration.matrix.T)
    assert max_tilt_error(fit.calibration, cal_true) <= 0.05


def test_only_four_faces_is_refused_naming_the_missing_ones():
    rec = pose_recording([FACES[f] for f in ("+X", "-X", "+Y", "+Z")], truth())
    with pytest.raises(ImutoolError, match=r"found 4 of the six faces.*missing -Y, -Z"):
        accel.calibrate(rec)


def test_multi_pose_needs_distinct_poses():
    ups = list(FACES.values()) + [tilt(FACES["+Z"], 3.0, np.random.default_rng(k)) for k in range(4)]
    with pytest.raises(ImutoolError, match="6 distinct still poses"):
        accel.calibrate(pose_recording(ups, truth()), method="multi-pose")


def test_no_still_segment_is_refused():
    rng = np.random.default_rng(3)
    n = 1000
    rec = Recording(np.arange(n) / RATE, rng.normal(0, 3, (n, 3)) + [0, 0, G], rng.normal(0, 1, (n, 3)))
    with pytest.raises(ImutoolError, match="no still segments"):
        accel.calibrate(rec)


def test_clipped_pose_is_refused():
    rec = pose_recording(list(FACES.values()), truth())
    acc = rec.acc.copy()
    acc[:, 2] = np.minimum(acc[:, 2], 9.0)   # the +Z face clips at 9 m/s²
    with pytest.raises(ImutoolError, match="accelerometer z is saturated"):
        accel.calibrate(Recording(rec.time, acc, rec.gyr))


def test_works_without_gyroscope():
    cal_true = truth()
    fit = accel.calibrate(pose_recording(list(FACES.values()), cal_true, with_gyro=False))
    assert max_tilt_error(fit.calibration, cal_true) < 0.2


def test_gyro_bias_from_a_still_period():
    bias = np.array([0.011, -0.023, 0.004])
    rec = pose_recording([FACES["+Z"]], truth(), hold=10.0, gyro_bias=bias)
    fit = gyro.calibrate(rec)
    assert np.allclose(fit.calibration.offset, bias, atol=3 * 0.002 / np.sqrt(900))
    assert np.allclose(fit.calibration.quality["noise_std"], 0.002, rtol=0.15)
    assert fit.verdict.level == "good"


def test_gyro_refuses_when_the_device_moved():
    rec = pose_recording(list(FACES.values()), truth(), hold=1.5)
    with pytest.raises(ImutoolError, match="the device moved: the longest still period is 1.[0-9] s"):
        gyro.calibrate(rec)


def test_gyro_refuses_a_slow_turn_seen_by_the_magnetometer():
    rec = pose_recording([FACES["+Z"]], truth(), hold=10.0)
    angle = np.radians(1.0) * rec.time            # 1 °/s about z: the gyro alone sees a constant
    mag = np.column_stack([30 * np.cos(angle), -30 * np.sin(angle), np.full_like(angle, 40.0)])
    turning = Recording(rec.time, rec.acc, rec.gyr, mag, rec.time)
    with pytest.raises(ImutoolError, match="turned slowly"):
        gyro.calibrate(turning)


def test_simulated_triangular_misalignment_is_the_documented_frame():
    """Body x = the accelerometer x axis, body y in its x–y plane, each pair of axes θ off orthogonal."""
    errors = SensorErrors(acc_scale=(1.03, 0.97, 1.02), acc_misalignment_deg=1.0)
    axes = errors.acc_matrix / np.linalg.norm(errors.acc_matrix, axis=1, keepdims=True)
    assert np.allclose(axes[0], [1, 0, 0]) and axes[1, 2] == 0
    assert np.allclose(np.linalg.norm(errors.acc_matrix, axis=1), [1.03, 0.97, 1.02])
    for i, j in ((0, 1), (0, 2)):
        assert np.degrees(np.arcsin(abs(axes[i] @ axes[j]))) == pytest.approx(1.0, abs=1e-9)
    assert np.degrees(np.arcsin(abs(axes[1] @ axes[2]))) == pytest.approx(1.0, abs=0.02)


def test_multi_pose_on_the_simulator_meets_the_target():
    """Issue 12: 1° triangular misalignment, 3 % scale, 18 poses → tilt RMS ≤ 0.05°, max ≤ 0.1°."""
    errors = SensorErrors(acc_misalignment_deg=1.0, acc_scale=(1.03, 0.97, 1.03))
    sim = simulate("six-pose", seed=4, poses=18, pose_error_deg=2.0, errors=errors, mag_rate=0)
    err = accel.tilt_errors_deg(accel.calibrate(sim.recording, method="multi-pose").calibration,
                                sim.calibration.accelerometer, Rotation.random(2000, random_state=0))
    assert np.sqrt(np.mean(err ** 2)) <= 0.05 and err.max() <= 0.1
