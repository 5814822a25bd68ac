"""PX4 ULog files read by imutool, checked against pyulog's arrays of the same files."""

import json
import struct
import warnings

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
    """The first byte offset a ULog warning names ('... at byte 1,234: ...' or '... at byte 1,234 (...')."""
    text = str(caught[0].message).split(" at byte ", 1)[1]
    return int(text.split(":")[0].split(" ")[0].replace(",", ""))


def _skipped(caught) -> int:
    """The bytes a damage warning says were skipped in all."""
    return int(str(caught[0].message).split(" bytes skipped")[0].rsplit(" ", 1)[1].replace(",", ""))


def message_starts(data: bytes) -> list[int]:
    """Where each message of an undamaged ULog begins (the stream after the 16-byte header, each message a
    uint16 payload size, a type byte and the payload; appended data not followed)."""
    starts, pos = [], 16
    while pos + 3 <= len(data):
        starts.append(pos)
        pos += 3 + int.from_bytes(data[pos:pos + 2], "little")
    return starts


def assert_equals_pyulog(recording, path):
    data = pyulog_topic(path, "sensor_combined")
    np.testing.assert_array_equal(recording.time, data["timestamp"] * 1e-6)
    np.testing.assert_array_equal(recording.acc, xyz(data, "accelerometer_m_s2"))
    np.testing.assert_array_equal(recording.gyr, xyz(data, "gyro_rad"))


@pytest.mark.parametrize("path", sorted(ULOG.glob("*.ulg")), ids=lambda p: p.name)
def test_every_field_of_the_topics_read_equals_pyulog(path):
    """imutool's own decoder against pyulog on every field of every IMU/magnetometer topic and instance,
    the info messages and the parameters."""
    from pyulog import ULog

    from imutool.formats import ulog
    names = sorted(set(ulog.IMU_TOPICS + ulog.MAG_TOPICS))
    log, reference = ulog.parse(path.read_bytes(), names), ULog(str(path), names)
    expected = {(d.name, d.multi_id): d.data for d in reference.data_list}
    assert set(log.topics) == set(expected)
    for key, array in log.topics.items():
        assert set(array.dtype.names) == set(expected[key])
        for name in array.dtype.names:
            np.testing.assert_array_equal(array[name], expected[key][name], err_msg=f"{key} {name}")
    assert log.info == reference.msg_info_dict
    assert log.parameters == reference.initial_parameters
    assert not log.problems and not log.notes


def test_the_walks_offset_arrays_grow(monkeypatch):
    from imutool.formats import ulog
    monkeypatch.setattr(ulog, "WALK_CAPACITY", 64)
    assert_equals_pyulog(load(OLD), OLD)


def test_device_ids_are_pyulogs_device_id_fields_or_calibration_parameters():
    from pyulog import ULog
    old = ULog(str(OLD), []).initial_parameters
    assert load(OLD).meta["device_ids"] == {"acc": old["CAL_ACC0_ID"], "gyro": old["CAL_GYRO0_ID"],
                                           "mag": old["CAL_MAG0_ID"]}
    new = ULog(str(NEW), []).initial_parameters
    recording = load(NEW)                    # sensor_combined + vehicle_magnetometer (a device_id field)
    assert recording.meta["device_ids"] == {
        "acc": new["CAL_ACC0_ID"], "gyro": new["CAL_GYRO0_ID"],
        "mag": pyulog_topic(NEW, "vehicle_magnetometer")["device_id"][0]}
    chosen = load(NEW, imu_topic="sensor_accel:1", mag_topic="sensor_mag:1").meta["device_ids"]
    assert chosen == {"acc": pyulog_topic(NEW, "sensor_accel", 1)["device_id"][0],
                      "gyro": pyulog_topic(NEW, "sensor_gyro", 1)["device_id"][0],
                      "mag": pyulog_topic(NEW, "sensor_mag", 1)["device_id"][0]}
    assert chosen["mag"] != recording.meta["device_ids"]["mag"] or chosen["acc"] != recording.meta["device_ids"]["acc"]


def test_damage_in_the_middle_is_skipped_to_the_next_valid_message(tmp_path):
    """The pattern of benchmarks/fuzz.py's hangs: another log's bytes spliced into the middle. The damaged
    region is skipped to the next valid message (pyulog alone resyncs one byte at a time): every sample
    of the undamaged file is read, and one warning says where and how much was skipped."""
    data, other = OLD.read_bytes(), NEW.read_bytes()
    middle = len(data) // 2
    damaged = tmp_path / "damaged.ulg"
    damaged.write_bytes(data[:middle] + other[100_000:400_000] + data[middle:])
    with pytest.warns(UserWarning, match="damaged") as caught:
        recording = load(damaged)
    assert len(caught) == 1
    assert middle - 3 - 65535 <= _warned_byte(caught) <= middle + 300_000
    assert 300_000 <= _skipped(caught) <= 300_000 + 65538
    assert_equals_pyulog(recording, OLD)


def test_random_bytes_at_a_message_start_are_skipped_exactly(tmp_path):
    data = OLD.read_bytes()
    at = message_starts(data)[len(message_starts(data)) // 3]
    garbage = np.random.default_rng(7).integers(0, 256, 1000, dtype=np.uint8).tobytes()
    damaged = tmp_path / "damaged.ulg"
    damaged.write_bytes(data[:at] + garbage + data[at:])
    with pytest.warns(UserWarning, match="damaged") as caught:
        recording = load(damaged)
    assert _warned_byte(caught) == at and _skipped(caught) == 1000
    assert_equals_pyulog(recording, OLD)


def test_an_unknown_message_type_is_skipped_by_its_size(tmp_path):
    """The spec lets later writers add message types; a reader skips what it does not know."""
    data = OLD.read_bytes()
    at = message_starts(data)[len(message_starts(data)) // 2]
    unknown = struct.pack("<HB", 12, ord("X")) + bytes(range(12))
    extended = tmp_path / "extended.ulg"
    extended.write_bytes(data[:at] + unknown + data[at:])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        recording = load(extended)
    assert_equals_pyulog(recording, OLD)
    assert any("1 of type 'X'" in note for note in recording.meta["notes"])


def test_damage_at_appended_data_skips_to_the_next_appended_part(tmp_path):
    """The flag-bits message's appended-data offsets (434369, 451825, 469281 in this file) are where
    the stream goes on; damage at the second one is skipped up to the third, and every sample (all
    before the appended parts, which hold info messages) is read."""
    data = APPENDED.read_bytes()
    offsets = [int(o) for o in np.frombuffer(data[16 + 3 + 16:16 + 3 + 40], "<u8")]
    assert offsets == [434369, 451825, 469281]
    damaged = tmp_path / "damaged.ulg"
    damaged.write_bytes(data[:offsets[1]] + b"\xff" * 64 + data[offsets[1] + 64:])
    with pytest.warns(UserWarning, match="damaged") as caught:
        recording = load(damaged)
    assert _warned_byte(caught) == offsets[1]
    assert _skipped(caught) == offsets[2] - offsets[1]
    assert_equals_pyulog(recording, APPENDED)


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
