"""Input checks shared by the calibrations and the verdict they return.

A verdict is "good", "fair" (usable, with a note) or "poor" (refused: the CLI writes nothing), always
with reasons a person can act on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from imutool.errors import ImutoolError

GOOD, FAIR, POOR = "good", "fair", "poor"
_RANK = {GOOD: 0, FAIR: 1, POOR: 2}


@dataclass
class Verdict:
    """The worst level seen so far and every reason given for it."""
    level: str = GOOD
    reasons: list = field(default_factory=list)

    def add(self, level: str, reason: str) -> None:
        if _RANK[level] > _RANK[self.level]:
            self.level = level
        self.reasons.append(reason)

    @property
    def accepted(self) -> bool:
        return self.level != POOR

    def summary(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "no problems found"

    def to_dict(self) -> dict:
        return {"verdict": self.level, "reasons": list(self.reasons)}


def check_samples(values, name: str, time=None, minimum: int = 1) -> np.ndarray:
    """``values`` (N, 3) as float; errors for too few samples or non-finite values (named with their time)."""
    values = np.asarray(values, float)
    if values.ndim != 2 or values.shape[1] != 3:
        raise ImutoolError(f"{name}: expected (N, 3) samples, got shape {values.shape}")
    if len(values) < minimum:
        raise ImutoolError(f"{name}: {len(values)} samples, at least {minimum} are needed")
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        where = f"t = {time[first]:.3f} s" if time is not None else f"sample {first}"
        raise ImutoolError(f"{name}: {int(bad.sum())} samples are NaN (first at {where}); "
                           f"remove them or record again")
    return values


def check_saturation(values, name: str, unit: str, time=None, min_run: int = 5, moving: float = 0.05) -> None:
    """Error when an axis is stuck at its extreme for ``min_run``+ samples while the other axes move.

    A noisy, unclipped axis leaves its maximum at once; a clipped one stays on it while the device turns
    (the other axes change by more than ``moving`` × the median field/gravity magnitude during the run).
    """
    values = np.asarray(values, float)
    if len(values) < min_run:
        return
    scale = float(np.median(np.linalg.norm(values, axis=1))) or 1.0
    for axis, label in enumerate("xyz"):
        column = values[:, axis]
        if np.ptp(column) == 0:
            continue
        others = np.delete(values, axis, axis=1)
        for extreme in (column.max(), column.min()):
            for start, stop in _runs(column == extreme):
                if stop - start < min_run:
                    continue
                if np.ptp(np.linalg.norm(others[start:stop], axis=1)) > moving * scale:
                    where = f"t = {time[start]:.3f} s" if time is not None else f"sample {start}"
                    raise ImutoolError(
                        f"{name} {label} is saturated: stuck at {extreme:.6g} {unit} for {stop - start} "
                        f"samples at {where} while the device turned; use a larger sensor range or keep "
                        f"magnets away")


def check_stuck(values, name: str, unit: str) -> None:
    """Error when one axis of a still segment never changes while another one shows noise (clipped)."""
    values = np.asarray(values, float)
    spread = np.ptp(values, axis=0)
    if len(values) >= 20 and spread.max() > 0:
        for axis, label in enumerate("xyz"):
            if spread[axis] == 0:
                raise ImutoolError(f"{name} {label} is saturated: constant {values[0, axis]:.6g} {unit} over "
                                   f"{len(values)} still samples; use a larger sensor range")


def _runs(mask: np.ndarray):
    """(start, stop) of each run of True in ``mask``."""
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    return zip(edges[::2], edges[1::2])


def robust_sigma(residuals: np.ndarray) -> float:
    """Standard deviation estimated from the median absolute deviation (1.4826 · MAD)."""
    residuals = np.asarray(residuals, float)
    return float(1.4826 * np.median(np.abs(residuals - np.median(residuals))))
