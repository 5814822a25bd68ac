"""PX4 ULog files read by imutool, checked against pyulog's arrays of the same files."""

import io
import json

import numpy as np
import pytest

from imutool import load
from conftest import run_imutool
from realdata_support import REALDATA, one_line_error, requires_realdata

pytestmark = requires_realdata

ULOG = REALDATA / "ulog"
OLD = ULOG / "pyulog_sample.ulg"                                  # old 72-byte sensor_combined with the mag
NEW = ULOG / "pyulog_sample_logging_tagged_and_default_params.ulg"  # sensor_accel/gyro/mag instances
APPENDED = ULOG / "pyulog_sample_appended_multiple.ulg"               # data appended at 3 offsets


def pyulog_topic(path, name, instance=0) -> dict:
    from pyulog import ULog
    return ULog(str(path), [name]).get_dataset(name, instance).data


def xyz(data, prefix=None):
    names = [f"{prefix}[{i}]" for i in range(3)] if prefix else list("xyz")
    return np.column_stack([data[n].astype(np.float64) for n in names])


@pytest.mark.parametrize("path", sorted(ULOG.glob("*.ulg")), ids=lambda p: p.name)
def test_sensor_combined_equals_pyulog(path):
    recording = load(path)
    data = pyulog_topic(path, "sensor_combined")
    np.testing.assert_array_equal(recording.time, data["timestamp"] * 1e-6)
    np.testing.assert_array_equal(recording.acc, xyz(data, "accelerometer_m_s2"))
    np.testing.assert_array_equal(recording.gyr, xyz(data, "gyro_rad"))
    assert recording.meta["format"] == "ulog" and recording.meta["topics"]["imu"] == "sensor_combined"
    # (sensor_accel/sensor_gyro instances make a log a rig, whose info leads with the first: issue 14)
    summary = json.loads(run_imutool("info", path, "--imu-topic", "sensor_combined", "--json", check=True).stdout)
    assert summary["samples"] == len(data["timestamp"])


def test_old_sensor_combined_magnetometer_once_per_magnetometer_sample():
    recording = load(OLD)
    data = pyulog_topic(OLD, "sensor_combined")
    stamp = data["timestamp"].astype(np.int64) + data["magnetometer_timestamp_relative"]
    mag = xyz(data, "magnetometer_ga") * 100
    # every magnetometer sample read is a message's field at that message's magnetometer time
    for time, value in zip(recording.mag_time[::97], recording.mag[::97]):
        rows = np.flatnonzero(stamp == round(time * 1e6))
        assert rows.size and np.array_equal(mag[rows[0]], value)
    distinct = len(set(stamp.tolist()))
    assert len(recording.mag_time) == distinct
    assert np.all(np.diff(recording.mag_time) > 0)
    field = np.linalg.norm(recording.mag, axis=1)
    assert 25 < np.median(field) < 65           # Earth's field in µT: gauss -> µT right


def test_magnetometer_topic_with_the_most_samples_and_instances():
    recording = load(NEW)
    vehicle = pyulog_topic(NEW, "vehicle_magnetometer")        # 159 samples vs sensor_mag's 11
    np.testing.assert_array_equal(recording.mag, xyz(vehicle, "magnetometer_ga") * 100)
    np.testing.assert_array_equal(recording.mag_time, vehicle["timestamp_sample"] * 1e-6)
    raw = load(NEW, mag_topic="sensor_mag:1")
    sensor = pyulog_topic(NEW, "sensor_mag", 1)
    np.testing.assert_array_equal(raw.mag, xyz(sensor) * 100)


def test_imu_instance_choice_uses_that_instance_of_accel_and_gyro():
    recording = load(NEW, imu_topic="sensor_accel:1")
    gyro, accel = pyulog_topic(NEW, "sensor_gyro", 1), pyulog_topic(NEW, "sensor_accel", 1)
    np.testing.assert_array_equal(recording.time, gyro["timestamp_sample"] * 1e-6)
    np.testing.assert_array_equal(recording.gyr, xyz(gyro))
    # the accelerometer, sampled 28 ms after the gyroscope here, is held from its previous sample
    held = [xyz(accel)[np.flatnonzero(accel["timestamp_sample"] <= t)[-1]]
            if (accel["timestamp_sample"] <= t).any() else [np.nan] * 3 for t in gyro["timestamp_sample"]]
    np.testing.assert_array_equal(recording.acc, np.array(held))
    assert recording.meta["topics"]["imu"] == "sensor_accel:1 + sensor_gyro:1"


def test_unknown_topic_or_instance_is_one_line_listing_what_is_there():
    one_line_error(run_imutool("info", NEW, "--imu-topic", "sensor_accel:7"), "sensor_accel:7", "sensor_accel:1")
    one_line_error(run_imutool("info", NEW, "--mag-topic", "gps"), "gps", "sensor_mag")


def test_damaged_ulog_is_one_line(tmp_path):
    broken = tmp_path / "broken.ulg"
    broken.write_bytes(OLD.read_bytes()[:10])
    one_line_error(run_imutool("info", broken), str(broken), "ULog")


def test_cut_ulog_reads_what_is_complete_and_says_so(tmp_path):
    cut = tmp_path / "cut.ulg"
    data = OLD.read_bytes()
    cut.write_bytes(data[:len(data) // 3])
    with pytest.warns(UserWarning, match="ends inside a message") as caught:
        recording = load(cut)
    full = load(OLD)
    assert 0 < len(recording) < len(full)
    np.testing.assert_array_equal(recording.acc, full.acc[:len(recording)])
    end = _warned_byte(caught)
    assert len(data) // 3 - 3 - 65535 <= end < len(data) // 3       # the last (incomplete) message's start
    assert len(caught) == 1


def _warned_byte(caught) -> int:
    """The byte offset a ULog warning names ('... at byte 1,234: ...')."""
    return int(str(caught[0].message).rsplit(" at byte ", 1)[1].split(":")[0].replace(",", ""))


def test_damage_in_the_middle_reads_the_valid_part_with_one_warning(tmp_path):
    """The pattern of benchmarks/fuzz.py's hangs: another log's bytes spliced into the middle. pyulog
    alone resyncs one byte at a time (minutes); the damaged region is cut off before pyulog sees it."""
    data, other = OLD.read_bytes(), NEW.read_bytes()
    middle = len(data) // 2
    damaged = tmp_path / "damaged.ulg"
    damaged.write_bytes(data[:middle] + other[100_000:400_000] + data[middle:])
    with pytest.warns(UserWarning, match="damaged|ends inside") as caught:
        recording = load(damaged)
    assert len(caught) == 1
    end = _warned_byte(caught)
    assert middle - 3 - 65535 <= end <= middle + 300_000
    full = pyulog_topic(OLD, "sensor_combined")
    kept = pyulog_topic(OLD, "sensor_combined")["timestamp"][:len(recording)]
    np.testing.assert_array_equal(recording.time, kept * 1e-6)
    assert len(full["timestamp"]) * 0.4 < len(recording) < len(full["timestamp"])


def test_appended_data_is_followed_and_damage_in_it_keeps_what_is_before(tmp_path):
    """The flag-bits message's appended-data offsets (434369, 451825, 469281 in this file) are where
    the stream goes on; damage at the second one is found there (the walk went through the first) and
    keeps the log up to it, as pyulog reads that prefix."""
    data = APPENDED.read_bytes()
    offsets = [int(o) for o in np.frombuffer(data[16 + 3 + 16:16 + 3 + 40], "<u8")]
    assert offsets == [434369, 451825, 469281]
    damaged = tmp_path / "damaged.ulg"
    damaged.write_bytes(data[:offsets[1]] + b"\xff" * 64 + data[offsets[1] + 64:])
    with pytest.warns(UserWarning, match="damaged") as caught:
        recording = load(damaged)
    assert _warned_byte(caught) == offsets[1]
    from pyulog import ULog
    prefix = ULog(io.BytesIO(data[:offsets[1]]), ["sensor_combined"]).get_dataset("sensor_combined").data
    np.testing.assert_array_equal(recording.time, prefix["timestamp"] * 1e-6)
    # the appended parts hold info messages only: every sample is before them
    assert len(recording) == len(load(APPENDED)) == len(pyulog_topic(APPENDED, "sensor_combined")["timestamp"])


def test_calibrate_mag_on_a_flight_log_gives_a_verdict_or_the_reason():
    """These logs barely rotate: a refusal that says so (the field strength itself is Earth's)."""
    proc = run_imutool("calibrate", "mag", OLD)
    line = one_line_error(proc, "magnetometer")
    assert "rotate" in line


def test_a_format_without_its_topics_fields_is_one_line(tmp_path):
    """A flipped letter in sensor_combined's format definition (fuzz.py, seed 21) renames its gyro field: the
    file stays a valid ULog, but the topic lacks what imutool reads — a one-line error, not a KeyError."""
    renamed = tmp_path / "renamed.ulg"
    renamed.write_bytes(OLD.read_bytes().replace(b"sensor_combined:uint64_t timestamp;float[3] gyro_rad;",
                                                 b"sensor_combined:uint64_t timestamp;float[3] gyro_rax;", 1))
    one_line_error(run_imutool("info", renamed), str(renamed), "sensor_combined", "no field")
