"""Partial files: NaN samples dropped before calibration (with a note), magnetometer-only logs without time."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import run_imutool
from imutool import Recording
from imutool.formats import load, save
from imutool.missing import DroppedSamplesWarning, drop_nan

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data"
TRUE_HARD_IRON = [12.0, -25.0, 8.0]   # sample_data/mag-dance-truth.yaml


@pytest.fixture(scope="module")
def dance(tmp_path_factory):
    """The simulated mag dance as CSV with every other magnetometer sample NaN (the phidgets driver's way),
    and the same file with those samples left out by hand."""
    folder = tmp_path_factory.mktemp("partial")
    rec = load(SAMPLE / "mag-dance.mcap")
    holed = rec.mag.copy()
    holed[1::2] = np.nan
    save(Recording(rec.time, rec.acc, rec.gyr, holed, rec.mag_time), folder / "holed.csv")
    save(Recording(rec.time, rec.acc, rec.gyr, rec.mag[::2], rec.mag_time[::2]), folder / "valid.csv")
    return folder, rec


def fit(path, *args):
    proc = run_imutool("calibrate", "mag", path, "--json", *args)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), proc.stderr


def test_calibrate_mag_drops_nan_samples_with_a_note_and_fits_the_rest(dance):
    folder, rec = dance
    holed, note = fit(folder / "holed.csv")
    valid, quiet = fit(folder / "valid.csv")
    n, bad_times = len(rec.mag_time), rec.mag_time[1::2]
    assert f"dropped {n // 2} of {n} magnetometer samples with NaN (t = {bad_times[0]:.6g} s to " \
           f"{bad_times[-1]:.6g} s)" in note
    assert "dropped" not in quiet
    assert holed["hard_iron"] == valid["hard_iron"] and holed["soft_iron"] == valid["soft_iron"]
    np.testing.assert_allclose(holed["hard_iron"], TRUE_HARD_IRON, atol=0.1)   # simulate's truth


def test_info_counts_the_nan_samples(dance):
    folder, rec = dance
    proc = run_imutool("info", folder / "holed.csv", "--json")
    summary = json.loads(proc.stdout)
    assert summary["missing"]["mag"] == len(rec.mag_time) // 2 and summary["mag_samples"] == len(rec.mag_time)


def test_calibrate_mag_needs_no_time_column(dance, tmp_path):
    _, rec = dance
    path = tmp_path / "mag.csv"
    path.write_text("mx,my,mz\n" + "".join(",".join(map(repr, row)) + "\n" for row in rec.mag.tolist()))
    untimed, _ = fit(path)
    timed, _ = fit(path, "--rate", "50")
    np.testing.assert_allclose(untimed["hard_iron"], TRUE_HARD_IRON, atol=0.1)
    assert untimed["hard_iron"] == timed["hard_iron"]


def test_drop_nan_keeps_finite_samples_and_says_how_many_and_when():
    time = np.arange(10) / 10
    acc, gyr = np.ones((10, 3)), np.ones((10, 3))
    acc[[2, 7]] = np.nan
    gyr[4, 1] = np.nan
    rec = Recording(time, acc, gyr, np.ones((4, 3)), np.arange(4.0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kept = drop_nan(rec, ("acc", "gyr"), "x.csv")
    assert (kept.time * 10).round().tolist() == [0, 1, 3, 5, 6, 8, 9] and kept.has_mag
    assert [str(w.message) for w in caught if w.category is DroppedSamplesWarning] == [
        "x.csv: dropped 2 of 10 accelerometer samples with NaN (t = 0.2 s to 0.7 s) before the fit",
        "x.csv: dropped 1 of 10 gyroscope samples with NaN (t = 0.4 s to 0.4 s) before the fit"]
    assert drop_nan(kept, ("acc", "gyr", "mag")) is kept
