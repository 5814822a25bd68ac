"""The MCAP wire format as imutool uses it: topics, opcodes, the fixed Message record layout, the
Schema/Channel/Metadata records, and Recording.meta as metadata strings."""

from __future__ import annotations

import collections
import json
import struct
from io import BytesIO

import numpy as np

from imutool.errors import ImutoolError
from imutool.formats import cdr

CHUNK_SIZE = 64 * 1024
IMU_TOPIC, MAG_TOPIC = "/imu/data_raw", "/imu/mag"
ORIENTATION_TOPIC, TF_TOPIC = "/imu/data", "/tf"
FRAME_ID, WORLD_FRAME = "imu_link", "world"
IMU_TYPE, MAG_TYPE, TF_TYPE = "sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField", "tf2_msgs/msg/TFMessage"
METADATA_NAME = "imutool"
CALIBRATION_ATTACHMENT = "calibration.yaml"
UT_PER_TESLA = 1e6

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_METADATA, OP_DATA_END = 0x06, 0x07, 0x0C, 0x0F
#: Recording.meta keys that describe the file a recording was read from, not the device: not written.
_FILE_KEYS = ("source", "format", "mcap", "columns", "skipped_rows")
_JSON_KEYS = "imutool.json_keys"   # metadata entry listing the keys whose values are JSON (not plain strings)

#: The 31 bytes in front of every Message record's payload (opcode, record length, then the message fields).
MESSAGE_HEADER = np.dtype({
    "names": ["opcode", "length", "channel_id", "sequence", "log_time", "publish_time"],
    "formats": ["u1", "<u8", "<u2", "<u4", "<u8", "<u8"],
    "offsets": [0, 1, 9, 11, 15, 23], "itemsize": 31})


def record_dtype(fields: list) -> np.dtype:
    """A whole Message record: the 31-byte record header followed by a fixed-layout CDR payload."""
    payload = cdr.layout(fields, base=MESSAGE_HEADER.itemsize)
    spec = {name: (MESSAGE_HEADER.fields[name][0], MESSAGE_HEADER.fields[name][1]) for name in MESSAGE_HEADER.names}
    spec.update({name: (payload.fields[name][0], payload.fields[name][1]) for name in payload.names})
    return np.dtype({"names": list(spec), "formats": [v[0] for v in spec.values()],
                     "offsets": [v[1] for v in spec.values()], "itemsize": payload.itemsize})


def meta_strings(meta: dict) -> dict:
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


def meta_from_strings(values: dict) -> dict:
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


#: Schema, Channel and Metadata records as read here (the fields of the mcap library's records).
SchemaRecord = collections.namedtuple("Schema", "id name encoding data")
ChannelRecord = collections.namedtuple("Channel", "id schema_id topic message_encoding metadata")
MetadataRecord = collections.namedtuple("Metadata", "name metadata")
_U16, _U32, _U16_PAIR = (struct.Struct(f).unpack_from for f in ("<H", "<I", "<HH"))


def parse_record(opcode: int, data: bytes, position: int):
    """The Schema/Channel/Metadata record ``data`` (its body): read here when it is well-formed, else by
    the mcap library, which accepts some damage or says what is wrong (a one-line error). Importing the
    library's records costs ~8 ms; well-formed, both read the same fields."""
    try:
        return _READERS[opcode](data)
    except (struct.error, ValueError):   # UnicodeDecodeError is a ValueError
        pass
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Metadata, Schema
    record_type = {OP_SCHEMA: Schema, OP_CHANNEL: Channel, OP_METADATA: Metadata}[opcode]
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


def _read_schema(data: bytes) -> SchemaRecord:
    (schema_id,) = _U16(data, 0)
    name, pos = _string(data, 2)
    encoding, pos = _string(data, pos)
    (length,) = _U32(data, pos)
    if pos + 4 + length > len(data):
        raise ValueError("schema data past the record")
    return SchemaRecord(schema_id, name, encoding, data[pos + 4:pos + 4 + length])


def _read_channel(data: bytes) -> ChannelRecord:
    channel_id, schema_id = _U16_PAIR(data, 0)
    topic, pos = _string(data, 4)
    encoding, pos = _string(data, pos)
    return ChannelRecord(channel_id, schema_id, topic, encoding, _string_map(data, pos)[0])


def _read_metadata(data: bytes) -> MetadataRecord:
    name, pos = _string(data, 0)
    return MetadataRecord(name, _string_map(data, pos)[0])


_READERS = {OP_SCHEMA: _read_schema, OP_CHANNEL: _read_channel, OP_METADATA: _read_metadata}
