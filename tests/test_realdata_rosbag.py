"""ROS bags (ROS 1 .bag, ROS 2 folders and .db3, ros1-encoded MCAP) read by imutool, checked against the
messages rosbags deserialises from the same files."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from imutool import load
from realdata_support import REALDATA, one_line_error, requires_realdata
from conftest import run_imutool

pytestmark = requires_realdata

ROS1 = REALDATA / "ros1"
PHIDGETS = ROS1 / "phidgets_imu_upside_down.bag"
SPARKFUN = ROS1 / "sparkfun_razor.bag"
ROS2_SQLITE = REALDATA / "ros2" / "sparkfun_razor_ros2_sqlite3"
ROS2_MCAP = REALDATA / "ros2" / "sparkfun_razor_ros2_mcap"


def rosbags_values(path: Path) -> dict:
    """{topic: (time s, (k, 3) vectors)} of every Imu / MagneticField message, deserialised by rosbags."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    out = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        for connection, _, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            stamp = message.header.stamp
            time = float(stamp.sec) + float(stamp.nanosec) * 1e-9
            if connection.msgtype.endswith("Imu"):
                v = message.linear_acceleration, message.angular_velocity
                row = [v[0].x, v[0].y, v[0].z, v[1].x, v[1].y, v[1].z]
            else:
                m = message.magnetic_field
                row = [m.x * 1e6, m.y * 1e6, m.z * 1e6]
            out.setdefault(connection.topic, ([], []))
            out[connection.topic][0].append(time)
            out[connection.topic][1].append(row)
    return {topic: (np.array(t), np.array(rows)) for topic, (t, rows) in out.items()}


def assert_equal_to_rosbags(recording, reference: dict, imu="/imu/data_raw", mag="/imu/mag"):
    time, rows = reference[imu]
    np.testing.assert_array_equal(recording.time, time)
    np.testing.assert_array_equal(recording.acc, rows[:, :3])
    np.testing.assert_array_equal(recording.gyr, rows[:, 3:])
    mag_time, mag_rows = reference[mag]
    np.testing.assert_array_equal(recording.mag_time, mag_time)
    np.testing.assert_allclose(recording.mag, mag_rows, rtol=1e-15, atol=0)   # NaN rows equal too


@pytest.mark.parametrize("path", [PHIDGETS, SPARKFUN, ROS2_SQLITE, ROS2_MCAP], ids=lambda p: p.name)
def test_values_equal_rosbags(path):
    assert_equal_to_rosbags(load(path), rosbags_values(path))


def test_bare_db3_file_reads_like_its_folder():
    db3 = next(ROS2_SQLITE.glob("*.db3"))
    np.testing.assert_array_equal(load(db3).acc, load(ROS2_SQLITE).acc)


def test_phidgets_keeps_the_nan_magnetometer_messages_and_notes_them():
    recording = load(PHIDGETS)
    bad = np.isnan(recording.mag).any(axis=1).sum()
    assert bad == 6990                         # the README's count, from rosbags
    assert any("6990 of 13964" in note for note in recording.meta["notes"])


@pytest.mark.parametrize("path", sorted(ROS1.glob("*.bag")) + sorted((REALDATA / "ros2").iterdir()),
                         ids=lambda p: p.name)
def test_info_reads_every_bag_without_options(path):
    proc = run_imutool("info", path, "--json", check=True)
    summary = json.loads(proc.stdout)
    reference = rosbags_values(path)
    assert summary["samples"] == len(reference["/imu/data_raw"][0])
    assert summary["mag_samples"] == len(reference["/imu/mag"][0])
    assert summary["meta"]["topics"]["imu"] == "/imu/data_raw"
    text = run_imutool("info", path, check=True).stdout.decode()
    assert "/imu/data_raw" in text and "/imu/mag" in text      # info says what it read


def copy_bag(source: Path, dest: Path, compression=None, rename=None, transform=None):
    """Rewrite a ROS 1 bag with rosbags' writer (``compression`` 'bz2'/'lz4'), topics renamed by ``rename``
    {old: [new, …]} and raw messages changed by ``transform(new_topic, raw)``."""
    from rosbags.rosbag1 import Reader, Writer
    rename = rename or {}
    if dest.exists():
        dest.unlink()
    writer = Writer(dest)
    if compression:
        writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    with Reader(source) as reader, writer:
        targets = {}
        for c in reader.connections:
            for topic in rename.get(c.topic, [c.topic]):
                targets.setdefault(c.id, []).append(
                    (topic, writer.add_connection(topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)))
        for c, timestamp, raw in reader.messages():
            for topic, conn in targets[c.id]:
                writer.write(conn, timestamp, transform(topic, raw) if transform else raw)


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_rewritten_bags_read_the_same(tmp_path, compression):
    dest = tmp_path / "razor.bag"
    copy_bag(SPARKFUN, dest, compression)
    assert_equal_to_rosbags(load(dest), rosbags_values(dest))
    assert_equal_to_rosbags(load(dest), rosbags_values(SPARKFUN))


def negate_vectors(topic, raw):
    """The same message with linear_acceleration (Imu) or magnetic_field (MagneticField) negated."""
    data = bytearray(raw)
    frame_len = int.from_bytes(data[12:16], "little")
    start = 16 + frame_len + (8 * (4 + 9 + 3 + 9) if len(raw) > 16 + frame_len + 96 else 0)
    values = np.frombuffer(bytes(data[start:start + 24]), "<f8")
    data[start:start + 24] = (-values).tobytes()
    return bytes(data)


def test_magnetometer_next_to_the_chosen_imu(tmp_path):
    dest = tmp_path / "two.bag"
    copy_bag(SPARKFUN, dest, rename={"/imu/data_raw": ["/ardrone/imu", "/front/imu"],
                                     "/imu/mag": ["/ardrone/mag", "/front/mag"]},
             transform=lambda topic, raw: negate_vectors(topic, raw) if topic.startswith("/front") else raw)
    reference = rosbags_values(dest)
    for ns in ("ardrone", "front"):
        recording = load(dest, imu_topic=f"/{ns}/imu")
        assert_equal_to_rosbags(recording, reference, f"/{ns}/imu", f"/{ns}/mag")
        assert recording.meta["topics"]["mag"] == f"/{ns}/mag"
    one_line_error(run_imutool("convert", dest, tmp_path / "one.csv"), "several IMU topics", "--imu-topic",
                   "/ardrone/imu")     # one recording: which IMU? (info lists both: a rig, issue 14)
    one_line_error(run_imutool("info", dest, "--imu-topic", "/nope"), "/nope", "/front/imu")


def with_frame(raw: bytes, frame: bytes) -> bytes:
    """A ROS 1 message with its header's frame_id replaced."""
    flen = int.from_bytes(raw[12:16], "little")
    return raw[:12] + len(frame).to_bytes(4, "little") + frame + raw[16 + flen:]


def test_magnetometer_by_frame_id_when_the_namespaces_do_not_say(tmp_path):
    dest = tmp_path / "frames.bag"     # Imu frame '/imu'; /mag_a in 'other', /mag_b in 'imu' (no slash)
    frames = {"/mag_a": b"other", "/mag_b": b"imu"}
    copy_bag(SPARKFUN, dest, rename={"/imu/mag": ["/mag_a", "/mag_b"]},
             transform=lambda topic, raw: with_frame(raw, frames[topic]) if topic in frames else raw)
    recording = load(dest)
    assert recording.meta["topics"]["mag"] == "/mag_b"
    assert_equal_to_rosbags(recording, rosbags_values(dest), mag="/mag_b")
    frames["/mag_a"] = b"/imu"           # both next to the IMU now: the user has to choose
    copy_bag(SPARKFUN, dest, rename={"/imu/mag": ["/mag_a", "/mag_b"]},
             transform=lambda topic, raw: with_frame(raw, frames[topic]) if topic in frames else raw)
    one_line_error(run_imutool("info", dest), "several magnetometer topics", "--mag-topic")
    assert load(dest, mag_topic="/mag_a").meta["topics"]["mag"] == "/mag_a"


def test_ros1_mcap_reads_like_the_bag(tmp_path):
    """MCAP with ros1 message encoding, written as `mcap convert` does (ros1msg schemas, raw ROS 1 bytes)."""
    from mcap.writer import Writer
    from rosbags.rosbag1 import Reader
    dest = tmp_path / "phidgets.mcap"
    with open(dest, "wb") as stream, Reader(PHIDGETS) as reader:
        writer = Writer(stream)
        writer.start()
        channels = {}
        for c in reader.connections:
            schema = writer.register_schema(c.msgtype.replace("/msg/", "/"), "ros1msg", c.msgdef.data.encode())
            channels[c.id] = writer.register_channel(c.topic, "ros1", schema)
        for c, timestamp, raw in reader.messages():
            writer.add_message(channels[c.id], timestamp, raw, timestamp)
        writer.finish()
    recording = load(dest)
    assert_equal_to_rosbags(recording, rosbags_values(PHIDGETS))
    assert recording.meta["format"] == "mcap (ros1)"
    proc = run_imutool("info", dest, "--json", check=True)
    assert json.loads(proc.stdout)["samples"] == 13964


def test_truncated_bag_reads_the_complete_chunks(tmp_path):
    cut = tmp_path / "cut.bag"
    data = PHIDGETS.read_bytes()
    cut.write_bytes(data[:len(data) * 6 // 10])
    with pytest.warns(UserWarning, match="truncated bag"):
        recording = load(cut)
    full = load(PHIDGETS)
    n = len(recording)
    assert 0.3 * len(full) < n < 0.7 * len(full)
    np.testing.assert_array_equal(recording.acc, full.acc[:n])
    np.testing.assert_array_equal(recording.time, full.time[:n])
    proc = run_imutool("info", cut, check=True)
    assert "imutool: warning:" in proc.stderr and "truncated" in proc.stderr


def test_a_schema_without_the_needed_fields_is_one_line_naming_topic_and_field(tmp_path):
    from rosbags.rosbag1 import Writer
    dest = tmp_path / "odd.bag"
    definition = ("geometry_msgs/Vector3 angular_velocity\ngeometry_msgs/Vector3 linear_acceleration\n"
                  + "=" * 80 + "\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n")   # no header
    with Writer(dest) as writer:
        conn = writer.add_connection("/odd/imu", "sensor_msgs/msg/Imu", msgdef=definition, md5sum="0" * 32)
        writer.write(conn, 1, bytes(48))
    line = one_line_error(run_imutool("info", dest), str(dest), "/odd/imu", "header")
    assert len(line) < 300


def test_binary_files_are_routed_by_content_and_never_echoed(tmp_path):
    misnamed = tmp_path / "phidgets.csv"
    shutil.copy(PHIDGETS, misnamed)
    assert len(load(misnamed)) == 13964                  # the #ROSBAG magic decides, not the suffix
    junk = tmp_path / "junk"
    junk.write_bytes(bytes(range(256)) * 8)
    line = one_line_error(run_imutool("info", junk), str(junk), "binary", ".bag")
    assert "\\x" not in line and all(ch.isprintable() for ch in line)


def test_a_directory_without_metadata_yaml_says_what_a_bag_folder_needs(tmp_path):
    one_line_error(run_imutool("info", tmp_path), "metadata.yaml")


def test_errors_stay_on_one_line_at_80_columns(tmp_path):
    import os
    import subprocess
    from conftest import imutool_command
    long_name = tmp_path / ("x" * 60 + ".bag")
    long_name.write_bytes(b"#ROSBAG V1.2\n" + bytes(100))
    proc = subprocess.run(imutool_command() + ["info", str(long_name)], capture_output=True,
                          env=dict(os.environ, COLUMNS="80"), text=True)
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "ROS 1 bag v2.0" in proc.stderr


def test_fuse_and_convert_take_a_bag(tmp_path):
    out = tmp_path / "razor.csv"
    run_imutool("convert", SPARKFUN, out, check=True)
    converted = load(out)
    np.testing.assert_allclose(converted.acc, load(SPARKFUN).acc, rtol=1e-12)
    orientation = tmp_path / "orientation.csv"
    run_imutool("fuse", SPARKFUN, "-o", orientation, check=True)
    assert len(orientation.read_text().splitlines()) == 2144 + 1


@pytest.mark.parametrize("storage", ["SQLITE3", "MCAP"])
def test_ros2_bag_with_two_imus_picks_the_magnetometer_beside_the_chosen_one(tmp_path, storage):
    """A ROS 2 bag written by rosbags (sqlite3 and mcap storage) with the razor's messages on two
    namespaces; the cdr MCAP inside is also read on its own (imutool's fast MCAP path)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_HUMBLE)
    dest = tmp_path / "bag"
    with Reader(ROS2_SQLITE) as reader, Writer(dest, version=9,
                                                storage_plugin=getattr(StoragePlugin, storage)) as writer:
        targets = {c.id: [writer.add_connection(f"/{ns}{c.topic[4:]}", c.msgtype, typestore=store)
                          for ns in ("ardrone", "front")] for c in reader.connections}
        for c, timestamp, raw in reader.messages():
            for target in targets[c.id]:
                writer.write(target, timestamp, raw)
    paths = [dest] + sorted(dest.glob("*.mcap"))
    for path in paths:
        recording = load(path, imu_topic="/front/data_raw")
        assert recording.meta.get("topics", {}).get("mag", recording.meta.get("mcap", {}).get("mag_topic")) \
            == "/front/mag"
        np.testing.assert_array_equal(recording.mag, load(ROS2_SQLITE).mag)
        # a bag's (and an MCAP's) IMU topics are a rig: info lists them (issue 14)
        assert "2 IMUs: ardrone, front" in run_imutool("info", path, check=True).stdout.decode()


def test_read_only_formats_are_refused_as_outputs_and_pipes(tmp_path):
    out = tmp_path / "out.bag"
    one_line_error(run_imutool("convert", SPARKFUN, out), str(out), "writes only .csv and .mcap")
    assert not out.exists()
    one_line_error(run_imutool("info", "-", input=SPARKFUN.read_bytes()), "pipe", "give the file itself")


def test_a_damaged_frame_id_length_is_one_line(tmp_path):
    """fuzz.py seed 22 input 14640: a frame_id length of 2.9e9 in an Imu message made numpy try a 2.9 GB string
    field (a TypeError traceback); no message can be longer than itself."""
    def damage(topic, raw):
        return raw if topic != "/imu/data_raw" else raw[:12] + (2903628368).to_bytes(4, "little") + raw[16:]

    dest = tmp_path / "damaged.bag"
    copy_bag(SPARKFUN, dest, transform=damage)
    one_line_error(run_imutool("info", dest), str(dest), "/imu/data_raw", "frame_id of 2903628368 bytes")


def test_a_damaged_bz2_chunk_is_one_line_naming_it(tmp_path):
    """imutool's bzip2 decoder refuses the chunk (its CRC fails), libbz2 then says what is wrong."""
    from imutool.formats.rosbag import _Ros1Bag
    data = bytearray(PHIDGETS.read_bytes())
    chunk = _Ros1Bag(bytes(data), "phidgets").chunks[3]
    data[chunk.start + chunk.length // 2] ^= 0x10
    dest = tmp_path / "damaged.bag"
    dest.write_bytes(bytes(data))
    one_line_error(run_imutool("info", dest), str(dest), f"chunk at byte {chunk.start} is corrupt")


def test_chunks_come_in_order_with_a_bounded_read_ahead(monkeypatch):
    """Decompression runs in threads ahead of the reader, but never more than READ_AHEAD chunks per thread
    ahead of the one being read (what bounds the memory), and the reader gets them in bag order."""
    import random
    import threading
    import time

    from imutool.formats import rosbag
    monkeypatch.setattr(rosbag, "READ_THREADS", 3)
    started, lock, rng = [], threading.Lock(), random.Random(5)

    def work(item):
        with lock:
            started.append(item)
        time.sleep(rng.random() * 0.003)
        return item * 10

    taken, ahead = [], 0
    for k, result in enumerate(rosbag._in_order(work, list(range(40)))):
        ahead = max(ahead, len(started) - (k + 1))
        assert len(started) <= k + 1 + 3 * rosbag.READ_AHEAD
        taken.append(result)
        time.sleep(0.002 * (k % 3))
    assert taken == [10 * item for item in range(40)] and sorted(started) == list(range(40))
    assert ahead > 0                          # the threads did run ahead of the reader


def test_long_bz2_bag_equals_rosbags(tmp_path):
    """Many bz2 chunks (each two bzip2 blocks), decompressed in threads: every value as rosbags reads it."""
    from rosbags.rosbag1 import Reader, Writer
    dest = tmp_path / "long.bag"
    writer = Writer(dest)
    writer.set_compression(Writer.CompressionFormat.BZ2)
    with Reader(PHIDGETS) as reader, writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
                 for c in reader.connections}
        messages = list(reader.messages())
        for copy in range(3):
            for c, timestamp, raw in messages:
                sec = int.from_bytes(raw[4:8], "little") + copy * 1000
                writer.write(conns[c.id], timestamp + copy * 10**12, raw[:4] + sec.to_bytes(4, "little") + raw[8:])
    assert len([c for c in rosbag_chunks(dest) if c.compression == "bz2"]) > 20
    assert_equal_to_rosbags(load(dest), rosbags_values(dest))


def rosbag_chunks(path):
    from imutool.formats.rosbag import _Ros1Bag
    return _Ros1Bag(path.read_bytes(), str(path)).chunks
