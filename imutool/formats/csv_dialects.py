"""CSV dialects recognised by their header: which column holds which sensor axis, and in which unit.

``recognise(fields, file_name)`` returns a :class:`Dialect`: a map of imutool names (time, ax … mz) to
header names, the units of those columns (time/acc/gyr/mag) and the dialect's name, which ``info``
shows. The dialects, tried in this order:

======================  ===========================================================================
imutool                 ``time,ax,ay,az,gx,gy,gz,mx,my,mz`` (any complete triple; SI units)
rostopic echo -p        ``%time,field.header.stamp,…,field.angular_velocity.x,…,field.linear_acceleration.x``
                        (sensor_msgs/Imu, stamp in ns) or ``field.magnetic_field.x`` (MagneticField, T)
ros2 topic echo --csv   no header: 40 fields (Imu) or 15 (MagneticField), ``sec,nanosec,frame_id,…``
                        (:func:`recognise_headerless`)
Sensor Logger           ``time,seconds_elapsed,z,y,x``: one sensor per file, told by the file name
                        (TotalAcceleration m/s², Gyroscope[Uncalibrated] rad/s, Magnetometer[Uncalibrated]
                        µT; time = seconds_elapsed)
EuRoC/ASL/TUM-VI        ``#timestamp [ns],w_RS_S_x [rad s^-1],…,a_RS_S_x [m s^-2],…``
x-IMU (packet numbers)  ``Packet number,Gyroscope X (deg/s),…,Accelerometer X (g),…,Magnetometer X (G)``
x-io Fusion / x-IMU3    ``Time (s)`` or ``Timestamp (us)``, ``Gyroscope X (deg/s)``, ``Accelerometer X (g)``…
phyphox                 ``"Time (s)","Acceleration x (m/s^2)"``, ``Gyroscope x (rad/s)``, ``Magnetic field x (µT)``
units in header         any header whose sensor names carry their unit in brackets or parentheses
======================  ===========================================================================

A name with a unit is ``<sensor words> <axis> (<unit>)`` or ``[<unit>]``: sensor words such as
accelerometer/acceleration/acc, gyroscope/gyro/angular velocity/w_RS_S, magnetometer/magnetic field/mag,
an axis x/y/z after a blank, ``_``, ``.`` or ``-``, and a unit imutool knows (``rad s^-1`` = rad/s,
``m s^-2`` = m/s², ``(G)`` on a magnetometer = gauss, ``(g)`` on an accelerometer = standard gravity).
phyphox's ``Linear Acceleration`` (gravity removed) is not an accelerometer reading and is not used.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from imutool import units
from imutool.errors import ImutoolError

#: imutool's sensor triples and the quantity each one is.
TRIPLES = {"acc": ("ax", "ay", "az"), "gyr": ("gx", "gy", "gz"), "mag": ("mx", "my", "mz")}
SAMPLES = "samples"   # time unit of a sample counter (packet numbers): seconds = value / rate

_SENSOR_WORDS = {
    "acc": ("accelerometer", "acceleration", "accel", "acc", "a rs s"),
    "gyr": ("gyroscope", "gyro", "gyr", "angular velocity", "angular rate", "rotation rate", "w rs s"),
    "mag": ("magnetometer", "magnetic field", "mag", "magnetic flux density"),
}
_TIME_WORDS = ("time", "timestamp", "t", "elapsed time", "seconds elapsed")
_WITH_UNIT = re.compile(r"^(?P<base>.*?)\s*(?:\((?P<p>[^()]*)\)|\[(?P<b>[^\[\]]*)\])$")
_AXIS = re.compile(r"^(?P<sensor>.*?)[\s_.\-]+(?P<axis>[xyz])$")


@dataclass(frozen=True)
class Dialect:
    """How to read one kind of CSV: ``columns`` imutool name -> header name, ``units`` quantity -> unit."""

    name: str
    columns: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)


def recognise(fields: list[str], file_name: str = "", strict: bool = True) -> Dialect | None:
    """The dialect of a header (its field names), or None when nothing in it is recognised.

    ``file_name`` tells a Sensor Logger file's sensor; with ``strict`` a file that is recognisably of a
    dialect but cannot be read (Sensor Logger's gravity-free Accelerometer.csv) is an ImutoolError."""
    lower = [f.strip().lower() for f in fields]
    present = set(lower)
    if any(set(axes) <= present for axes in TRIPLES.values()):
        return Dialect("imutool")
    if "field.header.stamp" in present:
        return _rostopic(present)
    if {"time", "seconds_elapsed", "x", "y", "z"} <= present:
        return _sensor_logger(file_name, strict)
    columns, found_units = units_in_header(fields)
    if not any(key in columns for axes in TRIPLES.values() for key in axes):
        return None
    return Dialect(_named(present, columns), columns, found_units)


#: ``ros2 topic echo --csv`` (no header; every field of the message flattened, arrays element by element):
#: field count -> (message, imutool name -> 1-based position). Stamp seconds + nanoseconds (time_ns).
_ROS2_CSV = {
    40: ("Imu", {"time": "1", "time_ns": "2", **{f"g{a}": str(17 + i) for i, a in enumerate("xyz")},
                 **{f"a{a}": str(29 + i) for i, a in enumerate("xyz")}}),
    15: ("MagneticField", {"time": "1", "time_ns": "2", **{f"m{a}": str(4 + i) for i, a in enumerate("xyz")}}),
}


def recognise_headerless(fields: list[str]) -> Dialect | None:
    """The dialect of a file without header, from its first data row: ``ros2 topic echo --csv`` of
    sensor_msgs/msg/Imu (40 fields) or MagneticField (15): integer sec and nanosec, then the frame_id."""
    if len(fields) not in _ROS2_CSV or not all(f.strip().isdigit() for f in fields[:2]):
        return None
    try:
        float(fields[2])
        return None   # a number where the frame_id (text) should be
    except ValueError:
        pass
    message, columns = _ROS2_CSV[len(fields)]
    return Dialect(f"ros2 topic echo --csv (sensor_msgs/msg/{message})", columns,
                   {"time": "s", "acc": "m/s^2", "gyr": "rad/s", "mag": "T"})


def _named(present: set, columns: dict) -> str:
    if {"w_rs_s_x [rad s^-1]", "a_rs_s_x [m s^-2]"} & present:
        return "EuRoC/ASL/TUM-VI"
    if "gyroscope x (deg/s)" in present:
        if "packet number" in present:
            return "x-IMU (packet numbers)"
        return "x-io Fusion" if "time (s)" in present else "x-io x-IMU3" if "timestamp (us)" in present else "x-io"
    if {"acceleration x (m/s^2)", "gyroscope x (rad/s)", "magnetic field x (µt)", "magnetic field x (μt)"} & present:
        return "phyphox"
    return "units in header"


def _rostopic(present: set) -> Dialect | None:
    columns = {"time": "field.header.stamp"}
    for key, prefix in (("gyr", "field.angular_velocity."), ("acc", "field.linear_acceleration."),
                        ("mag", "field.magnetic_field.")):
        if all(prefix + axis in present for axis in "xyz"):
            columns.update({name: prefix + name[1] for name in TRIPLES[key]})
    if len(columns) == 1:
        return None
    kind = "MagneticField" if "mx" in columns else "Imu"
    return Dialect(f"rostopic echo -p (sensor_msgs/{kind})", columns,
                   {"time": "ns", "acc": "m/s^2", "gyr": "rad/s", "mag": "T"})


#: Sensor Logger file name (lower case, without .csv) -> (quantity, unit); None: not an accelerometer reading.
_SENSOR_LOGGER_FILES = {
    "totalacceleration": ("acc", "m/s^2"), "accelerometeruncalibrated": ("acc", "m/s^2"),
    "gyroscope": ("gyr", "rad/s"), "gyroscopeuncalibrated": ("gyr", "rad/s"),
    "magnetometer": ("mag", "uT"), "magnetometeruncalibrated": ("mag", "uT"),
    "accelerometer": None, "gravity": None,
}


def _sensor_logger(file_name: str, strict: bool) -> Dialect | None:
    stem = re.sub(r"\.(csv|txt)$", "", file_name.replace("\\", "/").rsplit("/", 1)[-1].lower())
    stem = re.sub(r"[\s_\-]|\(\d+\)$", "", stem)
    if stem not in _SENSOR_LOGGER_FILES or _SENSOR_LOGGER_FILES[stem] is None:
        if not strict:
            return None
        if stem in _SENSOR_LOGGER_FILES:
            raise ImutoolError(f"a Sensor Logger {file_name.rsplit('/', 1)[-1]} has gravity removed (not what an "
                               f"accelerometer measures): read TotalAcceleration.csv instead")
        raise ImutoolError("a Sensor Logger file (time,seconds_elapsed,z,y,x) whose name does not say its sensor "
                           "(TotalAcceleration.csv, Gyroscope.csv, Magnetometer.csv): keep the app's file name "
                           "or give --columns and the unit")
    quantity, unit = _SENSOR_LOGGER_FILES[stem]
    columns = {"time": "seconds_elapsed", **{name: name[1] for name in TRIPLES[quantity]}}
    return Dialect("Sensor Logger", columns, {"time": "s", quantity: unit})


def units_in_header(fields: list[str]) -> tuple[dict, dict]:
    """(imutool name -> header name, quantity -> unit) for the header names that carry a known unit."""
    columns, found = {}, {}
    for name in fields:
        parsed = _parse_name(name)
        if parsed is None:
            continue
        key, quantity, unit = parsed
        if key in columns:
            continue
        if found.setdefault(quantity, unit) != unit:
            raise ImutoolError(f"the {quantity} columns state different units "
                               f"({found[quantity]} and {unit}, in {name!r})")
        columns[key] = name.strip()
    return columns, found


def _parse_name(name: str):
    """(imutool name, quantity, unit) of a header name such as ``Gyroscope X (deg/s)``, else None."""
    text = name.strip().lstrip("#%").strip()
    if text.lower() == "packet number":
        return "time", "time", SAMPLES
    match = _WITH_UNIT.match(text)
    if not match:
        return None
    base, unit = match["base"].lower(), match["p"] if match["p"] is not None else match["b"]
    if base in _TIME_WORDS:
        unit = _unit("time", unit)
        return ("time", "time", unit) if unit else None
    axis = _AXIS.match(base)
    if not axis:
        return None
    sensor = re.sub(r"[\s_.\-]+", " ", axis["sensor"]).strip()
    for quantity, words in _SENSOR_WORDS.items():
        if sensor in words:
            unit = _unit(quantity, unit)
            return (TRIPLES[quantity]["xyz".index(axis["axis"])], quantity, unit) if unit else None
    return None


def _unit(quantity: str, text: str) -> str | None:
    """imutool's spelling of a unit written in a header (``rad s^-1`` -> rad/s), or None if unknown."""
    text = text.strip().replace("μ", "u").replace("µ", "u").replace("²", "^2").replace("°", "deg")
    text = re.sub(r"\s*\b([a-z]+)\s*\^\s*-\s*(\d)", lambda m: "/" + m[1] + ("^" + m[2] if m[2] != "1" else ""),
                  text)
    text = text.replace(" ", "").replace("m/s/s", "m/s^2")
    if quantity == "acc" and text == "G":
        return None   # (G) is gauss: not an accelerometer unit
    try:
        units.factor(quantity, text)
    except ImutoolError:
        return None
    return text


def preamble_rate(lines: list[str]) -> float | None:
    """The sample rate (Hz) a preamble line states (``Fs,50.00``, ``Sample rate: 256 Hz``), else None."""
    for line in lines:
        match = re.match(r"^\s*(fs|sample[ _]?rate|sampling[ _]?rate|sampling[ _]frequency|sample[ _]frequency|"
                         r"odr|rate)\s*(?:\(hz\)|\[hz\])?\s*[,;:=\t ]\s*([0-9.eE+]+)\s*(hz)?\s*$", line, re.I)
        if match:
            try:
                rate = float(match[2])
            except ValueError:
                continue
            if 0 < rate < 1e7:
                return rate
    return None
