"""MCAP: written as a ROS 2 bag (checked with the mcap library's own reader + mcap_ros2 decoder), ROS 2 bags
written by mcap_ros2's own writer read back, truncated files, garbage, the streaming writer under SIGKILL."""

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import warnings

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer
from scipy.spatial.transform import Rotation

import imutool
from imutool.errors import ImutoolError
from imutool.formats import ReadOptions
from imutool.formats import mcap as mcapfmt
from imutool.formats.mcap import fast as mcapfast
from imutool.formats.mcap import reader as mcapreader
from imutool.formats.mcap import scan as mcapscan
from imutool.formats.mcap import wire as mcapwire
from imutool.orientation import Orientation
from imutool.recording import Recording

from conftest import run_imutool

# Definitions as a different tool might store them: no comments, "MSG:" blocks, short type references.
FOREIGN_IMU = """std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""
FOREIGN_MAG = """std_msgs/Header header
geometry_msgs/Vector3 magnetic_field
float64[9] magnetic_field_covariance
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def make_recording(n=2000, rate=200.0, mag_rate=50.0, t0=12.5, seed=0, meta=None):
    rng = np.random.default_rng(seed)
    time = t0 + np.arange(n) / rate
    mag_time = t0 + np.arange(int(n * mag_rate / rate)) / mag_rate + 0.001
    return Recording(time=time, acc=rng.normal(0, 3, (n, 3)), gyr=rng.normal(0, 1, (n, 3)),
                     mag=rng.normal(0, 40, (len(mag_time), 3)), mag_time=mag_time,
                     meta=meta if meta is not None else {"device": "test-board", "rate_hz": 200, "axes": [1, 2, 3]})


def decoded(path):
    """Every message of ``path`` decoded by the mcap library's reader and mcap_ros2, by topic."""
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        by_topic = {}
        for schema, channel, message, ros in reader.iter_decoded_messages(log_time_order=True):
            by_topic.setdefault(channel.topic, []).append((schema, channel, message, ros))
        return by_topic, reader.get_summary(), list(reader.iter_metadata()), list(reader.iter_attachments())


def stamp_s(ros):
    return ros.header.stamp.sec + ros.header.stamp.nanosec * 1e-9


def xyz(vector):
    return [vector.x, vector.y, vector.z]


def damage(base: bytes, rng, trial: int, span: int) -> bytearray:
    """A copy of ``base`` past its magic with, by ``trial`` % 3, one byte flipped, ``span`` random bytes, or
    the rest cut off."""
    damaged = bytearray(base)
    where = int(rng.integers(8, len(base)))
    if trial % 3 == 0:
        damaged[where] ^= int(rng.integers(1, 256))
    elif trial % 3 == 1:
        damaged[where:where + span] = rng.integers(0, 256, span, dtype=np.uint8).tobytes()
    else:
        damaged = damaged[:where]
    return damaged


def write_foreign_bag(path, imu_topic="/sensors/imu", mag_topic="/sensors/magnetometer", frame="base_imu",
                      n=1000, frame_ids=None, extra_imu_topic=None, seed=3, chunk_size=1024 * 1024):
    """A ROS 2 bag written by mcap_ros2's own writer (1 MiB chunks): IMU at 200 Hz, magnetometer at 50 Hz,
    plus a std_msgs/String topic. Returns the truth: IMU (t, acc, gyr), mag (t, tesla)."""
    rng = np.random.default_rng(seed)
    t_imu = 1_700_000_000.0 + np.arange(n) / 200.0
    t_mag = t_imu[::4] + 0.0007
    acc, gyr, mag_t = rng.normal(0, 3, (n, 3)), rng.normal(0, 1, (n, 3)), rng.normal(0, 4e-5, (len(t_mag), 3))
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream, chunk_size=chunk_size)
        imu_schema = writer.register_msgdef("sensor_msgs/msg/Imu", FOREIGN_IMU)
        mag_schema = writer.register_msgdef("sensor_msgs/msg/MagneticField", FOREIGN_MAG)
        text_schema = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        events = sorted([(t, 0, i) for i, t in enumerate(t_imu)] + [(t, 1, i) for i, t in enumerate(t_mag)])
        for t, kind, i in events:
            sec, nanosec = int(t), int(round((t - int(t)) * 1e9))
            log_time = int(round(t * 1e9)) + 3_000_000        # received 3 ms later: time must come from stamp
            header = {"stamp": {"sec": sec, "nanosec": nanosec},
                      "frame_id": frame_ids[i % len(frame_ids)] if frame_ids else frame}
            if kind == 0:
                message = {"header": header, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                           "orientation_covariance": [-1.0] + [0.0] * 8,
                           "angular_velocity": dict(zip("xyz", gyr[i])),
                           "linear_acceleration": dict(zip("xyz", acc[i]))}
                writer.write_message(imu_topic, imu_schema, message, log_time=log_time)
                if extra_imu_topic:
                    writer.write_message(extra_imu_topic, imu_schema, message, log_time=log_time)
            else:
                writer.write_message(mag_topic, mag_schema,
                                     {"header": header, "magnetic_field": dict(zip("xyz", mag_t[i]))},
                                     log_time=log_time)
            if i % 100 == 0 and kind == 0:
                writer.write_message("/chatter", text_schema, {"data": f"hello {i}"}, log_time=log_time)
        writer.finish()
    return (t_imu, acc, gyr), (t_mag, mag_t)


# ------------------------------------------------------------------------------------- what we write


def test_written_file_decodes_with_the_mcap_library_as_a_ros2_bag(tmp_path):
    rec = make_recording()
    path = tmp_path / "rec.mcap"
    calibration = "format: imutool-calibration\nversion: 1\ngyroscope:\n  offset: [0.1, 0.2, 0.3]\n"
    mcapfmt.write(rec, path, calibration=calibration)
    by_topic, summary, metadata, attachments = decoded(path)

    assert sorted(by_topic) == ["/imu/data_raw", "/imu/mag"]
    imu, mag = by_topic["/imu/data_raw"], by_topic["/imu/mag"]
    assert imu[0][0].name == "sensor_msgs/msg/Imu" and imu[0][0].encoding == "ros2msg"
    assert mag[0][0].name == "sensor_msgs/msg/MagneticField"
    assert imu[0][1].message_encoding == "cdr"
    assert len(imu) == len(rec) and len(mag) == len(rec.mag_time)
    np.testing.assert_array_equal([xyz(m[3].linear_acceleration) for m in imu], rec.acc)
    np.testing.assert_array_equal([xyz(m[3].angular_velocity) for m in imu], rec.gyr)
    np.testing.assert_allclose([xyz(m[3].magnetic_field) for m in mag], rec.mag * 1e-6, rtol=1e-15)  # tesla
    np.testing.assert_allclose([stamp_s(m[3]) for m in imu], rec.time, atol=1e-9, rtol=0)
    np.testing.assert_allclose([stamp_s(m[3]) for m in mag], rec.mag_time, atol=1e-9, rtol=0)
    assert {m[3].header.frame_id for m in imu + mag} == {"imu_link"}
    assert all(m[3].orientation_covariance[0] == -1 for m in imu)           # REP-145: no orientation
    assert all(m[2].log_time == round(t * 1e9) for m, t in zip(imu, rec.time))
    assert summary.statistics.message_count == len(rec) + len(rec.mag_time)
    assert all(c.compression == "zstd" and c.uncompressed_size <= 64 * 1024 + 400 for c in summary.chunk_indexes)
    assert len(summary.chunk_indexes) > 5
    assert [(m.name, m.metadata["device"]) for m in metadata] == [("imutool", "test-board")]
    assert [(a.name, a.data.decode()) for a in attachments] == [("calibration.yaml", calibration)]
    with open(path, "rb") as stream:   # chunk CRCs are right
        assert sum(isinstance(r, Message) for r in StreamReader(stream, validate_crcs=True).records) == \
            len(rec) + len(rec.mag_time)


def test_round_trip(tmp_path):
    rec = make_recording(meta={"device": "board", "port": "/dev/ttyUSB0", "raw_units": {"acc": "g"}, "n": 3})
    path = tmp_path / "rec.mcap"
    imutool.save(rec, path)
    back = imutool.load(path)
    np.testing.assert_allclose(back.time, rec.time, atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.mag_time, rec.mag_time, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(back.acc, rec.acc)
    np.testing.assert_array_equal(back.gyr, rec.gyr)
    np.testing.assert_allclose(back.mag, rec.mag, rtol=1e-14)
    assert {k: v for k, v in back.meta.items() if k not in ("mcap", "source", "format")} == rec.meta
    assert back.meta["source"] == str(path) and back.meta["format"] == "mcap"
    assert back.meta["mcap"] == {"imu_topic": "/imu/data_raw", "mag_topic": "/imu/mag", "frame_id": "imu_link"}


def test_round_trip_without_mag_with_nan_and_large_times(tmp_path):
    time = 1_765_000_000.0 + np.arange(500) * 0.01     # unix epoch times: 1 ns resolution survives
    acc = np.ones((500, 3))
    acc[10] = np.nan                                    # a sample without accelerometer
    rec = Recording(time, acc, np.zeros((500, 3)))
    path = tmp_path / "r.mcap"
    mcapfmt.write(rec, path)
    back = imutool.load(path)
    assert not back.has_mag and back.mag is None
    np.testing.assert_allclose(back.time, time, atol=1e-6, rtol=0)
    np.testing.assert_array_equal(back.acc, acc)
    assert sorted(decoded(path)[0]) == ["/imu/data_raw"]


def test_write_rejects_times_mcap_cannot_hold_and_leaves_no_file(tmp_path):
    path = tmp_path / "bad.mcap"
    path.write_bytes(b"previous")
    rec = Recording(np.array([-1.0, 0.0]), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ImutoolError, match="between 0 and 2\\^31"):
        mcapfmt.write(rec, path)
    assert path.read_bytes() == b"previous"
    assert os.listdir(tmp_path) == ["bad.mcap"]


def test_write_to_stdout_pipe_and_read_from_stdin(tmp_path):
    rec = make_recording(n=800)
    source = tmp_path / "in.mcap"
    mcapfmt.write(rec, source)
    script = ("import sys, imutool; r = imutool.load(sys.argv[1]); "
              "imutool.save(r, '-', format='mcap')")
    piped = subprocess.run([sys.executable, "-c", script, str(source)], capture_output=True, check=True).stdout
    assert piped[:8] == b"\x89MCAP0\r\n"
    by_topic, summary, _, _ = decoded_bytes(piped, tmp_path)
    assert len(by_topic["/imu/data_raw"]) == 800 and summary.statistics.message_count == 1000
    script = "import imutool; r = imutool.load('-'); print(len(r), len(r.mag_time), repr(float(r.acc[5, 1])))"
    out = subprocess.run([sys.executable, "-c", script], input=piped, capture_output=True, check=True).stdout
    assert out.decode().split() == ["800", "200", repr(float(rec.acc[5, 1]))]
    script = "from imutool.formats import mcap; print(len(mcap.read('/dev/stdin')))"   # a path that is a pipe
    out = subprocess.run([sys.executable, "-c", script], input=piped, capture_output=True, check=True).stdout
    assert out.split() == [b"800"]


def decoded_bytes(data, tmp_path):
    path = tmp_path / "piped.mcap"
    path.write_bytes(data)
    return decoded(path)


def test_write_orientation_for_foxglove(tmp_path):
    rng = np.random.default_rng(5)
    truth = Rotation.random(50, random_state=rng)
    q_ned = truth.as_quat()[:, [3, 0, 1, 2]]
    orientation = Orientation(time=np.arange(50) * 0.01, quat=q_ned, frame="ned")
    path = tmp_path / "ori.mcap"
    mcapfmt.write_orientation(orientation, path)
    by_topic, _, metadata, _ = decoded(path)
    assert sorted(by_topic) == ["/imu/data", "/tf"]
    assert by_topic["/tf"][0][0].name == "tf2_msgs/msg/TFMessage"
    # NED -> ENU: x_e = y_n, y_e = x_n, z_e = -z_n, applied to the earth side of body->earth rotations.
    enu = Rotation.from_matrix([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]) * truth
    for (_, _, _, imu), (_, _, _, tf), expected in zip(by_topic["/imu/data"], by_topic["/tf"], enu):
        q_imu = [imu.orientation.x, imu.orientation.y, imu.orientation.z, imu.orientation.w]
        transform = tf.transforms[0]
        r = transform.transform.rotation
        assert (transform.header.frame_id, transform.child_frame_id) == ("world", "imu_link")
        assert Rotation.from_quat(q_imu).approx_equal(expected, atol=1e-12)
        assert Rotation.from_quat([r.x, r.y, r.z, r.w]).approx_equal(expected, atol=1e-12)
        assert imu.angular_velocity_covariance[0] == -1 and imu.orientation_covariance[0] == 0
    assert metadata[0].metadata["earth_frame"] == "enu" and metadata[0].metadata["source_frame"] == "ned"


def test_fuse_to_mcap_carries_the_input_imu_data_as_rep145_says(tmp_path):
    """`imutool fuse in.mcap -o out.mcap`: /imu/data is the input's /imu/data_raw with a quaternion (REP-145),
    decoded by mcap_ros2 on both sides; the quaternion is the CSV output's, rotated NED -> ENU by scipy."""
    source, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    mcapfmt.write(make_recording(n=600), source)
    run_imutool("fuse", source, "-o", out, check=True)
    csv = np.loadtxt(io.BytesIO(run_imutool("fuse", source, check=True).stdout), delimiter=",", skiprows=1)
    raw, fused = decoded(source)[0]["/imu/data_raw"], decoded(out)[0]["/imu/data"]
    assert len(raw) == len(fused) == len(csv) == 600
    enu = Rotation.from_matrix([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]]) * Rotation.from_quat(csv[:, [2, 3, 4, 1]])
    for (_, _, _, before), (_, _, _, after), expected in zip(raw, fused, enu):
        assert stamp_s(after) == stamp_s(before) and after.header.frame_id == before.header.frame_id
        assert xyz(after.angular_velocity) == xyz(before.angular_velocity)
        assert xyz(after.linear_acceleration) == xyz(before.linear_acceleration)
        assert list(after.angular_velocity_covariance) == list(before.angular_velocity_covariance)
        assert list(after.linear_acceleration_covariance) == list(before.linear_acceleration_covariance)
        assert before.orientation_covariance[0] == -1 and list(after.orientation_covariance) == [0.0] * 9
        q = after.orientation
        assert Rotation.from_quat([q.x, q.y, q.z, q.w]).approx_equal(expected, atol=1e-6)


# ------------------------------------------------------------------------------------- foreign bags


def test_reads_a_ros2_bag_written_by_mcap_ros2(tmp_path):
    path = tmp_path / "robot.mcap"
    (t_imu, acc, gyr), (t_mag, mag_t) = write_foreign_bag(path)
    rec = imutool.load(path)
    np.testing.assert_allclose(rec.time, t_imu, atol=1e-6, rtol=0)      # header.stamp, not log_time
    np.testing.assert_array_equal(rec.acc, acc)
    np.testing.assert_array_equal(rec.gyr, gyr)
    np.testing.assert_allclose(rec.mag_time, t_mag, atol=1e-6, rtol=0)
    np.testing.assert_allclose(rec.mag, mag_t * 1e6, rtol=1e-13)        # tesla -> µT
    assert rec.rate == pytest.approx(200, rel=1e-3) and rec.mag_rate == pytest.approx(50, rel=1e-3)
    assert rec.meta["mcap"] == {"imu_topic": "/sensors/imu", "mag_topic": "/sensors/magnetometer",
                                "frame_id": "base_imu"}


def without_extension(monkeypatch):
    """Make the reader use its numpy/Python fallbacks instead of the _mcapfast extension."""
    monkeypatch.setattr(mcapscan, "_mcapfast", None)
    monkeypatch.setattr(mcapfast, "_mcapfast", None)


def test_fast_and_general_paths_agree(tmp_path):
    for name, maker in (("ours.mcap", lambda p: mcapfmt.write(make_recording(), p)),
                        ("foreign.mcap", write_foreign_bag)):
        path = tmp_path / name
        maker(path)
        data = path.read_bytes()
        fast = mcapreader.read_bytes(data, name, ReadOptions())
        general = mcapreader.read_bytes(data, name, ReadOptions(), general=True)
        for field in ("time", "acc", "gyr", "mag_time", "mag"):
            np.testing.assert_array_equal(getattr(fast, field), getattr(general, field), err_msg=field)
        assert fast.meta == general.meta


def test_compiled_and_numpy_decodes_agree(tmp_path, monkeypatch):
    """The fast path decodes in C (_mcapfast) when built and with numpy otherwise: both give the same arrays."""
    if mcapscan._mcapfast is None:
        pytest.skip("the _mcapfast extension is not built")
    for name, maker in (("ours.mcap", lambda p: mcapfmt.write(make_recording(5000, mag_rate=20.0), p)),
                        ("foreign.mcap", write_foreign_bag)):
        path = tmp_path / name
        maker(path)
        data = path.read_bytes()
        compiled = mcapreader.read_bytes(data, name, ReadOptions())
        without_extension(monkeypatch)
        numpy_only = mcapreader.read_bytes(data, name, ReadOptions())
        monkeypatch.undo()
        for field in ("time", "acc", "gyr", "mag_time", "mag"):
            np.testing.assert_array_equal(getattr(compiled, field), getattr(numpy_only, field), err_msg=field)
        assert compiled.meta == numpy_only.meta


def test_varying_frame_id_lengths_use_the_general_path(tmp_path):
    path = tmp_path / "frames.mcap"
    (t_imu, acc, gyr), (t_mag, mag_t) = write_foreign_bag(path, frame_ids=["a", "imu_link_long_name"], n=400)
    data = path.read_bytes()
    scan = mcapscan.scan_file(data)
    imu = next(c for c in scan.channels.values() if c.topic == "/sensors/imu")
    with pytest.raises(mcapfast.NotFast):
        mcapfast.read_fast(data, scan, imu, None)
    rec = imutool.load(path)
    np.testing.assert_array_equal(rec.acc, acc)
    np.testing.assert_allclose(rec.mag, mag_t * 1e6, rtol=1e-13)


def test_several_imu_topics_need_a_choice(tmp_path):
    path = tmp_path / "two.mcap"
    (t_imu, acc, _), _ = write_foreign_bag(path, extra_imu_topic="/imu/filtered", n=200)
    with pytest.raises(ImutoolError) as error:
        imutool.load(path)
    message = str(error.value)
    assert "/imu/filtered" in message and "/sensors/imu" in message and "--imu-topic" in message
    assert "\n" not in message
    rec = imutool.load(path, imu_topic="/imu/filtered")
    np.testing.assert_array_equal(rec.acc, acc)
    with pytest.raises(ImutoolError, match="no sensor_msgs/msg/Imu topic '/nope'.*/imu/filtered"):
        imutool.load(path, imu_topic="/nope")
    with pytest.raises(ImutoolError, match="MagneticField topic '/nope'.*/sensors/magnetometer"):
        imutool.load(path, imu_topic="/sensors/imu", mag_topic="/nope")


def test_convert_cli_reads_a_foreign_bag(tmp_path):
    if run_imutool("convert", "--help").returncode != 0:
        pytest.skip("the convert command is not on this branch yet")
    path = tmp_path / "robot.mcap"
    (t_imu, acc, gyr), _ = write_foreign_bag(path, n=400)
    out = tmp_path / "robot.csv"
    run_imutool("convert", path, out, check=True)
    back = imutool.load(out)
    np.testing.assert_allclose(back.acc, acc, rtol=1e-12)
    np.testing.assert_allclose(back.time, t_imu, atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------- truncated files


def complete_chunk_counts(path, cut, imu_topic="/imu/data_raw", mag_topic="/imu/mag"):
    """IMU and mag message counts in the chunks that end at or before byte ``cut`` (mcap library)."""
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topic: 0 for topic in topics.values()}
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length > cut:
                continue
            stream.seek(index.chunk_start_offset + 9)
            for record in breakup_chunk(Chunk.read(ReadDataStream(stream))):
                if isinstance(record, Message):
                    counts[topics[record.channel_id]] += 1
    return counts[imu_topic], counts[mag_topic]


def test_truncated_file_yields_every_complete_chunk_and_a_warning(tmp_path):
    rec = make_recording(n=3000)
    full = tmp_path / "full.mcap"
    mcapfmt.write(rec, full)
    data = full.read_bytes()
    with open(full, "rb") as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    second_end = chunks[1].chunk_start_offset + chunks[1].chunk_length
    mag_index_of_second = chunks[1].message_index_offsets[2]     # its IMU index is complete, its mag index cut
    cuts = [chunks[0].chunk_start_offset + 20, second_end, second_end + 30, mag_index_of_second + 5,
            len(data) // 2 + 7,
            chunks[-1].chunk_start_offset + chunks[-1].chunk_length + 3, len(data) - 10]
    for cut in cuts:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        imu_expected, mag_expected = complete_chunk_counts(full, cut)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if imu_expected == 0:
                with pytest.raises(ImutoolError):
                    imutool.load(path)
                continue
            back = imutool.load(path)
        truncation = [str(w.message) for w in caught if "truncated MCAP" in str(w.message)]
        if cut == len(data) - 10:            # only the footer is cut: every sample is there, nothing to say
            assert len(back) == len(rec) and not truncation
        else:
            assert len(truncation) == 1 and str(path) in truncation[0], cut
        assert len(back) == imu_expected and len(back.mag_time) == mag_expected, cut
        np.testing.assert_array_equal(back.acc, rec.acc[:imu_expected])
        np.testing.assert_allclose(back.mag_time, rec.mag_time[:mag_expected], atol=1e-9, rtol=0)
        np.testing.assert_allclose(back.mag, rec.mag[:mag_expected], rtol=1e-14)


def test_truncated_foreign_bag_with_channels_inside_chunks(tmp_path):
    """mcap_ros2's writer puts schemas and channels inside the chunks: a cut file has no summary to list them."""
    full = tmp_path / "robot.mcap"
    (t_imu, acc, gyr), (t_mag, mag_t) = write_foreign_bag(full, n=3000, chunk_size=32 * 1024)
    data = full.read_bytes()
    cut = len(data) * 2 // 3
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    imu_expected, mag_expected = complete_chunk_counts(full, cut, "/sensors/imu", "/sensors/magnetometer")
    assert 0 < imu_expected < 3000
    with pytest.warns(UserWarning, match="truncated MCAP"):
        fast = imutool.load(path)
    with pytest.warns(UserWarning, match="truncated MCAP"):
        general = mcapreader.read_bytes(data[:cut], "cut.mcap", ReadOptions(), general=True)
    for rec in (fast, general):
        assert len(rec) == imu_expected and len(rec.mag_time) == mag_expected
        np.testing.assert_array_equal(rec.gyr, gyr[:imu_expected])
        np.testing.assert_allclose(rec.mag, mag_t[:mag_expected] * 1e6, rtol=1e-13)


def test_recorder_killed_by_sigkill_leaves_a_readable_file(tmp_path):
    path = tmp_path / "live.mcap"
    script = textwrap.dedent(f"""
        import sys, time, numpy as np
        from imutool.formats.mcap import RecordingWriter
        writer = RecordingWriter({str(path)!r}, meta={{"device": "fake", "port": "/dev/pty"}})
        for k in range(300):                       # 3000 samples at 100 Hz in batches of 10
            t = (k * 10 + np.arange(10)) / 100.0
            values = np.column_stack([t, -t, t * 2])
            mag = np.full((10, 3), np.nan)
            mag[::5] = values[::5] * 10
            writer.add_imu(t, values, values * 0.1, mag=mag)
        print("ready", flush=True)
        time.sleep(60)
    """)
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    try:
        assert child.stdout.readline().strip() == b"ready"
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    with pytest.warns(UserWarning, match="truncated"):
        back = imutool.load(path)
    lost = 3000 - len(back)
    assert 0 <= lost <= (64 * 1024) // 355 + 1     # at most the last 64 KiB chunk
    t = np.arange(len(back)) / 100.0
    np.testing.assert_allclose(back.time, t, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(back.acc, np.column_stack([t, -t, t * 2]))
    np.testing.assert_array_equal(back.mag_time, back.time[::5][:len(back.mag_time)])
    assert back.meta["device"] == "fake"


def test_streaming_writer_close_finishes_the_file(tmp_path):
    path = tmp_path / "live.mcap"
    with mcapfmt.RecordingWriter(path, meta={"device": "d"}) as writer:
        for k in range(50):
            t = k * 0.1 + np.arange(10) * 0.01
            writer.add_imu(t, np.ones((10, 3)) * k, np.zeros((10, 3)))
            writer.add_mag(t[:2], np.full((2, 3), 30.0))
        writer.meta["stop_reason"] = "ctrl-c"
    by_topic, summary, metadata, _ = decoded(path)
    assert len(by_topic["/imu/data_raw"]) == 500 and len(by_topic["/imu/mag"]) == 100
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back = imutool.load(path)
    assert back.meta["stop_reason"] == "ctrl-c" and back.meta["device"] == "d"
    np.testing.assert_allclose(back.mag, 30.0)


# ------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("content, message", [
    (b"", "empty file"),
    (b"time,ax\n1,2\n", "not an MCAP file"),
    (os.urandom(5000), "not an MCAP file"),
    (b"\x89MCAP0\r\n" + b"\x07" * 300, "no sensor_msgs/msg/Imu channel"),
    (b"\x89MCAP0\r\n", "no sensor_msgs/msg/Imu channel"),
])
def test_garbage_gives_a_one_line_error(tmp_path, content, message):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ImutoolError, match=message) as error:
            mcapfmt.read(path)
    assert "\n" not in str(error.value) and str(path) in str(error.value)


def test_bag_without_imu_lists_its_topics(tmp_path):
    path = tmp_path / "chatter.mcap"
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream)
        schema = writer.register_msgdef("std_msgs/msg/String", "string data\n")
        writer.write_message("/chatter", schema, {"data": "hi"}, log_time=1)
        writer.finish()
    with pytest.raises(ImutoolError, match=r"no sensor_msgs/msg/Imu channel \(topics: /chatter \[std_msgs/msg/String\]\)"):
        imutool.load(path)


def test_unknown_compression_and_malformed_schema_are_errors_not_tracebacks(tmp_path):
    """(Corrupt chunks are skipped with a warning: test_mcap_integrity.py.)"""
    path = tmp_path / "rec.mcap"
    mcapfmt.write(make_recording(n=500), path)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as stream:
        first = make_reader(stream).get_summary().chunk_indexes[0]
    compression = first.chunk_start_offset + 9 + 32          # the chunk's compression name, "zstd"
    assert data[compression:compression + 4] == b"zstd"
    data[compression:compression + 4] = b"\xff\xfe\xfd\xfc"
    path.write_bytes(bytes(data))
    with pytest.raises(ImutoolError, match="unsupported compression"):
        imutool.load(path)
    data = bytearray(path.read_bytes())
    schema_name = data.index(b"sensor_msgs/msg/Imu")
    data[schema_name - 4:schema_name] = b"\xff\xff\xff\xff"   # the name's length prefix
    path.write_bytes(bytes(data))
    with pytest.raises(ImutoolError, match="malformed"):
        imutool.load(path)


def test_damaged_bytes_never_raise_anything_but_imutool_error(tmp_path):
    """Seeded fuzzing: flipped bytes, overwritten runs and cuts in our file and in a foreign bag."""
    rng = np.random.default_rng(7)
    ours, foreign = tmp_path / "ours.mcap", tmp_path / "foreign.mcap"
    mcapfmt.write(make_recording(n=600), ours)
    write_foreign_bag(foreign, n=300, chunk_size=8192)
    for source in (ours, foreign):
        base = source.read_bytes()
        for trial in range(45):
            damaged = damage(base, rng, trial, 50)
            for general in (False, True):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    try:
                        mcapreader.read_bytes(bytes(damaged), "damaged.mcap", ReadOptions(), general=general)
                    except ImutoolError as error:
                        assert "\n" not in str(error)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(1, 400), m=st.integers(0, 200), seed=st.integers(0, 2**32 - 1),
       repeats=st.booleans())
def test_round_trip_property(tmp_path, n, m, seed, repeats):
    """Irregular and repeated times, mag at its own times: both read paths return exactly what was written."""
    rng = np.random.default_rng(seed)
    steps = rng.exponential(0.005, n) * (rng.random(n) > 0.2 if repeats else 1)
    time = 1000.0 + np.cumsum(steps)
    mag_time = np.sort(rng.uniform(time[0] - 0.1, time[-1] + 0.1, m))
    rec = Recording(time, rng.normal(0, 5, (n, 3)), rng.normal(0, 2, (n, 3)),
                    rng.normal(0, 50, (m, 3)), mag_time)
    path = tmp_path / "p.mcap"
    mcapfmt.write(rec, path)
    data = path.read_bytes()
    for general in (False, True):
        back = mcapreader.read_bytes(data, "p.mcap", ReadOptions(), general=general)
        np.testing.assert_allclose(back.time, rec.time, atol=1e-9, rtol=0)
        np.testing.assert_array_equal(back.acc, rec.acc)
        np.testing.assert_array_equal(back.gyr, rec.gyr)
        if m == 0:                     # an empty magnetometer is no magnetometer channel
            assert back.mag is None and back.mag_time is None
            continue
        np.testing.assert_allclose(back.mag_time, rec.mag_time, atol=1e-9, rtol=0)
        np.testing.assert_allclose(back.mag, rec.mag, rtol=1e-15, atol=0)


def test_cli_one_line_errors_and_truncation_warning(tmp_path):
    if run_imutool("info", "--help").returncode != 0:
        pytest.skip("the info command is not on this branch yet")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x05" * 40)
    proc = run_imutool("info", bad)
    assert proc.returncode == 1 and proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "no sensor_msgs/msg/Imu channel" in proc.stderr
    full = tmp_path / "full.mcap"
    mcapfmt.write(make_recording(n=2000), full)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[:len(full.read_bytes()) // 2])
    proc = run_imutool("info", cut, "--json")
    assert proc.returncode == 0 and "truncated MCAP" in proc.stderr and "Traceback" not in proc.stderr
    assert 0 < json.loads(proc.stdout)["samples"] < 2000


# ------------------------------------------------------------------------------------- the compiled scan


def scans(data):
    """(compiled, Python) top-level scans of ``data``, as comparable tuples."""
    def rows(table, dtype):
        return (np.frombuffer(table, dtype) if isinstance(table, bytearray) else table).tolist()

    def comparable(result):
        chunks, entries, compressions, records, loose, data_end, truncated_at, error = result
        return (rows(chunks, mcapscan.CHUNK_ROW), rows(entries, mcapscan.ENTRY_ROW), compressions,
                [tuple(r) for r in records], loose, data_end, truncated_at, error)
    return comparable(mcapscan._mcapfast.scan(data)), comparable(mcapscan.scan_python(data))


def record(opcode, body):
    return bytes([opcode]) + len(body).to_bytes(8, "little") + body


def test_compiled_scan_matches_the_python_scan_on_damaged_files(tmp_path):
    """Every field of the chunk and message-index tables, the records to parse, the truncation point and
    the malformed-chunk error, on our file, a foreign bag, and damaged, cut and hand-made variants."""
    if mcapscan._mcapfast is None:
        pytest.skip("the _mcapfast extension is not built")
    ours, foreign = tmp_path / "ours.mcap", tmp_path / "foreign.mcap"
    mcapfmt.write(make_recording(n=600), ours)
    write_foreign_bag(foreign, n=300, chunk_size=8192)
    chunk_head = (1).to_bytes(8, "little") * 2 + (100).to_bytes(8, "little") + (7).to_bytes(4, "little")
    magic = b"\x89MCAP0\r\n"
    hand_made = [
        magic + record(6, b"\x00" * 39),                                       # chunk shorter than its header
        magic + record(6, chunk_head + (2**32 - 1).to_bytes(4, "little") + b"\x00" * 20),   # compression too long
        magic + record(6, chunk_head + b"\x04\x00\x00\x00zstd" + (2**64 - 1).to_bytes(8, "little") + b"ab"),
        magic + record(6, chunk_head + b"\x00" * 4 + (3).to_bytes(8, "little") + b"abc")   # an uncompressed chunk
        + record(7, b"\x01\x00" + (2**32 - 1).to_bytes(4, "little") + bytes(40))          # pairs past the record
        + record(7, b"\x01\x00" + (16).to_bytes(4, "little") + bytes(16))                # replaces the first
        + record(7, b"\x02\x00") + record(7, b"\x02\x00\x08\x00\x00\x00" + bytes(8)),      # too short; half a pair
        magic + record(7, b"\x01\x00" + bytes(20)) + record(5, b"") + record(0x0F, b"") + record(2, b"") + b"x" * 30,
        magic + b"\x06" + (2**64 - 1).to_bytes(8, "little") + b"\x00" * 40,   # a length past the end: truncated
        magic + b"\x06\x00\x00", magic,
        magic + record(6, chunk_head + b"\x00" * 12)                         # empty chunks: header and no records
        + record(6, chunk_head + b"\x04\x00\x00\x00zstd" + bytes(8)),
    ]
    rng = np.random.default_rng(11)
    damaged = list(hand_made)
    for base in (ours.read_bytes(), foreign.read_bytes()):
        damaged.append(base)
        for trial in range(60):
            damaged.append(bytes(damage(base, rng, trial, 16)))
    errors = set()
    for data in damaged:
        compiled, python = scans(data)
        assert compiled == python
        errors.add(compiled[-1] and compiled[-1][1])
    assert errors == {None, 1, 2}          # both kinds of malformed chunk were among the inputs
    with pytest.raises(ImutoolError, match=r"^chunk at byte 8 is malformed \(its header runs past the record\)$"):
        mcapscan.scan_file(hand_made[0])
    with pytest.raises(ImutoolError, match=r"^chunk at byte 8 is malformed \(records run past the record\)$"):
        mcapscan.scan_file(hand_made[2])
    scan = mcapscan.scan_file(hand_made[3])
    assert scan.entries[["channel", "count"]].tolist() == [(1, 1), (2, 0)]   # the replaced index, the half pair
    assert scan.chunk(0).compression == "" and scan.chunk(0).data == slice(8 + 9 + 40, 8 + 9 + 43)


def write_imu_bag(path, stamps, log_times, acc, chunk_size=4096):
    """/imu IMU messages with the given header stamps (s) and log_times (ns), by mcap_ros2's writer."""
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream, chunk_size=chunk_size)
        schema = writer.register_msgdef("sensor_msgs/msg/Imu", FOREIGN_IMU)
        for t, log_time, a in zip(stamps, log_times, acc):
            sec = int(np.floor(t))
            header = {"stamp": {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}, "frame_id": "imu"}
            writer.write_message("/imu", schema, {"header": header, "linear_acceleration": dict(zip("xyz", a))},
                                 log_time=int(log_time))
        writer.finish()


def test_zero_and_out_of_order_stamps_on_every_path(tmp_path, monkeypatch):
    """Stamps all zero: log_time is the time. Stamps out of order only where one chunk's messages end and
    the next one's begin (each chunk in order), or inside a chunk: sorted, with a warning, on every path."""
    n, rng = 300, np.random.default_rng(4)
    acc, log_times = rng.normal(0, 3, (n, 3)), 10**9 + np.arange(n) * 5_000_000
    probe = tmp_path / "probe.mcap"
    write_imu_bag(probe, 100 + np.arange(n) * 0.005, log_times, acc)
    counts = []                                # messages per chunk (all messages have the same size)
    with open(probe, "rb") as stream:
        for index in make_reader(stream).get_summary().chunk_indexes:
            stream.seek(index.chunk_start_offset + 9)
            records = breakup_chunk(Chunk.read(ReadDataStream(stream)))
            counts.append(sum(isinstance(record, Message) for record in records))
    assert len(counts) > 5 and sum(counts) == n
    bases = 1000.0 - 10.0 * np.arange(len(counts))                  # each chunk earlier than the one before
    across = np.concatenate([base + np.arange(count) * 0.005 for base, count in zip(bases, counts)])
    inside = 100 + np.arange(n) * 0.005
    inside[[40, 41]] = inside[[41, 40]]
    cases = {"zero": (np.zeros(n), log_times * 1e-9, "header.stamp is zero"),
             "across": (across, np.sort(across), "not in header.stamp order"),
             "inside": (inside, np.sort(inside), "not in header.stamp order")}
    for name, (stamps, expected_time, warning) in cases.items():
        path = tmp_path / f"{name}.mcap"
        write_imu_bag(path, stamps, log_times, acc)
        data = path.read_bytes()
        order = np.argsort(stamps, kind="stable") if name != "zero" else np.arange(n)
        results = []
        for general, compiled in ((False, True), (True, True), (False, False)):
            if not compiled:
                without_extension(monkeypatch)
            with pytest.warns(UserWarning, match=warning):
                results.append(mcapreader.read_bytes(data, name, ReadOptions(), general=general))
            monkeypatch.undo()
        for rec in results:
            np.testing.assert_allclose(rec.time, expected_time, atol=1e-9, rtol=0, err_msg=name)
            np.testing.assert_array_equal(rec.acc, acc[order], err_msg=name)


def test_read_threads_give_results_in_order_and_the_first_error(monkeypatch):
    import threading
    import time as clock
    monkeypatch.setattr(mcapfast, "READ_THREADS", 3)
    seen = set()

    def work(i, fail):
        seen.add(threading.get_ident())
        clock.sleep(0.002 * (i % 3))          # finish out of order
        if i in fail:
            raise ValueError(f"item {i}")
        return i * i

    assert mcapfast.in_threads(work, [(i, ()) for i in range(40)]) == [i * i for i in range(40)]
    assert len(seen) == 3
    for fail in ({7}, {5, 30}, {0, 1, 2}, {39}):
        with pytest.raises(ValueError, match=f"^item {min(fail)}$"):
            mcapfast.in_threads(work, [(i, fail) for i in range(40)])


def test_record_reader_reads_what_the_mcap_library_reads(tmp_path):
    """Schema, Channel and Metadata records, whole and damaged: the same fields as the mcap library's
    reader, or the same one-line error."""
    from mcap.records import Channel, Metadata, Schema
    ours, foreign = tmp_path / "ours.mcap", tmp_path / "foreign.mcap"
    mcapfmt.write(make_recording(n=100, meta={"device": "d", "ünïcode": "välue", "n": 3}), ours)
    write_foreign_bag(foreign, n=100)
    bodies = []
    for path in (ours, foreign):
        data = path.read_bytes()
        for opcode, _, body, end in mcapscan.scan_python(data)[3]:
            bodies.append((opcode, data[body:end]))
    assert sorted({opcode for opcode, _ in bodies}) == [mcapwire.OP_SCHEMA, mcapwire.OP_CHANNEL, mcapwire.OP_METADATA]
    rng = np.random.default_rng(2)
    cases = list(bodies)
    for opcode, body in bodies:          # a schema cut where its data begins: EndOfFile for the library
        if opcode == mcapwire.OP_SCHEMA:
            cases.append((opcode, body[:len(body) - len(Schema.read(ReadDataStream(io.BytesIO(body))).data)]))
    for opcode, body in bodies:
        for trial in range(30):
            damaged = bytearray(body)
            where = int(rng.integers(0, len(body)))
            if trial % 3 == 0:
                damaged[where] ^= int(rng.integers(1, 256))
            elif trial % 3 == 1:
                damaged[where:where + 4] = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()
            else:
                damaged = damaged[:where]
            cases.append((opcode, bytes(damaged)))
    kinds = {mcapwire.OP_SCHEMA: Schema, mcapwire.OP_CHANNEL: Channel, mcapwire.OP_METADATA: Metadata}
    outcomes = set()
    for opcode, body in cases:
        try:
            expected = kinds[opcode].read(ReadDataStream(io.BytesIO(body)))
        except Exception as exc:
            with pytest.raises(ImutoolError, match=f"^{kinds[opcode].__name__} record at byte 7 is malformed "
                                                   f"\\({type(exc).__name__}\\)$"):
                mcapwire.parse_record(opcode, body, 7)
            outcomes.add("error")
            continue
        got = mcapwire.parse_record(opcode, body, 7)
        fields = [name for name in type(got)._fields] if hasattr(got, "_fields") else list(vars(expected))
        assert {name: getattr(got, name) for name in fields} == {name: getattr(expected, name) for name in fields}
        assert set(fields) == set(vars(expected))
        outcomes.add("read here" if hasattr(got, "_fields") else "by the library")
    assert outcomes == {"error", "read here", "by the library"}


def test_chunk_groups_are_the_greedy_runs_of_at_most_the_group_size():
    def greedy(sizes):                       # the definition, one chunk at a time, in Python integers
        bounds, used = [0], 0
        for i, size in enumerate(sizes):
            if i > bounds[-1] and used + size > mcapfast.GROUP_BYTES:
                bounds.append(i)
                used = 0
            used += size
        return bounds + [len(sizes)] if sizes else [0]
    rng = np.random.default_rng(5)
    limit = mcapfast.GROUP_BYTES
    for trial in range(200):
        sizes = rng.integers(0, limit // int(rng.choice([1, 3, 60])) + 2, int(rng.integers(0, 300)), dtype=np.uint64)
        if trial % 4 == 0 and len(sizes):    # garbage sizes: past the group size, up to 2^64 - 1
            sizes[rng.integers(0, len(sizes), 3)] = np.uint64([limit, limit + 1, 2**63, 2**64 - 1][trial % 16 // 4])
        assert mcapfast.group_bounds(sizes) == greedy([int(v) for v in sizes]), trial
