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


# --- several IMUs in bags, ULog and CSV (oracles: rosbags and pyulog reading the same files) ---------------

from conftest import run_imutool  # noqa: E402
from realdata_support import REALDATA, requires_realdata  # noqa: E402

SPARKFUN = REALDATA / "ros1" / "sparkfun_razor.bag"
ROS2_SQLITE = REALDATA / "ros2" / "sparkfun_razor_ros2_sqlite3"
ULOG_INSTANCES = REALDATA / "ulog" / "pyulog_sample_logging_tagged_and_default_params.ulg"
RENAMED = {"/imu/data_raw": ["/left/data_raw", "/right/data_raw"], "/imu/mag": ["/right/mag"]}


def _gyro_by_rosbags(path, topic) -> np.ndarray:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        rows = []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            rows.append([stamp, msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z])
    return np.array(rows)


def _check_two_bag_imus(path):
    rig = load_rig(path)
    assert rig.names == ["left", "right"]
    for name in rig:
        expected = _gyro_by_rosbags(path, f"/{name}/data_raw")
        assert np.allclose(rig[name].time, expected[:, 0], atol=1e-9, rtol=0)
        assert np.array_equal(rig[name].gyr, expected[:, 1:])
    assert rig["right"].has_mag and not rig["left"].has_mag        # the magnetometer of its namespace
    text = run_imutool("info", path, check=True).stdout.decode()
    assert "2 IMUs: left, right" in text


@requires_realdata
def test_ros1_bag_with_two_imu_topics_is_a_rig_of_two(tmp_path):
    from rosbags.rosbag1 import Reader, Writer
    dest = tmp_path / "two.bag"
    with Reader(SPARKFUN) as reader, Writer(dest) as writer:
        targets = {c.id: [writer.add_connection(topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
                          for topic in RENAMED[c.topic]] for c in reader.connections}
        for c, timestamp, raw in reader.messages():
            for conn in targets[c.id]:
                writer.write(conn, timestamp, raw)
    _check_two_bag_imus(dest)
    assert len(load_rig(dest, imu_topic="/right/data_raw")) == 1     # --imu-topic: that one, as before


@requires_realdata
def test_ros2_bag_with_two_imu_topics_is_a_rig_of_two(tmp_path):
    from rosbags.rosbag2 import Reader, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    dest = tmp_path / "bag"
    with Reader(ROS2_SQLITE) as reader, Writer(dest, version=9) as writer:
        targets = {c.id: [writer.add_connection(topic, c.msgtype, typestore=store) for topic in RENAMED[c.topic]]
                   for c in reader.connections}
        for c, timestamp, raw in reader.messages():
            for conn in targets[c.id]:
                writer.write(conn, timestamp, raw)
    _check_two_bag_imus(dest)


@requires_realdata
def test_ulog_instances_are_a_rig_and_agree_with_pyulog(tmp_path):
    from pyulog import ULog
    rig = load_rig(ULOG_INSTANCES)
    assert rig.names == ["sensor_accel:0", "sensor_accel:1", "sensor_accel:2"]
    log = ULog(str(ULOG_INSTANCES), ["sensor_gyro"])
    for data in log.data_list:
        gyro = rig[f"sensor_accel:{data.multi_id}"]
        stamps = data.data.get("timestamp_sample", data.data["timestamp"]) * 1e-6
        assert np.allclose(gyro.time, stamps)
        assert np.allclose(gyro.gyr, np.column_stack([data.data[a] for a in "xyz"]))
    assert rig["sensor_accel:0"].has_mag and not rig["sensor_accel:2"].has_mag
    assert run_imutool("info", ULOG_INSTANCES, check=True).stdout.decode().count("[sensor_accel:") == 3
    out = tmp_path / "ori.csv"
    proc = run_imutool("fuse", ULOG_INSTANCES, "--imus", "sensor_accel:1,sensor_accel:2", "-o", out, check=True)
    assert "sensor_accel:2" in proc.stderr and len(out.read_text().splitlines()) == len(rig["sensor_accel:1"]) + 1
    one = load_rig(ULOG_INSTANCES, imu_topic="sensor_accel:1")
    assert len(one) == 1 and np.array_equal(one[one.reference].gyr, rig["sensor_accel:1"].gyr)


def test_csv_column_groups_are_a_rig(tmp_path):
    sim = simulate_rig("figure8", imus=3, seed=3, duration=5)
    time = sim.rig["imu0"].time             # one time column: every IMU's samples on its rows
    header = ["time"] + [f"{k}{axis}{i}" for i in range(3) for k in "ag" for axis in "xyz"] + ["mx0", "my0", "mz0"]
    columns = [time] + [getattr(sim.rig[f"imu{i}"], kind)[:, axis] for i in range(3) for kind in ("acc", "gyr")
                        for axis in range(3)] + [sim.rig["imu0"].mag[:, axis] for axis in range(3)]
    path = tmp_path / "groups.csv"
    np.savetxt(path, np.column_stack(columns), delimiter=",", header=",".join(header), comments="", fmt="%.17g")
    rig = load_rig(path)
    assert rig.names == ["imu0", "imu1", "imu2"]
    for name in rig:
        assert np.array_equal(rig[name].gyr, sim.rig[name].gyr) and np.array_equal(rig[name].acc, sim.rig[name].acc)
    assert rig["imu0"].has_mag and np.array_equal(rig["imu0"].mag, sim.rig["imu0"].mag)
    assert not rig["imu1"].has_mag
    text = run_imutool("info", path, check=True).stdout.decode()
    assert "3 IMUs: imu0, imu1, imu2" in text
    out = tmp_path / "ori.csv"
    run_imutool("fuse", path, "--imus", "all", "-o", out, check=True)
    assert len(out.read_text().splitlines()) == len(time) + 1


def test_csv_with_one_column_group_or_none_is_one_sensor(tmp_path):
    path = tmp_path / "one.csv"
    path.write_text("time,ax0,ay0,az0,gx0,gy0,gz0,ax1,ay1\n0,0,0,9.8,0,0,0,1,1\n0.01,0,0,9.8,0,0,0,1,1\n")
    assert load_rig(path, columns={"ax": "ax0", "ay": "ay0", "az": "az0", "gx": "gx0", "gy": "gy0",
                                   "gz": "gz0"}).names == ["imu"]
    with pytest.raises(ImutoolError, match="header lacks"):          # not a rig: the CSV reader's own error
        load_rig(path)


def test_mcap_rig_is_read_in_one_pass_and_a_cut_file_topic_by_topic(tmp_path):
    from imutool.formats import mcap
    from imutool.formats.mcap.reader import read_topics
    sim = simulate_rig("walk", imus=3, seed=6, duration=20)
    path = tmp_path / "rig.mcap"
    mcap.write_rig(sim.rig.sensors, path)
    together = read_topics(path, [("/imu2/data_raw", None), ("/imu0/data_raw", "/imu0/mag")])
    assert np.array_equal(together[0].gyr, sim.rig["imu2"].gyr) and not together[0].has_mag
    assert np.allclose(together[1].mag, sim.rig["imu0"].mag, rtol=1e-12, atol=0)      # µT → T → µT
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:int(path.stat().st_size * 0.6)])
    with pytest.warns(UserWarning, match="truncated"):
        rig = load_rig(cut)
    for name in rig:            # every complete chunk of every sensor, nothing else
        n = len(rig[name])
        assert 0.3 * len(sim.rig[name]) < n < len(sim.rig[name])
        assert np.array_equal(rig[name].gyr, sim.rig[name].gyr[:n])
    with pytest.raises(ImutoolError, match="no .*topic '/imu9/data_raw'"):
        read_topics(path, [("/imu9/data_raw", None)])
