"""What every wire-protocol parser shares: the Sample it yields, rejection counts, line splitting."""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

#: Longest text line accepted (bytes); longer runs without a newline are garbage.
MAX_LINE = 4096


class Sample(NamedTuple):
    """One sample in imutool units: time s (None = no device timestamp), acc m/s², gyr rad/s, mag µT."""

    time: float | None
    acc: tuple
    gyr: tuple
    mag: tuple | None = None
    temperature: float | None = None


class Parser:
    """Incremental parser: ``feed(bytes) -> [Sample]``, ``flush() -> [Sample]`` at the end of the stream.

    Bad input is counted in ``rejected`` (reason -> count) and skipped, never raised.
    ``raw_units`` says what the device really sent (kept in the recording's metadata).
    """

    name = "?"

    def __init__(self):
        self.rejected: Counter = Counter()
        self.raw_units: dict = {}

    def feed(self, data: bytes) -> list[Sample]:  # pragma: no cover - interface
        raise NotImplementedError

    def flush(self) -> list[Sample]:
        """Samples held back waiting for more bytes, at the end of the stream."""
        return []

    def parse(self, source, size: int = 65536) -> list[Sample]:
        """All samples from an object with ``.read(n)`` (file of captured bytes, BytesIO) until it ends."""
        samples = []
        while chunk := source.read(size):
            samples += self.feed(chunk)
        return samples + self.flush()


class LineParser(Parser):
    """A parser of text lines: splits on CR/LF itself and hands each complete line to ``line()``."""

    def __init__(self):
        super().__init__()
        self._rest = b""

    def feed(self, data: bytes) -> list[Sample]:
        buffer = self._rest + data
        end = max(buffer.rfind(b"\n"), buffer.rfind(b"\r")) + 1
        self._rest = buffer[end:]
        if len(self._rest) > MAX_LINE:
            self.rejected["overlong line"] += 1
            self._rest = b""
        samples = []
        for raw in buffer[:end].splitlines():
            raw = raw.strip()
            if not raw:
                continue
            try:
                text = raw.decode("ascii")
            except UnicodeDecodeError:
                self.rejected["not text"] += 1
                continue
            sample = self.line(text)
            if sample is not None:
                samples.append(sample)
        return samples

    def flush(self) -> list[Sample]:
        if self._rest.strip():
            self.rejected["partial last line"] += 1
        self._rest = b""
        return []

    def line(self, text: str) -> Sample | None:  # pragma: no cover - interface
        raise NotImplementedError


def to_recording(timed: list, meta: dict):
    """A Recording from ``[(Sample, time s)]`` (mag and temperature where the samples have them)."""
    import numpy as np

    from imutool.recording import Recording

    n = len(timed)
    time = np.fromiter((t for _, t in timed), float, n)
    acc = np.array([s.acc for s, _ in timed], float).reshape(n, 3)
    gyr = np.array([s.gyr for s, _ in timed], float).reshape(n, 3)
    with_mag = [(t, s.mag) for s, t in timed if s.mag is not None]
    mag_time = np.array([t for t, _ in with_mag], float)
    mag = np.array([m for _, m in with_mag], float).reshape(len(with_mag), 3)
    temperature = None
    if any(s.temperature is not None for s, _ in timed):
        temperature = np.array([np.nan if s.temperature is None else s.temperature for s, _ in timed], float)
    return Recording(time, acc, gyr, mag, mag_time, temperature, meta)
