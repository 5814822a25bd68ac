"""Helpers for the device tests: a recording with distinct, physically plausible samples."""

import numpy as np

from imutool.recording import Recording


def motion_recording(n: int = 1000, rate: float = 200.0, seed: int = 0, mag: bool = True) -> Recording:
    """Slowly tumbling sensor: |acc| ≈ 9.81 m/s², gyro within ±3 rad/s, |mag| ≈ 48 µT, noise on top."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    roll, pitch = 1.2 * np.sin(0.7 * t), 0.6 * np.sin(0.45 * t + 1.0)
    acc = 9.81 * np.column_stack([-np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)])
    acc += rng.normal(0, 0.05, acc.shape)
    gyr = np.column_stack([0.84 * np.cos(0.7 * t), 0.27 * np.cos(0.45 * t + 1.0), 0.3 * np.sin(0.2 * t)])
    gyr += rng.normal(0, 0.01, gyr.shape)
    field = np.column_stack([20 * np.cos(0.3 * t), 20 * np.sin(0.3 * t), np.full(n, 43.0)])
    field += rng.normal(0, 0.3, field.shape)
    if not mag:
        return Recording(t, acc, gyr)
    return Recording(t, acc, gyr, field, t.copy())
