"""Reading MCAP into a Recording: the channels chosen, the fast path tried, the mcap library's reader
for what it does not decode, the samples put in time order."""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import stat
import sys
import warnings
from io import BytesIO, StringIO

import numpy as np

from imutool.errors import ImutoolError
from imutool.formats import cdr
from imutool.formats.mcap import integrity
from imutool.formats.mcap.fast import Damaged, NotFast, Samples, read_channels
from imutool.formats.mcap.scan import Scan, audit, scan_file, walk_unindexed
from imutool.formats.mcap.wire import IMU_TYPE, MAG_TYPE, MAGIC, METADATA_NAME, UT_PER_TESLA, meta_from_strings


class UnsupportedEncoding(ImutoolError):
    """The IMU (or magnetometer) channels to read carry messages in another encoding than CDR (ROS 2),
    e.g. ``ros1`` from ``mcap convert`` of a ROS 1 bag: another reader must decode them. ``topics``:
    those channels' topics; ``encodings``: their message encodings."""

    def __init__(self, message: str, topics: list, encodings: list):
        super().__init__(message)
        self.topics, self.encodings = topics, encodings


def schema_name(scan: Scan, channel) -> str:
    schema = scan.schemas.get(channel.schema_id)
    return schema.name if schema is not None else ""


def _channels_of(scan: Scan, types: tuple, encoded: bool = True) -> list:
    """The channels of a schema in ``types``: those with CDR messages, or (``encoded`` False) the others."""
    return [c for c in scan.channels.values()
            if (c.message_encoding == "cdr") == encoded and schema_name(scan, c) in types]


def _pick(scan: Scan, types: tuple, topic: str | None, what: str, option: str, required: bool):
    """The channel of ``types`` to read: ``topic`` if given, else the only one (error when ambiguous);
    UnsupportedEncoding when the channel to read has no CDR messages."""
    candidates, foreign = _channels_of(scan, types), _channels_of(scan, types, encoded=False)
    if topic is not None:
        foreign = [c for c in foreign if c.topic == topic]
    if foreign and (topic is not None or not candidates):
        raise UnsupportedEncoding(
            f"{_topic_list(foreign, scan)}: {'/'.join(sorted({c.message_encoding for c in foreign}))} messages; "
            "imutool reads MCAP messages encoded as cdr (ROS 2)",
            [c.topic for c in foreign], [c.message_encoding for c in foreign])
    if topic is not None:
        for channel in candidates:
            if channel.topic == topic:
                return _with_header(scan, channel)
        raise ImutoolError(f"no {types[0]} topic {topic!r} (available: {_topic_list(candidates)}; "
                           f"all topics: {_topic_list(scan.channels.values(), scan)})")
    if len(candidates) == 1:
        return _with_header(scan, candidates[0])
    if len(candidates) > 1:
        raise ImutoolError(f"several {what} topics ({_topic_list(candidates)}): choose one with {option}")
    if required:
        raise ImutoolError(f"no {types[0]} channel (topics: {_topic_list(scan.channels.values(), scan)})")
    return None


_HEADER_TYPES = ("std_msgs/Header", "std_msgs/msg/Header", "Header")


def _with_header(scan: Scan, channel):
    """``channel``, after checking that its ros2msg schema begins with a std_msgs/Header (an error naming
    the topic otherwise: imutool reads header.stamp and the layout after it)."""
    schema = scan.schemas.get(channel.schema_id)
    if schema is None or schema.encoding != "ros2msg" or not schema.data:
        return channel
    text = bytes(schema.data).decode(errors="replace")
    fields = (line.split("#", 1)[0].split() for line in text.splitlines())
    first = next((f for f in fields if f), None)
    if first is None or first[0] in _HEADER_TYPES or first[1:2] == ["header"]:
        return channel
    raise ImutoolError(f"{channel.topic}: its {schema.name} schema (Schema record {schema.id}) has no header; its "
                       f"first field is {' '.join(first)!r}")


def _topic_list(channels, scan: Scan | None = None) -> str:
    names = [f"{c.topic} [{schema_name(scan, c)}]" if scan else c.topic for c in channels]
    return ", ".join(sorted(names)) or "none"


_IMU_TYPES = (IMU_TYPE, "sensor_msgs/Imu")
_MAG_TYPES = (MAG_TYPE, "sensor_msgs/MagneticField")
def _read_general(data: bytes, name: str, options, summary) -> tuple:
    """The mcap library's StreamReader + mcap_ros2's decoder: any layout, any chunking, one message at a time;
    the chunk and data section CRCs checked (a chunk's is an error, the data section's a warning)."""
    from mcap.records import Channel, DataEnd, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError, StreamReader
    from mcap_ros2.decoder import DecoderFactory

    scan, factory, messages, truncated, notes = Scan(), DecoderFactory(), {}, None, []
    cut = scan_file(data).truncated_at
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
                scan.data_end = len(data)
            elif isinstance(record, Message):
                channel = scan.channels.get(record.channel_id)
                if channel is not None and schema_name(scan, channel) in _IMU_TYPES + _MAG_TYPES:
                    messages.setdefault(record.channel_id, []).append(record)
    except CRCValidationError as exc:
        if not isinstance(exc.record, DataEnd):
            raise ImutoolError(f"the file is corrupt ({exc})") from None
        scan.data_end = len(data)    # the last record of the data section: every message was read
        notes.append(f"the data section fails its CRC (DataEnd says {exc.expected:08x}, the bytes give "
                     f"{exc.actual:08x}): the file is damaged")
    except Exception as exc:  # EndOfFile (no footer), struct.error, zstd errors… where a file was cut
        truncated = truncated or f"no footer ({type(exc).__name__})"
    if scan.data_end:
        truncated = None
    imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=True)
    mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
    results = []
    for channel, kind in ((imu, "imu"), (mag, "mag")):
        count = len(messages.get(channel.id, ())) if channel is not None else 0
        out = Samples(kind, count)
        results.append(out)
        if not count:
            continue
        schema = scan.schemas[channel.schema_id]
        try:
            with contextlib.redirect_stdout(StringIO()):    # mcap_ros2 prints parse errors to stdout
                decoder = factory.decoder_for("cdr", schema)
        except Exception as exc:  # InvalidFieldDefinition, NameError, UnicodeDecodeError… from a damaged schema
            reason = " ".join(str(exc).split())
            raise ImutoolError(f"Schema record {schema.id} ({schema.name}) of {channel.topic} cannot be parsed "
                               f"({type(exc).__name__}: {reason})") from None
        try:
            decoded = [decoder(m.data) for m in messages[channel.id]]
        except Exception as exc:  # McapROS2DecodeError, struct.error, ValueError from a damaged message
            reason = " ".join(str(exc).split())     # one line, whatever the decoder said
            raise ImutoolError(f"cannot decode the {channel.topic} messages ({type(exc).__name__}: {reason})") from None
        try:
            sec = np.array([m.header.stamp.sec for m in decoded], dtype=np.int64)
            nanosec = np.array([m.header.stamp.nanosec for m in decoded], dtype=np.int64)
            if kind == "imu":
                vectors = {"acc": _xyz([m.linear_acceleration for m in decoded]),
                           "gyr": _xyz([m.angular_velocity for m in decoded])}
            else:
                vectors = {"mag": _xyz([m.magnetic_field for m in decoded]) * UT_PER_TESLA}
            out.frame_id = decoded[0].header.frame_id
        except AttributeError as exc:   # a schema of that name, without the fields it should have
            raise ImutoolError(f"{channel.topic}: its {schema_name(scan, channel)} schema has no "
                               f"{exc.name!r} field") from None
        sec = np.where(sec >= 2**31, sec - 2**32, sec)   # mcap_ros2 reads the int32 sec as uint32
        log_time = np.array([m.log_time for m in messages[channel.id]], dtype=np.uint64)
        out.put(time=cdr.seconds(sec, nanosec), log_time=log_time, **vectors)
    if summary is not None:
        channels = [c for c in (imu, mag) if c is not None]
        notes += integrity.summary_notes(summary, channels, {c.id: len(messages.get(c.id, ())) for c in channels},
                                         {}, None)
    return scan, imu, mag, results[0], results[1], truncated, notes


def _xyz(vectors) -> np.ndarray:
    return np.array([(v.x, v.y, v.z) for v in vectors], dtype=np.float64).reshape(-1, 3)


def read_source(source) -> tuple[bytes, str]:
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
    data, name = read_source(source)
    try:
        return read_bytes(data, name, options)
    except ImutoolError as exc:      # the same error (UnsupportedEncoding keeps its class), named
        exc.args = (f"{name}: {exc}",)
        raise exc from None


def read_bytes(data: bytes, name: str, options, general: bool = False):
    """Read MCAP bytes; ``general`` forces the mcap-library path (tests compare the two paths)."""
    if not data:
        raise ImutoolError("empty file")
    if data[:len(MAGIC)] != MAGIC:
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
    scan = scan_file(data)
    complete = scan.data_end is not None        # a cut summary loses no samples
    summary = integrity.read_summary(data, scan.data_end) or integrity.walked_summary(data, scan)
    try:
        if scan.loose_messages or general:
            raise NotFast("messages outside chunks" if scan.loose_messages else "general path asked for")
        walk_unindexed(data, scan)
        imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=True)
        mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
        imu_samples, mag_samples, notes = _read_checked(data, scan, summary, imu, mag)
        truncated = None if complete else (
            f"the last record, at byte {scan.truncated_at}, is incomplete" if scan.truncated_at is not None
            else "no data end / footer")
    except NotFast:
        scan, imu, mag, imu_samples, mag_samples, truncated, notes = _read_general(data, name, options, summary)
    for note in notes:
        warnings.warn(f"{name}: {note}", stacklevel=4)
    if truncated and not len(imu_samples.get("time")):
        raise ImutoolError(f"truncated MCAP file ({truncated}) without a single complete chunk of IMU samples")
    if truncated:
        warnings.warn(f"{name}: truncated MCAP file ({truncated}; was the recorder killed?): read every complete "
                      f"chunk ({len(imu_samples.get('time'))} IMU samples); the rest of the file is lost",
                      stacklevel=4)
    return _recording(scan, imu, mag, imu_samples, mag_samples, name)


def _read_checked(data: bytes, scan: Scan, summary, imu, mag) -> tuple[Samples, Samples, list]:
    """The fast read, checked: when a chunk is corrupt, its records disagree with its message indexes, or
    the Statistics count other numbers than were read, every chunk's records are read as the truth and
    read again; returns the samples and the warnings (integrity.check)."""
    wanted = [(imu, "imu")] + ([(mag, "mag")] if mag is not None else [])
    samples, notes = _read_checked_channels(data, scan, summary, wanted)
    return samples[0], samples[1] if mag is not None else Samples("mag"), notes


def _read_checked_channels(data: bytes, scan: Scan, summary, wanted: list) -> tuple[list, list]:
    """:func:`_read_checked` of the channels ``wanted`` [(channel, kind), …]: their Samples and the warnings."""
    channels = [c for c, _ in wanted]

    def counted(samples):
        return {c.id: len(s.get("time")) for c, s in zip(channels, samples)}

    wanted_chunks = np.unique(scan.entries["chunk"][np.isin(scan.entries["channel"], [c.id for c in channels])])
    crc = integrity.DataSectionCrc(data, scan, int(scan.chunks["usize"][wanted_chunks].sum()))
    try:
        samples, found = _read_audited(data, scan, summary, wanted, counted)
    finally:
        crc.wait()      # also on an error: the thread reads ``data`` (a memory-mapped file)
    return samples, integrity.check(scan, summary, channels, counted(samples), found, crc)


def _read_audited(data: bytes, scan: Scan, summary, wanted, counted) -> tuple:
    """read_channels, then (on a Damaged chunk, or other counts than the Statistics say) scan.audit and
    read_channels again: the samples and the audit (None when there was none)."""
    try:
        if not scan.damaged:
            samples = read_channels(data, scan, wanted)
            said = (summary.channel_counts or {}) if summary is not None and not summary.problem else {}
            if all(said.get(cid, count) == count for cid, count in counted(samples).items()):
                return samples, None
    except Damaged:
        pass
    found = audit(data, scan)
    try:
        samples = read_channels(data, scan, wanted)
    except Damaged:   # not expected: the indexes are the records now, the corrupt chunks left out
        raise ImutoolError("the chunks cannot be read consistently (damaged file)") from None
    if found.corrupt and any(kind == "imu" and not len(s.get("time")) for (_, kind), s in zip(wanted, samples)):
        raise ImutoolError(f"{found.corrupt[0][0]}, and no chunk with IMU samples is intact")
    return samples, found


def channel_types(source) -> list:
    """(topic, schema name, message encoding) of every channel, from imutool's scan of the records (a file
    without summary, cut short, too); [] when it is no readable MCAP (:func:`read` says why)."""
    data, _ = read_source(source)
    if data[:len(MAGIC)] != MAGIC:
        return []
    try:
        scan = scan_file(data)
    except ImutoolError:
        return []
    return [(c.topic, schema_name(scan, c), c.message_encoding) for c in scan.channels.values()]


def read_topics(source, topics: list) -> list:
    """One Recording per (IMU topic, magnetometer topic or None) of ``topics``, from one pass over the file
    (scanned, checked and decompressed once). A file the fast path does not read in one go (messages
    outside chunks, truncated, damaged, other layouts) is read topic by topic with :func:`read`."""
    from imutool.formats import ReadOptions

    def one_by_one():
        return [read(source, ReadOptions(imu_topic=imu, mag_topic=mag)) for imu, mag in topics]

    data, name = read_source(source)
    if data[:len(MAGIC)] != MAGIC:
        return one_by_one()
    try:
        with _gc_paused():
            scan = scan_file(data)
            if scan.loose_messages or scan.data_end is None or scan.damaged:
                return one_by_one()
            summary = integrity.read_summary(data, scan.data_end) or integrity.walked_summary(data, scan)
            walk_unindexed(data, scan)
            pairs = [(_pick(scan, _IMU_TYPES, imu, "IMU", "--imu-topic", required=True),
                      None if mag is None else _pick(scan, _MAG_TYPES, mag, "magnetometer", "--mag-topic", False))
                     for imu, mag in topics]
            wanted = list({c.id: (c, kind) for pair in pairs for c, kind in zip(pair, ("imu", "mag"))
                           if c is not None}.values())
            samples, notes = _read_checked_channels(data, scan, summary, wanted)
    except NotFast:
        return one_by_one()
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc}") from None
    for note in notes:
        warnings.warn(f"{name}: {note}", stacklevel=3)
    found = {c.id: s for (c, _), s in zip(wanted, samples)}
    return [_recording(scan, imu, mag, found[imu.id], found[mag.id] if mag is not None else Samples("mag"), name)
            for imu, mag in pairs]


def _times(samples: Samples, what: str, name: str) -> tuple[np.ndarray, np.ndarray]:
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


def _recording(scan: Scan, imu, mag, imu_samples: Samples, mag_samples: Samples, name: str):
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
    meta = recording_meta(scan, imu, mag, imu_samples.frame_id, name)
    return Recording(time=time, acc=acc, gyr=gyr, mag=mag_values, mag_time=mag_time, meta=meta)


def recording_meta(scan: Scan, imu, mag, frame_id: str, name: str) -> dict:
    """``Recording.meta`` of an MCAP read: its metadata records, source, format and the topics read."""
    meta = {}
    for record in scan.metadata:
        if record.name == METADATA_NAME:
            meta.update(meta_from_strings(record.metadata))
        else:
            meta.setdefault("mcap_metadata", {})[record.name] = dict(record.metadata)
    meta.update(source=name, format="mcap")
    meta["mcap"] = {"imu_topic": imu.topic, "frame_id": frame_id}
    if mag is not None:
        meta["mcap"]["mag_topic"] = mag.topic
    return meta
