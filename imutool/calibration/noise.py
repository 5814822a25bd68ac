"""Sensor noise from a long still recording: overlapping Allan deviation and the IEEE 952 parameters.

Allan deviation (NIST SP 1065 eq. 11) of a rate y sampled every τ₀, at τ = m τ₀: with the cumulative sum
x_k = Σ_{i<k} (y_i − ȳ) (x₀ = 0),

    σ²(τ) = Σ_{k=0}^{n−2m−1} (x_{k+2m} − 2 x_{k+m} + x_k)² / (2 m² (n − 2m)),   n = N + 1,

one pass over x per τ (the sums are in the C extension ``_allan``), for log-spaced m. Confidence: the 68 %
interval from χ² with the equivalent degrees of freedom of SP 1065 Table 5 (the smaller of the white-noise
and random-walk values, so the interval is never too narrow).

Parameters (IEEE Std 952 Annex C), per axis, from the whole curve: the model

    σ²(τ) = N²/τ + C + K² τ/3

(white noise, a flat bias-instability term, rate random walk) fitted by weighted least squares over every τ,
the weight of each point its variance 2σ⁴/dof with σ² from the model (iterated, :data:`REWEIGHTS` times; the
first round uses the measured σ², which favours the points that came out low), with N², C, K² ≥ 0 (NNLS):

- white-noise density N (unit/√Hz) and random walk K (unit/s/√Hz): the fitted coefficients. Reading the −½
  and +½ slopes as lines (at τ = 1 s and 3 s) uses only the part of the curve where one term dominates; with a
  crossover τ_c near 30 s a 2 h recording leaves the +½ part a few noisy points, while the full model
  also uses the crossover region, where both terms are known to add.
- bias instability B (unit): the minimum of the curve / 0.664 (√(2 ln 2 / π)).

The random walk "shows" when its term carries ≥ 90 % of the model variance at two τ or more; otherwise K is
the upper bound from the longest τ and the verdict says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imutool.calibration import stillness
from imutool.calibration.model import NOISE_KEYS, NoiseCalibration
from imutool.calibration.quality import FAIR, POOR, Verdict, check_samples
from imutool.errors import ImutoolError

PER_DECADE = 10            # averaging times per decade
MAX_TAU_FRACTION = 0.1     # largest τ: a tenth of the recording (≥ 5 independent pairs of averages)
DOMINANT = 0.9             # share of the variance that makes a part of the curve "one slope"
MIN_DURATION = 60.0        # s: shorter recordings show hardly more than the white noise
MAX_MOVING = 0.02          # share of samples that may look like motion
BIAS_INSTABILITY_FACTOR = 0.664
REWEIGHTS = 3              # rounds of the weighted fit with the weights from the model's σ²


@dataclass
class AllanDeviation:
    """σ (K, 3) at ``tau`` (K,) s, with the 68 % interval ``low``/``high`` (K, 3), the ``terms`` (K,) summed and
    the equivalent degrees of freedom ``dof`` (K,)."""
    tau: np.ndarray
    adev: np.ndarray
    low: np.ndarray
    high: np.ndarray
    terms: np.ndarray
    dof: np.ndarray


@dataclass
class NoiseFit:
    calibration: NoiseCalibration
    verdict: Verdict
    allan: dict            # sensor name → AllanDeviation


def averaging_factors(samples: int, per_decade: int = PER_DECADE, max_fraction: float = MAX_TAU_FRACTION):
    """Distinct log-spaced m from 1 to ``max_fraction`` × ``samples`` (int64)."""
    top = max(1.0, max_fraction * samples)
    count = int(np.ceil(np.log10(top) * per_decade)) + 1
    return np.unique(np.round(np.logspace(0, np.log10(top), count)).astype(np.int64))


def allan_deviation(values, rate: float, factors=None) -> AllanDeviation:
    """Overlapping Allan deviation of each column of ``values`` (N,) or (N, k), sampled at ``rate`` Hz.

    ``factors``: the m (τ = m / rate) to evaluate; default :func:`averaging_factors`.
    """
    from scipy.special import gammaincinv

    from imutool.calibration import _allan

    values = np.asarray(values, float)
    columns = values.reshape(len(values), -1)
    n = len(columns) + 1
    factors = averaging_factors(len(columns)) if factors is None else np.asarray(factors, np.int64)
    factors = factors[(factors >= 1) & (2 * factors < n)]
    if not len(factors):
        raise ImutoolError(f"Allan deviation: {len(columns)} samples are too few")
    terms = n - 2 * factors
    variance = np.empty((len(factors), columns.shape[1]))
    sums = np.empty(len(factors))
    for axis in range(columns.shape[1]):
        integrated = np.concatenate([[0.0], np.cumsum(columns[:, axis] - columns[:, axis].mean())])
        _allan.sums(integrated, factors, sums)
        variance[:, axis] = sums / (2.0 * factors.astype(float) ** 2 * terms)
    adev = np.sqrt(variance)
    dof = _degrees_of_freedom(n, factors.astype(float))
    chi2 = {q: 2 * gammaincinv(dof / 2, q) for q in (0.16, 0.84)}     # χ² quantiles with dof degrees
    low = adev * np.sqrt(dof / chi2[0.84])[:, None]
    high = adev * np.sqrt(dof / chi2[0.16])[:, None]
    shape = (len(factors),) + values.shape[1:]
    return AllanDeviation(factors / float(rate), adev.reshape(shape), low.reshape(shape), high.reshape(shape),
                          terms, dof)


def _degrees_of_freedom(n, m):
    """SP 1065 Table 5, overlapping ADEV: the smaller of the white-FM and random-walk-FM values."""
    white = (3 * (n - 1) / (2 * m) - 2 * (n - 2) / n) * 4 * m ** 2 / (4 * m ** 2 + 5)
    walk = (n - 2) / m * ((n - 1) ** 2 - 3 * m * (n - 1) + 4 * m ** 2) / (n - 3) ** 2
    return np.maximum(np.minimum(white, walk), 1.0)


def parameters(allan: AllanDeviation) -> dict:
    """{"noise_density", "random_walk", "bias_instability"} → (3,) per axis, and "notes" (list of str)."""
    result = {key: np.empty(allan.adev.shape[1]) for key in NOISE_KEYS}
    notes = []
    dof = allan.dof
    for axis in range(allan.adev.shape[1]):
        sigma = allan.adev[:, axis]
        white, flat, walk = _terms(allan.tau, sigma, dof)
        model = white / allan.tau + flat + walk * allan.tau / 3
        share_white, share_walk = white / allan.tau / model, walk * allan.tau / 3 / model
        result["noise_density"][axis] = np.sqrt(white) if white > 0 else _line(
            allan.tau, sigma, dof, share_white >= DOMINANT, -0.5, 1.0)
        if (share_walk >= DOMINANT).sum() >= 2:
            result["random_walk"][axis] = np.sqrt(walk)
        else:
            # no +½ part yet: the longest τ bounds it from above
            result["random_walk"][axis] = sigma[-1] * np.sqrt(3.0 / allan.tau[-1])
            notes.append(f"axis {'xyz'[axis]}: the random walk does not show yet (no +½ slope up to τ = "
                         f"{allan.tau[-1]:.0f} s); its value is an upper bound")
        result["bias_instability"][axis] = sigma.min() / BIAS_INSTABILITY_FACTOR
        if np.argmin(sigma) == len(sigma) - 1:
            notes.append(f"axis {'xyz'[axis]}: the deviation still falls at the longest τ; the bias instability "
                         f"is an upper bound")
    result["notes"] = notes
    return result


def _terms(tau, sigma, dof):
    """Non-negative (N², C, K²) of σ² = N²/τ + C + K² τ/3 by weighted least squares: each point's residual
    divided by its standard deviation σ²·√(2/dof), σ² the model's (after a first round with the measured)."""
    from scipy.optimize import nnls

    basis = np.column_stack([1 / tau, np.ones_like(tau), tau / 3])
    variance = sigma ** 2
    model = variance
    for _ in range(REWEIGHTS + 1):
        weight = np.sqrt(dof / 2) / model
        design = basis * weight[:, None]
        scale = np.abs(design).max(axis=0)
        solution, _ = nnls(design / scale, variance * weight)
        solution /= scale
        model = np.maximum(basis @ solution, variance.min() * 1e-6)
    return solution


def _line(tau, sigma, dof, mask, slope, at):
    """σ at τ = ``at`` of the line of log-log ``slope`` through the points ``mask`` (weighted by dof);
    without any such point, the point nearest ``at``."""
    if not mask.any():
        mask = np.arange(len(tau)) == np.argmin(np.abs(np.log(tau / at)))
    level = np.log(sigma[mask]) - slope * np.log(tau[mask] / at)
    return float(np.exp(np.average(level, weights=dof[mask])))


def _moving_share(sensors, rate) -> float:
    """Share of 1 s blocks that moved: a spread above 4× the median block's, or (gyroscope) a mean rate more
    than ``stillness.MAX_RATE`` from the median (one pass; the stillness detector is too slow for hours)."""
    width = max(2, int(round(rate)))
    moved = None
    for name, values in sensors.items():
        blocks = values[: len(values) // width * width].reshape(-1, width, 3)
        spread = blocks.std(axis=1).max(axis=1)
        flag = spread > 4 * np.median(spread) + 1e-12
        if name == "gyroscope":
            means = blocks.mean(axis=1)
            flag |= np.linalg.norm(means - np.median(means, axis=0), axis=1) > stillness.MAX_RATE
        moved = flag if moved is None else moved | flag
    return float(moved.mean()) if moved is not None and len(moved) else 0.0


def characterise(recording, per_decade: int = PER_DECADE) -> NoiseFit:
    """Allan deviation and noise parameters of the gyroscope and accelerometer of a still ``recording``."""
    time = np.asarray(recording.time, float)
    if len(time) < 100 or time[-1] - time[0] < MIN_DURATION:
        raise ImutoolError(f"noise: the recording lasts {time[-1] - time[0] if len(time) else 0:.0f} s; at least "
                           f"{MIN_DURATION:.0f} s of stillness are needed (an hour or more shows the random walk)")
    steps = np.diff(time)
    period = float(np.median(steps))
    uneven = np.flatnonzero(np.abs(steps - period) > 0.5 * period)
    if len(uneven):
        first = int(uneven[0])
        raise ImutoolError(f"noise: the samples are not evenly spaced ({len(uneven)} steps differ from "
                           f"{1e3 * period:.3g} ms by more than half, first at t = {time[first]:.3f} s): Allan "
                           f"deviation needs a recording without gaps")
    rate = 1.0 / period
    sensors = {}
    if np.all(np.isfinite(recording.gyr)):
        sensors["gyroscope"] = check_samples(recording.gyr, "gyroscope", time)
    sensors["accelerometer"] = check_samples(recording.acc, "accelerometer", time)
    moving = _moving_share(sensors, rate)
    if moving > MAX_MOVING:
        raise ImutoolError(f"noise: the device moved ({100 * moving:.0f} % of the recording): Allan deviation "
                           f"needs it lying still for the whole recording")
    factors = averaging_factors(len(time), per_decade)
    verdict = Verdict()
    allan, parts, quality = {}, {}, {"samples": int(len(time)), "duration": round(float(time[-1] - time[0]), 3)}
    for name, values in sensors.items():
        allan[name] = allan_deviation(values, rate, factors)
        found = parameters(allan[name])
        for note in found.pop("notes"):
            verdict.add(FAIR, f"{name} {note}")
        parts[name] = found
    quality["tau_range"] = [float(allan["accelerometer"].tau[0]), float(allan["accelerometer"].tau[-1])]
    if "gyroscope" not in sensors:
        verdict.add(FAIR, "no gyroscope samples: only the accelerometer was characterised")
    if not np.all(np.isfinite(np.concatenate([v for p in parts.values() for v in p.values()]))):
        verdict.add(POOR, "the noise parameters are not finite: is a sensor axis constant (stuck)?")
    quality.update(verdict.to_dict())
    calibration = NoiseCalibration(parts.get("gyroscope"), parts["accelerometer"], rate, quality)
    return NoiseFit(calibration, verdict, allan)
