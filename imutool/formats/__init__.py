"""File formats: one module per format, chosen by content (the first bytes) or suffix.

Written and read: csv.py, mcap.py (imutool's own formats). Read only: rosbag.py (ROS 1 ``.bag``, ROS 2 bag
folders and ``.db3``, MCAP with ``ros1`` encoding), ulog.py (PX4 ``.ulg``), dataflash.py (ArduPilot ``.bin``).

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
#: the first bytes of each format read (besides CSV, which has none)
MAGICS = {"mcap": MCAP_MAGIC, "ros1": b"#ROSBAG", "ros2": b"SQLite format 3\x00",
          "ulog": b"ULog\x01\x12\x35", "dataflash": b"\xa3\x95"}
SUFFIXES = {".mcap": "mcap", ".csv": "csv", ".tsv": "csv", ".txt": "csv", ".bag": "ros1", ".db3": "ros2",
            ".ulg": "ulog", ".bin": "dataflash"}
READ = ".mcap, .csv, .bag (ROS 1), ROS 2 bag folders and .db3, .ulg (PX4), .bin (ArduPilot)"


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
    """'mcap' or 'csv', the format written to ``path`` (from its suffix; '-' is CSV); a suffix of a format
    only read (.bag, .ulg…) is an error. With ``content``, the format read (see :func:`read_format`)."""
    if content:
        return read_format(path, content)
    kind = SUFFIXES.get(os.path.splitext(str(path))[1].lower()) or ("csv" if str(path) == "-" else None)
    if kind in ("csv", "mcap"):
        return kind
    if kind:
        raise ImutoolError(f"{path}: imutool reads {os.path.splitext(str(path))[1]} files but writes only .csv "
                           f"and .mcap")
    raise ImutoolError(f"{path}: unknown file type (imutool writes .csv and .mcap, and reads {READ})")


def read_format(path, content: bytes) -> str:
    """The format of the file ``path`` that starts with ``content``: a known magic decides, else the suffix;
    text of unknown suffix (and '-') is CSV, binary content of no known format an error."""
    for kind, magic in MAGICS.items():
        if content.startswith(magic):
            return kind
    suffix = os.path.splitext(str(path))[1].lower()
    kind = SUFFIXES.get(suffix) or ("csv" if str(path) == "-" or content else None)
    if kind == "csv" and content and _binary(content):
        raise ImutoolError(f"{path}: binary content, not CSV text, and no format imutool reads (it reads {READ})")
    if kind:
        return kind
    raise ImutoolError(f"{path}: unknown file type (imutool reads {READ})")


def _binary(content: bytes) -> bool:
    """Whether ``content`` (a file's first bytes) is not text: a NUL byte, or more than 1 % control characters."""
    if b"\x00" in content:
        return True
    control = sum(byte < 9 or 13 < byte < 32 for byte in content)
    return control > len(content) // 100


def _module(kind: str):
    if kind == "mcap":
        from imutool.formats import mcap as module
    else:
        from imutool.formats import csv as module
    return module


def _reader(kind: str):
    """The function reading a file (path) of ``kind``: ``read(path, options) -> Recording``."""
    if kind in ("mcap", "ros1", "ros2"):
        from imutool.formats import rosbag
        return {"mcap": rosbag.read_mcap, "ros1": rosbag.read_ros1, "ros2": rosbag.read_ros2}[kind]
    if kind == "ulog":
        from imutool.formats import ulog
        return ulog.read
    if kind == "dataflash":
        from imutool.formats import dataflash
        return dataflash.read
    return _module(kind).read


def load(path, options: ReadOptions | None = None, **kwargs):
    """Read a recording into a :class:`~imutool.Recording`: .mcap or .csv ('-' for stdin, a named pipe), or
    a file or folder of the formats only read (ROS bags, PX4 ULog, ArduPilot DataFlash: docs/formats.md).

    Keyword arguments are :class:`ReadOptions` fields, e.g. ``load("x.csv", acc_unit="g")``.
    """
    options = options or ReadOptions(**kwargs)
    if _is_pipe(path):
        # a named pipe or a character device (``<(cat x.mcap)``, /dev/stdin) is opened once and its first
        # bytes are peeked, not read: what is read from a pipe is gone
        with open(path, "rb") as stream:
            head = stream.peek(64)[:64]
            if not head:
                raise ImutoolError(f"{path}: empty input")
            kind = read_format(path, head)
            if kind not in ("mcap", "csv"):
                raise ImutoolError(f"{path}: a {kind} file cannot be read from a pipe (give the file itself)")
            return _module(kind).read(stream, options)
    kind = _sniff(path)
    if kind == "csv":
        return _module(kind).read(path, options)
    return _reader(kind)(path, options)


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


def convert(source, dest, options: ReadOptions | None = None, format: str | None = None) -> None:
    """``load(source)`` written to ``dest`` by ``save``: into a CSV block by block (formats.stream, in
    constant memory) when the input can be streamed exactly, else whole."""
    kind = format or (format_of(dest) if str(dest) != "-" else "csv")
    if kind == "csv" and str(dest) != "-":      # a file: what was written before a Fallback is taken back
        from imutool.formats import csv
        from imutool.formats.stream import open_stream, streamed

        def work():
            stream = open_stream(source, options)
            csv.write_blocks(stream, dest, stream.has_mag, stream.temperature)
        if streamed(work):
            return
    save(load(source, options), dest, format=kind)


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
        head = sys.stdin.buffer.peek(64)[:64]
        kind = read_format("<stdin>", head) if head else "csv"
        if kind not in ("mcap", "csv"):
            raise ImutoolError(f"<stdin>: a {kind} file cannot be read from a pipe (give the file itself)")
        return kind
    if not os.path.exists(path):
        raise ImutoolError(f"{path}: no such file")
    if os.path.isdir(path):
        if os.path.exists(os.path.join(path, "metadata.yaml")):
            return "ros2"
        raise ImutoolError(f"{path}: is a directory, not a recording (a ROS 2 bag folder has a metadata.yaml)")
    with open(path, "rb") as stream:
        head = stream.read(4096)
    if not head:
        raise ImutoolError(f"{path}: empty file")
    return read_format(path, head)
