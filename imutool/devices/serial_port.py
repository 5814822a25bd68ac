"""Opening a serial port with errors a person can act on, and reading it in chunks (never readline)."""

from __future__ import annotations

import errno
import os

from imutool.errors import ImutoolError

#: Read timeout of an open port (s): how long one read may wait for the first byte.
READ_TIMEOUT = 0.05


def list_ports() -> list[tuple[str, str]]:
    """The serial ports of this machine as ``(device, description)``, e.g. ``("/dev/ttyUSB0", "CP2102")``."""
    from serial.tools import list_ports as tools
    return sorted((p.device, p.description or "") for p in tools.comports())


def open_port(port: str, baud: int = 115200, timeout: float = READ_TIMEOUT):
    """Open ``port`` (exclusively) at ``baud``; raises :class:`ImutoolError` naming the reason it failed."""
    import serial

    if port.startswith("/") and not os.path.exists(port):      # (COM3 and URL ports are pyserial's to judge)
        known = ", ".join(device for device, _ in list_ports()) or "none found"
        raise ImutoolError(f"{port}: no such serial port (ports on this machine: {known})")
    try:
        return serial.Serial(port, int(baud), timeout=timeout, exclusive=True)
    except ValueError as exc:
        raise ImutoolError(f"{port}: cannot use baud rate {baud} ({exc})") from None
    except (serial.SerialException, OSError) as exc:
        code = getattr(exc, "errno", None)
        if code in (errno.EACCES, errno.EPERM):
            raise ImutoolError(f"{port}: permission denied (on Linux add yourself to the 'dialout' group)") from None
        if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK):
            raise ImutoolError(f"{port}: port is busy (another program has it open)") from None
        if code == errno.ENOENT:
            raise ImutoolError(f"{port}: no such serial port") from None
        raise ImutoolError(f"{port}: cannot open serial port ({exc})") from None


def read_chunk(source, size: int = 65536, limit: int = 1 << 20) -> bytes:
    """The bytes available now from ``source`` (waits up to the port timeout for the first one).

    Serial ports: ``read(in_waiting)`` until nothing more is waiting (a tty hands over at most 4 KiB per
    read) or ``limit`` bytes, one system call per piece instead of pyserial's byte-per-call ``readline``.
    Other objects with ``.read(n)`` (files, BytesIO): ``read(size)``; ``b""`` means end.
    """
    waiting = getattr(source, "in_waiting", None)
    if waiting is None:
        return source.read(size)
    pieces = [source.read(waiting or 1)]
    total = len(pieces[0])
    while total < limit and (waiting := source.in_waiting):
        pieces.append(source.read(waiting))
        total += len(pieces[-1])
    return b"".join(pieces)


class PortReader:
    """A serial port read by a C thread without the GIL (``_portreader``), as fast as bytes arrive."""

    def __init__(self, fd: int):
        from imutool.devices._portreader import Reader
        self._reader = Reader(fd)

    @classmethod
    def of(cls, source) -> "PortReader | None":
        """A reader for ``source`` when it is a serial port with a file descriptor, else None."""
        if not hasattr(source, "in_waiting"):
            return None
        try:
            fd = source.fileno()
        except Exception:   # noqa: BLE001 - URL ports (loop://, socket://) have none: read them directly
            return None
        return cls(fd) if isinstance(fd, int) and fd >= 0 else None

    def read(self, timeout: float = READ_TIMEOUT) -> bytes:
        """Everything received so far, waiting up to ``timeout`` s for a first byte (b"": nothing came).
        Raises OSError once the port failed and everything before the failure was read."""
        return self._reader.take(timeout)

    def stop(self) -> None:
        self._reader.stop()
