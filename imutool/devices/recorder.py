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
    """
    if open_writer is None:
        from imutool.formats import open_writer
    writer = None
    reason = message = None
    stopping = False
    try:
        for batch in stream:
            if len(batch) and reason != "output closed":
                try:
                    writer = writer or open_writer(output, meta=stream.meta(),
                                                   temperature=batch.temperature is not None)
                    _write(writer, batch)
                except OSError as exc:
                    if exc.errno != errno.EPIPE and not isinstance(exc, BrokenPipeError):
                        raise
                    reason, message = "output closed", f"{output}: the reading end of the pipe closed"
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
            writer = open_writer(output, meta=stream.meta())
        if writer is not None:
            _close(writer)
    return RecordResult(reason, message, str(output), stream.protocol, stream.samples, stream.mag_samples,
                        stream.rejected(), stream.elapsed(), stream.bytes)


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


def _close(writer) -> None:
    try:
        writer.close()
    except BrokenPipeError:
        pass
