"""How many threads one command's work may use: its own (decoding, reading ahead, formatting), or one
when the parallelism is across files instead (a Dask task, a process of a ``-j`` pool), where each file's
helper threads would only compete with the other files for the same cores.

The limit is a context variable: it holds for the thread that set it (a task on its worker), so that tasks
run side by side in one process each keep their own.
"""

from __future__ import annotations

import contextlib
import contextvars

_LIMIT = contextvars.ContextVar("imutool_threads", default=None)


def threads(wanted: int) -> int:
    """``wanted`` threads, or fewer when the caller limited them (:func:`limited`)."""
    limit = _LIMIT.get()
    return wanted if limit is None else max(1, min(wanted, limit))


@contextlib.contextmanager
def limited(count: int | None):
    """The work inside uses at most ``count`` threads (1: none besides this one; None: no limit)."""
    token = _LIMIT.set(count)
    try:
        yield
    finally:
        _LIMIT.reset(token)
