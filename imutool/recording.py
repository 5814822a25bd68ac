"""Recording: the in-memory data model every part of imutool shares (DESIGN §3).

Units: time s (float64), acc m/s² (specific force), gyr rad/s, mag µT, temperature °C.
All sensor axes are in the sensor frame (the accelerometer's axes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from imutool.errors import ImutoolError


def _as_array(name: str, value, columns: int | None) -> np.ndarray:
    try:
        array = np.ascontiguousarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ImutoolError(f"Recording.{name}: not numeric ({exc})") from None
    if columns is None:
        if array.ndim != 1:
            raise ImutoolError(f"Recording.{name}: expected shape (N,), got {array.shape}")
    elif array.ndim != 2 or array.shape[1] != columns:
        raise ImutoolError(f"Recording.{name}: expected shape (N, {columns}), got {array.shape}")
    return array


def _check_time(name: str, time: np.ndarray) -> None:
    if not np.isfinite(time.sum()):   # the cheap test (no (N,) temporary); on failure, look closer
        bad = np.flatnonzero(~np.isfinite(time))
        if bad.size:
            raise ImutoolError(f"Recording.{name}: non-finite timestamp at sample {bad[0]}")
    if len(time) > 1 and (time[1:] < time[:-1]).any():
        i = np.flatnonzero(time[1:] < time[:-1])[0] + 1
        raise ImutoolError(
            f"Recording.{name}: time goes backwards at sample {i} ({time[i - 1]:.9g} s -> {time[i]:.9g} s)")


#: |value| beyond any sensor's range, per quantity in imutool's units (docs/decisions.md, "Hostile input").
#: Generous on purpose: the check is for corrupt numbers (1e165), not for a wrong unit option.
#: acc: shock accelerometers reach ±2000 g (≈ 2e4 m/s²); 1e5 m/s² ≈ 10,000 g.
#: gyr: MEMS gyroscopes reach ±35 rad/s (2000 °/s), a few ±70; 1e4 rad/s still admits a deg/s log read as rad/s.
#: mag: sensors reach ±1600 µT (16 G); 1e5 µT admits raw QMC5883L/HMC5883L counts (≤ 32768).
#: temperature: die temperatures are -40…125 °C; 1000 °C.
VALUE_LIMITS = {"acc": 1e5, "gyr": 1e4, "mag": 1e5, "temperature": 1e3}
_UNITS = {"acc": "m/s²", "gyr": "rad/s", "mag": "µT", "temperature": "°C"}
_COLUMNS = {"acc": ("ax", "ay", "az"), "gyr": ("gx", "gy", "gz"), "mag": ("mx", "my", "mz")}


def _check_values(name: str, values: np.ndarray, time: np.ndarray) -> None:
    """No ±inf, and |value| <= VALUE_LIMITS[name] (NaN, a missing sample, passes); the error names the
    sample, its time and the column."""
    limit = VALUE_LIMITS[name]
    if values.size == 0:
        return
    high, low = np.fmax.reduce(values, axis=None), np.fmin.reduce(values, axis=None)   # NaN ignored
    if not (high > limit or low < -limit):      # the cheap test, no (N, 3) temporary
        return
    bad = np.argwhere(np.abs(values) > limit)[0]
    row, value = int(bad[0]), float(values[tuple(bad)])
    column = f" column {_COLUMNS[name][bad[1]]}" if name in _COLUMNS else ""
    where = f"at sample {row}{column} (t = {time[row]:.9g} s)"
    if np.isinf(value):
        raise ImutoolError(f"Recording.{name}: infinite value {where} (use NaN for a missing sample)")
    hint = f" (a corrupt number, or a wrong --{name}-unit?)" if name in _COLUMNS else ""
    raise ImutoolError(f"Recording.{name}: value {value:.6g} {where} is beyond ±{limit:g} {_UNITS[name]}, "
                       f"the range of any sensor{hint}")


@dataclass(eq=False)
class Recording:
    """IMU samples at ``time`` and, optionally, magnetometer samples at their own ``mag_time``.

    ``acc``/``gyr``: (N, 3); NaN marks a sensor missing from a sample. ``mag``: (M, 3) at ``mag_time`` (M,).
    ``temperature``: optional (N,). ``meta``: what the device really sent (device, port, protocol,
    raw units, notes). Validated on construction; arrays are contiguous float64.
    """

    time: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray | None = None
    mag_time: np.ndarray | None = None
    temperature: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.time = _as_array("time", self.time, None)
        self.acc = _as_array("acc", self.acc, 3)
        self.gyr = _as_array("gyr", self.gyr, 3)
        n = len(self.time)
        for name in ("acc", "gyr"):
            if len(getattr(self, name)) != n:
                raise ImutoolError(f"Recording.{name}: {len(getattr(self, name))} samples but time has {n}")
        _check_time("time", self.time)
        for name in ("acc", "gyr"):
            _check_values(name, getattr(self, name), self.time)
        if (self.mag is None) != (self.mag_time is None):
            raise ImutoolError("Recording: mag and mag_time must be given together")
        if self.mag is not None:
            self.mag = _as_array("mag", self.mag, 3)
            self.mag_time = _as_array("mag_time", self.mag_time, None)
            if len(self.mag) != len(self.mag_time):
                raise ImutoolError(
                    f"Recording.mag: {len(self.mag)} samples but mag_time has {len(self.mag_time)}")
            _check_time("mag_time", self.mag_time)
            _check_values("mag", self.mag, self.mag_time)
        if self.temperature is not None:
            self.temperature = _as_array("temperature", self.temperature, None)
            if len(self.temperature) != n:
                raise ImutoolError(f"Recording.temperature: {len(self.temperature)} samples but time has {n}")
            _check_values("temperature", self.temperature, self.time)
        self.meta = dict(self.meta or {})

    def __len__(self) -> int:
        return len(self.time)

    def __repr__(self) -> str:
        mag = f", {len(self.mag_time)} mag samples" if self.has_mag else ""
        return f"<Recording {len(self)} samples, {self.duration:.3f} s{mag}>"

    @property
    def has_mag(self) -> bool:
        """True when the recording has at least one magnetometer sample."""
        return self.mag is not None and len(self.mag) > 0

    @property
    def duration(self) -> float:
        """Seconds from the first to the last IMU sample (0 for fewer than two)."""
        return float(self.time[-1] - self.time[0]) if len(self.time) > 1 else 0.0

    @property
    def rate(self) -> float:
        """Median IMU sample rate in Hz (NaN for fewer than two distinct timestamps)."""
        return median_rate(self.time)

    @property
    def mag_rate(self) -> float:
        """Median magnetometer sample rate in Hz (NaN without magnetometer)."""
        return median_rate(self.mag_time) if self.has_mag else float("nan")

    @property
    def mag_shares_time(self) -> bool:
        """True when every IMU sample has a magnetometer sample with the same timestamp, and no other."""
        return self.has_mag and len(self.mag_time) == len(self.time) and np.array_equal(self.mag_time, self.time)

    def slice(self, t0: float | None = None, t1: float | None = None) -> "Recording":
        """The samples with ``t0 <= time < t1`` (either bound may be None); mag sliced the same way."""
        keep = _window(self.time, t0, t1)
        mag = mag_time = None
        if self.mag is not None:
            mkeep = _window(self.mag_time, t0, t1)
            mag, mag_time = self.mag[mkeep], self.mag_time[mkeep]
        temperature = None if self.temperature is None else self.temperature[keep]
        return Recording(self.time[keep], self.acc[keep], self.gyr[keep], mag, mag_time, temperature,
                         dict(self.meta))

    def mag_index(self) -> np.ndarray:
        """(N,) index of the magnetometer sample in force at each IMU time (-1 before the first, or no mag):
        the latest with ``mag_time <= time``; row i itself when both sensors share their timestamps."""
        if not self.has_mag:
            return np.full(len(self.time), -1)
        if self.mag_shares_time:
            return np.arange(len(self.time))
        return np.searchsorted(self.mag_time, self.time, side="right") - 1

    def mag_held(self) -> np.ndarray:
        """(N, 3) magnetometer value in force at each IMU time (zero-order hold; NaN before the first).

        Never invents samples: each IMU sample gets the sample of :meth:`mag_index`.
        """
        if self.mag_shares_time:
            return self.mag.copy()
        index = self.mag_index()
        held = np.full((len(self.time), 3), np.nan)
        ok = index >= 0
        if ok.any():
            held[ok] = self.mag[index[ok]]
        return held


def _window(time: np.ndarray, t0, t1) -> np.ndarray:
    keep = np.ones(len(time), dtype=bool)
    if t0 is not None:
        keep &= time >= t0
    if t1 is not None:
        keep &= time < t1
    return keep


def median_rate(time: np.ndarray) -> float:
    """Median sample rate (Hz) from the positive time steps of ``time`` (NaN when there are none)."""
    steps = np.diff(time)
    steps = steps[steps > 0]
    return float(1.0 / np.median(steps)) if steps.size else float("nan")
