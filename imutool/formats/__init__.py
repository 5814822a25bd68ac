"""File formats: one module per format (csv.py, mcap.py), chosen by suffix or, for stdin, by content.

Each format module provides
- ``read(source, options: ReadOptions) -> Recording``
- ``write(recording, dest)`` (atomic: a failed write leaves no file behind)
- ``RecordingWriter(dest, meta=None)``: a streaming writer for live recording, a context manager with
  ``add_imu(time (k,), acc (k,3), gyr (k,3), mag=None (k,3; NaN rows = no mag at that time),
  temperature=None (k,) °C)``,
  ``add_mag(time (k,), mag (k,3))`` for magnetometer samples at their own times, and ``close()``.
  Samples arrive in time order; what was added before a crash is readable afterwards (MCAP: all but
  the last 64 KiB chunk).
- ``write_orientation(orientation, dest)``; the CSV module also has ``read_orientation(source)``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from imutool.errors import ImutoolError

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class ReadOptions:
    """How to read a recording. CSV: ``columns`` maps imutool names (time, ax…mz) to the file's header
    names; units are those the file is in (a unit the header states wins over an SI default). MCAP: the
    topics to read (None = the only/first suitable one)."""

    columns: dict = field(default_factory=dict)
    time_unit: str = "s"
    acc_unit: str = "m/s^2"
    gyr_unit: str = "rad/s"
    mag_unit: str = "uT"
    skip_bad_rows: bool = False
    imu_topic: str | None = None
    mag_topic: str | None = None
    rate: float | None = None        # CSV without a time column, or time in samples: the sample rate (Hz)
    no_header: bool = False          # CSV without header: ``columns`` name fields by position ("1", "2", …)
    require_time: bool = True        # False: a CSV without time and rate is read with sample numbers as time


def format_of(path, content: bytes = b"") -> str:
    """'mcap' or 'csv', from the suffix of ``path`` or, for '-' / unknown suffixes, the first bytes."""
    suffix = os.path.splitext(str(path))[1].lower()
    if suffix == ".mcap":
        return "mcap"
    if suffix in (".csv", ".tsv", ".txt"):
        return "csv"
    if content.startswith(MCAP_MAGIC):
        return "mcap"
    if str(path) == "-" or content:
        return "csv"
    raise ImutoolError(f"{path}: unknown file type (use .mcap or .csv)")


def _module(kind: str):
    if kind == "mcap":
        from imutool.formats import mcap as module
    else:
        from imutool.formats import csv as module
    return module


def load(path, options: ReadOptions | None = None, **kwargs):
    """Read a recording (.mcap or .csv, '-' for stdin, a named pipe) into a :class:`~imutool.Recording`.

    Keyword arguments are :class:`ReadOptions` fields, e.g. ``load("x.csv", acc_unit="g")``.
    """
    options = options or ReadOptions(**kwargs)
    if _is_pipe(path):
        # a named pipe or a character device (``<(cat x.mcap)``, /dev/stdin) is opened once and its first
        # bytes are peeked, not read: what is read from a pipe is gone
        with open(path, "rb") as stream:
            head = stream.peek(len(MCAP_MAGIC))[:len(MCAP_MAGIC)]
            if not head:
                raise ImutoolError(f"{path}: empty input")
            kind = "mcap" if head.startswith(MCAP_MAGIC) else format_of(path, head)
            return _module(kind).read(stream, options)
    return _module(_sniff(path)).read(path, options)


def _is_pipe(path) -> bool:
    """Whether ``path`` (not '-') is something other than a regular file or a directory that exists."""
    import stat
    if str(path) == "-":
        return False
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not stat.S_ISREG(mode) and not stat.S_ISDIR(mode)


def save(recording, path, **kwargs) -> None:
    """Write a recording to ``path`` (.mcap or .csv, '-' for stdout as CSV unless ``format="mcap"``)."""
    kind = kwargs.pop("format", None) or (format_of(path) if str(path) != "-" else "csv")
    _module(kind).write(recording, path, **kwargs)


def open_writer(path, meta: dict | None = None, format: str | None = None, temperature: bool = False):
    """A streaming :class:`RecordingWriter` for ``path`` (format from the suffix; '-' is CSV on stdout).

    ``temperature``: the samples come with a temperature (°C) to keep: a CSV gets its ``temperature``
    column; MCAP has no place for it (sensor_msgs/Imu has none) and does not keep it."""
    kind = format or (format_of(path) if str(path) != "-" else "csv")
    if kind == "csv":
        return _module(kind).RecordingWriter(path, meta=meta, temperature=temperature)
    return _module(kind).RecordingWriter(path, meta=meta)


def save_orientation(orientation, path, ready=None, **kwargs) -> None:
    """Write an orientation series: orientation CSV (DESIGN §4) or MCAP (/imu/data + /tf; ``recording=``
    the IMU samples it was fused from, for /imu/data's angular velocity and linear acceleration).

    ``ready``: while ``orientation`` is still being computed, an iterator of the number of its leading rows
    that are final (``fusion.Run``): CSV is written as the rows come, MCAP once they are all there."""
    kind = kwargs.pop("format", None) or (format_of(path) if str(path) != "-" else "csv")
    recording = kwargs.pop("recording", None)     # MCAP's /imu/data carries its acc and gyr (REP-145)
    if kind == "csv":
        _module(kind).write_orientation(orientation, path, ready=ready, **kwargs)
        return
    for _ in ready or ():
        pass
    _module(kind).write_orientation(orientation, path, recording=recording, **kwargs)


def load_orientation(path):
    """Read an orientation CSV (``time,qw,qx,qy,qz[,roll,pitch,yaw]``) into an :class:`~imutool.Orientation`."""
    return _module("csv").read_orientation(path)


def _sniff(path) -> str:
    path = str(path)
    if path == "-":
        import sys
        head = sys.stdin.buffer.peek(len(MCAP_MAGIC))[:len(MCAP_MAGIC)]
        return "mcap" if head.startswith(MCAP_MAGIC) else "csv"
    if not os.path.exists(path):
        raise ImutoolError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ImutoolError(f"{path}: is a directory, not a recording")
    with open(path, "rb") as stream:
        head = stream.read(len(MCAP_MAGIC))
    if not head:
        raise ImutoolError(f"{path}: empty file")
    return format_of(path, head) if not head.startswith(MCAP_MAGIC) else "mcap"
