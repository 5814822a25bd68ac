"""Magnetometer samples of a recording file, block by block, so that a calibration holds a few blocks and
not the recording.

An indexed MCAP file (a summary with its Schema, Channel, Statistics and ChunkIndex records, as every
writer of the mcap libraries and imutool write it) is read here in groups of chunks (≈ 4 MiB of records;
every chunk holding the magnetometer, or the ones a caller draws: :meth:`MagChunks.blocks`): each group's
chunks and their message indexes are read from the file (not memory-mapped: touching a mapping makes all of
it resident), walked with the MCAP reader's own scan and decoded with ``_mcapfast.decode_chunks``,
magnetometer channel only. Anything else (CSV, bags, ULog, DataFlash, stdin, MCAP without a usable summary,
a layout the fast decode does not take, a damaged chunk, a count that disagrees with the Statistics)
is not streamed: :func:`mag_chunks` returns None, or the blocks raise :class:`NotStreamed`, and the
caller reads the file whole, with every check and warning the reader gives.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass

import numpy as np

from imutool.errors import ImutoolError

_FOOTER = struct.Struct("<BQQQI")              # opcode, length 20, summary start, summary offset start, crc
_RECORD_HEAD = struct.Struct("<BQ")
OP_CHUNK_INDEX, OP_STATISTICS = 0x08, 0x0B


class NotStreamed(Exception):
    """The file cannot be streamed here after all (found while reading): read it whole instead."""


@dataclass
class MagChunks:
    """The chunks of an indexed MCAP file that hold its magnetometer channel, in file order."""
    path: str
    chunks: np.ndarray      # CHUNK rows
    channel: int
    recorded: int           # magnetometer samples the Statistics count
    has_imu: bool

    def blocks(self, numbers=None):
        """(time (k,) s, mag (k, 3) µT) blocks of the chunks ``numbers`` (ascending; None: every chunk, and
        then the samples read must be the ones the Statistics count), ≈ 4 MiB of records at a time."""
        return _blocks(self.path, self.chunks, np.arange(len(self.chunks)) if numbers is None else numbers,
                       self.channel, self.recorded if numbers is None else None)


def mag_chunks(path, options) -> MagChunks | None:
    """The magnetometer chunks of ``path`` — or None when the file is not streamed (see the module
    docstring)."""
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
    scan, counts, chunks, channels = summary
    try:
        mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
        imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=False)
    except ImutoolError as exc:
        raise ImutoolError(f"{path}: {exc}") from None
    if mag is None or mag.id not in counts:
        return None
    mine = chunks[(channels == mag.id).any(axis=1)]
    return MagChunks(str(path), mine, mag.id, counts[mag.id], bool(imu and counts.get(imu.id)))


#: A chunk as streamed here: where its record begins, where its message indexes end, its uncompressed bytes.
CHUNK = np.dtype([("start", "<u8"), ("end", "<u8"), ("usize", "<u8")])


def _summary(stream, size: int):
    """(a Scan with the summary's schemas and channels, message counts per channel, the chunks (CHUNK rows
    in file order) and the channel ids whose message indexes each has (a row each, −1 padded)) — or None
    without a summary holding Statistics and one ChunkIndex per chunk."""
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
    scan, counts, runs, statistics = Scan(), None, [], None
    try:
        pos = 0
        while pos + 9 <= len(data):
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            body, end = pos + 9, pos + 9 + length
            if end > len(data):
                return None
            if opcode == OP_CHUNK_INDEX:
                rows, channels, end = _chunk_indexes(data, pos)
                runs.append((rows, channels))
            elif opcode in (OP_SCHEMA, OP_CHANNEL):
                record = parse_record(opcode, data[body:end], start + pos)
                (scan.schemas if opcode == OP_SCHEMA else scan.channels)[record.id] = record
            elif opcode == OP_STATISTICS:
                statistics = struct.unpack_from("<QHIIII", data, body)
                (map_length,) = struct.unpack_from("<I", data, body + 42)
                counts = {channel: count for channel, count in
                          struct.iter_unpack("<HQ", data[body + 46:body + 46 + map_length])}
            pos = end
    except (struct.error, ImutoolError, ValueError):
        return None
    if counts is None or sum(len(rows) for rows, _ in runs) != statistics[5]:
        return None
    width = max((channels.shape[1] for _, channels in runs), default=0)
    rows = np.concatenate([rows for rows, _ in runs]) if runs else np.zeros(0, CHUNK)
    channels = np.concatenate([np.pad(c, ((0, 0), (0, width - c.shape[1])), constant_values=-1) for _, c in runs]) \
        if runs else np.zeros((0, 0), np.int64)
    order = np.argsort(rows["start"], kind="stable")
    return scan, counts, rows[order], channels[order]


def _chunk_indexes(data: bytes, pos: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The ChunkIndex record at ``pos`` and the ones right after it of the same layout (record length and
    message-index map length: imutool's and most writers' chunks all hold the same channels; ≤ 4096), read
    as columns at once: (CHUNK rows, channel ids (k, map entries), the position after them)."""
    _, length = _RECORD_HEAD.unpack_from(data, pos)
    size = 9 + length
    (map_length,) = struct.unpack_from("<I", data, pos + 41)
    (name_length,) = struct.unpack_from("<I", data, pos + 53 + map_length)
    if map_length % 10 or 65 + map_length + name_length + 8 > size:
        raise ValueError("a ChunkIndex record is malformed")
    count = min((len(data) - pos) // size, 4096)      # a window: records of other layouts are not compared
    block = np.frombuffer(data, np.uint8, count * size, pos).reshape(count, size)
    same = (block[:, :9] == block[0, :9]).all(axis=1) & (block[:, 41:45] == block[0, 41:45]).all(axis=1)
    count = count if same.all() else int(np.argmin(same))
    block = block[:count]

    def column(at, dtype="<u8"):
        width = np.dtype(dtype).itemsize
        return np.ascontiguousarray(block[:, at:at + width]).view(dtype).ravel()

    rows = np.zeros(count, CHUNK)
    rows["start"] = column(25)
    rows["end"] = rows["start"] + column(33) + column(45 + map_length)
    rows["usize"] = column(65 + map_length + name_length)
    channels = np.column_stack([column(45 + 10 * k, "<u2") for k in range(map_length // 10)]).astype(np.int64) \
        if map_length else np.zeros((count, 0), np.int64)
    return rows, channels, pos + count * size


def _blocks(path, chunks: np.ndarray, numbers: np.ndarray, channel_id: int, said: int | None):
    from imutool.formats.mcap import fast

    numbers = np.asarray(numbers, np.int64)
    bounds = fast.group_bounds(chunks["usize"][numbers])
    read, stamps = 0, None
    with open(path, "rb") as stream:
        for i0, i1 in zip(bounds[:-1], bounds[1:]):
            time, values, stamped = _decode(stream, chunks[numbers[i0:i1]], channel_id)
            if stamps is not None and stamped != stamps:    # the reader takes log_time only when no stamp is set
                raise NotStreamed("stamps")
            stamps = stamped
            read += len(values)
            yield time, values
    if said is not None and read != said:
        raise NotStreamed("count")


def _read_ranges(stream, group: np.ndarray) -> bytearray:
    """MAGIC and the bytes of each chunk of ``group`` with its message indexes, one after the other (a
    run of chunks adjacent in the file is one read)."""
    from imutool.formats.mcap.wire import MAGIC

    runs = []
    for start, end in zip(group["start"].tolist(), group["end"].tolist()):
        if runs and runs[-1][1] == start:
            runs[-1][1] = end
        else:
            runs.append([start, end])
    data = bytearray(len(MAGIC) + sum(end - start for start, end in runs))
    data[:len(MAGIC)] = MAGIC
    view, at = memoryview(data), len(MAGIC)
    for start, end in runs:
        stream.seek(start)
        if stream.readinto(view[at:at + end - start]) != end - start:
            raise NotStreamed("the file is shorter than its summary says")
        at += end - start
    return data


def _decode(stream, group: np.ndarray, channel_id: int):
    """The magnetometer samples of the chunks ``group`` (in file order): (time, mag, stamped)."""
    from imutool.formats import _mcapfast
    from imutool.formats.mcap import fast
    from imutool.formats.mcap.scan import CHUNK_ROW, ENTRY_ROW, CorruptChunk, Scan, decompress, zstd_context

    data = _read_ranges(stream, group)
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
