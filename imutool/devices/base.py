"""What every wire-protocol parser shares: the Sample and Block it yields, rejection counts, line splitting."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

#: Longest text line accepted (bytes); longer runs without a newline are garbage.
MAX_LINE = 4096


class Sample(NamedTuple):
    """One sample in imutool units: time s (None = no device timestamp), acc m/s², gyr rad/s, mag µT."""

    time: float | None
    acc: tuple
    gyr: tuple
    mag: tuple | None = None
    temperature: float | None = None


@dataclass(frozen=True)
class Block:
    """Samples as arrays, in imutool units: time (n,) s (NaN = no device timestamp), acc (n,3) m/s²,
    gyr (n,3) rad/s, mag (n,3) µT (NaN rows = none), temperature (n,) °C (NaN = none)."""

    time: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray
    temperature: np.ndarray

    def __len__(self) -> int:
        return len(self.time)

    def __iter__(self):
        return iter((self.time, self.acc, self.gyr, self.mag, self.temperature))

    @classmethod
    def empty(cls) -> "Block":
        return cls(np.empty(0), np.empty((0, 3)), np.empty((0, 3)), np.empty((0, 3)), np.empty(0))

    @classmethod
    def from_samples(cls, samples: list[Sample]) -> "Block":
        n, nan, nan3 = len(samples), np.nan, (np.nan,) * 3
        return cls(np.array([nan if s.time is None else s.time for s in samples], float).reshape(n),
                   np.array([s.acc for s in samples], float).reshape(n, 3),
                   np.array([s.gyr for s in samples], float).reshape(n, 3),
                   np.array([nan3 if s.mag is None else s.mag for s in samples], float).reshape(n, 3),
                   np.array([nan if s.temperature is None else s.temperature for s in samples], float).reshape(n))

    @classmethod
    def concat(cls, blocks: list["Block"]) -> "Block":
        blocks = [b for b in blocks if len(b)]
        if len(blocks) == 1:
            return blocks[0]
        return cls(*(np.concatenate(parts) for parts in zip(*blocks))) if blocks else cls.empty()

    def take(self, rows) -> "Block":
        """The samples at ``rows`` (an index array, slice or boolean mask)."""
        return Block(*(part[rows] for part in self))

    def with_time(self, time: np.ndarray) -> "Block":
        return Block(time, self.acc, self.gyr, self.mag, self.temperature)

    def samples(self) -> list[Sample]:
        """The same samples as :class:`Sample` tuples (None where a Block has NaN)."""
        def opt(value):
            return None if value != value else float(value)
        return [Sample(opt(t), tuple(a), tuple(g), None if np.isnan(m).all() else tuple(m), opt(c))
                for t, a, g, m, c in zip(self.time.tolist(), self.acc.tolist(), self.gyr.tolist(),
                                         self.mag.tolist(), self.temperature.tolist())]


class Parser:
    """Incremental parser: ``feed(bytes) -> [Sample]`` (or ``feed_block(bytes) -> Block``, the same samples
    as arrays), ``flush() -> [Sample]`` (``flush_block()``) at the end of the stream.

    Bad input is counted in ``rejected`` (reason -> count) and skipped, never raised.
    ``raw_units`` says what the device really sent (kept in the recording's metadata);
    ``time_resolution`` the step of its timestamps in s (None = unknown or no timestamps).
    """

    name = "?"
    time_resolution: float | None = None

    def __init__(self):
        self.rejected: Counter = Counter()
        self.raw_units: dict = {}

    def feed(self, data: bytes) -> list[Sample]:  # pragma: no cover - interface
        raise NotImplementedError

    def flush(self) -> list[Sample]:
        """Samples held back waiting for more bytes, at the end of the stream."""
        return []

    def feed_block(self, data: bytes) -> Block:
        return Block.from_samples(self.feed(data))

    def flush_block(self) -> Block:
        return Block.from_samples(self.flush())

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


def to_recording(block: Block, meta: dict):
    """A Recording from a Block whose ``time`` is final (mag and temperature where the samples have them)."""
    from imutool.recording import Recording

    with_mag = ~np.isnan(block.mag).all(axis=1)
    known = ~np.isnan(block.temperature)
    temperature = block.temperature if known.any() else None
    return Recording(block.time, block.acc, block.gyr, block.mag[with_mag], block.time[with_mag], temperature, meta)
