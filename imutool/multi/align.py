"""Extrinsics between two IMUs on one body from their data: time offset and relative rotation.

Conventions: a sample that the other sensor stamped t was taken at reference time t + offset; its
vectors turn into the reference frame as v_ref = R · v_other.
"""

from __future__ import annotations

import numpy as np

from imutool.multi import _virtual

#: longest time offset searched, s
MAX_OFFSET = 0.25


def rate_norm(recording) -> np.ndarray:
    """(N,) |ω| rad/s: independent of the sensor's orientation on the body."""
    return np.sqrt(np.einsum("ij,ij->i", recording.gyr, recording.gyr))


def time_offset(pairs, max_offset: float = MAX_OFFSET) -> tuple[float, list]:
    """(offset s, peak correlation of each pair) of the other sensor against the reference, from
    ``pairs`` [(reference, other) Recordings of the same stretches of time, …]: the cross-correlation of
    |ω| on the reference's median time step, summed over the pairs whose own peak is above
    ``MIN_PEAK``; its peak refined to a fraction of a step by a parabola through the three correlations
    around it. A pair's correlation is normalised (1: identical shapes)."""
    steps = [np.median(np.diff(ref.time)) for ref, _ in pairs if len(ref) > 1]
    if not steps:
        return 0.0, [0.0] * len(pairs)
    step = float(np.median(steps))
    curves = [_correlation(ref, other, step, int(max_offset / step)) for ref, other in pairs]
    peaks = [float(curve.max()) if curve is not None else 0.0 for curve, _, _ in curves]
    good = [k for k, peak in enumerate(peaks) if peak >= MIN_PEAK]
    if not good:
        return 0.0, peaks
    total = sum(curves[k][1] for k in good)
    lags = curves[good[0]][2]
    k = int(np.argmax(total))
    shift = 0.0
    if 0 < k < len(total) - 1:
        left, mid, right = total[k - 1], total[k], total[k + 1]
        curve = left - 2 * mid + right
        if curve < 0:
            shift = 0.5 * (left - right) / curve
    return float((lags[k] + shift) * step), peaks


#: a pair whose |ω| correlation peaks below this does not count (a failing or still sensor)
MIN_PEAK = 0.8


def _correlation(reference, other, step: float, most: int):
    """(normalised correlation, unnormalised correlation, lags) at lags of up to ``most`` steps of
    ``step`` s (None, …: too short or no motion); corr[k] = Σ a(t + lags[k]·step) b(t)."""
    if len(reference) < 8 or len(other) < 8:
        return None, None, None
    start, stop = max(reference.time[0], other.time[0]), min(reference.time[-1], other.time[-1])
    grid = np.arange(start, stop, step)
    a = _interp(grid, reference.time, rate_norm(reference))
    b = _interp(grid, other.time, rate_norm(other))
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 8:
        return None, None, None
    a, b = np.where(ok, a - a[ok].mean(), 0.0), np.where(ok, b - b[ok].mean(), 0.0)
    scale = np.sqrt((a * a).sum() * (b * b).sum())
    if scale == 0 or len(grid) <= most:
        return None, None, None
    corr = np.empty(2 * most + 1)
    _virtual.correlate(a, b, corr)          # directly: 2·most + 1 lags are fewer than an FFT's work
    return corr / scale, corr, np.arange(-most, most + 1)


def relative_rotation(reference_gyr: np.ndarray, other_gyr: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(R 3×3, 1-σ angle °, fraction of the reference's variance explained) minimising
    Σ |ω_ref − R ω_other|² over rows without NaN (Wahba's problem, solved by the SVD of Kabsch/Markley).
    Each sensor's mean is removed first (constant biases).

    The uncertainty is the Cramér–Rao bound for isotropic residual noise σ²: the small-angle covariance
    P = σ² (Σ |v|² I − v vᵀ)⁻¹, v = R ω_other centred; reported as √(largest eigenvalue of P). It holds
    only when the motion, not the noise, makes up the vectors: the explained fraction 1 − Σ|a − R b|²/Σ|a|²
    (near 1 for real rotation, ≤ 0 for a still rig) says whether it does."""
    moments = np.empty((6, 6))        # every sum below from the second moments of [a, b] less their mean
    rows = _virtual.moments(np.ascontiguousarray(reference_gyr, float), np.ascontiguousarray(other_gyr, float),
                            moments)
    if rows < 3:
        return np.eye(3), float("inf"), 0.0
    aa, ab, bb = moments[:3, :3], moments[:3, 3:], moments[3:, 3:]
    u, _, vt = np.linalg.svd(ab)      # ab = Σ a bᵀ
    rotation = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    # Σ |a − R b|² = Σ|a|² + Σ|b|² − 2 tr(R abᵀ); v = R b: Σ v vᵀ = R bb Rᵀ, Σ |v|² = tr bb
    residual = max(float(np.trace(aa) + np.trace(bb) - 2 * np.trace(rotation @ ab.T)), 0.0)
    explained = 1.0 - residual / max(float(np.trace(aa)), 1e-300)
    information = np.trace(bb) * np.eye(3) - rotation @ bb @ rotation.T
    eigen = np.linalg.eigvalsh(information)
    if eigen.min() <= 0:
        return rotation, float("inf"), explained
    sigma2 = residual / (3 * max(rows - 3, 1))
    return rotation, float(np.degrees(np.sqrt(sigma2 / eigen.min()))), explained


def _interp(x, xp, fp) -> np.ndarray:
    """Linear interpolation, NaN outside [xp[0], xp[-1]]."""
    return np.interp(x, xp, fp, left=np.nan, right=np.nan)
