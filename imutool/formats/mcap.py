"""MCAP recordings, written and read as ROS 2 bags (DESIGN §4; user documentation in docs/mcap.md).

Written: ``/imu/data_raw`` sensor_msgs/msg/Imu (acc m/s², gyr rad/s, orientation_covariance[0] = -1 as
REP-145 asks when there is no orientation) and ``/imu/mag`` sensor_msgs/msg/MagneticField (**tesla** on the
wire, µT inside imutool), frame_id ``imu_link``, CDR little-endian, ``ros2msg`` schemas with the real ROS 2
definitions, zstd chunks of 64 KiB, ``Recording.meta`` as the metadata record ``imutool``, the calibration
YAML as the attachment ``calibration.yaml``. header.stamp and the MCAP log_time are both the sample time.

Read: any MCAP with a sensor_msgs/msg/Imu channel (+ optional sensor_msgs/msg/MagneticField), e.g. real
ROS 2 bags. Time comes from header.stamp (float64 s); log_time is used only when every stamp is zero.
The fast path scans the top-level records into chunk and message-index tables, then decompresses the
chunks and decodes the fixed-layout CDR payloads straight into the result, in C (_mcapfast; numpy when it
is not built); other layouts (frame_id of varying length, big-endian CDR, unchunked files) go through
the mcap library's StreamReader + mcap_ros2 decoder. A truncated file (recorder killed) yields every
complete chunk and a warning. Files are memory-mapped; stdin is read to its end first.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import gc
import json
import mmap
import os
import stat
import struct
import sys
import threading
import warnings
from dataclasses import dataclass, field
from io import BytesIO

import numpy as np
from numpy.lib.stride_tricks import as_strided, sliding_window_view

from imutool import __version__
from imutool.errors import ImutoolError
from imutool.fileio import CountingWriter, atomic_output
from imutool.formats import cdr

try:
    from imutool.formats import _mcapfast
except ImportError:   # not built: the numpy decode
    _mcapfast = None

CHUNK_SIZE = 64 * 1024
IMU_TOPIC, MAG_TOPIC = "/imu/data_raw", "/imu/mag"
ORIENTATION_TOPIC, TF_TOPIC = "/imu/data", "/tf"
FRAME_ID, WORLD_FRAME = "imu_link", "world"
IMU_TYPE, MAG_TYPE, TF_TYPE = "sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField", "tf2_msgs/msg/TFMessage"
METADATA_NAME = "imutool"
CALIBRATION_ATTACHMENT = "calibration.yaml"
UT_PER_TESLA = 1e6

_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_METADATA, _OP_DATA_END = 0x06, 0x07, 0x0C, 0x0F
#: Recording.meta keys that describe the file a recording was read from, not the device: not written.
_FILE_KEYS = ("source", "format", "mcap", "columns", "skipped_rows")
_JSON_KEYS = "imutool.json_keys"   # metadata entry listing the keys whose values are JSON (not plain strings)
_BLOCK = 1 << 15                   # samples per block when writing a whole recording

#: The 31 bytes in front of every Message record's payload (opcode, record length, then the message fields).
_MESSAGE_HEADER = np.dtype({
    "names": ["opcode", "length", "channel_id", "sequence", "log_time", "publish_time"],
    "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"],
    "offsets": [0, 1, 9, 11, 15, 23], "itemsize": 31})


def _record_dtype(fields: list) -> np.dtype:
    """A whole Message record: the 31-byte record header followed by a fixed-layout CDR payload."""
    payload = cdr.layout(fields, base=_MESSAGE_HEADER.itemsize)
    spec = {name: (_MESSAGE_HEADER.fields[name][0], _MESSAGE_HEADER.fields[name][1]) for name in _MESSAGE_HEADER.names}
    spec.update({name: (payload.fields[name][0], payload.fields[name][1]) for name in payload.names})
    return np.dtype({"names": list(spec), "formats": [v[0] for v in spec.values()],
                     "offsets": [v[1] for v in spec.values()], "itemsize": payload.itemsize})


# ---------------------------------------------------------------------------------------------- writing


class _Container:
    """The MCAP container: header, top-level schema/channel/metadata/attachment records, 64 KiB zstd chunks
    with message indexes, and the summary + footer. Messages arrive as structured record arrays per channel
    and are merged by log_time into chunks in bulk (numpy), never one Python call per message."""

    def __init__(self, stream, flush_chunks: bool = False):
        import zstandard
        from mcap.data_stream import RecordBuilder
        from mcap.records import Header

        self._stream, self._flush_chunks = stream, flush_chunks
        self._builder = RecordBuilder()
        # level 1: as small as level 3 on IMU data, faster; the frame checksum (XXH64) lets readers
        # verify a chunk far faster than its CRC-32
        self._compressor = zstandard.ZstdCompressor(level=1, write_checksum=True)
        self._schemas, self._channels = {}, {}
        self._chunk_indexes, self._attachment_indexes, self._metadata_indexes = [], [], []
        self._pending: dict[int, list] = {}
        self._pending_bytes = 0
        self._counts: dict[int, int] = {}
        self._time_range = None
        stream.write(_MAGIC)
        self._write(Header(profile="ros2", library=f"imutool/{__version__}"))

    def _write(self, record) -> tuple[int, int]:
        record.write(self._builder)
        data = self._builder.end()
        offset = self._stream.tell()
        self._stream.write(data)
        return offset, len(data)

    def add_schema(self, name: str) -> int:
        from mcap.records import Schema
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding="ros2msg",
                        data=cdr.DEFINITIONS[name].encode())
        self._schemas[schema.id] = schema
        self._write(schema)
        return schema.id

    def add_channel(self, topic: str, schema_name: str) -> int:
        from mcap.records import Channel
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding="cdr", metadata={},
                          schema_id=self.add_schema(schema_name))
        self._channels[channel.id] = channel
        self._counts[channel.id] = 0
        self._write(channel)
        return channel.id

    def add_metadata(self, name: str, values: dict) -> None:
        from mcap.records import Metadata, MetadataIndex
        offset, length = self._write(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int = 0) -> None:
        from mcap.records import Attachment, AttachmentIndex
        offset, length = self._write(Attachment(create_time=0, log_time=log_time, name=name,
                                                media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=length, log_time=log_time, create_time=0, data_size=len(data), name=name,
            media_type=media_type))

    def add_messages(self, channel_id: int, records: np.ndarray, emit: bool = True) -> None:
        """Queue structured Message ``records`` (see :func:`_record_dtype`; log_time set) for a channel and,
        with ``emit``, write every chunk that is full. Each channel's messages must come in time order."""
        if not len(records):
            return
        records["opcode"] = _OP_MESSAGE
        records["length"] = records.dtype.itemsize - 9
        records["channel_id"] = channel_id
        records["sequence"] = (self._counts[channel_id] + np.arange(len(records))) & 0xFFFFFFFF
        records["publish_time"] = records["log_time"]
        self._counts[channel_id] += len(records)
        times = records["log_time"].copy()
        low, high = int(times.min()), int(times.max())
        self._time_range = (low, high) if self._time_range is None else (
            min(self._time_range[0], low), max(self._time_range[1], high))
        raw = records.view(np.uint8).reshape(len(records), records.dtype.itemsize)   # padding included
        self._pending.setdefault(channel_id, []).append((times, raw))
        self._pending_bytes += raw.nbytes
        if emit and self._pending_bytes >= CHUNK_SIZE:
            self._emit(final=False)

    def _emit(self, final: bool) -> None:
        """Write the queued messages as chunks, merged by log_time; unless ``final``, keep the last, not yet
        full chunk queued."""
        ids = [cid for cid, parts in self._pending.items() if parts]
        if not ids:
            return
        times = [np.concatenate([t for t, _ in self._pending[cid]]) for cid in ids]
        raws = [np.concatenate([r for _, r in self._pending[cid]]) for cid in ids]
        label = np.concatenate([np.full(len(t), k, dtype=np.intp) for k, t in enumerate(times)])
        order = np.argsort(np.concatenate(times), kind="stable")
        label = label[order]
        sizes = np.array([r.shape[1] for r in raws], dtype=np.int64)[label]
        ends = np.cumsum(sizes)
        starts = ends - sizes
        chunk_of = starts // CHUNK_SIZE
        count = len(label) if final else int(np.searchsorted(chunk_of, chunk_of[-1]))
        taken = [int(np.count_nonzero(label[:count] == k)) for k in range(len(ids))]
        if count:
            data = np.empty(int(ends[count - 1]), dtype=np.uint8)
            merged_times = np.empty(count, dtype=np.uint64)
            for k in range(len(ids)):
                where = label[:count] == k
                width = raws[k].shape[1]   # rows of ``width`` bytes starting at every byte of ``data``:
                rows = as_strided(data, shape=(len(data) - width + 1, width), strides=(1, 1), writeable=True)
                rows[starts[:count][where]] = raws[k][:taken[k]]   # messages never overlap: a row scatter
                merged_times[where] = times[k][:taken[k]]
            bounds = np.concatenate([[0], np.flatnonzero(np.diff(chunk_of[:count])) + 1, [count]])
            for i0, i1 in zip(bounds[:-1], bounds[1:]):
                self._write_chunk(data[starts[i0]:ends[i1 - 1]], merged_times[i0:i1], starts[i0:i1] - starts[i0],
                                  label[i0:i1], ids)
        self._pending = {cid: [(times[k][taken[k]:], raws[k][taken[k]:])]
                         for k, cid in enumerate(ids) if taken[k] < len(times[k])}
        self._pending_bytes = sum(parts[0][1].nbytes for parts in self._pending.values())

    def _write_chunk(self, data: np.ndarray, times, offsets, label, ids) -> None:
        import zlib

        from mcap.records import ChunkIndex
        raw = data.tobytes()
        compressed = self._compressor.compress(raw)
        start, end = int(times.min()), int(times.max())
        content = struct.pack("<QQQI", start, end, len(raw), zlib.crc32(raw)) + struct.pack("<I", 4) + b"zstd"
        content += struct.pack("<Q", len(compressed))
        chunk_offset = self._stream.tell()
        self._stream.write(struct.pack("<BQ", _OP_CHUNK, len(content) + len(compressed)) + content)
        self._stream.write(compressed)
        index_start = self._stream.tell()
        index_offsets, parts = {}, []
        for k in np.unique(label):
            where = label == k
            pairs = np.column_stack([times[where], offsets[where].astype(np.uint64)]).astype("<u8").tobytes()
            index_offsets[ids[k]] = index_start + sum(map(len, parts))
            parts.append(struct.pack("<BQHI", _OP_MESSAGE_INDEX, 6 + len(pairs), ids[k], len(pairs)) + pairs)
        self._stream.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=9 + len(content) + len(compressed), message_index_offsets=index_offsets,
            message_index_length=sum(map(len, parts)), compression="zstd", compressed_size=len(compressed),
            uncompressed_size=len(raw)))
        if self._flush_chunks:
            self._stream.flush()

    def flush(self) -> None:
        """Write everything queued (a short last chunk) and flush the stream."""
        self._emit(final=True)
        self._stream.flush()

    def finish(self) -> None:
        """Write the queued messages, data end, summary (schemas, channels, statistics, indexes), footer."""
        import zlib

        from mcap.data_stream import RecordBuilder
        from mcap.records import DataEnd, Statistics, SummaryOffset
        self._emit(final=True)
        self._write(DataEnd(data_section_crc=0))
        summary_start = self._stream.tell()
        builder, offsets = RecordBuilder(), []
        start, end = self._time_range or (0, 0)
        groups = [
            (_OP_SCHEMA, list(self._schemas.values())),
            (_OP_CHANNEL, list(self._channels.values())),
            (0x0B, [Statistics(
                message_count=sum(self._counts.values()), schema_count=len(self._schemas),
                channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
                metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
                message_start_time=start, message_end_time=end, channel_message_counts=dict(self._counts))]),
            (0x08, self._chunk_indexes), (0x0A, self._attachment_indexes), (0x0D, self._metadata_indexes)]
        for opcode, records in groups:
            if records:
                group_start = builder.count
                for record in records:
                    record.write(builder)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                             group_length=builder.count - group_start))
        offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._stream.write(summary + footer_head + struct.pack("<I", crc) + _MAGIC)
        self._stream.flush()


def _log_time(time: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sec, nanosec, log_time ns) of sample times; MCAP/ROS 2 times must be in [0, 2^31) s."""
    time = np.asarray(time, dtype=np.float64)
    if len(time) and not (time.min() >= 0 and time.max() < 2**31):
        raise ImutoolError(f"MCAP: sample times must be between 0 and 2^31 s (got {time.min():.9g} .. "
                           f"{time.max():.9g} s)")
    sec, nanosec = cdr.stamp(time)
    return sec, nanosec, (sec * 1_000_000_000 + nanosec).astype(np.uint64)


def _imu_records(time, acc, gyr, orientation=None) -> np.ndarray:
    """Message records of sensor_msgs/msg/Imu; without ``orientation`` (N,4 xyzw): REP-145 "no estimate"."""
    frame = cdr.frame_bytes(FRAME_ID)
    records = np.zeros(len(time), dtype=_record_dtype(cdr.imu_fields(len(frame))))
    sec, nanosec, records["log_time"] = _log_time(time)
    cdr.fill_header(records, sec, nanosec, frame)
    if orientation is None:
        records["orientation"] = (0.0, 0.0, 0.0, 1.0)
        records["orientation_covariance"][:, 0] = -1.0
    else:
        records["orientation"] = orientation
    if gyr is None:
        records["angular_velocity_covariance"][:, 0] = -1.0
    else:
        records["angular_velocity"] = gyr
    if acc is None:
        records["linear_acceleration_covariance"][:, 0] = -1.0
    else:
        records["linear_acceleration"] = acc
    return records


def _mag_records(time, mag_ut) -> np.ndarray:
    """Message records of sensor_msgs/msg/MagneticField (µT in, tesla on the wire)."""
    frame = cdr.frame_bytes(FRAME_ID)
    records = np.zeros(len(time), dtype=_record_dtype(cdr.magnetic_field_fields(len(frame))))
    sec, nanosec, records["log_time"] = _log_time(time)
    cdr.fill_header(records, sec, nanosec, frame)
    records["magnetic_field"] = np.asarray(mag_ut, dtype=np.float64) / UT_PER_TESLA
    return records


def _tf_records(time, quat_xyzw) -> np.ndarray:
    """Message records of tf2_msgs/msg/TFMessage with one transform world → imu_link (rotation only)."""
    parent, child = cdr.frame_bytes(WORLD_FRAME), cdr.frame_bytes(FRAME_ID)
    records = np.zeros(len(time), dtype=_record_dtype(cdr.tf_message_fields(len(parent), len(child))))
    sec, nanosec, records["log_time"] = _log_time(time)
    records["transforms_len"] = 1
    cdr.fill_header(records, sec, nanosec, parent)
    records["child_frame_id_len"] = len(child)
    records["child_frame_id"] = child
    records["rotation"] = quat_xyzw
    return records


def _meta_strings(meta: dict) -> dict:
    """Recording.meta as MCAP metadata (string → string): non-string values JSON-encoded and listed."""
    values, json_keys = {}, []
    for key, value in meta.items():
        if key in _FILE_KEYS:
            continue
        if isinstance(value, str):
            values[str(key)] = value
        else:
            values[str(key)] = json.dumps(value, default=_json_default)
            json_keys.append(str(key))
    if json_keys:
        values[_JSON_KEYS] = json.dumps(json_keys)
    return values


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _meta_from_strings(values: dict) -> dict:
    json_keys = set(json.loads(values.get(_JSON_KEYS, "[]")))
    meta = {}
    for key, value in values.items():
        if key == _JSON_KEYS:
            continue
        try:
            meta[key] = json.loads(value) if key in json_keys else value
        except json.JSONDecodeError:
            meta[key] = value
    return meta


def _calibration_bytes(calibration) -> bytes:
    """The calibration YAML: from a Calibration, YAML text/bytes, or a path to a YAML file."""
    if hasattr(calibration, "to_yaml"):
        return calibration.to_yaml().encode()
    if isinstance(calibration, bytes):
        return calibration
    text = str(calibration)
    if "\n" in text:
        return text.encode()
    try:
        with open(text, "rb") as stream:
            return stream.read()
    except OSError as exc:
        raise ImutoolError(f"{text}: cannot read calibration ({exc.strerror})") from None


def write(recording, dest, calibration=None) -> None:
    """Write ``recording`` as a ROS 2 MCAP bag to ``dest`` (a path, atomically; '-' = stdout)."""
    with atomic_output(dest, "wb") as stream:
        container = _Container(stream)
        imu = container.add_channel(IMU_TOPIC, IMU_TYPE)
        mag = container.add_channel(MAG_TOPIC, MAG_TYPE) if recording.has_mag else None
        if recording.meta:
            container.add_metadata(METADATA_NAME, _meta_strings(recording.meta))
        if calibration is not None:
            log_time = int(_log_time(recording.time[:1])[2][0]) if len(recording) else 0
            container.add_attachment(CALIBRATION_ATTACHMENT, "application/yaml", _calibration_bytes(calibration),
                                     log_time)
        time, done = recording.time, 0
        for i0 in range(0, len(time), _BLOCK):
            i1 = min(i0 + _BLOCK, len(time))
            container.add_messages(imu, _imu_records(time[i0:i1], recording.acc[i0:i1], recording.gyr[i0:i1]),
                                   emit=mag is None)
            if mag:
                upto = len(recording.mag_time) if i1 == len(time) else int(
                    np.searchsorted(recording.mag_time, time[i1], side="left"))
                container.add_messages(mag, _mag_records(recording.mag_time[done:upto], recording.mag[done:upto]))
                done = upto
        if mag and done < len(recording.mag_time):   # a recording without IMU samples
            container.add_messages(mag, _mag_records(recording.mag_time[done:], recording.mag[done:]))
        container.finish()


class RecordingWriter:
    """Streaming MCAP writer for live recording: each 64 KiB chunk reaches the file as soon as it is full.

    A path is written in place as it goes (no temporary file), so a recorder killed by SIGKILL leaves a
    readable file missing at most the last chunk; ``close()`` writes the summary and footer.
    ``meta`` is written at the start, and again at close if it was changed (later record wins on reading).
    """

    def __init__(self, dest, meta: dict | None = None):
        self.dest = dest
        self.meta = dict(meta or {})
        if str(dest) == "-":
            self._stream, self._owned = CountingWriter(sys.stdout.buffer), False
        else:
            try:
                self._stream, self._owned = open(dest, "wb"), True
            except OSError as exc:
                raise ImutoolError(f"{dest}: cannot write ({exc.strerror})") from None
        self._container = _Container(self._stream, flush_chunks=True)
        self._imu = self._container.add_channel(IMU_TOPIC, IMU_TYPE)
        self._mag = None
        self._written_meta = _meta_strings(self.meta)
        if self.meta:
            self._container.add_metadata(METADATA_NAME, self._written_meta)
        self._stream.flush()
        self.closed = False

    def add_imu(self, time, acc, gyr, mag=None, temperature=None) -> None:
        """IMU samples (k,) s, (k,3) m/s², (k,3) rad/s; ``mag`` (k,3) µT with NaN rows where there is none.
        ``temperature`` is not kept (sensor_msgs/Imu has no place for it; record to CSV to keep it)."""
        time = np.atleast_1d(np.asarray(time, dtype=np.float64))
        acc, gyr = np.reshape(acc, (-1, 3)), np.reshape(gyr, (-1, 3))
        present = None
        if mag is not None:
            mag = np.reshape(np.asarray(mag, dtype=np.float64), (-1, 3))
            present = ~np.isnan(mag).all(axis=1)
        with_mag = present is not None and present.any()
        self._container.add_messages(self._imu, _imu_records(time, acc, gyr), emit=not with_mag)
        if with_mag:
            self.add_mag(time[present], mag[present])

    def add_mag(self, time, mag) -> None:
        """Magnetometer samples at their own times: (k,) s, (k,3) µT."""
        time = np.atleast_1d(np.asarray(time, dtype=np.float64))
        if self._mag is None:
            self._mag = self._container.add_channel(MAG_TOPIC, MAG_TYPE)
        self._container.add_messages(self._mag, _mag_records(time, np.reshape(mag, (-1, 3))))

    def flush(self) -> None:
        """Write what is queued now (as a short chunk) and flush the file."""
        self._container.flush()

    def close(self) -> None:
        """Finish the file: the last chunk, metadata if it changed, summary, footer."""
        if self.closed:
            return
        self.closed = True
        strings = _meta_strings(self.meta)
        if strings != self._written_meta:
            self._container.add_metadata(METADATA_NAME, strings)
        self._container.finish()
        if self._owned:
            self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


def write_orientation(orientation, dest) -> None:
    """Write ``/imu/data`` (sensor_msgs/msg/Imu with orientation) and ``/tf`` (world → imu_link).

    ROS uses ENU world frames (REP-103), so an orientation in NED (or NWU) is re-expressed in ENU first;
    the metadata record says so (``frame`` and ``earth_frame``: enu, ``source_frame``). Angular velocity and linear
    acceleration are marked "no estimate" (covariance[0] = -1).
    """
    enu = orientation.in_frame("enu") if orientation.frame != "enu" else orientation
    xyzw = enu.quat[:, [1, 2, 3, 0]]
    with atomic_output(dest, "wb") as stream:
        container = _Container(stream)
        imu = container.add_channel(ORIENTATION_TOPIC, IMU_TYPE)
        tf = container.add_channel(TF_TOPIC, TF_TYPE)
        container.add_metadata(METADATA_NAME, _meta_strings(
            {**orientation.meta, "frame": "enu", "earth_frame": "enu", "source_frame": orientation.frame}))
        for i0 in range(0, len(enu.time), _BLOCK):
            part = slice(i0, i0 + _BLOCK)
            container.add_messages(imu, _imu_records(enu.time[part], None, None, orientation=xyzw[part]), emit=False)
            container.add_messages(tf, _tf_records(enu.time[part], xyzw[part]))
        container.finish()


# ---------------------------------------------------------------------------------------------- reading


class _NotFast(Exception):
    """A layout the fast path does not decode: use the general path."""


@dataclass
class _Chunk:
    position: int          # byte offset of the Chunk record in the file
    data: slice            # where its (compressed) records are
    compression: str
    uncompressed_size: int
    crc: int               # CRC-32 of the decompressed records (0 = none)


#: One row per Chunk record (native int64, as _mcapfast.scan writes them): where it and its records are,
#: its uncompressed size, CRC-32, compression (index into _Scan.compressions), 1 when it is a zstd frame
#: carrying a content checksum (then decompressed and verified in _mcapfast.decode_chunks), and its rows
#: of _Scan.entries.
_CHUNK_ROW = np.dtype([("position", "i8"), ("start", "i8"), ("end", "i8"), ("usize", "u8"), ("crc", "i8"),
                       ("compression", "i8"), ("checksum", "i8"), ("first", "i8"), ("count", "i8")])
#: One row per message index (one per chunk and channel, a later one replacing an earlier one): its chunk,
#: channel, where its (time, offset) uint64 pairs are (source 0: the file, 1: _Scan.extra, for walked
#: chunks), how many; the read fills in the output slot (-1: not read) and first output row.
_ENTRY_ROW = np.dtype([("chunk", "i8"), ("channel", "i8"), ("source", "i8"), ("at", "i8"), ("count", "i8"),
                       ("slot", "i8"), ("row", "i8")])


@dataclass
class _Scan:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    metadata: list = field(default_factory=list)
    loose_messages: bool = False
    data_end: bool = False
    truncated_at: int | None = None
    chunks: np.ndarray = field(default_factory=lambda: np.zeros(0, _CHUNK_ROW))
    entries: np.ndarray = field(default_factory=lambda: np.zeros(0, _ENTRY_ROW))
    compressions: list = field(default_factory=list)
    extra: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))   # pairs of walked chunks
    walked: dict = field(default_factory=dict)      # chunk number -> its records, until they are decoded

    def chunk(self, k: int) -> _Chunk:
        row = self.chunks[k]
        return _Chunk(int(row["position"]), slice(int(row["start"]), int(row["end"])),
                      self.compressions[row["compression"]], int(row["usize"]), int(row["crc"]))

    def offsets(self, data, e: int) -> np.ndarray:
        """The message record offsets (uint64) of entry ``e``."""
        entry = self.entries[e]
        source = self.extra if entry["source"] else data
        return np.frombuffer(source, dtype=_U8, count=2 * int(entry["count"]), offset=int(entry["at"]))[1::2]


#: Schema, Channel and Metadata records as read here (the fields of the mcap library's records).
_SchemaRecord = collections.namedtuple("Schema", "id name encoding data")
_ChannelRecord = collections.namedtuple("Channel", "id schema_id topic message_encoding metadata")
_MetadataRecord = collections.namedtuple("Metadata", "name metadata")
_U16, _U32, _U16_PAIR = (struct.Struct(f).unpack_from for f in ("<H", "<I", "<HH"))


def _parse(opcode: int, data: bytes, position: int):
    """The Schema/Channel/Metadata record ``data`` (its body): read here when it is well-formed, else by
    the mcap library, which accepts some damage or says what is wrong (a one-line error). Importing the
    library's records costs ~8 ms; well-formed, both read the same fields."""
    try:
        return _READERS[opcode](data)
    except (struct.error, ValueError):   # UnicodeDecodeError is a ValueError
        pass
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Metadata, Schema
    record_type = {_OP_SCHEMA: Schema, _OP_CHANNEL: Channel, _OP_METADATA: Metadata}[opcode]
    try:
        return record_type.read(ReadDataStream(BytesIO(data)))
    except Exception as exc:  # EndOfFile, UnicodeDecodeError, struct.error from damaged bytes
        raise ImutoolError(f"{record_type.__name__} record at byte {position} is malformed "
                           f"({type(exc).__name__})") from None


def _string(data: bytes, pos: int) -> tuple[str, int]:
    """The UTF-8 string (uint32 byte length first) at ``pos``, and where it ends; ValueError past the data."""
    (length,) = _U32(data, pos)
    end = pos + 4 + length
    if end > len(data):
        raise ValueError("string past the record")
    return data[pos + 4:end].decode(), end


def _string_map(data: bytes, pos: int) -> tuple[dict, int]:
    """The map<string, string> (uint32 byte length first) at ``pos``, and where it ends."""
    (length,) = _U32(data, pos)
    pos, end, values = pos + 4, pos + 4 + length, {}
    if end > len(data):
        raise ValueError("map past the record")
    while pos < end:
        key, pos = _string(data, pos)
        values[key], pos = _string(data, pos)
    return values, pos


def _read_schema(data: bytes) -> _SchemaRecord:
    (schema_id,) = _U16(data, 0)
    name, pos = _string(data, 2)
    encoding, pos = _string(data, pos)
    (length,) = _U32(data, pos)
    if pos + 4 + length > len(data):
        raise ValueError("schema data past the record")
    return _SchemaRecord(schema_id, name, encoding, data[pos + 4:pos + 4 + length])


def _read_channel(data: bytes) -> _ChannelRecord:
    channel_id, schema_id = _U16_PAIR(data, 0)
    topic, pos = _string(data, 4)
    encoding, pos = _string(data, pos)
    return _ChannelRecord(channel_id, schema_id, topic, encoding, _string_map(data, pos)[0])


def _read_metadata(data: bytes) -> _MetadataRecord:
    name, pos = _string(data, 0)
    return _MetadataRecord(name, _string_map(data, pos)[0])


_READERS = {_OP_SCHEMA: _read_schema, _OP_CHANNEL: _read_channel, _OP_METADATA: _read_metadata}


_RECORD_HEAD = struct.Struct("<BQ").unpack_from          # opcode, record length
_INDEX_HEAD = struct.Struct("<HI").unpack_from           # message index: channel id, byte length of the pairs
_CHUNK_HEAD = struct.Struct("<QII").unpack_from          # chunk at +16: uncompressed size, CRC, compression length
_RECORDS_LENGTH = struct.Struct("<Q").unpack_from
_U8 = np.dtype("<u8")
_CHUNK_ERRORS = {1: "its header runs past the record", 2: "records run past the record"}


def _scan(data: bytes) -> _Scan:
    """Walk the top-level records: schemas, channels, metadata, chunks and their message indexes
    (in C when _mcapfast is built, else _scan_python: the same tables)."""
    if _mcapfast is not None:
        chunks, entries, compressions, records, loose, data_end, truncated_at, error = _mcapfast.scan(data)
        chunks, entries = np.frombuffer(chunks, _CHUNK_ROW), np.frombuffer(entries, _ENTRY_ROW)
    else:
        chunks, entries, compressions, records, loose, data_end, truncated_at, error = _scan_python(data)
    scan = _Scan(loose_messages=loose, data_end=data_end, truncated_at=truncated_at, chunks=chunks, entries=entries,
                 compressions=compressions)
    for opcode, position, body, end in records:     # in file order: the first damaged record is the error
        record = _parse(opcode, data[body:end], position)
        if opcode == _OP_SCHEMA:
            scan.schemas[record.id] = record
        elif opcode == _OP_CHANNEL:
            scan.channels[record.id] = record
        else:
            scan.metadata.append(record)
    if error is not None:
        raise ImutoolError(f"chunk at byte {error[0]} is malformed ({_CHUNK_ERRORS[error[1]]})")
    return scan


def _scan_python(data: bytes) -> tuple:
    """_mcapfast.scan in Python (see its description): the tables as arrays."""
    chunks, entries, compressions, records = [], [], [], []
    indexes = {}                       # channel -> its entry, for the last chunk
    loose = data_end = False
    truncated_at = error = None
    pos, size = len(_MAGIC), len(data)
    while pos < size:
        if pos + 9 > size:
            truncated_at = pos
            break
        opcode, length = _RECORD_HEAD(data, pos)
        body, end = pos + 9, pos + 9 + length
        if end > size:
            truncated_at = pos
            break
        if opcode == _OP_MESSAGE_INDEX and chunks and length >= 6:
            channel_id, rlen = _INDEX_HEAD(data, body)
            row = (len(chunks) - 1, channel_id, 0, body + 6, min(rlen, length - 6) // 16, -1, 0)
            if channel_id in indexes:        # a later index of a channel replaces the earlier one
                entries[indexes[channel_id]] = row
            else:
                indexes[channel_id] = len(entries)
                entries.append(row)
        elif opcode == _OP_CHUNK:
            usize, crc, clen = _CHUNK_HEAD(data, body + 16) if length >= 40 else (0, 0, length)
            if body + 40 + clen > end:
                error = (pos, 1)
                break
            compression = data[body + 32:body + 32 + clen].decode(errors="replace")
            (rlen,) = _RECORDS_LENGTH(data, body + 32 + clen)
            start = body + 40 + clen
            if start + rlen > end:
                error = (pos, 2)
                break
            if compression not in compressions:
                compressions.append(compression)
            checksum = compression == "zstd" and rlen >= 5 and data[start:start + 4] == b"\x28\xb5\x2f\xfd" \
                and bool(data[start + 4] & 0x04)
            chunks.append((pos, start, start + rlen, usize, crc, compressions.index(compression), checksum, 0, 0))
            indexes = {}
        elif opcode in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA):
            records.append((opcode, pos, body, end))
        elif opcode == _OP_MESSAGE:
            loose = True
        elif opcode == _OP_DATA_END:
            data_end = True
        elif opcode == _OP_FOOTER:
            break
        pos = end
    chunks, entries = np.array(chunks, dtype=_CHUNK_ROW), np.array(entries, dtype=_ENTRY_ROW)
    _chunk_entries(chunks, entries)
    return chunks, entries, compressions, records, loose, data_end, truncated_at, error


def _chunk_entries(chunks: np.ndarray, entries: np.ndarray) -> None:
    """Each chunk's first row and number of rows in ``entries`` (grouped by chunk, in chunk order)."""
    numbers = np.arange(len(chunks))
    chunks["first"] = np.searchsorted(entries["chunk"], numbers)
    chunks["count"] = np.searchsorted(entries["chunk"], numbers, side="right") - chunks["first"]


_THREAD = threading.local()


def _zstd():
    """A reused zstandard decompression context (one per thread: a context is not thread-safe)."""
    if not hasattr(_THREAD, "zstd"):
        import zstandard
        _THREAD.zstd = zstandard.ZstdDecompressor()
    return _THREAD.zstd


def _decompress(data: bytes, chunk: _Chunk) -> bytes:
    """A chunk's records, verified: by the zstd frame checksum when it has one (ours), else by its CRC-32."""
    import zlib
    raw = memoryview(data)[chunk.data]
    verified = False
    try:
        if chunk.compression == "zstd":
            import zstandard
            verified = zstandard.get_frame_parameters(raw).has_checksum
            records = _zstd().decompress(raw, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame
            records = lz4.frame.decompress(raw)
        elif chunk.compression == "":
            records = raw.tobytes()
        else:
            raise ImutoolError(f"chunk at byte {chunk.position}: unsupported compression {chunk.compression!r}")
    except ImutoolError:
        raise
    except Exception as exc:  # zstandard.ZstdError, RuntimeError from lz4: a damaged chunk
        raise ImutoolError(f"chunk at byte {chunk.position} is corrupt ({exc})") from None
    if len(records) != chunk.uncompressed_size:
        raise ImutoolError(f"chunk at byte {chunk.position} is corrupt ({len(records)} bytes after "
                           f"decompression, its header says {chunk.uncompressed_size})")
    if not verified and chunk.crc and zlib.crc32(records) != chunk.crc:
        raise ImutoolError(f"chunk at byte {chunk.position} is corrupt (CRC mismatch)")
    return records


def _walk_chunk(records: bytes, chunk: _Chunk, scan: _Scan) -> dict:
    """The message record offsets by channel of a chunk without (usable) message indexes, found by walking
    its records; learns its schemas and channels."""
    pos, size, found = 0, len(records), {}
    while pos + 9 <= size:
        opcode, length = struct.unpack_from("<BQ", records, pos)
        end = pos + 9 + length
        if end > size:
            raise ImutoolError(f"chunk at byte {chunk.position} is malformed (a record runs past its end)")
        if opcode == _OP_MESSAGE:
            found.setdefault(struct.unpack_from("<H", records, pos + 9)[0], []).append(pos)
        elif opcode == _OP_SCHEMA:
            schema = _parse(opcode, records[pos + 9:end], chunk.position)
            scan.schemas[schema.id] = schema
        elif opcode == _OP_CHANNEL:
            channel = _parse(opcode, records[pos + 9:end], chunk.position)
            scan.channels[channel.id] = channel
        pos = end
    return found


def _walk_unindexed(data: bytes, scan: _Scan) -> None:
    """Walk the chunks whose message indexes are missing or name channels not (yet) known, and the last
    chunk of a cut file (its indexes may be cut short), in file order (a walk may make later chunks'
    channels known); their entries then point into ``scan.extra`` and their records stay in ``scan.walked``."""
    chunks, entries = scan.chunks, scan.entries
    if not len(chunks):
        return
    unknown = ~np.isin(entries["channel"], np.fromiter(scan.channels, dtype=np.int64, count=len(scan.channels)))
    suspects = (chunks["count"] == 0) | (np.bincount(entries["chunk"][unknown], minlength=len(chunks)) > 0)
    if not scan.data_end:
        suspects[-1] = True
    found = {}
    for k in np.flatnonzero(suspects).tolist():
        first, count = int(chunks["first"][k]), int(chunks["count"][k])
        channels = entries["channel"][first:first + count].tolist()
        known = channels and all(cid in scan.channels for cid in channels)
        if not known or (not scan.data_end and k == len(chunks) - 1):
            chunk = scan.chunk(k)
            scan.walked[k] = _decompress(data, chunk)
            found[k] = _walk_chunk(scan.walked[k], chunk, scan)
    if found:
        _replace_entries(scan, found)


def _replace_entries(scan: _Scan, found: dict) -> None:
    """Make the message offsets found by walking chunks (``found``: chunk -> channel -> offsets) their entries."""
    rows, pairs, at = [], [], 0
    for k, offsets in found.items():
        for cid, positions in offsets.items():
            rows.append((k, cid, 1, at, len(positions), -1, 0))
            pairs.append(np.column_stack([np.zeros(len(positions), np.uint64), np.array(positions, np.uint64)]))
            at += 16 * len(positions)
    walked = np.fromiter(found, dtype=np.int64, count=len(found))
    entries = np.concatenate([scan.entries[~np.isin(scan.entries["chunk"], walked)],
                              np.array(rows, dtype=_ENTRY_ROW)])
    scan.entries = entries[np.argsort(entries["chunk"], kind="stable")]   # grouped by chunk, in file order
    scan.extra = np.concatenate(pairs).ravel() if pairs else np.zeros(0, np.uint64)
    chunks = scan.chunks = scan.chunks.copy()
    _chunk_entries(chunks, scan.entries)
    chunks["checksum"][walked] = 0      # their records are fetched from scan.walked, not decompressed again


def _schema_name(scan: _Scan, channel) -> str:
    schema = scan.schemas.get(channel.schema_id)
    return schema.name if schema is not None else ""


def _channels_of(scan: _Scan, types: tuple) -> list:
    return [c for c in scan.channels.values()
            if c.message_encoding == "cdr" and _schema_name(scan, c) in types]


def _pick(scan: _Scan, types: tuple, topic: str | None, what: str, option: str, required: bool):
    """The channel of ``types`` to read: ``topic`` if given, else the only one (error when ambiguous)."""
    candidates = _channels_of(scan, types)
    if topic is not None:
        for channel in candidates:
            if channel.topic == topic:
                return channel
        raise ImutoolError(f"no {types[0]} topic {topic!r} (available: {_topic_list(candidates)}; "
                           f"all topics: {_topic_list(scan.channels.values(), scan)})")
    if len(candidates) == 1:
        return candidates[0]
    if len(candidates) > 1:
        raise ImutoolError(f"several {what} topics ({_topic_list(candidates)}): choose one with {option}")
    if required:
        raise ImutoolError(f"no {types[0]} channel (topics: {_topic_list(scan.channels.values(), scan)})")
    return None


def _topic_list(channels, scan: _Scan | None = None) -> str:
    names = [f"{c.topic} [{_schema_name(scan, c)}]" if scan else c.topic for c in channels]
    return ", ".join(sorted(names)) or "none"


_IMU_TYPES = (IMU_TYPE, "sensor_msgs/Imu")
_MAG_TYPES = (MAG_TYPE, "sensor_msgs/MagneticField")
_VECTORS = {"imu": ("acc", "gyr"), "mag": ("mag",)}   # the vectors read from each kind of channel


class _Samples:
    """Decoded messages of one channel: stamp (s), log_time (ns), frame_id and the (k, 3) vectors wanted."""

    def __init__(self, kind: str, total: int = 0):
        self.kind, self.frame_id = kind, ""
        self.stamped = self.unsorted = None   # known from the decode: a stamp is not zero / is out of order
        self.vectors = _VECTORS[kind]
        self.allocate(total)

    def allocate(self, total: int) -> None:
        """Room for ``total`` messages, none stored yet."""
        self.filled = 0
        self.arrays = {"time": np.empty(total), "log_time": np.empty(total, dtype=np.uint64)}
        self.arrays.update({name: np.empty((total, 3)) for name in self.vectors})

    def put(self, at: int | None = None, **values) -> None:
        """Store len(values['time']) messages at rows ``at``… (None: after those stored so far)."""
        count = len(values["time"])
        at = self.filled if at is None else at
        for name, value in values.items():
            self.arrays[name][at:at + count] = value
        self.filled = max(self.filled, at + count)

    def get(self, name: str) -> np.ndarray:
        return self.arrays[name][:self.filled]


#: The record header plus the first 16 payload bytes: CDR encapsulation, header.stamp, frame_id length.
_MESSAGE_PREFIX = np.dtype({
    "names": list(_MESSAGE_HEADER.names) + ["cdr_kind", "sec", "nanosec", "frame_len"],
    "formats": [_MESSAGE_HEADER.fields[n][0] for n in _MESSAGE_HEADER.names] + ["<u2", "<i4", "<u4", "<u4"],
    "offsets": [_MESSAGE_HEADER.fields[n][1] for n in _MESSAGE_HEADER.names] + [31, 35, 39, 43],
    "itemsize": 47})

#: Per kind of channel: the CDR fields, and the vectors wanted (name, source field, scale to imutool units).
_KINDS = {"imu": (cdr.imu_fields, (("gyr", "angular_velocity", 1.0), ("acc", "linear_acceleration", 1.0))),
          "mag": (cdr.magnetic_field_fields, (("mag", "magnetic_field", UT_PER_TESLA),))}


def _gather(records: np.ndarray, positions: np.ndarray, size: int) -> np.ndarray:
    """(k, size) bytes of ``records`` starting at each of ``positions``, copied (aligned, contiguous) in one
    step: a strided copy when the positions are evenly spaced (a channel alone, or channels at the same
    rate: three times faster), else a gather (no Python loop)."""
    if len(positions) > 1:
        step = int(positions[1] - positions[0])
        if step >= size and int(positions[-1] - positions[0]) == step * (len(positions) - 1) and \
                (np.diff(positions) == step).all():
            rows = np.ndarray((len(positions),), dtype=f"V{size}", buffer=records, offset=int(positions[0]),
                              strides=(step,))
            return rows.copy().view(np.uint8).reshape(len(positions), size)
    return sliding_window_view(records, size)[positions]


def _decode_fast(records: np.ndarray, offsets: np.ndarray, channel_id: int, out: _Samples, at: int) -> str:
    """Decode the messages of ``channel_id`` whose records start at ``offsets`` in the uint8 ``records``
    into rows ``at``… of ``out``; returns their frame_id.

    Two gathers per call: the record header + stamp, and the span holding the wanted vectors. Anything
    unexpected (different lengths, big-endian CDR, frame_id of varying length) raises _NotFast.
    """
    if offsets.min() < 0 or offsets.max() + _MESSAGE_PREFIX.itemsize > len(records):
        raise _NotFast("message index points outside the chunk")
    head = _gather(records, offsets, _MESSAGE_PREFIX.itemsize).view(_MESSAGE_PREFIX)[:, 0]
    length, frame_len = head["length"], head["frame_len"]
    if (head["opcode"] != _OP_MESSAGE).any() or (head["channel_id"] != channel_id).any():
        raise _NotFast("message index does not point at this channel's messages")
    if (length != length[0]).any() or (frame_len != frame_len[0]).any():
        raise _NotFast("messages of different lengths or frame_id of varying length")
    if (head["cdr_kind"] != 0x0100).any():           # bytes 00 01: CDR little-endian
        raise _NotFast("not little-endian CDR")
    vectors = _KINDS[out.kind][1]
    layout = _layout(out.kind, int(frame_len[0]))
    size = int(length[0]) - 22
    if layout.itemsize != size or offsets.max() + _MESSAGE_HEADER.itemsize + size > len(records):
        raise _NotFast("unexpected message length")
    payload = offsets + _MESSAGE_HEADER.itemsize
    start = layout.fields["frame_id"][1] + int(payload[0])
    frame_id = records[start:start + int(frame_len[0]) - 1].tobytes().decode(errors="replace")
    first = min(layout.fields[source][1] for _, source, _ in vectors)
    span = max(layout.fields[source][1] for _, source, _ in vectors) + 24 - first
    block = _gather(records, payload + first, span).view("<f8")
    values = {"time": cdr.seconds(head["sec"], head["nanosec"])}
    if not values["time"].any():   # log_time is only used when every stamp is zero (_times): else not stored
        values["log_time"] = head["log_time"]
    for name, source, scale in vectors:
        column = (layout.fields[source][1] - first) // 8
        values[name] = block[:, column:column + 3] * scale if scale != 1.0 else block[:, column:column + 3]
    out.put(at, **values)
    return frame_id


_LAYOUTS = {}


def _layout(kind: str, frame_len: int) -> np.dtype:
    """The CDR layout of a message of ``kind`` with a frame_id of ``frame_len`` bytes (memoised)."""
    key = (kind, frame_len)
    if key not in _LAYOUTS:
        _LAYOUTS[key] = cdr.layout(_KINDS[kind][0](frame_len))
    return _LAYOUTS[key]


_GROUP_BYTES = 4 << 20   # decompressed bytes per unit of work of a read thread (one C call)
READ_THREADS = min(4, os.cpu_count() or 1)   # groups decompressed and decoded in parallel (zstd, C: no GIL)


def _read_fast(data: bytes, scan: _Scan, imu, mag) -> tuple[_Samples, _Samples]:
    """Decode the chosen channels: groups of chunks decompressed and decoded into their own rows of the
    result (each channel's messages in file order), in READ_THREADS threads."""
    wanted = [(imu.id, _Samples("imu"))] + ([(mag.id, _Samples("mag"))] if mag is not None else [])
    entries = scan.entries
    entries["slot"] = -1
    totals = []
    for slot, (cid, samples) in enumerate(wanted):
        mine = np.flatnonzero(entries["channel"] == cid)
        entries["slot"][mine] = slot
        ends = np.cumsum(entries["count"][mine])
        entries["row"][mine] = ends - entries["count"][mine]
        totals.append(int(ends[-1]) if len(ends) else 0)
        samples.allocate(totals[-1])
    numbers = entries["chunk"][entries["slot"] >= 0]       # the chunks holding a wanted channel (ascending)
    numbers = numbers[np.concatenate(([True], numbers[1:] != numbers[:-1]))] if len(numbers) else numbers
    bounds = _group_bounds(scan.chunks["usize"][numbers])
    groups = [numbers[i0:i1] for i0, i1 in zip(bounds[:-1], bounds[1:])]

    def fetch(k: int):
        records = scan.walked.pop(k, None)
        return records if records is not None else _decompress(data, scan.chunk(k))

    compiled = _mcapfast is not None
    for (_, samples), total in zip(wanted, totals):
        samples.filled = total
        samples.stamped = samples.unsorted = False if compiled else None
    decode = _decode_group if compiled else _decode_group_numpy
    for found in _in_threads(decode, ((data, scan, group, wanted, fetch) for group in groups)):
        for (_, samples), (frame_id, stamped, unsorted) in zip(wanted, found):
            samples.frame_id = samples.frame_id or frame_id or ""
            if compiled:
                samples.stamped, samples.unsorted = samples.stamped or stamped, samples.unsorted or unsorted
    if compiled:     # each run of messages is in order: are the runs?
        for slot, (_, samples) in enumerate(wanted):
            starts = entries["row"][(entries["slot"] == slot) & (entries["count"] > 0)]
            starts, time = starts[starts > 0], samples.arrays["time"]
            samples.unsorted = samples.unsorted or bool((time[starts] < time[starts - 1]).any())
    return wanted[0][1], wanted[1][1] if mag is not None else _Samples("mag")


def _group_bounds(sizes: np.ndarray) -> list:
    """Where consecutive chunks of uncompressed ``sizes`` are cut into groups: each group the longest run
    of at most _GROUP_BYTES, but at least one chunk (greedy, in order)."""
    # a size past _GROUP_BYTES makes every sum holding it exceed it all the same: clipped, no sum overflows
    ends = np.cumsum(np.minimum(sizes, _GROUP_BYTES + 1).astype(np.int64))
    bounds = [0]
    while bounds[-1] < len(ends):
        start = bounds[-1]
        base = int(ends[start - 1]) if start else 0
        bounds.append(max(int(np.searchsorted(ends, base + _GROUP_BYTES, side="right")), start + 1))
    return bounds


def _decode_group(data: bytes, scan: _Scan, numbers: np.ndarray, wanted: list, fetch) -> list:
    """Chunks ``numbers`` decompressed and their messages written straight into their rows, in C (one call;
    the GIL is held only to call python-zstandard or ``fetch`` and to fix a layout); the layout is fixed by a
    channel's first message in the group. Returns, per wanted channel, the frame_id (None where none),
    whether a stamp is not zero, and whether a stamp is smaller than the one before it in the same message
    index."""
    slots = tuple((cid, _LAYOUT_SPECS[samples.kind], samples.arrays["time"], samples.arrays["log_time"],
                   tuple(samples.arrays[name] for name in samples.vectors)) for cid, samples in wanted)
    result = _mcapfast.decode_chunks(data, scan.extra, scan.chunks, scan.entries, numbers, _zstd().decompress,
                                     fetch, slots)
    if isinstance(result, tuple):             # (chunk, why its messages do not fit or None: not decompressed)
        k, reason = result
        if reason is not None:
            raise _NotFast(reason)
        _decompress(data, scan.chunk(k))      # raises the one-line error saying what is wrong with it
        raise ImutoolError(f"chunk at byte {scan.chunk(k).position} is corrupt")
    return [(frame_id.decode(errors="replace") if frame_id is not None else None, stamped, unsorted)
            for frame_id, stamped, unsorted in result]


def _decode_group_numpy(data: bytes, scan: _Scan, numbers: np.ndarray, wanted: list, fetch) -> list:
    """_decode_group with numpy: the group's chunks decompressed into a per-thread buffer, decoded by
    _decode_fast (the stamps are not looked at: None)."""
    chunks = scan.chunks[numbers]
    usizes, firsts, counts = (chunks[name].tolist() for name in ("usize", "first", "count"))
    size = sum(usizes)
    buffer = getattr(_THREAD, "buffer", None)
    if buffer is None or len(buffer) < size:
        buffer = _THREAD.buffer = np.empty(max(size, _GROUP_BYTES), dtype=np.uint8)
    lo = firsts[0]
    span = scan.entries[lo:firsts[-1] + counts[-1]]
    slots, rows, sources, ats, lengths = (span[name].tolist() for name in ("slot", "row", "source", "at", "count"))
    offsets, at, used = [[] for _ in wanted], [None] * len(wanted), 0
    for k, usize, first, count in zip(numbers.tolist(), usizes, firsts, counts):
        buffer[used:used + usize] = np.frombuffer(fetch(k), dtype=np.uint8)
        for e in range(first - lo, first - lo + count):
            slot = slots[e]
            if slot >= 0:
                pairs = np.frombuffer(scan.extra if sources[e] else data, dtype=_U8, count=2 * lengths[e],
                                      offset=ats[e])
                offsets[slot].append(pairs[1::2] + used)
                at[slot] = rows[e] if at[slot] is None else at[slot]
        used += usize
    # int64 (offsets of 2^63 or more become negative: _decode_fast rejects them)
    return [(_decode_fast(buffer[:used], np.concatenate(parts, dtype=np.int64, casting="unsafe"), cid, samples, row)
             if parts and sum(map(len, parts)) else None, None, None)
            for parts, row, (cid, samples) in zip(offsets, at, wanted)]


def _layout_spec(kind: str, frame_len: int) -> tuple:
    """(payload size, frame_id offset, vector offsets, scales) of a message of ``kind`` whose frame_id
    takes ``frame_len`` bytes, for _mcapfast.decode_chunks."""
    layout = _layout(kind, frame_len)
    sources = dict((name, (source, scale)) for name, source, scale in _KINDS[kind][1])
    return (layout.itemsize, layout.fields["frame_id"][1],
            tuple(layout.fields[sources[name][0]][1] for name in _VECTORS[kind]),
            tuple(float(sources[name][1]) for name in _VECTORS[kind]))


_LAYOUT_SPECS = {kind: functools.lru_cache(maxsize=None)(functools.partial(_layout_spec, kind)) for kind in _KINDS}


def _in_threads(work, items) -> list:
    """work(*item) for each item, in READ_THREADS threads (this one among them): the results in order, or
    the first error in that order raised (no item is started after an error). Plain threads taking the
    next item: concurrent.futures would cost ~5 ms to import."""
    items = list(items)
    if READ_THREADS < 2 or len(items) < 2:
        return [work(*item) for item in items]
    results, failed, lock = [None] * len(items), [], threading.Lock()
    take = iter(range(len(items)))

    def run():
        while not failed:
            with lock:
                i = next(take, None)
            if i is None:
                return
            try:
                results[i] = (work(*items[i]), None)
            except Exception as exc:   # re-raised below, in item order
                results[i] = (None, exc)
                failed.append(i)

    threads = [threading.Thread(target=run, daemon=True) for _ in range(min(READ_THREADS, len(items)) - 1)]
    for thread in threads:
        thread.start()
    try:
        run()
    finally:
        failed.append(None)    # stop the others (KeyboardInterrupt) and wait for them
        for thread in threads:
            thread.join()
    for result, error in results:   # items are taken in order: one not run comes after one that failed
        if error is not None:
            raise error
    return [result for result, _ in results]


def _read_general(data: bytes, name: str, options) -> tuple:
    """The mcap library's StreamReader + mcap_ros2's decoder: any layout, any chunking, one message at a time."""
    from mcap.records import Channel, DataEnd, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError, StreamReader
    from mcap_ros2.decoder import DecoderFactory

    scan, factory, messages, truncated = _Scan(), DecoderFactory(), {}, None
    cut = _scan(data).truncated_at
    if cut is not None:          # end the stream at the last complete record: the library then stops cleanly
        data, truncated = data[:cut], f"the last record, at byte {cut}, is incomplete"
    try:
        for record in StreamReader(BytesIO(data), validate_crcs=True, record_size_limit=None).records:
            if isinstance(record, Schema):
                scan.schemas[record.id] = record
            elif isinstance(record, Channel):
                scan.channels[record.id] = record
            elif isinstance(record, Metadata):
                scan.metadata.append(record)
            elif isinstance(record, DataEnd):
                scan.data_end = True
            elif isinstance(record, Message):
                channel = scan.channels.get(record.channel_id)
                if channel is not None and _schema_name(scan, channel) in _IMU_TYPES + _MAG_TYPES:
                    messages.setdefault(record.channel_id, []).append(record)
    except CRCValidationError as exc:
        raise ImutoolError(f"the file is corrupt ({exc})") from None
    except Exception as exc:  # EndOfFile (no footer), struct.error, zstd errors… where a file was cut
        truncated = truncated or f"no footer ({type(exc).__name__})"
    if scan.data_end:
        truncated = None
    imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=True)
    mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
    results = []
    for channel, kind in ((imu, "imu"), (mag, "mag")):
        count = len(messages.get(channel.id, ())) if channel is not None else 0
        out = _Samples(kind, count)
        results.append(out)
        if not count:
            continue
        try:
            decoder = factory.decoder_for("cdr", scan.schemas[channel.schema_id])
            decoded = [decoder(m.data) for m in messages[channel.id]]
        except Exception as exc:  # McapROS2DecodeError, struct.error, ValueError from a damaged message
            reason = " ".join(str(exc).split())     # one line, whatever the decoder said
            raise ImutoolError(f"cannot decode the {channel.topic} messages ({type(exc).__name__}: {reason})") from None
        sec = np.array([m.header.stamp.sec for m in decoded], dtype=np.int64)
        sec = np.where(sec >= 2**31, sec - 2**32, sec)   # mcap_ros2 reads the int32 sec as uint32
        nanosec = np.array([m.header.stamp.nanosec for m in decoded], dtype=np.int64)
        log_time = np.array([m.log_time for m in messages[channel.id]], dtype=np.uint64)
        if kind == "imu":
            vectors = {"acc": _xyz([m.linear_acceleration for m in decoded]),
                       "gyr": _xyz([m.angular_velocity for m in decoded])}
        else:
            vectors = {"mag": _xyz([m.magnetic_field for m in decoded]) * UT_PER_TESLA}
        out.frame_id = decoded[0].header.frame_id
        out.put(time=cdr.seconds(sec, nanosec), log_time=log_time, **vectors)
    return scan, imu, mag, results[0], results[1], truncated


def _xyz(vectors) -> np.ndarray:
    return np.array([(v.x, v.y, v.z) for v in vectors], dtype=np.float64).reshape(-1, 3)


def _read_source(source) -> tuple[bytes, str]:
    """The whole input: stdin read to its end; a file memory-mapped, so that chunks of topics that are not
    read (a robot's camera images) are never loaded."""
    if hasattr(source, "read"):   # an open stream (a named pipe): read to its end
        return source.read(), str(getattr(source, "name", "<stream>"))
    if str(source) == "-":
        return sys.stdin.buffer.read(), "<stdin>"
    try:
        with open(source, "rb") as stream:
            info = os.fstat(stream.fileno())
            if not stat.S_ISREG(info.st_mode) or not info.st_size:     # a FIFO, /dev/stdin, an empty file
                return stream.read(), str(source)
            return mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ), str(source)
    except IsADirectoryError:
        raise ImutoolError(f"{source}: is a directory, not a recording") from None
    except OSError as exc:
        raise ImutoolError(f"{source}: cannot read ({exc.strerror})") from None


def read(source, options=None):
    """Read an MCAP file ('-' = stdin) into a :class:`~imutool.Recording` (SI units, mag in µT).

    ``options.imu_topic`` / ``options.mag_topic`` pick the channels when there are several.
    """
    from imutool.formats import ReadOptions
    options = options or ReadOptions()
    data, name = _read_source(source)
    try:
        return _read(data, name, options)
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc}") from None


def _read(data: bytes, name: str, options, general: bool = False):
    """Read MCAP bytes; ``general`` forces the mcap-library path (tests compare the two paths)."""
    if not data:
        raise ImutoolError("empty file")
    if data[:len(_MAGIC)] != _MAGIC:
        raise ImutoolError("not an MCAP file (no MCAP magic at the start)")
    with _gc_paused():
        return _read_records(data, name, options, general)


@contextlib.contextmanager
def _gc_paused():
    """The cyclic garbage collector paused: a read creates no cycles, yet its objects (records, arrays)
    trigger collections that traverse every live object."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _read_records(data: bytes, name: str, options, general: bool):
    scan = _scan(data)
    complete = scan.data_end        # a cut summary loses no samples
    try:
        if scan.loose_messages or general:
            raise _NotFast("messages outside chunks" if scan.loose_messages else "general path asked for")
        _walk_unindexed(data, scan)
        imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=True)
        mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
        imu_samples, mag_samples = _read_fast(data, scan, imu, mag)
        truncated = None if complete else (
            f"the last record, at byte {scan.truncated_at}, is incomplete" if scan.truncated_at is not None
            else "no data end / footer")
    except _NotFast:
        scan, imu, mag, imu_samples, mag_samples, truncated = _read_general(data, name, options)
    if truncated and not len(imu_samples.get("time")):
        raise ImutoolError(f"truncated MCAP file ({truncated}) without a single complete chunk of IMU samples")
    if truncated:
        warnings.warn(f"{name}: truncated MCAP file ({truncated}; was the recorder killed?): read every complete "
                      f"chunk ({len(imu_samples.get('time'))} IMU samples); the rest of the file is lost",
                      stacklevel=4)
    return _recording(scan, imu, mag, imu_samples, mag_samples, name)


def _times(samples: _Samples, what: str, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Sample times from header.stamp (log_time when all stamps are zero), and the order sorting them."""
    time, unsorted = samples.get("time"), samples.unsorted
    if len(time) and not (time.any() if samples.stamped is None else samples.stamped):
        warnings.warn(f"{name}: every {what} header.stamp is zero; using the MCAP log_time instead", stacklevel=5)
        time, unsorted = samples.get("log_time").astype(np.float64) * 1e-9, None
    if unsorted is None:   # = (np.diff(time) < 0).any(), without an (N,) float temporary
        unsorted = len(time) > 1 and bool((time[1:] < time[:-1]).any())
    order = None
    if unsorted:
        order = np.argsort(time, kind="stable")
        warnings.warn(f"{name}: {what} messages are not in header.stamp order; sorted them by stamp", stacklevel=5)
        time = time[order]
    return time, order


def _recording(scan: _Scan, imu, mag, imu_samples: _Samples, mag_samples: _Samples, name: str):
    from imutool.recording import Recording
    time, order = _times(imu_samples, "IMU", name)
    acc, gyr = imu_samples.get("acc"), imu_samples.get("gyr")
    if order is not None:
        acc, gyr = acc[order], gyr[order]
    mag_time = mag_values = None
    if mag is not None:
        mag_time, order = _times(mag_samples, "magnetometer", name)
        mag_values = mag_samples.get("mag")
        if order is not None:
            mag_values = mag_values[order]
    meta = {}
    for record in scan.metadata:
        if record.name == METADATA_NAME:
            meta.update(_meta_from_strings(record.metadata))
        else:
            meta.setdefault("mcap_metadata", {})[record.name] = dict(record.metadata)
    meta.update(source=name, format="mcap")
    meta["mcap"] = {"imu_topic": imu.topic, "frame_id": imu_samples.frame_id}
    if mag is not None:
        meta["mcap"]["mag_topic"] = mag.topic
    return Recording(time=time, acc=acc, gyr=gyr, mag=mag_values, mag_time=mag_time, meta=meta)
