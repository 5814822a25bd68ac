"""Noise of each sensor from the others, the χ² vote that drops a sensor while it disagrees, the average.

Every function takes a stack (S, N, 3) of S sensors' vectors on one time base and in one frame (NaN: the
sensor has no sample there).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from imutool.multi import _virtual

#: samples averaged before the noise is read (its white-noise part, as an Allan variance at τ = this × Δt:
#: interpolation to the common time base smooths single samples but not such means)
NOISE_BLOCK = 10
#: false-alarm probability of the χ² gate per window and sensor
GATE_PROBABILITY = 1e-9
_MAD = 1.482602218505602       # σ of a normal distribution per median absolute deviation


def noise_variances(stack: np.ndarray) -> np.ndarray:
    """(S,) white-noise variance per sample and axis of each sensor, from every pair's difference
    x_i − x_j (the motion cancels): the robust variance of the first differences of its NOISE_BLOCK-sample
    means is 2 (σ_i² + σ_j²) / NOISE_BLOCK. Solved by least squares over the pairs (S ≥ 3); two sensors
    share their sum equally. None when it cannot be measured (one sensor, or too few samples)."""
    count = stack.shape[0]
    if count == 1:
        return None
    means = block_means(stack, NOISE_BLOCK)                 # a difference's means: theirs
    rows, sums = [], []
    for i in range(count):
        for j in range(i):
            steps = np.diff(means[i] - means[j], axis=0)
            steps = steps[finite_rows(steps)]
            if len(steps) < 8:
                continue
            spread = _MAD * np.median(np.abs(steps - np.median(steps, axis=0)), axis=0)
            sums.append(float(np.mean(spread ** 2)) * NOISE_BLOCK / 2)
            row = np.zeros(count)
            row[[i, j]] = 1
            rows.append(row)
    if not rows:
        return None
    if count == 2:
        return np.full(2, sums[0] / 2)
    solution = np.linalg.lstsq(np.array(rows), np.array(sums), rcond=None)[0]
    return np.maximum(solution, 1e-3 * max(sums))


def finite_rows(values: np.ndarray) -> np.ndarray:
    """(…) bool: whether every value along the last axis is finite (their sum is: NaN and ±inf propagate;
    ~7× faster than ``isfinite(values).all(axis=-1)`` for vectors of 3)."""
    total = values[..., 0].copy()
    for k in range(1, values.shape[-1]):
        total += values[..., k]
    return np.isfinite(total)


def block_means(stack: np.ndarray, size: int) -> np.ndarray:
    """(S, N // size, D) means of ``size`` consecutive samples of each sensor of ``stack`` (S, N, D)."""
    out = np.empty((stack.shape[0], stack.shape[1] // size, stack.shape[2]))
    _virtual.block_means(np.ascontiguousarray(stack, float), size, out)
    return out


def disagreement(stacks: list, window: int, blocks_per_s: float, threshold: float, floors) -> np.ndarray:
    """(S, S, B) χ² per degree of freedom of every pair's difference x_i − x_j on blocks of ``window``
    samples (symmetric; 0 on the diagonal), summed over the axes of every stack (gyroscope and
    accelerometer).

    Each block's mean difference is compared with the pair's offset (a bias difference is no fault): the
    median of the first :data:`SETTLE` s of blocks, then followed slowly (time constant :data:`TRACK` s, for
    drifting biases) while the pair agrees (χ² ≤ ``threshold``) and held while it does not. The block noise
    is read robustly from the first differences of the block means (their lower quartile: faults of up to
    three quarters of the recording leave it alone), at least ``floors`` (one per stack, in its unit: the
    resolution below which a difference means nothing)."""
    count = stacks[0].shape[0]
    floor = np.concatenate([np.full(stack.shape[2], value) for stack, value in zip(stacks, floors)])
    means = np.concatenate([block_means(stack, window) for stack in stacks], axis=2)      # (S, B, dof)
    pairs = [(i, j) for i in range(count) for j in range(i)]
    stat = np.zeros((count, count, means.shape[1]))
    if pairs:
        tracked = _tracked_chi2(np.stack([means[i] - means[j] for i, j in pairs]), blocks_per_s, threshold, floor)
        for (i, j), row in zip(pairs, tracked):
            stat[i, j] = stat[j, i] = row
    return stat


#: s of blocks whose median starts a pair's offset; time constant (s) it then follows the pair with
SETTLE, TRACK = 5.0, 10.0
_Q25 = 0.31863936396437514     # lower quartile of |x| for a standard normal x


def _tracked_chi2(d: np.ndarray, blocks_per_s: float, threshold: float, floor: np.ndarray) -> np.ndarray:
    """(P, B) χ²/dof of the block mean differences ``d`` (P pairs, B blocks, dof) against each pair's
    slowly tracked offset."""
    pairs, count = d.shape[:2]
    ok = finite_rows(d)
    sigma = np.empty((pairs, d.shape[2]))
    offset = np.zeros((pairs, d.shape[2]))
    settle = max(1, int(SETTLE * blocks_per_s))
    for p in range(pairs):
        rows = d[p][ok[p]]
        if len(rows) < 5:
            ok[p] = False
            sigma[p] = np.inf
            continue
        sigma[p] = np.quantile(np.abs(np.diff(rows, axis=0)), 0.25, axis=0) / _Q25 / np.sqrt(2)
        offset[p] = np.median(rows[:settle], axis=0)
    sigma = np.maximum(sigma, floor)
    # causal, a second of blocks at a time: each is judged against the offset of the second before, which
    # then moves towards the mean of the blocks that agreed (weight: their share of the time constant);
    # in units of σ, the blocks without a value 0 and never agreeing
    scaled = np.where(ok[:, :, None], d, 0.0) / sigma[:, None]
    out = np.empty((pairs, count))
    _virtual.track(scaled, ok, offset / sigma, threshold, 1.0 / (TRACK * blocks_per_s),
                   max(1, int(round(blocks_per_s))), out)
    return out


@functools.lru_cache(maxsize=None)
def gate(dof: int, probability: float = GATE_PROBABILITY) -> float:
    """χ²/dof threshold of one block's ``dof`` (even) residuals: its χ² quantile, at least 3 (the residual
    grows a little where the motion is hard: interpolation, small misalignments). The quantile solves
    P(χ² > x) = e^(−x/2) Σ_{j < dof/2} (x/2)^j / j! = ``probability`` by bisection (no scipy.stats import:
    ~0.5 s)."""
    if dof < 2 or dof % 2:
        raise ValueError(f"gate: an even number of degrees of freedom, not {dof}")

    def survival(x: float) -> float:
        return math.exp(-x / 2) * sum((x / 2) ** j / math.factorial(j) for j in range(dof // 2))

    low, high = 0.0, 2.0 * dof
    while survival(high) > probability:
        low, high = high, 2 * high
    for _ in range(60):
        middle = (low + high) / 2
        low, high = (middle, high) if survival(middle) > probability else (low, middle)
    return max(high / dof, 3.0)


def dropped(stat: np.ndarray, threshold: float) -> np.ndarray:
    """(S, B) bool: the blocks where a sensor disagrees with more than half of the others (a majority
    outvotes it), in runs of two blocks or more; none with fewer than three sensors."""
    count = stat.shape[0]
    if count < 3:
        return np.zeros((count, stat.shape[2]), bool)
    outvoted = (stat > threshold).sum(axis=1) > (count - 1) / 2
    outvoted &= ~outvoted.all(axis=0)      # all against all: no majority, nobody is dropped
    # two blocks in a row at least: a single block over the gate is a hard moment of the motion (an
    # impact that a residual timing error turns into a difference), not yet a fault
    before = np.pad(outvoted, ((0, 0), (1, 0)))[:, :-1]
    after = np.pad(outvoted, ((0, 0), (0, 1)))[:, 1:]
    return outvoted & (before | after)


def per_sample(blocks: np.ndarray, window: int, n: int) -> np.ndarray:
    """(…, n) block values repeated for each of their ``window`` samples (the last, partial block too)."""
    out = np.repeat(blocks, window, axis=-1)[..., :n]
    if out.shape[-1] < n:
        tail = out[..., -1:] if out.shape[-1] else np.zeros(blocks.shape[:-1] + (1,), blocks.dtype)
        out = np.concatenate([out, np.repeat(tail, n - out.shape[-1], axis=-1)], axis=-1)
    return out


def intervals(time: np.ndarray, mask: np.ndarray) -> list:
    """[[start, end], …] s of the runs of True in ``mask`` (end: the last sample's time)."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [[float(time[a]), float(time[b])] for a, b in zip(starts, ends)]


def weighted_mean(stack: np.ndarray, variances: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(N, 3) Σ w_i x_i / Σ w_i, w_i = 1/σ_i², over the sensors kept with a sample (NaN: none)."""
    out = np.empty(stack.shape[1:])
    _virtual.weighted_mean(np.ascontiguousarray(stack, float), 1.0 / np.asarray(variances, float),
                           np.ascontiguousarray(keep, bool), out)
    return out
