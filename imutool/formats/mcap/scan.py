"""The top-level walk of an MCAP file: its chunks and message indexes as tables, its schemas, channels
and metadata; chunks decompressed and verified; chunks without usable indexes walked record by record."""

from __future__ import annotations

import collections
import struct
import threading
from dataclasses import dataclass, field

import numpy as np

from imutool.errors import ImutoolError
from imutool.formats.mcap.wire import (MAGIC, OP_CHANNEL, OP_CHUNK, OP_DATA_END, OP_FOOTER, OP_MESSAGE,
                                       OP_MESSAGE_INDEX, OP_METADATA, OP_SCHEMA, parse_record)

try:
    from imutool.formats import _mcapfast
except ImportError:   # not built: the Python scan
    _mcapfast = None

class CorruptChunk(ImutoolError):
    """A chunk whose records fail to decompress, have another length than its header says, or fail their
    checksum."""


@dataclass
class Chunk:
    position: int          # byte offset of the Chunk record in the file
    data: slice            # where its (compressed) records are
    compression: str
    uncompressed_size: int
    crc: int               # CRC-32 of the decompressed records (0 = none)


#: One row per Chunk record (native int64, as _mcapfast.scan writes them): where it and its records are,
#: its uncompressed size, CRC-32, compression (index into Scan.compressions), 1 when it is a zstd frame
#: carrying a content checksum (then decompressed and verified in _mcapfast.decode_chunks), and its rows
#: of Scan.entries.
CHUNK_ROW = np.dtype([("position", "i8"), ("start", "i8"), ("end", "i8"), ("usize", "u8"), ("crc", "i8"),
                       ("compression", "i8"), ("checksum", "i8"), ("first", "i8"), ("count", "i8")])
#: One row per message index (one per chunk and channel, a later one replacing an earlier one): its chunk,
#: channel, where its (time, offset) uint64 pairs are (source 0: the file, 1: Scan.extra, for walked
#: chunks), how many; the read fills in the output slot (-1: not read) and first output row.
ENTRY_ROW = np.dtype([("chunk", "i8"), ("channel", "i8"), ("source", "i8"), ("at", "i8"), ("count", "i8"),
                       ("slot", "i8"), ("row", "i8")])


@dataclass
class Scan:
    schemas: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)
    metadata: list = field(default_factory=list)
    loose_messages: bool = False
    data_end: int | None = None     # position of the DataEnd record
    truncated_at: int | None = None
    chunks: np.ndarray = field(default_factory=lambda: np.zeros(0, CHUNK_ROW))
    entries: np.ndarray = field(default_factory=lambda: np.zeros(0, ENTRY_ROW))
    compressions: list = field(default_factory=list)
    extra: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))   # pairs of walked chunks
    walked: dict = field(default_factory=dict)      # chunk number -> its records, until they are decoded
    damaged: bool = False                           # a chunk walked without indexes is corrupt
    summary_records: list = field(default_factory=list)   # (opcode, body, end) of the Statistics and
    #: ChunkIndex records found walking a file that does not end with a Footer (else the Footer finds them)

    def chunk(self, k: int) -> Chunk:
        row = self.chunks[k]
        return Chunk(int(row["position"]), slice(int(row["start"]), int(row["end"])),
                      self.compressions[row["compression"]], int(row["usize"]), int(row["crc"]))

    def offsets(self, data, e: int) -> np.ndarray:
        """The message record offsets (uint64) of entry ``e``."""
        entry = self.entries[e]
        source = self.extra if entry["source"] else data
        return np.frombuffer(source, dtype=U8, count=2 * int(entry["count"]), offset=int(entry["at"]))[1::2]


_RECORD_HEAD = struct.Struct("<BQ").unpack_from          # opcode, record length
_INDEX_HEAD = struct.Struct("<HI").unpack_from           # message index: channel id, byte length of the pairs
_CHUNK_HEAD = struct.Struct("<QII").unpack_from          # chunk at +16: uncompressed size, CRC, compression length
_RECORDS_LENGTH = struct.Struct("<Q").unpack_from
_U16 = struct.Struct("<H").unpack_from
U8 = np.dtype("<u8")
OP_CHUNK_INDEX, OP_STATISTICS = 0x08, 0x0B
_CHUNK_ERRORS = {1: "its header runs past the record", 2: "records run past the record"}


def scan_file(data: bytes, drop: bool = False) -> Scan:
    """Walk the top-level records: schemas, channels, metadata, chunks and their message indexes
    (in C when _mcapfast is built, else scan_python: the same tables). A file that does not end with a
    Footer is walked to its end, past a Footer elsewhere (records moved or appended after it), and its
    Statistics and ChunkIndex records are kept: nothing else points at them. ``drop`` (``data`` a memory map of
    a file, the C scan): the pages walked past are handed back to the kernel (the resident set stays small)."""
    whole = not ends_with_footer(data)
    if _mcapfast is not None and not whole:
        chunks, entries, compressions, records, loose, data_end, truncated_at, error = _mcapfast.scan(data, drop)
        chunks, entries = np.frombuffer(chunks, CHUNK_ROW), np.frombuffer(entries, ENTRY_ROW)
    else:
        chunks, entries, compressions, records, loose, data_end, truncated_at, error = scan_python(data, whole)
    scan = Scan(loose_messages=loose, data_end=data_end, truncated_at=truncated_at, chunks=chunks, entries=entries,
                 compressions=compressions)
    for opcode, position, body, end in records:     # in file order: the first damaged record is the error
        if opcode in (OP_STATISTICS, OP_CHUNK_INDEX):
            scan.summary_records.append((opcode, body, end))
            continue
        record = parse_record(opcode, data[body:end], position)
        if opcode == OP_SCHEMA:
            scan.schemas[record.id] = record
        elif opcode == OP_CHANNEL:
            scan.channels[record.id] = record
        else:
            scan.metadata.append(record)
    if error is not None:
        raise ImutoolError(f"chunk at byte {error[0]} is malformed ({_CHUNK_ERRORS[error[1]]})")
    return scan


def ends_with_footer(data) -> bool:
    """Whether the file ends with a Footer record (opcode, length 20, 20 bytes) and the magic."""
    at = len(data) - len(MAGIC) - 29
    return at >= len(MAGIC) and data[at] == OP_FOOTER and _RECORDS_LENGTH(data, at + 1)[0] == 20 \
        and data[len(data) - len(MAGIC):] == MAGIC


def scan_python(data: bytes, whole: bool = False) -> tuple:
    """_mcapfast.scan in Python (see its description): the tables as arrays. ``whole``: walk past a Footer
    to the closing magic, and list the Statistics and ChunkIndex records with the records to parse."""
    chunks, entries, compressions, records = [], [], [], []
    indexes = {}                       # channel -> its entry, for the last chunk
    loose = False
    data_end = truncated_at = error = None
    pos, size = len(MAGIC), len(data)
    while pos < size:
        if whole and pos == size - len(MAGIC) and data[pos:size] == MAGIC:
            break
        if pos + 9 > size:
            truncated_at = pos
            break
        opcode, length = _RECORD_HEAD(data, pos)
        body, end = pos + 9, pos + 9 + length
        if end > size:
            truncated_at = pos
            break
        if opcode == OP_MESSAGE_INDEX and chunks and length >= 6:
            channel_id, rlen = _INDEX_HEAD(data, body)
            row = (len(chunks) - 1, channel_id, 0, body + 6, min(rlen, length - 6) // 16, -1, 0)
            if channel_id in indexes:        # a later index of a channel replaces the earlier one
                entries[indexes[channel_id]] = row
            else:
                indexes[channel_id] = len(entries)
                entries.append(row)
        elif opcode == OP_CHUNK:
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
        elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_METADATA) or whole and opcode in (OP_STATISTICS, OP_CHUNK_INDEX):
            records.append((opcode, pos, body, end))
        elif opcode == OP_MESSAGE:
            loose = True
        elif opcode == OP_DATA_END:
            data_end = pos
        elif opcode == OP_FOOTER and not whole:
            break
        pos = end
    chunks, entries = np.array(chunks, dtype=CHUNK_ROW), np.array(entries, dtype=ENTRY_ROW)
    _chunk_entries(chunks, entries)
    return chunks, entries, compressions, records, loose, data_end, truncated_at, error


def _chunk_entries(chunks: np.ndarray, entries: np.ndarray) -> None:
    """Each chunk's first row and number of rows in ``entries`` (grouped by chunk, in chunk order)."""
    numbers = np.arange(len(chunks))
    chunks["first"] = np.searchsorted(entries["chunk"], numbers)
    chunks["count"] = np.searchsorted(entries["chunk"], numbers, side="right") - chunks["first"]


_THREAD = threading.local()


def zstd_context():
    """A reused zstandard decompression context (one per thread: a context is not thread-safe)."""
    if not hasattr(_THREAD, "zstd"):
        import zstandard
        _THREAD.zstd = zstandard.ZstdDecompressor()
    return _THREAD.zstd


def decompress(data: bytes, chunk: Chunk) -> bytes:
    """A chunk's records, verified: by the zstd frame checksum when it has one (ours: it covers the same
    bytes, and verifying it costs nothing extra), else by its CRC-32 (when not 0)."""
    import zlib
    raw = memoryview(data)[chunk.data]
    verified = False
    try:
        if chunk.compression == "zstd":
            import zstandard
            verified = zstandard.get_frame_parameters(raw).has_checksum
            records = zstd_context().decompress(raw, max_output_size=chunk.uncompressed_size)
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
        raise CorruptChunk(f"chunk at byte {chunk.position} is corrupt ({exc})") from None
    if len(records) != chunk.uncompressed_size:
        raise CorruptChunk(f"chunk at byte {chunk.position} is corrupt ({len(records)} bytes after "
                           f"decompression, its header says {chunk.uncompressed_size})")
    if not verified and chunk.crc and zlib.crc32(records) != chunk.crc:
        raise CorruptChunk(f"chunk at byte {chunk.position} is corrupt (CRC mismatch)")
    return records


def walk_records(records: bytes) -> tuple[dict, list, int | None]:
    """Walk a chunk's records (as _mcapfast.decode_chunks checks them): the offsets of its Message records
    by channel (lists, in record order), its Schema and Channel records as (opcode, body start, end), and
    the offset of a record that runs past the chunk's end (None: every record is whole); the walk stops
    there. In C (_mcapfast.walk) when it is built, else walk_records_python."""
    if _mcapfast is None:
        return walk_records_python(records)
    messages, definitions, broken = _mcapfast.walk(records)
    table = np.frombuffer(messages, np.int64).reshape(-1, 2)
    order = np.argsort(table[:, 1], kind="stable")
    channels, starts = np.unique(table[order, 1], return_index=True)
    groups = np.split(table[order, 0], starts[1:]) if len(table) else []
    return {int(c): group.tolist() for c, group in zip(channels, groups)}, list(definitions), broken


def walk_records_python(records: bytes) -> tuple[dict, list, int | None]:
    """walk_records in Python."""
    pos, size, found, definitions = 0, len(records), {}, []
    while pos < size:
        if size - pos < 9:
            return found, definitions, pos
        opcode, length = _RECORD_HEAD(records, pos)
        if length > size - pos - 9:
            return found, definitions, pos
        if opcode == OP_MESSAGE and length >= 2:
            found.setdefault(_U16(records, pos + 9)[0], []).append(pos)
        elif opcode in (OP_SCHEMA, OP_CHANNEL):
            definitions.append((opcode, pos + 9, pos + 9 + length))
        pos += 9 + length
    return found, definitions, None


def _walk_chunk(records: bytes, chunk: Chunk, scan: Scan) -> dict:
    """The message record offsets by channel of a chunk without (usable) message indexes, found by walking
    its records; learns its schemas and channels."""
    found, definitions, broken = walk_records(records)
    if broken is not None:
        raise ImutoolError(f"chunk at byte {chunk.position} is malformed (a record runs past its end)")
    _learn(records, definitions, chunk, scan)
    return found


def _learn(records: bytes, definitions: list, chunk: Chunk, scan: Scan) -> None:
    """Add the Schema and Channel records found in a chunk (walk_records' ``definitions``) to ``scan``."""
    for opcode, body, end in definitions:
        record = parse_record(opcode, records[body:end], chunk.position)
        (scan.schemas if opcode == OP_SCHEMA else scan.channels)[record.id] = record


def walk_unindexed(data: bytes, scan: Scan) -> None:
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
            try:
                scan.walked[k] = decompress(data, chunk)
            except CorruptChunk:     # the reader then audits the file, which says what is lost
                scan.damaged = True
                continue
            found[k] = _walk_chunk(scan.walked[k], chunk, scan)
    if found:
        _replace_entries(scan, found)


@dataclass
class Audit:
    """Every chunk's records against its message indexes, per channel id: messages the indexes list and
    the records hold (in the chunks that could be read), records no index lists, index entries that are
    not a record of their channel (or list one twice); the chunks skipped as corrupt (what is wrong,
    messages their indexes list) and those whose records stop at a broken one (position, its offset)."""
    listed: collections.Counter = field(default_factory=collections.Counter)
    held: collections.Counter = field(default_factory=collections.Counter)
    not_listed: collections.Counter = field(default_factory=collections.Counter)
    misplaced: collections.Counter = field(default_factory=collections.Counter)
    corrupt: list = field(default_factory=list)
    broken: list = field(default_factory=list)


def audit(data: bytes, scan: Scan) -> Audit:
    """Read every chunk's records as the truth: the entries become the messages the records hold, a
    chunk that fails to decompress or its checksum is dropped (no entries); returns what disagreed."""
    result, found = Audit(), {}
    for k in range(len(scan.chunks)):
        first, count = int(scan.chunks["first"][k]), int(scan.chunks["count"][k])
        listed = {int(scan.entries["channel"][e]): scan.offsets(data, e) for e in range(first, first + count)}
        chunk = scan.chunk(k)
        records = scan.walked.get(k)
        if records is None:
            try:
                records = decompress(data, chunk)
            except CorruptChunk as exc:
                result.corrupt.append((str(exc), collections.Counter(
                    {cid: len(offsets) for cid, offsets in listed.items()})))
                found[k] = {}
                continue
        held, definitions, broken = walk_records(records)
        _learn(records, definitions, chunk, scan)
        if broken is not None:
            result.broken.append((chunk.position, broken))
        for cid in set(listed) | set(held):
            offsets, positions = listed[cid].tolist() if cid in listed else [], held.get(cid, [])
            # distinct listed offsets that are records of the channel (all, in the same order, when intact)
            matched = len(offsets) if offsets == positions else len(set(offsets) & set(positions))
            result.listed[cid] += len(offsets)
            result.held[cid] += len(positions)
            result.not_listed[cid] += len(positions) - matched
            result.misplaced[cid] += len(offsets) - matched
        found[k] = held
    if found:
        _replace_entries(scan, found)
    return result


def _replace_entries(scan: Scan, found: dict) -> None:
    """Make the message offsets found by walking chunks (``found``: chunk -> channel -> offsets) their entries."""
    rows, pairs, at = [], [], 0
    for k, offsets in found.items():
        for cid, positions in offsets.items():
            rows.append((k, cid, 1, at, len(positions), -1, 0))
            pairs.append(np.column_stack([np.zeros(len(positions), np.uint64), np.array(positions, np.uint64)]))
            at += 16 * len(positions)
    walked = np.fromiter(found, dtype=np.int64, count=len(found))
    entries = np.concatenate([scan.entries[~np.isin(scan.entries["chunk"], walked)],
                              np.array(rows, dtype=ENTRY_ROW)])
    scan.entries = entries[np.argsort(entries["chunk"], kind="stable")]   # grouped by chunk, in file order
    scan.extra = np.concatenate(pairs).ravel() if pairs else np.zeros(0, np.uint64)
    chunks = scan.chunks = scan.chunks.copy()
    _chunk_entries(chunks, scan.entries)
    chunks["checksum"][walked] = 0      # their records are fetched from scan.walked, not decompressed again


