"""Damaged MCAP files: real imutool-written (and mcap_ros2-written) bytes edited where the mcap library's
reader says the structures are (message indexes, chunks, CRCs, schemas); imutool must read what the
records hold and warn with the numbers. The samples are compared with the recording that was written;
the chunks' contents with the mcap library's own reading of the undamaged file."""

import io
import re
import struct
import warnings
import zlib

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Message
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from imutool.errors import ImutoolError
from imutool.formats import ReadOptions
from imutool.formats import mcap as mcapfmt
from imutool.formats.mcap import reader as mcapreader

from conftest import run_imutool
from test_mcap import FOREIGN_IMU, make_recording, without_extension, write_foreign_bag

N = 500   # IMU samples (200 Hz) + 125 magnetometer samples: 3 chunks


@pytest.fixture(params=["compiled", "numpy"])
def decode(request, monkeypatch):
    """Every test on both decodes: the C extension's and the numpy/Python fallback."""
    if request.param == "numpy":
        without_extension(monkeypatch)
    return request.param


def written(tmp_path):
    """An imutool-written recording, its bytes, and the mcap library's summary of them."""
    rec = make_recording(n=N)
    path = tmp_path / "rec.mcap"
    mcapfmt.write(rec, path)
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert len(summary.chunk_indexes) >= 3
    return rec, data, summary


def channel_id(summary, topic):
    return next(c.id for c in summary.channels.values() if c.topic == topic)


def chunk_messages(data, index):
    """The Message records of one chunk, by the mcap library (log_time ns, channel id)."""
    stream = io.BytesIO(data)
    stream.seek(index.chunk_start_offset + 9)
    return [(r.log_time, r.channel_id) for r in breakup_chunk(Chunk.read(ReadDataStream(stream)))
            if isinstance(r, Message)]


def read(data):
    """imutool's read of ``data`` and the warnings it gave (text)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = mcapreader.read_bytes(data, "damaged.mcap", ReadOptions())
    return rec, [str(w.message) for w in caught]


def index_record(data, summary, chunk, topic):
    """(position, pairs as an (n, 2) uint64 array) of the message index of ``topic`` after chunk ``chunk``."""
    at = summary.chunk_indexes[chunk].message_index_offsets[channel_id(summary, topic)]
    opcode, length, channel, pairs_length = struct.unpack_from("<BQHI", data, at)
    assert opcode == 0x07 and pairs_length == length - 6
    return at, np.frombuffer(data, "<u8", pairs_length // 8, at + 15).reshape(-1, 2).copy()


def with_index(data, at, pairs):
    """``data`` with the message index at ``at`` replaced by one holding ``pairs`` (its lengths fixed)."""
    old_length = struct.unpack_from("<Q", data, at + 1)[0]
    channel = struct.unpack_from("<H", data, at + 9)[0]
    body = pairs.astype("<u8").tobytes()
    record = struct.pack("<BQHI", 0x07, 6 + len(body), channel, len(body)) + body
    return data[:at] + record + data[at + 9 + old_length:]


def assert_same_samples(rec, expected, keep=None):
    keep = np.ones(len(expected), bool) if keep is None else keep
    np.testing.assert_allclose(rec.time, expected.time[keep], atol=1e-9, rtol=0)   # stamps are whole ns
    np.testing.assert_array_equal(rec.acc, expected.acc[keep])
    np.testing.assert_array_equal(rec.gyr, expected.gyr[keep])


def test_a_removed_index_entry_loses_no_sample(tmp_path, decode):
    rec, data, summary = written(tmp_path)
    at, pairs = index_record(data, summary, 1, "/imu/data_raw")
    back, notes = read(with_index(data, at, np.delete(pairs, 7, axis=0)))
    assert_same_samples(back, rec)
    assert any(re.fullmatch(r"damaged\.mcap: the message indexes of /imu/data_raw disagree with the chunk records: "
                            rf"they list {N - 1} messages, the records hold {N} \(1 not listed, 0 listed twice or "
                            r"not a /imu/data_raw message\); read the records", note) for note in notes), notes


def test_a_duplicated_index_offset_duplicates_no_sample(tmp_path, decode):
    rec, data, summary = written(tmp_path)
    at, pairs = index_record(data, summary, 0, "/imu/data_raw")
    pairs[11] = pairs[10]                               # same length: only the index and the data CRC change
    back, notes = read(with_index(data, at, pairs))
    assert_same_samples(back, rec)
    assert len(np.unique(back.time)) == N
    assert f"damaged.mcap: the message indexes of /imu/data_raw disagree with the chunk records: they list {N} " \
           f"messages, the records hold {N} (1 not listed, 1 listed twice or not a /imu/data_raw message); read " \
           "the records" in notes
    assert any(note.startswith("damaged.mcap: the data section fails its CRC") for note in notes), notes


def test_a_removed_chunk_is_warned_with_the_statistics_count(tmp_path, decode):
    rec, data, summary = written(tmp_path)
    index = summary.chunk_indexes[1]
    lost = chunk_messages(data, index)
    imu = channel_id(summary, "/imu/data_raw")
    lost_imu = sorted(t for t, c in lost if c == imu)
    start = index.chunk_start_offset
    damaged = data[:start] + data[start + index.chunk_length + index.message_index_length:]
    back, notes = read(damaged)
    keep = ~np.isin(np.round(rec.time * 1e9).astype(np.int64), lost_imu)
    assert 0 < (~keep).sum() == len(lost_imu) < N
    assert_same_samples(back, rec, keep)
    count = len(summary.chunk_indexes)
    assert f"damaged.mcap: the Statistics record counts {N} /imu/data_raw messages, the chunk records hold " \
           f"{N - len(lost_imu)} ({len(lost_imu)} missing)" in notes
    assert f"damaged.mcap: the chunk index lists {count} chunks, the data section holds {count - 1} (1 missing)" in notes
    removed = index.chunk_length + index.message_index_length
    assert any(re.fullmatch(rf"damaged\.mcap: the Footer says the summary begins at byte \d+, it begins at byte \d+ "
                            rf"\(after the DataEnd record\): {removed} bytes were cut out", note) for note in notes), notes
    lost_mag = len(lost) - len(lost_imu)
    assert f"damaged.mcap: the Statistics record counts {len(rec.mag_time)} /imu/mag messages, the chunk records " \
           f"hold {len(rec.mag_time) - lost_mag} ({lost_mag} missing)" in notes


def test_a_corrupt_chunk_is_skipped_with_what_its_index_lists(tmp_path, decode):
    rec, data, summary = written(tmp_path)
    index = summary.chunk_indexes[1]
    lost = chunk_messages(data, index)
    imu = channel_id(summary, "/imu/data_raw")
    damaged = bytearray(data)
    damaged[index.chunk_start_offset + index.chunk_length // 2] ^= 0x55     # inside the compressed records
    back, notes = read(bytes(damaged))
    keep = ~np.isin(np.round(rec.time * 1e9).astype(np.int64), [t for t, c in lost if c == imu])
    assert_same_samples(back, rec, keep)
    n_imu = sum(c == imu for _, c in lost)
    pattern = (rf"damaged\.mcap: chunk at byte {index.chunk_start_offset} is corrupt \(.+\): skipped it and the "
               rf"messages its index lists \({n_imu} /imu/data_raw, {len(lost) - n_imu} /imu/mag\)")
    assert any(re.fullmatch(pattern, note) for note in notes), notes
    assert not any("Statistics" in note for note in notes)    # the loss is the one already said


def test_a_wrong_chunk_crc_of_a_foreign_bag(tmp_path, decode):
    """mcap_ros2's writer puts no checksum in its zstd frames: the chunk CRC is what is checked."""
    path = tmp_path / "foreign.mcap"
    (t_imu, acc, _), _ = write_foreign_bag(path, n=600, chunk_size=8192)
    data = bytearray(path.read_bytes())
    index = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes[2]
    crc_at = index.chunk_start_offset + 9 + 24
    data[crc_at] ^= 0xFF
    with pytest.raises(CRCValidationError):      # the mcap library sees the same damage
        for _ in StreamReader(io.BytesIO(bytes(data)), validate_crcs=True).records:
            pass
    back, notes = read(bytes(data))
    assert any(re.fullmatch(rf"damaged\.mcap: chunk at byte {index.chunk_start_offset} is corrupt \(CRC mismatch\): "
                            r"skipped it and the messages its index lists \(\d+ /sensors/imu, \d+ /sensors/magnetometer\)",
                            note) for note in notes), notes
    kept = np.isin(t_imu, back.time)
    assert 0 < (~kept).sum() < len(t_imu)
    np.testing.assert_array_equal(back.acc, acc[kept])


def test_the_data_section_crc_is_what_the_mcap_library_checks(tmp_path):
    """imutool's three writers: the DataEnd CRC is not 0 and the mcap library validates it (and every chunk
    CRC); a flipped byte outside the chunks is caught by the library and warned by imutool."""
    from imutool.orientation import Orientation
    rec = make_recording(n=N)
    paths = [tmp_path / name for name in ("rec.mcap", "live.mcap", "ori.mcap")]
    mcapfmt.write(rec, paths[0])
    with mcapfmt.RecordingWriter(paths[1], meta={"device": "x"}) as live:
        live.add_imu(rec.time, rec.acc, rec.gyr)
    mcapfmt.write_orientation(Orientation(rec.time, np.tile([1.0, 0, 0, 0], (N, 1)), frame="enu"), paths[2])
    for path in paths:
        data = path.read_bytes()
        records = list(StreamReader(io.BytesIO(data), validate_crcs=True).records)   # raises on a mismatch
        (data_end,) = [r for r in records if isinstance(r, DataEnd)]
        assert data_end.data_section_crc != 0
        at = data.rindex(b"\x0f\x04\x00\x00\x00\x00\x00\x00\x00" + struct.pack("<I", data_end.data_section_crc))
        assert zlib.crc32(data[:at]) == data_end.data_section_crc      # the spec: every byte before DataEnd
    data = bytearray(paths[0].read_bytes())
    name = data.index(b"test-board")           # the metadata record (Recording.meta), outside every chunk
    data[name] = ord("T")
    with pytest.raises(CRCValidationError):
        list(StreamReader(io.BytesIO(bytes(data)), validate_crcs=True).records)
    back, notes = read(bytes(data))
    assert_same_samples(back, rec)
    assert len(notes) == 1 and re.fullmatch(r"damaged\.mcap: the data section fails its CRC \(DataEnd says [0-9a-f]{8}, "
                                            r"the bytes give [0-9a-f]{8}\): the file is damaged; every chunk read "
                                            r"passed its own checksum", notes[0]), notes
    assert back.meta["device"] == "Test-board"


def test_a_chunk_the_chunk_index_does_not_list_is_read(tmp_path):
    """One ChunkIndex record taken out of the summary (the Footer's summary CRC made right again)."""
    rec, data, summary = written(tmp_path)
    footer = len(data) - 8 - 29
    start = struct.unpack_from("<Q", data, footer + 9)[0]
    pos, spans = start, []
    while pos < footer:                         # the summary's records: (opcode, start, end)
        opcode, length = struct.unpack_from("<BQ", data, pos)
        spans.append((opcode, pos, pos + 9 + length))
        pos += 9 + length
    _, cut_from, cut_to = [s for s in spans if s[0] == 0x08][1]
    damaged = bytearray(data[:cut_from] + data[cut_to:])
    footer -= cut_to - cut_from
    struct.pack_into("<Q", damaged, footer + 17, struct.unpack_from("<Q", damaged, footer + 17)[0] - (cut_to - cut_from))
    struct.pack_into("<I", damaged, footer + 25, zlib.crc32(damaged[start:footer + 25]))
    back, notes = read(bytes(damaged))
    assert_same_samples(back, rec)
    count = len(summary.chunk_indexes)
    assert notes == [f"damaged.mcap: the chunk index lists {count - 1} of the {count} chunks in the data section "
                     f"(read all {count})"]


def test_damaged_statistics_are_not_trusted(tmp_path):
    rec, data, summary = written(tmp_path)
    damaged = bytearray(data)
    said = struct.pack("<HQ", channel_id(summary, "/imu/data_raw"), N)
    at = damaged.rindex(said)                   # Statistics.channel_message_counts, in the summary
    damaged[at + 2:at + 10] = struct.pack("<Q", N + 3)
    back, notes = read(bytes(damaged))
    assert_same_samples(back, rec)
    assert notes == ["damaged.mcap: the summary section fails its CRC: its message counts and chunk index were not "
                     "checked"]


def test_an_intact_file_gives_no_warning(tmp_path, decode):
    rec, data, _ = written(tmp_path)
    back, notes = read(data)
    assert notes == []
    assert_same_samples(back, rec)


def test_the_cli_warns_with_numbers_and_exits_0(tmp_path):
    rec, data, summary = written(tmp_path)
    at, pairs = index_record(data, summary, 2, "/imu/data_raw")
    path = tmp_path / "damaged.mcap"
    path.write_bytes(with_index(data, at, pairs[:-2]))
    proc = run_imutool("info", path)
    assert proc.returncode == 0, proc.stderr
    assert f"imutool: warning: {path}: the message indexes of /imu/data_raw disagree with the chunk records: they " \
           f"list {N - 2} messages, the records hold {N} (2 not listed" in proc.stderr
    assert str(N) in proc.stdout.decode()


# ------------------------------------------------------------------------------------- schemas


IMU_WITHOUT_HEADER = FOREIGN_IMU.replace("std_msgs/Header header\n", "", 1)


def test_an_imu_schema_without_a_header_is_one_line_naming_the_topic(tmp_path):
    path = tmp_path / "noheader.mcap"
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream)
        schema = writer.register_msgdef("sensor_msgs/msg/Imu", IMU_WITHOUT_HEADER)
        for i in range(20):
            writer.write_message("/robot/imu", schema, {"linear_acceleration": {"x": 1.0, "y": 0.0, "z": 9.8}},
                                 log_time=i * 5_000_000)
        writer.finish()
    proc = run_imutool("info", path)
    assert proc.returncode == 1
    assert proc.stderr == (f"imutool: error: {path}: /robot/imu: its sensor_msgs/msg/Imu schema (Schema record 1) has "
                           "no header; its first field is 'geometry_msgs/Quaternion orientation'\n")


def test_a_damaged_schema_definition_is_one_line_naming_the_record(tmp_path, capfd):
    """A foreign bag whose frame_ids vary (read by the mcap library's reader and mcap_ros2's parser) with
    one field name of its Imu definition made invalid; mcap_ros2's parser prints to stdout: kept off it."""
    path = tmp_path / "frames.mcap"
    write_foreign_bag(path, frame_ids=["a", "imu_link_long_name"], n=200)
    data = path.read_bytes()
    assert b"Vector3 linear_acceleration\n" in data         # the schema record (not compressed)
    data = data.replace(b"Vector3 linear_acceleration\n", b"Vector3 linear acceleration\n")
    with pytest.raises(ImutoolError) as raised:
        mcapreader.read_bytes(data, "frames.mcap", ReadOptions())
    message = str(raised.value)
    assert re.match(r"Schema record \d+ \(sensor_msgs/msg/Imu\) of /sensors/imu cannot be parsed \(\w+: ", message)
    assert "\n" not in message
    assert capfd.readouterr().out == ""


# ------------------------------------------------------------------------------------- other encodings


def test_ros1_encoded_imu_channels_raise_unsupported_encoding(tmp_path):
    """What ``mcap convert`` makes of a ROS 1 bag: sensor_msgs/Imu schemas (ros1msg), ros1 messages."""
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as stream:
        writer = McapWriter(stream)
        writer.start(profile="ros1", library="test")
        schema = writer.register_schema("sensor_msgs/Imu", "ros1msg", b"Header header\ngeometry_msgs/Vector3 x\n")
        channel = writer.register_channel("/imu/data", "ros1", schema)
        writer.add_message(channel, log_time=1, publish_time=1, data=bytes(300))
        writer.finish()
    with pytest.raises(mcapfmt.UnsupportedEncoding) as raised:
        mcapfmt.read(path)
    assert isinstance(raised.value, ImutoolError)
    assert raised.value.topics == ["/imu/data"] and raised.value.encodings == ["ros1"]
    assert str(raised.value) == (f"{path}: /imu/data [sensor_msgs/Imu]: ros1 messages; imutool reads MCAP messages "
                                 "encoded as cdr (ROS 2)")


def test_a_record_running_past_its_chunk_keeps_the_records_before_it(tmp_path, decode):
    """An uncompressed chunk (mcap_ros2's writer, no CRC) in which one Message record's length is made too
    long: the messages before it are read, the loss is warned."""
    from mcap.writer import CompressionType
    path = tmp_path / "plain.mcap"
    with open(path, "wb") as stream:
        writer = Ros2Writer(stream, chunk_size=4096, compression=CompressionType.NONE, enable_crcs=False)
        schema = writer.register_msgdef("sensor_msgs/msg/Imu", FOREIGN_IMU)
        for i in range(300):
            header = {"stamp": {"sec": 100, "nanosec": i * 5_000_000}, "frame_id": "imu"}
            writer.write_message("/imu", schema, {"header": header, "linear_acceleration": {"x": float(i)}},
                                 log_time=i * 5_000_000)
        writer.finish()
    data = bytearray(path.read_bytes())
    index = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes[1]
    in_chunk = chunk_messages(bytes(data), index)
    records_at = index.chunk_start_offset + 9 + 40 + 0     # uncompressed: compression name ""
    at, pairs = index_record(bytes(data), make_reader(io.BytesIO(bytes(data))).get_summary(), 1, "/imu")
    broken = int(pairs[5, 1])                               # the 6th message of the chunk
    struct.pack_into("<Q", data, records_at + broken + 1, 2**40)
    back, notes = read(bytes(data))
    before = [t for t, _ in in_chunk][:5]
    expected = [i for i in range(300) if i * 5_000_000 not in {t for t, _ in in_chunk} or i * 5_000_000 in before]
    np.testing.assert_array_equal(back.acc[:, 0], expected)
    assert f"damaged.mcap: chunk at byte {index.chunk_start_offset} is malformed (a record at offset {broken} runs " \
           "past its end): read the records before it" in notes
    assert f"damaged.mcap: the message indexes of /imu disagree with the chunk records: they list 300 messages, " \
           f"the records hold {300 - len(in_chunk) + 5} (0 not listed, {len(in_chunk) - 5} listed twice or not a " \
           "/imu message); read the records" in notes


def test_a_cut_file_whose_last_chunk_is_corrupt_keeps_the_chunks_before(tmp_path, decode):
    """A recorder killed in the middle of a chunk's message indexes (the chunk is then walked, not indexed),
    and that chunk damaged too: the chunks before it are read, both are warned."""
    rec, data, summary = written(tmp_path)
    last = summary.chunk_indexes[-1]
    lost = {t for t, c in chunk_messages(data, last) if c == channel_id(summary, "/imu/data_raw")}
    damaged = bytearray(data[:last.chunk_start_offset + last.chunk_length + 20])   # cut inside its indexes
    damaged[last.chunk_start_offset + last.chunk_length // 2] ^= 0x55
    back, notes = read(bytes(damaged))
    keep = ~np.isin(np.round(rec.time * 1e9).astype(np.int64), list(lost))
    assert_same_samples(back, rec, keep)
    assert any(re.fullmatch(rf"damaged\.mcap: chunk at byte {last.chunk_start_offset} is corrupt \(.+\): skipped it",
                            note) for note in notes), notes
    assert any(note.startswith("damaged.mcap: truncated MCAP file") for note in notes), notes


def test_compiled_and_python_chunk_walks_agree():
    """_mcapfast.walk and walk_records_python on hand-made chunk records, whole and cut or damaged."""
    from imutool.formats.mcap import scan as mcapscan
    if mcapscan._mcapfast is None:
        pytest.skip("the _mcapfast extension is not built")

    def record(opcode, body):
        return bytes([opcode]) + len(body).to_bytes(8, "little") + body

    pieces = [record(0x03, b"\x01\x00schema"), record(0x05, b"\x02\x00" + bytes(30)), record(0x04, b"\x02\x00x"),
              record(0x05, b"\x07\x00" + bytes(5)), record(0x05, b"\x02\x00"), record(0x05, b"\x09"),
              record(0x01, b"header")]
    at = np.cumsum([0] + [len(piece) for piece in pieces])    # where each record starts
    whole = b"".join(pieces)
    rng = np.random.default_rng(2)
    cases = [whole, b"", whole[:-3], whole + b"\x05\x00", whole[:20] + b"\xff" * 8 + whole[28:]]
    for _ in range(200):
        damaged = bytearray(whole)
        damaged[int(rng.integers(len(whole)))] = int(rng.integers(256))
        cases.append(bytes(damaged[:int(rng.integers(len(whole) + 1))]))
    for records in cases:
        compiled = mcapscan.walk_records(records)
        assert compiled == mcapscan.walk_records_python(records)
    assert mcapscan.walk_records(whole) == ({2: [at[1], at[4]], 7: [at[3]]},       # a 1-byte message has no channel
                                            [(0x03, at[0] + 9, at[1]), (0x04, at[2] + 9, at[3])], None)


def top_records(data):
    """(opcode, record bytes) of each top-level record between the magics, by the mcap spec's framing."""
    pos, out = 8, []
    while pos < len(data) - 8:
        length = struct.unpack_from("<Q", data, pos + 1)[0]
        out.append((data[pos], data[pos:pos + 9 + length]))
        pos += 9 + length
    assert pos == len(data) - 8
    return out


def with_footer_moved(data, before_chunk: int):
    """``data`` with its Footer record moved in front of its ``before_chunk``-th Chunk record."""
    records = top_records(data)
    footer = next(r for r in records if r[0] == 0x02)
    records.remove(footer)
    chunks = [k for k, (opcode, _) in enumerate(records) if opcode == 0x06]
    records.insert(chunks[before_chunk], footer)
    return data[:8] + b"".join(r for _, r in records) + data[-8:]


def test_a_footer_moved_into_the_middle_still_reads_every_chunk(tmp_path, decode):
    """benchmarks/fuzz.py (seed 14, #28574): a Footer moved into the middle hid the chunks after it and
    the summary; 245 of 4,288 messages were read without a warning."""
    rec, data, summary = written(tmp_path)
    back, notes = read(with_footer_moved(data, 1))
    assert_same_samples(back, rec)
    assert len(back.mag_time) == len(rec.mag_time)
    assert "damaged.mcap: the file does not end with a Footer: its Statistics and chunk index were found by " \
           "walking every record" in notes
    assert any(note.startswith("damaged.mcap: the data section fails its CRC") for note in notes), notes
    assert not any("Statistics record counts" in note for note in notes), notes    # every message read


def test_a_footer_moved_and_a_chunk_cut_out_are_warned_with_the_statistics_count(tmp_path, decode):
    """The Statistics record found by the walk is checked against what the chunks hold."""
    rec, data, summary = written(tmp_path)
    index = summary.chunk_indexes[2]
    lost_imu = sorted(t for t, c in chunk_messages(data, index) if c == channel_id(summary, "/imu/data_raw"))
    start = index.chunk_start_offset
    cut = data[:start] + data[start + index.chunk_length + index.message_index_length:]
    back, notes = read(with_footer_moved(cut, 1))
    keep = ~np.isin(np.round(rec.time * 1e9).astype(np.int64), lost_imu)
    assert_same_samples(back, rec, keep)
    assert f"damaged.mcap: the Statistics record counts {N} /imu/data_raw messages, the chunk records hold " \
           f"{N - len(lost_imu)} ({len(lost_imu)} missing)" in notes
