"""The simulator against independent oracles: numerical integration, scipy rotations, closed-form physics."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imutool.errors import ImutoolError
from imutool.simulate import SCENARIOS, SensorErrors, simulate

NED_TO_ENU = Rotation.from_matrix([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
UP = {"ned": np.array([0.0, 0, -1]), "enu": np.array([0.0, 0, 1])}


def scipy_rot(quat):
    quat = np.asarray(quat, float)
    return Rotation.from_quat(quat[..., [1, 2, 3, 0]])


def angle_between(q1, q2):
    return (scipy_rot(q1).inv() * scipy_rot(q2)).magnitude()


def qmul(p, q):
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)


def integrate_rk4(q0, gyr, dt):
    """Classic RK4 on q̇ = ½ q ⊗ (0, ω) with ω sampled at t, t + dt/2, t + dt (gyr rows 0, 1, 2, 3, 4 …)."""
    def f(q, w):
        return tuple(0.5 * c for c in qmul(q, (0.0, *w)))

    q = tuple(q0)
    out = [q]
    h = 2 * dt
    for k in range(0, len(gyr) - 2, 2):
        w0, w1, w2 = gyr[k], gyr[k + 1], gyr[k + 2]
        k1 = f(q, w0)
        k2 = f(tuple(a + h / 2 * b for a, b in zip(q, k1)), w1)
        k3 = f(tuple(a + h / 2 * b for a, b in zip(q, k2)), w1)
        k4 = f(tuple(a + h * b for a, b in zip(q, k3)), w2)
        q = tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(q, k1, k2, k3, k4))
        norm = np.sqrt(sum(c * c for c in q))
        q = tuple(c / norm for c in q)
        out.append(q)
    return np.array(out)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_integrating_the_true_gyro_reproduces_the_truth(scenario):
    duration = None if scenario == "six-pose" else 12.0
    sim = simulate(scenario, duration=duration, rate=1000.0, errors=SensorErrors.ideal(), seed=3)
    gyr = sim.recording.gyr.tolist()
    integrated = integrate_rk4(sim.truth.quat[0], gyr, 1e-3)
    truth = sim.truth.quat[::2][:len(integrated)]
    assert angle_between(integrated, truth).max() < 1e-6


def test_the_recording_is_the_ideal_sensor_plus_errors_and_the_truth_has_motion():
    sim = simulate("figure8", duration=10, seed=2)
    assert np.abs(sim.gyr_true).max() > 0.3                       # it really moves
    assert np.allclose(sim.recording.gyr - sim.gyro_bias, sim.gyr_true, atol=6 * 1.75e-4 * 10)
    assert np.allclose(sim.gyro_bias[0], sim.errors.gyro_bias)


@pytest.mark.parametrize("frame", ["ned", "enu"])
def test_still_accelerometer_after_true_calibration_reads_gravity_in_the_truth_frame(frame):
    errors = SensorErrors(acc_noise_density=0.0, acc_misalignment_deg=1.0)
    sim = simulate("six-pose", seed=5, frame=frame, errors=errors, poses=8, pose_error_deg=2.0)
    corrected = sim.calibration.accelerometer.apply(sim.recording.acc)
    still = sim.still
    assert still.mean() > 0.5
    expected = scipy_rot(sim.truth.quat[still]).inv().apply(UP[frame]) * 9.80665
    assert np.abs(corrected[still] - expected).max() < 1e-9
    # the raw data is NOT gravity: the errors are there
    assert np.abs(sim.recording.acc[still] - expected).max() > 0.1


def test_still_accelerometer_with_noise_averages_to_gravity():
    sim = simulate("six-pose", seed=6)
    corrected = sim.calibration.accelerometer.apply(sim.recording.acc)
    for pose in sim.poses:
        window = (sim.recording.time >= pose.start) & (sim.recording.time <= pose.end)
        mean = corrected[window].mean(axis=0)
        sigma = 2.5e-3 * np.sqrt(100) / np.sqrt(window.sum())
        assert abs(np.linalg.norm(mean) - 9.80665) < 5 * sigma
        assert np.degrees(np.arccos(np.dot(mean / np.linalg.norm(mean), pose.up))) < 0.05


def test_magnetometer_after_true_calibration_is_the_earth_field_in_the_sensor_frame():
    errors = SensorErrors(mag_noise=0.0)
    sim = simulate("mag-dance", duration=30, seed=7, mag_rate=40, frame="enu", errors=errors)
    rec = sim.recording
    corrected = sim.calibration.magnetometer.apply(rec.mag)
    assert np.allclose(np.linalg.norm(corrected, axis=1), 50.0, atol=1e-9)
    assert sim.calibration.magnetometer.field_strength == 50.0
    inc = np.radians(60.0)
    field_enu = 50.0 * np.array([0.0, np.cos(inc), -np.sin(inc)])     # dip 60° north, no declination
    assert np.allclose(sim.earth_field, field_enu)
    expected = scipy_rot(sim.truth_at(rec.mag_time).quat).inv().apply(field_enu)
    assert np.abs(corrected - expected).max() < 1e-9
    raw_radius = np.linalg.norm(rec.mag - sim.errors.mag_hard_iron, axis=1)
    assert raw_radius.max() - raw_radius.min() > 3.0                   # raw is an ellipsoid, not the sphere


def test_true_soft_iron_is_symmetric_positive_definite_and_the_yaml_validates(tmp_path):
    from imutool.calibration.model import load_calibration, save_calibration

    sim = simulate("static", duration=2)
    soft = sim.calibration.magnetometer.soft_iron
    assert np.allclose(soft, soft.T) and np.linalg.eigvalsh(soft).min() > 0
    path = tmp_path / "truth.yaml"
    save_calibration(sim.calibration, path, merge=False)
    back = load_calibration(path)
    assert np.allclose(back.accelerometer.matrix, sim.calibration.accelerometer.matrix)
    assert np.allclose(back.magnetometer.hard_iron, [12.0, -25.0, 8.0])


def test_misalignment_tilts_each_sensing_axis_by_the_given_angle():
    matrix = SensorErrors(acc_scale=1.0, acc_misalignment_deg=1.0, acc_misalignment_shape="symmetric").acc_matrix
    for axis in range(3):
        row = matrix[axis] / np.linalg.norm(matrix[axis])
        assert np.degrees(np.arccos(row[axis])) == pytest.approx(1.0, abs=1e-3)
    pairs = SensorErrors(acc_scale=1.0, acc_misalignment_deg=(0.0, 0.0, 2.0),
                         acc_misalignment_shape="symmetric").acc_matrix
    assert pairs[1, 2] == pytest.approx(np.sin(np.radians(2.0))) and pairs[0, 1] == 0.0


def test_six_pose_truth_faces_are_the_six_axes_in_a_random_order():
    sim = simulate("six-pose", seed=1, duration=60)
    assert sim.recording.duration == pytest.approx(60, abs=0.02)
    assert sorted(p.face for p in sim.poses) == sorted(["+x", "-x", "+y", "-y", "+z", "-z"])
    for pose in sim.poses:
        assert 1.0 <= pose.end - pose.start
        middle = np.searchsorted(sim.truth.time, (pose.start + pose.end) / 2)
        up = scipy_rot(sim.truth.quat[middle]).inv().apply(UP["ned"])
        axis = {"x": 0, "y": 1, "z": 2}[pose.face[1]]
        assert up[axis] == pytest.approx(1.0 if pose.face[0] == "+" else -1.0, abs=1e-12)
        assert np.allclose(pose.up, up, atol=1e-12)
    assert [p.face for p in simulate("six-pose", seed=2).poses] != [p.face for p in sim.poses]


def test_six_pose_default_holds_and_hand_motion_between_poses():
    sim = simulate("six-pose", seed=4)
    holds = [p.end - p.start for p in sim.poses]
    assert all(2.9 < h < 5.1 for h in holds)
    moving = ~sim.still
    assert np.all(np.linalg.norm(sim.gyr_true[sim.still], axis=1) == 0)
    assert np.allclose(np.linalg.norm(sim.acc_true[sim.still], axis=1), 9.80665, atol=1e-12)
    linear = np.abs(np.linalg.norm(sim.acc_true[moving], axis=1) - 9.80665)
    assert linear.max() > 0.2                                              # the hand also translates


def test_eighteen_poses_with_pose_error():
    sim = simulate("six-pose", seed=8, poses=18, pose_error_deg=2.0)
    assert len(sim.poses) == 18 and sum(p.face == "tilt" for p in sim.poses) == 12
    for pose in sim.poses:
        if pose.face != "tilt":
            axis = np.zeros(3)
            axis["xyz".index(pose.face[1])] = 1.0 if pose.face[0] == "+" else -1.0
            assert np.degrees(np.arccos(np.clip(pose.up @ axis, -1, 1))) == pytest.approx(2.0, abs=1e-6)
    ups = np.array([p.up for p in sim.poses])
    closest = np.sort(np.degrees(np.arccos(np.clip(ups @ ups.T, -1, 1))), axis=1)[:, 1]
    assert closest.min() > 30                                            # spread, no repeated poses


def sphere_coverage(vectors, bands=10, sectors=10):
    """Fraction of equal-area cells (Lambert: uniform in z and in longitude) holding a direction."""
    d = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    band = np.minimum(((d[:, 2] + 1) / 2 * bands).astype(int), bands - 1)
    sector = np.minimum(((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * sectors).astype(int), sectors - 1)
    return len(set(zip(band, sector))) / (bands * sectors)


def test_mag_dance_coverage_full_and_partial():
    for seed in (9, 10):
        full = simulate("mag-dance", seed=seed, mag_rate=50)
        assert sphere_coverage(full.mag_true) >= 0.95
        rotated = Rotation.from_euler("xyz", [30, 50, 70], degrees=True).apply(full.mag_true)
        assert sphere_coverage(rotated) >= 0.95                         # not an artefact of the cell grid
    assert sphere_coverage(simulate("mag-dance", duration=20, seed=9).mag_true) < 0.9             # a 20 s dance is a coarser spiral
    partial = simulate("mag-dance", seed=9, coverage="partial")
    z_sensor_up = scipy_rot(partial.truth.quat).apply([0, 0, 1]) @ UP["ned"]
    assert np.degrees(np.arccos(z_sensor_up)).max() <= 20.0 + 1e-9
    yaw = partial.truth.euler_deg()[:, 2]
    assert np.ptp(np.unwrap(np.radians(yaw))) > 2 * np.pi
    assert sphere_coverage(partial.mag_true) < 0.35


def test_deterministic_per_seed_and_motion_independent_of_errors():
    a = simulate("random", duration=5, seed=11)
    b = simulate("random", duration=5, seed=11)
    c = simulate("random", duration=5, seed=12)
    for name in ("acc", "gyr", "mag", "mag_time", "time"):
        assert np.array_equal(getattr(a.recording, name), getattr(b.recording, name))
    assert not np.allclose(a.recording.acc, c.recording.acc)
    ideal = simulate("random", duration=5, seed=11, errors=SensorErrors.ideal())
    assert np.array_equal(ideal.truth.quat, a.truth.quat)


def test_mag_rate_has_its_own_timestamps():
    sim = simulate("walk", duration=10, rate=200, mag_rate=50)
    rec = sim.recording
    assert len(rec.time) == 2000 and len(rec.mag_time) == 500
    assert np.allclose(np.diff(rec.mag_time), 0.02) and rec.mag_rate == pytest.approx(50)
    assert np.isin(rec.mag_time, rec.time).all()                          # every 4th IMU time, exactly
    odd = simulate("static", duration=2, rate=100, mag_rate=30).recording
    assert len(odd.mag_time) == 60 and not np.isin(odd.mag_time[1:], odd.time).all()
    assert not simulate("static", duration=2, mag_rate=0).recording.has_mag


def test_enu_truth_is_the_ned_truth_in_another_frame():
    ned = simulate("figure8", duration=10, seed=13)
    enu = simulate("figure8", duration=10, seed=13, frame="enu")
    assert angle_between(enu.truth.quat, (NED_TO_ENU * scipy_rot(ned.truth.quat)).as_quat()[:, [3, 0, 1, 2]]
                         ).max() < 1e-12
    assert np.array_equal(ned.recording.acc, enu.recording.acc)            # physics does not change
    assert np.allclose(enu.gravity, [0, 0, -9.80665])
    # flat device, z up, reads +g on z in both frames
    flat = simulate("static", duration=1, errors=SensorErrors.ideal(), frame="enu")
    assert np.allclose(flat.recording.acc, [0, 0, 9.80665])
    assert np.allclose(scipy_rot(flat.truth.quat).apply([0, 0, 1]), UP["enu"])


def test_noise_densities_and_bias_random_walk():
    errors = SensorErrors(gyro_bias_walk=0.0)
    sim = simulate("static", duration=60, rate=200, errors=errors)
    acc_std = sim.recording.acc.std(axis=0)
    assert np.allclose(acc_std, 2.5e-3 * np.sqrt(200), rtol=0.05)
    gyr_std = sim.recording.gyr.std(axis=0)
    assert np.allclose(gyr_std, 1.75e-4 * np.sqrt(200), rtol=0.05)
    assert np.allclose(sim.recording.gyr.mean(axis=0), sim.calibration.gyroscope.offset, atol=5e-5)
    walk = SensorErrors.ideal(gyro_bias_walk=1e-3)
    finals = np.array([simulate("static", duration=100, rate=50, seed=s, errors=walk).gyro_bias[-1]
                       for s in range(20)])
    assert np.std(finals) == pytest.approx(1e-3 * np.sqrt(100), rel=0.3)   # σ √t


def test_mag_outliers_and_disturbances():
    errors = SensorErrors(mag_outliers=0.05, mag_noise=0.5, mag_disturbances=[(10, 12, (0, 30, 0))])
    sim = simulate("mag-dance", duration=20, seed=14, errors=errors)
    rec = sim.recording
    assert sim.mag_outlier.sum() == round(0.05 * len(rec.mag))
    residual = np.linalg.norm(sim.calibration.magnetometer.apply(rec.mag) - sim.mag_true, axis=1)
    assert residual[sim.mag_outlier].min() > 15 and residual[~sim.mag_outlier].max() < 4
    assert sim.mag_disturbed.sum() == 200
    field = np.linalg.norm(sim.mag_true, axis=1)
    assert np.allclose(field[~sim.mag_disturbed], 50) and not np.allclose(field[sim.mag_disturbed], 50)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_every_scenario_runs_short(scenario):
    duration = 30 if scenario == "six-pose" else 0.5
    sim = simulate(scenario, duration=duration, rate=50, mag_rate=20)
    assert len(sim.recording) == 50 * duration and len(sim.recording.mag) == 20 * duration


def test_gaps_lose_samples_but_the_sensor_goes_on():
    full = simulate("figure8", duration=10, mag_rate=25, seed=15)
    gapped = simulate("figure8", duration=10, mag_rate=25, seed=15, gaps=[(2.0, 3.5), (7, 7.01)])
    keep = ~(((full.recording.time >= 2) & (full.recording.time < 3.5)) | (full.recording.time == 7))
    assert len(gapped.recording) == 1000 - 151 and np.array_equal(gapped.recording.time, full.recording.time[keep])
    assert np.array_equal(gapped.gyro_bias, full.gyro_bias[keep])        # the random walk went on in the gap
    assert np.array_equal(gapped.truth.quat, full.truth.quat[keep])
    assert np.diff(gapped.recording.mag_time).max() == pytest.approx(3.52 - 1.96)
    with pytest.raises(ImutoolError, match="no IMU samples"):
        simulate("static", duration=1, gaps=[(0, 2)])


def test_saturation_clips_raw_samples():
    sim = simulate("walk", duration=10, errors=SensorErrors(acc_range=12.0, gyro_range=1.0))
    assert np.abs(sim.recording.acc).max() == 12.0 and np.abs(sim.acc_true).max() > 12.0
    assert np.abs(sim.recording.gyr).max() == 1.0 and np.abs(sim.gyr_true).max() > 1.0


def test_bad_requests_are_one_line_errors():
    with pytest.raises(ImutoolError, match="unknown scenario 'loop'"):
        simulate("loop")
    with pytest.raises(ImutoolError, match="unknown option 'coverag'"):
        simulate("mag-dance", coverag="full")
    with pytest.raises(ImutoolError, match="too short"):
        simulate("six-pose", duration=10)
    with pytest.raises(ImutoolError, match="coverage"):
        simulate("mag-dance", coverage="half")
    with pytest.raises(ImutoolError, match="rate"):
        simulate("static", rate=0)
    with pytest.raises(ImutoolError, match="symmetric positive definite"):
        SensorErrors(mag_soft_iron=[[1, 0.2, 0], [0, 1, 0], [0, 0, 1]])
    with pytest.raises(ImutoolError, match="frame"):
        simulate("static", frame="nwu")


# ------------------------------------------------------------------ command line


def test_cli_scenario_names_match_the_library():
    from imutool.cli.simulate import SCENARIO_NAMES
    assert tuple(SCENARIO_NAMES) == tuple(SCENARIOS)


def test_cli_help_has_examples(imutool):
    proc = imutool("simulate", "--help", check=True)
    assert b"Examples:" in proc.stdout and b"--truth-calibration" in proc.stdout


def test_cli_writes_recording_truth_and_true_calibration(imutool, tmp_path):
    pytest.importorskip("imutool.formats.csv")
    import imutool as api
    from imutool.calibration.model import load_calibration

    out, truth, cal = tmp_path / "six.csv", tmp_path / "truth.csv", tmp_path / "cal.yaml"
    proc = imutool("simulate", "six-pose", "--duration", 40, "--seed", 1, "--mag-rate", 50,
                   "--acc-misalignment-deg", "1", "--pose-error-deg", 2, "-o", out, "--truth", truth,
                   "--truth-calibration", cal, check=True)
    assert proc.stdout == b""
    import os
    umask = os.umask(0)
    os.umask(umask)
    assert all(os.stat(p).st_mode & 0o777 == 0o666 & ~umask for p in (out, truth, cal))   # not mkstemp's 0600
    expected = simulate("six-pose", duration=40, seed=1, mag_rate=50, errors=SensorErrors(acc_misalignment_deg=1.0),
                        pose_error_deg=2.0)
    rec = api.load(out)
    assert np.allclose(rec.time, expected.recording.time, atol=1e-9)
    assert np.allclose(rec.acc, expected.recording.acc, atol=1e-9)
    assert np.allclose(rec.mag, expected.recording.mag, atol=1e-9)
    assert np.allclose(rec.mag_time, expected.recording.mag_time, atol=1e-9)
    ori = api.load_orientation(truth)
    assert angle_between(ori.quat, expected.truth.quat).max() < 1e-8
    calibration = load_calibration(cal)
    assert np.allclose(calibration.accelerometer.matrix, expected.calibration.accelerometer.matrix)
    assert np.allclose(calibration.gyroscope.offset, expected.calibration.gyroscope.offset)
    assert np.allclose(calibration.magnetometer.soft_iron, expected.calibration.magnetometer.soft_iron)


def test_cli_ideal_plus_one_error_and_json(imutool, tmp_path):
    pytest.importorskip("imutool.formats.csv")
    import json

    import imutool as api

    out = tmp_path / "still.csv"
    proc = imutool("simulate", "static", "--duration", 2, "--ideal", "--gyro-bias", "0.01,0,-0.02", "--mag-rate", 0,
                   "--gap", "0.5:0.6", "-o", out, "--json", check=True)
    summary = json.loads(proc.stdout)
    assert summary["samples"] == 190 and summary["mag_samples"] == 0
    rec = api.load(out)
    assert np.allclose(rec.gyr, [0.01, 0.0, -0.02]) and np.allclose(rec.acc, [0, 0, 9.80665])


def test_cli_bad_requests_fail_cleanly(imutool, tmp_path):
    out = tmp_path / "x.csv"
    proc = imutool("simulate", "six-pose", "--duration", 5, "-o", out)
    assert proc.returncode == 1 and "too short" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and not out.exists()
    proc = imutool("simulate", "static", "-o", tmp_path / "missing" / "x.csv")
    assert proc.returncode == 1 and "directory" in proc.stderr and ".part" not in proc.stderr
    proc = imutool("simulate", "static", "--poses", 8, "-o", out)
    assert proc.returncode == 1 and "unknown option 'poses'" in proc.stderr
    proc = imutool("simulate", "static", "--gyro-bias", "1,2", "-o", out)
    assert proc.returncode == 2 and "expected 1 or 3 numbers" in proc.stderr
    proc = imutool("simulate", "static", "--gap", "3", "-o", out)
    assert proc.returncode == 2 and "START:END" in proc.stderr
    proc = imutool("simulate", "static", "--mag-disturbance", "oops", "-o", out)
    assert proc.returncode == 2 and "START:END" in proc.stderr
    assert not out.exists()


# ------------------------------------------------------------------ sample_data

SAMPLE_DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "sample_data"


def test_sample_data_is_small_and_what_make_sh_says():
    """The committed files match the simulator (re-run sample_data/make.sh after changing it)."""
    import imutool as api
    from imutool.calibration.model import load_calibration

    files = sorted(p for p in SAMPLE_DATA.iterdir() if p.suffix in (".mcap", ".csv", ".yaml"))
    assert len(files) == 12 and all(p.stat().st_size < 2_000_000 for p in files)
    commands = (SAMPLE_DATA / "make.sh").read_text().replace("\\\n    ", "")
    readme = (SAMPLE_DATA / "README.md").read_text().replace("\\\n    ", "")
    for line in commands.splitlines():
        if line.startswith("$IMUTOOL simulate"):
            assert line.replace("$IMUTOOL", "imutool") in readme
    six = api.load(SAMPLE_DATA / "six-pose.mcap")
    expected = simulate("six-pose", seed=1)
    assert np.allclose(six.acc, expected.recording.acc, atol=1e-9)
    assert np.allclose(six.mag, expected.recording.mag, atol=1e-6)
    truth_cal = load_calibration(SAMPLE_DATA / "six-pose-truth.yaml")
    assert np.allclose(truth_cal.gyroscope.offset, expected.calibration.gyroscope.offset)
    figure8 = simulate("figure8", seed=4, duration=30)
    truth = api.load_orientation(SAMPLE_DATA / "figure8-truth.csv")
    assert angle_between(truth.quat, figure8.truth.quat).max() < 1e-8
    assert np.allclose(api.load(SAMPLE_DATA / "figure8.csv").gyr, figure8.recording.gyr, atol=1e-12)


def test_imutool_simulate_is_callable_however_it_was_imported():
    import subprocess
    import sys

    code = ("import imutool.simulate, imutool; from imutool.simulate import SensorErrors; "
            "print(len(imutool.simulate('static', duration=1).recording), len(imutool.simulate.simulate('static', duration=2).recording))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["100", "200"]
    out = subprocess.run([sys.executable, "-c", "import imutool; print(len(imutool.simulate('static', duration=1).recording))"],
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == "100"


def test_any_composition_of_factors_has_the_exact_angular_velocity():
    """Property: random products of the trajectory factors integrate (RK4 on ω) back to themselves."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from imutool.simulate import signals as sg

    def factor(rng, kind):
        if kind == 0:
            return sg.Fixed(rng.normal(size=4))
        if kind == 1:
            return sg.AxisAngle(rng.normal(size=3), sg.Sines(rng.uniform(-3, 3, (2, 1)), rng.uniform(0.1, 1, 2),
                                                             rng.uniform(0, 6, (2, 1))))
        if kind == 2:
            return sg.RotationVector(sg.Sum(sg.Linear(rng.normal(size=3), rng.normal(size=3)),
                                            sg.Sines(rng.uniform(-2, 2, (2, 3)), rng.uniform(0.1, 1, 2),
                                                     rng.uniform(0, 6, (2, 3)))))
        quats = rng.normal(size=(3, 4))
        return sg.Keyframes(quats, [(0.2, 1.0), (1.5, 2.6)])

    @settings(max_examples=12, deadline=None)
    @given(st.integers(0, 2 ** 31), st.lists(st.integers(0, 3), min_size=1, max_size=4))
    def check(seed, kinds):
        rng = np.random.default_rng(seed)
        composed = sg.Compose(*(factor(rng, k) for k in kinds))
        t = np.arange(6001) * 0.5e-3
        quat, omega = composed.evaluate(t)
        integrated = integrate_rk4(quat[0], omega.tolist(), 0.5e-3)
        assert angle_between(integrated, quat[::2]).max() < 1e-6

    check()
