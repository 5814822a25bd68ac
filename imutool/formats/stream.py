"""Recordings read a block at a time, in constant memory: imutool's own formats (MCAP, CSV) from a file.

``open_stream(path, options)`` → a :class:`Stream`; iterating it yields the recording as consecutive
:class:`~imutool.Recording` blocks (an MCAP group of chunks, a 4 MiB piece of CSV), each holding the same
numbers the whole read (``formats.load``) gives for those rows. A stream can be iterated more than once
(``fuse`` reads it twice: once to survey it, once to fuse it).

Only what can be streamed exactly is: :class:`Fallback` is raised — when opening, or during an iteration,
before the first block that would differ — for everything the whole read treats as a whole: stdin and
pipes, magnetometer samples at other times than the IMU's (the zero-order hold and the CSV row merge look
across blocks), messages out of time order (sorted), MCAP files whose indexes, summary or chunks disagree
(damaged or cut: the whole read reconciles them and warns), all-zero header stamps (log_time used), the
mcap library's general path (unchunked files, varying layouts), and a value the Recording refuses (the
whole read names its sample). The caller then reads the file whole, which gives the same warnings and
errors as before.
"""

from __future__ import annotations

import mmap
import os
import stat
import threading
import warnings
import zlib

import numpy as np

from imutool import parallel
from imutool.errors import ImutoolError
from imutool.recording import Recording


class Fallback(Exception):
    """This input (or its rest) cannot be streamed exactly: read it whole. ``args[0]`` says why."""


def streamed(work):
    """``work()`` with the warnings it raises held back: raised once each (the survey and the fusion read
    the file twice) when it returns or fails; dropped on :class:`Fallback` (the whole read raises its
    own). Returns whether ``work`` ran to its end."""
    error = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            work()
        except Fallback:
            return False
        except BaseException as exc:      # raised after its warnings, as the whole read gives them
            error = exc
    seen = set()
    for warning in caught:
        key = (warning.category, str(warning.message))
        if key not in seen:
            seen.add(key)
            warnings.warn(warning.message, stacklevel=3)
    if error is not None:
        raise error
    return True


def open_stream(path, options=None) -> "Stream":
    """The :class:`Stream` of the MCAP or CSV file ``path``; :class:`Fallback` for anything else."""
    from imutool.formats import ReadOptions, _sniff

    options = options or ReadOptions()
    path = os.fspath(path)
    if path == "-":
        raise Fallback("stdin is read whole")
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise Fallback("not a regular file")
        kind = _sniff(path)
    except (OSError, ImutoolError) as exc:
        raise Fallback(str(exc)) from None
    if kind not in ("mcap", "csv"):
        raise Fallback(f"{kind} files are read whole")
    try:
        return McapStream(path, options) if kind == "mcap" else CsvStream(path, options)
    except ImutoolError as exc:      # the whole read says it (or reads what this is: a CSV of several IMUs)
        raise Fallback(str(exc)) from None


class Stream:
    """A recording file read block by block. ``has_mag`` / ``temperature``: the whole read's Recording has
    a ``mag`` / ``temperature`` (possibly empty); ``meta``: its meta, complete once an iteration has ended.
    Every block's magnetometer samples, when it has any, share the IMU's timestamps."""

    has_mag = False
    temperature = False

    def __init__(self):
        self.meta = {}

    def __iter__(self):
        raise NotImplementedError


# ------------------------------------------------------------------------------------------------------- MCAP

#: groups (fast.GROUP_BYTES of decompressed chunks each) per block
WINDOW_GROUPS = 2
_PAGE = mmap.PAGESIZE


class McapStream(Stream):
    """An indexed, intact MCAP file of CDR messages, its chunks decompressed and decoded a window of groups
    at a time (in C, in threads, the next window while the last one is used); the pages of the file that
    were read are handed back to the kernel as the read moves on (the memory map would otherwise keep them
    in the process's resident set)."""

    def __init__(self, path, options):
        super().__init__()
        from imutool.formats.mcap import fast, integrity, reader
        from imutool.formats.mcap.scan import scan_file, walk_unindexed

        if fast._mcapfast is None:
            raise Fallback("the C decoder is not built")
        data, self.name = reader.read_source(path)
        if not isinstance(data, mmap.mmap):
            raise Fallback("not memory-mapped")
        self.data = data
        try:
            scan = scan_file(data, drop=True)
            if scan.data_end is None or scan.loose_messages or scan.damaged:
                raise Fallback("cut, damaged or with messages outside chunks")
            summary = integrity.read_summary(data, scan.data_end) or integrity.walked_summary(data, scan)
            data.madvise(mmap.MADV_DONTNEED)    # the summary's pages
            walk_unindexed(data, scan)
            imu = reader._pick(scan, reader._IMU_TYPES, options.imu_topic, "IMU", "--imu-topic", required=True)
            mag = reader._pick(scan, reader._MAG_TYPES, options.mag_topic, "magnetometer", "--mag-topic",
                               required=False)
        except ImutoolError as exc:      # the whole read says it, named
            raise Fallback(str(exc)) from None
        self.scan, self.imu, self.mag = scan, imu, mag
        channels = [c for c in (imu, mag) if c is not None]
        entries = scan.entries
        entries["slot"] = -1
        self.totals = []
        for slot, channel in enumerate(channels):
            mine = entries["channel"] == channel.id
            entries["slot"][mine] = slot
            self.totals.append(int(entries["count"][mine].sum()))
        if summary is not None and integrity.summary_notes(
                summary, channels, {c.id: t for c, t in zip(channels, self.totals)}, {}, scan):
            raise Fallback("the summary disagrees with the indexes")
        if not self.totals[0]:
            raise Fallback("no IMU messages")
        self.has_mag = mag is not None
        self.paired = mag is not None and self.totals[1] > 0    # magnetometer samples to read
        numbers = entries["chunk"][entries["slot"] >= 0]
        numbers = numbers[np.concatenate(([True], numbers[1:] != numbers[:-1]))]
        bounds = fast.group_bounds(scan.chunks["usize"][numbers])
        groups = [numbers[i0:i1] for i0, i1 in zip(bounds[:-1], bounds[1:])]
        self.windows = [groups[i:i + WINDOW_GROUPS] for i in range(0, len(groups), WINDOW_GROUPS)]
        self.samples = self.totals[0]
        self.crc_expected = self._crc_expected(int(scan.chunks["usize"][np.unique(numbers)].sum()))
        self._dropped, self.verify = 0, False
        self.meta = reader.recording_meta(scan, imu, mag, "", self.name)

    def _crc_expected(self, chunk_bytes: int):
        """The DataEnd CRC to check, as integrity.DataSectionCrc decides (None: not checked)."""
        at, data = self.scan.data_end, self.data
        if len(data) < at + 13 or int.from_bytes(data[at + 1:at + 9], "little") < 4 or chunk_bytes < at:
            return None
        return int.from_bytes(data[at + 9:at + 13], "little") or None

    def _drop(self, stop: int) -> None:
        """Hand the file's pages before ``stop`` back (those after the last drop)."""
        start = self._dropped - self._dropped % _PAGE
        if stop > start:
            self.data.madvise(mmap.MADV_DONTNEED, start, stop - start)
            self._dropped = stop

    def times(self):
        """The IMU timestamps (s), a window at a time, from the message indexes' log times (no chunk is
        decompressed); the iterations after this one check that the stamps decoded are these (else
        :class:`Fallback`): in imutool's MCAP files header.stamp and log_time are both the sample time."""
        if self.paired and self.totals[1] != self.totals[0]:
            raise Fallback("magnetometer samples at their own times")
        self.verify = True
        self._dropped = 0
        for window in self.windows:
            yield self._index_times(window)
            self._drop(int(self.scan.chunks["end"][int(window[-1][-1])]))
        self._dropped = 0

    def _index_times(self, window) -> np.ndarray:
        """The log times (as stamps: s) of the IMU messages of ``window``, in the order they are decoded."""
        from imutool.formats import cdr
        from imutool.formats.mcap.scan import U8

        scan, entries = self.scan, self.scan.entries
        first, last = int(window[0][0]), int(window[-1][-1])
        lo, hi = int(scan.chunks["first"][first]), int(scan.chunks["first"][last] + scan.chunks["count"][last])
        parts = [np.frombuffer(scan.extra if source else self.data, dtype=U8, count=2 * int(count),
                               offset=int(at))[0::2]
                 for slot, source, at, count in zip(*(entries[name][lo:hi].tolist()
                                                      for name in ("slot", "source", "at", "count")))
                 if slot == 0 and count]
        ns = np.concatenate(parts) if parts else np.empty(0, U8)
        return cdr.seconds(ns // 1_000_000_000, ns % 1_000_000_000)

    def _decode(self, window, buffers, crc):
        """Decode the groups of ``window`` into ``buffers`` (per channel Samples, grown as needed); the CRC
        ``crc`` = [position, value] carried over the bytes up to the window's last chunk."""
        from imutool.formats.mcap import fast
        from imutool.formats.mcap.scan import CorruptChunk, decompress

        scan, entries = self.scan, self.scan.entries
        chunks = scan.chunks
        first, last = int(window[0][0]), int(window[-1][-1])
        span = slice(int(chunks["first"][first]), int(chunks["first"][last] + chunks["count"][last]))
        for slot, samples in enumerate(buffers):     # each message index's first row in the window
            mine = entries["slot"][span] == slot
            counts = entries["count"][span][mine]
            ends = np.cumsum(counts)
            entries["row"][span][mine] = ends - counts
            total = int(ends[-1]) if len(ends) else 0
            if len(samples.arrays["time"]) < total:
                samples.allocate(total)
            samples.filled = total
        channels = [c for c in (self.imu, self.mag) if c is not None][:len(buffers)]
        wanted = list(zip([c.id for c in channels], buffers))

        def fetch(k):
            try:
                return decompress(self.data, scan.chunk(k))
            except CorruptChunk:
                raise fast.Damaged(k) from None

        try:
            found = fast.in_threads(fast._decode_group, ((self.data, scan, group, wanted, fetch) for group in window))
        except (fast.Damaged, fast.NotFast) as exc:
            raise Fallback(f"chunk {exc}: read whole") from None
        if self.verify and not np.array_equal(self._index_times(window), buffers[0].get("time")):
            raise Fallback("header stamps that are not the log times the survey saw")
        if crc is not None:
            end = int(chunks["position"][last + 1]) if last + 1 < len(chunks) else self.scan.data_end
            crc[1] = zlib.crc32(memoryview(self.data)[crc[0]:end], crc[1])
            crc[0] = end
        self._drop(int(chunks["end"][last]))
        return found

    def __iter__(self):
        return self.blocks()

    def blocks(self, paired: bool = True):
        """The Recording blocks; ``paired``: each with the magnetometer samples of its IMU rows (same stamps,
        else :class:`Fallback`), else with the magnetometer samples of the same window (their own times)."""
        if paired and self.paired and self.totals[1] != self.totals[0]:
            raise Fallback("magnetometer samples at their own times")
        held = {"imu": None, "mag": None}        # rows of one channel not yet paired with the other's
        for arrays in self._windows():
            if not paired:
                imu, mag = arrays[0], arrays[1] if self.paired else None
                yield _block(self, imu["time"], imu["acc"], imu["gyr"], None if mag is None else mag["mag"],
                             mag_time=None if mag is None else mag["time"])
                continue
            block = self._paired(arrays, held)
            if block is not None:
                yield _block(self, *block)
        if held["imu"] is not None or held["mag"] is not None:
            raise Fallback("magnetometer samples at their own times")

    def _windows(self):
        """Per window, per channel read (IMU, then magnetometer when it has samples) its arrays (copies):
        time (s) and the vectors; each channel checked to be in stamp order."""
        from imutool.formats.mcap.fast import Samples

        self._dropped = 0
        sets = [[Samples("imu")] + ([Samples("mag")] if self.paired else []) for _ in range(2)]
        crc = [0, 0] if self.crc_expected is not None else None
        last, frame_id = [None, None], None

        def start(index):
            box = {}

            def work():
                try:
                    box["found"] = self._decode(self.windows[index], sets[index % 2], crc)
                except BaseException as exc:    # raised in the consumer
                    box["error"] = exc
            if not ahead:
                work()
                return None, box
            thread = threading.Thread(target=work, daemon=True)
            thread.start()
            return thread, box

        ahead = parallel.threads(2) > 1     # the next window decoded in a thread while this one is used
        pending = start(0) if self.windows else None
        for index in range(len(self.windows)):
            thread, box = pending
            if thread is not None:
                thread.join()
            if "error" in box:
                raise box["error"]
            buffers = sets[index % 2]
            arrays = [{name: s.get(name).copy() for name in ("time", *s.vectors)} for s in buffers]
            pending = start(index + 1) if index + 1 < len(self.windows) else None
            stamped = False
            for group in box["found"]:
                for (name, stamps, unsorted), samples in zip(group, buffers):
                    if unsorted:
                        raise Fallback("messages out of stamp order")
                    if samples.kind == "imu":
                        stamped = stamped or stamps
                        frame_id = frame_id or name
            if index == 0 and not stamped:
                raise Fallback("header stamps are zero in the first window (log_time may be used)")
            for slot, channel in enumerate(arrays):
                time = channel["time"]
                if (last[slot] is not None and len(time) and time[0] < last[slot]) or \
                        (len(time) > 1 and (time[1:] < time[:-1]).any()):
                    raise Fallback("messages out of stamp order")
                last[slot] = time[-1] if len(time) else last[slot]
            self.meta["mcap"]["frame_id"] = frame_id or ""
            yield arrays
        if crc is not None and crc[0] < self.scan.data_end:
            crc[1] = zlib.crc32(memoryview(self.data)[crc[0]:self.scan.data_end], crc[1])
        self._dropped = 0
        if crc is not None and crc[1] != self.crc_expected:
            warnings.warn(f"{self.name}: the data section fails its CRC (DataEnd says {self.crc_expected:08x}, the "
                          f"bytes give {crc[1]:08x}): the file is damaged; every chunk read passed its own checksum",
                          stacklevel=2)

    def _paired(self, arrays, held):
        """(time, acc, gyr, mag or None) of the rows both channels have so far (the rest held for the next
        window); the magnetometer's stamps must be the IMU's."""
        imu = arrays[0]
        if held["imu"] is not None:
            imu = {key: np.concatenate([held["imu"][key], value]) for key, value in imu.items()}
            held["imu"] = None
        if not self.paired:
            return imu["time"], imu["acc"], imu["gyr"], None
        mag = arrays[1]
        if held["mag"] is not None:
            mag = {key: np.concatenate([held["mag"][key], value]) for key, value in mag.items()}
            held["mag"] = None
        k = min(len(imu["time"]), len(mag["time"]))
        if len(imu["time"]) > k:
            held["imu"] = {key: value[k:] for key, value in imu.items()}
        if len(mag["time"]) > k:
            held["mag"] = {key: value[k:] for key, value in mag.items()}
        if not np.array_equal(imu["time"][:k], mag["time"][:k]):
            raise Fallback("magnetometer samples at their own times")
        if not k:
            return None
        return imu["time"][:k], imu["acc"][:k], imu["gyr"][:k], mag["mag"][:k]


def _block(stream: Stream, time, acc, gyr, mag, temperature=None, mag_time=None) -> Recording:
    """A block as a Recording (validated): ``mag`` at ``mag_time`` (None: at ``time``); a value it refuses
    falls back to the whole read, which names the sample in the whole recording."""
    if mag is None and stream.has_mag:
        mag, mag_time = np.empty((0, 3)), np.empty(0)
    elif mag_time is None:
        mag_time = None if mag is None else time
    try:
        return Recording(time, acc, gyr, mag, mag_time, temperature, stream.meta)
    except ImutoolError:
        raise Fallback("a value the recording refuses") from None


# -------------------------------------------------------------------------------------------------------- CSV

class CsvStream(Stream):
    """A recording CSV parsed CHUNK bytes (4 MiB) at a time (csv.py's parser), each piece a block."""

    def __init__(self, path, options):
        super().__init__()
        from imutool.fileio import open_input
        from imutool.formats import csv

        self.path, self.options = path, options
        with open_input(path) as stream:      # the header: errors as the whole read gives them
            table = csv.open_table(stream, csv._name(path), options)[0]
        self.has_mag = "mx" in table.found
        self.temperature = "temperature" in table.found
        self.samples = None

    def __iter__(self):
        return self.blocks()

    def blocks(self, paired: bool = True):
        """The Recording blocks; ``paired``: every IMU row must hold the magnetometer sample (else
        :class:`Fallback`), else each block has the magnetometer rows of its piece (their own times)."""
        from imutool.fileio import open_input
        from imutool.formats import csv

        options = self.options
        with open_input(self.path) as stream:
            table, scale, raw_units, time_note, clock = csv.open_table(stream, csv._name(self.path), options)
            self.meta = csv.table_meta(table, options, raw_units, time_note, 0)
            mag_order = csv._Monotonic(table.name, "magnetometer ", strict=False)
            skipped = rows = 0
            for imu, mag, n in csv.split_blocks(table, options.skip_bad_rows, clock, mag_order):
                skipped += n
                time = imu["time"]
                if paired and self.has_mag and not np.array_equal(mag["mag_time"], time):
                    raise Fallback("magnetometer samples at their own times")
                if not mag_order.sorted:
                    raise Fallback("magnetometer rows out of time order")
                mag_time = None if paired or not self.has_mag else csv._scaled(mag["mag_time"], scale["time"])
                count = len(time) + (0 if mag_time is None else len(mag_time))
                if not count:
                    continue
                rows += count
                yield _block(self, csv._scaled(time, scale["time"]), csv._scaled(imu["acc"], scale["acc"]),
                             csv._scaled(imu["gyr"], scale["gyr"]),
                             csv._scaled(mag["mag"], scale["mag"]) if self.has_mag else None,
                             imu.get("temperature"), mag_time)
        if not rows:
            raise Fallback("no samples")      # the whole read says so
        self.meta.update(csv.table_meta(table, options, raw_units, time_note, skipped))
