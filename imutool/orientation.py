"""Orientation: a time series of body→earth quaternions, the output of fusion and the simulator's truth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError


@dataclass(eq=False)
class Orientation:
    """``quat`` (N, 4) [w, x, y, z] rotating sensor vectors into earth ``frame`` ("ned" or "enu") at ``time`` (N,) s."""

    time: np.ndarray
    quat: np.ndarray
    frame: str = "ned"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.time = np.ascontiguousarray(self.time, dtype=np.float64)
        self.quat = np.ascontiguousarray(self.quat, dtype=np.float64)
        if self.time.ndim != 1 or self.quat.shape != (len(self.time), 4):
            raise ImutoolError(f"Orientation: expected time (N,) and quat (N, 4), got {self.time.shape} and "
                               f"{self.quat.shape}")
        if self.frame not in rotations.FRAMES:
            raise ImutoolError(f"Orientation: unknown earth frame {self.frame!r}")
        self.meta = dict(self.meta or {})

    def __len__(self) -> int:
        return len(self.time)

    def euler_deg(self) -> np.ndarray:
        """(N, 3) [roll, pitch, yaw] in degrees (yaw-pitch-roll, intrinsic Z-Y-X)."""
        return rotations.euler_deg(self.quat)

    def in_frame(self, frame: str) -> "Orientation":
        """The same orientation expressed in another earth frame."""
        return Orientation(self.time, rotations.change_frame(self.quat, self.frame, frame), frame, self.meta)
