"""`imutool calibrate mag|accel --port` end to end: the real command reading a fake device on a real pty."""

import json

import numpy as np

from conftest import run_imutool
from imutool.devices.fake import FakeDevice
from imutool.simulate import simulate


def test_calibrate_mag_live_from_a_pty(tmp_path):
    sim = simulate("mag-dance", duration=40, rate=50, seed=2)
    with FakeDevice(sim.recording, "csv", rate=1000, layout=9) as device:    # 20× faster than life
        proc = run_imutool("calibrate", "mag", "--port", device.path, "-o", tmp_path / "cal.yaml", "--json")
    assert proc.returncode == 0, proc.stderr
    hard = np.array(_find(json.loads(proc.stdout), "hard_iron"))
    np.testing.assert_allclose(hard, sim.calibration.magnetometer.hard_iron, atol=1.5)


def test_calibrate_accel_live_from_a_pty(tmp_path):
    sim = simulate("six-pose", rate=100, seed=1)
    with FakeDevice(sim.recording, "witmotion", rate=600) as device:          # 6× faster than life
        proc = run_imutool("calibrate", "accel", "--port", device.path, "--hold", 0.3,
                           "-o", tmp_path / "cal.yaml", "--json")
    assert proc.returncode == 0, proc.stderr
    offset = np.array(_find(json.loads(proc.stdout), "offset"))
    np.testing.assert_allclose(offset, sim.calibration.accelerometer.offset, atol=0.05)


def _find(obj, key):
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for value in obj.values():
            found = _find(value, key)
            if found is not None:
                return found
    return None
