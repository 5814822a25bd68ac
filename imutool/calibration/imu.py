"""Accelerometer and gyroscope together from one recording of still poses joined by hand rotations.

The accelerometer's offset, scale and misalignment come from the still poses (``accel.multi_pose``,
the imu_tk frame); the gyroscope's bias from the same still poses and its scale and misalignment from the
rotations between them, relative to that frame (``gyro.from_rotations``): Tedaldi et al. (2014), imu_tk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imutool.calibration import accel, gyro
from imutool.calibration.quality import Verdict
from imutool.errors import ImutoolError
from imutool.units import STANDARD_GRAVITY


@dataclass
class ImuFit:
    accel: accel.AccelFit
    gyro: gyro.GyroFit

    @property
    def verdict(self) -> Verdict:
        """The worse of the two verdicts, with both sets of reasons."""
        verdict = Verdict()
        for name, fit in (("accelerometer", self.accel), ("gyroscope", self.gyro)):
            for reason in fit.verdict.reasons:
                verdict.add(fit.verdict.level, f"{name}: {reason}")
        return verdict


def calibrate(recording, gravity: float = STANDARD_GRAVITY, min_duration: float = 1.0,
              min_poses: int = gyro.MIN_POSES) -> ImuFit:
    """Both calibrations from ``recording`` (≥ ``min_poses`` still poses held ≥ ``min_duration`` s)."""
    if not np.all(np.isfinite(recording.gyr)):
        raise ImutoolError("calibrate imu: the recording has no (complete) gyroscope samples; use "
                           "'calibrate accel --method multi-pose' for the accelerometer alone")
    poses = accel.find_poses(recording.time, recording.acc, recording.gyr, min_duration)
    if len(poses) < min_poses:
        raise ImutoolError(f"calibrate imu: {len(poses)} still poses found, at least {min_poses} are needed: "
                           f"rotate the device to a new face or tilt, hold it still for 2 s, and repeat")
    acc_fit = accel.multi_pose(poses, gravity)
    return ImuFit(acc_fit, gyro.from_rotations(recording, acc_fit.calibration, poses, min_poses))
