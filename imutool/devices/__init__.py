"""Live sources: a serial IMU (or any object with ``.read(n)``) as a stream of small Recording batches.

>>> for batch in stream("/dev/ttyUSB0", protocol="auto"):    # doctest: +SKIP
...     print(len(batch), batch.acc[-1:] if len(batch) else "")

Each batch is a :class:`~imutool.Recording` (possibly empty) about every ``interval`` seconds, in imutool
units (DESIGN §2): time s, acc m/s², gyr rad/s, mag µT. Time is the device's timestamp when it sends one,
else host receive time from ``time.monotonic()`` in seconds since the port opened.
"""

from __future__ import annotations

import collections
import datetime
import os
import time as _time

import numpy as np

from imutool.devices.base import Block, Parser, Sample, to_recording
from imutool.devices.serial_port import PortReader, list_ports, open_port, read_chunk
from imutool.devices.timecheck import TimeCheck
from imutool.errors import ImutoolError

__all__ = ["stream", "list_ports", "make_parser", "DeviceStream", "DeviceError", "Parser", "Sample", "Block"]

#: Host timestamps of the samples in one read are spread over at most this many seconds before it
#: (until the device's period is measured over PERIOD_WINDOW seconds of arrivals).
MAX_SPREAD = 0.25
PERIOD_WINDOW = 2.0
DETECT_LIMIT = 256 * 1024
DRAIN_LIMIT, DRAIN_SECONDS = 1 << 20, 0.5
#: The stream takes what its serial port brought at most this often (s), so that each read brings many
#: lines, not one. A port with a file descriptor is read meanwhile by a thread of its own (PortReader),
#: so nothing waits in the tty's small buffer (~20 KB on a pty: 24 ms of 10 kHz text); a port without one
#: is read every 4 ms (~3.5 KB of a 10 kHz text device).
READ_PACE, READ_PACE_UNBUFFERED = 0.02, 0.004


class DeviceError(ImutoolError):
    """The device stopped being a usable source; ``reason``: "device lost", "no data" or "undetectable"."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def make_parser(protocol: str, columns: dict | None = None, prefix: str | None = None, time_unit: str = "s",
                acc_unit: str = "m/s^2", gyr_unit: str = "rad/s", mag_unit: str | None = None) -> Parser:
    """The parser for ``protocol`` ("csv", "motioncal", "witmotion"); unit options apply to csv
    (and ``mag_unit`` to WitMotion's magnetometer counts)."""
    if protocol == "csv":
        from imutool.devices.text import TextParser
        return TextParser(columns, prefix, time_unit, acc_unit, gyr_unit, mag_unit or "uT")
    if protocol == "motioncal":
        from imutool.devices.motioncal import MotionCalParser
        return MotionCalParser()
    if protocol == "witmotion":
        from imutool.devices.witmotion import WitMotionParser
        return WitMotionParser(mag_unit or "mG")
    raise ImutoolError(f"unknown protocol {protocol!r} (choose auto, csv, motioncal or witmotion)")


def stream(port, baud: int = 115200, protocol: str = "auto", columns: dict | None = None,
           prefix: str | None = None, time_unit: str = "s", acc_unit: str = "m/s^2", gyr_unit: str = "rad/s",
           mag_unit: str | None = None, timeout: float = 5.0, interval: float = 0.1,
           detect_seconds: float = 3.0) -> "DeviceStream":
    """Open ``port`` and return a :class:`DeviceStream`. ``port``: a serial port, a regular file of captured
    bytes (replayed to its end), or any object with ``.read(n)``.

    Iterating yields a small Recording about every ``interval`` s. Raises :class:`DeviceError`
    (an ImutoolError) after yielding what was received, when the device is lost, when no valid sample
    came for ``timeout`` s, or when ``protocol="auto"`` finds nothing it knows in ``detect_seconds``.
    Closing the stream (or leaving its ``with`` block) closes the port (or file) that it opened.
    """
    options = dict(columns=columns, prefix=prefix, time_unit=time_unit, acc_unit=acc_unit,
                   gyr_unit=gyr_unit, mag_unit=mag_unit)
    if protocol != "auto":
        make_parser(protocol, **options)       # bad options fail before the port is opened
    if isinstance(port, str) and os.path.isfile(port):
        source, name, owned = open(port, "rb"), port, True        # a capture of a device's bytes: replay it
    elif isinstance(port, str):
        source, name, owned = open_port(port, baud), port, True
    else:
        source, name, owned = port, getattr(port, "name", "<stream>"), False
    return DeviceStream(source, name, baud, protocol, options, timeout, interval, detect_seconds, owned)


class DeviceStream:
    """An iterator of Recording batches from one source; ``stats()`` has the running counts."""

    def __init__(self, source, name, baud, protocol, options, timeout, interval, detect_seconds, owned):
        self.source, self.name, self.baud = source, name, baud
        self.protocol = None if protocol == "auto" else protocol
        self.protocol_reason = "chosen with --protocol" if self.protocol else None
        self._options, self._timeout, self._interval = options, timeout, interval
        self._detect_seconds, self._owned = detect_seconds, owned
        self.parser = make_parser(self.protocol, **options) if self.protocol else None
        self.started = datetime.datetime.now(datetime.timezone.utc)
        self._t0 = _time.monotonic()
        self.samples = self.mag_samples = self.bytes = 0
        self.time_source = None
        self._last_time = -float("inf")
        self._last_read = 0.0
        self._arrivals = collections.deque()   # (host time, samples so far) over the last PERIOD_WINDOW s
        self._skipped = collections.Counter()   # samples rejected by the stream itself (their timestamps)
        self._times = TimeCheck()                # device timestamps that continue the stream
        self._read_at = -float("inf")
        self._reader = PortReader.of(source)      # None: read the source in this thread
        self._stop = False
        self._chunks: list = []     # (host time, bytes) kept while detecting the protocol
        self._gen = self._run()

    # -- public -------------------------------------------------------------------------------
    def __iter__(self):
        return self

    def __next__(self):
        return next(self._gen)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def request_stop(self) -> None:
        """End the stream: the next batch holds everything already received, then iteration stops."""
        self._stop = True

    def close(self) -> None:
        """Stop iterating and close the port (only if this stream opened it)."""
        self._gen.close()
        if self._reader is not None:
            self._reader.stop()
        if self._owned:
            try:
                self.source.close()
            except Exception:   # noqa: BLE001 - a vanished device may fail to close; it is closed anyway
                pass

    def elapsed(self) -> float:
        """Seconds since the port was opened."""
        return _time.monotonic() - self._t0

    def rejected(self) -> dict:
        """Skipped input: reason -> count (banners, garbage bytes, checksum errors, bad lines …)."""
        counts = collections.Counter(self.parser.rejected if self.parser else {})
        counts.update(self._skipped)
        counts.update(self._times.rejected)
        return dict(counts)

    def meta(self) -> dict:
        """What the device really sent, for the recording's metadata."""
        return {"source": "serial", "port": self.name, "baud": self.baud, "protocol": self.protocol,
                "protocol_reason": self.protocol_reason,
                "raw_units": dict(self.parser.raw_units) if self.parser else {},
                "time_source": self.time_source, "started": self.started.isoformat(timespec="seconds")}

    def stats(self) -> dict:
        return {"protocol": self.protocol, "samples": self.samples, "mag_samples": self.mag_samples,
                "rejected": self.rejected(), "bytes": self.bytes, "elapsed": self.elapsed()}

    # -- the loop -------------------------------------------------------------------------------
    def _run(self):
        pending: list = []          # Blocks with their final times, not yet yielded
        next_yield = self._interval
        last_good = 0.0
        while True:
            try:
                self._pace()
                data = self._reader.read() if self._reader else read_chunk(self.source)
            except Exception as exc:   # noqa: BLE001 - SerialException, OSError: the device is gone
                if not _is_port_error(exc):
                    raise
                yield self._batch(pending + [self._flush()])
                raise DeviceError("device lost", f"{self.name}: device lost ({_reason(exc)})") from None
            now = self.elapsed()
            if not data and not hasattr(self.source, "in_waiting"):
                yield self._batch(pending + [self._flush()])   # the end of a file or BytesIO
                return
            new = self._receive(data, now)
            if len(new):
                pending.append(new)
                last_good = now
            if self._stop:
                yield self._batch(pending + self._drain())
                return
            if now - last_good > self._timeout:
                if self.parser is None and self._chunks:
                    self._give_up_detecting(now, force=True)
                yield self._batch(pending + [self._flush()])
                raise DeviceError("no data", self._silence_message())
            if now >= next_yield:
                yield self._batch(pending)
                pending = []
                next_yield = now + self._interval

    def _pace(self) -> None:
        """Wait until READ_PACE s have passed since the last read of a serial port."""
        if hasattr(self.source, "in_waiting"):
            pace = READ_PACE if self._reader is not None else READ_PACE_UNBUFFERED
            wait = self._read_at + pace - _time.monotonic()
            if wait > 0:
                _time.sleep(wait)
            self._read_at = _time.monotonic()

    def _receive(self, data: bytes, now: float) -> Block:
        """Parse ``data`` read at ``now``; while the protocol is unknown, keep it until detection decides."""
        self.bytes += len(data)
        if self.parser is not None:
            return self._timed(self.parser.feed_block(data), now) if data else Block.empty()
        if data:
            self._chunks.append((now, data))
            self._detect(self._chunks)
        if self.parser is None:
            if self._chunks:
                self._give_up_detecting(now)
            return Block.empty()
        new = [self._timed(self.parser.feed_block(chunk), when) for when, chunk in self._chunks]
        self._chunks = []
        return Block.concat(new)

    def _detect(self, chunks) -> None:
        from imutool.devices.detect import detect
        data = b"".join(chunk for _, chunk in chunks)
        protocol, why = detect(data)
        if protocol:
            self.protocol, self.protocol_reason = protocol, f"auto: {why}"
            self.parser = make_parser(protocol, **self._options)

    def _give_up_detecting(self, now: float, force: bool = False) -> None:
        from imutool.devices.detect import describe
        data = b"".join(chunk for _, chunk in self._chunks)
        if force or now - self._chunks[0][0] > self._detect_seconds or len(data) > DETECT_LIMIT:
            raise DeviceError("undetectable", f"{self.name}: cannot detect the protocol from "
                              f"{describe(data)}; choose one with --protocol")

    def _drain(self) -> list:
        """After a stop request: parse what the port already holds (up to DRAIN_LIMIT bytes or
        DRAIN_SECONDS, for a device that never pauses), then what the parser holds back."""
        out, total, end = [], 0, _time.monotonic() + DRAIN_SECONDS
        try:
            if self._reader is not None:       # its thread has already taken what the port held
                out.append(self._receive(self._reader.read(timeout=0), self.elapsed()))
            while self._reader is None and self.parser is not None and total < DRAIN_LIMIT \
                    and _time.monotonic() < end:
                waiting = getattr(self.source, "in_waiting", 0)
                if not waiting:
                    break
                data = self.source.read(waiting)
                total += len(data)
                out.append(self._receive(data, self.elapsed()))
        except Exception:   # noqa: BLE001 - the device vanished at the same moment: keep what we have
            pass
        return out + [self._flush()]

    def _flush(self) -> Block:
        """At the end: what the parser holds back, and the sample waiting for its next one's timestamp."""
        if self.parser is None:
            return Block.empty()
        held = self._timed(self.parser.flush_block(), self.elapsed())
        if self.time_source != "device":
            return held
        last = self._times.flush(self.parser.time_resolution)
        self._count(last)
        return Block.concat([held, last])

    def _timed(self, block: Block, now: float) -> Block:
        """The samples of ``block`` with their times (device or host); device times that do not continue
        the stream are dropped (:mod:`imutool.devices.timecheck`).

        Host time: the samples of one read end at the read time ``now`` and are spaced by the device's
        sample period measured over the last seconds (never before the previous sample), so a read that
        came late after a scheduling hiccup does not smear its samples over the hiccup.
        """
        n = len(block)
        if not n:
            return block
        if self.time_source is None:
            self.time_source = "host monotonic" if np.isnan(block.time[0]) else "device"
        if self.time_source == "device":
            missing = np.isnan(block.time)
            if missing.any():
                self._skipped["no timestamp"] += int(missing.sum())
                block = block.take(~missing)
            block = self._times.check(block, self.parser.time_resolution)
        else:
            step = self._host_step(now, n)
            block = block.with_time(now - step * np.arange(n - 1, -1, -1, dtype=float))
            self._last_time = now
        self._count(block)
        return block

    def _count(self, block: Block) -> None:
        self.samples += len(block)
        self.mag_samples += int(np.count_nonzero(~np.isnan(block.mag[:, 0])))

    def _host_step(self, now: float, n: int) -> float:
        """Spacing of the host timestamps of ``n`` samples read at ``now`` (s)."""
        arrivals = self._arrivals
        arrivals.append((now, self.samples + n))
        while len(arrivals) > 2 and arrivals[0][0] < now - PERIOD_WINDOW:
            arrivals.popleft()
        (t0, c0), (t1, c1) = arrivals[0], arrivals[-1]
        if c1 - c0 >= 10 and t1 > t0:
            step = (t1 - t0) / (c1 - c0)                 # the device's period, measured
        else:
            step = min(now - self._last_read, MAX_SPREAD) / n
        self._last_read = now
        if self._last_time > -float("inf"):
            step = min(step, (now - self._last_time) / n)   # stay after the previous sample
        return step

    def _batch(self, pending: list):
        return to_recording(Block.concat(pending), self.meta())

    def _silence_message(self) -> str:
        if not self.bytes:
            return f"{self.name}: no data for {self._timeout:g} s (is the device sending? right --baud?)"
        rejected = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected().items()))
        return (f"{self.name}: no valid samples for {self._timeout:g} s ({self.bytes} bytes received; "
                f"skipped: {rejected or 'none'}; wrong --baud or --protocol?)")


def _is_port_error(exc) -> bool:
    import serial
    return isinstance(exc, (serial.SerialException, OSError))


def _reason(exc) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]
