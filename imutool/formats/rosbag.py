"""ROS bags: ROS 1 ``.bag``, ROS 2 bag folders (``metadata.yaml`` + ``.db3`` or ``.mcap``), bare ``.db3``
files, and MCAP whose messages are ROS 1 serialised (what ``mcap convert`` makes of a ROS 1 bag).

sensor_msgs/Imu (linear_acceleration m/s², angular_velocity rad/s) and sensor_msgs/MagneticField (tesla)
are read into a :class:`~imutool.Recording` (mag in µT); time is header.stamp (the bag's receive time when
every stamp is zero). A message has a fixed layout once its frame_id's length is known, so messages are
decoded in bulk with numpy, grouped by length, never one by one:

- ROS 1 (``.bag`` v2.0 and ``ros1`` MCAP): ``seq u32, sec u32, nsec u32, frame_id (u32 length + bytes)``,
  then the float64 fields packed without padding. The ``.bag`` file is walked here, chunk by chunk, with the
  bag's own per-chunk index giving where each message is; rosbags reads the ROS 2 bags.
- ROS 2 (CDR): the layouts of :mod:`imutool.formats.cdr`. A ROS 2 bag folder holding MCAP files goes
  through imutool's own MCAP reader.
"""

from __future__ import annotations

import bz2
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from imutool.errors import ImutoolError
from imutool.formats import _bunzip, cdr

ROS1_MAGIC = b"#ROSBAG V2.0\n"
IMU_TYPES = ("sensor_msgs/msg/Imu", "sensor_msgs/Imu")
MAG_TYPES = ("sensor_msgs/msg/MagneticField", "sensor_msgs/MagneticField")
UT_PER_TESLA = 1e6

# ROS 1 serialisation: the fields after the header, packed (no alignment)
_ROS1_BODY = {"imu": [("orientation", "<f8", (4,)), ("orientation_covariance", "<f8", (9,)),
                      ("angular_velocity", "<f8", (3,)), ("angular_velocity_covariance", "<f8", (9,)),
                      ("linear_acceleration", "<f8", (3,)), ("linear_acceleration_covariance", "<f8", (9,))],
              "mag": [("magnetic_field", "<f8", (3,)), ("magnetic_field_covariance", "<f8", (9,))]}
_NEEDED = {"imu": ("header", "angular_velocity", "linear_acceleration"), "mag": ("header", "magnetic_field")}
_TYPE_NAMES = {"imu": "sensor_msgs/Imu", "mag": "sensor_msgs/MagneticField"}


def _ros1_layout(kind: str, frame_len: int) -> np.dtype:
    """ROS 1 message of ``kind`` whose frame_id has ``frame_len`` bytes (no NUL)."""
    fields = [("seq", "<u4", ()), ("sec", "<u4", ()), ("nanosec", "<u4", ()), ("frame_id_len", "<u4", ()),
              ("frame_id", f"S{frame_len}", ())] + _ROS1_BODY[kind]
    return np.dtype([(name, fmt, shape) if shape else (name, fmt) for name, fmt, shape in fields])


def _cdr_layout(kind: str, frame_len: int) -> np.dtype:
    """ROS 2 CDR message of ``kind`` whose frame_id takes ``frame_len`` bytes (with its NUL)."""
    fields = cdr.imu_fields(frame_len) if kind == "imu" else cdr.magnetic_field_fields(frame_len)
    return cdr.layout(fields)


# --- decoding messages in bulk ------------------------------------------------------------------------------

@dataclass
class Messages:
    """The raw messages of one topic: their bytes back to back in ``data`` (uint8), where each starts and how
    long it is, and the bag's receive time (ns) of each."""

    topic: str
    msgtype: str
    data: np.ndarray
    start: np.ndarray
    length: np.ndarray
    log_time: np.ndarray

    @classmethod
    def join(cls, topic: str, msgtype: str, blobs: list, log_time) -> "Messages":
        lengths = np.fromiter((len(b) for b in blobs), dtype=np.int64, count=len(blobs))
        start = np.zeros(len(blobs), dtype=np.int64)
        np.cumsum(lengths[:-1], out=start[1:])
        data = np.frombuffer(b"".join(blobs), dtype=np.uint8)
        return cls(topic, msgtype, data, start, lengths, np.asarray(log_time, dtype=np.int64))


@dataclass
class Decoded:
    """One topic decoded: time (s), the (k, 3) vectors in imutool units, frame_id of the first message."""

    topic: str
    time: np.ndarray
    values: dict
    frame_id: str


def _at(data: np.ndarray, dtype) -> np.ndarray:
    """``data`` (uint8) seen as one ``dtype`` item starting at every byte (for gathers at any offsets)."""
    dtype = np.dtype(dtype)
    return np.ndarray((max(len(data) - dtype.itemsize + 1, 0),), dtype=dtype, buffer=data, strides=(1,))


def _u32(data: np.ndarray, positions: np.ndarray) -> np.ndarray:
    return _at(data, "<u4")[positions].astype(np.int64)


def decode(messages: Messages, kind: str, encoding: str, name: str) -> Decoded:
    """Decode Imu (``kind`` 'imu') or MagneticField ('mag') messages serialised as ``encoding`` ('ros1' or
    'cdr'); a message that does not have the layout is an error naming the topic and what is missing."""
    k = len(messages.start)
    data = messages.data
    if k and (messages.length < 16).any():
        raise _layout_error(messages, kind, name, "messages shorter than a header")
    frame_len = _rows(data, messages.start + 12, "<u4").astype(np.int64) if k else np.zeros(0, np.int64)
    layouts, make = {}, (_ros1_layout if encoding == "ros1" else _cdr_layout)
    if not k:
        kinds = []
    elif (messages.length == messages.length[0]).all() and (frame_len == frame_len[0]).all():
        kinds = [int(messages.length[0]) * (1 << 32) + int(frame_len[0])]      # the usual case: one layout
    else:
        kinds = np.unique(messages.length * (1 << 32) + frame_len)
    for length, flen in ((int(key) >> 32, int(key) & 0xFFFFFFFF) for key in kinds):
        if flen > length:       # a damaged length field: no layout can hold it (nor should numpy try)
            raise _layout_error(messages, kind, name, f"a frame_id of {flen} bytes in a message of {length} bytes")
        layout = make(kind, flen)
        if layout.itemsize != length and not (encoding == "cdr" and 0 <= length - layout.itemsize < 8):
            raise _layout_error(messages, kind, name, f"messages of {length} bytes for a frame_id of {flen} "
                                f"bytes, not the {layout.itemsize} of {_TYPE_NAMES[kind]}")
        layouts[length, flen] = layout
    if encoding == "cdr" and k and (data[messages.start + 1] != 1).any():
        raise _layout_error(messages, kind, name, "big-endian CDR")
    sec = np.empty(k, np.int64)
    nanosec = np.empty(k, np.int64)
    vectors = ("angular_velocity", "linear_acceleration") if kind == "imu" else ("magnetic_field",)
    values = {field: np.empty((k, 3)) for field in vectors}
    frame_id = ""
    for (length, flen), layout in layouts.items():
        rows = np.flatnonzero((messages.length == length) & (frame_len == flen)) if len(layouts) > 1 \
            else slice(None)
        block = _rows(data, messages.start[rows], layout)
        sec[rows], nanosec[rows] = block["sec"], block["nanosec"]
        for field in vectors:
            values[field][rows] = block[field]
        if len(block) and (len(layouts) == 1 or rows[0] == 0):
            frame_id = block["frame_id"][0].decode(errors="replace")
    time = cdr.seconds(sec, nanosec)
    if k and not time.any():
        warnings.warn(f"{name}: every {messages.topic} header.stamp is zero; using the bag's receive time",
                      stacklevel=3)
        time = messages.log_time.astype(np.float64) * 1e-9
    if kind == "imu":
        out = {"gyr": values["angular_velocity"], "acc": values["linear_acceleration"]}
    else:
        out = {"mag": values["magnetic_field"] * UT_PER_TESLA}
    return Decoded(messages.topic, time, out, frame_id)


def first_frame(messages: Messages, encoding: str) -> str:
    """The frame_id of the first message ('' without messages): after the stamp, a u32 length (ROS 1: of the
    bytes; CDR: including the NUL) and the bytes."""
    if not len(messages.start):
        return ""
    first = int(messages.start[0])
    size = int(_u32(messages.data, messages.start[:1] + 12)[0]) - (encoding == "cdr")
    return messages.data[first + 16:first + 16 + max(size, 0)].tobytes().decode(errors="replace")


def _rows(data: np.ndarray, starts: np.ndarray, layout) -> np.ndarray:
    """The ``layout`` items starting at ``starts`` of ``data`` (uint8): a view when the starts are evenly
    spaced (messages back to back), else a gather."""
    layout = np.dtype(layout)
    step = _spacing(starts)
    if step is not None and step >= layout.itemsize:
        return np.ndarray((len(starts),), dtype=layout, buffer=data, offset=int(starts[0]), strides=(step,))
    return _at(data, f"V{layout.itemsize}")[starts].view(layout)


def _spacing(starts: np.ndarray) -> int | None:
    """The distance between consecutive ``starts`` when it is one and the same (and positive), else None."""
    if len(starts) < 2:
        return None
    step = int(starts[1] - starts[0])
    if step > 0 and int(starts[-1] - starts[0]) == step * (len(starts) - 1) and (np.diff(starts) == step).all():
        return step
    return None


def _layout_error(messages: Messages, kind: str, name: str, what: str) -> ImutoolError:
    needed = ", ".join(_NEEDED[kind])
    return ImutoolError(f"{name}: topic {messages.topic} [{messages.msgtype}] cannot be read as "
                        f"{_TYPE_NAMES[kind]} ({what}; needs {needed})")


def missing_fields(definition: str, kind: str) -> list:
    """The fields imutool needs that the (ROS 1 / ros2msg) message ``definition`` text lacks."""
    main = definition.split("\n" + "=" * 10)[0]
    names = {line.split("#")[0].split()[1] for line in main.splitlines()
             if len(line.split("#")[0].split()) >= 2}
    return [field for field in _NEEDED[kind] if field not in names]


# --- choosing the topics ------------------------------------------------------------------------------------

def _namespace(topic: str) -> str:
    return topic.rstrip("/").rsplit("/", 1)[0]


def choose(imu_topics: list, mag_topics: list, options, frame_of=None) -> tuple[str, str | None]:
    """The IMU topic and the magnetometer topic (or None) to read.

    ``--imu-topic``/``--mag-topic`` (``options``) when given; else the only one; with several
    magnetometers, the one in the IMU topic's namespace, else the one whose frame_id (``frame_of(topic)``,
    leading '/' ignored) is the IMU's.
    """
    imu = _chosen(imu_topics, options.imu_topic, "IMU", "--imu-topic", "sensor_msgs/Imu")
    if options.mag_topic is not None:
        return imu, _chosen(mag_topics, options.mag_topic, "magnetometer", "--mag-topic",
                            "sensor_msgs/MagneticField")
    if len(mag_topics) <= 1:
        return imu, (mag_topics[0] if mag_topics else None)
    near = [t for t in mag_topics if _namespace(t) == _namespace(imu)]
    if len(near) != 1 and frame_of is not None:
        frame = frame_of(imu).lstrip("/")
        near = [t for t in (near or mag_topics) if frame_of(t).lstrip("/") == frame]
    if len(near) == 1:
        return imu, near[0]
    raise ImutoolError(f"several magnetometer topics ({', '.join(sorted(mag_topics))}) and none next to "
                       f"{imu}: choose one with --mag-topic")


def _chosen(topics: list, wanted: str | None, what: str, option: str, msgtype: str) -> str:
    listed = ", ".join(sorted(topics)) or "none"
    if wanted is not None:
        if wanted in topics:
            return wanted
        raise ImutoolError(f"no {msgtype} topic {wanted!r} (available: {listed})")
    if len(topics) == 1:
        return topics[0]
    if topics:
        raise ImutoolError(f"several {what} topics ({listed}): choose one with {option}")
    raise ImutoolError(f"no {msgtype} topic")


# --- assembling the recording -------------------------------------------------------------------------------

def recording(imu: Decoded, mag: Decoded | None, name: str, fmt: str, meta: dict | None = None):
    """A Recording from decoded topics, each sorted by stamp when the bag is not (with a warning)."""
    from imutool.recording import Recording
    imu_time, acc, gyr = _sorted(imu, name, "acc", "gyr")
    mag_time = mag_values = None
    if mag is not None:
        mag_time, mag_values = _sorted(mag, name, "mag")
    meta = dict(meta or {})
    meta.update(source=name, format=fmt)
    meta["topics"] = {"imu": imu.topic, "frame_id": imu.frame_id}
    if mag is not None:
        meta["topics"].update(mag=mag.topic, mag_frame_id=mag.frame_id)
        bad = int(np.isnan(mag_values).any(axis=1).sum())
        if bad:
            meta.setdefault("notes", []).append(f"{bad} of {len(mag_values)} {mag.topic} messages hold NaN")
    return Recording(time=imu_time, acc=acc, gyr=gyr, mag=mag_values, mag_time=mag_time, meta=meta)


def _sorted(decoded: Decoded, name: str, *keys):
    time = decoded.time
    if len(time) > 1 and (time[1:] < time[:-1]).any():
        warnings.warn(f"{name}: {decoded.topic} messages are not in header.stamp order; sorted them by stamp",
                      stacklevel=4)
        order = np.argsort(time, kind="stable")
        return (time[order],) + tuple(decoded.values[key][order] for key in keys)
    return (time,) + tuple(decoded.values[key] for key in keys)


def read_topics(name: str, fmt: str, encoding: str, types: dict, fetch, options):
    """The Recording of a bag whose topics are ``types`` {topic: (msgtype, message definition or '')}:
    the topics chosen (:func:`choose`), their definitions checked, ``fetch(topic) -> Messages`` decoded
    as ``encoding`` ('ros1' or 'cdr'); ``fmt`` names the format in meta."""
    cache = {}

    def messages(topic: str) -> Messages:
        if topic not in cache:
            cache[topic] = fetch(topic)
        return cache[topic]

    imu_topics = [t for t, (msgtype, _) in types.items() if msgtype in IMU_TYPES]
    mag_topics = [t for t, (msgtype, _) in types.items() if msgtype in MAG_TYPES]
    try:
        imu, mag = choose(imu_topics, mag_topics, options, lambda topic: first_frame(messages(topic), encoding))
    except ImutoolError as exc:
        listed = ", ".join(sorted(f"{t} [{msgtype}]" for t, (msgtype, _) in types.items())) or "none"
        raise ImutoolError(f"{name}: {exc} (topics: {listed})") from None
    decoded = []
    for topic, kind in ((imu, "imu"), (mag, "mag")):
        if topic is None:
            decoded.append(None)
            continue
        missing = missing_fields(types[topic][1], kind) if types[topic][1] else []
        if missing:
            raise ImutoolError(f"{name}: topic {topic} [{types[topic][0]}] cannot be read as "
                               f"{_TYPE_NAMES[kind]}: its message definition has no {', '.join(missing)}")
        decoded.append(decode(messages(topic), kind, encoding, name))
    if not len(decoded[0].time):
        raise ImutoolError(f"{name}: topic {imu} has no complete message")
    return recording(decoded[0], decoded[1], name, fmt)


# --- ROS 1 .bag ---------------------------------------------------------------------------------------------

_OP_MESSAGE, _OP_INDEX, _OP_CHUNK, _OP_CONNECTION = 2, 4, 5, 7


def _header(raw) -> dict:
    """A bag record header (``len name=value`` fields) as {name: bytes}."""
    fields, pos = {}, 0
    while pos + 4 <= len(raw):
        size = int.from_bytes(raw[pos:pos + 4], "little")
        name, _, value = bytes(raw[pos + 4:pos + 4 + size]).partition(b"=")
        fields[name.decode(errors="replace")] = value
        pos += 4 + size
    return fields


def _records(data, pos: int, end: int):
    """(header, data start, data length) of each complete record in ``data[pos:end]``; then, as the last
    item, (None, position of the first incomplete record or ``end``, 0)."""
    while pos + 8 <= end:
        hlen = int.from_bytes(data[pos:pos + 4], "little")
        if pos + 8 + hlen > end:
            break
        dlen = int.from_bytes(data[pos + 4 + hlen:pos + 8 + hlen], "little")
        if pos + 8 + hlen + dlen > end:
            break
        yield _header(data[pos + 4:pos + 4 + hlen]), pos + 8 + hlen, dlen
        pos += 8 + hlen + dlen
    yield None, pos, 0


def _u32_field(header: dict, key: str) -> int:
    return int.from_bytes(header.get(key, b"")[:4], "little")


@dataclass
class _Chunk:
    compression: str
    size: int
    start: int
    length: int
    index: dict        # connection id -> (k, 3) uint32 [sec, nsec, offset], from the index records after it


class _Ros1Bag:
    """A ROS 1 bag v2.0: its connections and chunks, found by walking the top-level records."""

    def __init__(self, data, name: str):
        self.data, self.name = data, name
        self.array = np.frombuffer(data, dtype=np.uint8)
        self.connections, self.chunks, self.truncated = {}, [], None
        for header, start, length in _records(data, len(ROS1_MAGIC), len(data)):
            if header is None:
                if start < len(data):
                    self.truncated = f"the record at byte {start} is incomplete"
                break
            op = header.get("op", b"\0")[0]
            if op == _OP_CHUNK:
                self.chunks.append(_Chunk(header.get("compression", b"none").decode(),
                                          _u32_field(header, "size"), start, length, {}))
            elif op == _OP_INDEX and self.chunks:
                count = _u32_field(header, "count")
                entries = np.frombuffer(data, dtype="<u4", count=3 * count, offset=start).reshape(count, 3)
                self.chunks[-1].index[_u32_field(header, "conn")] = entries
            elif op == _OP_CONNECTION:
                self._connection(header, data[start:start + length])

    def _connection(self, header: dict, data) -> None:
        fields = _header(data)
        msgtype = fields.get("type", b"").decode(errors="replace")
        self.connections[_u32_field(header, "conn")] = (
            header.get("topic", b"").decode(errors="replace"), msgtype,
            fields.get("message_definition", b"").decode(errors="replace"))

    def chunk_bytes(self, chunk: _Chunk) -> np.ndarray:
        raw = memoryview(self.data)[chunk.start:chunk.start + chunk.length]
        try:
            if chunk.compression == "none":
                return self.array[chunk.start:chunk.start + chunk.length]
            elif chunk.compression == "bz2":     # imutool's decoder; the bz2 module for what it does not take
                out = _bunzip.decompress(raw, chunk.size) or bz2.decompress(raw)
            elif chunk.compression == "lz4":
                import lz4.frame
                out = lz4.frame.decompress(bytes(raw))
            else:
                raise ImutoolError(f"{self.name}: chunk at byte {chunk.start}: unknown compression "
                                   f"{chunk.compression!r}")
        except (OSError, ValueError, RuntimeError) as exc:
            raise ImutoolError(f"{self.name}: chunk at byte {chunk.start} is corrupt ({exc})") from None
        return np.frombuffer(out, dtype=np.uint8)

    def walk_positions(self, records: np.ndarray) -> dict:
        """{connection: (sec, nsec, data start, data length) arrays} of a chunk without an index (a cut bag),
        walked record by record; connections found on the way are added."""
        found = {}
        buffer = records.tobytes()
        for header, start, length in _records(buffer, 0, len(buffer)):
            if header is None:
                break
            op = header.get("op", b"\0")[0]
            if op == _OP_CONNECTION:
                self._connection(header, buffer[start:start + length])
            elif op == _OP_MESSAGE:
                time = header.get("time", bytes(8))
                found.setdefault(_u32_field(header, "conn"), []).append(
                    (int.from_bytes(time[:4], "little"), int.from_bytes(time[4:8], "little"), start, length))
        return {conn: tuple(np.array(rows, dtype=np.int64).reshape(-1, 4).T) for conn, rows in found.items()}


def read_ros1(path, options) -> "Recording":
    """Read a ROS 1 bag (v2.0; chunks uncompressed, bz2 or lz4)."""
    import mmap
    name = str(path)
    try:
        with open(path, "rb") as stream:
            data = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError) as exc:
        raise ImutoolError(f"{name}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    if data[:len(ROS1_MAGIC)] != ROS1_MAGIC:
        version = bytes(data[:16]).split(b"\n")[0].decode(errors="replace")
        raise ImutoolError(f"{name}: not a ROS 1 bag v2.0 (starts with {version!r}); "
                           f"ROS 1's 'rosbag filter IN OUT True' rewrites an old bag as v2.0")
    bag = _Ros1Bag(data, name)
    pieces = _sensor_messages(bag)
    if bag.truncated:
        warnings.warn(f"{name}: truncated bag ({bag.truncated}): read every complete chunk", stacklevel=3)
    conns, types = {}, {}
    for conn, (topic, msgtype, definition) in bag.connections.items():
        conns.setdefault(topic, []).append(conn)
        types.setdefault(topic, (msgtype, definition))
    return read_topics(name, "ros1-bag", "ros1", types,
                       lambda topic: _gather_ros1(bag, pieces, topic, conns[topic]), options)


READ_THREADS = min(4, os.cpu_count() or 1)   # chunks decompressed in parallel (bz2, lz4: without the GIL)
READ_AHEAD = 2                                # chunks in flight per thread (what bounds the memory)


@dataclass
class _Piece:
    """One chunk's messages of one connection: their bytes in ``data`` (uint8) at ``start`` (``length``
    bytes each), and their receive times (ns)."""

    data: np.ndarray
    start: np.ndarray
    length: np.ndarray
    log_time: np.ndarray


def _sensor_messages(bag: _Ros1Bag) -> list:
    """[{connection: _Piece}] per chunk, in chunk order, of the Imu and MagneticField connections.

    A bag with compressed chunks has them decompressed in READ_THREADS threads, at most READ_AHEAD per
    thread ahead of the one being read, and only the sensor messages kept (copied out); a bag without is
    read in place (the pieces point into the file). A chunk whose index or connections are missing (a cut
    bag) is walked record by record."""
    in_place = all(chunk.compression == "none" for chunk in bag.chunks)
    indexed = [bool(chunk.index) and all(conn in bag.connections for conn in chunk.index) for chunk in bag.chunks]

    def work(item):
        chunk, walk = item
        records = bag.chunk_bytes(chunk)
        if walk:
            return chunk, records
        return chunk, _keep_sensors(bag, chunk, records, _indexed_positions(bag, chunk, records), in_place)

    out = []
    items = [(chunk, not ok) for chunk, ok in zip(bag.chunks, indexed)]
    for chunk, result in (map(work, items) if in_place else _in_order(work, items)):
        if isinstance(result, np.ndarray):       # to be walked here, in order: it may add connections
            result = _keep_sensors(bag, chunk, result, bag.walk_positions(result), in_place)
        out.append(result)
    return out


def _in_order(work, items: list):
    """``work(item)`` of each item, in order, computed in READ_THREADS threads at most READ_AHEAD per thread
    ahead of the one taken."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor
    if READ_THREADS < 2 or len(items) < 2:
        yield from map(work, items)
        return
    todo = deque(items)
    with ThreadPoolExecutor(READ_THREADS) as pool:
        first = min(READ_THREADS * READ_AHEAD, len(todo))
        pending = deque(pool.submit(work, todo.popleft()) for _ in range(first))
        while pending:
            result = pending.popleft().result()
            if todo:
                pending.append(pool.submit(work, todo.popleft()))
            yield result


def _keep_sensors(bag: _Ros1Bag, chunk: _Chunk, records: np.ndarray, positions: dict, in_place: bool) -> dict:
    """{connection: _Piece} of the Imu and MagneticField connections among ``positions``
    ({connection: (sec, nsec, data start, data length)} in ``records``, a chunk's records): pointing into
    the file (``in_place``: records are the file's bytes) or copied out."""
    out = {}
    for conn, (sec, nsec, start, length) in positions.items():
        if bag.connections.get(conn, ("", ""))[1] not in IMU_TYPES + MAG_TYPES:
            continue
        log_time = sec * 1_000_000_000 + nsec
        if in_place:
            out[conn] = _Piece(bag.array, start + chunk.start, length, log_time)
        else:
            data, new_start = _copy_out(records, start, length)
            out[conn] = _Piece(data, new_start, length, log_time)
    return out


def _copy_out(records: np.ndarray, start: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The messages at ``start`` (``length`` bytes each) of ``records``, back to back, and where each starts
    now: one gather per distinct length."""
    new_start = np.zeros(len(start), np.int64)
    np.cumsum(length[:-1], out=new_start[1:])
    data = np.empty(int(length.sum()), np.uint8)
    sizes = np.unique(length)
    for size in sizes.tolist():
        rows = np.flatnonzero(length == size) if len(sizes) > 1 else slice(None)
        if size:
            _at(data, f"V{size}")[new_start[rows]] = _at(records, f"V{size}")[start[rows]]
    return data, new_start


def _indexed_positions(bag: _Ros1Bag, chunk: _Chunk, records: np.ndarray) -> dict:
    """{connection: (sec, nsec, data start, data length) arrays} of a chunk's messages, from its index
    (vectorised: record header length, then data length, read at each indexed offset)."""
    out = {}
    for conn, entries in chunk.index.items():
        offset = entries[:, 2].astype(np.int64)
        if offset.size and offset.max() + 8 > len(records):
            raise ImutoolError(f"{bag.name}: chunk at byte {chunk.start}: its index points outside it")
        hlen = _u32(records, offset)
        if offset.size and (offset + hlen + 8).max() > len(records):
            raise ImutoolError(f"{bag.name}: chunk at byte {chunk.start} is corrupt (a record runs past its end)")
        dlen = _u32(records, offset + 4 + hlen)
        start = offset + 8 + hlen
        if offset.size and (start + dlen).max() > len(records):
            raise ImutoolError(f"{bag.name}: chunk at byte {chunk.start} is corrupt (a message runs past its end)")
        out[conn] = (entries[:, 0].astype(np.int64), entries[:, 1].astype(np.int64), start, dlen)
    return out


def _gather_ros1(bag: _Ros1Bag, pieces: list, topic: str, conns: list) -> Messages:
    """All messages of ``conns`` (one topic) as :class:`Messages`, in chunk order."""
    found = [chunk[conn] for chunk in pieces for conn in conns if conn in chunk]
    msgtype = bag.connections[conns[0]][1] if conns else ""
    if not found:
        empty = np.zeros(0, np.int64)
        return Messages(topic, msgtype, np.zeros(0, np.uint8), empty, empty, empty)
    if all(piece.data is found[0].data for piece in found):      # all in the file (uncompressed chunks)
        data, bases = found[0].data, [0] * len(found)
    else:
        sizes = [len(piece.data) for piece in found]
        data = np.concatenate([piece.data for piece in found])
        bases = np.concatenate([[0], np.cumsum(sizes)[:-1]]).tolist()
    start = np.concatenate([piece.start + base for piece, base in zip(found, bases)])
    length, log_time = (np.concatenate([getattr(piece, key) for piece in found]) for key in ("length", "log_time"))
    if len(conns) > 1:   # several connections of one topic: interleave them by receive time
        order = np.argsort(log_time, kind="stable")
        start, length, log_time = start[order], length[order], log_time[order]
    return Messages(topic, msgtype, data, start, length, log_time)


# --- ROS 2 bags (rosbags) and ros1 MCAP ---------------------------------------------------------------------

def read_ros2(path, options) -> "Recording":
    """Read a ROS 2 bag folder or a bare ``.db3``: MCAP storage through imutool's MCAP reader, sqlite3
    through rosbags (raw CDR bytes, decoded here in bulk)."""
    name = str(path)
    mcaps = sorted(Path(path).glob("*.mcap")) if os.path.isdir(path) else []
    if mcaps:
        return _read_mcap_storage(path, mcaps, options)
    from rosbags.rosbag2 import Reader, ReaderError
    try:
        with Reader(Path(path)) as reader:
            return _read_rosbags(reader, name, options)
    except ReaderError as exc:
        raise ImutoolError(f"{name}: cannot read the ROS 2 bag ({' '.join(str(exc).split())})") from None


def _read_mcap_storage(path, mcaps: list, options):
    if len(mcaps) > 1:
        raise ImutoolError(f"{path}: a ROS 2 bag split into {len(mcaps)} MCAP files; read each of them "
                           f"({', '.join(p.name for p in mcaps)})")
    result = read_mcap(mcaps[0], options)
    chosen = result.meta.get("mcap", {})
    result.meta.update(source=str(path), format="ros2-bag (mcap)",
                       topics={"imu": chosen.get("imu_topic"), "frame_id": chosen.get("frame_id"),
                               "mag": chosen.get("mag_topic")})
    return result


def _read_rosbags(reader, name: str, options):
    connections = {c.topic: c for c in reader.connections}

    def fetch(topic: str) -> Messages:
        conn = connections[topic]
        if conn.ext.serialization_format != "cdr":
            raise ImutoolError(f"{name}: topic {topic} is serialised as {conn.ext.serialization_format!r}, not cdr")
        blobs, times = [], []
        for _, timestamp, raw in reader.messages(connections=[conn]):
            blobs.append(raw)
            times.append(timestamp)
        return Messages.join(topic, conn.msgtype, blobs, times)

    types = {topic: (c.msgtype, "") for topic, c in connections.items()}
    return read_topics(name, "ros2-bag (sqlite3)", "cdr", types, fetch, options)


def mcap_channels(path) -> list | None:
    """(topic, schema name, message encoding, schema text) of every channel in an MCAP file's summary; None
    when the file has no readable summary (cut short: imutool's MCAP reader then copes with it)."""
    from mcap.reader import make_reader
    try:
        with open(path, "rb") as stream:
            summary = make_reader(stream).get_summary()
    except Exception:      # no footer / damaged summary: left to the MCAP reader, which says what is wrong
        return None
    if summary is None:
        return None
    out = []
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        out.append((channel.topic, schema.name if schema else "", channel.message_encoding,
                    schema.data.decode(errors="replace") if schema else ""))
    return out


def read_mcap(path, options):
    """Read an MCAP file: IMU channels with ``ros1`` encoding here, ``cdr`` ones by imutool's fast MCAP
    reader (given the magnetometer next to the chosen IMU when there are several)."""
    import dataclasses

    from imutool.formats import mcap
    channels = mcap_channels(path)
    if channels is None:
        return mcap.read(path, options)
    imu_topics = [t for t, s, e, _ in channels if s in IMU_TYPES]
    if any(e == "ros1" for t, s, e, _ in channels if s in IMU_TYPES):
        return _read_ros1_mcap(path, channels, options)
    mag_topics = [t for t, s, e, _ in channels if s in MAG_TYPES and e == "cdr"]
    if options.mag_topic is None and len(mag_topics) > 1 and imu_topics:
        try:
            _, mag = choose([t for t, s, e, _ in channels if s in IMU_TYPES and e == "cdr"], mag_topics, options)
        except ImutoolError:
            mag = None          # the MCAP reader says which topics there are and what to choose
        if mag is not None:
            options = dataclasses.replace(options, mag_topic=mag)
    return mcap.read(path, options)


def _read_ros1_mcap(path, channels: list, options):
    from mcap.reader import make_reader
    types = {topic: (schema, definition) for topic, schema, encoding, definition in channels if encoding == "ros1"}

    def fetch(topic: str) -> Messages:
        blobs, times = [], []
        with open(path, "rb") as stream:
            for _, _, message in make_reader(stream).iter_messages(topics=[topic], log_time_order=False):
                blobs.append(message.data)
                times.append(message.log_time)
        return Messages.join(topic, types[topic][0], blobs, times)

    return read_topics(str(path), "mcap (ros1)", "ros1", types, fetch, options)
