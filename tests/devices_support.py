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


def printed(recording: Recording, indices) -> np.ndarray:
    """What a 10-field text device (``FakeDevice`` layout 10, ``%.6f``) sends for ``indices``, read back
    with Python's float(): time, acc, gyr, mag, one row each (the oracle of the line-noise counts)."""
    rows = np.column_stack([recording.time, recording.acc, recording.gyr, recording.mag])[list(indices)]
    return np.array([[float(f"{v:.6f}") for v in row] for row in rows]).reshape(-1, 10)


def noise_counts(recorded: np.ndarray, recording: Recording, device) -> dict:
    """How the rows of ``recorded`` ((k, 10): time, acc, gyr, mag) compare with what ``device`` sent:
    ``intact`` samples sent intact and recorded, ``lost`` those missing, ``corrupted`` rows equal to no
    sample sent (a damaged line taken as a sample; a damaged line whose numbers survived, e.g. CR turned
    into a tab, is not counted), ``wrong_values`` those whose acc/gyr/mag differ from every damaged
    sample's by more than 1e-3 (the others differ in their time or their last digits only), ``survived``
    damaged lines recorded with the numbers they were sent with."""
    intact = {tuple(row) for row in printed(recording, device.sent).tolist()}
    damaged = printed(recording, device.damaged)
    known = intact | {tuple(row) for row in damaged.tolist()}
    rows = [tuple(row) for row in recorded.tolist()]
    corrupted = np.array([row for row in rows if row not in known]).reshape(-1, 10)
    wrong = sum(bool(np.abs(damaged[:, 1:] - row[1:]).max(axis=1).min() > 1e-3) if len(damaged) else True
                for row in corrupted)
    kept = intact & set(rows)
    survived = sum(row not in intact and row in known for row in rows)
    return {"damaged": len(device.damaged), "intact": len(kept), "lost": len(intact) - len(kept),
            "corrupted": len(corrupted), "wrong_values": wrong, "survived": survived}
