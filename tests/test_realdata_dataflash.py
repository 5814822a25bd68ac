"""ArduPilot DataFlash logs read by imutool, checked against pymavlink's messages of the same files."""

import json
import struct

import numpy as np
import pytest

from imutool import load
from conftest import run_imutool
from realdata_support import REALDATA, one_line_error, requires_realdata

pytestmark = requires_realdata

CUT = REALDATA / "dataflash" / "pymavlink_test.BIN"            # 64 KiB cut, IMU/IMU2, MAG/MAG2/MAG3
MAG_ONLY = REALDATA / "dataflash" / "flightdata_center_0003.bin"   # MAG with instance field I, no IMU


def pymavlink_messages(path, kind: str) -> list:
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (message := log.recv_match(type=kind)) is not None:
        out.append(message.to_dict())
    log.close()
    return out


def columns(messages, *names):
    return np.array([[m[n] for n in names] for m in messages], dtype=np.float64)


@pytest.mark.parametrize("imu, mag", [("IMU", "MAG"), ("IMU2", "MAG3")])
def test_values_equal_pymavlink(imu, mag):
    with pytest.warns(UserWarning, match="truncated"):
        recording = load(CUT, imu_topic=None if imu == "IMU" else imu, mag_topic=None if mag == "MAG" else mag)
    imus, mags = pymavlink_messages(CUT, imu), pymavlink_messages(CUT, mag)
    np.testing.assert_array_equal(recording.time, columns(imus, "TimeUS")[:, 0] * 1e-6)
    np.testing.assert_array_equal(recording.gyr, columns(imus, "GyrX", "GyrY", "GyrZ"))
    np.testing.assert_array_equal(recording.acc, columns(imus, "AccX", "AccY", "AccZ"))
    np.testing.assert_array_equal(recording.temperature, columns(imus, "T")[:, 0])
    np.testing.assert_allclose(recording.mag, columns(mags, "MagX", "MagY", "MagZ") * 0.1, rtol=1e-15)
    assert recording.meta["dataflash"]["mag_offsets_mGauss"] == [mags[-1][k] for k in ("OfsX", "OfsY", "OfsZ")]


def test_instance_syntax_is_the_same_in_old_and_new_logs():
    with pytest.warns(UserWarning):
        a, b = load(CUT, imu_topic="IMU:1"), load(CUT, imu_topic="IMU2")
    np.testing.assert_array_equal(a.acc, b.acc)


def test_cut_log_warns_on_one_line_and_reads():
    proc = run_imutool("info", CUT, "--json", check=True)
    assert json.loads(proc.stdout)["samples"] == 45           # pymavlink's count (README)
    warnings = [line for line in proc.stderr.splitlines() if line]
    assert len(warnings) == 1 and warnings[0].startswith("imutool: warning:") and "truncated" in warnings[0]


def test_mag_only_log_is_a_magnetometer_recording():
    recording = load(MAG_ONLY)
    mags = [m for m in pymavlink_messages(MAG_ONLY, "MAG") if m["I"] == 0]
    assert len(recording) == 0 and len(recording.mag) == len(mags) == 465
    np.testing.assert_array_equal(recording.mag_time, columns(mags, "TimeUS")[:, 0] * 1e-6)
    np.testing.assert_allclose(recording.mag, columns(mags, "MagX", "MagY", "MagZ") * 0.1, rtol=1e-15)
    summary = json.loads(run_imutool("info", MAG_ONLY, "--json", check=True).stdout)
    assert summary["mag_samples"] == 465 and summary["channels"] == ["mag"]


def test_calibrate_mag_on_the_flight_log_states_field_and_verdict():
    proc = run_imutool("calibrate", "mag", MAG_ONLY)
    one_line_error(proc, "coverage")                          # a level flight leaves -Z unseen
    forced = run_imutool("calibrate", "mag", MAG_ONLY, "--force", "--json", check=True)
    result = json.loads(forced.stdout)
    assert 25 < result["field_strength"] < 65
    assert result["quality"]["verdict"]


def dataflash_log(messages) -> bytes:
    """A minimal DataFlash log of (name, format, columns, [rows]) message types, as ArduPilot writes it."""
    out = bytearray()
    head = b"\xa3\x95"
    fmt_row = struct.Struct("<BB4s16s64s")
    types = []
    for number, (name, form, cols, rows) in enumerate([("FMT", "BBnNZ", "Type,Length,Name,Format,Columns", [])]
                                                       + list(messages)):
        kind = 0x80 + number if name == "FMT" else number
        body = struct.Struct("<" + form.replace("n", "4s").replace("N", "16s").replace("Z", "64s")
                             .replace("I", "I").replace("f", "f").replace("h", "h"))
        types.append((kind, body, rows))
        out += head + bytes([0x80]) + fmt_row.pack(kind, 3 + body.size, name.encode(), form.encode(), cols.encode())
    for kind, body, rows in types:
        for row in rows:
            out += head + bytes([kind]) + body.pack(*row)
    return bytes(out)


def test_old_timems_log(tmp_path):
    """A pre-3.3 log: IMU and MAG stamped with TimeMS (ms)."""
    path = tmp_path / "old.bin"
    imu_rows = [(1000 + 20 * k, 0.01 * k, -0.02, 0.03, 0.1, 0.2, -9.8) for k in range(60)]
    mag_rows = [(1000 + 100 * k, 200 + k, -150, 400, -12, 5, 30) for k in range(12)]
    path.write_bytes(dataflash_log([
        ("IMU", "Iffffff", "TimeMS,GyrX,GyrY,GyrZ,AccX,AccY,AccZ", imu_rows),
        ("MAG", "Ihhhhhh", "TimeMS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ", mag_rows)]))
    recording = load(path)
    imus, mags = pymavlink_messages(path, "IMU"), pymavlink_messages(path, "MAG")
    assert len(imus) == 60 and len(mags) == 12
    np.testing.assert_array_equal(recording.time, columns(imus, "TimeMS")[:, 0] * 1e-3)
    np.testing.assert_array_equal(recording.gyr, columns(imus, "GyrX", "GyrY", "GyrZ"))
    np.testing.assert_allclose(recording.mag, columns(mags, "MagX", "MagY", "MagZ") * 0.1, rtol=1e-15)
    assert recording.meta["dataflash"]["mag_offsets_mGauss"] == [-12, 5, 30]


def test_not_a_dataflash_log_is_one_line(tmp_path):
    path = tmp_path / "notes.bin"
    path.write_text("hello\n")
    one_line_error(run_imutool("info", path), str(path), "DataFlash")


def test_a_damaged_fmt_length_is_one_line_not_a_hang(tmp_path):
    """fuzz.py seed 21 input 9910: eight bytes overwritten in a FMT record give a message type a length
    below its 3-byte header, and pymavlink stepped back onto the same message forever."""
    data = bytearray(CUT.read_bytes())
    data[894:902] = b"\x00" * 6 + b"\xf8\x7f"
    damaged = tmp_path / "damaged.BIN"
    damaged.write_bytes(bytes(data))
    one_line_error(run_imutool("info", damaged, timeout=60), str(damaged), "damaged FMT")


def _parameters(path) -> dict:
    """Every PARM message's value, the last one of each name (pymavlink)."""
    return {m["Name"]: m["Value"] for m in pymavlink_messages(path, "PARM")}


def test_device_ids_are_the_ins_and_compass_parameters():
    parameters = _parameters(CUT)
    with pytest.warns(UserWarning, match="truncated"):
        first = load(CUT).meta["device_ids"]
    assert first == {"acc": parameters["INS_ACC_ID"], "gyro": parameters["INS_GYR_ID"],
                     "mag": parameters["COMPASS_DEV_ID"]}
    with pytest.warns(UserWarning, match="truncated"):
        second = load(CUT, imu_topic="IMU2", mag_topic="MAG3").meta["device_ids"]
    assert second == {"acc": parameters["INS_ACC2_ID"], "gyro": parameters["INS_GYR2_ID"],
                      "mag": parameters["COMPASS_DEV_ID3"]}
    # a magnetometer-only log: only the compass read has its id
    assert load(MAG_ONLY).meta["device_ids"] == {"mag": _parameters(MAG_ONLY)["COMPASS_DEV_ID"]}
