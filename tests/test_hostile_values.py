"""Values beyond any sensor's range (issue 10): refused by Recording validation with the sample, its time
and the column named, for every reader, and never a traceback from the fits downstream.

Bounds from data sheets (docs/decisions.md, "Hostile input"): the largest ranges must still pass."""

from pathlib import Path

import numpy as np
import pytest

from imutool.errors import ImutoolError
from imutool.formats import load, mcap
from imutool.recording import Recording

from hostile_support import assert_one_line_error

SAMPLES = Path(__file__).resolve().parents[1] / "sample_data"
G = 9.80665


def _recording(n=20, **override):
    time = np.arange(n) * 0.01
    arrays = {"acc": np.tile([0.0, 0.0, G], (n, 1)), "gyr": np.zeros((n, 3)), "mag": np.tile([20.0, 0, 40], (n, 1))}
    arrays.update(override)
    return Recording(time, arrays["acc"], arrays["gyr"], arrays["mag"], time.copy(), override.get("temperature"))


@pytest.mark.parametrize("name, column, value", [
    ("acc", 2, 1e165), ("acc", 0, -2e5), ("gyr", 1, 1e100), ("gyr", 2, -2e4), ("mag", 0, 1e165),
    ("mag", 2, -2e5)])
def test_value_beyond_any_sensor_names_sample_time_and_column(name, column, value):
    base = _recording()
    array = getattr(base, name).copy()
    array[7, column] = value
    with pytest.raises(ImutoolError) as info:
        _recording(**{name: array})
    message = str(info.value)
    assert f"Recording.{name}: value {value:.6g} at sample 7 column {name[0]}{'xyz'[column]} (t = 0.07 s)" \
        in message, message


def test_temperature_beyond_any_die_is_refused():
    temperature = np.full(20, 25.0)
    temperature[3] = 5000.0
    with pytest.raises(ImutoolError, match=r"Recording.temperature: value 5000 at sample 3 \(t = 0.03 s\)"):
        _recording(temperature=temperature)


def test_infinity_keeps_its_own_message():
    gyr = np.zeros((20, 3))
    gyr[4, 1] = -np.inf
    with pytest.raises(ImutoolError, match=r"infinite value at sample 4 column gy .*use NaN"):
        _recording(gyr=gyr)


def test_the_largest_real_ranges_pass():
    """Data-sheet extremes: ±2000 g shock accelerometers (e.g. for crash tests), ±4000 °/s gyroscopes,
    raw int16 counts of a QMC5883L/HMC5883L read as µT, and a deg/s log of 2000 °/s read as rad/s."""
    n = 20
    acc = np.tile([0.0, 0.0, 2000 * G], (n, 1))
    gyr = np.tile([np.radians(4000), -2000.0, 0.0], (n, 1))
    mag = np.tile([32768.0, -32768.0, 0.0], (n, 1))
    nan = np.full((n, 3), np.nan)
    assert len(_recording(acc=acc, gyr=gyr, mag=mag)) == n
    assert len(_recording(acc=nan, gyr=nan, mag=nan)) == n    # missing samples are not out of range


@pytest.mark.parametrize("value", [1e165, 1e100])
def test_calibrate_mag_with_a_corrupt_csv_value_is_one_line(imutool, tmp_path, value):
    good = tmp_path / "good.csv"
    imutool("convert", SAMPLES / "mag-dance.mcap", good, check=True)
    lines = good.read_text().splitlines()
    header = lines[0].split(",")
    with_mag = [i for i, line in enumerate(lines[1:], 1) if line.split(",")[header.index("mx")]]
    fields = lines[with_mag[10]].split(",")
    fields[header.index("my")] = repr(value)          # the 11th magnetometer sample
    lines[with_mag[10]] = ",".join(fields)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    assert_one_line_error(imutool("calibrate", "mag", bad, "-o", tmp_path / "cal.yaml"),
                          str(bad), "Recording.mag", "sample 10 column my")
    assert not (tmp_path / "cal.yaml").exists()


@pytest.mark.parametrize("value", [1e165, 1e100])
def test_calibrate_mag_with_a_corrupt_mcap_value_is_one_line(imutool, tmp_path, value):
    """The corrupt value is put into a validated Recording's array after construction, so the real MCAP
    writer stores it (as tesla) and the reader meets it."""
    rec = load(SAMPLES / "mag-dance.mcap")
    rec.mag[10, 1] = value
    bad = tmp_path / "bad.mcap"
    mcap.write(rec, bad)
    assert_one_line_error(imutool("calibrate", "mag", bad, "-o", tmp_path / "cal.yaml"),
                          str(bad), "Recording.mag", "sample 10 column my")

