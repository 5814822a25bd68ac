"""Still segments of a recording and which face of the device is up.

A sample is still when, in a window of ``window`` seconds around it, every accelerometer axis and every
gyroscope axis varies by less than a threshold, and the mean rotation rate is close to the gyro bias.
Thresholds adapt to the sensor: a few times its noise floor (the quiet windows' spread), within fixed
limits so a shaking device never counts as still and a very quiet one is not held to an impossible bar.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FACES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
#: (lower, upper) limits of the stillness thresholds: accelerometer std m/s², gyroscope std rad/s.
ACC_LIMITS = (0.02, 0.3)
GYR_LIMITS = (0.004, 0.05)
#: A still device turns at most this fast (rad/s, ≈ 1.7 °/s) beyond the gyro bias.
MAX_RATE = 0.03


@dataclass
class Segment:
    """Samples ``start:stop`` (times ``t0``…``t1`` s) were still; means and stds of acc (m/s²) and gyr (rad/s)."""
    start: int
    stop: int
    t0: float
    t1: float
    acc_mean: np.ndarray
    acc_std: np.ndarray
    gyr_mean: np.ndarray
    gyr_std: np.ndarray

    @property
    def duration(self) -> float:
        return self.t1 - self.t0

    @property
    def samples(self) -> int:
        return self.stop - self.start


def _window_sum(values: np.ndarray, width: int) -> np.ndarray:
    """(N, k) sum over a centred window of ``width`` samples (shorter at the ends), and the window sizes."""
    n = len(values)
    half = width // 2
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    cumulative = np.vstack([np.zeros(values.shape[1]), np.cumsum(values, axis=0)])
    return cumulative[hi] - cumulative[lo], (hi - lo)[:, None]


def moving_std(values: np.ndarray, width: int) -> np.ndarray:
    """(N, k) standard deviation over a centred window of ``width`` samples (shorter at the ends)."""
    values = np.asarray(values, float)
    centred = values - values.mean(axis=0)
    s1, count = _window_sum(centred, width)
    s2, _ = _window_sum(centred ** 2, width)
    mean = s1 / count
    return np.sqrt(np.clip(s2 / count - mean ** 2, 0, None))


def moving_mean(values: np.ndarray, width: int) -> np.ndarray:
    """(N, k) mean over a centred window of ``width`` samples (shorter at the ends)."""
    total, count = _window_sum(np.asarray(values, float), width)
    return total / count


def _threshold(spread: np.ndarray, limits) -> float:
    floor = float(np.percentile(spread, 10))
    return float(np.clip(4.0 * floor, *limits))


def still_mask(time, acc, gyr=None, window: float = 0.25) -> np.ndarray:
    """Boolean (N,) mask of still samples (see the module docstring)."""
    time = np.asarray(time, float)
    rate = 1.0 / np.median(np.diff(time)) if len(time) > 1 else 1.0
    width = max(3, int(round(window * rate)))
    acc_spread = moving_std(acc, width).max(axis=1)
    still = acc_spread <= _threshold(acc_spread, ACC_LIMITS)
    if gyr is not None and np.all(np.isfinite(gyr)):
        gyr_spread = moving_std(gyr, width).max(axis=1)
        still &= gyr_spread <= _threshold(gyr_spread, GYR_LIMITS)
        if still.any():
            bias = np.median(np.asarray(gyr)[still], axis=0)
            still &= np.linalg.norm(moving_mean(gyr, width) - bias, axis=1) <= MAX_RATE
    return still


def still_segments(time, acc, gyr=None, min_duration: float = 1.0, window: float = 0.25) -> list[Segment]:
    """Still runs lasting at least ``min_duration`` s, with ``window``/2 trimmed at each end."""
    time = np.asarray(time, float)
    acc = np.asarray(acc, float)
    if len(time) < 3:
        return []
    mask = still_mask(time, acc, gyr, window)
    rate = 1.0 / np.median(np.diff(time))
    trim = int(round(window * rate / 2))
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    segments = []
    for start, stop in zip(edges[::2], edges[1::2]):
        start, stop = start + trim, stop - trim
        if stop - start < 3 or time[stop - 1] - time[start] < min_duration:
            continue
        a = acc[start:stop]
        g = np.asarray(gyr, float)[start:stop] if gyr is not None else np.full_like(a, np.nan)
        segments.append(Segment(int(start), int(stop), float(time[start]), float(time[stop - 1]),
                                a.mean(axis=0), a.std(axis=0), g.mean(axis=0), g.std(axis=0)))
    return segments


def face_of(vector) -> tuple[str, float]:
    """The face pointing up for a specific-force vector (m/s²) and its angle (degrees) from that axis."""
    vector = np.asarray(vector, float)
    axis = int(np.argmax(np.abs(vector)))
    sign = 1 if vector[axis] > 0 else -1
    cosine = abs(vector[axis]) / np.linalg.norm(vector)
    return f"{'+' if sign > 0 else '-'}{'XYZ'[axis]}", float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


# ----------------------------------------------------------------------------------- block by block

#: Geometric bins per threshold range of :class:`_Quantile` (relative resolution ≈ 4e-5).
_QUANTILE_BINS = 1 << 16
#: Linear bins of the gyro-bias median, rad/s: width and half range (the median rate of the quiet windows).
_BIAS_BIN, _BIAS_RANGE = 1e-5, 4.0


#: Recording files larger than this (bytes) are calibrated block by block (:func:`file_blocks`).
STREAM_FROM_BYTES = 256 << 20


def file_blocks(path, read_options, finite=("acc",)):
    """(a ``blocks()`` callable of (time, acc, gyr) blocks, the file's ``formats.stream`` Stream) for a
    large MCAP or CSV file, for :func:`still_segments_streamed` — or None when it is to be read whole: at
    most :data:`STREAM_FROM_BYTES`, or not streamed. The blocks raise ``formats.stream.Fallback`` at a
    NaN sample of the ``finite`` sensors (the whole read's check names it, counted over the file)."""
    import os

    from imutool.formats.stream import Fallback, open_stream

    if str(path) == "-" or not os.path.isfile(path) or os.path.getsize(path) <= STREAM_FROM_BYTES:
        return None
    try:
        stream = open_stream(path, read_options)
    except Fallback:
        return None

    def blocks():
        for block in stream:
            if not all(np.all(np.isfinite(getattr(block, name))) for name in finite):
                raise Fallback("NaN samples")
            yield block.time, np.asarray(block.acc, float), np.asarray(block.gyr, float)

    return blocks, stream


def held(work):
    """``work()`` over a file's blocks with the warnings of its passes raised once each when it is done
    (``formats.stream.streamed``), or None — its warnings dropped — when the file is to be read whole after
    all (``Fallback``, :class:`NotStreamed`): the whole read gives its own."""
    from imutool.formats.stream import Fallback, streamed

    out = []

    def run():
        try:
            out.append(work())
        except NotStreamed as exc:
            raise Fallback(str(exc)) from None

    return out[0] if streamed(run) else None


class NotStreamed(Exception):
    """The blocks cannot give :func:`still_segments`' result (a statistic outside the streamed ranges)."""


class _Quantile:
    """A percentile of values streamed in, resolved within ``limits`` / 4 … ``limits`` / 4 (bins of equal
    ratio; values outside only counted): enough for ``_threshold``, which clips 4 × the percentile."""

    def __init__(self, limits):
        self.low, self.high = limits[0] / 4.0, limits[1] / 4.0
        self.counts = np.zeros(_QUANTILE_BINS + 2, np.int64)      # [below, bins…, above]

    def add(self, values) -> None:
        position = np.log(np.maximum(values, 1e-300) / self.low) / np.log(self.high / self.low) * _QUANTILE_BINS
        self.counts += np.bincount(np.clip(np.floor(position), -1, _QUANTILE_BINS).astype(np.int64) + 1,
                                   minlength=len(self.counts))

    def threshold(self, limits) -> float:
        """``_threshold`` of every value added: 4 × its 10th percentile, within ``limits``."""
        total = int(self.counts.sum())
        rank = 0.1 * (total - 1)                                  # np.percentile's (linear) rank
        cumulative = np.cumsum(self.counts)
        values = []
        for k in (int(np.floor(rank)), int(np.ceil(rank))):
            b = int(np.searchsorted(cumulative, k, side="right"))
            if b == 0:
                values.append(self.low)
            elif b > _QUANTILE_BINS:
                values.append(self.high)
            else:
                values.append(self.low * (self.high / self.low) ** ((b - 0.5) / _QUANTILE_BINS))
        floor = values[0] + (rank - np.floor(rank)) * (values[1] - values[0])
        return float(np.clip(4.0 * floor, *limits))


def _windowed(blocks, half: int, *columns):
    """For each block of ``blocks`` (tuples of arrays, rows in recording order), the centred windowed
    sums of the named ``columns`` (indexes into the tuple, each (k, 3) or (k,)) — as ``_window_sum`` on
    the whole recording gives them, windows of 2·half + 1 rows crossing block boundaries — of the rows
    whose windows are complete so far: yields (first row number, the rows' block tuple, [(sum, sum of
    squares, window sizes) per column]). A block's last ``half`` rows come with the next block."""
    held, first, total = None, 0, 0       # held: the not yet emitted rows and the half rows before them
    for block in blocks:
        held = block if held is None else tuple(np.concatenate([h, b]) for h, b in zip(held, block))
        total += len(block[0])
        start = first - max(0, first - half) if first else 0     # rows of left context in ``held``
        ready = total - half                                      # rows up to this one are complete
        if ready > first:
            yield first, *_sums(held, columns, half, start, ready - first)
            keep = max(0, ready - half) - (first - start)
            held = tuple(h[keep:] for h in held)
            first = ready
    if held is not None and total > first:
        start = first - max(0, first - half) if first else 0
        yield first, *_sums(held, columns, half, start, total - first)


def _sums(held, columns, half, start, count):
    """The windowed sums of rows ``start … start + count`` of ``held`` (see :func:`_windowed`)."""
    n = len(held[0])
    rows = np.arange(start, start + count)
    lo = np.maximum(rows - half, 0)
    hi = np.minimum(rows + half + 1, n)
    out = []
    for c in columns:
        values = np.asarray(held[c], float).reshape(n, -1)
        centred = values - values[start]
        cumulative = np.vstack([np.zeros(values.shape[1]), np.cumsum(centred, axis=0)])
        squares = np.vstack([np.zeros(values.shape[1]), np.cumsum(centred ** 2, axis=0)])
        out.append((cumulative[hi] - cumulative[lo], squares[hi] - squares[lo], (hi - lo)[:, None],
                    values[start:start + count]))
    return tuple(h[start:start + count] for h in held), out


def _spread(sums) -> np.ndarray:
    s1, s2, count, _ = sums
    mean = s1 / count
    return np.sqrt(np.clip(s2 / count - mean ** 2, 0, None)).max(axis=1)


def _moving_mean(sums) -> np.ndarray:
    s1, _, count, values = sums
    return values[0] + s1 / count      # (the sums are of the values less the first row's)


def still_segments_streamed(blocks, min_duration: float = 1.0, window: float = 0.25) -> list[Segment]:
    """:func:`still_segments` of a recording given as ``blocks()``: a callable returning a fresh iterator
    of (time (k,) s, acc (k, 3) m/s², gyr (k, 3) rad/s or None) blocks, read four times (memory: a few
    blocks and the runs found). The same segments within the resolution of its two medians-by-histogram
    (the stillness thresholds to ≈ 4e-5 relative, the gyro bias to 1e-5 rad/s); ``time`` must be ascending.
    Raises :class:`NotStreamed` where it cannot give them (quiet windows turning at a median rate beyond
    ±4 rad/s)."""
    rate, has_gyr, count = _survey(blocks())
    if count < 3:
        return []
    if not has_gyr:
        blocks = (lambda given: lambda: ((time, acc) for time, acc, _ in given()))(blocks)
    width = max(3, int(round(window * rate)))
    half, trim = width // 2, int(round(window * rate / 2))
    acc_q, gyr_q = _Quantile(ACC_LIMITS), _Quantile(GYR_LIMITS)
    columns = (1, 2) if has_gyr else (1,)
    for _, _, sums in _windowed(blocks(), half, *columns):
        acc_q.add(_spread(sums[0]))
        if has_gyr:
            gyr_q.add(_spread(sums[1]))
    acc_limit = acc_q.threshold(ACC_LIMITS)
    gyr_limit = gyr_q.threshold(GYR_LIMITS) if has_gyr else None

    def candidates():
        for first, rows, sums in _windowed(blocks(), half, *columns):
            still = _spread(sums[0]) <= acc_limit
            if has_gyr:
                still &= _spread(sums[1]) <= gyr_limit
            yield first, rows, sums, still

    bias = _bias_median(candidates()) if has_gyr else None
    runs = _runs(candidates(), bias)
    return _moments(blocks(), runs, trim, min_duration, has_gyr)


def _survey(blocks):
    """(sample rate: 1 / the median of the blocks' median steps, Hz; whether every gyro sample is finite;
    the samples)."""
    medians, finite, count = [], True, 0
    for time, _, gyr in blocks:
        if len(time) > 1:
            medians.append(float(np.median(np.diff(time))))
        finite = finite and gyr is not None and bool(np.all(np.isfinite(gyr)))
        count += len(time)
    return (1.0 / float(np.median(medians)) if medians else 1.0), finite, count


def _bias_median(candidates) -> np.ndarray:
    """The per-axis median gyro rate (rad/s) of the candidate still rows, to :data:`_BIAS_BIN`."""
    bins = int(round(2 * _BIAS_RANGE / _BIAS_BIN))
    counts = np.zeros((3, bins + 2), np.int64)
    for _, rows, _, still in candidates:
        gyr = rows[2][still]
        position = np.clip(np.floor((gyr + _BIAS_RANGE) / _BIAS_BIN), -1, bins).astype(np.int64) + 1
        for axis in range(3):
            counts[axis] += np.bincount(position[:, axis], minlength=bins + 2)
    total = int(counts[0].sum())
    if not total:
        return np.zeros(3)
    median = np.zeros(3)
    for axis in range(3):
        cumulative = np.cumsum(counts[axis])
        ranks = [(total - 1) // 2, total // 2]                    # np.median: the middle one or two
        found = [int(np.searchsorted(cumulative, k, side="right")) for k in ranks]
        if min(found) == 0 or max(found) > bins:
            raise NotStreamed("gyro bias")
        median[axis] = np.mean([-_BIAS_RANGE + (b - 0.5) * _BIAS_BIN for b in found])
    return median


def _runs(candidates, bias) -> list[tuple[int, int]]:
    """(start, stop) row numbers of the runs of still rows (a run may cross blocks)."""
    runs, open_at, end = [], None, 0
    for first, _, sums, still in candidates:
        if bias is not None:
            still = still & (np.linalg.norm(_moving_mean(sums[1]) - bias, axis=1) <= MAX_RATE)
        edges = first + np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
        starts, stops = edges[::2].tolist(), edges[1::2].tolist()
        if open_at is not None:
            if starts and starts[0] == first:
                starts[0] = open_at
            else:
                runs.append((open_at, first))
            open_at = None
        end = first + len(still)
        if stops and stops[-1] == end:
            open_at = starts.pop()
            stops.pop()
        runs.extend(zip(starts, stops))
    if open_at is not None:
        runs.append((open_at, end))
    return runs


def _moments(blocks, runs, trim, min_duration, has_gyr) -> list[Segment]:
    """The segments of ``runs`` trimmed by ``trim`` rows at each end, at least 3 rows and ``min_duration``
    s long, with the means and standard deviations of their rows (Chan et al.'s pairwise merge of block
    moments)."""
    spans = [(start + trim, stop - trim) for start, stop in runs if stop - start - 2 * trim >= 3]
    found = {span: [None, None, None, None] for span in spans}     # t0, t1, acc moments, gyr moments
    first, k = 0, 0
    for time, acc, *gyr in blocks:
        gyr = gyr[0] if gyr else None
        last = first + len(time)
        while k < len(spans) and spans[k][1] <= first:
            k += 1
        j = k
        while j < len(spans) and spans[j][0] < last:
            start, stop = spans[j]
            a, b = max(start, first) - first, min(stop, last) - first
            entry = found[spans[j]]
            if start >= first:
                entry[0] = float(time[a])
            if stop <= last:
                entry[1] = float(time[b - 1])
            entry[2] = _merge(entry[2], acc[a:b])
            entry[3] = _merge(entry[3], gyr[a:b] if has_gyr else np.full((b - a, 3), np.nan))
            j += 1
        first = last
    segments = []
    for (start, stop), (t0, t1, acc_m, gyr_m) in zip(spans, found.values()):
        if t1 - t0 < min_duration:
            continue
        segments.append(Segment(start, stop, t0, t1, acc_m[1], np.sqrt(acc_m[2] / acc_m[0]),
                                gyr_m[1], np.sqrt(gyr_m[2] / gyr_m[0])))
    return segments


def _merge(moments, values):
    """(count, mean, sum of squared deviations) of the rows seen and ``values`` (k, 3)."""
    values = np.asarray(values, float)
    count, mean = len(values), values.mean(axis=0)
    m2 = ((values - mean) ** 2).sum(axis=0)
    if moments is None:
        return count, mean, m2
    n0, mean0, m20 = moments
    delta, total = mean - mean0, n0 + count
    return total, mean0 + delta * count / total, m20 + m2 + delta ** 2 * n0 * count / total
