"""The record loop: device stream → streaming file writer, until something ends it (library side, no printing)."""

from __future__ import annotations

import errno
from dataclasses import asdict, dataclass, field

from imutool.devices import DeviceError

#: Ends that are a person's (or --duration's) choice, or the end of a replayed capture: exit code 0.
CLEAN_STOPS = ("duration", "interrupted", "terminated", "output closed", "end of input")


@dataclass
class RecordResult:
    """How a recording ended: ``reason`` (a short code), ``message`` (one line for people) and the counts."""

    reason: str
    message: str
    output: str
    protocol: str | None
    samples: int = 0
    mag_samples: int = 0
    rejected: dict = field(default_factory=dict)
    duration: float = 0.0          # s of host time from opening the port to the end
    bytes: int = 0

    @property
    def clean(self) -> bool:
        """True when a person or ``--duration`` ended the recording (exit 0), False when the device failed."""
        return self.reason in CLEAN_STOPS

    def as_dict(self) -> dict:
        return dict(asdict(self), rejected_total=sum(self.rejected.values()), clean=self.clean)


def record(stream, output, duration: float | None = None, stop=None, on_batch=None,
           open_writer=None) -> RecordResult:
    """Write every sample of ``stream`` (a :class:`~imutool.devices.DeviceStream`) to ``output``.

    Ends when ``duration`` s have passed, when ``stop()`` returns a reason (e.g. "interrupted" from a
    signal handler), when ``output`` is a closed pipe, or when the device fails (lost, silent,
    undetectable). Whatever was received before the end is written and the file is finished.
    The output is created with the first samples (so a device that never sends leaves no empty file),
    or at a clean end without samples. ``on_batch(batch, stream)`` is called after each batch.
    The writer runs in a thread of its own (:class:`BackgroundWriter`): reading the port never waits
    for a chunk to be compressed or a disk to catch up.
    """
    if open_writer is None:
        from imutool.formats import open_writer
    writer = None
    reason = message = None
    stopping = False
    try:
        for batch in stream:
            if len(batch) and reason != "output closed":
                writer = writer or BackgroundWriter(open_writer(output, meta=stream.meta(),
                                                                temperature=batch.temperature is not None))
                writer.put(batch)
                if writer.error is not None:
                    reason, message = _write_failed(writer.error, output)
                    break
            if on_batch is not None:
                on_batch(batch, stream)
            if not stopping:
                why = stop() if stop is not None else None
                if why is None and duration is not None and stream.elapsed() >= duration:
                    why = "duration"
                if why is not None:
                    reason, message = why, _STOP_MESSAGES.get(why, why)
                    stopping = True
                    stream.request_stop()
        if reason is None:      # the source ended by itself: a file of captured bytes was replayed
            reason, message = "end of input", "the input ended"
    except DeviceError as exc:
        reason, message = exc.reason, str(exc)
    finally:
        stream.close()
        if writer is None and reason in CLEAN_STOPS and reason != "output closed":
            writer = BackgroundWriter(open_writer(output, meta=stream.meta()))
        if writer is not None:
            error = writer.close()
            if error is not None and reason != "output closed":
                reason, message = _write_failed(error, output)
    return RecordResult(reason, message, str(output), stream.protocol, stream.samples, stream.mag_samples,
                        stream.rejected(), stream.elapsed(), stream.bytes)


class BackgroundWriter:
    """A streaming file writer fed from a queue by its own thread; ``error`` is the exception that stopped it."""

    def __init__(self, writer):
        import queue
        import threading

        self.writer, self.error = writer, None
        self._queue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="imutool-writer", daemon=True)
        self._thread.start()

    def put(self, batch) -> None:
        """Queue a Recording batch to be written (returns at once)."""
        self._queue.put(batch)

    def close(self):
        """Write what is queued, finish the file; returns the exception that stopped writing (or None)."""
        self._queue.put(None)
        self._thread.join()
        try:
            self.writer.close()
        except BrokenPipeError:
            pass
        except OSError as exc:
            self.error = self.error or exc
        return self.error

    def _run(self) -> None:
        while (batch := self._queue.get()) is not None:
            if self.error is None:
                try:
                    _write(self.writer, batch)
                except Exception as exc:   # noqa: BLE001 - handed to the reading thread, which decides
                    self.error = exc


def _write_failed(exc, output) -> tuple[str, str]:
    """The end of a recording whose writer failed: a closed pipe is a clean end, anything else is raised."""
    if isinstance(exc, OSError) and (exc.errno == errno.EPIPE or isinstance(exc, BrokenPipeError)):
        return "output closed", f"{output}: the reading end of the pipe closed"
    raise exc


_STOP_MESSAGES = {
    "duration": "the requested duration was reached",
    "interrupted": "interrupted (Ctrl-C)",
    "terminated": "terminated (SIGTERM)",
}


def _write(writer, batch) -> None:
    """One batch to the writer: mag on the row of the IMU sample with the same time, else on its own."""
    import numpy as np

    if not batch.has_mag:
        writer.add_imu(batch.time, batch.acc, batch.gyr, temperature=batch.temperature)
        return
    index = np.arange(len(batch.mag_time))
    repeat = np.r_[False, batch.mag_time[1:] == batch.mag_time[:-1]]
    nth = index - np.maximum.accumulate(np.where(repeat, 0, index))   # k-th sample with an equal time
    rows = np.minimum(np.searchsorted(batch.time, batch.mag_time) + nth, len(batch.time) - 1)
    on_row = batch.time[rows] == batch.mag_time
    mag = np.full_like(batch.acc, np.nan)
    mag[rows[on_row]] = batch.mag[on_row]
    writer.add_imu(batch.time, batch.acc, batch.gyr, mag, temperature=batch.temperature)
    if not on_row.all():
        writer.add_mag(batch.mag_time[~on_row], batch.mag[~on_row])
