"""`imutool calibrate` end to end: real CSV files from `imutool.simulate`, the real command in a subprocess."""

import json

import numpy as np
import pytest
import yaml

from conftest import run_imutool
from imutool import save
from imutool.calibration.model import load_calibration, save_calibration
from imutool.recording import Recording
from imutool.simulate import simulate
from test_calibration_accel import FACES, pose_recording, truth


@pytest.fixture(scope="module")
def dance(tmp_path_factory):
    sim = simulate("mag-dance", seed=3, duration=30)
    path = tmp_path_factory.mktemp("rec") / "dance.csv"
    save(sim.recording, path)
    return sim, path


@pytest.fixture(scope="module")
def six(tmp_path_factory):
    sim = simulate("six-pose", seed=4, mag_rate=0)
    path = tmp_path_factory.mktemp("rec") / "six.csv"
    save(sim.recording, path)
    return sim, path


def one_line_error(proc, *words):
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.startswith("imutool: error: ") and proc.stderr.count("\n") == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for word in words:
        assert word in proc.stderr, proc.stderr


def test_mag_writes_and_merges(dance, tmp_path):
    sim, path = dance
    out = tmp_path / "cal.yaml"
    save_calibration(sim.calibration.__class__(accelerometer=sim.calibration.accelerometer), out)
    proc = run_imutool("calibrate", "mag", path, "-o", out, "--json", check=True)
    result = json.loads(proc.stdout)
    assert result["sensor"] == "magnetometer" and result["quality"]["verdict"] == "good"
    cal = load_calibration(out)
    assert cal.accelerometer is not None                      # the other section is kept
    assert np.linalg.norm(cal.magnetometer.hard_iron - sim.calibration.magnetometer.hard_iron) < 0.1
    assert "corrected = soft_iron @ (raw - hard_iron)" in out.read_text()


def test_mag_yaml_on_stdout_and_plot(dance, tmp_path):
    _, path = dance
    png = tmp_path / "mag.png"
    proc = run_imutool("calibrate", "mag", path, "--field-strength", "48", "--plot", png, check=True)
    doc = yaml.safe_load(proc.stdout)
    assert doc["magnetometer"]["field_strength"] == 48.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_accel_six_and_multi_pose(tmp_path):
    sim = simulate("six-pose", seed=5, poses=18, mag_rate=0)
    path = tmp_path / "poses.csv"
    save(sim.recording, path)
    out = tmp_path / "cal.yaml"
    run_imutool("calibrate", "accel", path, "-o", out, "--method", "multi-pose", check=True)
    cal = load_calibration(out).accelerometer
    assert cal.method == "multi-pose" and cal.quality["poses"] == 18
    assert np.allclose(cal.matrix, sim.calibration.accelerometer.matrix, atol=2e-3)
    proc = run_imutool("calibrate", "accel", path, "--json", check=True)
    assert json.loads(proc.stdout)["method"] == "six-pose"


def test_gyro_from_a_still_recording(tmp_path):
    sim = simulate("static", seed=6, duration=10)
    path = tmp_path / "still.csv"
    save(sim.recording, path)
    proc = run_imutool("calibrate", "gyro", path, "--json", check=True)
    offset = np.array(json.loads(proc.stdout)["offset"])
    assert np.allclose(offset, sim.calibration.gyroscope.offset, atol=3e-4)


def test_usage_needs_input_or_port():
    proc = run_imutool("calibrate", "mag")
    assert proc.returncode == 2 and "either a recording INPUT or --port" in proc.stderr


# ---------------------------------------------------------------------------------------------- bad input

def test_no_still_segments(dance, tmp_path):
    out = tmp_path / "cal.yaml"
    one_line_error(run_imutool("calibrate", "accel", dance[1], "-o", out), "no still segments")
    assert not out.exists()


def test_only_four_faces(tmp_path):
    path, out = tmp_path / "four.csv", tmp_path / "cal.yaml"
    save(pose_recording([FACES[f] for f in ("+X", "-X", "+Y", "+Z")], truth()), path)
    one_line_error(run_imutool("calibrate", "accel", path, "-o", out), "found 4 of the six faces", "missing -Y, -Z")
    assert not out.exists()


def test_recording_without_magnetometer(six, tmp_path):
    out = tmp_path / "cal.yaml"
    one_line_error(run_imutool("calibrate", "mag", six[1], "-o", out), "no magnetometer samples")
    assert not out.exists()


def test_nan_samples_are_dropped_with_a_note(tmp_path):
    rec = pose_recording(list(FACES.values()), truth())
    acc = rec.acc.copy()
    acc[250, 0] = np.nan
    path, out = tmp_path / "nan.csv", tmp_path / "cal.yaml"
    save(Recording(rec.time, acc, rec.gyr), path)
    proc = run_imutool("calibrate", "accel", path, "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert f"dropped 1 of {len(rec.time)} accelerometer samples with NaN (t = 2.5 s to 2.5 s)" in proc.stderr
    assert out.exists()


def test_saturated_magnetometer(dance, tmp_path):
    rec = dance[0].recording
    clipped = Recording(rec.time, rec.acc, rec.gyr, np.clip(rec.mag, -60.0, 45.0), rec.mag_time)
    path, out = tmp_path / "clip.csv", tmp_path / "cal.yaml"
    save(clipped, path)
    one_line_error(run_imutool("calibrate", "mag", path, "-o", out), "saturated")
    assert not out.exists()


@pytest.mark.parametrize("field", ["0", "1e6"])
def test_implausible_field_option(dance, tmp_path, field):
    out = tmp_path / "cal.yaml"
    one_line_error(run_imutool("calibrate", "mag", dance[1], "--field-strength", field, "-o", out),
                   "not a plausible magnetic field")
    assert not out.exists()


def test_field_of_a_million_microtesla_in_the_data(dance, tmp_path):
    out = tmp_path / "cal.yaml"
    one_line_error(run_imutool("calibrate", "mag", dance[1], "--mag-unit", "T", "-o", out), "wrong --mag-unit")
    assert not out.exists()


def test_partial_coverage_is_refused_with_a_reason(tmp_path):
    sim = simulate("mag-dance", seed=7, coverage="partial", duration=30)
    path, out = tmp_path / "partial.csv", tmp_path / "cal.yaml"
    save(sim.recording, path)
    # the plain fit (a recording with IMU data would get --gravity: tests/test_calibration_mag_gravity.py)
    one_line_error(run_imutool("calibrate", "mag", path, "-o", out, "--no-gravity"), "rejected", "coverage",
                   "rotate about")
    assert not out.exists()


def test_future_version_file_is_not_overwritten(dance, tmp_path):
    out = tmp_path / "cal.yaml"
    out.write_text("format: imutool-calibration\nversion: 9\ngyroscope: {offset: [0, 0, 0]}\n")
    before = out.read_text()
    one_line_error(run_imutool("calibrate", "mag", dance[1], "-o", out), "version 9 is from a newer imutool")
    assert out.read_text() == before


# ------------------------------------------------------------------------- live, from a fake device on a pty

def live(recording, layout, *args, rate=1000.0):
    """Run `imutool calibrate ... --port` against a fake device streaming ``recording`` 10-20x faster."""
    from imutool.devices.fake import FakeDevice

    with FakeDevice(recording, protocol="csv", layout=layout, rate=rate) as device:
        return run_imutool("calibrate", *args, "--port", device.path, timeout=90)


def test_live_accel_six_pose(tmp_path):
    sim = simulate("six-pose", seed=8, mag_rate=0)
    out = tmp_path / "cal.yaml"
    proc = live(sim.recording, 7, "accel", "-o", out)
    assert proc.returncode == 0, proc.stderr
    cal = load_calibration(out).accelerometer
    assert cal.quality["poses"] == 6
    assert np.allclose(cal.offset, sim.calibration.accelerometer.offset, atol=0.05)


def test_live_gyro(tmp_path):
    sim = simulate("static", seed=9, duration=8)
    proc = live(sim.recording, 7, "gyro", "--duration", "3", "--json")
    assert proc.returncode == 0, proc.stderr
    assert np.allclose(json.loads(proc.stdout)["offset"], sim.calibration.gyroscope.offset, atol=1e-3)


def test_live_mag(tmp_path):
    sim = simulate("mag-dance", seed=10, duration=40)
    proc = live(sim.recording, 10, "mag", "--coverage", "60", "--json", rate=2000.0)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["quality"]["coverage_percent"] >= 55
    assert np.linalg.norm(np.array(result["hard_iron"]) - sim.calibration.magnetometer.hard_iron) < 0.5


def test_gyro_refuses_a_moving_recording(dance, tmp_path):
    out = tmp_path / "cal.yaml"
    one_line_error(run_imutool("calibrate", "gyro", dance[1], "-o", out), "the device moved")
    assert not out.exists()
