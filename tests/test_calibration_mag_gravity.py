"""`calibrate mag --gravity`: the earth field fixed in the world frame by the 6D attitude (issue 12 item 4).

Oracles: the simulator's true hard and soft iron and its true earth field; heading errors against the true
yaw with scipy rotations (`mag.heading_errors_deg`); the fit with the simulator's TRUE attitude (the model
itself must then be nearly exact); the real command in a subprocess.
"""

import json

import numpy as np
import pytest
from conftest import run_imutool
from realdata_support import REALDATA, requires_realdata
from scipy.spatial.transform import Rotation

from imutool import rotations
from imutool.calibration import imu, mag, magfit
from imutool.calibration.model import Calibration
from imutool.formats.csv import write as write_csv
from imutool.simulate import SensorErrors, simulate

Z_UP = Rotation.from_rotvec([np.pi, 0.0, 0.0])   # the partial dance is flown z up


def _partial(seed, **errors):
    return simulate("mag-dance", seed=seed, coverage="partial", errors=SensorErrors(mag_noise=0.5, **errors))


def _worst_heading(cal, sim, tilt):
    grid = mag.evaluation_rotations(tilt) * Z_UP
    return np.abs(mag.heading_errors_deg(cal, sim.calibration.magnetometer, sim.earth_field, grid)).max()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_partial_coverage_with_fused_attitude(seed):
    sim = _partial(seed)
    fit = magfit.calibrate_mag_gravity(sim.recording)
    truth = sim.calibration.magnetometer
    assert fit.verdict.accepted, fit.verdict.summary()
    assert np.linalg.norm(fit.calibration.hard_iron - truth.hard_iron) < 2.0          # µT of 29 µT
    assert _worst_heading(fit.calibration, sim, 20) < 2.0
    assert abs(fit.quality["dip_deg"] - 60.0) < 0.5                                   # the simulated dip
    # the horizontal accelerometer offset the fused attitude inherited is fitted (the vertical one also
    # carries the tilt gain of the scale factors, so only x and y are the offset itself)
    assert np.abs(np.array(fit.quality["accelerometer_offset"][:2]) - sim.errors.acc_offset[:2]).max() < 0.06
    # and the gyroscope bias (rad/s, against its mean over the recording: it walks)
    assert np.abs(np.array(fit.quality["gyroscope_bias"]) - sim.gyro_bias.mean(axis=0)).max() < 2e-3


def test_accepted_where_the_plain_fit_refuses_and_the_imu_errors_are_fitted():
    """The plain fit refuses the partial dance; --gravity fits it with the IMU errors the 6D attitude inherits
    (accelerometer offset, gyroscope bias) as parameters: without them the heading is degrees off."""
    sim = _partial(5)
    assert not mag.calibrate_mag(sim.recording.mag).verdict.accepted
    fit = magfit.calibrate_mag_gravity(sim.recording)
    assert fit.verdict.accepted, fit.verdict.summary()
    fixed = magfit.calibrate_mag_gravity(sim.recording, imu_errors=False)
    assert _worst_heading(fit.calibration, sim, 20) < 0.5 * _worst_heading(fixed.calibration, sim, 20)


@pytest.mark.parametrize("seed", [0, 3])
def test_with_the_imu_calibrated_first_the_heading_is_within_half_a_degree(seed):
    """`calibrate imu` on a 20-pose recording of the same sensor, then --gravity with it (the target)."""
    sim = _partial(seed)
    poses = simulate("six-pose", seed=seed + 100, poses=20, errors=sim.errors, mag_rate=0)
    fit = imu.calibrate(poses.recording)
    cal = Calibration(accelerometer=fit.accel.calibration, gyroscope=fit.gyro.calibration)
    result = magfit.calibrate_mag_gravity(sim.recording, calibration=cal)
    assert result.verdict.level == "good", result.verdict.summary()
    assert np.linalg.norm(result.calibration.hard_iron - sim.calibration.magnetometer.hard_iron) < 0.5
    assert _worst_heading(result.calibration, sim, 20) < 0.5


def test_the_model_is_exact_with_the_true_attitude(monkeypatch):
    """With the simulator's attitude (yaw offset and drift left unknown, no IMU errors to fit) only the noise
    remains."""
    sim = _partial(4)
    truth_quat = sim.truth.quat
    monkeypatch.setattr(magfit, "attitude_at", lambda rec, times, algorithm=None:
                        (rotations.to_scipy(truth_quat), np.ones(len(times), bool)))
    fit = magfit.calibrate_mag_gravity(sim.recording, imu_errors=False)
    assert np.abs(fit.calibration.hard_iron - sim.calibration.magnetometer.hard_iron).max() < 0.2
    assert _worst_heading(fit.calibration, sim, 20) < 0.4


def test_too_few_headings_are_refused():
    sim = _partial(1)
    short = sim.recording.slice(0.0, 2.0)          # one turn takes 15–25 s: under 90° of heading
    fit = magfit.calibrate_mag_gravity(short)
    assert not fit.verdict.accepted
    assert "heading turned through only" in fit.verdict.summary()


def test_a_magnetometer_only_recording_has_no_attitude():
    sim = simulate("mag-dance", seed=0, coverage="partial", mag_rate=20)
    rec = sim.recording
    from imutool.recording import Recording
    mag_only = Recording(np.empty(0), np.empty((0, 3)), np.empty((0, 3)), rec.mag, rec.mag_time)
    assert not magfit.has_attitude(mag_only)
    assert magfit.has_attitude(rec)
    assert magfit.is_partial(rec.mag)
    assert not magfit.is_partial(simulate("mag-dance", seed=0).recording.mag)


def test_cli_uses_the_attitude_automatically_for_partial_coverage(tmp_path):
    sim = _partial(2)
    path, out = tmp_path / "vehicle.csv", tmp_path / "cal.yaml"
    write_csv(sim.recording, path)
    proc = run_imutool("calibrate", "mag", path, "-o", out, "--json", check=True)
    result = json.loads(proc.stdout)
    assert result["quality"]["method"] == "gravity"
    truth = sim.calibration.magnetometer.hard_iron
    assert np.linalg.norm(np.array(result["hard_iron"]) - truth) < 2.0
    assert out.exists()
    plain = run_imutool("calibrate", "mag", path, "--no-gravity")
    assert plain.returncode == 1 and "rejected" in plain.stderr and not plain.stdout


def test_cli_gravity_without_imu_is_a_clear_error(tmp_path):
    sim = simulate("mag-dance", seed=0, coverage="partial")
    path = tmp_path / "mag.csv"
    rec = sim.recording
    with open(path, "w") as f:
        f.write("time,mx,my,mz\n")
        for t, m in zip(rec.mag_time, rec.mag):
            f.write(f"{t},{m[0]},{m[1]},{m[2]}\n")
    proc = run_imutool("calibrate", "mag", path, "--gravity")
    assert proc.returncode == 1
    assert "--gravity needs" in proc.stderr and "Traceback" not in proc.stderr


@requires_realdata
def test_real_magnetometer_only_log_does_not_use_the_attitude():
    """ArduPlane center_0003.bin logs MAG only (no IMU messages, see its README): the plain fit runs."""
    path = REALDATA / "dataflash" / "flightdata_center_0003.bin"
    proc = run_imutool("calibrate", "mag", path, "--json", "--force", check=True)
    assert json.loads(proc.stdout)["quality"].get("method") != "gravity"
    forced = run_imutool("calibrate", "mag", path, "--gravity")
    assert forced.returncode == 1 and "--gravity needs" in forced.stderr and "Traceback" not in forced.stderr


@requires_realdata
def test_real_flight_log_without_imu_is_refused_with_the_reason(tmp_path):
    """The flight log of issue 12 (ArduPlane, all headings, level flight, MAG only): the plain fit cannot carry
    a soft iron from 11 % coverage and the attitude method needs the IMU the log lacks: refused, saying both,
    no file written (the issue saw a "good" full soft iron with a field 2.6 µT off the log's own)."""
    path, out = REALDATA / "dataflash" / "flightdata_center_0003.bin", tmp_path / "cal.yaml"
    proc = run_imutool("calibrate", "mag", path, "-o", out)
    assert proc.returncode == 1 and not out.exists() and "Traceback" not in proc.stderr
    assert "coverage 11 %" in proc.stderr and "-Z half is empty" in proc.stderr
    assert "no accelerometer and gyroscope samples" in proc.stderr and "LOG_BITMASK" in proc.stderr


@requires_realdata
def test_real_bag_with_the_magnetometer_in_another_frame_is_refused():
    """sparkfun_razor.bag stamps its Imu with frame '/imu' and its MagneticField with '/magnetometer' (README):
    the magnetometer axes are not the IMU's, so no attitude explains the field, and the fit says so."""
    proc = run_imutool("calibrate", "mag", REALDATA / "ros1" / "sparkfun_razor.bag", "--gravity")
    assert proc.returncode == 1 and not proc.stdout
    assert "the attitude misses the field" in proc.stderr
    assert "beyond any MEMS sensor's" in proc.stderr       # the IMU errors it would take are not physical


def test_the_claimed_heading_uncertainty_matches_the_actual_error():
    """Seed 13 (a dev seed where the covariance that took the rows as independent claimed ±0.064° while the
    heading at the attitudes flown was 0.40° RMS off, hard iron 7σ): the block covariance's claim is within
    a factor 2 of the actual RMS error, from the truth calibration at the simulator's true attitudes."""
    from scipy.spatial.transform import Slerp

    sim = _partial(13)
    fit = magfit.calibrate_mag_gravity(sim.recording)
    time = sim.recording.mag_time
    flown = Slerp(sim.truth.time, rotations.to_scipy(sim.truth.quat))(time[time <= sim.truth.time[-1]])
    actual = np.sqrt(np.mean(mag.heading_errors_deg(fit.calibration, sim.calibration.magnetometer,
                                                    sim.earth_field, flown) ** 2))
    claimed = fit.quality["heading_std_deg"]
    assert 0.5 * claimed < actual < 2 * claimed, (actual, claimed)
    z = (fit.calibration.hard_iron - sim.calibration.magnetometer.hard_iron) / fit.quality["hard_iron_std"]
    assert np.abs(z).max() < 4


def test_an_imu_error_the_data_cannot_see_is_held_by_its_prior(monkeypatch):
    """With the accelerometer z offset's sensitivity removed the data say nothing about it: it stays at 0 with
    its data-sheet σ, and the verdict says the prior holds it."""
    original = magfit.attitude_sensitivity

    def blind(*args, **kwargs):
        phi = original(*args, **kwargs)
        phi[:, :, 2] = 0.0
        return phi

    monkeypatch.setattr(magfit, "attitude_sensitivity", blind)
    fit = magfit.calibrate_mag_gravity(_partial(1).recording)
    assert fit.quality["accelerometer_offset"][2] == pytest.approx(0.0, abs=1e-3)
    assert fit.quality["imu_error_std"][2] == pytest.approx(magfit.IMU_PRIOR[2], rel=0.05)
    assert all(s < 0.5 * p for s, p in zip(np.delete(fit.quality["imu_error_std"], 2),
                                            np.delete(fit.quality["imu_prior_std"], 2)))
    assert "hardly determines the accelerometer z offset" in fit.verdict.summary()
