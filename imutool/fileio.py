"""Output files that are never half-written, and '-' for stdin/stdout."""

import contextlib
import os
import stat
import sys
import tempfile

from imutool.errors import ImutoolError


class CountingWriter:
    """A write-only binary stream with ``tell()``, for writers (mcap) that need it on a pipe."""

    def __init__(self, raw):
        self._raw = raw
        self._count = 0

    def write(self, data) -> int:
        self._raw.write(data)
        self._count += len(data)
        return len(data)

    def tell(self) -> int:
        return self._count

    def flush(self) -> None:
        self._raw.flush()

    def seekable(self) -> bool:
        return False

    def writable(self) -> bool:
        return True


@contextlib.contextmanager
def atomic_output(path, mode: str = "wb"):
    """Open ``path`` for writing so that a failed write never leaves a half-written file.

    - a regular file (or a new path) is written to a temporary file beside it and renamed into place on
      success (keeping an existing file's permission bits); on an exception the temporary file is removed
      and the previous content is untouched;
    - a symlink is followed and its target replaced the same way (the link stays a link);
    - a character or block device, FIFO or ``/proc/self/fd`` pipe is written through, in place (renaming
      onto ``/dev/null`` would replace the device with a regular file);
    - ``"-"`` writes to stdout (binary modes get a :class:`CountingWriter`).

    An OSError while writing (disk full, I/O error) becomes an :class:`ImutoolError` naming ``path``.
    """
    if str(path) == "-":
        stream = CountingWriter(sys.stdout.buffer) if "b" in mode else sys.stdout
        yield stream
        stream.flush()
        return
    path = os.fspath(path)
    target, through = _output_target(path)
    try:
        if through:
            with open(target, mode) as stream:
                yield stream
        else:
            with _replacing(target, mode) as stream:
                yield stream
    except BrokenPipeError:
        raise
    except OSError as exc:
        if exc.filename is not None:       # an input file's error, or one already naming its file
            raise
        raise _write_error(path, exc) from None


def _output_target(path: str) -> tuple[str, bool]:
    """The file to write for output ``path`` and whether to write through it (not a regular file)."""
    try:
        info = os.stat(path)              # follows symlinks
    except FileNotFoundError:
        info = None
    except OSError as exc:
        raise _write_error(path, exc) from None
    if info is not None and stat.S_ISDIR(info.st_mode):
        raise ImutoolError(f"{path}: cannot write, it is a directory")
    if info is not None and not stat.S_ISREG(info.st_mode):
        return path, True                 # device, FIFO, socket, /dev/stdout on a pipe: the kernel decides
    target = os.path.realpath(path)       # a symlink (or a chain, or /dev/stdout on a file) → its target
    directory = os.path.dirname(target)
    if not os.path.isdir(directory):
        raise ImutoolError(f"{path}: cannot write, directory {directory} does not exist")
    if info is not None and _is_open_fd_link(path):
        return path, True                 # /dev/stdout, /dev/fd/N on a file: the caller's redirection
    return target, False


def _is_open_fd_link(path: str) -> bool:
    """True for paths that resolve through /proc/*/fd (an already open descriptor, e.g. /dev/stdout)."""
    seen = 0
    while os.path.islink(path) and seen < 40:
        if os.path.abspath(path).startswith(("/proc/", "/dev/fd/")):
            return True
        path = os.path.join(os.path.dirname(os.path.abspath(path)), os.readlink(path))
        seen += 1
    return os.path.abspath(path).startswith(("/proc/", "/dev/fd/"))


@contextlib.contextmanager
def _replacing(target: str, mode: str):
    """A temporary file beside ``target``, renamed onto it when the block ends without an exception."""
    directory = os.path.dirname(target)
    try:
        keep = os.stat(target).st_mode & 0o7777
    except FileNotFoundError:
        keep = 0o666 & ~_umask()          # mkstemp makes 0600; a new file gets the usual mode
    try:
        fd, tmp = tempfile.mkstemp(prefix=".imutool-", suffix=".part", dir=directory)
    except OSError as exc:
        raise ImutoolError(f"{target}: cannot write ({exc.strerror or exc})") from None
    try:
        os.chmod(tmp, keep)
        with os.fdopen(fd, mode) as stream:
            yield stream
        try:
            os.replace(tmp, target)
        except OSError as exc:
            raise _write_error(target, exc) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _write_error(path: str, exc: OSError) -> ImutoolError:
    return ImutoolError(f"{path}: cannot write ({exc.strerror or exc})")


class InPlaceWriter:
    """A binary file written in place (streaming recorders: a killed process leaves what it wrote), whose
    write errors (disk full, I/O error) are :class:`ImutoolError` naming the file."""

    def __init__(self, path):
        self.path = os.fspath(path)
        try:
            self._raw = open(self.path, "wb")
        except OSError as exc:
            raise _write_error(self.path, exc) from None

    def _guarded(self, call, *args):
        try:
            return call(*args)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise _write_error(self.path, exc) from None

    def write(self, data) -> int:
        return self._guarded(self._raw.write, data)

    def flush(self) -> None:
        self._guarded(self._raw.flush)

    def close(self) -> None:
        self._guarded(self._raw.close)

    def tell(self) -> int:
        return self._raw.tell()

    def seekable(self) -> bool:
        return False

    def writable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self._raw.fileno()

    @property
    def closed(self) -> bool:
        return self._raw.closed


def open_input(path, mode: str = "rb"):
    """Open ``path`` for reading; ``"-"`` is stdin, and an open stream is itself (neither closed by the
    caller's ``with``)."""
    if hasattr(path, "read"):
        return contextlib.nullcontext(path)
    if str(path) == "-":
        raw = sys.stdin.buffer if "b" in mode else sys.stdin
        return contextlib.nullcontext(raw)
    return open(path, mode)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
