"""PJRC MotionCal / Adafruit ``Raw:`` and ``Uni:`` lines.

- ``Raw:`` with 9 integers (Adafruit ``calibration.ino``): acc int(a·8192/9.8) for a in m/s²,
  gyro int(ω·16) for ω in °/s, mag int(B·10) for B in µT.
- ``Raw:`` with floats (Adafruit ``calibrated_orientation.ino``): acc m/s², gyro °/s, mag µT.
- ``Uni:`` with 9 floats: acc m/s², gyro rad/s, mag µT (SI).

``calibration.ino`` prints a ``Raw:`` line and then the same sample as a ``Uni:`` line: such a pair is
one sample, taken from the ``Uni:`` line (SI, rounded rather than truncated). A ``Raw:`` line not followed
by ``Uni:`` is a sample of its own. There are no device timestamps.
"""

from __future__ import annotations

import re

from imutool import units
from imutool.devices.base import LineParser, Sample

#: The sketch's own gravity constant (its counts are int(a * 8192 / 9.8)).
SKETCH_G = 9.8
_INTEGER = re.compile(r"[-+]?\d+$")
_DEG = units.factor("gyr", "deg/s")
RAW_INT_SCALE = (SKETCH_G / 8192.0, _DEG / 16.0, 0.1)
RAW_FLOAT_SCALE = (1.0, _DEG, 1.0)
UNI_SCALE = (1.0, 1.0, 1.0)


class MotionCalParser(LineParser):
    name = "motioncal"

    def __init__(self):
        super().__init__()
        self._held: Sample | None = None   # a Raw: sample waiting to see whether a Uni: line follows
        self.raw_units = {}

    def line(self, text: str) -> Sample | None:
        kind, _, rest = text.partition(":")
        if kind not in ("Raw", "Uni") or not _:
            out, self._held = self._held, None
            self.rejected["other line"] += 1
            return out
        fields = [f for f in re.split(r"[,\s]+", rest) if f]
        if len(fields) != 9:
            self.rejected["wrong field count"] += 1
            return None
        try:
            values = [float(f) for f in fields]
        except ValueError:
            self.rejected["bad number"] += 1
            return None
        if kind == "Uni":
            self._held = None      # the Raw: line just before was this same sample
            self.raw_units.setdefault("Uni", "acc m/s^2, gyr rad/s, mag uT")
            return _sample(values, UNI_SCALE)
        if all(_INTEGER.match(f) for f in fields):
            scale = RAW_INT_SCALE
            self.raw_units.setdefault("Raw", "integers: acc a*8192/9.8, gyr deg/s*16, mag uT*10")
        else:
            scale = RAW_FLOAT_SCALE
            self.raw_units.setdefault("Raw", "floats: acc m/s^2, gyr deg/s, mag uT")
        out, self._held = self._held, _sample(values, scale)
        return out

    def flush(self) -> list[Sample]:
        super().flush()
        out, self._held = self._held, None
        return [out] if out is not None else []


def _sample(values: list[float], scale: tuple) -> Sample:
    a, g, m = scale
    return Sample(None, tuple(v * a for v in values[0:3]), tuple(v * g for v in values[3:6]),
                  tuple(v * m for v in values[6:9]))
