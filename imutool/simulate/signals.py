"""Smooth functions of time with exact derivatives: the building blocks of simulated trajectories.

A signal maps times ``t`` (N,) to ``(x, dx, ddx)``, each (N, dim): value, first and second time
derivative, all in closed form. Orientation factors combine them into quaternions with exact body
angular velocity: ``q̇ = ½ q ⊗ [0, ω]`` holds to rounding error, so integrating the simulated gyroscope
reproduces the simulated orientation.
"""

from __future__ import annotations

import numpy as np

from imutool import rotations


class Signal:
    """Base: ``evaluate(t) -> (x, dx, ddx)``, each (N, dim)."""

    dim: int

    def evaluate(self, t):
        raise NotImplementedError


class Constant(Signal):
    def __init__(self, value):
        self.value = np.atleast_1d(np.asarray(value, float))
        self.dim = len(self.value)

    def evaluate(self, t):
        x = np.broadcast_to(self.value, (len(t), self.dim)).copy()
        zero = np.zeros_like(x)
        return x, zero, zero.copy()


class Linear(Signal):
    """x(t) = offset + rate · t."""

    def __init__(self, offset, rate):
        self.offset = np.atleast_1d(np.asarray(offset, float))
        self.rate = np.broadcast_to(np.asarray(rate, float), self.offset.shape)
        self.dim = len(self.offset)

    def evaluate(self, t):
        t = np.asarray(t, float)[:, None]
        x = self.offset + self.rate * t
        return x, np.broadcast_to(self.rate, x.shape).copy(), np.zeros_like(x)


class Sines(Signal):
    """x(t) = Σ_k amp_k sin(2π freq_k t + phase_k); ``amp``/``phase`` (K, dim), ``freq`` (K,) Hz."""

    def __init__(self, amp, freq, phase):
        self.amp = np.atleast_2d(np.asarray(amp, float))
        self.freq = np.asarray(freq, float).reshape(-1)
        self.phase = np.broadcast_to(np.atleast_2d(np.asarray(phase, float)), self.amp.shape)
        self.dim = self.amp.shape[1]

    def evaluate(self, t):
        t = np.asarray(t, float)[:, None]
        x, dx, ddx = (np.zeros((len(t), self.dim)) for _ in range(3))
        for amp, freq, phase in zip(self.amp, self.freq, self.phase):
            w = 2 * np.pi * freq
            arg = w * t + phase
            s, c = np.sin(arg), np.cos(arg)
            x += amp * s
            dx += amp * w * c
            ddx -= amp * w * w * s
        return x, dx, ddx


def min_jerk(tau):
    """Minimum-jerk ramp 10τ³ − 15τ⁴ + 6τ⁵ on τ ∈ [0, 1] and its first two τ-derivatives (clipped)."""
    tau = np.clip(tau, 0.0, 1.0)
    inside = (tau > 0) & (tau < 1)
    value = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
    d1 = np.where(inside, 30 * tau ** 2 * (1 - tau) ** 2, 0.0)
    d2 = np.where(inside, 60 * tau * (1 - tau) * (1 - 2 * tau), 0.0)
    return value, d1, d2


class Ramps(Signal):
    """x(t) = offset + Σ_k delta_k · m((t − start_k) / duration_k): smooth steps (minimum-jerk).

    Between ramps the signal is exactly constant with exactly zero derivatives.
    """

    def __init__(self, starts, durations, deltas, offset=None):
        self.starts = np.asarray(starts, float).reshape(-1)
        self.durations = np.asarray(durations, float).reshape(-1)
        dim = 1 if offset is None else np.size(offset)
        self.deltas = np.asarray(deltas, float).reshape(len(self.starts), -1 if len(self.starts) else dim)
        self.dim = self.deltas.shape[1]
        self.offset = np.zeros(self.dim) if offset is None else np.asarray(offset, float).reshape(self.dim)

    def evaluate(self, t):
        t = np.asarray(t, float)
        x = np.broadcast_to(self.offset, (len(t), self.dim)).copy()
        dx, ddx = np.zeros_like(x), np.zeros_like(x)
        ends = self.starts + self.durations
        order = np.argsort(ends, kind="stable")
        done = np.vstack([np.zeros(self.dim), np.cumsum(self.deltas[order], axis=0)])
        x += done[np.searchsorted(ends[order], t, side="right")]       # ramps already complete
        ordered = len(t) < 2 or bool(np.all(np.diff(t) >= 0))
        for start, duration, delta in zip(self.starts, self.durations, self.deltas):
            if ordered:   # only the samples inside this ramp
                inside = slice(np.searchsorted(t, start, side="right"), np.searchsorted(t, start + duration, side="left"))
            else:
                inside = np.flatnonzero((t > start) & (t < start + duration))
            m, m1, m2 = min_jerk((t[inside] - start) / duration)
            x[inside] += m[:, None] * delta
            dx[inside] += (m1 / duration)[:, None] * delta
            ddx[inside] += (m2 / duration ** 2)[:, None] * delta
        return x, dx, ddx


def windows(intervals, ramp_fraction=0.3) -> Ramps:
    """A 0…1 envelope that is 1 inside each (start, end) interval, 0 outside, with smooth edges inside."""
    starts, durations, deltas = [], [], []
    for start, end in intervals:
        ramp = ramp_fraction * (end - start)
        starts += [start, end - ramp]
        durations += [ramp, ramp]
        deltas += [1.0, -1.0]
    return Ramps(starts, durations, np.array(deltas)[:, None])


class Sum(Signal):
    def __init__(self, *signals):
        self.signals = signals
        self.dim = max(s.dim for s in signals)

    def evaluate(self, t):
        parts = [s.evaluate(t) for s in self.signals]
        return tuple(sum(p[i] for p in parts) for i in range(3))


class Product(Signal):
    """A scalar signal (dim 1) times a vector signal, with the product rule."""

    def __init__(self, scalar: Signal, vector: Signal):
        self.scalar, self.vector = scalar, vector
        self.dim = vector.dim

    def evaluate(self, t):
        e, de, dde = self.scalar.evaluate(t)
        x, dx, ddx = self.vector.evaluate(t)
        return e * x, de * x + e * dx, dde * x + 2 * de * dx + e * ddx


class Scaled(Signal):
    def __init__(self, signal: Signal, factor):
        self.signal, self.factor = signal, np.asarray(factor, float)
        self.dim = signal.dim

    def evaluate(self, t):
        return tuple(part * self.factor for part in self.signal.evaluate(t))


# ---------------------------------------------------------------- orientation factors


def quat_exp(rotvec) -> np.ndarray:
    """[w, x, y, z] of rotation vector(s) (…, 3) in radians."""
    rotvec = np.asarray(rotvec, float)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    return np.concatenate([np.cos(angle / 2), rotvec * 0.5 * np.sinc(angle / (2 * np.pi))], axis=-1)


def right_jacobian(rotvec) -> np.ndarray:
    """SO(3) right Jacobian J_r(r) (…, 3, 3): body angular velocity of exp(r(t)) is J_r(r) ṙ."""
    r = np.asarray(rotvec, float)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta ** 2 / 24, (1 - np.cos(safe)) / safe ** 2)
    b = np.where(small, 1 / 6 - theta ** 2 / 120, (safe - np.sin(safe)) / safe ** 3)
    k = skew(r)
    return np.eye(3) - a * k + b * (k @ k)


def skew(v) -> np.ndarray:
    v = np.asarray(v, float)
    zero = np.zeros(v.shape[:-1])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], -2)


class Factor:
    """An orientation-valued function of time: ``evaluate(t) -> (quat (N,4), omega_body (N,3) rad/s)``."""

    def evaluate(self, t):
        raise NotImplementedError


class Fixed(Factor):
    def __init__(self, quat):
        self.quat = rotations.normalize(quat)

    def evaluate(self, t):
        return np.broadcast_to(self.quat, (len(t), 4)).copy(), np.zeros((len(t), 3))


class AxisAngle(Factor):
    """Rotation by ``angle(t)`` (scalar signal, rad) about a fixed unit ``axis``: ω = anglė · axis."""

    def __init__(self, axis, angle: Signal):
        self.axis = np.asarray(axis, float) / np.linalg.norm(axis)
        self.angle = angle

    def evaluate(self, t):
        angle, rate, _ = self.angle.evaluate(t)
        return quat_exp(angle * self.axis), rate * self.axis


class RotationVector(Factor):
    """exp(r(t)) for a 3-vector signal r (rad): ω = J_r(r) ṙ."""

    def __init__(self, rotvec: Signal):
        self.rotvec = rotvec

    def evaluate(self, t):
        r, dr, _ = self.rotvec.evaluate(t)
        return quat_exp(r), np.einsum("nij,nj->ni", right_jacobian(r), dr)


class Keyframes(Factor):
    """Hold orientations and move between them: ``moves`` = [(start, end)] between ``quats`` k and k+1.

    During a move q = Q_k ⊗ exp(m(τ) φ_k) with φ_k the shortest rotation vector from Q_k to Q_{k+1}
    (body frame) and m the minimum-jerk ramp; ω = ṁ φ_k. Outside moves the orientation is held.
    """

    def __init__(self, quats, moves):
        self.quats = rotations.normalize(np.asarray(quats, float))
        self.moves = np.asarray(moves, float).reshape(-1, 2)
        if len(self.moves) != len(self.quats) - 1:
            raise ValueError("Keyframes: need one move between each pair of orientations")
        rel = rotations.multiply(rotations.conjugate(self.quats[:-1]), self.quats[1:])
        self.rotvecs = rotations.to_scipy(rel).as_rotvec().reshape(-1, 3)

    def evaluate(self, t):
        t = np.asarray(t, float)
        index = np.searchsorted(self.moves[:, 0], t, side="right") - 1   # last move started at or before t
        quat = np.empty((len(t), 4))
        omega = np.zeros((len(t), 3))
        before = index < 0
        quat[before] = self.quats[0]
        k = index[~before]
        start, end = self.moves[k, 0], self.moves[k, 1]
        m, m1, _ = min_jerk((t[~before] - start) / (end - start))
        phi = self.rotvecs[k]
        quat[~before] = rotations.multiply(self.quats[k], quat_exp(m[:, None] * phi))
        omega[~before] = (m1 / (end - start))[:, None] * phi
        return quat, omega


class Compose(Factor):
    """q = q_1 ⊗ q_2 ⊗ … ⊗ q_n with ω = Σ_i R(q_{i+1} ⊗ … ⊗ q_n)ᵀ ω_i (body angular velocities)."""

    def __init__(self, *factors: Factor):
        self.factors = factors

    def evaluate(self, t):
        quat, omega = self.factors[0].evaluate(t)
        for factor in self.factors[1:]:
            q, w = factor.evaluate(t)
            omega = rotations.to_scipy(q).apply(omega, inverse=True) + w
            quat = rotations.multiply(quat, q)
        return quat, omega
