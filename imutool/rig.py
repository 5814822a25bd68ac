"""Rig: several IMUs on one rigid body, each a :class:`~imutool.Recording` with its own timestamps.

The first sensor is the reference. Each sensor's samples stay in its own sensor frame and clock; the
extrinsics relate them (``imutool.multi``): v_ref = R_i · v_i, and a sample that sensor i stamped t_i
was taken at reference time t_i + offset_i.

Read from: MCAP (every sensor_msgs/Imu topic, named by its namespace: ``/imu1/data_raw`` → ``imu1``, with
the magnetometer of the same namespace), ArduPilot DataFlash (``IMU``, ``IMU2``, ``IMU3`` or the
instances of field ``I``, one parse of the log); any other recording is a rig of one sensor.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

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
    """Every IMU of the recording at ``path`` as a :class:`Rig` (options as for :func:`imutool.load`)."""
    from imutool import formats

    options = options or formats.ReadOptions(**kwargs)
    kind = formats._sniff(path) if str(path) != "-" and not formats._is_pipe(path) else "csv"
    if kind == "mcap" and options.imu_topic is None:
        return _mcap_rig(path, options)
    if kind == "dataflash" and options.imu_topic is None:
        from imutool.formats import dataflash
        return Rig(dataflash.read_instances(path), {"source": str(path), "format": "dataflash"})
    recording = formats.load(path, options)
    name = str((recording.meta.get("topics") or {}).get("imu") or "imu")
    return Rig({name: recording}, {"source": str(path)})


def _mcap_rig(path, options) -> Rig:
    from imutool import formats
    from imutool.formats import mcap, rosbag

    channels = rosbag.mcap_channels(path) or []
    cdr = all(encoding == "cdr" for _, schema, encoding, _ in channels
              if schema in rosbag.IMU_TYPES + rosbag.MAG_TYPES)
    imus = [topic for topic, schema, _, _ in channels if schema in rosbag.IMU_TYPES]
    mags = [topic for topic, schema, _, _ in channels if schema in rosbag.MAG_TYPES]
    if len(imus) <= 1:
        recording = formats.load(path, options)
        return Rig({_sensor_name(imus[0]) if imus else "imu": recording}, {"source": str(path), "format": "mcap"})
    sensors = {}
    names = [_sensor_name(topic) for topic in imus]
    if len(set(names)) < len(names):          # two IMU topics in one namespace: the topics name them
        names = list(imus)
    for k, (name, topic) in enumerate(zip(names, imus)):
        near = [m for m in mags if rosbag._namespace(m) == rosbag._namespace(topic)]
        if options.mag_topic is not None:         # --mag-topic: the reference's magnetometer
            mag = options.mag_topic if k == 0 else None
        else:
            mag = near[0] if len(near) == 1 else (mags[0] if len(mags) == 1 and k == 0 else None)
        chosen = dataclasses.replace(options, imu_topic=topic, mag_topic=mag or (mags[0] if mags else None))
        # imutool's own CDR topics straight to the MCAP reader (the channels are listed once, here)
        recording = mcap.read(path, chosen) if cdr else formats.load(path, chosen)
        if mag is None and recording.mag is not None:     # another sensor's magnetometer
            recording = Recording(recording.time, recording.acc, recording.gyr, None, None,
                                  recording.temperature, recording.meta)
        sensors[name] = recording
    return Rig(sensors, {"source": str(path), "format": "mcap"})


def _sensor_name(topic: str) -> str:
    """``/imu1/data_raw`` → ``imu1``; a topic without namespace names itself."""
    from imutool.formats import rosbag
    return rosbag._namespace(topic).strip("/") or topic.strip("/")
