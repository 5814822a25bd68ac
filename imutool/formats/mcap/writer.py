"""Writing MCAP: whole recordings (:func:`write`), live recording (:class:`RecordingWriter`) and fused
orientation (:func:`write_orientation`), through one container that merges channels into zstd chunks."""

from __future__ import annotations

import struct
import sys
import zlib

import numpy as np
from numpy.lib.stride_tricks import as_strided

from imutool import __version__
from imutool.errors import ImutoolError
from imutool.fileio import CountingWriter, InPlaceWriter, atomic_output
from imutool.formats import cdr
from imutool.formats.mcap.wire import (
    CALIBRATION_ATTACHMENT, CHUNK_SIZE, FRAME_ID, IMU_TOPIC, IMU_TYPE, MAG_TOPIC, MAG_TYPE, MAGIC, METADATA_NAME,
    OP_CHANNEL, OP_CHUNK, OP_FOOTER, OP_MESSAGE, OP_MESSAGE_INDEX, OP_SCHEMA, ORIENTATION_TOPIC, TF_TOPIC, TF_TYPE,
    UT_PER_TESLA, WORLD_FRAME, meta_strings, record_dtype)

_BLOCK = 1 << 15   # samples per block when writing a whole recording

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
        self._crc = 0                  # CRC-32 of the data section written so far (magic included)
        self._put(MAGIC)
        self._write(Header(profile="ros2", library=f"imutool/{__version__}"))

    def _put(self, data: bytes) -> None:
        """Write bytes of the data section."""
        self._crc = zlib.crc32(data, self._crc)
        self._stream.write(data)

    def _write(self, record) -> tuple[int, int]:
        record.write(self._builder)
        data = self._builder.end()
        offset = self._stream.tell()
        self._put(data)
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
        """Queue structured Message ``records`` (see :func:`record_dtype`; log_time set) for a channel and,
        with ``emit``, write every chunk that is full. Each channel's messages must come in time order."""
        if not len(records):
            return
        records["opcode"] = OP_MESSAGE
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
        from mcap.records import ChunkIndex
        raw = data.tobytes()
        compressed = self._compressor.compress(raw)
        start, end = int(times.min()), int(times.max())
        content = struct.pack("<QQQI", start, end, len(raw), zlib.crc32(raw)) + struct.pack("<I", 4) + b"zstd"
        content += struct.pack("<Q", len(compressed))
        chunk_offset = self._stream.tell()
        self._put(struct.pack("<BQ", OP_CHUNK, len(content) + len(compressed)) + content)
        self._put(compressed)
        index_start = self._stream.tell()
        index_offsets, parts = {}, []
        for k in np.unique(label):
            where = label == k
            pairs = np.column_stack([times[where], offsets[where].astype(np.uint64)]).astype("<u8").tobytes()
            index_offsets[ids[k]] = index_start + sum(map(len, parts))
            parts.append(struct.pack("<BQHI", OP_MESSAGE_INDEX, 6 + len(pairs), ids[k], len(pairs)) + pairs)
        self._put(b"".join(parts))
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
        from mcap.data_stream import RecordBuilder
        from mcap.records import DataEnd, Statistics, SummaryOffset
        self._emit(final=True)
        self._write(DataEnd(data_section_crc=self._crc))
        summary_start = self._stream.tell()
        builder, offsets = RecordBuilder(), []
        start, end = self._time_range or (0, 0)
        groups = [
            (OP_SCHEMA, list(self._schemas.values())),
            (OP_CHANNEL, list(self._channels.values())),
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
        footer_head = struct.pack("<BQQQ", OP_FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._stream.write(summary + footer_head + struct.pack("<I", crc) + MAGIC)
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
    records = np.zeros(len(time), dtype=record_dtype(cdr.imu_fields(len(frame))))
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
    records = np.zeros(len(time), dtype=record_dtype(cdr.magnetic_field_fields(len(frame))))
    sec, nanosec, records["log_time"] = _log_time(time)
    cdr.fill_header(records, sec, nanosec, frame)
    records["magnetic_field"] = np.asarray(mag_ut, dtype=np.float64) / UT_PER_TESLA
    return records


def _tf_records(time, quat_xyzw) -> np.ndarray:
    """Message records of tf2_msgs/msg/TFMessage with one transform world → imu_link (rotation only)."""
    parent, child = cdr.frame_bytes(WORLD_FRAME), cdr.frame_bytes(FRAME_ID)
    records = np.zeros(len(time), dtype=record_dtype(cdr.tf_message_fields(len(parent), len(child))))
    sec, nanosec, records["log_time"] = _log_time(time)
    records["transforms_len"] = 1
    cdr.fill_header(records, sec, nanosec, parent)
    records["child_frame_id_len"] = len(child)
    records["child_frame_id"] = child
    records["rotation"] = quat_xyzw
    return records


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
            container.add_metadata(METADATA_NAME, meta_strings(recording.meta))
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
            self._stream, self._owned = InPlaceWriter(dest), True   # write errors name the file
        self._container = _Container(self._stream, flush_chunks=True)
        self._imu = self._container.add_channel(IMU_TOPIC, IMU_TYPE)
        self._mag = None
        self._written_meta = meta_strings(self.meta)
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
        strings = meta_strings(self.meta)
        if strings != self._written_meta:
            self._container.add_metadata(METADATA_NAME, strings)
        self._container.finish()
        if self._owned:
            self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()


def write_orientation(orientation, dest, recording=None) -> None:
    """Write ``/imu/data`` (sensor_msgs/msg/Imu with orientation) and ``/tf`` (world → imu_link).

    ROS uses ENU world frames (REP-103), so an orientation in NED (or NWU) is re-expressed in ENU first;
    the metadata record says so (``frame`` and ``earth_frame``: enu, ``source_frame``). ``recording``: the
    IMU samples the orientation was fused from (the same times): /imu/data then carries their angular
    velocity (rad/s) and linear acceleration (m/s², sensor frame), as REP-145 describes it (imu/data_raw
    with a quaternion), covariances unknown (0) as in imutool's /imu/data_raw; without it they are marked
    "no estimate" (covariance[0] = -1).
    """
    if recording is not None and not np.array_equal(recording.time, orientation.time):
        raise ImutoolError("MCAP: the recording's IMU samples are not at the orientation's times")
    enu = orientation.in_frame("enu") if orientation.frame != "enu" else orientation
    xyzw = enu.quat[:, [1, 2, 3, 0]]
    with atomic_output(dest, "wb") as stream:
        container = _Container(stream)
        imu = container.add_channel(ORIENTATION_TOPIC, IMU_TYPE)
        tf = container.add_channel(TF_TOPIC, TF_TYPE)
        container.add_metadata(METADATA_NAME, meta_strings(
            {**orientation.meta, "frame": "enu", "earth_frame": "enu", "source_frame": orientation.frame}))
        for i0 in range(0, len(enu.time), _BLOCK):
            part = slice(i0, i0 + _BLOCK)
            acc, gyr = (recording.acc[part], recording.gyr[part]) if recording is not None else (None, None)
            container.add_messages(imu, _imu_records(enu.time[part], acc, gyr, orientation=xyzw[part]), emit=False)
            container.add_messages(tf, _tf_records(enu.time[part], xyzw[part]))
        container.finish()
