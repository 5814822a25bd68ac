"""Exports checked against each target's own model equation (FIELD-NOTES), a C compiler and a pty."""

import dataclasses
import os
import shutil
import struct
import subprocess
import tty

import numpy as np
import pytest
import yaml

from conftest import run_imutool
from realdata_support import REALDATA, requires_realdata
from imutool.calibration import export
from imutool.calibration.model import (AccelCalibration, Calibration, GyroCalibration, MagCalibration,
                                       load_calibration, save_calibration)
from imutool.simulate import simulate

SOFT = np.array([[1.05, 0.04, -0.03], [0.04, 0.95, 0.02], [-0.03, 0.02, 1.0]])
CAL = Calibration(
    accelerometer=AccelCalibration(np.array([0.12, -0.08, 0.25]), np.diag([1.02, 0.985, 1.01]), "six-pose"),
    gyroscope=GyroCalibration(np.array([0.011, -0.023, 0.004])),
    magnetometer=MagCalibration(np.array([20.0, -30.0, 10.0]), SOFT, 48.5))
RAW_MAG = np.array([[35.0, -12.0, 40.0], [-5.0, 22.0, -31.0]])
RAW_ACC = np.array([[0.3, -9.6, 0.4], [9.9, 0.1, -0.2]])


def params(text, pattern):
    rows = [line.split(",") if "," in line else line.split()[-2:] for line in text.splitlines()
            if line and not line.startswith("#")]
    return {name: float(value) for name, value in rows if name.startswith(pattern)}


def test_crc16_check_value():
    assert export.crc16(b"123456789") == 0x4B37      # the published CRC-16/MODBUS check value


def test_ardupilot_offsets_are_added_in_milligauss():
    p = params(export.ardupilot(CAL), "")
    ofs = np.array([p[f"COMPASS_OFS_{a}"] for a in "XYZ"]) / 10.0   # mGauss → µT
    dia = [p[f"COMPASS_DIA_{a}"] for a in "XYZ"]
    xy, xz, yz = (p[f"COMPASS_ODI_{a}"] for a in "XYZ")
    m = np.array([[dia[0], xy, xz], [xy, dia[1], yz], [xz, yz, dia[2]]])
    assert np.allclose((RAW_MAG + ofs) @ m.T, CAL.magnetometer.apply(RAW_MAG), atol=1e-4)
    acc = (RAW_ACC - [p[f"INS_ACCOFFS_{a}"] for a in "XYZ"]) * [p[f"INS_ACCSCAL_{a}"] for a in "XYZ"]
    assert np.allclose(acc, CAL.accelerometer.apply(RAW_ACC), atol=1e-5)
    assert p["INS_GYROFFS_Y"] == pytest.approx(-0.023)


IDS = {"mag": 396825, "acc": 1310988, "gyro": 1310988}


def test_px4_offsets_are_subtracted_in_gauss():
    p = params(export.px4(CAL, IDS), "CAL_")
    off = np.array([p[f"CAL_MAG0_{a}OFF"] for a in "XYZ"]) * 100.0   # gauss → µT
    d = [p[f"CAL_MAG0_{a}SCALE"] for a in "XYZ"]
    xy, xz, yz = (p[f"CAL_MAG0_{a}ODIAG"] for a in "XYZ")
    m = np.array([[d[0], xy, xz], [xy, d[1], yz], [xz, yz, d[2]]])
    assert np.allclose((RAW_MAG - off) @ m.T, CAL.magnetometer.apply(RAW_MAG), atol=1e-4)
    assert p["CAL_GYRO0_XOFF"] == pytest.approx(0.011)


def test_imu_calib_model():
    doc = yaml.safe_load(export.imu_calib(CAL))
    sm, bias = np.array(doc["SM"]).reshape(3, 3), np.array(doc["bias"])
    assert np.allclose(RAW_ACC @ sm.T - bias, CAL.accelerometer.apply(RAW_ACC))


def test_motioncal_packet_layout_and_crc():
    packet = export.motioncal_packet(CAL)
    assert len(packet) == 68 and packet[:2] == b"\x75\x54"
    assert export.crc16(packet) == 0          # CRC appended little-endian: the whole packet checks to 0
    v = struct.unpack("<16f", packet[2:66])
    assert np.allclose(v[6:9], [20, -30, 10]) and v[9] == pytest.approx(48.5)
    assert np.allclose(v[10:16], [1.05, 0.95, 1.0, 0.04, -0.03, 0.02], atol=1e-7)
    assert np.allclose(v[0:3], CAL.accelerometer.offset, atol=1e-7)
    assert np.allclose(export.parse_motioncal_packet(packet)["mag_softiron"], SOFT, atol=1e-7)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_header_compiles_and_applies(tmp_path):
    (tmp_path / "cal.h").write_text(export.c_header(CAL))
    (tmp_path / "main.c").write_text("""
#include <stdio.h>
#include "cal.h"
int main(void) {
    float raw[3] = {35.0f, -12.0f, 40.0f}, out[3];
    for (int i = 0; i < 3; i++) {
        out[i] = 0;
        for (int j = 0; j < 3; j++) out[i] += IMUTOOL_MAG_SOFT_IRON[i][j] * (raw[j] - IMUTOOL_MAG_HARD_IRON[j]);
    }
    printf("%.5f %.5f %.5f %.3f\\n", out[0], out[1], out[2], IMUTOOL_MAG_FIELD);
    return 0;
}
""")
    subprocess.run(["cc", "-std=c99", "-Wall", "-Werror", "-o", str(tmp_path / "t"), str(tmp_path / "main.c")],
                   check=True)
    values = np.array(subprocess.run([str(tmp_path / "t")], capture_output=True, text=True).stdout.split(), float)
    assert np.allclose(values[:3], CAL.magnetometer.apply(RAW_MAG[:1])[0], atol=1e-4) and values[3] == 48.5


def test_cli_export_file_and_stdout(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(CAL, path)
    out = tmp_path / "cal.bin"
    run_imutool("export", path, "--to", "motioncal", "-o", out, check=True)
    assert out.read_bytes() == export.motioncal_packet(CAL)
    proc = run_imutool("export", path, "--to", "ardupilot", check=True)
    assert b"COMPASS_OFS_X,-200" in proc.stdout


def test_cli_export_to_a_serial_port():
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    try:
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "cal.yaml")
            save_calibration(CAL, path)
            proc = run_imutool("export", path, "--to", "motioncal", "--port", os.ttyname(slave), check=True)
        data = b""
        while len(data) < 68:
            data += os.read(master, 68 - len(data))
        assert data == export.motioncal_packet(CAL) and "68-byte" in proc.stderr
    finally:
        os.close(master)
        os.close(slave)


def test_cli_export_refuses_a_future_version(tmp_path):
    path = tmp_path / "cal.yaml"
    doc = CAL.to_dict()
    doc["version"] = 7
    path.write_text(yaml.safe_dump(doc))
    out = tmp_path / "out.parm"
    proc = run_imutool("export", path, "--to", "px4", "-o", out)
    assert proc.returncode == 1 and not out.exists()
    assert proc.stderr.count("\n") == 1 and "version 7 is from a newer imutool" in proc.stderr


MISALIGNED = Calibration(
    accelerometer=AccelCalibration(np.array([0.12, -0.08, 0.25]),
                                   np.array([[1.02, 0, 0], [-0.017, 0.985, 0], [0.018, -0.017, 1.01]]), "multi-pose"),
    gyroscope=GyroCalibration(np.array([0.011, -0.023, 0.004]), {},
                              np.array([[1.01, 0.002, 0], [-0.001, 0.99, 0.003], [0, 0.001, 1.0]])))


@pytest.mark.parametrize("target, held, lost", [
    ("ardupilot", "INS_ACCSCAL_X,1.02", ["accelerometer cross-axis", "gyroscope scale"]),
    ("px4", "CAL_ACC0_XSCALE 1.02", ["accelerometer cross-axis", "gyroscope scale"]),
    ("imu_calib", "-0.017", ["gyroscope section is not exported"]),
    ("motioncal", None, ["accelerometer matrix is dropped", "gyroscope matrix is dropped"]),
])
def test_cli_export_warns_about_what_the_target_cannot_hold(tmp_path, target, held, lost):
    path = tmp_path / "cal.yaml"
    save_calibration(MISALIGNED, path)
    out = tmp_path / "out"
    ids = ["--device-id", "acc=7", "--device-id", "gyro=8"] if target == "px4" else []
    proc = run_imutool("export", path, "--to", target, "-o", out, *ids, check=True)
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("imutool: warning: ")]
    assert len(warnings) == len(lost)
    for text, line in zip(lost, warnings):
        assert text in line
    if held:
        assert held in out.read_text() and all(f"# note: {w[18:]}" in out.read_text() for w in warnings)


def test_c_header_applies_the_gyroscope_matrix():
    text = export.c_header(MISALIGNED)
    assert "gyr = GYR_MATRIX * (raw - GYR_OFFSET)" in text
    row = text.split("IMUTOOL_GYR_MATRIX[3][3] = {")[1].split("}")[0]
    assert np.allclose([float(v.rstrip("f")) for v in row.strip("{").split(",")], [1.01, 0.002, 0])
    assert export.dropped(MISALIGNED, "c-header") == []


def test_px4_writes_the_device_ids_and_refuses_without_them(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(CAL, path)
    out = tmp_path / "px4.txt"
    proc = run_imutool("export", path, "--to", "px4", "-o", out)
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and not out.exists()
    assert "--device-id" in proc.stderr and "listener sensor_" in proc.stderr and "CAL_" in proc.stderr
    run_imutool("export", path, "--to", "px4", "-o", out, "--device-id", "mag=396825", "--device-id",
                "acc=0x140114", "--device-id", "gyro=1310988", check=True)
    lines = out.read_text().splitlines()
    assert "param set CAL_MAG0_ID 396825" in lines and "param set CAL_ACC0_ID 1310996" in lines
    assert "param set CAL_GYRO0_ID 1310988" in lines
    # the file's sensor.device_ids serve when no --device-id is given (e.g. written from a ULog's metadata)
    save_calibration(Calibration(magnetometer=CAL.magnetometer, sensor={"device_ids": {"mag": 4242}}), path,
                     merge=False)
    assert "param set CAL_MAG0_ID 4242" in run_imutool("export", path, "--to", "px4", check=True).stdout.decode()
    bad = run_imutool("export", path, "--to", "px4", "--device-id", "compass=1")
    assert bad.returncode == 2 and "expected mag=ID" in bad.stderr


def _with_ids(recording, **ids):
    return dataclasses.replace(recording, meta=dict(recording.meta, device_ids=ids))


def test_device_ids_of_the_recording_reach_the_yaml_and_the_px4_export(tmp_path):
    """Readers put the sensors' ids in meta["device_ids"] (wave-3 contract); each calibrate command writes
    the ids of the sensors it calibrated into sensor.device_ids, merging keeps the others', and the PX4
    export then needs no --device-id. Ids are PX4's, as the ULog's sensor_* topics carry them."""
    from imutool.formats import save
    poses, dance = tmp_path / "poses.mcap", tmp_path / "dance.mcap"
    save(_with_ids(simulate("six-pose", seed=1, poses=14, mag_rate=0).recording, acc=1310988, gyro=1310989,
                   mag=7), poses)
    save(_with_ids(simulate("mag-dance", seed=1).recording, mag=396825, acc=5), dance)
    cal = tmp_path / "cal.yaml"
    run_imutool("calibrate", "imu", poses, "-o", cal, check=True)
    assert load_calibration(cal).sensor["device_ids"] == {"acc": 1310988, "gyro": 1310989}   # no mag section
    run_imutool("calibrate", "mag", dance, "-o", cal, check=True)
    assert load_calibration(cal).sensor["device_ids"] == {"acc": 1310988, "gyro": 1310989, "mag": 396825}
    text = run_imutool("export", cal, "--to", "px4", check=True).stdout.decode()
    assert "param set CAL_MAG0_ID 396825" in text and "param set CAL_ACC0_ID 1310988" in text
    assert "param set CAL_GYRO0_ID 1310989" in text


def test_device_ids_only_when_the_recording_knows_them():
    cal = Calibration(magnetometer=CAL.magnetometer)
    assert cal.with_device_ids({}) is cal
    assert cal.with_device_ids({"device_ids": {"acc": 3}}) is cal                  # not a sensor calibrated here
    assert cal.with_device_ids({"device_ids": {"mag": True}}) is cal               # not an id
    assert cal.with_device_ids({"device_ids": {"mag": np.int64(9)}}).sensor == {"device_ids": {"mag": 9}}


@requires_realdata
def test_device_ids_from_real_logs_reach_the_px4_export(tmp_path):
    """Real files: the SITL ULog's gyroscope (pyulog's sensor_gyro[0].device_id is the oracle) and the ArduPlane
    log's compass (pymavlink's COMPASS_DEV_ID parameter); the PX4 export then needs no --device-id."""
    from pymavlink import mavutil
    from pyulog import ULog

    sitl = REALDATA / "ulog" / "pyulog_sample_logging_tagged_and_default_params.ulg"
    gyro_id = int(next(d for d in ULog(str(sitl)).data_list
                       if d.name == "sensor_gyro" and d.multi_id == 0).data["device_id"][0])
    plane = REALDATA / "dataflash" / "flightdata_center_0003.bin"
    log = mavutil.mavlink_connection(str(plane))
    compass_id = None
    while (message := log.recv_match(type="PARM")) is not None:
        if message.Name == "COMPASS_DEV_ID":
            compass_id = int(message.Value)
    log.close()
    cal = tmp_path / "cal.yaml"
    run_imutool("calibrate", "gyro", sitl, "-o", cal, "--force", check=True)
    run_imutool("calibrate", "mag", plane, "-o", cal, "--force", check=True)
    assert load_calibration(cal).sensor["device_ids"] == {"gyro": gyro_id, "mag": compass_id}
    text = run_imutool("export", cal, "--to", "px4", check=True).stdout.decode()
    assert f"param set CAL_MAG0_ID {compass_id}" in text and f"param set CAL_GYRO0_ID {gyro_id}" in text
