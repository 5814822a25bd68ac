"""Magnetometer samples of a recording file, block by block, so that a calibration holds a few blocks and
not the recording.

MCAP files on the reader's fast path (indexed zstd/lz4/uncompressed chunks, fixed-layout CDR messages,
the compiled ``_mcapfast``) are read here with the MCAP reader's own lowest-level pieces — the file scan,
the chunk groups and ``_mcapfast.decode_chunks`` — decoding only the magnetometer channel, one group of
chunks (≈ 4 MiB of records) at a time. Anything else (CSV, bags, ULog, DataFlash, stdin, damaged or
truncated MCAP, a count that disagrees with the file's Statistics) is not streamed: :func:`mag_blocks`
returns None and the caller reads the file whole, with every check and warning the reader gives.
"""

from __future__ import annotations

import os

import numpy as np

from imutool.errors import ImutoolError


class NotStreamed(Exception):
    """The file cannot be streamed here after all (found while reading): read it whole instead."""


def mag_blocks(path, options):
    """(an iterator of (time (k,) s, mag (k, 3) µT) blocks of the magnetometer of ``path``, the number of
    magnetometer samples its indexes list, whether it has IMU samples too) — or None when the file is not
    streamed (see the module docstring).

    The iterator raises :class:`NotStreamed` when the file turns out not to be streamable part way; blocks
    already yielded are then to be discarded.
    """
    from imutool.formats import MCAP_MAGIC
    from imutool.formats.mcap import fast
    from imutool.formats.mcap.integrity import read_summary
    from imutool.formats.mcap.reader import _IMU_TYPES, _MAG_TYPES, _pick, read_source
    from imutool.formats.mcap.scan import ends_with_footer, scan_file

    if fast._mcapfast is None or str(path) == "-" or not os.path.isfile(path):
        return None
    with open(path, "rb") as stream:
        if stream.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None
    data, name = read_source(path)
    if not ends_with_footer(data):
        return None
    scan = scan_file(data)
    if scan.loose_messages or scan.data_end is None or scan.damaged or not len(scan.chunks):
        return None
    summary = read_summary(data, scan.data_end)
    if summary is None or summary.problem or summary.moved:     # the whole read says what is wrong
        return None
    try:
        mag = _pick(scan, _MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic", required=False)
        imu = _pick(scan, _IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=False)
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc}") from None
    if mag is None:
        return None
    has_imu = imu is not None and bool(scan.entries["count"][scan.entries["channel"] == imu.id].sum())
    count = int(scan.entries["count"][scan.entries["channel"] == mag.id].sum())
    return _blocks(data, scan, mag.id, summary), count, has_imu


def _blocks(data, scan, channel_id: int, summary):
    from imutool.formats.mcap import fast
    from imutool.formats.mcap.scan import CorruptChunk, decompress, zstd_context

    entries = scan.entries
    mine = entries["channel"] == channel_id
    entries["slot"] = np.where(mine, 0, -1)
    numbers = np.unique(entries["chunk"][mine & (entries["count"] > 0)])
    bounds = fast.group_bounds(scan.chunks["usize"][numbers])
    samples = fast.Samples("mag")
    read, stamps = 0, None

    def fetch(k):
        records = scan.walked.pop(k, None)
        if records is not None:
            return records
        try:
            return decompress(data, scan.chunk(k))
        except CorruptChunk:
            raise NotStreamed(k) from None

    for i0, i1 in zip(bounds[:-1], bounds[1:]):
        group = numbers[i0:i1]
        rows = np.flatnonzero(mine & np.isin(entries["chunk"], group))
        ends = np.cumsum(entries["count"][rows])
        entries["row"][rows] = ends - entries["count"][rows]
        samples.allocate(int(ends[-1]))
        slot = (channel_id, fast._LAYOUT_SPECS["mag"], samples.arrays["time"], samples.arrays["log_time"],
                (samples.arrays["mag"],))
        result = fast._mcapfast.decode_chunks(data, scan.extra, scan.chunks, entries, group,
                                              zstd_context().decompress, fetch, (slot,))
        if isinstance(result, tuple):      # a layout it does not decode, or a damaged chunk
            raise NotStreamed(result)
        stamped = result[0][1]
        if stamps is not None and stamped != stamps:    # the reader takes log_time only when no stamp is set
            raise NotStreamed("stamps")
        stamps = stamped
        samples.filled = int(ends[-1])
        time = samples.get("time") if stamped else samples.get("log_time").astype(np.float64) * 1e-9
        read += samples.filled
        yield time, samples.get("mag")
        _release(data, scan.chunks[group])
    said = (summary.channel_counts or {}).get(channel_id)
    if said is not None and said != read:
        raise NotStreamed("statistics")


def _release(data, chunks) -> None:
    """Drop the memory-mapped pages of ``chunks`` (read) from this process's memory; the page cache keeps
    them. Without this the resident size grows by the file's size as it is read."""
    import mmap

    if isinstance(data, mmap.mmap) and hasattr(mmap, "MADV_DONTNEED"):
        start = int(chunks["position"][0]) // mmap.PAGESIZE * mmap.PAGESIZE
        data.madvise(mmap.MADV_DONTNEED, start, int(chunks["end"][-1]) - start)
