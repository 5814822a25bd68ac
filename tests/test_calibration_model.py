import numpy as np
import pytest
import yaml

from imutool import ImutoolError
from imutool.calibration.model import (AccelCalibration, Calibration, GyroCalibration, MagCalibration,
                                       load_calibration, save_calibration)


def mag_cal():
    soft = np.array([[1.1, 0.05, 0.0], [0.05, 0.9, 0.02], [0.0, 0.02, 1.0]])
    return Calibration(magnetometer=MagCalibration(np.array([12.3, -40.1, 8.8]), soft, 48.2, {"samples": 10}))


def test_apply_uses_the_documented_equations(tmp_path):
    from imutool import Recording
    cal = mag_cal()
    cal.accelerometer = AccelCalibration(np.array([0.1, -0.2, 0.3]), np.diag([1.01, 0.99, 1.02]))
    cal.gyroscope = GyroCalibration(np.array([0.01, 0.02, -0.03]))
    raw = Recording(time=[0.0], acc=[[1.0, 2.0, 9.0]], gyr=[[0.1, 0.1, 0.1]], mag=[[30.0, 10.0, -20.0]],
                    mag_time=[0.0])
    out = cal.apply(raw)
    # corrected = matrix @ (raw - offset), written out by hand
    assert np.allclose(out.acc[0], [1.01 * 0.9, 0.99 * 2.2, 1.02 * 8.7])
    assert np.allclose(out.gyr[0], [0.09, 0.08, 0.13])
    diff = np.array([30.0 - 12.3, 10.0 + 40.1, -20.0 - 8.8])
    assert np.allclose(out.mag[0], cal.magnetometer.soft_iron @ diff)
    assert raw.acc[0, 0] == 1.0  # the raw recording is not modified


def test_yaml_round_trip_and_equations_in_file(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(mag_cal(), path)
    text = path.read_text()
    assert "soft_iron @ (raw - hard_iron)" in text
    loaded = load_calibration(path)
    assert np.array_equal(loaded.magnetometer.hard_iron, [12.3, -40.1, 8.8])
    assert loaded.magnetometer.field_strength == 48.2
    assert yaml.safe_load(text)["format"] == "imutool-calibration"


def test_writing_one_section_keeps_the_others(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(mag_cal(), path)
    save_calibration(Calibration(gyroscope=GyroCalibration(np.array([0.1, 0.2, 0.3]))), path)
    both = load_calibration(path)
    assert both.magnetometer is not None and np.allclose(both.gyroscope.offset, [0.1, 0.2, 0.3])


def write(tmp_path, doc):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc) if isinstance(doc, dict) else doc)
    return path


GOOD_MAG = {"hard_iron": [0, 0, 0], "soft_iron": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "field_strength": 50}


@pytest.mark.parametrize("doc, message", [
    ({"format": "imutool-calibration", "version": 2, "magnetometer": GOOD_MAG}, "version 2 is from a newer"),
    ({"format": "other", "version": 1}, "not an imutool calibration"),
    ({"format": "imutool-calibration", "version": 1}, "no accelerometer, gyroscope or magnetometer"),
    ({"format": "imutool-calibration", "version": 1, "magnetometer": dict(GOOD_MAG, hard_iron=[0, 0])},
     r"magnetometer.hard_iron must have shape \(3,\)"),
    ({"format": "imutool-calibration", "version": 1,
      "magnetometer": dict(GOOD_MAG, soft_iron=[[1, 0, 0], [0, -1, 0], [0, 0, 1]])}, "not positive definite"),
    ({"format": "imutool-calibration", "version": 1, "magnetometer": dict(GOOD_MAG, field_strength=0)},
     "field_strength must be a positive"),
    ({"format": "imutool-calibration", "version": 1, "gyroscope": {"offset": [0, ".nan", 0]}}, "must be numbers"),
    ("format: [unclosed", "not valid YAML"),
])
def test_invalid_files_say_what_is_wrong(tmp_path, doc, message):
    with pytest.raises(ImutoolError, match=message):
        load_calibration(write(tmp_path, doc))


def test_invalid_existing_file_is_not_overwritten(tmp_path):
    path = write(tmp_path, "format: [unclosed")
    with pytest.raises(ImutoolError):
        save_calibration(mag_cal(), path)
    assert path.read_text() == "format: [unclosed"
    assert [p.name for p in tmp_path.iterdir()] == ["bad.yaml"]  # no temporary file left behind
