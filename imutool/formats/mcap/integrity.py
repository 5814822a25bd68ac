"""What an MCAP file says about itself, against what its records hold: the Statistics message counts and
the chunk index of the summary, the data section CRC (DataEnd) and the summary CRC (Footer). Each
disagreement becomes one warning with the numbers; the records are the truth (docs/mcap.md, "Damaged
files")."""

from __future__ import annotations

import struct
import threading
from array import array

import numpy as np
import zlib
from dataclasses import dataclass

from imutool.formats.mcap.scan import OP_CHUNK_INDEX, OP_STATISTICS, Audit, Scan
from imutool.formats.mcap.wire import MAGIC, OP_FOOTER
_FOOTER = struct.Struct("<BQQQI")          # opcode, length 20, summary start, summary offset start, CRC
_RECORD_HEAD = struct.Struct("<BQ").unpack_from
_COUNT = struct.Struct("<HQ").unpack_from  # an entry of Statistics.channel_message_counts
_U32, _U64 = struct.Struct("<I").unpack_from, struct.Struct("<Q").unpack_from


@dataclass
class Summary:
    """The summary's Statistics (per channel id; None without a Statistics record) and the chunk index
    (the byte position of each Chunk record it lists; None without one); ``problem`` when the summary
    could not be trusted (then nothing else is set); ``moved`` when it is not where the Footer says."""
    channel_counts: dict | None = None
    chunk_positions: array | None = None      # uint64 ("Q"): 8 bytes a chunk (a 100 M-sample file has 10^6)
    problem: str | None = None
    moved: str | None = None


def read_summary(data, data_end: int | None) -> Summary | None:
    """The summary section named by the Footer, or, when that is not where the data section ends (bytes
    were cut out of or added to the file), the one right after the DataEnd record at ``data_end``; None
    when the file has no Footer or no summary."""
    size = len(data)
    at = size - len(MAGIC) - _FOOTER.size
    if at < len(MAGIC) or data[size - len(MAGIC):] != MAGIC or data[at] != OP_FOOTER:
        return None
    _, length, start, _, crc = _FOOTER.unpack_from(data, at)
    if length != 20 or start == 0:
        return None
    summary = Summary()
    after = data_end + 9 + _U64(data, data_end + 1)[0] if data_end is not None else start
    if start != after and len(MAGIC) <= after <= at:
        summary.moved = (f"the Footer says the summary begins at byte {start}, it begins at byte {after} (after "
                         f"the DataEnd record): {abs(start - after)} bytes were {'cut out' if start > after else 'added'}")
        start = after
    if not len(MAGIC) <= start <= at:
        return Summary(problem=f"the Footer points at byte {start}, outside the file")
    if crc and zlib.crc32(memoryview(data)[start:at + _FOOTER.size - 4]) != crc:
        return Summary(problem="the summary section fails its CRC")
    try:
        _read_summary_records(data, start, at, summary)
    except (struct.error, ValueError) as exc:
        return Summary(problem=f"the summary section is malformed ({exc})")
    return summary


def walked_summary(data, scan: Scan) -> Summary | None:
    """The summary of a file without a Footer at its end, from the Statistics and ChunkIndex records its
    walk found (None when there are none)."""
    if not scan.summary_records:
        return None
    summary = Summary(moved="the file does not end with a Footer: its Statistics and chunk index were found "
                            "by walking every record")
    try:
        for opcode, body, end in scan.summary_records:
            _summary_record(data, opcode, body, end - body, summary)
    except (struct.error, ValueError) as exc:
        return Summary(problem=f"the summary records are malformed ({exc})")
    return summary


def _read_summary_records(data, pos: int, end: int, summary: Summary) -> None:
    while pos < end:
        opcode, length = _RECORD_HEAD(data, pos)
        body = pos + 9
        if length > end - body:
            raise ValueError(f"a record at byte {pos} runs past the summary")
        _summary_record(data, opcode, body, length, summary)
        pos = body + length


def _summary_record(data, opcode: int, body: int, length: int, summary: Summary) -> None:
    """Add a Statistics record's message counts or a ChunkIndex record's chunk position to ``summary``."""
    if opcode == OP_STATISTICS:
        counts, (map_length,) = {}, _U32(data, body + 42)
        if 46 + map_length > length:
            raise ValueError("Statistics channel counts run past the record")
        for entry in range(body + 46, body + 46 + map_length - 9, 10):
            channel, count = _COUNT(data, entry)
            counts[channel] = count
        summary.channel_counts = counts
    elif opcode == OP_CHUNK_INDEX:
        if summary.chunk_positions is None:
            summary.chunk_positions = array("Q")
        summary.chunk_positions.append(_U64(data, body + 16)[0])


def check(scan: Scan, summary: Summary | None, channels: list, counts: dict, audit: Audit | None,
          crc: DataSectionCrc) -> list[str]:
    """The warnings (without the file name) about a file read into ``counts`` (channel id -> messages
    read) of ``channels`` (the channels read); ``audit`` when every chunk's records were read."""
    notes = []
    skipped = {}
    if audit is not None:
        for problem, listed in audit.corrupt:
            lost = ", ".join(f"{listed[c.id]} {c.topic}" for c in channels if listed[c.id])
            notes.append(f"{problem}: skipped it" + (f" and the messages its index lists ({lost})" if lost else ""))
            for c in channels:
                skipped[c.id] = skipped.get(c.id, 0) + listed[c.id]
        for position, offset in audit.broken:
            notes.append(f"chunk at byte {position} is malformed (a record at offset {offset} runs past its end): "
                         "read the records before it")
        for c in channels:
            if audit.not_listed[c.id] or audit.misplaced[c.id]:
                notes.append(f"the message indexes of {c.topic} disagree with the chunk records: they list "
                             f"{audit.listed[c.id]} messages, the records hold {audit.held[c.id]} "
                             f"({audit.not_listed[c.id]} not listed, {audit.misplaced[c.id]} listed twice or not a "
                             f"{c.topic} message); read the records")
    crc_note = crc.note()
    if crc_note:
        notes.insert(0, crc_note + ("" if notes else "; every chunk read passed its own checksum"))
    if summary is not None:
        notes += summary_notes(summary, channels, counts, skipped, scan)
    return notes


def summary_notes(summary: Summary, channels: list, counts: dict, skipped: dict, scan: Scan | None) -> list[str]:
    """The warnings where the summary's counts disagree with what was read (``skipped``: messages known to
    be lost in corrupt chunks, already said)."""
    if summary.problem:
        return [f"{summary.problem}: its message counts and chunk index were not checked"]
    notes = [summary.moved] if summary.moved else []
    for c in channels:
        said = (summary.channel_counts or {}).get(c.id)
        held = counts[c.id]
        if said is not None and said != held + skipped.get(c.id, 0):
            more = f"{said - held} missing" if said > held else f"{held - said} more than it counts"
            notes.append(f"the Statistics record counts {said} {c.topic} messages, the chunk records hold {held} "
                         f"({more})")
    if scan is not None and summary.chunk_positions is not None:
        listed, held = len(summary.chunk_positions), len(scan.chunks)
        stray = np.setdiff1d(np.frombuffer(summary.chunk_positions, np.uint64),
                             scan.chunks["position"].astype(np.uint64)).size
        if listed > held:
            notes.append(f"the chunk index lists {listed} chunks, the data section holds {held} "
                         f"({listed - held} missing)")
        elif listed < held:
            notes.append(f"the chunk index lists {listed} of the {held} chunks in the data section (read all {held})")
        elif stray:
            notes.append(f"{stray} of the chunk index's {listed} entries point where no chunk starts "
                         f"(read the {held} chunks the data section holds)")
    return notes


class DataSectionCrc:
    """The check of the DataEnd record's CRC (of every byte before it, as the MCAP spec says), computed
    in a thread of its own while the chunks are decoded (zlib releases the GIL). Not computed when the
    CRC is 0 (not written) or costly: when the data section is larger than ``chunk_bytes``, the
    decompressed bytes of the chunks to read (a bag of camera images read for its IMU)."""

    def __init__(self, data, scan: Scan, chunk_bytes: int):
        self.expected = self.actual = None
        at = scan.data_end
        if at is None or len(data) < at + 13 or _U64(data, at + 1)[0] < 4 or chunk_bytes < at:
            return
        self.expected = _U32(data, at + 9)[0] or None
        if self.expected is not None:
            self._thread = threading.Thread(target=self._compute, args=(memoryview(data)[:at],), daemon=True)
            self._thread.start()

    def _compute(self, section) -> None:
        self.actual = zlib.crc32(section)

    def wait(self) -> None:
        """Wait for the CRC (the caller must, before the data goes away)."""
        if self.expected is not None:
            self._thread.join()

    def note(self) -> str | None:
        """The warning when the CRC does not match (None: it matches or was not checked)."""
        self.wait()
        if self.expected is None or self.actual == self.expected:
            return None
        return (f"the data section fails its CRC (DataEnd says {self.expected:08x}, the bytes give "
                f"{self.actual:08x}): the file is damaged")
