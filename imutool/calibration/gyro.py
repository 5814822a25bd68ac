"""Gyroscope bias from a still period: corrected = raw − offset, rad/s.

The longest still segment (:mod:`~imutool.calibration.stillness`) gives the bias (its mean) and the noise
(its per-axis standard deviation). A recording without a long enough still period is refused. With a
magnetometer, a slow steady turn (which the gyro alone cannot tell from a bias) is refused as well.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imutool.calibration import stillness
from imutool.calibration.model import GyroCalibration
from imutool.calibration.quality import FAIR, Verdict, check_samples
from imutool.errors import ImutoolError

MIN_DURATION = 2.0        # s of stillness needed
MAX_MAG_TURN = 2.0        # degrees the field direction may turn during the still period


@dataclass
class GyroFit:
    calibration: GyroCalibration
    verdict: Verdict
    segment: stillness.Segment


def calibrate(recording, min_duration: float = MIN_DURATION) -> GyroFit:
    """Bias and noise of ``recording``'s gyroscope from its longest still period."""
    time = recording.time
    gyr = check_samples(recording.gyr, "gyroscope", time, minimum=3)
    acc = check_samples(recording.acc, "accelerometer", time, minimum=3)
    segments = stillness.still_segments(time, acc, gyr, min_duration=0.0)
    if not segments or max(s.duration for s in segments) < min_duration:
        longest = max(segments, key=lambda s: s.duration) if segments else None
        seen = (f"the longest still period is {longest.duration:.1f} s at t = {longest.t0:.1f} s"
                if longest else "it never stood still")
        raise ImutoolError(f"gyroscope: the device moved: {seen}; at least {min_duration:g} s without "
                           f"motion are needed: put it down on a solid surface and record again")
    seg = max(segments, key=lambda s: s.duration)
    verdict = Verdict()
    turn = _mag_turn_deg(recording, seg)
    if turn is not None and turn > MAX_MAG_TURN:
        raise ImutoolError(f"gyroscope: the device turned slowly during the still period t = {seg.t0:.1f}–"
                           f"{seg.t1:.1f} s (the magnetic field turned by {turn:.1f}°): keep it still")
    if seg.duration < 0.5 * recording.duration:
        verdict.add(FAIR, f"used the still period t = {seg.t0:.1f}–{seg.t1:.1f} s; the device moved during "
                          f"the rest of the recording")
    quality = {
        "samples": seg.samples,
        "duration": round(seg.duration, 3),
        "t0": round(seg.t0, 3),
        "t1": round(seg.t1, 3),
        "noise_std": seg.gyr_std.tolist(),
        "bias_std": (seg.gyr_std / np.sqrt(seg.samples)).tolist(),
    }
    if turn is not None:
        quality["mag_turn_deg"] = round(turn, 3)
    quality.update(verdict.to_dict())
    return GyroFit(GyroCalibration(seg.gyr_mean.copy(), quality), verdict, seg)


def _mag_turn_deg(recording, seg):
    """Angle (degrees) between the mean field direction in the first and last fifth of the segment."""
    if not recording.has_mag:
        return None
    inside = (recording.mag_time >= seg.t0) & (recording.mag_time <= seg.t1)
    mag = recording.mag[inside]
    mag = mag[np.all(np.isfinite(mag), axis=1)]
    if len(mag) < 10:
        return None
    fifth = max(2, len(mag) // 5)
    first, last = mag[:fifth].mean(axis=0), mag[-fifth:].mean(axis=0)
    cosine = first @ last / (np.linalg.norm(first) * np.linalg.norm(last))
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))
