"""The fast read: chunks decompressed and their fixed-layout CDR messages decoded straight into the
result arrays, in groups, in threads; in C (_mcapfast) when it is built, else with numpy."""

from __future__ import annotations

import functools
import os
import threading

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from imutool import parallel
from imutool.formats import cdr
from imutool.formats.mcap.scan import U8, CorruptChunk, Scan, decompress, walk_records, zstd_context
from imutool.formats.mcap.wire import MESSAGE_HEADER, OP_MESSAGE, UT_PER_TESLA

try:
    from imutool.formats import _mcapfast
except ImportError:   # not built: the numpy decode
    _mcapfast = None

_THREAD = threading.local()   # a per-thread decompression buffer of the numpy decode


class NotFast(Exception):
    """A layout the fast path does not decode: use the general path."""


class Damaged(Exception):
    """Chunk ``args[0]`` cannot be read as its message indexes say: it is corrupt (fails to decompress or
    its checksum), or its records and its indexes disagree. The reader then reads every chunk's records."""


_VECTORS = {"imu": ("acc", "gyr"), "mag": ("mag",)}   # the vectors read from each kind of channel


class Samples:
    """Decoded messages of one channel: stamp (s), log_time (ns), frame_id and the (k, 3) vectors wanted."""

    def __init__(self, kind: str, total: int = 0):
        self.kind, self.frame_id = kind, ""
        self.stamped = self.unsorted = None   # known from the decode: a stamp is not zero / is out of order
        self.vectors = _VECTORS[kind]
        self.allocate(total)

    def allocate(self, total: int) -> None:
        """Room for ``total`` messages, none stored yet."""
        self.filled = 0
        self.arrays = {"time": np.empty(total), "log_time": np.empty(total, dtype=np.uint64)}
        self.arrays.update({name: np.empty((total, 3)) for name in self.vectors})

    def put(self, at: int | None = None, **values) -> None:
        """Store len(values['time']) messages at rows ``at``… (None: after those stored so far)."""
        count = len(values["time"])
        at = self.filled if at is None else at
        for name, value in values.items():
            self.arrays[name][at:at + count] = value
        self.filled = max(self.filled, at + count)

    def get(self, name: str) -> np.ndarray:
        return self.arrays[name][:self.filled]


#: The record header plus the first 16 payload bytes: CDR encapsulation, header.stamp, frame_id length.
_MESSAGE_PREFIX = np.dtype({
    "names": list(MESSAGE_HEADER.names) + ["cdr_kind", "sec", "nanosec", "frame_len"],
    "formats": [MESSAGE_HEADER.fields[n][0] for n in MESSAGE_HEADER.names] + ["<u2", "<i4", "<u4", "<u4"],
    "offsets": [MESSAGE_HEADER.fields[n][1] for n in MESSAGE_HEADER.names] + [31, 35, 39, 43],
    "itemsize": 47})

#: Per kind of channel: the CDR fields, and the vectors wanted (name, source field, scale to imutool units).
_KINDS = {"imu": (cdr.imu_fields, (("gyr", "angular_velocity", 1.0), ("acc", "linear_acceleration", 1.0))),
          "mag": (cdr.magnetic_field_fields, (("mag", "magnetic_field", UT_PER_TESLA),))}


def _gather(records: np.ndarray, positions: np.ndarray, size: int) -> np.ndarray:
    """(k, size) bytes of ``records`` starting at each of ``positions``, copied (aligned, contiguous) in one
    step: a strided copy when the positions are evenly spaced (a channel alone, or channels at the same
    rate: three times faster), else a gather (no Python loop)."""
    if len(positions) > 1:
        step = int(positions[1] - positions[0])
        if step >= size and int(positions[-1] - positions[0]) == step * (len(positions) - 1) and \
                (np.diff(positions) == step).all():
            rows = np.ndarray((len(positions),), dtype=f"V{size}", buffer=records, offset=int(positions[0]),
                              strides=(step,))
            return rows.copy().view(np.uint8).reshape(len(positions), size)
    return sliding_window_view(records, size)[positions]


def _decode_fast(records: np.ndarray, offsets: np.ndarray, channel_id: int, out: Samples, at: int) -> str:
    """Decode the messages of ``channel_id`` whose records start at ``offsets`` in the uint8 ``records``
    into rows ``at``… of ``out``; returns their frame_id.

    Two gathers per call: the record header + stamp, and the span holding the wanted vectors. Anything
    unexpected (different lengths, big-endian CDR, frame_id of varying length) raises NotFast.
    """
    if offsets.min() < 0 or offsets.max() + _MESSAGE_PREFIX.itemsize > len(records):
        raise NotFast("message index points outside the chunk")
    head = _gather(records, offsets, _MESSAGE_PREFIX.itemsize).view(_MESSAGE_PREFIX)[:, 0]
    length, frame_len = head["length"], head["frame_len"]
    if (head["opcode"] != OP_MESSAGE).any() or (head["channel_id"] != channel_id).any():
        raise NotFast("message index does not point at this channel's messages")
    if (length != length[0]).any() or (frame_len != frame_len[0]).any():
        raise NotFast("messages of different lengths or frame_id of varying length")
    if (head["cdr_kind"] != 0x0100).any():           # bytes 00 01: CDR little-endian
        raise NotFast("not little-endian CDR")
    vectors = _KINDS[out.kind][1]
    layout = _layout(out.kind, int(frame_len[0]))
    size = int(length[0]) - 22
    if layout.itemsize != size or offsets.max() + MESSAGE_HEADER.itemsize + size > len(records):
        raise NotFast("unexpected message length")
    payload = offsets + MESSAGE_HEADER.itemsize
    start = layout.fields["frame_id"][1] + int(payload[0])
    frame_id = records[start:start + int(frame_len[0]) - 1].tobytes().decode(errors="replace")
    first = min(layout.fields[source][1] for _, source, _ in vectors)
    span = max(layout.fields[source][1] for _, source, _ in vectors) + 24 - first
    block = _gather(records, payload + first, span).view("<f8")
    values = {"time": cdr.seconds(head["sec"], head["nanosec"])}
    if not values["time"].any():   # log_time is only used when every stamp is zero (_times): else not stored
        values["log_time"] = head["log_time"]
    for name, source, scale in vectors:
        column = (layout.fields[source][1] - first) // 8
        values[name] = block[:, column:column + 3] * scale if scale != 1.0 else block[:, column:column + 3]
    out.put(at, **values)
    return frame_id


_LAYOUTS = {}


def _layout(kind: str, frame_len: int) -> np.dtype:
    """The CDR layout of a message of ``kind`` with a frame_id of ``frame_len`` bytes (memoised)."""
    key = (kind, frame_len)
    if key not in _LAYOUTS:
        _LAYOUTS[key] = cdr.layout(_KINDS[kind][0](frame_len))
    return _LAYOUTS[key]


GROUP_BYTES = 4 << 20   # decompressed bytes per unit of work of a read thread (one C call)
READ_THREADS = min(4, os.cpu_count() or 1)   # groups decompressed and decoded in parallel (zstd, C: no GIL)


def read_fast(data: bytes, scan: Scan, imu, mag) -> tuple[Samples, Samples]:
    """The IMU channel's and the magnetometer channel's (None: empty) samples (:func:`read_channels`)."""
    found = read_channels(data, scan, [(imu, "imu")] + ([(mag, "mag")] if mag is not None else []))
    return found[0], found[1] if mag is not None else Samples("mag")


def read_channels(data: bytes, scan: Scan, channels: list) -> list:
    """The Samples of each of ``channels`` [(channel, 'imu' or 'mag'), …] (distinct channels), decoded in
    one pass: groups of chunks decompressed and decoded into their own rows of the result (each channel's
    messages in file order), in READ_THREADS threads."""
    wanted = [(channel.id, Samples(kind)) for channel, kind in channels]
    entries = scan.entries
    entries["slot"] = -1
    totals = []
    for slot, (cid, samples) in enumerate(wanted):
        mine = np.flatnonzero(entries["channel"] == cid)
        entries["slot"][mine] = slot
        ends = np.cumsum(entries["count"][mine])
        entries["row"][mine] = ends - entries["count"][mine]
        totals.append(int(ends[-1]) if len(ends) else 0)
        samples.allocate(totals[-1])
    numbers = entries["chunk"][entries["slot"] >= 0]       # the chunks holding a wanted channel (ascending)
    numbers = numbers[np.concatenate(([True], numbers[1:] != numbers[:-1]))] if len(numbers) else numbers
    bounds = group_bounds(scan.chunks["usize"][numbers])
    groups = [numbers[i0:i1] for i0, i1 in zip(bounds[:-1], bounds[1:])]

    def fetch(k: int):
        records = scan.walked.pop(k, None)
        if records is not None:
            return records
        try:
            return decompress(data, scan.chunk(k))
        except CorruptChunk:
            raise Damaged(k) from None

    compiled = _mcapfast is not None
    for (_, samples), total in zip(wanted, totals):
        samples.filled = total
        samples.stamped = samples.unsorted = False if compiled else None
    decode = _decode_group if compiled else _decode_group_numpy
    for found in in_threads(decode, ((data, scan, group, wanted, fetch) for group in groups)):
        for (_, samples), (frame_id, stamped, unsorted) in zip(wanted, found):
            samples.frame_id = samples.frame_id or frame_id or ""
            if compiled:
                samples.stamped, samples.unsorted = samples.stamped or stamped, samples.unsorted or unsorted
    if compiled:     # each run of messages is in order: are the runs?
        for slot, (_, samples) in enumerate(wanted):
            starts = entries["row"][(entries["slot"] == slot) & (entries["count"] > 0)]
            starts, time = starts[starts > 0], samples.arrays["time"]
            samples.unsorted = samples.unsorted or bool((time[starts] < time[starts - 1]).any())
    return [samples for _, samples in wanted]


def group_bounds(sizes: np.ndarray) -> list:
    """Where consecutive chunks of uncompressed ``sizes`` are cut into groups: each group the longest run
    of at most GROUP_BYTES, but at least one chunk (greedy, in order)."""
    # a size past GROUP_BYTES makes every sum holding it exceed it all the same: clipped, no sum overflows
    ends = np.cumsum(np.minimum(sizes, GROUP_BYTES + 1).astype(np.int64))
    bounds = [0]
    while bounds[-1] < len(ends):
        start = bounds[-1]
        base = int(ends[start - 1]) if start else 0
        bounds.append(max(int(np.searchsorted(ends, base + GROUP_BYTES, side="right")), start + 1))
    return bounds


def _decode_group(data: bytes, scan: Scan, numbers: np.ndarray, wanted: list, fetch) -> list:
    """Chunks ``numbers`` decompressed and their messages written straight into their rows, in C (one call;
    the GIL is held only to call python-zstandard or ``fetch`` and to fix a layout); the layout is fixed by a
    channel's first message in the group. Returns, per wanted channel, the frame_id (None where none),
    whether a stamp is not zero, and whether a stamp is smaller than the one before it in the same message
    index."""
    slots = tuple((cid, _LAYOUT_SPECS[samples.kind], samples.arrays["time"], samples.arrays["log_time"],
                   tuple(samples.arrays[name] for name in samples.vectors)) for cid, samples in wanted)
    result = _mcapfast.decode_chunks(data, scan.extra, scan.chunks, scan.entries, numbers, zstd_context().decompress,
                                     fetch, slots)
    if isinstance(result, tuple):             # (chunk, what failed, why)
        k, what, reason = result
        if what == 1:
            raise NotFast(reason)
        raise Damaged(k)                      # corrupt (0), or its records and indexes disagree (2)
    return [(frame_id.decode(errors="replace") if frame_id is not None else None, stamped, unsorted)
            for frame_id, stamped, unsorted in result]


def _decode_group_numpy(data: bytes, scan: Scan, numbers: np.ndarray, wanted: list, fetch) -> list:
    """_decode_group with numpy: the group's chunks decompressed into a per-thread buffer, their records
    walked (in Python) and checked against the indexes, decoded by _decode_fast (the stamps are not looked
    at: None)."""
    chunks = scan.chunks[numbers]
    firsts, counts = (chunks[name].tolist() for name in ("first", "count"))
    fetched = [fetch(k) for k in numbers.tolist()]      # verified: their lengths are their headers' sizes
    size = sum(map(len, fetched))
    buffer = getattr(_THREAD, "buffer", None)
    if buffer is None or len(buffer) < size:
        buffer = _THREAD.buffer = np.empty(max(size, GROUP_BYTES), dtype=np.uint8)
    lo = firsts[0]
    span = scan.entries[lo:firsts[-1] + counts[-1]]
    slots, rows, sources, ats, lengths = (span[name].tolist() for name in ("slot", "row", "source", "at", "count"))
    offsets, at, used = [[] for _ in wanted], [None] * len(wanted), 0
    for k, records, first, count in zip(numbers.tolist(), fetched, firsts, counts):
        usize = len(records)
        buffer[used:used + usize] = np.frombuffer(records, dtype=np.uint8)
        listed = {}
        for e in range(first - lo, first - lo + count):
            slot = slots[e]
            if slot >= 0:
                pairs = np.frombuffer(scan.extra if sources[e] else data, dtype=U8, count=2 * lengths[e],
                                      offset=ats[e])
                listed[wanted[slot][0]] = pairs[1::2]
                offsets[slot].append(pairs[1::2] + used)
                at[slot] = rows[e] if at[slot] is None else at[slot]
        held = walk_records(records)[0]
        if any(held.get(cid, []) != listed.get(cid, np.zeros(0, U8)).tolist() for cid, _ in wanted):
            raise Damaged(k)
        used += usize
    # int64 (offsets of 2^63 or more become negative: _decode_fast rejects them)
    return [(_decode_fast(buffer[:used], np.concatenate(parts, dtype=np.int64, casting="unsafe"), cid, samples, row)
             if parts and sum(map(len, parts)) else None, None, None)
            for parts, row, (cid, samples) in zip(offsets, at, wanted)]


def _layout_spec(kind: str, frame_len: int) -> tuple:
    """(payload size, frame_id offset, vector offsets, scales) of a message of ``kind`` whose frame_id
    takes ``frame_len`` bytes, for _mcapfast.decode_chunks."""
    layout = _layout(kind, frame_len)
    sources = dict((name, (source, scale)) for name, source, scale in _KINDS[kind][1])
    return (layout.itemsize, layout.fields["frame_id"][1],
            tuple(layout.fields[sources[name][0]][1] for name in _VECTORS[kind]),
            tuple(float(sources[name][1]) for name in _VECTORS[kind]))


_LAYOUT_SPECS = {kind: functools.lru_cache(maxsize=None)(functools.partial(_layout_spec, kind)) for kind in _KINDS}


def in_threads(work, items) -> list:
    """work(*item) for each item, in READ_THREADS threads (this one among them): the results in order, or
    the first error in that order raised (no item is started after an error). Plain threads taking the
    next item: concurrent.futures would cost ~5 ms to import."""
    items = list(items)
    count = parallel.threads(READ_THREADS)
    if count < 2 or len(items) < 2:
        return [work(*item) for item in items]
    results, failed, lock = [None] * len(items), [], threading.Lock()
    take = iter(range(len(items)))

    def run():
        while not failed:
            with lock:
                i = next(take, None)
            if i is None:
                return
            try:
                results[i] = (work(*items[i]), None)
            except Exception as exc:   # re-raised below, in item order
                results[i] = (None, exc)
                failed.append(i)

    threads = [threading.Thread(target=run, daemon=True) for _ in range(min(count, len(items)) - 1)]
    for thread in threads:
        thread.start()
    try:
        run()
    finally:
        failed.append(None)    # stop the others (KeyboardInterrupt) and wait for them
        for thread in threads:
            thread.join()
    for result, error in results:   # items are taken in order: one not run comes after one that failed
        if error is not None:
            raise error
    return [result for result, _ in results]

