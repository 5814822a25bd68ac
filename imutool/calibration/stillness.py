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
