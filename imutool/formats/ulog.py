"""PX4 ULog (``.ulg``), read with pyulog: the IMU from ``sensor_combined`` or ``sensor_accel`` +
``sensor_gyro`` (one instance), the magnetometer from ``sensor_mag``, ``vehicle_magnetometer`` or the old
``sensor_combined``'s ``magnetometer_ga``.

Units on the wire: accelerometer m/s², gyroscope rad/s, magnetometer gauss (×100 → µT), timestamps µs since
boot. Each sensor has its own timestamps: ``timestamp_sample`` where logged (else ``timestamp``);
``sensor_combined`` gives the gyroscope's as ``timestamp`` and the others' as ``*_timestamp_relative`` µs to it
(0x7fffffff: not valid). A topic is chosen as ``NAME`` or ``NAME:INSTANCE`` (``--imu-topic sensor_accel:1``).
"""

from __future__ import annotations

import warnings

import numpy as np

from imutool.errors import ImutoolError

UT_PER_GAUSS = 100.0
INVALID_RELATIVE = 0x7FFFFFFF
IMU_TOPICS = ("sensor_combined", "sensor_accel", "sensor_gyro")
MAG_TOPICS = ("sensor_mag", "vehicle_magnetometer", "sensor_combined")


def _spec(text: str | None) -> tuple[str, int] | None:
    """'sensor_accel:1' -> ('sensor_accel', 1); 'sensor_combined' -> ('sensor_combined', 0)."""
    if text is None:
        return None
    name, _, instance = text.partition(":")
    if instance and not instance.isdigit():
        raise ImutoolError(f"topic {text!r}: the instance after ':' must be a number (e.g. sensor_accel:1)")
    return name, int(instance or 0)


def _label(name: str, instance: int) -> str:
    return f"{name}:{instance}" if instance else name


def read(path, options):
    """Read a ULog file into a :class:`~imutool.Recording` (SI units, mag in µT, time in s since boot)."""
    import struct

    from pyulog import ULog
    from pyulog.exceptions import ULogException
    name = str(path)
    try:
        log = ULog(name, sorted(set(IMU_TOPICS + MAG_TOPICS)), disable_str_exceptions=True)
    except (ULogException, struct.error, ValueError, IndexError, KeyError, TypeError,
            OSError) as exc:   # a damaged file (OSError: pyulog seeks before the start to resync)
        raise ImutoolError(f"{name}: not a readable ULog file ({' '.join(str(exc).split())})") from None
    if log.file_corruption:
        warnings.warn(f"{name}: the ULog file is damaged or truncated: read every complete message", stacklevel=3)
    topics = {(d.name, d.multi_id): d.data for d in log.data_list if len(d.data.get("timestamp", ()))}
    listed = ", ".join(sorted(_label(*key) for key in topics)) or "none"
    try:
        imu_spec = _imu_spec(topics, _spec(options.imu_topic))
        mag_spec = _mag_spec(topics, _spec(options.mag_topic))
    except ImutoolError as exc:
        raise ImutoolError(f"{name}: {exc} (IMU and magnetometer topics in the log: {listed})") from None
    if imu_spec is None and mag_spec is None:
        raise ImutoolError(f"{name}: no IMU or magnetometer topic (sensor_combined, sensor_accel/sensor_gyro, "
                           f"sensor_mag, vehicle_magnetometer) in the log; topics: {listed}")
    meta = {"source": name, "format": "ulog", "topics": {}}
    time, acc, gyr = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    if imu_spec is not None:
        time, acc, gyr, meta["topics"]["imu"] = _imu(topics, imu_spec, meta)
    mag_time = mag = None
    if mag_spec is not None:
        mag_time, mag, meta["topics"]["mag"] = _mag(topics, mag_spec)
        if mag_spec[0] == "vehicle_magnetometer":
            meta.setdefault("notes", []).append(
                "vehicle_magnetometer holds the field after PX4's own calibration (sensor_mag is raw)")
    info = log.msg_info_dict
    device = " ".join(str(info[k]) for k in ("ver_hw", "sys_name") if k in info)
    if device:
        meta["device"] = device
    from imutool.recording import Recording
    try:
        return Recording(time=time, acc=acc, gyr=gyr, mag=mag, mag_time=mag_time, meta=meta)
    except ImutoolError as exc:     # e.g. time going backwards: a log of several boots
        raise ImutoolError(f"{name}: {exc}") from None


def _imu_spec(topics: dict, wanted):
    if wanted is not None:
        name, instance = wanted
        if name not in IMU_TOPICS:
            raise ImutoolError(f"{name!r} is no IMU topic (use sensor_combined, sensor_accel[:N] or sensor_gyro[:N])")
        needed = [wanted] if name == "sensor_combined" else [("sensor_accel", instance), ("sensor_gyro", instance)]
        missing = [_label(*key) for key in needed if key not in topics]
        if missing:
            raise ImutoolError(f"no {', '.join(missing)} in the log")
        return wanted
    if ("sensor_combined", 0) in topics:
        return "sensor_combined", 0
    if ("sensor_accel", 0) in topics and ("sensor_gyro", 0) in topics:
        return "sensor_accel", 0
    return None


def _mag_spec(topics: dict, wanted):
    if wanted is not None:
        if wanted[0] not in MAG_TOPICS or wanted not in topics or \
                (wanted[0] == "sensor_combined" and "magnetometer_ga[0]" not in topics[wanted]):
            raise ImutoolError(f"no magnetometer topic {_label(*wanted)} in the log "
                               f"(use sensor_mag[:N] or vehicle_magnetometer[:N])")
        return wanted
    found = [key for key in topics if key[0] in MAG_TOPICS[:2]]
    if found:   # the most samples; the raw sensor_mag, lowest instance first on a tie
        return max(found, key=lambda key: (len(topics[key]["timestamp"]), key[0] == "sensor_mag", -key[1]))
    if ("sensor_combined", 0) in topics and "magnetometer_ga[0]" in topics["sensor_combined", 0]:
        return "sensor_combined", 0
    return None


def _xyz(data: dict, prefix: str) -> np.ndarray:
    if f"{prefix}[0]" in data:
        return np.column_stack([data[f"{prefix}[{i}]"] for i in range(3)]).astype(np.float64)
    return np.column_stack([data[axis] for axis in "xyz"]).astype(np.float64)


def _stamp(data: dict) -> np.ndarray:
    """Seconds since boot of each message: timestamp_sample where logged, else timestamp (µs)."""
    return data.get("timestamp_sample", data["timestamp"]).astype(np.float64) * 1e-6


def _imu(topics: dict, spec, meta: dict):
    name, instance = spec
    if name == "sensor_combined":
        data = topics[spec]
        return (data["timestamp"] * 1e-6, _xyz(data, "accelerometer_m_s2"), _xyz(data, "gyro_rad"),
                _label(*spec))
    gyro, accel = topics["sensor_gyro", instance], topics["sensor_accel", instance]
    time, acc_time = _stamp(gyro), _stamp(accel)
    acc = _xyz(accel, "")
    if not np.array_equal(time, acc_time):
        # each gyroscope sample gets the accelerometer sample in force at its time (zero-order hold)
        index = np.searchsorted(acc_time, time, side="right") - 1
        acc = np.where((index >= 0)[:, None], acc[np.maximum(index, 0)], np.nan)
        meta.setdefault("notes", []).append(
            f"sensor_accel:{instance} sampled at its own times: held at the sensor_gyro:{instance} times")
    return time, acc, _xyz(gyro, ""), f"sensor_accel:{instance} + sensor_gyro:{instance}"


def _mag(topics: dict, spec):
    data = topics[spec]
    if spec[0] == "sensor_combined":   # the old format: the latest magnetometer sample repeated in every message
        relative = data["magnetometer_timestamp_relative"].astype(np.int64)
        time_us = data["timestamp"].astype(np.int64) + relative
        keep = relative != INVALID_RELATIVE
        keep[1:] &= time_us[1:] != time_us[:-1]
        values, time_us = _xyz(data, "magnetometer_ga")[keep] * UT_PER_GAUSS, time_us[keep]
        order = np.argsort(time_us, kind="stable")     # a relative stamp may reach back past the previous one
        return time_us[order] * 1e-6, values[order], "sensor_combined (magnetometer_ga)"
    prefix = "magnetometer_ga" if spec[0] == "vehicle_magnetometer" else ""
    return _stamp(data), _xyz(data, prefix) * UT_PER_GAUSS, _label(*spec)
