"""Hostile calibration YAML (issue 10): size, alias bombs, deep nesting, long strings and wrong types are
refused fast with one line naming the file and the key, through the loader and every command reading one
(fuse -c, export, calibrate -o existing.yaml)."""

import time
from pathlib import Path

import pytest

from imutool.calibration.model import load_calibration
from imutool.errors import ImutoolError

from hostile_support import assert_one_line_error

SAMPLES = Path(__file__).resolve().parents[1] / "sample_data"
GOOD = (SAMPLES / "figure8-calibration.yaml").read_text()

HEAD = "format: imutool-calibration\nversion: 1\n"
GYRO = "gyroscope:\n  offset: [0.01, 0.02, 0.03]\n"
MAG = ("magnetometer:\n  hard_iron: [1, 2, 3]\n  soft_iron: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n"
       "  field_strength: 50\n")
ACC = "accelerometer:\n  offset: [0, 0, 0]\n  matrix: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n"


def alias_bomb(levels=9, width=9) -> str:
    """The 'billion laughs' pattern: each level is a list of `width` aliases of the one before."""
    lines = ['a0: &a0 ["lol"]']
    for i in range(1, levels + 1):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    return HEAD + "\n".join(lines) + "\n" + GYRO + "  quality: {bomb: *a%d}\n" % levels


#: (file text, what the one-line error must name)
HOSTILE = {
    "alias bomb": (alias_bomb(), "aliases"),
    "nested 1000 deep": (HEAD + GYRO + "  quality: {x: " + "[" * 1000 + "]" * 1000 + "}\n", "line 5"),
    "nested 300 deep": (HEAD + GYRO + "  quality: {x: " + "[" * 300 + "]" * 300 + "}\n", "nested more than"),
    "recursive alias": (HEAD + GYRO + "  quality: &q {self: *q}\n", "alias *q"),
    "long string": (HEAD + GYRO + "  quality: {note: " + "x" * 200_000 + "}\n", "longer than"),
    "quality 5": (HEAD + GYRO + "  quality: 5\n", "gyroscope.quality must be a mapping"),
    "sensor abc": (HEAD + "sensor: abc\n" + GYRO, "sensor must be a mapping"),
    "sensor list": (HEAD + "sensor: [1, 2]\n" + GYRO, "sensor must be a mapping"),
    "soft iron 1e308": (HEAD + MAG.replace("[0, 1, 0]", "[1e308, 1e308, 1e308]"), "magnetometer.soft_iron"),
    "soft iron inf": (HEAD + MAG.replace("[0, 1, 0]", "[0, .inf, 0]"), "magnetometer.soft_iron"),
    "offset nan": (HEAD + GYRO.replace("0.02", ".nan"), "gyroscope.offset"),
    "offset huge int": (HEAD + GYRO.replace("0.02", "1" + "0" * 400), "gyroscope.offset"),
    "offset text": (HEAD + GYRO.replace("0.02", "abc"), "gyroscope.offset must be numbers"),
    "offset bool": (HEAD + GYRO.replace("0.02", "true"), "gyroscope.offset must be numbers"),
    "offset 4 values": (HEAD + GYRO.replace("0.03]", "0.03, 0.04]"), "gyroscope.offset must have shape"),
    "offset scalar": (HEAD + "gyroscope:\n  offset: 3\n", "gyroscope.offset must have shape"),
    "offset mapping": (HEAD + "gyroscope:\n  offset: {a: 1}\n", "gyroscope.offset must have shape"),
    "ragged matrix": (HEAD + ACC.replace("[0, 1, 0]", "[0, 1]"), "accelerometer.matrix must have shape"),
    "matrix nested": (HEAD + ACC.replace("[0, 1, 0]", "[[0], 1, 0]"), "accelerometer.matrix must be numbers"),
    "method list": (HEAD + ACC + "  method: [a]\n", "accelerometer.method must be text"),
    "section list": (HEAD + "gyroscope: [1, 2, 3]\n", "gyroscope must be a mapping"),
    "field strength bool": (HEAD + MAG.replace("50", "true"), "magnetometer.field_strength"),
    "field strength text": (HEAD + MAG.replace("50", "strong"), "magnetometer.field_strength"),
    "noise text": (HEAD + GYRO + "noise: loud\n", "noise must be a mapping"),
    "noise rate": (HEAD + GYRO + "noise:\n  sample_rate: fast\n", "noise.sample_rate must be"),
    "noise quality": (HEAD + GYRO + "noise:\n  gyroscope: {quality: 5}\n", "noise.gyroscope.quality must be a mapping"),
    "noise section": (HEAD + GYRO + "noise:\n  gyroscope: [1, 2, 3]\n", "noise.gyroscope must be a mapping"),
    "format list": (HEAD.replace("imutool-calibration", "[" * 10 + "]" * 10) + GYRO, "not an imutool calibration"),
    "binary": ("\x00\x01\x02" * 100, "not valid YAML"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_loader_refuses_with_a_namedassert_one_line_error(tmp_path, name):
    text, fragment = HOSTILE[name]
    path = tmp_path / "cal.yaml"
    path.write_text(text)
    start = time.perf_counter()
    with pytest.raises(ImutoolError) as info:
        load_calibration(path)
    message = str(info.value)
    assert time.perf_counter() - start < 5, "a hostile file must fail fast"
    assert message.startswith(f"{path}: ") and "\n" not in message and len(message) < 300
    assert fragment in message, message


def test_file_over_a_megabyte_is_refused_without_reading_it_all(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text(GOOD + "#" * 2_000_000 + "\n")    # valid YAML (a comment), just too big
    with pytest.raises(ImutoolError, match="larger than 1 MB"):
        load_calibration(path)


def test_the_schema_additions_load(tmp_path):
    path = tmp_path / "cal.yaml"
    path.write_text(HEAD + GYRO + "  matrix: [[1, 0.01, 0], [0, 1, 0], [0, 0, 1]]\n"
                    "noise:\n  gyroscope: {noise_density: [1e-3, 1e-3, 1e-3], random_walk: [0, 0, 0],"
                    " bias_instability: [1e-4, 1e-4, 1e-4], quality: {method: allan}}\n"
                    "  sample_rate: 200.0\n")
    cal = load_calibration(path)
    assert cal.gyroscope.offset.tolist() == [0.01, 0.02, 0.03]     # "1e-3" is text to YAML 1.1: accepted


def test_anchors_within_the_bound_still_load(tmp_path):
    path = tmp_path / "cal.yaml"
    path.write_text(HEAD + "gyroscope:\n  offset: &o [0.01, 0.02, 0.03]\n  quality: {copy: *o}\n")
    assert load_calibration(path).gyroscope.quality["copy"] == [0.01, 0.02, 0.03]


def test_good_file_still_loads():
    cal = load_calibration(SAMPLES / "figure8-calibration.yaml")
    assert cal.magnetometer.field_strength == 50.0


# --- through the command line: fuse -c, export, calibrate -o existing.yaml ----------------------------

CLI_CASES = ["alias bomb", "nested 1000 deep", "quality 5", "sensor abc", "soft iron 1e308"]


@pytest.mark.parametrize("name", CLI_CASES)
def test_commands_reading_a_calibration_fail_in_one_line(imutool, tmp_path, name):
    text, fragment = HOSTILE[name]
    cal = tmp_path / "cal.yaml"
    cal.write_text(text)
    assert_one_line_error(imutool("fuse", SAMPLES / "figure8.mcap", "-c", cal, "-o", tmp_path / "o.csv",
                          timeout=60), str(cal), fragment)
    assert_one_line_error(imutool("export", cal, "--to", "c-header", timeout=60), str(cal), fragment)
    assert_one_line_error(imutool("calibrate", "gyro", SAMPLES / "static.csv", "-o", cal, timeout=60),
                          str(cal), fragment)
    assert cal.read_text() == text                     # the file that did not validate is not overwritten
    assert not (tmp_path / "o.csv").exists()
