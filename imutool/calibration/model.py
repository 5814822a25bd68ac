"""The calibration model and its YAML file (DESIGN §5).

accelerometer: corrected = matrix @ (raw - offset)        [m/s²]
gyroscope:     corrected = matrix @ (raw - offset)        [rad/s]   (matrix optional: identity)
magnetometer:  corrected = soft_iron @ (raw - hard_iron)   [µT]
noise:         white-noise densities, random walks, bias instabilities per axis (Allan deviation)

Files are written atomically and merged per section (writing a magnetometer calibration keeps the
accelerometer section already in the file). Loading validates everything and names what is wrong.
"""

from __future__ import annotations

import datetime as _dt
import os
from dataclasses import dataclass, field, replace

import numpy as np

from imutool.errors import ImutoolError

FORMAT = "imutool-calibration"
VERSION = 1
SECTIONS = ("accelerometer", "gyroscope", "magnetometer", "noise")
_EQUATIONS = {
    "accelerometer": "corrected = matrix @ (raw - offset)      [m/s^2]",
    "gyroscope": "corrected = matrix @ (raw - offset)      [rad/s] (no matrix: identity)",
    "magnetometer": "corrected = soft_iron @ (raw - hard_iron) [uT]",
    "noise": "Allan deviation per axis x, y, z: noise_density [unit/sqrt(Hz)], random_walk "
             "[unit/s/sqrt(Hz)], bias_instability [unit]; unit rad/s (gyroscope), m/s^2 (accelerometer)",
}


@dataclass
class AccelCalibration:
    """corrected = matrix @ (raw - offset), m/s²."""
    offset: np.ndarray
    matrix: np.ndarray
    method: str = "six-pose"
    quality: dict = field(default_factory=dict)

    def apply(self, acc: np.ndarray) -> np.ndarray:
        return (np.asarray(acc, float) - self.offset) @ self.matrix.T


@dataclass
class GyroCalibration:
    """corrected = matrix @ (raw - offset), rad/s; ``matrix`` None is the identity (a bias only)."""
    offset: np.ndarray
    quality: dict = field(default_factory=dict)
    matrix: np.ndarray | None = None

    def apply(self, gyr: np.ndarray) -> np.ndarray:
        corrected = np.asarray(gyr, float) - self.offset
        return corrected if self.matrix is None else corrected @ self.matrix.T


@dataclass
class NoiseCalibration:
    """Allan-deviation noise parameters per sensor: {"noise_density", "random_walk", "bias_instability"}
    → (3,) arrays per axis. Gyroscope rad/s/√Hz, rad/s²/√Hz, rad/s; accelerometer m/s²/√Hz, m/s³/√Hz,
    m/s². ``sample_rate`` Hz of the recording measured; a sensor not measured is None."""
    gyroscope: dict | None = None
    accelerometer: dict | None = None
    sample_rate: float = 0.0
    quality: dict = field(default_factory=dict)


@dataclass
class MagCalibration:
    """corrected = soft_iron @ (raw - hard_iron), µT; ``field_strength`` is |corrected| in µT."""
    hard_iron: np.ndarray
    soft_iron: np.ndarray
    field_strength: float
    quality: dict = field(default_factory=dict)

    def apply(self, mag: np.ndarray) -> np.ndarray:
        return (np.asarray(mag, float) - self.hard_iron) @ self.soft_iron.T


@dataclass
class Calibration:
    """Any subset of the three sensor sections, plus free-text ``sensor`` info."""
    accelerometer: AccelCalibration | None = None
    gyroscope: GyroCalibration | None = None
    magnetometer: MagCalibration | None = None
    noise: NoiseCalibration | None = None
    sensor: dict = field(default_factory=dict)
    created: str | None = None

    def apply(self, recording):
        """A new Recording with the calibration applied (the input is not modified)."""
        from imutool.recording import Recording

        acc = self.accelerometer.apply(recording.acc) if self.accelerometer else recording.acc.copy()
        gyr = self.gyroscope.apply(recording.gyr) if self.gyroscope else recording.gyr.copy()
        mag = recording.mag
        if mag is not None:
            mag = self.magnetometer.apply(mag) if self.magnetometer else mag.copy()
        meta = dict(recording.meta, calibrated=True)
        return Recording(recording.time, acc, gyr, mag, recording.mag_time, recording.temperature, meta)

    def merged_into(self, base: "Calibration") -> "Calibration":
        """``base`` with every section that this calibration has replaced by this one's."""
        update = {name: getattr(self, name) for name in SECTIONS if getattr(self, name) is not None}
        sensor = dict(base.sensor, **self.sensor)
        return replace(base, sensor=sensor, **update)

    def to_dict(self) -> dict:
        """The YAML document as plain Python data."""
        doc = {"format": FORMAT, "version": VERSION, "created": self.created or _now()}
        if self.sensor:
            doc["sensor"] = dict(self.sensor)
        if self.accelerometer:
            a = self.accelerometer
            doc["accelerometer"] = {"offset": _list(a.offset), "matrix": _list(a.matrix), "method": a.method,
                                    "quality": _plain(a.quality)}
        if self.gyroscope:
            g = self.gyroscope
            doc["gyroscope"] = {"offset": _list(g.offset)}
            if g.matrix is not None:
                doc["gyroscope"]["matrix"] = _list(g.matrix)
            doc["gyroscope"]["quality"] = _plain(g.quality)
        if self.magnetometer:
            m = self.magnetometer
            doc["magnetometer"] = {"hard_iron": _list(m.hard_iron), "soft_iron": _list(m.soft_iron),
                                   "field_strength": float(m.field_strength), "quality": _plain(m.quality)}
        if self.noise:
            n = self.noise
            doc["noise"] = {sensor: {key: _list(value) for key, value in getattr(n, sensor).items()}
                            for sensor in NOISE_SENSORS if getattr(n, sensor) is not None}
            doc["noise"].update(sample_rate=float(n.sample_rate), quality=_plain(n.quality))
        return doc

    def to_yaml(self) -> str:
        """YAML text with each section's model equation as a comment above it."""
        import yaml

        doc = self.to_dict()
        head = {k: doc[k] for k in ("format", "version", "created", "sensor") if k in doc}
        parts = [yaml.safe_dump(head, sort_keys=False, default_flow_style=False)]
        for name in SECTIONS:
            if name in doc:
                body = yaml.safe_dump({name: doc[name]}, sort_keys=False, default_flow_style=None, width=120)
                parts.append(f"# {name}: {_EQUATIONS[name]}\n{body}")
        return "".join(parts)


def load_calibration(path) -> Calibration:
    """Read and validate a calibration YAML; errors name the file and the field."""
    import yaml

    path = os.fspath(path)
    try:
        with open(path, "r", encoding="utf-8") as stream:
            doc = yaml.safe_load(stream)
    except FileNotFoundError:
        raise ImutoolError(f"{path}: no such calibration file") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        where = getattr(exc, "problem_mark", None)
        line = f" (line {where.line + 1})" if where is not None else ""
        raise ImutoolError(f"{path}: not valid YAML{line}") from None
    return from_dict(doc, path)


def from_dict(doc, source: str = "calibration") -> Calibration:
    """Validate a parsed calibration document and build a :class:`Calibration`."""
    if not isinstance(doc, dict):
        raise ImutoolError(f"{source}: not a calibration file (expected a YAML mapping)")
    if doc.get("format") != FORMAT:
        raise ImutoolError(f"{source}: not an imutool calibration (format: {doc.get('format')!r}, "
                           f"expected {FORMAT!r})")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ImutoolError(f"{source}: version must be an integer, got {version!r}")
    if version > VERSION:
        raise ImutoolError(f"{source}: calibration version {version} is from a newer imutool "
                           f"(this one reads version {VERSION}); upgrade imutool")
    if version < 1:
        raise ImutoolError(f"{source}: unknown calibration version {version}")
    if not any(name in doc for name in SECTIONS):
        raise ImutoolError(f"{source}: no accelerometer, gyroscope or magnetometer section")
    cal = Calibration(sensor=dict(doc.get("sensor") or {}), created=_text(doc.get("created")))
    if "accelerometer" in doc:
        sec = _section(doc, "accelerometer", source)
        matrix = _array(sec, "matrix", (3, 3), source, "accelerometer")
        if np.linalg.det(matrix) <= 0:
            raise ImutoolError(f"{source}: accelerometer.matrix is singular or mirrors the axes (det <= 0)")
        cal.accelerometer = AccelCalibration(_array(sec, "offset", (3,), source, "accelerometer"), matrix,
                                             str(sec.get("method", "six-pose")), dict(sec.get("quality") or {}))
    if "gyroscope" in doc:
        sec = _section(doc, "gyroscope", source)
        cal.gyroscope = GyroCalibration(_array(sec, "offset", (3,), source, "gyroscope"),
                                        dict(sec.get("quality") or {}), _gyro_matrix(sec, source))
    if "magnetometer" in doc:
        sec = _section(doc, "magnetometer", source)
        soft = _array(sec, "soft_iron", (3, 3), source, "magnetometer")
        if np.any(np.linalg.eigvalsh((soft + soft.T) / 2) <= 0):
            raise ImutoolError(f"{source}: magnetometer.soft_iron is not positive definite")
        strength = sec.get("field_strength")
        if not isinstance(strength, (int, float)) or not np.isfinite(strength) or strength <= 0:
            raise ImutoolError(f"{source}: magnetometer.field_strength must be a positive number of µT, "
                               f"got {strength!r}")
        cal.magnetometer = MagCalibration(_array(sec, "hard_iron", (3,), source, "magnetometer"), soft,
                                          float(strength), dict(sec.get("quality") or {}))
    if "noise" in doc:
        cal.noise = _noise(_section(doc, "noise", source), source)
    return cal


NOISE_SENSORS = ("gyroscope", "accelerometer")
NOISE_KEYS = ("noise_density", "random_walk", "bias_instability")


def _gyro_matrix(sec, source):
    if "matrix" not in sec:
        return None
    matrix = _array(sec, "matrix", (3, 3), source, "gyroscope")
    if np.linalg.det(matrix) <= 0:
        raise ImutoolError(f"{source}: gyroscope.matrix is singular or mirrors the axes (det <= 0)")
    return matrix


def _noise(sec, source) -> NoiseCalibration:
    parts = {}
    for sensor in NOISE_SENSORS:
        if sensor in sec:
            sub = _section(sec, sensor, source)
            parts[sensor] = {key: _array(sub, key, (3,), source, f"noise.{sensor}") for key in NOISE_KEYS}
    rate = sec.get("sample_rate")
    if not isinstance(rate, (int, float)) or isinstance(rate, bool) or not np.isfinite(rate) or rate <= 0:
        raise ImutoolError(f"{source}: noise.sample_rate must be a positive number of Hz, got {rate!r}")
    return NoiseCalibration(parts.get("gyroscope"), parts.get("accelerometer"), float(rate),
                            dict(sec.get("quality") or {}))


def save_calibration(calibration: Calibration, path, merge: bool = True) -> Calibration:
    """Write atomically; with ``merge`` keep the sections of an existing file that ``calibration`` lacks.

    Returns what was written. An existing file that does not validate is an error (it is not overwritten).
    """
    from imutool.fileio import atomic_output

    path = os.fspath(path)
    if merge and path != "-" and os.path.exists(path):
        calibration = calibration.merged_into(load_calibration(path))
    calibration = replace(calibration, created=_now())
    with atomic_output(path, "w") as stream:
        stream.write(calibration.to_yaml())
    return calibration


def _section(doc, name, source) -> dict:
    sec = doc[name]
    if not isinstance(sec, dict):
        raise ImutoolError(f"{source}: {name} must be a mapping")
    return sec


def _array(sec, key, shape, source, name) -> np.ndarray:
    if key not in sec:
        raise ImutoolError(f"{source}: {name}.{key} is missing")
    try:
        value = np.array(sec[key], dtype=float)
    except (TypeError, ValueError):
        raise ImutoolError(f"{source}: {name}.{key} must be numbers, got {sec[key]!r}") from None
    if value.shape != shape:
        raise ImutoolError(f"{source}: {name}.{key} must have shape {shape}, got {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ImutoolError(f"{source}: {name}.{key} contains a non-finite value")
    return value


def _list(array) -> list:
    return np.asarray(array, float).tolist()


def _plain(value):
    """numpy scalars/arrays inside quality dicts → plain Python for YAML."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _text(value):
    return None if value is None else str(value)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")
