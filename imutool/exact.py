"""Exact statistics of values seen a block at a time: the same result whatever the blocks (a recording
streamed, or held whole), in memory that does not grow with the number of values.

- :class:`StepCounts`: a multiset of time steps as distinct values and counts: its exact median (as
  np.median's), and the mean and standard deviation of a part of it, correctly rounded.
- :class:`ExactSum`: the exact sum of float64 values (each split into integer mantissa and exponent and
  summed per exponent in integers), hence the correctly rounded mean.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

#: distinct steps a StepCounts holds at most (16 bytes each); more is :class:`TooIrregular`
MAX_DISTINCT = 1 << 22


class TooIrregular(Exception):
    """More than MAX_DISTINCT distinct time steps."""


class StepCounts:
    """A multiset of float64 values as its sorted distinct ``values`` and their ``counts``."""

    def __init__(self):
        self.values, self.counts = np.empty(0), np.empty(0, np.int64)

    def add(self, steps: np.ndarray) -> None:
        if len(steps):
            self._merge(*np.unique(steps, return_counts=True))

    def merge(self, other: "StepCounts") -> None:
        """Add the values counted by ``other``."""
        if len(other.values):
            self._merge(other.values, other.counts)

    def _merge(self, values: np.ndarray, counts: np.ndarray) -> None:
        if len(self.values):
            merged, inverse = np.unique(np.concatenate([self.values, values]), return_inverse=True)
            counts = np.bincount(inverse, np.concatenate([self.counts, counts]).astype(np.float64),
                                 len(merged)).astype(np.int64)
            values = merged
        if len(values) > MAX_DISTINCT:
            raise TooIrregular(f"more than {MAX_DISTINCT} distinct time steps")
        self.values, self.counts = values, counts

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def median(self) -> float:
        """np.median of the values (NaN when empty)."""
        total = self.total
        if not total:
            return float("nan")
        ends = np.cumsum(self.counts)

        def at(k):     # the k-th smallest (from 0)
            return self.values[int(np.searchsorted(ends, k, side="right"))]
        k = total // 2
        return float((at(k - 1) + at(k)) / 2) if total % 2 == 0 else float(at(k))

    def std(self, keep: np.ndarray) -> float:
        """The population standard deviation of the values where ``keep`` (a mask of ``values``): the exact
        variance, rounded once, then its square root (0.0 for none)."""
        values, counts = self.values[keep], self.counts[keep]
        if not len(values):
            return 0.0
        scale = max(v.as_integer_ratio()[1] for v in values.tolist())     # the largest denominator, 2^k
        n = s1 = s2 = 0
        for value, count in zip(values.tolist(), counts.tolist()):
            p, q = value.as_integer_ratio()
            integer = p * (scale // q)          # value × scale, exactly
            n, s1, s2 = n + count, s1 + count * integer, s2 + count * integer * integer
        variance = Fraction(n * s2 - s1 * s1, n * n * scale * scale)
        return math.sqrt(float(variance))


class ExactSum:
    """The exact sum of float64 values (finite), added a block at a time."""

    _BITS = 26                      # each 53-bit mantissa summed as two halves: exact float64 bin sums …
    _CALL = 1 << 24                 # … for up to 2^26 values per bincount call
    _OFFSET = 1074 + 53             # exponents e - 53 ≥ -1126: total is held × 2^1126

    def __init__(self):
        self.total, self.count = 0, 0

    def add(self, values: np.ndarray) -> None:
        for start in range(0, len(values), self._CALL):
            self._add(values[start:start + self._CALL])
        self.count += len(values)

    def _add(self, values: np.ndarray) -> None:
        mantissa, exponent = np.frexp(values)
        integer = (mantissa * float(1 << 53)).astype(np.int64)          # values = integer × 2^(exponent - 53)
        high, low = integer >> self._BITS, integer & ((1 << self._BITS) - 1)
        bins = exponent - exponent.min() if len(exponent) else exponent
        base = int(exponent.min()) if len(exponent) else 0
        highs = np.bincount(bins, high.astype(np.float64))
        lows = np.bincount(bins, low.astype(np.float64))
        for k in np.flatnonzero((highs != 0) | (lows != 0)).tolist():
            part = (int(highs[k]) << self._BITS) + int(lows[k])
            self.total += part << (base + k - 53 + self._OFFSET)

    def mean(self) -> float:
        """The correctly rounded mean (NaN for no values)."""
        return float(Fraction(self.total, self.count << self._OFFSET)) if self.count else float("nan")
