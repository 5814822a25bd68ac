"""WitMotion WT901 binary packets: ``0x55, type, 4 × int16 little-endian, sum of the first 10 bytes & 0xFF``.

Types used (WT901 manual): 0x50 time (YY MM DD hh mm ss, ms), 0x51 acc v/32768·16·g with g = 9.8 m/s²
(the manual's g) + temperature /100 °C, 0x52 gyro v/32768·2000 °/s, 0x54 mag counts. Other types
(0x53 angles, 0x59 quaternion, …) are checked and ignored. One sample is one group that starts at 0x51
and holds 0x52 (and 0x54 when the device sends mag); a group whose 0x54 was lost is a sample without
mag, one whose 0x52 was lost is rejected. Magnetometer counts are taken as mG (0.1 µT),
the unit WitMotion's later manuals give; ``mag_unit`` overrides it.
"""

from __future__ import annotations

import datetime
import struct

from imutool import units
from imutool.devices.base import Parser, Sample

HEADER = 0x55
SIZE = 11
MANUAL_G = 9.8
ACC_SCALE = 16.0 * MANUAL_G / 32768.0          # m/s² per count
GYR_SCALE = 2000.0 / 32768.0 * units.factor("gyr", "deg/s")  # rad/s per count
KNOWN_TYPES = frozenset(range(0x50, 0x5B))
_INT16X4 = struct.Struct("<4h")


def checksum(packet: bytes) -> int:
    """The WitMotion checksum of the first 10 bytes of a packet."""
    return sum(packet[:10]) & 0xFF


class WitMotionParser(Parser):
    name = "witmotion"
    time_resolution = 0.001          # 0x50 time packets count milliseconds

    def __init__(self, mag_unit: str = "mG"):
        super().__init__()
        self.mag_scale = units.factor("mag", mag_unit)
        self.raw_units = {"acc": "int16/32768*16*9.8 m/s^2", "gyr": "int16/32768*2000 deg/s",
                          "mag": f"counts (taken as {mag_unit})", "temperature": "int16/100 degC"}
        self._buffer = b""
        self._synced = False
        self._group: dict | None = None
        self._time: float | None = None
        self._has_mag = None       # does each group carry a 0x54? learnt from the first full group

    def feed(self, data: bytes) -> list[Sample]:
        buf = self._buffer + data
        samples = []
        i, n = 0, len(buf)
        while n - i >= SIZE:
            if buf[i] != HEADER or buf[i + 1] not in KNOWN_TYPES:
                j = buf.find(HEADER, i + 1)
                skip = (j if j >= 0 else n) - i
                self._lost(skip)
                i += skip
                continue
            packet = buf[i:i + SIZE]
            if checksum(packet) != packet[10]:
                if self._synced:
                    self.rejected["checksum error"] += 1
                    self._synced = False
                else:
                    self.rejected["garbage bytes"] += 1
                i += 1
                continue
            self._synced = True
            i += SIZE
            sample = self._packet(packet[1], packet[2:10])
            if sample is not None:
                samples.append(sample)
        self._buffer = buf[i:]
        return samples

    def flush(self) -> list[Sample]:
        done = self._finish()
        if self._buffer:
            self.rejected["partial last packet"] += 1
            self._buffer = b""
        return [done] if done is not None else []

    def _lost(self, count: int) -> None:
        self._synced = False
        self.rejected["garbage bytes"] += count

    def _packet(self, kind: int, payload: bytes) -> Sample | None:
        v = _INT16X4.unpack(payload)
        if kind == 0x50:
            self._time = _device_time(payload)
            return None
        if kind == 0x51:
            if self._group is not None and self._has_mag is None:
                self._has_mag = "mag" in self._group
            done = self._finish()
            self._group = {"acc": tuple(x * ACC_SCALE for x in v[:3]), "temperature": v[3] / 100.0,
                           "time": self._time}
            self._time = None
            return done
        if self._group is None:
            if kind in (0x52, 0x54):
                self.rejected["packet outside a group"] += 1
            return None
        if kind == 0x52:
            self._group["gyr"] = tuple(x * GYR_SCALE for x in v[:3])
        elif kind == 0x54:
            self._group["mag"] = tuple(x * self.mag_scale for x in v[:3])
            self._has_mag = True
        if "gyr" in self._group and ("mag" in self._group or self._has_mag is False):
            return self._finish()
        return None

    def _finish(self) -> Sample | None:
        group, self._group = self._group, None
        if group is None:
            return None
        if "gyr" not in group:
            self.rejected["incomplete group"] += 1
            return None
        return Sample(group["time"], group["acc"], group["gyr"], group.get("mag"), group["temperature"])


def _device_time(payload: bytes) -> float | None:
    """Seconds since the epoch from a 0x50 time packet (None when the device clock is not set)."""
    yy, mm, dd, hh, mi, ss = payload[:6]
    ms = payload[6] | payload[7] << 8
    try:
        when = datetime.datetime(2000 + yy, mm, dd, hh, mi, ss, ms * 1000, tzinfo=datetime.timezone.utc)
    except ValueError:
        return None
    return when.timestamp()
