"""Resample a uniformly sampled recording to a lower rate, as a sensor sampling at that rate would see it.

- accelerometer and magnetometer: polyphase resampling (``scipy.signal.resample_poly``: a linear-phase
  Kaiser-window FIR low pass below the new Nyquist frequency, then decimation; zero delay). The signal is
  extended past both ends by point reflection about the end sample (2 x_0 − x_k, ``antireflect``), which
  keeps its value and slope there: zero padding would pull the first and last samples towards 0 (gravity's
  9.81 m/s² read as about half of it);
- gyroscope: the rotation is integrated at the original rate (q_k = q_{k−1} ⊗ exp(ω_k·dt), sample k
  covering (t_{k−1}, t_k]), interpolated (slerp) at the new times t'_j, and the new sample is the mean
  rate over the new interval: ω'_j = log(q(t'_{j−1})⁻¹ ⊗ q(t'_j)) / Δt' (ω'_0 = ω'_1). Integrating the
  resampled gyroscope the same way gives the original integrated rotation at every new time exactly —
  the averaging is also the gyroscope's anti-alias filter (a box of one new period).

Truth orientations are slerped to the new times (NaN where a neighbouring truth row is NaN).
New times: t'_j = t_0 + j / rate, j = 0 … while t'_j ≤ t_last.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError


def resample(recording, rate: float):
    """``recording`` (uniform IMU times, magnetometer at the same times or none) at ``rate`` Hz (lower)."""
    from scipy.signal import resample_poly

    from imutool.recording import Recording

    old = recording.rate
    if not 0 < rate <= old:
        raise ImutoolError(f"resample: the new rate must be in (0, {old:g}] Hz, got {rate!r}")
    if recording.has_mag and not recording.mag_shares_time:
        raise ImutoolError("resample: the magnetometer must share the IMU timestamps")
    ratio = Fraction(rate / old).limit_denominator(1000)
    time = new_times(recording.time, rate)
    count = len(time)

    def low_pass(values):
        return resample_poly(values, ratio.numerator, ratio.denominator, axis=0, padtype="antireflect")[:count]

    acc = low_pass(recording.acc)
    mag = low_pass(recording.mag) if recording.has_mag else None
    gyr = interval_rates(recording.time, integrate(recording.time, recording.gyr), time)
    meta = dict(recording.meta, resampled=f"{old:g} Hz -> {rate:g} Hz")
    return Recording(time, acc, gyr, mag, time.copy() if mag is not None else None, meta=meta)


def new_times(time, rate) -> np.ndarray:
    """t_0 + j / rate for j = 0 … while ≤ t_last (s)."""
    time = np.asarray(time, float)
    return time[0] + np.arange(int(np.floor((time[-1] - time[0]) * rate + 1e-9)) + 1) / rate


def integrate(time, gyr) -> np.ndarray:
    """(N, 4) body rotation since time[0]: q_0 = 1, q_k = q_{k−1} ⊗ exp(ω_k (t_k − t_{k−1})), by a
    parallel prefix product (log₂ N vectorised passes)."""
    steps = np.asarray(gyr, float) * np.diff(time, prepend=time[0])[:, None]
    prefix = rotations.from_scipy(_rotvec(steps))
    shift = 1
    while shift < len(prefix):
        prefix[shift:] = rotations.multiply(prefix[:-shift], prefix[shift:])
        shift *= 2
    return prefix / np.linalg.norm(prefix, axis=1, keepdims=True)


def interval_rates(time, quat, new_time) -> np.ndarray:
    """(M, 3) rad/s: the mean body rate over each new interval of the rotation ``quat`` (body→start)."""
    at = slerp(time, quat, new_time)
    delta = rotations.multiply(rotations.conjugate(at[:-1]), at[1:])
    rates = rotations.to_scipy(delta).as_rotvec() / np.diff(new_time)[:, None]
    return np.vstack([rates[:1], rates]) if len(rates) else np.zeros((len(new_time), 3))


def slerp(time, quat, new_time) -> np.ndarray:
    """Quaternions (w, x, y, z) slerped at ``new_time`` (inside ``time``); NaN between a row and a NaN row."""
    time, quat, new_time = (np.asarray(v, float) for v in (time, quat, new_time))
    k = np.clip(np.searchsorted(time, new_time, side="right") - 1, 0, len(time) - 2)
    u = np.clip((new_time - time[k]) / (time[k + 1] - time[k]), 0.0, 1.0)[:, None]
    a, b = quat[k], quat[k + 1]
    b = np.where(np.sum(a * b, axis=1, keepdims=True) < 0, -b, b)
    angle = np.arccos(np.clip(np.sum(a * b, axis=1, keepdims=True), -1.0, 1.0))
    small = angle < 1e-8
    sin = np.where(small, 1.0, np.sin(angle))
    wa = np.where(small, 1 - u, np.sin((1 - u) * angle) / sin)
    wb = np.where(small, u, np.sin(u * angle) / sin)
    out = wa * a + wb * b
    out = np.where(u == 0, a, out)            # on a sample: that sample, whatever its neighbour
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def resample_orientation(orientation, new_time):
    """The :class:`~imutool.Orientation` slerped at ``new_time`` (same frame)."""
    from imutool.orientation import Orientation

    return Orientation(np.asarray(new_time, float), slerp(orientation.time, orientation.quat, new_time),
                       orientation.frame, dict(orientation.meta))


def _rotvec(vectors):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(vectors)
