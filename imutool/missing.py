"""Samples with NaN values (a sensor that sent nothing, a driver's placeholder): counted, located and dropped
before a calibration fit, which needs finite samples, instead of refusing the whole file."""

from __future__ import annotations

import warnings

import numpy as np

from imutool.recording import Recording

_NAMES = {"acc": "accelerometer", "gyr": "gyroscope", "mag": "magnetometer"}


class DroppedSamplesWarning(UserWarning):
    """Samples with NaN were dropped before a fit; the message says how many and when."""


def drop_nan(recording: Recording, sensors=("acc", "gyr"), name: str = "") -> Recording:
    """``recording`` without the IMU samples in which any of ``sensors`` ('acc', 'gyr') has a NaN and, with
    'mag' in ``sensors``, without the magnetometer samples that have one. One :class:`DroppedSamplesWarning`
    per sensor says how many samples went and between which times (s). No NaN: ``recording`` itself."""
    imu = [key for key in sensors if key in ("acc", "gyr")]
    keep = np.ones(len(recording.time), dtype=bool)
    for key in imu:
        bad = np.isnan(getattr(recording, key)).any(axis=1)
        _note(name, key, bad, recording.time)
        keep &= ~bad
    mag, mag_time = recording.mag, recording.mag_time
    if "mag" in sensors and recording.has_mag:
        bad = np.isnan(mag).any(axis=1)
        if bad.any():
            _note(name, "mag", bad, mag_time)
            mag, mag_time = mag[~bad], mag_time[~bad]
    if keep.all() and mag is recording.mag:
        return recording
    temperature = None if recording.temperature is None else recording.temperature[keep]
    return Recording(recording.time[keep], recording.acc[keep], recording.gyr[keep], mag, mag_time, temperature,
                     dict(recording.meta, dropped_nan=True))


def _note(name: str, key: str, bad: np.ndarray, time: np.ndarray) -> None:
    count = int(bad.sum())
    if not count or count == len(bad):   # all NaN: the fit's own check says the sensor is missing
        return
    when = time[bad]
    where = f"{name}: " if name else ""
    warnings.warn(f"{where}dropped {count} of {len(bad)} {_NAMES[key]} samples with NaN (t = {when[0]:.6g} s to "
                  f"{when[-1]:.6g} s) before the fit", DroppedSamplesWarning, stacklevel=3)
