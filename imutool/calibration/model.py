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
#: the key of each section's sensor in ``Recording.meta["device_ids"]`` and ``sensor.device_ids``
DEVICE_ID_KEYS = {"accelerometer": "acc", "gyroscope": "gyro", "magnetometer": "mag"}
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
        """``base`` with every section that this calibration has replaced by this one's (``sensor`` info
        merged key by key, ``sensor.device_ids`` id by id: a magnetometer fit keeps the IMU's ids)."""
        update = {name: getattr(self, name) for name in SECTIONS if getattr(self, name) is not None}
        sensor = dict(base.sensor, **self.sensor)
        ids = {**(base.sensor.get("device_ids") or {}), **(self.sensor.get("device_ids") or {})}
        if ids:
            sensor["device_ids"] = ids
        return replace(base, sensor=sensor, **update)

    def with_device_ids(self, meta: dict) -> "Calibration":
        """This calibration with ``sensor.device_ids`` taken from a recording's ``meta["device_ids"]``
        ({"mag"|"acc"|"gyro": int}, filled by the ULog/DataFlash readers): the ids of the sensors it has a
        section for (PX4 export writes them as CAL_MAG0_ID … without --device-id). Unchanged without ids."""
        known = (meta or {}).get("device_ids") or {}
        ids = {key: int(known[key]) for section, key in DEVICE_ID_KEYS.items()
               if getattr(self, section) is not None and _is_id(known.get(key))}
        if not ids:
            return self
        return replace(self, sensor=dict(self.sensor, device_ids={**(self.sensor.get("device_ids") or {}), **ids}))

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


#: Hostile-input bounds (docs/decisions.md, "Hostile input"): a calibration file is a few KB of ~60 YAML
#: nodes, 4 levels deep, with short strings and values of order 1 (matrices) to 1000 (offsets).
MAX_FILE_BYTES = 1_000_000
MAX_NODES = 10_000          # YAML nodes after alias expansion (an alias bomb expands exponentially)
MAX_DEPTH = 20              # nested mappings/sequences
MAX_STRING = 10_000         # characters in one scalar
MAX_VALUE = 1e6             # |offset|, |matrix element|, field strength, noise values


def load_calibration(path) -> Calibration:
    """Read and validate a calibration YAML; errors name the file and the field.

    Files over :data:`MAX_FILE_BYTES`, deeper than :data:`MAX_DEPTH`, expanding (through aliases) to more
    than :data:`MAX_NODES` nodes or with a string over :data:`MAX_STRING` characters are refused before
    they are built, in time linear in the file's size."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as stream:
            data = stream.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ImutoolError(f"{path}: no such calibration file") from None
    except OSError as exc:
        raise ImutoolError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if len(data) > MAX_FILE_BYTES:
        raise ImutoolError(f"{path}: larger than {MAX_FILE_BYTES // 1_000_000} MB, not a calibration file")
    return from_dict(_parse_yaml(data, path), path)


def _parse_yaml(data: bytes, source: str):
    """The YAML document in ``data``, after a streaming check of its size, depth and aliases."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        text = data.decode("utf-8")
        _check_events(yaml.parse(text, Loader=loader), source)
        return yaml.load(text, Loader=loader)
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        where = getattr(exc, "problem_mark", None)
        line = f" (line {where.line + 1})" if where is not None else ""
        raise ImutoolError(f"{source}: not valid YAML{line}") from None


def _check_events(events, source: str) -> None:
    """Refuse deep nesting, long strings and alias expansion beyond the bounds, from the parser's events
    (no document is built: the cost is linear in the file, whatever its aliases would expand to)."""
    import yaml

    expanded = {}            # anchor -> node count of its (finished) node
    open_nodes = []          # [node count so far, anchor] of each unfinished sequence/mapping

    def finish(count, anchor, event):
        if anchor is not None:
            expanded[anchor] = count
        if open_nodes:
            open_nodes[-1][0] += count
            if open_nodes[-1][0] > MAX_NODES:
                raise ImutoolError(f"{source}: more than {MAX_NODES} YAML nodes after expanding aliases "
                                   f"(line {event.start_mark.line + 1}), not a calibration file")

    for event in events:
        if isinstance(event, (yaml.SequenceStartEvent, yaml.MappingStartEvent)):
            open_nodes.append([1, event.anchor])
            if len(open_nodes) > MAX_DEPTH:
                raise ImutoolError(f"{source}: nested more than {MAX_DEPTH} levels deep "
                                   f"(line {event.start_mark.line + 1}), not a calibration file")
        elif isinstance(event, (yaml.SequenceEndEvent, yaml.MappingEndEvent)):
            count, anchor = open_nodes.pop()
            finish(count, anchor, event)
        elif isinstance(event, yaml.ScalarEvent):
            if len(event.value) > MAX_STRING:
                raise ImutoolError(f"{source}: a value longer than {MAX_STRING} characters "
                                   f"(line {event.start_mark.line + 1})")
            finish(1, event.anchor, event)
        elif isinstance(event, yaml.AliasEvent):
            if event.anchor not in expanded:
                raise ImutoolError(f"{source}: alias *{event.anchor} (line {event.start_mark.line + 1}) "
                                   f"refers to no complete node before it")
            finish(expanded[event.anchor], None, event)


def from_dict(doc, source: str = "calibration") -> Calibration:
    """Validate a parsed calibration document and build a :class:`Calibration`."""
    if not isinstance(doc, dict):
        raise ImutoolError(f"{source}: not a calibration file (expected a YAML mapping)")
    if doc.get("format") != FORMAT:
        raise ImutoolError(f"{source}: not an imutool calibration (format: {_short(doc.get('format'))}, "
                           f"expected {FORMAT!r})")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ImutoolError(f"{source}: version must be an integer, got {_short(version)}")
    if version > VERSION:
        raise ImutoolError(f"{source}: calibration version {version} is from a newer imutool "
                           f"(this one reads version {VERSION}); upgrade imutool")
    if version < 1:
        raise ImutoolError(f"{source}: unknown calibration version {version}")
    if not any(name in doc for name in SECTIONS):
        raise ImutoolError(f"{source}: no accelerometer, gyroscope or magnetometer section")
    _check_types(doc, source)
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
    if merge and path != "-" and os.path.isfile(path):   # a regular file (or a link to one), not /dev/null
        calibration = calibration.merged_into(load_calibration(path))
    calibration = replace(calibration, created=_now())
    with atomic_output(path, "w") as stream:
        stream.write(calibration.to_yaml())
    return calibration


def _check_types(doc, source) -> None:
    """The types of the free-form and scalar keys, before any section is built: ``sensor`` and every
    ``quality`` mappings, sections mappings, ``method`` text, ``field_strength`` and ``noise.sample_rate``
    numbers of at most MAX_VALUE. (Arrays are checked where they are read, by :func:`_array`.)"""
    _mapping(doc, "sensor", source)
    sections = [(name, None, doc) for name in SECTIONS + ("noise",) if doc.get(name) is not None]
    if isinstance(doc.get("noise"), dict):
        sections += [(name, "noise", doc["noise"]) for name in ("gyroscope", "accelerometer")
                     if doc["noise"].get(name) is not None]
    for name, parent, holder in sections:
        _mapping(_section(holder, name, source, parent), "quality", source, _key(parent, name))
    accelerometer, magnetometer, noise = (doc.get(name) or {} for name in ("accelerometer", "magnetometer", "noise"))
    if "method" in accelerometer:
        _string(accelerometer, "method", "six-pose", source, "accelerometer")
    if "field_strength" in magnetometer:
        _number(magnetometer, "field_strength", source, "magnetometer", "a positive number of µT")
    if "sample_rate" in noise:
        _number(noise, "sample_rate", source, "noise", "a positive number of Hz")


def _section(doc, name, source, parent=None) -> dict:
    sec = doc[name]
    if not isinstance(sec, dict):
        raise ImutoolError(f"{source}: {_key(parent, name)} must be a mapping, got {_short(sec)}")
    return sec


def _mapping(sec, key, source, name=None) -> dict:
    """An optional free-form mapping (``sensor``, ``quality``): {} when absent."""
    value = sec.get(key)
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ImutoolError(f"{source}: {_key(name, key)} must be a mapping, got {_short(value)}")
    return dict(value)


def _string(sec, key, default, source, name) -> str:
    value = sec.get(key, default)
    if not isinstance(value, (str, int, float)) or isinstance(value, bool):
        raise ImutoolError(f"{source}: {name}.{key} must be text, got {_short(value)}")
    return str(value)


def _number(sec, key, source, name, what) -> float:
    value = _float(sec.get(key))
    if value is None or not abs(value) <= MAX_VALUE:
        raise ImutoolError(f"{source}: {name}.{key} must be {what} (at most {MAX_VALUE:g}), "
                           f"got {_short(sec.get(key))}")
    return value


def _array(sec, key, shape, source, name) -> np.ndarray:
    """``sec[key]`` as a float array of ``shape``: nested lists of finite numbers of at most MAX_VALUE."""
    if key not in sec:
        raise ImutoolError(f"{source}: {name}.{key} is missing")
    value = sec[key]
    rows = value if len(shape) == 2 and isinstance(value, list) else [value]
    width = shape[-1]
    if (len(shape) == 2 and len(rows) != shape[0]) or not all(
            isinstance(row, list) and len(row) == width for row in rows):
        raise ImutoolError(f"{source}: {name}.{key} must have shape {shape}, got {_short(value)}")
    numbers = [[_float(x) for x in row] for row in rows]
    if any(x is None for row in numbers for x in row):
        raise ImutoolError(f"{source}: {name}.{key} must be numbers, got {_short(value)}")
    bad = [x for row in numbers for x in row if not abs(x) <= MAX_VALUE]   # also NaN
    if bad:
        raise ImutoolError(f"{source}: {name}.{key} contains a non-finite value or one beyond "
                           f"±{MAX_VALUE:g} ({bad[0]!r})")
    return np.array(numbers if len(shape) == 2 else numbers[0], dtype=float)


def _float(x) -> float | None:
    """A YAML number as a float (inf for an int beyond float range); also text such as '1e-3', which
    YAML 1.1 reads as a string (no dot); None for anything else."""
    if isinstance(x, bool):
        return None
    if isinstance(x, int):
        return float(x) if abs(x) < 2 ** 1023 else float("inf")
    if isinstance(x, (float, str)):
        try:
            return float(x)
        except ValueError:
            return None
    return None


def _key(parent, key) -> str:
    return key if parent is None else f"{parent}.{key}"


def _short(value, limit: int = 60) -> str:
    """repr of a YAML value for an error message, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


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


def _is_id(value) -> bool:
    """A device id: an integer (numpy's too), not a bool."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).strftime("%Y-%m-%dT%H:%M:%SZ")
