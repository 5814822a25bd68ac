"""PX4 ULog (``.ulg``), read with pyulog: the IMU from ``sensor_combined`` or ``sensor_accel`` +
``sensor_gyro`` (one instance), the magnetometer from ``sensor_mag``, ``vehicle_magnetometer`` or the old
``sensor_combined``'s ``magnetometer_ga``.

Units on the wire: accelerometer m/s², gyroscope rad/s, magnetometer gauss (×100 → µT), timestamps µs since
boot. Each sensor has its own timestamps: ``timestamp_sample`` where logged (else ``timestamp``);
``sensor_combined`` gives the gyroscope's as ``timestamp`` and the others' as ``*_timestamp_relative`` µs to it
(0x7fffffff: not valid). A topic is chosen as ``NAME`` or ``NAME:INSTANCE`` (``--imu-topic sensor_accel:1``).

Before pyulog reads a file, :func:`valid_length` walks its message stream: pyulog resynchronises a damaged
region one byte at a time, re-reading up to 64 KiB each time (quadratic in the damage), and drops a cut
last message silently. pyulog gets only the valid part, with one warning naming where it ends and why.
"""

from __future__ import annotations

import struct
import warnings

import numpy as np

from imutool.errors import ImutoolError

UT_PER_GAUSS = 100.0
INVALID_RELATIVE = 0x7FFFFFFF
IMU_TOPICS = ("sensor_combined", "sensor_accel", "sensor_gyro")
MAG_TOPICS = ("sensor_mag", "vehicle_magnetometer", "sensor_combined")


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
    import contextlib
    import io

    from pyulog import ULog
    from pyulog.exceptions import ULogException
    name = str(path)
    try:
        with open(path, "rb") as file:
            data = file.read()
        end, problem, messages = valid_length(data)
        source = name if problem is None else io.BytesIO(data[:end])
        del data
        with contextlib.redirect_stdout(io.StringIO()):     # its notes on damage: our warning says it
            log = ULog(source, sorted(set(IMU_TOPICS + MAG_TOPICS)), disable_str_exceptions=True)
    except (ULogException, struct.error, ValueError, IndexError, KeyError, TypeError,
            OSError) as exc:   # a damaged file (OSError: pyulog seeks before the start to resync)
        raise ImutoolError(f"{name}: not a readable ULog file ({' '.join(str(exc).split())})") from None
    if problem is not None:
        warnings.warn(f"{name}: {problem} at byte {end:,}: read the {messages:,} messages before it "
                      f"(bytes 0–{end:,}), not the rest", stacklevel=3)
    elif log.file_corruption:
        warnings.warn(f"{name}: the ULog file is damaged or truncated: read every complete message", stacklevel=3)
    topics = {(d.name, d.multi_id): d.data for d in log.data_list if len(d.data.get("timestamp", ()))}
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
    time, acc, gyr = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    if imu_spec is not None:
        time, acc, gyr, meta["topics"]["imu"] = _imu(topics, imu_spec, meta)
    mag_time = mag = None
    if mag_spec is not None:
        mag_time, mag, meta["topics"]["mag"] = _mag(topics, mag_spec)
        if mag_spec[0] == "vehicle_magnetometer":
            meta.setdefault("notes", []).append(
                "vehicle_magnetometer holds the field after PX4's own calibration (sensor_mag is raw)")
    info = log.msg_info_dict
    device = " ".join(str(info[k]) for k in ("ver_hw", "sys_name") if k in info)
    if device:
        meta["device"] = device
    from imutool.recording import Recording
    try:
        return Recording(time=time, acc=acc, gyr=gyr, mag=mag, mag_time=mag_time, meta=meta)
    except ImutoolError as exc:     # e.g. time going backwards: a log of several boots
        raise ImutoolError(f"{name}: {exc}") from None


# --- the message stream (ULog spec: docs.px4.io, "ULog File Format") -----------------------------------

MAGIC = b"ULog\x01\x12\x35"
HEADER_BYTES = 16                    # magic, version (uint8), start timestamp (uint64 µs)
SYNC = bytes([0x2F, 0x73, 0x13, 0x20, 0x25, 0x0C, 0xBB, 0x12])
FIELD_BYTES = {"int8_t": 1, "uint8_t": 1, "bool": 1, "char": 1, "int16_t": 2, "uint16_t": 2, "int32_t": 4,
               "uint32_t": 4, "float": 4, "int64_t": 8, "uint64_t": 8, "double": 8}
#: the smallest payload of each message type: B flags, F format, I info, M multi info, P parameter,
#: Q default parameter, A add subscription, R remove, D data, L log line, C tagged log line, S sync, O dropout
MIN_PAYLOAD = {ord(t): n for t, n in zip("BFIMPQARDLCSO", (40, 3, 2, 3, 2, 3, 4, 2, 2, 9, 11, 8, 2))}
_HEAD = struct.Struct("<HB").unpack_from       # a message header: payload bytes, type
_D = ord("D")
DEFINITIONS = {ord(t) for t in "BFIMPQ"}         # the section before the first A, L or C
DATA = {ord(t) for t in "IMPQARDLCSO"}


def valid_length(data) -> tuple[int, str | None, int]:
    """How much of a ULog file's bytes is a valid message stream: (bytes, the problem where it stops or
    None, messages before). A message is valid when its type is one the spec defines for its section and
    its payload fits: D for a subscribed id with its format's size, A for a defined format, S the sync
    bytes, B first with increasing appended-data offsets (where the stream goes on: pyulog jumps there
    after the last message ending at or before one; here a message must end exactly there)."""
    if len(data) < HEADER_BYTES or data[:7] != MAGIC:
        return len(data), None, 0          # not ULog: pyulog's own error
    pos, count, formats, sizes, in_data = HEADER_BYTES, 0, {}, {}, False
    appended: list[int] = []
    while pos < len(data):
        if appended and pos == appended[0]:
            appended.pop(0)                 # the data appended there continues the stream
            continue
        limit = appended[0] if appended else len(data)
        size, kind = _HEAD(data, pos) if pos + 3 <= limit else (limit, 0)
        if pos + 3 + size > limit:
            if appended:
                return pos, f"the ULog file is damaged (a message reaching past the appended data from " \
                            f"byte {limit:,} on)", count
            return pos, "the ULog file ends inside a message (cut or damaged)", count
        if kind == _D and size >= 2:        # the bulk of a log: checked here, without a slice or a call
            bounds = sizes.get(data[pos + 3] | data[pos + 4] << 8)
            if bounds is not None and bounds[0] <= size - 2 <= bounds[1]:
                pos += 3 + size
                count += 1
                continue
        payload = data[pos + 3:pos + 3 + size]
        in_data = in_data or kind in (ord("A"), ord("L"), ord("C"))
        problem = _message_problem(kind, payload, in_data, count, formats, sizes)
        if problem is None and kind == ord("B"):
            appended, problem = _appended_offsets(payload, pos + 3 + size, len(data))
        if problem is not None:
            return pos, f"the ULog file is damaged ({problem})", count
        pos += 3 + size
        count += 1
    return pos, None, count


def _message_problem(kind, payload, in_data, count, formats, sizes) -> str | None:
    """Why one message is not valid (None: it is); records formats and subscriptions' sizes."""
    size = len(payload)
    if kind not in (DATA if in_data else DEFINITIONS) or size < MIN_PAYLOAD[kind]:
        shown = repr(chr(kind)) if 32 < kind < 127 else f"0x{kind:02x}"
        return f"a message of type {shown} and {size} bytes"
    if kind == ord("D"):
        bounds = sizes.get(payload[0] | payload[1] << 8)
        if bounds is None or not bounds[0] <= size - 2 <= bounds[1]:
            return f"a data message of {size} bytes for no subscription of that size"
    elif kind == ord("A"):
        name = bytes(payload[3:]).decode("ascii", "replace")
        bounds = _format_bytes(name, formats, {}, 0)
        if bounds is None or bounds[1] > 65535 - 2:    # a D message holds at most 65535 bytes
            return f"a subscription to an undefined, malformed or oversized format {name[:40]!r}"
        sizes[payload[1] | payload[2] << 8] = bounds
    elif kind == ord("F"):
        name, colon, fields = bytes(payload).decode("ascii", "replace").partition(":")
        if not colon:
            return "a format message without ':'"
        formats[name] = fields
    elif kind == ord("S") and payload[:8] != SYNC:
        return "a sync message without the sync bytes"
    elif kind == ord("B") and count:
        return "a flag-bits message that is not the first"
    elif kind in (ord("I"), ord("P"), ord("M"), ord("Q")):
        start = 1 if kind in (ord("M"), ord("Q")) else 0
        key_end = start + 1 + payload[start]
        value_type = bytes(payload[start + 1:key_end]).partition(b" ")[0].decode("ascii", "replace")
        if key_end > size or size - key_end != FIELD_BYTES.get(value_type, size - key_end):
            return f"a key-value message of {size} bytes whose key {payload[start + 1:key_end][:40]!r} does not fit"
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
