"""Magnetometer samples of a recording file, block by block, so that a calibration holds a few blocks and
not the recording.

An indexed MCAP file (a summary with its Schema, Channel, Statistics and ChunkIndex records, as every
writer of the mcap libraries and imutool write it) is read here in groups of consecutive chunks (≈ 4 MiB
of records): each group's bytes are read from the file (not memory-mapped: touching a mapping makes all of
it resident), walked with the MCAP reader's own scan and decoded with ``_mcapfast.decode_chunks``,
magnetometer channel only. Anything else (CSV, bags, ULog, DataFlash, stdin, MCAP without a usable summary,
a layout the fast decode does not take, a damaged chunk, a count that disagrees with the Statistics)
is not streamed: :func:`mag_blocks` returns None, or the blocks raise :class:`NotStreamed`, and the
caller reads the file whole, with every check and warning the reader gives.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from imutool.errors import ImutoolError

_FOOTER = struct.Struct("<BQQQI")              # opcode, length 20, summary start, summary offset start, crc
_RECORD_HEAD = struct.Struct("<BQ")
_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")    # start time, end time, chunk start, chunk length, map bytes
_U64 = struct.Struct("<Q")
OP_CHUNK_INDEX, OP_STATISTICS = 0x08, 0x0B


class NotStreamed(Exception):
    """The file cannot be streamed here after all (found while reading): read it whole instead."""


def mag_blocks(path, options):
    """(an iterator of (time (k,) s, mag (k, 3) µT) blocks of the magnetometer of ``path``, the number of
    magnetometer samples the summary counts, whether it has IMU samples too) — or None when the file is
    not streamed (see the module docstring)."""
    from imutool.formats import MCAP_MAGIC
    from imutool.formats.mcap import fast
    from imutool.formats.mcap.reader import _IMU_TYPES, _MAG_TYPES, _pick

    if fast._mcapfast is None or str(path) == "-" or not os.path.isfile(path):
        return None
    with open(path, "rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None
        summary = _summary(stream, os.fstat(stream.fileno()).st_size)
    if summary is None:
        return None
    scan, counts, chunks = summary
    try:
        mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
        imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=False)
    except ImutoolError as exc:
        raise ImutoolError(f"{path}: {exc}") from None
    if mag is None or mag.id not in counts:
        return None
    mine = [chunk for chunk in chunks if mag.id in chunk[2]]
    return _blocks(path, mine, mag.id, counts[mag.id]), counts[mag.id], bool(imu and counts.get(imu.id))


def _summary(stream, size: int):
    """(a Scan with the summary's schemas and channels, message counts per channel, chunks as (start,
    end of its message indexes, {channel: index offset}, uncompressed size)) — or None without a summary
    holding Statistics and one ChunkIndex per chunk."""
    from imutool.formats.mcap.scan import Scan
    from imutool.formats.mcap.wire import MAGIC, OP_CHANNEL, OP_FOOTER, OP_SCHEMA, parse_record

    at = size - len(MAGIC) - _FOOTER.size
    if at < len(MAGIC):
        return None
    stream.seek(at)
    tail = stream.read(_FOOTER.size + len(MAGIC))
    opcode, length, start, _, _ = _FOOTER.unpack_from(tail)
    if opcode != OP_FOOTER or length != 20 or tail[_FOOTER.size:] != MAGIC or not len(MAGIC) <= start < at:
        return None
    stream.seek(start)
    data = stream.read(at - start)
    scan, counts, chunks, statistics = Scan(), None, [], None
    try:
        pos = 0
        while pos + 9 <= len(data):
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            body, pos = pos + 9, pos + 9 + length
            if pos > len(data):
                return None
            if opcode in (OP_SCHEMA, OP_CHANNEL):
                record = parse_record(opcode, data[body:pos], start + body - 9)
                (scan.schemas if opcode == OP_SCHEMA else scan.channels)[record.id] = record
            elif opcode == OP_STATISTICS:
                statistics = struct.unpack_from("<QHIIII", data, body)
                (map_length,) = struct.unpack_from("<I", data, body + 42)
                counts = {channel: count for channel, count in
                          struct.iter_unpack("<HQ", data[body + 46:body + 46 + map_length])}
            elif opcode == OP_CHUNK_INDEX:
                chunks.append(_chunk_index(data, body))
    except (struct.error, ImutoolError, ValueError):
        return None
    if counts is None or len(chunks) != statistics[5]:
        return None
    return scan, counts, sorted(chunks)


def _chunk_index(data, body: int) -> tuple:
    _, _, chunk_start, chunk_length, map_length = _CHUNK_INDEX_HEAD.unpack_from(data, body)
    offsets = dict(struct.iter_unpack("<HQ", data[body + 36:body + 36 + map_length]))
    pos = body + 36 + map_length
    (index_length,) = _U64.unpack_from(data, pos)
    (name_length,) = struct.unpack_from("<I", data, pos + 8)
    (usize,) = _U64.unpack_from(data, pos + 12 + name_length + 8)
    return chunk_start, chunk_start + chunk_length + index_length, offsets, usize


def _blocks(path, chunks: list, channel_id: int, said: int):
    from imutool.formats.mcap import fast

    sizes = np.array([chunk[3] for chunk in chunks], dtype=np.uint64)
    bounds = fast.group_bounds(sizes)
    read, stamps = 0, None
    with open(path, "rb") as stream:
        for i0, i1 in zip(bounds[:-1], bounds[1:]):
            group = chunks[i0:i1]
            time, values, stamped = _decode(stream, group, channel_id)
            if stamps is not None and stamped != stamps:    # the reader takes log_time only when no stamp is set
                raise NotStreamed("stamps")
            stamps = stamped
            read += len(values)
            yield time, values
    if read != said:
        raise NotStreamed("count")


def _decode(stream, group: list, channel_id: int):
    """The magnetometer samples of the chunks ``group`` (consecutive in the file): (time, mag, stamped)."""
    from imutool.formats import _mcapfast
    from imutool.formats.mcap import fast
    from imutool.formats.mcap.scan import CHUNK_ROW, ENTRY_ROW, CorruptChunk, Scan, decompress, zstd_context
    from imutool.formats.mcap.wire import MAGIC

    start, end = group[0][0], max(chunk[1] for chunk in group)
    data = bytearray(len(MAGIC) + end - start)
    data[:len(MAGIC)] = MAGIC
    stream.seek(start)
    if stream.readinto(memoryview(data)[len(MAGIC):]) != end - start:
        raise NotStreamed("the file is shorter than its summary says")
    chunks, entries, compressions, _, loose, _, truncated, error = _mcapfast.scan(data)
    chunks, entries = np.frombuffer(chunks, CHUNK_ROW), np.frombuffer(entries, ENTRY_ROW).copy()
    if loose or truncated is not None or error is not None or len(chunks) != len(group):
        raise NotStreamed("chunks")
    scan = Scan(chunks=chunks, entries=entries, compressions=compressions)
    mine = entries["channel"] == channel_id
    entries["slot"] = np.where(mine, 0, -1)
    ends = np.cumsum(entries["count"] * mine)
    entries["row"] = ends - entries["count"] * mine
    samples = fast.Samples("mag", int(ends[-1]) if len(ends) else 0)

    def fetch(k):
        try:
            return decompress(data, scan.chunk(k))
        except CorruptChunk:
            raise NotStreamed(k) from None

    slot = (channel_id, fast._LAYOUT_SPECS["mag"], samples.arrays["time"], samples.arrays["log_time"],
            (samples.arrays["mag"],))
    result = _mcapfast.decode_chunks(data, scan.extra, chunks, entries, np.arange(len(chunks), dtype=np.int64),
                                     zstd_context().decompress, fetch, (slot,))
    if isinstance(result, tuple):      # a layout it does not decode, or a damaged chunk
        raise NotStreamed(result)
    stamped = bool(result[0][1])
    samples.filled = len(samples.arrays["time"])
    time = samples.get("time") if stamped else samples.get("log_time").astype(np.float64) * 1e-9
    return time, samples.get("mag"), stamped
