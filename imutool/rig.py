"""Rig: several IMUs on one rigid body, each a :class:`~imutool.Recording` with its own timestamps.

The first sensor is the reference. Each sensor's samples stay in its own sensor frame and clock; the
extrinsics relate them (``imutool.multi``): v_ref = R_i · v_i, and a sample that sensor i stamped t_i
was taken at reference time t_i + offset_i.

Read from: MCAP and ROS 1/2 bags (every sensor_msgs/Imu topic, named by its namespace: ``/imu1/data_raw`` →
``imu1``, with the magnetometer of the same namespace), ArduPilot DataFlash (``IMU``, ``IMU2``, ``IMU3`` or
the instances of field ``I``, one parse of the log), PX4 ULog (``sensor_accel:k`` + ``sensor_gyro:k``), CSV
column groups (``ax0 … gz0``, ``ax1 …`` → ``imu0``, ``imu1``); a recording with one IMU is a rig of one sensor.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass, field
from pathlib import Path

from imutool.errors import ImutoolError
from imutool.recording import Recording


@dataclass(eq=False)
class Rig:
    """``sensors``: name → Recording, in order; the first is the reference. ``meta``: about the source."""

    sensors: dict
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.sensors = dict(self.sensors)
        if not self.sensors:
            raise ImutoolError("Rig: no sensors")
        for name, recording in self.sensors.items():
            if not isinstance(recording, Recording):
                raise ImutoolError(f"Rig: sensor {name!r} is a {type(recording).__name__}, not a Recording")
        self.meta = dict(self.meta or {})

    @property
    def names(self) -> list:
        return list(self.sensors)

    @property
    def reference(self) -> str:
        """The name of the reference sensor (the first)."""
        return self.names[0]

    def __len__(self) -> int:
        return len(self.sensors)

    def __getitem__(self, name: str) -> Recording:
        return self.sensors[name]

    def __iter__(self):
        return iter(self.sensors)

    def __repr__(self) -> str:
        parts = ", ".join(f"{name}: {len(rec)} samples" for name, rec in self.sensors.items())
        return f"<Rig {len(self)} sensors ({parts})>"

    def select(self, names) -> "Rig":
        """The rig of ``names`` (in that order: the first becomes the reference); 'all' or None: every sensor."""
        if names is None or names == "all" or list(names) == ["all"]:
            return self
        unknown = [name for name in names if name not in self.sensors]
        if unknown:
            raise ImutoolError(f"no sensor {', '.join(map(repr, unknown))} (sensors: {', '.join(self.names)})")
        return Rig({name: self.sensors[name] for name in names}, self.meta)


def load_rig(path, options=None, **kwargs) -> Rig:
    """Every IMU of the recording at ``path`` as a :class:`Rig` (options as for :func:`imutool.load`);
    with ``imu_topic`` given, the one sensor it names."""
    from imutool import formats

    options = options or formats.ReadOptions(**kwargs)
    kind = formats._sniff(path) if str(path) != "-" and not formats._is_pipe(path) else "pipe"
    several = _READERS.get(kind) if options.imu_topic is None else None
    rig = several(path, options) if several is not None else None
    if rig is not None:
        return rig
    recording = formats.load(path, options)
    name = str((recording.meta.get("topics") or {}).get("imu") or "imu")
    return Rig({name: recording}, {"source": str(path)})


def _mcap_rig(path, options) -> Rig | None:
    from imutool import formats
    from imutool.formats import rosbag
    from imutool.formats.mcap import reader

    channels = reader.channel_types(path)   # imutool's C scan (the mcap library's summary reader: ~20 ms more)
    cdr = all(encoding == "cdr" for _, schema, encoding in channels if schema in rosbag.IMU_TYPES + rosbag.MAG_TYPES)
    topics = [(topic, schema) for topic, schema, _ in channels]
    if cdr:     # CDR topics (imutool's own, ROS 2): every sensor from one pass of the MCAP reader
        return _topic_rig(path, options, topics, None, "mcap", lambda chosen: reader.read_topics(path, chosen))
    return _topic_rig(path, options, topics, formats.load, "mcap")


def _bag_rig(path, options, kind: str = "ros1") -> Rig | None:
    """ROS 1 bag or ROS 2 bag folder (``kind`` 'ros1' or 'ros2'): its topics from the bag's index (rosbags),
    each IMU read by imutool's reader."""
    from imutool import formats

    try:
        if kind == "ros2":
            from rosbags.rosbag2 import Reader
        else:
            from rosbags.rosbag1 import Reader
        with Reader(Path(path)) as reader:
            topics = [(c.topic, c.msgtype) for c in reader.connections]
    except Exception:          # not readable as a bag: imutool's reader says what is wrong
        return None
    return _topic_rig(path, options, topics, formats.load, "bag")


def _topic_rig(path, options, topics, read, fmt, read_all=None) -> Rig | None:
    """One sensor per IMU topic of ``topics`` [(topic, message type), …], named by its namespace
    (``/imu1/data_raw`` → ``imu1``), with the magnetometer of its namespace (a single one beside no IMU goes
    with the first); ``read(path, options)`` reads one, or ``read_all([(imu topic, mag topic or None), …])``
    all. None when there are fewer than two IMU topics."""
    from imutool.formats import rosbag

    imus = list(dict.fromkeys(topic for topic, kind in topics if kind in rosbag.IMU_TYPES))
    mags = list(dict.fromkeys(topic for topic, kind in topics if kind in rosbag.MAG_TYPES))
    if len(imus) < 2:
        return None
    names = [_sensor_name(topic) for topic in imus]
    if len(set(names)) < len(names):          # two IMU topics in one namespace: the topics name them
        names = list(imus)
    spaces = {rosbag._namespace(topic) for topic in imus}
    lone = [m for m in mags if rosbag._namespace(m) not in spaces]     # beside no IMU
    chosen = []
    for k, topic in enumerate(imus):
        near = [m for m in mags if rosbag._namespace(m) == rosbag._namespace(topic)]
        if options.mag_topic is not None:         # --mag-topic: the reference's magnetometer
            chosen.append((topic, options.mag_topic if k == 0 else None))
        else:
            chosen.append((topic, near[0] if len(near) == 1 else
                           (lone[0] if len(lone) == 1 and k == 0 and not near else None)))
    if read_all is not None:
        return Rig(dict(zip(names, read_all(chosen))), {"source": str(path), "format": fmt})
    sensors = {}
    for name, (topic, mag) in zip(names, chosen):
        # a sensor without a magnetometer of its own reads one all the same (a reader asks which of
        # several), then leaves it
        recording = read(path, dataclasses.replace(options, imu_topic=topic, mag_topic=mag or
                                                   (mags[0] if mags else None)))
        sensors[name] = recording if mag is not None else _without_mag(recording)
    return Rig(sensors, {"source": str(path), "format": fmt})


def _dataflash_rig(path, options) -> Rig:
    from imutool.formats import dataflash
    return Rig(dataflash.read_instances(path), {"source": str(path), "format": "dataflash"})


#: most instances of one uORB topic PX4 logs (ORB_MULTI_MAX_INSTANCES)
ULOG_INSTANCES = 4


def _ulog_rig(path, options) -> Rig | None:
    """PX4 ULog: one sensor per instance k logged in both ``sensor_accel:k`` and ``sensor_gyro:k``, named
    so (``--imus sensor_accel:1,sensor_accel:0`` as ``--imu-topic``), each read by imutool's ULog reader;
    the magnetometer (the reader's choice, or ``--mag-topic``) goes with the first."""
    from imutool.formats import ulog

    instances = _ulog_instances(path)
    if len(instances) < 2:
        return None
    sensors = {}
    for k in instances:
        name = f"sensor_accel:{k}"
        recording = ulog.read(path, dataclasses.replace(options, imu_topic=name))
        sensors[name] = recording if k == instances[0] else _without_mag(recording)
    return Rig(sensors, {"source": str(path), "format": "ulog"})


def _ulog_instances(path) -> list:
    """The instances k with messages in both sensor_accel:k and sensor_gyro:k (the ULog reader's parse of
    those two topics); [] when the file cannot be parsed (the reader then says why)."""
    from imutool.formats import ulog
    try:
        with open(path, "rb") as file:
            log = ulog.parse(file.read(), {"sensor_accel", "sensor_gyro"}, keys=())
    except (OSError, ImutoolError):
        return []
    logged = {key for key, rows in log.topics.items() if len(rows)}
    return [k for k in range(ULOG_INSTANCES) if {("sensor_accel", k), ("sensor_gyro", k)} <= logged]


#: a CSV column of sensor group N: ``ax0``, ``gz1``, ``mx2`` (also ``ax_0``)
_GROUPED = re.compile(r"^([agm][xyz])_?(\d+)$")


def _csv_rig(path, options) -> Rig | None:
    """CSV with column groups ``ax0 ay0 az0 gx0 gy0 gz0 [mx0 my0 mz0] ax1 …`` on one time column: one
    sensor per group N with all six IMU columns, named ``imuN``, each read by imutool's CSV reader with
    ``--columns`` mapping that group (its magnetometer when it has one)."""
    from imutool.formats import csv

    if options.columns or options.no_header:
        return None
    groups = {}
    for name in _csv_header(path):
        found = _GROUPED.match(name.strip().lower())
        if found:
            groups.setdefault(int(found[2]), {})[found[1]] = name.strip()
    complete = sorted(n for n, columns in groups.items() if set(csv.NAMES[1:7]) <= set(columns))
    if len(complete) < 2:
        return None
    sensors = {}
    for n in complete:
        columns = {key: groups[n].get(key, "-") for key in csv.NAMES[1:10]}
        if any(columns[key] == "-" for key in ("mx", "my", "mz")):
            columns.update(mx="-", my="-", mz="-")
        sensors[f"imu{n}"] = csv.read(path, dataclasses.replace(options, columns=columns))
    return Rig(sensors, {"source": str(path), "format": "csv"})


def _csv_header(path) -> list:
    """The fields of a CSV file's first line that is neither blank nor a ``#`` comment (, ; tab or blanks)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as stream:
            for _, line in zip(range(100), stream):
                text = line.strip()
                if text and not text.startswith("#"):
                    for delimiter in (",", ";", "\t"):
                        if delimiter in text:
                            return text.split(delimiter)
                    return text.split()
    except OSError:
        pass            # the CSV reader says what is wrong
    return []


_READERS = {"mcap": _mcap_rig, "ros1": _bag_rig, "ros2": functools.partial(_bag_rig, kind="ros2"),
            "ulog": _ulog_rig, "dataflash": _dataflash_rig, "csv": _csv_rig}


def _without_mag(recording) -> Recording:
    """The recording without its magnetometer (another sensor's, or one the rig gives to the first)."""
    if recording.mag is None:
        return recording
    meta = dict(recording.meta)
    for key in ("topics", "mcap"):
        if isinstance(meta.get(key), dict):
            meta[key] = {k: v for k, v in meta[key].items() if not k.startswith("mag")}
    return Recording(recording.time, recording.acc, recording.gyr, None, None, recording.temperature, meta)


def _sensor_name(topic: str) -> str:
    """``/imu1/data_raw`` → ``imu1``; a topic without namespace names itself."""
    from imutool.formats import rosbag
    return rosbag._namespace(topic).strip("/") or topic.strip("/")
