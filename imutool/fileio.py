"""Output files that are never half-written, and '-' for stdin/stdout."""

import contextlib
import os
import sys
import tempfile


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
    """Open ``path`` for writing through a temporary file renamed into place on success.

    ``path == "-"`` writes to stdout (binary modes get a :class:`CountingWriter`). On an exception
    the temporary file is removed and the previous content of ``path`` (if any) is untouched.
    """
    if str(path) == "-":
        if "b" in mode:
            stream = CountingWriter(sys.stdout.buffer)
        else:
            stream = sys.stdout
        yield stream
        stream.flush()
        return
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        from imutool.errors import ImutoolError
        raise ImutoolError(f"{path}: cannot write, directory {directory} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".imutool-", suffix=".part", dir=directory)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a new file should get the usual mode
        with os.fdopen(fd, mode) as stream:
            yield stream
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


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
