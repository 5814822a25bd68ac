"""Accelerometer + gyroscope from one multi-pose recording (imu_tk): truth from `imutool.simulate`."""

import json

import numpy as np
import pytest

from conftest import run_imutool
from imutool import save
from imutool.calibration import imu
from imutool.calibration.live import ImuGuide
from imutool.calibration.model import Calibration, GyroCalibration, load_calibration
from imutool.simulate import SensorErrors, simulate
from test_calibration_accel import FACES, extras, pose_recording, truth
from test_calibration_live import batches

ERRORS = SensorErrors(acc_misalignment_deg=1.0, acc_scale=(1.03, 0.97, 1.03), gyro_scale=(1.02, 0.98, 1.01),
                      gyro_misalignment_deg=(0.5, -0.3, 0.4, 0.2, -0.6, 0.3))


def gyro_errors(fitted: GyroCalibration, errors: SensorErrors):
    """(scale error %, misalignment °) of ``fitted``: E = matrix · G_true − I (corrected = E·ω + ω)."""
    matrix = np.eye(3) if fitted.matrix is None else fitted.matrix
    e = matrix @ errors.gyro_matrix - np.eye(3)
    return 100 * np.abs(np.diag(e)).max(), np.degrees(np.abs(e - np.diag(np.diag(e))).max())


@pytest.fixture(scope="module")
def twenty():
    return simulate("six-pose", seed=11, poses=20, errors=ERRORS, mag_rate=0)


def test_gyroscope_scale_misalignment_and_bias_meet_the_target(twenty):
    fit = imu.calibrate(twenty.recording)
    scale, misalignment = gyro_errors(fit.gyro.calibration, ERRORS)
    assert scale <= 0.1 and misalignment <= 0.05
    bias = np.degrees(np.abs(fit.gyro.calibration.offset - twenty.calibration.gyroscope.offset).max())
    assert bias <= 0.01
    assert fit.verdict.level == "good" and fit.gyro.calibration.quality["poses"] == 20
    # the bias-only calibration it replaces keeps the whole 2 % scale error
    assert gyro_errors(GyroCalibration(fit.gyro.calibration.offset), ERRORS)[0] > 1.5
    assert np.allclose(fit.accel.calibration.matrix, twenty.calibration.accelerometer.matrix, atol=2e-3)


def test_the_matrix_is_applied_before_fusion(twenty):
    """Calibration.apply (what `fuse -c` uses) turns the raw rate into the true one."""
    fit = imu.calibrate(twenty.recording)
    cal = Calibration(accelerometer=fit.accel.calibration, gyroscope=fit.gyro.calibration)
    corrected = cal.apply(twenty.recording).gyr
    moving = np.abs(twenty.gyr_true).max(axis=1) > 0.5
    error = np.abs(corrected - twenty.gyr_true)[moving]
    offset_only = np.abs(twenty.recording.gyr - fit.gyro.calibration.offset - twenty.gyr_true)[moving]
    assert np.median(error) < 0.2 * np.median(offset_only)


def test_fuse_with_the_gyroscope_matrix_is_closer_to_the_truth(tmp_path):
    import imutool
    from imutool.calibration.model import save_calibration
    from imutool.rotations import to_scipy

    errors = SensorErrors(gyro_scale=(1.04, 0.96, 1.03), gyro_misalignment_deg=1.0)
    sim = simulate("random", seed=3, duration=20, errors=errors, mag_rate=0)   # 6D: heading from the gyro
    full = sim.calibration
    plain = Calibration(accelerometer=full.accelerometer, gyroscope=GyroCalibration(full.gyroscope.offset))
    error = {}
    for name, cal in (("full", full), ("plain", plain)):
        path = tmp_path / f"{name}.yaml"
        save_calibration(cal, path)
        est = to_scipy(imutool.fuse(sim.recording, "ekf", calibration=str(path)).quat)
        true = to_scipy(sim.truth.quat)
        turn = (est[200].inv() * est).inv() * (true[200].inv() * true)   # the rotation since t = 2 s (6D)
        error[name] = np.degrees(np.median(turn.magnitude()))
    assert error["full"] < 0.5 * error["plain"]


def test_cli_calibrate_imu_writes_both_sections(twenty, tmp_path):
    rec = tmp_path / "poses.mcap"
    save(twenty.recording, rec)
    out = tmp_path / "cal.yaml"
    proc = run_imutool("calibrate", "imu", rec, "-o", out, "--json", check=True)
    result = json.loads(proc.stdout)
    assert result["sensor"] == "imu" and result["verdict"] == "good"
    cal = load_calibration(out)
    assert np.all(np.triu(cal.accelerometer.matrix, 1) == 0)
    assert gyro_errors(cal.gyroscope, ERRORS)[0] <= 0.1
    assert "gyroscope: corrected = matrix @ (raw - offset)" in out.read_text()


def test_cli_refuses_too_few_poses(tmp_path):
    rec = tmp_path / "six.csv"
    save(simulate("six-pose", seed=2, mag_rate=0).recording, rec)
    proc = run_imutool("calibrate", "imu", rec, "-o", tmp_path / "cal.yaml")
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1
    assert "6 still poses found, at least 12 are needed" in proc.stderr and not (tmp_path / "cal.yaml").exists()


def test_cli_refuses_a_gyroscope_that_does_not_match_the_rotations(tmp_path):
    """pose_recording's gyroscope reads random noise while the device turns: no matrix explains it."""
    ups = list(FACES.values()) + extras()[:8]
    rec = tmp_path / "noise.csv"
    save(pose_recording(ups, truth(1.0)), rec)
    proc = run_imutool("calibrate", "imu", rec, "-o", tmp_path / "cal.yaml")
    assert proc.returncode == 1 and "disagree with the gravity directions" in proc.stderr
    assert not (tmp_path / "cal.yaml").exists()


def test_live_guide_collects_the_poses_and_keeps_every_sample(twenty):
    guide = ImuGuide(hold=1.5, target=20)
    messages = set()
    for batch in batches(twenty.recording):
        guide.feed(batch)
        messages.add(guide.status_lines()[-1])
        if guide.done:
            break
    assert guide.done and len(guide.poses) == 20
    assert any("rotate to a new face or tilt, then hold still" in m for m in messages)
    recording = guide.recording()
    assert np.array_equal(recording.gyr, twenty.recording.gyr[:len(recording.time)])
    scale, misalignment = gyro_errors(imu.calibrate(recording).gyro.calibration, ERRORS)
    assert scale <= 0.1 and misalignment <= 0.05
