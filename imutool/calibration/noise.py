"""Sensor noise from a long still recording: overlapping Allan deviation and the IEEE 952 parameters.

Allan deviation (NIST SP 1065 eq. 11) of a rate y sampled every τ₀, at τ = m τ₀: with the cumulative sum
x_k = Σ_{i<k} (y_i − ȳ) (x₀ = 0),

    σ²(τ) = Σ_{k=0}^{n−2m−1} (x_{k+2m} − 2 x_{k+m} + x_k)² / (2 m² (n − 2m)),   n = N + 1,

one pass over x per τ (the sums are in the C extension ``_allan``), for log-spaced m. Confidence: the 68 %
interval from χ² with the equivalent degrees of freedom of SP 1065 Table 5 (the smaller of the white-noise
and random-walk values, so the interval is never too narrow).

Parameters, per axis: the IEEE Std 952 model of the rate, white noise N (unit/√Hz) + flicker ("bias
instability") + rate random walk K (unit/s/√Hz), whose two-sided spectrum is S(f) = N² + B_f²/(2πf) + K²/(2πf)².
N and K are its **maximum-likelihood** values (Whittle's likelihood of the periodogram, :func:`spectral_terms`):
the first differences d_k = y_k − y_{k−1} are stationary, with the spectrum per sample (ω = 2πf/f_s)

    S_d(ω) = q² 4 sin²(ω/2) + b² 4 sin²(ω/2)/ω + r²,   q² = f_s N²,  b² = B_f²,  r² = K²/f_s,

linear in θ = (q², b², r²) ≥ 0; −log L = Σ_j log S_d(ω_j) + I_j / S_d(ω_j), I_j the periodogram of the
differences under a 10 % split-cosine taper (Dahlhaus 1988), over the Fourier frequencies up to
:data:`SPECTRAL_BAND` f_s (clear of a sensor's anti-alias roll-off), minimised by Fisher scoring. The flicker
term is kept only when the data ask for it (likelihood ratio 2Δlog L > 2.71, the 5 % point of the boundary
mixture ½χ²₀ + ½χ²₁): it shares the low frequencies with the random walk, and a term the data cannot tell from
zero only widens K (Cramér–Rao bound of K for 2 h of the simulator's default gyroscope: 7.0 % without it,
9.2 % with it). An efficient estimator of K reaches that bound; the weighted fit of σ²(τ) = N²/τ + C + K²τ/3 to
the Allan curve (:func:`_terms`, the earlier method) treats the overlapping, correlated σ²(τ) as independent.

- bias instability B (unit): the minimum of the Allan curve / 0.664 (√(2 ln 2 / π)), IEEE Std 952's reading.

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
SPECTRAL_BAND = 0.1        # the likelihood uses the frequencies up to this fraction of the sample rate
#: split-cosine taper (Tukey) of the differences, share of the record: without it the white noise at the two
#: ends (y_m − y_0 in the DFT of a difference) leaks ~2q²/m into every frequency, far above the walk's r²
TAPER = 0.1
FLICKER_LR = 2.71          # 2Δlog L that keeps the flicker term (5 % point of ½χ²₀ + ½χ²₁)
FLICKER_ALLAN = 2 * np.log(2) / np.pi     # σ² of flicker noise of spectrum B_f²/(2πf): (2 ln 2 / π) B_f²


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


def parameters(allan: AllanDeviation, terms=None) -> dict:
    """{"noise_density", "random_walk", "bias_instability"} → (3,) per axis, and "notes" (list of str).

    ``terms`` (k, 3): (N², flicker C, K²) per axis, e.g. from :func:`spectral_terms` (C the flicker's Allan
    variance); default the weighted fit of the Allan curve (:func:`_terms`).
    """
    result = {key: np.empty(allan.adev.shape[1]) for key in NOISE_KEYS}
    notes = []
    dof = allan.dof
    for axis in range(allan.adev.shape[1]):
        sigma = allan.adev[:, axis]
        white, flat, walk = _terms(allan.tau, sigma, dof) if terms is None else terms[axis]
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


def spectral_terms(values, rate: float, band: float = SPECTRAL_BAND) -> np.ndarray:
    """(k, 3) maximum-likelihood (N², C, K²) of each column of ``values`` (N,) or (N, k) sampled at ``rate`` Hz:
    white-noise density² (unit²/Hz), the flicker term's Allan variance C = (2 ln 2/π) B_f² (unit²), random
    walk² (unit²/s/Hz), by Whittle's likelihood of the first differences (module doc)."""
    from scipy.signal.windows import tukey

    columns = np.asarray(values, float).reshape(len(values), -1)
    d = np.diff(columns, axis=0)
    d = d[:_fast_length(len(d))]
    m = len(d)
    taper = tukey(m, TAPER)
    omega, basis = _spectral_basis(m, band)        # q², b², r²
    count = len(omega)
    terms = np.empty((columns.shape[1], 3))
    for axis in range(columns.shape[1]):
        periodogram = np.abs(np.fft.rfft(d[:, axis] * taper)[1:count + 1]) ** 2 / np.sum(taper ** 2)
        without, loss = _whittle(periodogram, basis, np.array([True, False, True]))
        theta, flicker_loss = _whittle(periodogram, basis, np.ones(3, bool), without)
        if 2 * (loss - flicker_loss) <= FLICKER_LR:
            theta = without
        terms[axis] = theta[0] / rate, FLICKER_ALLAN * theta[1], theta[2] * rate
    return terms


def _fast_length(samples: int) -> int:
    """The largest length ≤ ``samples`` with no prime factor above 7 (≤ 0.5 % shorter for any length above a
    few thousand): the FFT of 1,439,999 samples takes 15× as long as that of 1,433,600."""
    length = samples
    while length > 1:
        rest = length
        for prime in (2, 3, 5, 7):
            while rest % prime == 0:
                rest //= prime
        if rest == 1:
            return length
        length -= 1
    return samples


def _spectral_basis(samples: int, band: float = SPECTRAL_BAND):
    """Fourier frequencies ω_j (rad/sample) of ``samples`` differences up to ``band`` f_s, and the basis
    (3, J) of S_d: white 4 sin²(ω/2), flicker 4 sin²(ω/2)/ω, random walk 1."""
    count = min((samples - 1) // 2, max(3, int(band * samples)))
    omega = 2 * np.pi * np.arange(1, count + 1) / samples
    white = 4 * np.sin(omega / 2) ** 2
    return omega, np.stack([white, white / omega, np.ones_like(omega)])


def random_walk_bound(density: float, walk: float, duration: float, rate: float, flicker: bool = False,
                      band: float = SPECTRAL_BAND) -> float:
    """Cramér–Rao bound: the smallest 1σ relative error of K any unbiased estimator has from ``duration`` s at
    ``rate`` Hz of white noise ``density`` + random walk ``walk`` (no flicker; ``flicker`` True: its level is
    estimated too). Whittle's Fisher information F = Σ_j ∂S_j ∂S_jᵀ / S_j² of the differences' spectrum."""
    _, basis = _spectral_basis(int(duration * rate) - 1, band)
    theta = np.array([rate * density ** 2, 0.0, walk ** 2 / rate])
    rows = basis if flicker else basis[[0, 2]]
    weighted = rows / (theta @ basis)
    covariance = np.linalg.inv(weighted @ weighted.T)
    return float(0.5 * np.sqrt(covariance[-1, -1]) / theta[2])     # σ(K)/K = σ(K²)/(2K²)


def _whittle(periodogram, basis, free, start=None, rounds: int = 50):
    """θ ≥ 0 (the ``free`` entries; the others 0) minimising Σ log S + I/S, S = θ·basis, by Fisher scoring
    with step halving; returns (θ, the minimum)."""
    def loss(theta):
        spectrum = theta @ basis
        return np.inf if np.any(spectrum <= 0) else float(np.sum(np.log(spectrum) + periodogram / spectrum))

    g = basis[free]
    if start is None:       # least squares of I on the basis, clipped positive
        theta = np.zeros(len(basis))
        theta[free] = np.maximum(np.linalg.lstsq(g.T, periodogram, rcond=None)[0], 0)
        theta[free] = np.where(theta[free] > 0, theta[free], 1e-6 * periodogram.mean() / g.mean(axis=1))
    else:
        theta = np.where(free, np.maximum(start, 1e-6 * periodogram.mean() / basis.mean(axis=1)), 0.0)
    current = loss(theta)
    for _ in range(rounds):
        spectrum = theta @ basis
        weighted = g / spectrum
        step = np.zeros_like(theta)
        step[free] = np.linalg.lstsq(weighted @ weighted.T, weighted @ (periodogram / spectrum - 1), rcond=None)[0]
        scale = 1.0
        while scale > 1e-6:
            trial = np.maximum(theta + scale * step, 0.0)
            value = loss(trial)
            if value <= current:
                break
            scale /= 2
        else:
            break
        done = current - value < 1e-10 * abs(current)
        theta, current = trial, value
        if done:
            break
    return theta, current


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
        found = parameters(allan[name], spectral_terms(values, rate))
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
