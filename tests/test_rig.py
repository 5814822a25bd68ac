"""Several IMUs on one body: the simulator's physics, the Rig data model, reading and listing the sensors.

Oracles: numerical integration of the true rates (scipy rotations) against the closed-form truth, the
reference IMU's rates interpolated to another IMU's sampling instants, the mcap library and pymavlink
reading the same files.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.rig import Rig, load_rig
from imutool.simulate import SensorErrors
from imutool.simulate.rig import parse_fault, simulate_rig

DATAFLASH = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "dataflash" / "pymavlink_test.BIN"


@pytest.fixture(scope="module")
def ideal():
    return simulate_rig("random", imus=3, seed=4, duration=12, errors=SensorErrors.ideal())


def test_each_imu_is_turned_and_offset_by_a_little(ideal):
    angles = np.degrees(Rotation.from_matrix(ideal.rotations).magnitude())
    assert angles[0] == 0 and np.all((angles[1:] >= 1.5) & (angles[1:] <= 3.0))
    assert ideal.offsets[0] == 0 and np.all(np.abs(ideal.offsets[1:]) <= 0.4 / 100)
    for matrix in ideal.rotations:
        assert np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(matrix), 1)


def test_true_gyro_is_the_reference_rate_turned_into_the_sensor_frame(ideal):
    body = CubicSpline(ideal.rig["imu0"].time, ideal.gyr_true[0])
    for i in (1, 2):
        time = ideal.rig[f"imu{i}"].time
        inside = (time + ideal.offsets[i] > 0.05) & (time + ideal.offsets[i] < time[-1] - 0.05)
        expected = body(time[inside] + ideal.offsets[i]) @ ideal.rotations[i]      # R_iᵀ ω, row vectors
        assert np.abs(ideal.gyr_true[i][inside] - expected).max() < 1e-5
        assert np.allclose(ideal.rig[f"imu{i}"].gyr, ideal.gyr_true[i])               # ideal: raw = true


def test_integrating_each_imus_true_gyro_gives_its_own_truth(ideal):
    for i in range(3):
        truth = ideal.sensor_truth(i)
        omega, dt = ideal.gyr_true[i], 1 / 100
        steps = Rotation.from_rotvec((omega[:-1] + omega[1:]) / 2 * dt)     # trapezoid rate, body-frame steps
        q = rotations.to_scipy(truth.quat[:1])
        for step in steps[:600]:
            q = q * step
        error = (rotations.to_scipy(truth.quat[600:601]).inv() * q).magnitude()[0]
        assert np.degrees(error) < 0.05


def test_specific_force_agrees_with_the_reference_through_the_rotation(ideal):
    # gravity dominates: R_i f_i equals the reference's f at the (shifted) sampling instants
    body = CubicSpline(ideal.rig["imu0"].time, ideal.acc_true[0])
    time = ideal.rig["imu1"].time[10:-10]
    rotated = ideal.acc_true[1][10:-10] @ ideal.rotations[1].T
    assert np.abs(rotated - body(time + ideal.offsets[1])).max() < 1e-3


def test_noise_and_biases_are_independent_per_imu():
    sim = simulate_rig("static", imus=3, seed=2, duration=30,
                       errors=SensorErrors.ideal(gyro_noise_density=1e-3, gyro_bias=0.01))
    noise = [sim.rig[f"imu{i}"].gyr - sim.rig[f"imu{i}"].gyr.mean(axis=0) for i in range(3)]
    for a in range(3):
        assert np.allclose(noise[a].std(axis=0), 1e-3 * np.sqrt(100), rtol=0.05)
        for b in range(a):
            assert abs(np.corrcoef(noise[a][:, 0], noise[b][:, 0])[0, 1]) < 0.05
    biases = [cal.gyroscope.offset for cal in sim.calibrations]
    assert len({tuple(np.round(b, 6)) for b in biases}) == 3
    for i in range(3):
        assert np.allclose(sim.rig[f"imu{i}"].gyr.mean(axis=0), biases[i], atol=1e-3)   # 5 σ of a 3000-sample mean


def test_faults_change_only_their_imu_and_window():
    clean = simulate_rig("figure8", imus=3, seed=1, duration=10)
    sim = simulate_rig("figure8", imus=3, seed=1, duration=10, faults=["2:stuck@4:6", "1:clipped=3,0.2@5"])
    time = sim.rig["imu2"].time
    stuck = (time >= 4) & (time < 6)
    for values in (sim.rig["imu2"].gyr[stuck], sim.rig["imu2"].acc[stuck]):
        assert np.ptp(values, axis=0).max() == 0
    assert np.array_equal(sim.rig["imu2"].gyr[~stuck], clean.rig["imu2"].gyr[~stuck])
    assert np.array_equal(sim.rig["imu0"].acc, clean.rig["imu0"].acc)
    late = sim.rig["imu1"].time >= 5
    assert np.abs(sim.rig["imu1"].acc[late]).max() == 3 and np.abs(sim.rig["imu1"].gyr[late]).max() <= 0.2
    assert np.array_equal(sim.faulty[2], stuck)


@pytest.mark.parametrize("text", ["2:melted@3", "x:stuck@1", "1:stuck@5:2", "1:stuck=3@1", "1:biased=1,2,3@1"])
def test_bad_fault_text_is_a_clear_error(text):
    with pytest.raises(ImutoolError, match="--imu-fault"):
        parse_fault(text)


def test_fault_defaults():
    assert parse_fault("1:clipped@2s").values == (8.0, 1.0)
    assert parse_fault("0:biased=0.1@2:3").values == (0.1, 0.5)
    assert parse_fault("0:stuck-z@2").kind == "stuck-z"


def test_rig_selects_sensors_and_names_unknown_ones(ideal):
    rig = ideal.rig
    assert rig.names == ["imu0", "imu1", "imu2"] and rig.reference == "imu0"
    assert rig.select(["imu2", "imu0"]).reference == "imu2"
    assert rig.select("all") is rig
    with pytest.raises(ImutoolError, match="no sensor 'imu7'"):
        rig.select(["imu7"])
    with pytest.raises(ImutoolError):
        Rig({})


def test_mcap_with_one_topic_per_imu_read_back(tmp_path, imutool):
    out, cal = tmp_path / "rig.mcap", tmp_path / "truth.yaml"
    imutool("simulate", "figure8", "--duration", "8", "--imus", "3", "--seed", "5", "-o", out,
            "--truth-calibration", cal, check=True)
    from mcap.reader import make_reader
    with open(out, "rb") as stream:
        summary = make_reader(stream).get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts == {"/imu0/data_raw": 800, "/imu0/mag": 800, "/imu1/data_raw": 800, "/imu2/data_raw": 800}
    rig = load_rig(out)
    sim = simulate_rig("figure8", imus=3, seed=5, duration=8)
    assert rig.names == ["imu0", "imu1", "imu2"]
    for name in rig:
        assert np.allclose(rig[name].gyr, sim.rig[name].gyr) and np.allclose(rig[name].acc, sim.rig[name].acc)
    assert rig["imu0"].has_mag and not rig["imu1"].has_mag
    doc = yaml.safe_load(cal.read_text())
    assert np.allclose(doc["extrinsics"]["imu2"]["rotation"], sim.rotations[2])
    assert np.isclose(doc["extrinsics"]["imu1"]["time_offset"], sim.offsets[1])
    assert set(doc["sensors"]) == {"imu1", "imu2"} and "gyroscope" in doc["sensors"]["imu1"]
    from imutool.calibration.model import load_calibration
    assert np.allclose(load_calibration(cal).gyroscope.offset, sim.calibrations[0].gyroscope.offset)


def test_info_lists_every_imu(tmp_path, imutool):
    out = tmp_path / "rig.mcap"
    imutool("simulate", "static", "--duration", "2", "--imus", "2", "-o", out, check=True)
    text = imutool("info", out, check=True).stdout.decode()
    assert "2 IMUs: imu0, imu1" in text and "[imu1]" in text
    doc = json.loads(imutool("info", out, "--json", check=True).stdout)
    assert set(doc["sensors"]) == {"imu0", "imu1"} and doc["sensors"]["imu1"]["samples"] == 200
    one = imutool("info", out, "--imu-topic", "/imu1/data_raw", "--json", check=True)
    assert "sensors" not in json.loads(one.stdout)


def test_simulate_imus_refuses_csv_and_bad_faults(tmp_path, imutool):
    proc = imutool("simulate", "static", "--imus", "2", "-o", tmp_path / "x.csv")
    assert proc.returncode == 1 and "--imus writes MCAP" in proc.stderr and not (tmp_path / "x.csv").exists()
    proc = imutool("simulate", "static", "--imus", "2", "--imu-fault", "5:stuck@1", "-o", tmp_path / "x.mcap")
    assert proc.returncode == 1 and "no IMU 5" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.skipif(not DATAFLASH.exists(), reason="../shared/realdata not present")
def test_dataflash_imu_and_imu2_as_two_sensors_agree_with_pymavlink():
    from pymavlink import DFReader
    with pytest.warns(UserWarning, match="truncated"):       # the file is cut short (its README)
        rig = load_rig(DATAFLASH)
    assert rig.names == ["IMU", "IMU2"]
    log = DFReader.DFReader_binary(str(DATAFLASH), zero_time_base=False)
    rows = []
    while (message := log.recv_match(type="IMU2")) is not None:
        rows.append([message.TimeUS * 1e-6, message.GyrX, message.GyrY, message.GyrZ, message.AccZ])
    rows = np.array(rows)
    assert np.allclose(rig["IMU2"].time, rows[:, 0]) and np.allclose(rig["IMU2"].gyr, rows[:, 1:4])
    assert np.allclose(rig["IMU2"].acc[:, 2], rows[:, 4])
    assert rig["IMU"].has_mag and not rig["IMU2"].has_mag
