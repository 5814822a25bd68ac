"""Device timestamps that continue the stream, or are rejected: what line noise in a timestamp digit looks like.

A sample's device time ``t`` is judged against ``L``, the last kept time, the stream's period ``P`` (the
median of the last 64 steps between kept samples, known after 8 of them) and ``n``, the next sample's time:

- ``t < L``: "time went backwards"; ``t == L``: "repeated timestamp", unless the timestamps are coarse
  (their resolution is at least half the median step, e.g. a ``millis()`` clock at 1 kHz, which repeats by
  nature; a repeat before any step is known is kept);
- ``L < t <= L + JUMP·P``: kept, unless ``L < n < t`` and ``n`` is nearer ``L + P`` than ``t`` is ("time out
  of order": a digit flipped upwards; with P unknown ``t`` is kept and ``n`` goes as "time went backwards");
- ``t > L + JUMP·P``: "time jump", unless the stream goes on from ``t`` (``t < n <= t + JUMP·P``): a
  device that paused, or lines lost in between, are kept.

So every sample waits for the next one; at the end of the stream the last one is judged without it.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from imutool.devices.base import Block

JUMP = 3.0
STEPS, MIN_STEPS = 64, 8


class TimeCheck:
    """Keeps the samples of a stream whose device times continue it; ``rejected`` counts the others."""

    def __init__(self):
        self.rejected: collections.Counter = collections.Counter()
        self.last = -math.inf
        self._steps: collections.deque = collections.deque(maxlen=STEPS)
        self._held = Block.empty()

    def period(self) -> float:
        """The stream's sample period in s (inf until MIN_STEPS steps were kept)."""
        return _median(self._steps) if len(self._steps) >= MIN_STEPS else math.inf

    def _coarse(self, resolution: float | None) -> bool:
        """Timestamps too coarse to tell consecutive samples apart (also before any step is known)."""
        if not self._steps:
            return True
        return resolution is not None and resolution >= _median(self._steps) / 2

    def check(self, block: Block, resolution: float | None = None) -> Block:
        """The samples of ``block`` (after the one held from the last call) that continue the stream; the
        last one is held until the next call (or :meth:`flush`). ``resolution``: the timestamps' step, s."""
        block = Block.concat([self._held, block])
        if not len(block):
            return block
        self._held = block.take(slice(len(block) - 1, None))
        t = block.time
        steps = np.diff(t, prepend=self.last)
        if (steps > 0).all() and (steps[:-1] <= JUMP * self.period()).all():     # the common case, at once
            keep = np.arange(len(t) - 1)
            self._steps.extend(steps[1 if self.last == -math.inf else 0:-1].tolist())
            if len(keep):
                self.last = float(t[keep[-1]])
        else:
            keep = self._one_by_one(t.tolist(), resolution)
        return block.take(keep)

    def flush(self, resolution: float | None = None) -> Block:
        """The held sample, judged without a next one, at the end of the stream."""
        held, self._held = self._held, Block.empty()
        if not len(held):
            return held
        t = float(held.time[0])
        why = _verdict(t, self.last, None, self.period(), self._coarse(resolution))
        if why is None:
            self.last = t
            return held
        self.rejected[why] += 1
        return Block.empty()

    def _one_by_one(self, times: list, resolution: float | None) -> np.ndarray:
        keep = []
        for i in range(len(times) - 1):
            why = _verdict(times[i], self.last, times[i + 1], self.period(), self._coarse(resolution))
            if why is not None:
                self.rejected[why] += 1
                continue
            if times[i] > self.last > -math.inf:
                self._steps.append(times[i] - self.last)
            self.last = times[i]
            keep.append(i)
        return np.array(keep, dtype=np.intp)


def _median(values) -> float:
    ordered = sorted(values)
    return ordered[len(ordered) // 2]


def _verdict(t: float, last: float, following: float | None, period: float, coarse: bool) -> str | None:
    """Why ``t`` is rejected after the kept time ``last`` with ``following`` next (None: kept)."""
    jump = JUMP * period
    if t < last:
        return "time went backwards"
    if t == last and not coarse:
        return "repeated timestamp"
    if t - last <= jump:
        if following is not None and last < following < t and abs(following - last - period) < t - last - period:
            return "time out of order"
        return None
    if following is not None and t < following <= t + jump:
        return None
    return "time jump"
