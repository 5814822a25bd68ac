"""PX4 ULog (``.ulg``), decoded by imutool from the ULog file format (docs.px4.io, "ULog File Format"): the
IMU from ``sensor_combined`` or ``sensor_accel`` + ``sensor_gyro`` (one instance), the magnetometer from
``sensor_mag``, ``vehicle_magnetometer`` or the old ``sensor_combined``'s ``magnetometer_ga``.

Units on the wire: accelerometer m/s², gyroscope rad/s, magnetometer gauss (×100 → µT), timestamps µs since
boot. Each sensor has its own timestamps: ``timestamp_sample`` where logged (else ``timestamp``);
``sensor_combined`` gives the gyroscope's as ``timestamp`` and the others' as ``*_timestamp_relative`` µs to it
(0x7fffffff: not valid). A topic is chosen as ``NAME`` or ``NAME:INSTANCE`` (``--imu-topic sensor_accel:1``).

The file is a 16-byte header, then messages (uint16 payload bytes, uint8 type, payload). :func:`parse`
walks them once (the data messages in C, ``_ulogwalk``, the rest here), checking each against the spec;
the data messages of the wanted topics are then gathered by offset and viewed as one numpy structured
array per topic, its dtype built from the topic's format definition (pyulog's flattened field names:
``gyro_rad[0]``, ``nested.x``). A cut last message is dropped, a damaged region skipped to the next valid
message, an unknown message type skipped by its size; each said in one warning.
"""

from __future__ import annotations

import struct
import warnings
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from imutool.errors import ImutoolError

UT_PER_GAUSS = 100.0
INVALID_RELATIVE = 0x7FFFFFFF
IMU_TOPICS = ("sensor_combined", "sensor_accel", "sensor_gyro")
MAG_TOPICS = ("sensor_mag", "vehicle_magnetometer", "sensor_combined")
#: the calibration parameters naming each sensor's device id (PX4), for topics without a device_id field
ID_PARAMETERS = {"acc": "CAL_ACC{}_ID", "gyro": "CAL_GYRO{}_ID", "mag": "CAL_MAG{}_ID"}
ID_PARAMETER_NAMES = tuple(name.format(n) for name in ID_PARAMETERS.values() for n in range(10))
INFO_KEYS = ("ver_hw", "sys_name")         # the device, in meta


def _spec(text: str | None) -> tuple[str, int] | None:
    """'sensor_accel:1' -> ('sensor_accel', 1); 'sensor_combined' -> ('sensor_combined', 0)."""
    if text is None:
        return None
    name, _, instance = text.partition(":")
    if instance and not instance.isdigit():
        raise ImutoolError(f"topic {text!r}: the instance after ':' must be a number (e.g. sensor_accel:1)")
    return name, int(instance or 0)


def _label(name: str, instance: int) -> str:
    return f"{name}:{instance}" if instance else name


def read(path, options):
    """Read a ULog file into a :class:`~imutool.Recording` (SI units, mag in µT, time in s since boot)."""
    name = str(path)
    try:
        with open(path, "rb") as file:
            data = file.read()
    except OSError as exc:
        raise ImutoolError(f"{name}: cannot read the ULog file ({exc.strerror or exc})") from None
    try:
        log = parse(data, set(IMU_TOPICS + MAG_TOPICS), INFO_KEYS + ID_PARAMETER_NAMES)
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc}") from None
    del data
    if log.problems:
        warnings.warn(f"{name}: " + "; ".join(log.problems), stacklevel=3)
    topics = {key: {f: array[f] for f in array.dtype.names} for key, array in log.topics.items()
              if "timestamp" in array.dtype.names}
    listed = ", ".join(sorted(_label(*key) for key in topics)) or "none"
    try:
        imu_spec = _imu_spec(topics, _spec(options.imu_topic))
        mag_spec = _mag_spec(topics, _spec(options.mag_topic))
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc} (IMU and magnetometer topics in the log: {listed})") from None
    if imu_spec is None and mag_spec is None:
        raise ImutoolError(f"{name}: no IMU or magnetometer topic (sensor_combined, sensor_accel/sensor_gyro, "
                           f"sensor_mag, vehicle_magnetometer) in the log; topics: {listed}")
    meta = {"source": name, "format": "ulog", "topics": {}}
    if log.notes:
        meta["notes"] = list(log.notes)
    time, acc, gyr = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    mag_time = mag = None
    try:
        if imu_spec is not None:
            time, acc, gyr, meta["topics"]["imu"] = _imu(topics, imu_spec, meta)
        if mag_spec is not None:
            mag_time, mag, meta["topics"]["mag"] = _mag(topics, mag_spec)
    except KeyError as exc:     # a format definition without the fields its topic has (damaged or unknown)
        chosen = ", ".join(dict.fromkeys(_label(*spec) for spec in (imu_spec, mag_spec) if spec is not None))
        raise ImutoolError(f"{name}: the {chosen} messages have no field {exc.args[0]!r} "
                           f"(a damaged or unknown message format)") from None
    if mag_spec is not None and mag_spec[0] == "vehicle_magnetometer":
        meta.setdefault("notes", []).append(
            "vehicle_magnetometer holds the field after PX4's own calibration (sensor_mag is raw)")
    device_ids = _device_ids(topics, log.parameters, imu_spec, mag_spec)
    if device_ids:
        meta["device_ids"] = device_ids
    device = " ".join(str(log.info[k]) for k in INFO_KEYS if k in log.info)
    if device:
        meta["device"] = device
    from imutool.recording import Recording
    try:
        return Recording(time=time, acc=acc, gyr=gyr, mag=mag, mag_time=mag_time, meta=meta)
    except ImutoolError as exc:     # e.g. time going backwards: a log of several boots
        raise ImutoolError(f"{name}: {exc}") from None


def _device_ids(topics: dict, parameters: dict, imu_spec, mag_spec) -> dict:
    """{"acc", "gyro", "mag": device id} of the sensors read: the topic's ``device_id`` field (its first
    message) where logged, else the ``CAL_<sensor><instance>_ID`` parameter; an id of 0 is not known."""
    chosen = {}
    if imu_spec is not None:
        name, instance = imu_spec
        if name == "sensor_combined":
            chosen.update(acc=(None, instance), gyro=(None, instance))
        else:
            chosen.update(acc=(("sensor_accel", instance), instance), gyro=(("sensor_gyro", instance), instance))
    if mag_spec is not None:
        chosen["mag"] = (None if mag_spec[0] == "sensor_combined" else mag_spec), mag_spec[1]
    ids = {}
    for sensor, (key, instance) in chosen.items():
        values = topics[key].get("device_id") if key is not None else None
        value = values[0] if values is not None and len(values) else \
            parameters.get(ID_PARAMETERS[sensor].format(instance))
        if value:
            ids[sensor] = int(value)
    return ids


# --- the message stream (ULog spec: docs.px4.io, "ULog File Format") -----------------------------------

MAGIC = b"ULog\x01\x12\x35"
HEADER_BYTES = 16                    # magic, version (uint8), start timestamp (uint64 µs)
SYNC = bytes([0x2F, 0x73, 0x13, 0x20, 0x25, 0x0C, 0xBB, 0x12])
FIELD_TYPES = {"int8_t": "i1", "uint8_t": "u1", "bool": "?", "char": "S1", "int16_t": "<i2", "uint16_t": "<u2",
               "int32_t": "<i4", "uint32_t": "<u4", "float": "<f4", "int64_t": "<i8", "uint64_t": "<u8",
               "double": "<f8"}
FIELD_BYTES = {kind: np.dtype(code).itemsize for kind, code in FIELD_TYPES.items()}
UNPACK = {kind: struct.Struct("<" + code).unpack for kind, code in zip(FIELD_TYPES, "bB?chHiIfqQd")}
#: the smallest payload of each message type: B flags, F format, I info, M multi info, P parameter,
#: Q default parameter, A add subscription, R remove, D data, L log line, C tagged log line, S sync, O dropout
MIN_PAYLOAD = {ord(t): n for t, n in zip("BFIMPQARDLCSO", (40, 3, 2, 3, 2, 3, 4, 2, 2, 9, 11, 8, 2))}
_D, _S, _A, _B, _F, _I, _M, _P, _Q = (ord(t) for t in "DSABFIMPQ")
KEY_VALUE = {_I, _M, _P, _Q}
STARTS_DATA = {_A, ord("L"), ord("C")}
DEFINITIONS = {ord(t) for t in "BFIMPQ"}         # the section before the first A, L or C
DATA = {ord(t) for t in "IMPQARDLCSO"}
#: what the C walk (``_ulogwalk.walk``) does with each message type, per section: (1 data, 2 key-value,
#: 3 key-value after a byte, 4 any payload, 5 sync; 0 stop: read here), and the smallest payload
PASS_DEFINITIONS = {"I": 2, "P": 2, "M": 3, "Q": 3}
PASS_DATA = {**PASS_DEFINITIONS, "D": 1, "L": 4, "C": 4, "O": 4, "R": 4, "S": 5}


def _actions(passed: dict) -> np.ndarray:
    table = np.zeros((256, 2), np.int32)
    for kind, what in passed.items():
        table[ord(kind)] = what, MIN_PAYLOAD[ord(kind)]
    return table


WALK_CAPACITY = 1 << 16  # offsets the walk's arrays hold at first
RESYNC_CHAIN = 4         # after damage, the stream resumes where this many valid messages follow each other


@dataclass
class Log:
    """What :func:`parse` read: ``topics`` (name, multi_id) -> structured array (one row per data message,
    pyulog's field names); ``info`` and ``parameters`` the first value of each key; ``problems`` what a
    warning says (damage skipped, a cut end); ``notes`` what is worth knowing (unknown types skipped)."""
    topics: dict
    info: dict = field(default_factory=dict)
    parameters: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def parse(data: bytes, names, keys=None) -> Log:
    """Decode a ULog file's bytes, keeping the data of the topics ``names`` (all subscriptions are walked)
    and the info and parameter values of ``keys`` (all when None)."""
    if len(data) < HEADER_BYTES or data[:7] != MAGIC:
        raise ImutoolError("not a ULog file (it does not start with the ULog magic bytes)")
    walk = _Walk(data)
    walk.run()
    walk.key_values(None if keys is None else {key.encode() for key in keys})
    return Log(walk.topics(names), walk.info, walk.parameters, walk.problems(), walk.notes())


class _Walk:
    """One pass over the message stream: the C walk checks the data, key-value, log, dropout and sync
    messages and puts their offsets into ``out`` (data) and ``passed`` (the others); the rest (formats,
    subscriptions, flags, whatever the walk stops at) is checked and recorded here; damage is skipped by
    :meth:`resync`."""

    def __init__(self, data: bytes):
        from imutool.formats import _ulogwalk
        self.step = _ulogwalk.walk
        self.data, self.buf = data, np.frombuffer(data, np.uint8)
        self.bounds = np.full((65536, 2), -1, np.int32)     # per message id: data bytes without/with padding
        capacity = min(len(data) // 5 + 1, WALK_CAPACITY)   # doubled when full
        self.out, self.n = np.empty(capacity, np.int64), 0
        self.passed, self.m = np.empty(capacity, np.int64), 0
        self.actions = {False: _actions(PASS_DEFINITIONS), True: _actions(PASS_DATA)}
        self.formats, self.sizes, self.known, self.subscriptions = {}, {}, {}, {}
        self.info, self.parameters = {}, {}
        self.in_data, self.others = False, 0
        self.damage: list[tuple[int, str, int]] = []       # (byte, why, bytes skipped)
        self.cut: int | None = None
        self.unknown: Counter = Counter()

    def run(self) -> None:
        data, pos, appended = self.data, HEADER_BYTES, []
        while True:
            limit = appended[0] if appended else len(data)
            pos, self.n, self.m = self.step(data, pos, limit, self.actions[self.in_data], self.bounds, self.out,
                                            self.n, self.passed, self.m)
            if self.n == len(self.out) or self.m == len(self.passed):
                self.out, self.passed = (np.resize(a, 2 * len(a)) for a in (self.out, self.passed))
                continue
            if pos >= limit:
                if not appended:
                    return
                appended.pop(0)             # the data appended there continues the stream
                continue
            size = data[pos] | data[pos + 1] << 8 if pos + 2 <= limit else limit
            if pos + 3 + size > limit:
                resume = self.resync(pos, limit)
                if resume == limit and not appended:
                    self.cut = pos
                    return
                # a damaged size with valid messages after it, or the writer stopped inside a message where
                # data was appended
                where = "the appended data at" if appended else "the end at"
                self.damage.append((pos, f"a message of {size:,} bytes reaching past {where} byte {limit:,}",
                                    resume - pos))
                pos = resume
                continue
            kind, payload = data[pos + 2], data[pos + 3:pos + 3 + size]
            problem = self.record(kind, payload)
            if problem is None:
                if kind == _B:
                    appended, problem = _appended_offsets(payload, pos + 3 + size, len(data))
            if problem is None:
                pos += 3 + size
                self.others += 1
            elif kind not in MIN_PAYLOAD and 32 < kind < 127 and size and self.chain(pos + 3 + size, limit, 2):
                self.unknown[chr(kind)] += 1      # a message type newer than this reader: skipped
                pos += 3 + size
            else:
                resume = self.resync(pos, limit)
                self.damage.append((pos, problem, resume - pos))
                pos = resume

    def record(self, kind: int, payload: bytes) -> str | None:
        """Check a message that is not a plain data message and record what it defines; None when valid,
        else why not."""
        in_data = self.in_data or kind in STARTS_DATA
        problem = _message_problem(kind, payload, in_data, self.n + self.m + self.others, self.formats,
                                   self.sizes, self.known)
        if problem is not None:
            return problem
        self.in_data = in_data
        if kind == _A:
            msg_id = payload[1] | payload[2] << 8
            self.bounds[msg_id] = self.sizes[msg_id]
            self.subscriptions[msg_id] = payload[3:].decode("ascii", "replace"), payload[0]
        return None

    def key_values(self, keys=None) -> None:
        """The first value of each info and parameter key (of ``keys``, a set of bytes, when given), from
        the messages the walk passed."""
        data, info, parameters = self.data, self.info, self.parameters
        for pos in self.passed[:self.m].tolist():
            kind = data[pos + 2]
            if kind == _I or kind == _P:
                key_end = pos + 4 + data[pos + 3]
                if keys is not None and data[pos + 4:key_end].partition(b" ")[2] not in keys:
                    continue
                type_name, _, key = data[pos + 4:key_end].decode("ascii", "replace").partition(" ")
                raw = data[key_end:pos + 3 + (data[pos] | data[pos + 1] << 8)]
                unpack = UNPACK.get(type_name)      # (the walk checked a basic type's size)
                value = unpack(raw)[0] if unpack else _value(type_name, raw)
                (info if kind == _I else parameters).setdefault(key, value)

    def next(self, pos: int, limit: int) -> int | None:
        """Where the message at ``pos`` ends when it looks valid (a subscribed id's data of its size, the sync
        bytes, or a type of its section with its smallest payload), else None."""
        if pos + 3 > limit:
            return None
        data = self.data
        size, kind = data[pos] | data[pos + 1] << 8, data[pos + 2]
        end = pos + 3 + size
        if end > limit:
            return None
        if kind == _D:
            low, high = self.bounds[data[pos + 3] | data[pos + 4] << 8] if size >= 2 else (-1, -1)
            return end if 0 <= low <= size - 2 <= high else None
        if kind == _S:
            return end if data[pos + 3:pos + 11] == SYNC else None
        return end if kind in (DATA if self.in_data else DEFINITIONS) and size >= MIN_PAYLOAD[kind] else None

    def chain(self, pos: int, limit: int, length: int = RESYNC_CHAIN) -> bool:
        """Whether ``length`` valid-looking messages follow each other from ``pos`` (or reach ``limit``)."""
        for _ in range(length):
            if pos == limit:
                return True
            pos = self.next(pos, limit)
            if pos is None:
                return False
        return True

    def resync(self, start: int, limit: int) -> int:
        """The first byte after ``start`` where :attr:`RESYNC_CHAIN` valid messages begin (``limit`` when
        none): candidates (a subscribed id's data header of its size, a sync message, in the definitions
        any of their types) are found with numpy over windows doubling from 4 KiB, so the cost is linear in
        the damage."""
        buf, last = self.buf, len(self.buf) - 1
        lo, window = start + 1, 4096
        while lo + 3 <= limit:
            at = np.arange(lo, min(lo + window, limit - 2))
            size = buf[at].astype(np.int64) | buf[at + 1].astype(np.int64) << 8
            kind = buf[at + 2]
            msg_id = buf[np.minimum(at + 3, last)].astype(np.int64) | \
                buf[np.minimum(at + 4, last)].astype(np.int64) << 8
            low, high = self.bounds[msg_id].T
            plausible = ((kind == _D) & (low >= 0) & (size - 2 >= low) & (size - 2 <= high)) | \
                ((kind == _S) & (size >= 8))
            if not self.in_data:
                plausible |= np.isin(kind, list(DEFINITIONS)) & (size >= 2)
            for candidate in at[plausible & (at + 3 + size <= limit)].tolist():
                if self.chain(candidate, limit):
                    return candidate
            lo, window = int(at[-1]) + 1, window * 2
        return limit

    def topics(self, names) -> dict:
        """(name, multi_id) -> the structured array of its data messages, for the subscriptions to ``names``
        (a second subscription of the same topic and instance is not read)."""
        offsets = self.out[:self.n]
        ids = self.buf[offsets + 3].astype(np.uint16) | self.buf[offsets + 4].astype(np.uint16) << 8
        found = {}
        for msg_id, (name, multi_id) in self.subscriptions.items():
            if name not in names or (name, multi_id) in found:
                continue
            starts = offsets[ids == msg_id] + 5          # header 3 bytes, message id 2
            if not len(starts):
                continue
            fields: list = []
            _flat_fields(name, self.formats, "", 0, fields)
            low = self.sizes[msg_id][0]
            if not low:                                  # nothing but padding
                continue
            dtype = np.dtype({"names": [f[0] for f in fields], "formats": [f[1] for f in fields],
                              "offsets": [f[2] for f in fields], "itemsize": low})
            rows = np.lib.stride_tricks.as_strided(self.buf, (len(self.buf) - low + 1, low), (1, 1))[starts]
            found[name, multi_id] = rows.view(dtype)[:, 0]
        return found

    def problems(self) -> list[str]:
        said = []
        if self.damage:
            skipped = sum(s for _, _, s in self.damage)
            where = "; ".join(f"at byte {pos:,} ({why}): skipped {s:,} bytes" for pos, why, s in self.damage[:3])
            more = f"; {len(self.damage) - 3} more damaged regions" if len(self.damage) > 3 else ""
            said.append(f"the ULog file is damaged in {len(self.damage)} place(s), {skipped:,} bytes skipped to "
                        f"the next valid message in all: {where}{more}")
        if self.cut is not None:
            said.append(f"the ULog file ends inside a message (cut or damaged) at byte {self.cut:,}: read the "
                        f"{self.n + self.m + self.others:,} messages before it")
        return said

    def notes(self) -> list[str]:
        if not self.unknown:
            return []
        kinds = ", ".join(f"{count} of type {kind!r}" for kind, count in sorted(self.unknown.items()))
        return [f"ULog messages of a type this reader does not know skipped by their size: {kinds}"]


def _flat_fields(name: str, formats: dict, prefix: str, offset: int, fields: list) -> int:
    """Append (name, numpy type, byte offset) of each basic field of format ``name`` to ``fields``, nested
    formats and arrays flattened as pyulog names them (``a[0]``, ``b.x``), padding left out; returns the
    offset after the format. Only called for formats :func:`_format_bytes` has sized (no loops)."""
    for entry in formats[name].split(";"):
        if not entry:
            continue
        kind, _, field_name = entry.partition(" ")
        kind, _, count = kind.partition("[")
        count = count.rstrip("]")
        count = int(count) if count.isdigit() else 0          # [0]: pyulog's scalar
        for label in [f"{prefix}{field_name}[{i}]" for i in range(count)] if count else [prefix + field_name]:
            if kind not in FIELD_TYPES:
                offset = _flat_fields(kind, formats, label + ".", offset, fields)
                continue
            if not field_name.startswith("_padding"):
                fields.append((label, FIELD_TYPES[kind], offset))
            offset += FIELD_BYTES[kind]
    return offset


def _value(type_name: str, raw: bytes):
    """An info or parameter message's value: str for char[], a number for a basic type, else the bytes."""
    if type_name.startswith("char"):
        return raw.decode("utf-8", "replace")
    unpack = UNPACK.get(type_name)
    return unpack(raw)[0] if unpack is not None and len(raw) == FIELD_BYTES[type_name] else raw


def _message_problem(kind, payload, in_data, count, formats, sizes, known) -> str | None:
    """Why one message is not valid (None: it is); records formats and subscriptions' sizes (``known``:
    the formats sized so far, emptied when a format is defined)."""
    size = len(payload)
    if kind not in (DATA if in_data else DEFINITIONS) or size < MIN_PAYLOAD[kind]:
        shown = repr(chr(kind)) if 32 < kind < 127 else f"0x{kind:02x}"
        return f"a message of type {shown} and {size} bytes"
    if kind in KEY_VALUE:
        start = 1 if kind in (_M, _Q) else 0
        key_end = start + 1 + payload[start]
        value_type = payload[start + 1:key_end].partition(b" ")[0].decode("ascii", "replace")
        if key_end > size or size - key_end != FIELD_BYTES.get(value_type, size - key_end):
            return f"a key-value message of {size} bytes whose key {payload[start + 1:key_end][:40]!r} does not fit"
    elif kind == _D:
        bounds = sizes.get(payload[0] | payload[1] << 8)
        if bounds is None or not bounds[0] <= size - 2 <= bounds[1]:
            return f"a data message of {size} bytes for no subscription of that size"
    elif kind == _A:
        name = payload[3:].decode("ascii", "replace")
        bounds = _format_bytes(name, formats, known, 0)
        if bounds is None or bounds[1] > 65535 - 2:    # a D message holds at most 65535 bytes
            return f"a subscription to an undefined, malformed or oversized format {name[:40]!r}"
        sizes[payload[1] | payload[2] << 8] = bounds
    elif kind == _F:
        name, colon, fields = payload.decode("ascii", "replace").partition(":")
        if not colon:
            return "a format message without ':'"
        formats[name] = fields
        known.clear()
    elif kind == _S and payload[:8] != SYNC:
        return "a sync message without the sync bytes"
    elif kind == _B and count:
        return "a flag-bits message that is not the first"
    return None


def _format_bytes(name: str, formats: dict, known: dict, depth: int) -> tuple[int, int] | None:
    """(the bytes without trailing padding, all bytes) of a format's data, nested formats included
    (pyulog accepts data messages of any size between); None when a type is unknown, a format empty, or
    nesting loops or is deeper than 32. ``known``: the sizes found so far (each format sized once)."""
    if name in known:
        return known[name]
    known[name] = None                   # while it is being sized: a loop back to it is malformed
    if name not in formats or depth > 32:
        return None
    low = total = 0
    for field in formats[name].split(";"):
        if not field:
            continue
        kind, _, field_name = field.partition(" ")
        kind, _, count = kind.partition("[")
        count = max(int(count.rstrip("]")) if count.rstrip("]").isdigit() else 1, 1)   # [0]: pyulog's scalar
        inner = (FIELD_BYTES[kind],) * 2 if kind in FIELD_BYTES else _format_bytes(kind, formats, known, depth + 1)
        if inner is None:
            return None
        low = low if field_name.startswith("_padding") else total + (count - 1) * inner[1] + inner[0]
        total += count * inner[1]
    if not total:
        return None
    known[name] = low, total
    return low, total


def _appended_offsets(payload, after: int, length: int) -> tuple[list[int], str | None]:
    """The appended-data offsets of a flag-bits message (incompat flag 0 bit 0), checked to increase."""
    if not payload[8] & 1:
        return [], None
    offsets = [o for o in struct.unpack_from("<3Q", payload, 16) if o]
    if any(b <= a for a, b in zip([after - 1] + offsets, offsets)):
        return [], f"appended-data offsets {offsets} not increasing after byte {after}"
    return [o for o in offsets if o < length], None


def _imu_spec(topics: dict, wanted):
    if wanted is not None:
        name, instance = wanted
        if name not in IMU_TOPICS:
            raise ImutoolError(f"{name!r} is no IMU topic (use sensor_combined, sensor_accel[:N] or sensor_gyro[:N])")
        needed = [wanted] if name == "sensor_combined" else [("sensor_accel", instance), ("sensor_gyro", instance)]
        missing = [_label(*key) for key in needed if key not in topics]
        if missing:
            raise ImutoolError(f"no {', '.join(missing)} in the log")
        return wanted
    if ("sensor_combined", 0) in topics:
        return "sensor_combined", 0
    if ("sensor_accel", 0) in topics and ("sensor_gyro", 0) in topics:
        return "sensor_accel", 0
    return None


def _mag_spec(topics: dict, wanted):
    if wanted is not None:
        if wanted[0] not in MAG_TOPICS or wanted not in topics or \
                (wanted[0] == "sensor_combined" and "magnetometer_ga[0]" not in topics[wanted]):
            raise ImutoolError(f"no magnetometer topic {_label(*wanted)} in the log "
                               f"(use sensor_mag[:N] or vehicle_magnetometer[:N])")
        return wanted
    found = [key for key in topics if key[0] in MAG_TOPICS[:2]]
    if found:   # the most samples; the raw sensor_mag, lowest instance first on a tie
        return max(found, key=lambda key: (len(topics[key]["timestamp"]), key[0] == "sensor_mag", -key[1]))
    if ("sensor_combined", 0) in topics and "magnetometer_ga[0]" in topics["sensor_combined", 0]:
        return "sensor_combined", 0
    return None


def _xyz(data: dict, prefix: str) -> np.ndarray:
    if f"{prefix}[0]" in data:
        return np.column_stack([data[f"{prefix}[{i}]"] for i in range(3)]).astype(np.float64)
    return np.column_stack([data[axis] for axis in "xyz"]).astype(np.float64)


def _stamp(data: dict) -> np.ndarray:
    """Seconds since boot of each message: timestamp_sample where logged, else timestamp (µs)."""
    return data.get("timestamp_sample", data["timestamp"]).astype(np.float64) * 1e-6


def _imu(topics: dict, spec, meta: dict):
    name, instance = spec
    if name == "sensor_combined":
        data = topics[spec]
        return (data["timestamp"] * 1e-6, _xyz(data, "accelerometer_m_s2"), _xyz(data, "gyro_rad"),
                _label(*spec))
    gyro, accel = topics["sensor_gyro", instance], topics["sensor_accel", instance]
    time, acc_time = _stamp(gyro), _stamp(accel)
    acc = _xyz(accel, "")
    if not np.array_equal(time, acc_time):
        # each gyroscope sample gets the accelerometer sample in force at its time (zero-order hold)
        index = np.searchsorted(acc_time, time, side="right") - 1
        acc = np.where((index >= 0)[:, None], acc[np.maximum(index, 0)], np.nan)
        meta.setdefault("notes", []).append(
            f"sensor_accel:{instance} sampled at its own times: held at the sensor_gyro:{instance} times")
    return time, acc, _xyz(gyro, ""), f"sensor_accel:{instance} + sensor_gyro:{instance}"


def _mag(topics: dict, spec):
    data = topics[spec]
    if spec[0] == "sensor_combined":   # the old format: the latest magnetometer sample repeated in every message
        relative = data["magnetometer_timestamp_relative"].astype(np.int64)
        time_us = data["timestamp"].astype(np.int64) + relative
        keep = relative != INVALID_RELATIVE
        keep[1:] &= time_us[1:] != time_us[:-1]
        values, time_us = _xyz(data, "magnetometer_ga")[keep] * UT_PER_GAUSS, time_us[keep]
        order = np.argsort(time_us, kind="stable")     # a relative stamp may reach back past the previous one
        return time_us[order] * 1e-6, values[order], "sensor_combined (magnetometer_ga)"
    prefix = "magnetometer_ga" if spec[0] == "vehicle_magnetometer" else ""
    return _stamp(data), _xyz(data, prefix) * UT_PER_GAUSS, _label(*spec)
