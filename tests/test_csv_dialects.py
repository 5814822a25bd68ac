"""CSV dialects read without --columns: real files (values equal to pandas' parse) and synthetic files built
from each dialect's documented header (values equal to the numbers written, converted to SI by hand)."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from conftest import run_imutool
from imutool.errors import ImutoolError
from imutool.formats import ReadOptions
from imutool.formats import csv as csvformat

pd = pytest.importorskip("pandas")

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
XIO = REALDATA / "csv" / "xio_fusion" / "sensor_data.csv"
ROSTOPIC = REALDATA / "csv" / "rostopic_echo_p" / "quadraped_imu_data.csv"
QMC = REALDATA / "mag" / "tomisuarez2" / "noisy_raw_data.csv"
requires_realdata = pytest.mark.skipif(not REALDATA.is_dir(), reason="../shared/realdata not present")

G = 9.80665
DEG = math.pi / 180


def read(path, **options):
    return csvformat.read(str(path), ReadOptions(**options))


def pandas_frame(path, **kwargs):
    """The oracle: pandas' own parse (correctly rounded: pandas >= 3 by default, older with 'round_trip')."""
    if int(pd.__version__.split(".")[0]) < 3:
        kwargs["float_precision"] = "round_trip"
    return pd.read_csv(path, **kwargs)


def info_json(path, *args):
    proc = run_imutool("info", path, "--json", *args)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


# ----------------------------------------------------------------------------------------- real files

@requires_realdata
def test_xio_fusion_file_equals_pandas_in_si_units():
    frame = pandas_frame(XIO)
    rec = read(XIO)
    axes = "XYZ"
    np.testing.assert_array_equal(rec.time, frame["Time (s)"].to_numpy())
    np.testing.assert_array_equal(rec.gyr, frame[[f"Gyroscope {a} (deg/s)" for a in axes]].to_numpy() * DEG)
    np.testing.assert_array_equal(rec.acc, frame[[f"Accelerometer {a} (g)" for a in axes]].to_numpy() * G)
    np.testing.assert_array_equal(rec.mag, frame[[f"Magnetometer {a} (uT)" for a in axes]].to_numpy())
    assert rec.meta["csv"]["dialect"] == "x-io Fusion"
    assert rec.meta["raw_units"] == {"time": "s", "acc": "g", "gyr": "deg/s", "mag": "uT"}


@requires_realdata
def test_rostopic_echo_file_equals_pandas_with_stamps_in_ns():
    frame = pandas_frame(ROSTOPIC)
    rec = read(ROSTOPIC)
    np.testing.assert_array_equal(rec.time, frame["field.header.stamp"].to_numpy() / 1e9)
    np.testing.assert_array_equal(rec.gyr, frame[[f"field.angular_velocity.{a}" for a in "xyz"]].to_numpy())
    np.testing.assert_array_equal(rec.acc, frame[[f"field.linear_acceleration.{a}" for a in "xyz"]].to_numpy())
    assert not rec.has_mag and rec.meta["csv"]["dialect"] == "rostopic echo -p (sensor_msgs/Imu)"


@requires_realdata
def test_raw_magnetometer_log_with_preamble_equals_pandas_and_takes_the_preamble_rate():
    frame = pandas_frame(QMC, skiprows=2)
    rec = read(QMC)
    np.testing.assert_array_equal(rec.mag, frame[["mx", "my", "mz"]].to_numpy(dtype=float))
    np.testing.assert_array_equal(rec.mag_time, np.arange(len(frame)) / 50.0)   # the file's own "Fs,50.00"
    assert len(rec.time) == 0
    summary = info_json(QMC)
    assert summary["mag_samples"] == len(frame) and summary["samples"] == 0
    assert summary["mag_rate"] == pytest.approx(50.0)
    assert summary["mag_duration"] == pytest.approx((len(frame) - 1) / 50)
    assert summary["meta"]["csv"]["preamble_lines"] == 2


@requires_realdata
@pytest.mark.parametrize("path, dialect", [(XIO, "x-io Fusion"), (ROSTOPIC, "rostopic echo -p (sensor_msgs/Imu)"),
                                           (QMC, "imutool")])
def test_every_real_csv_reads_with_info_and_no_options(path, dialect):
    proc = run_imutool("info", path)
    assert proc.returncode == 0, proc.stderr
    assert re.search(rf"^dialect\s+{re.escape(dialect)}$", proc.stdout.decode(), re.M)


# ----------------------------------------------------------------------------------------- synthetic files

RNG = np.random.default_rng(7)
N = 50
VALUES = {key: np.round(RNG.normal(0, 5, (N, 3)), 6) for key in ("acc", "gyr", "mag")}
TIMES = np.round(np.arange(N) * 0.005 + 0.25, 6)


def rows(*columns):
    """CSV rows of the given (N,) / (N, k) arrays, numbers as repr (read back exactly by Python's float)."""
    table = np.column_stack(columns)
    return "".join(",".join(repr(float(v)) for v in row) + "\n" for row in table)


def test_euroc_header_is_read_not_skipped_as_a_comment(tmp_path):
    header = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n")
    stamps = 1403636579758555392 + np.arange(N, dtype=np.int64) * 5_000_000
    body = "".join(f"{s}," + ",".join(repr(float(v)) for v in np.r_[g, a]) + "\n"
                   for s, g, a in zip(stamps, VALUES["gyr"], VALUES["acc"]))
    path = tmp_path / "data.csv"
    path.write_text(header + body)
    rec = read(path)
    np.testing.assert_array_equal(rec.time, stamps.astype(float) / 1e9)
    np.testing.assert_array_equal(rec.gyr, VALUES["gyr"])
    np.testing.assert_array_equal(rec.acc, VALUES["acc"])
    assert rec.meta["csv"]["dialect"] == "EuRoC/ASL/TUM-VI"


@pytest.mark.parametrize("delimiter", [",", "\t"])
def test_phyphox_quoted_headers_comma_or_tab(tmp_path, delimiter):
    names = ['"Time (s)"', '"Magnetic field x (µT)"', '"Magnetic field y (µT)"', '"Magnetic field z (µT)"',
             '"Absolute field (µT)"']
    absolute = np.linalg.norm(VALUES["mag"], axis=1)
    text = delimiter.join(names) + "\n" + rows(TIMES, VALUES["mag"], absolute).replace(",", delimiter)
    path = tmp_path / "Magnetometer.csv"
    path.write_text(text, encoding="utf-8")
    rec = read(path)
    np.testing.assert_array_equal(rec.mag_time, TIMES)
    np.testing.assert_array_equal(rec.mag, VALUES["mag"])
    assert len(rec.time) == 0 and rec.meta["csv"]["dialect"] == "phyphox"
    summary = info_json(path)
    assert summary["mag_duration"] == pytest.approx(TIMES[-1] - TIMES[0]) and summary["mag_rate"] == pytest.approx(200)


def test_phyphox_linear_acceleration_is_not_taken_for_the_accelerometer(tmp_path):
    path = tmp_path / "Linear Acceleration.csv"
    path.write_text('"Time (s)","Linear Acceleration x (m/s^2)","Linear Acceleration y (m/s^2)",'
                    '"Linear Acceleration z (m/s^2)"\n' + rows(TIMES, VALUES["acc"]))
    with pytest.raises(ImutoolError, match="header lacks column"):
        read(path)


SENSOR_LOGGER = "time,seconds_elapsed,z,y,x\n"


def sensor_logger_file(tmp_path, name, values):
    stamps = 1698000000000000000 + np.arange(N, dtype=np.int64) * 10_000_000
    body = "".join(f"{s},{t!r},{v[2]!r},{v[1]!r},{v[0]!r}\n"
                   for s, t, v in zip(stamps, TIMES.tolist(), values.tolist()))
    path = tmp_path / name
    path.write_text(SENSOR_LOGGER + body)
    return path


@pytest.mark.parametrize("name, key", [("Gyroscope.csv", "gyr"), ("TotalAcceleration.csv", "acc"),
                                       ("Magnetometer.csv", "mag")])
def test_sensor_logger_files_take_their_sensor_from_the_file_name(tmp_path, name, key):
    rec = read(sensor_logger_file(tmp_path, name, VALUES[key]))   # axes written z, y, x: read by name
    got = {"gyr": rec.gyr, "acc": rec.acc, "mag": rec.mag}[key]
    np.testing.assert_array_equal(got, VALUES[key])
    np.testing.assert_array_equal(rec.mag_time if key == "mag" else rec.time, TIMES)
    assert rec.meta["csv"]["dialect"] == "Sensor Logger"
    if key == "acc":
        assert np.isnan(rec.gyr).all() and not rec.has_mag


def test_sensor_logger_gravity_free_accelerometer_and_unknown_names_are_refused(tmp_path):
    with pytest.raises(ImutoolError, match="gravity removed.*TotalAcceleration.csv"):
        read(sensor_logger_file(tmp_path, "Accelerometer.csv", VALUES["acc"]))
    with pytest.raises(ImutoolError, match="name does not say its sensor"):
        read(sensor_logger_file(tmp_path, "export.csv", VALUES["acc"]))
    path = sensor_logger_file(tmp_path, "export2.csv", VALUES["acc"])   # --columns makes any name readable
    rec = read(path, columns={"time": "seconds_elapsed", "ax": "x", "ay": "y", "az": "z"})
    np.testing.assert_array_equal(rec.acc, VALUES["acc"])


XIMU_HEADER = ("Packet number,Gyroscope X (deg/s),Gyroscope Y (deg/s),Gyroscope Z (deg/s),Accelerometer X (g),"
               "Accelerometer Y (g),Accelerometer Z (g),Magnetometer X (G),Magnetometer Y (G),Magnetometer Z (G)\n")


def test_ximu_packet_numbers_need_the_rate(tmp_path):
    packets = np.arange(100, 100 + N)
    path = tmp_path / "LoggedData_CalInertialAndMag.csv"
    path.write_text(XIMU_HEADER + rows(packets, VALUES["gyr"], VALUES["acc"], VALUES["mag"] / 100))
    with pytest.raises(ImutoolError, match="'Packet number' counts samples: give the sample rate with --rate"):
        read(path)
    rec = read(path, rate=256)
    np.testing.assert_array_equal(rec.time, packets / 256)
    np.testing.assert_array_equal(rec.gyr, VALUES["gyr"] * DEG)
    np.testing.assert_array_equal(rec.acc, VALUES["acc"] * G)
    np.testing.assert_allclose(rec.mag, VALUES["mag"], rtol=1e-15)   # gauss -> µT (x 100)
    proc = run_imutool("info", path, "--rate", "256")
    assert proc.returncode == 0 and "x-IMU (packet numbers)" in proc.stdout.decode()
    assert "rate      256 Hz" in proc.stdout.decode()
    # the same file named by the user: --columns time=Packet number --time-unit samples
    plain = tmp_path / "plain.csv"
    plain.write_text(XIMU_HEADER.replace("Packet number", "n") + rows(packets, VALUES["gyr"], VALUES["acc"],
                                                                        VALUES["mag"] / 100))
    again = read(plain, columns={"time": "n"}, time_unit="samples", rate=256)
    np.testing.assert_array_equal(again.time, rec.time)


def test_any_header_with_units_in_brackets(tmp_path):
    header = "t [ms],acc_x [m s^-2],acc_y [m s^-2],acc_z [m s^-2],gyro x (deg/s),gyro y (deg/s),gyro z (deg/s)," \
             "mag.x (G),mag.y (G),mag.z (G),temperature\n"
    path = tmp_path / "log.csv"
    path.write_text(header + rows(TIMES * 1000, VALUES["acc"], VALUES["gyr"], VALUES["mag"], np.zeros(N)))
    rec = read(path)
    np.testing.assert_allclose(rec.time, TIMES, rtol=1e-15)
    np.testing.assert_array_equal(rec.acc, VALUES["acc"])
    np.testing.assert_array_equal(rec.gyr, VALUES["gyr"] * DEG)
    np.testing.assert_array_equal(rec.mag, VALUES["mag"] * 100)
    assert rec.meta["csv"]["dialect"] == "units in header"
    assert rec.meta["raw_units"] == {"time": "ms", "acc": "m/s^2", "gyr": "deg/s", "mag": "G"}


def test_a_unit_option_given_overrides_the_header(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("Time (s),Accelerometer X (g),Accelerometer Y (g),Accelerometer Z (g)\n"
                    + rows(TIMES, VALUES["acc"]))
    np.testing.assert_array_equal(read(path, acc_unit="mg").acc, VALUES["acc"] * (G * 1e-3))


def test_no_header_with_positional_columns_and_rate(tmp_path):
    path = tmp_path / "mag.txt"
    path.write_text(rows(VALUES["mag"]))
    with pytest.raises(ImutoolError, match="line 1: no header row.*--no-header"):
        read(path)
    rec = read(path, no_header=True, columns={"mx": "1", "my": "2", "mz": "3"}, rate=10)
    np.testing.assert_array_equal(rec.mag, VALUES["mag"])
    np.testing.assert_array_equal(rec.mag_time, np.arange(N) / 10)
    with pytest.raises(ImutoolError, match="--no-header needs positional --columns"):
        read(path, no_header=True)


def test_preamble_lines_are_skipped_and_counted_and_rate_option_wins(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("Device,QMC5883L\nSample rate: 25 Hz\n\nmx,my,mz\n" + rows(VALUES["mag"]))
    rec = read(path)
    assert rec.meta["csv"]["preamble_lines"] == 2
    np.testing.assert_array_equal(rec.mag_time, np.arange(N) / 25)
    np.testing.assert_array_equal(read(path, rate=100).mag_time, np.arange(N) / 100)


def test_a_file_without_time_or_rate(tmp_path):
    path = tmp_path / "mag.csv"
    path.write_text("mx,my,mz\n" + rows(VALUES["mag"]))
    with pytest.raises(ImutoolError, match="no time column.*--rate HZ"):
        read(path)
    rec = read(path, require_time=False)
    assert rec.meta["csv"]["time"] == csvformat.SAMPLE_NUMBERS
    proc = run_imutool("info", path)   # info needs no time: it says there is none
    assert proc.returncode == 0 and "no time column; give --rate HZ" in proc.stdout.decode()
    assert run_imutool("fuse", path).returncode == 1


def test_accelerometer_only_log_reports_its_duration_and_rate(tmp_path):
    path = tmp_path / "acc.csv"
    path.write_text("time,ax,ay,az\n" + rows(TIMES, VALUES["acc"]))
    summary = info_json(path)
    assert summary["channels"] == ["acc"] and summary["samples"] == N
    assert summary["rate"] == pytest.approx(200) and summary["duration"] == pytest.approx(TIMES[-1] - TIMES[0])


def test_ros2_topic_echo_csv_without_header(tmp_path):
    """Field order of sensor_msgs/msg/Imu flattened: stamp sec, nanosec, frame_id, orientation (4),
    orientation_covariance (9), angular_velocity (3), its covariance (9), linear_acceleration (3), its (9)."""
    sec = 1700000000 + np.arange(N) // 4
    nanosec = (np.arange(N) % 4) * 250_000_000
    lines = []
    for s, ns, g, a in zip(sec.tolist(), nanosec.tolist(), VALUES["gyr"].tolist(), VALUES["acc"].tolist()):
        fields = [s, ns, "imu_link", 0.0, 0.0, 0.0, 1.0] + [-1.0] + [0.0] * 8 + g + [0.0] * 9 + a + [0.0] * 9
        lines.append(",".join(map(str, fields)))
    path = tmp_path / "imu.csv"
    path.write_text("\n".join(lines) + "\n")
    rec = read(path)
    np.testing.assert_array_equal(rec.time, sec + nanosec * 1e-9)
    np.testing.assert_array_equal(rec.gyr, VALUES["gyr"])
    np.testing.assert_array_equal(rec.acc, VALUES["acc"])
    assert rec.meta["csv"]["dialect"] == "ros2 topic echo --csv (sensor_msgs/msg/Imu)"
    mag = tmp_path / "mag.csv"   # sensor_msgs/msg/MagneticField: sec, nanosec, frame_id, field (3, T), cov (9)
    mag.write_text("".join(f"{s},{ns},," + ",".join(map(repr, m)) + ",0" * 9 + "\n"
                           for s, ns, m in zip(sec.tolist(), nanosec.tolist(), (VALUES["mag"] * 1e-6).tolist())))
    np.testing.assert_allclose(read(mag).mag, VALUES["mag"], rtol=1e-15)


def test_ximu_packet_numbers_that_wrap_at_65536_are_unwrapped(tmp_path, monkeypatch):
    monkeypatch.setattr(csvformat, "CHUNK", 4096)   # the wrap falls across chunks too
    n = 3000
    counter = (65000 + np.arange(n)) % 65536
    gyr, acc, mag = (np.tile(VALUES[key], (n // N, 1)) for key in ("gyr", "acc", "mag"))
    path = tmp_path / "CalInertialAndMag.csv"
    path.write_text(XIMU_HEADER + rows(counter, gyr, acc, mag / 100))
    rec = read(path, rate=256)
    np.testing.assert_array_equal(rec.time, (65000 + np.arange(n)) / 256)
    path.write_text(XIMU_HEADER + rows(np.array([5, 6, 4]), gyr[:3], acc[:3], mag[:3]))
    with pytest.raises(ImutoolError, match="line 4: time goes backwards"):   # a small step back stays an error
        read(path, rate=256)
