"""Fixed-layout ROS 2 CDR messages as numpy structured dtypes (bulk encode and decode, no per-message Python).

A ROS 2 message whose strings have a known length has the same byte layout in every message, so a run of
messages is a structured numpy array. CDR (little-endian, XCDR1 as ROS 2 writes it): a 4-byte encapsulation
header ``00 01 00 00``, then each primitive aligned to its own size, counted from the end of that header;
a string is a uint32 length (including the NUL) and its bytes. The message definitions below are the ROS 2
(Humble and later) ones, concatenated the way rosbag2 stores them in an MCAP ``ros2msg`` schema.
"""

from __future__ import annotations

import numpy as np

CDR_LE = b"\x00\x01\x00\x00"

_SEPARATOR = "=" * 80

_TIME = """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
"""

_HEADER = """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
"""

_QUATERNION = """\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""

_VECTOR3 = """\
# This represents a vector in free space.

# This is semantically different than a point.
# A vector is always anchored at the origin.
# When a transform is applied to a vector, only the rotational component is applied.

float64 x
float64 y
float64 z
"""

_IMU = """\
# This is a message to hold data from an IMU (Inertial Measurement Unit)
#
# Accelerations should be in m/s^2 (not in g's), and rotational velocity should be in rad/sec
#
# If the covariance of the measurement is known, it should be filled in (if all you know is the
# variance of each measurement, e.g. from the datasheet, just put those along the diagonal)
# A covariance matrix of all zeros will be interpreted as "covariance unknown", and to use the
# data a covariance will have to be assumed or gotten from some other source
#
# If you have no estimate for one of the data elements (e.g. your IMU doesn't produce an
# orientation estimate), please set element 0 of the associated covariance matrix to -1
# If you are interpreting this message, please check for a value of -1 in the first element of each
# covariance matrix, and disregard the associated estimate.

std_msgs/Header header

geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance # Row major x, y z
"""

_MAGNETIC_FIELD = """\
# Measurement of the Magnetic Field vector at a specific location.
#
# If the covariance of the measurement is known, it should be filled
# in (if all you know is the variance of each measurement, e.g. from the
# datasheet, just put those along the diagonal)
# A covariance matrix of all zeros will be interpreted as "covariance
# unknown", and to use the data a covariance will have to be assumed or
# gotten from some other source

std_msgs/Header header               # timestamp is the time the
                                     # field was measured
                                     # frame_id is the location and orientation
                                     # of the field measurement

geometry_msgs/Vector3 magnetic_field # x, y, and z components of the
                                     # field vector in Tesla
                                     # If your sensor does not output 3 axes,
                                     # put NaNs in the components not reported.

float64[9] magnetic_field_covariance # Row major about x, y, z axes
                                     # 0 is interpreted as variance unknown
"""

_TF_MESSAGE = """\
geometry_msgs/TransformStamped[] transforms
"""

_TRANSFORM_STAMPED = """\
# This expresses a transform from coordinate frame header.frame_id
# to the coordinate frame child_frame_id at the time of header.stamp
#
# This message is mostly used by the
# <a href="https://docs.ros.org/en/rolling/p/tf2/">tf2</a> package.
# See its documentation for more information.
#
# The child_frame_id is necessary in addition to the frame_id
# in the Header to communicate the full reference for the transform
# in a self contained message.

# The frame id in the header is used as the reference frame of this transform.
std_msgs/Header header

# The frame id of the child frame to which this transform points.
string child_frame_id

# Translation and rotation in 3-dimensions of child_frame_id from header.frame_id.
Transform transform
"""

_TRANSFORM = """\
# This represents the transform between two coordinate frames in free space.

Vector3 translation
Quaternion rotation
"""


def _concatenated(main: str, *dependencies: tuple[str, str]) -> str:
    parts = [main]
    for name, text in dependencies:
        parts.append(f"{_SEPARATOR}\nMSG: {name}\n{text}")
    return "\n".join(parts)


#: ROS 2 message type name -> concatenated ``ros2msg`` definition (as rosbag2 writes it into MCAP).
DEFINITIONS = {
    "sensor_msgs/msg/Imu": _concatenated(
        _IMU, ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Quaternion", _QUATERNION), ("geometry_msgs/Vector3", _VECTOR3)),
    "sensor_msgs/msg/MagneticField": _concatenated(
        _MAGNETIC_FIELD, ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Vector3", _VECTOR3)),
    "tf2_msgs/msg/TFMessage": _concatenated(
        _TF_MESSAGE, ("geometry_msgs/TransformStamped", _TRANSFORM_STAMPED),
        ("std_msgs/Header", _HEADER), ("builtin_interfaces/Time", _TIME),
        ("geometry_msgs/Transform", _TRANSFORM), ("geometry_msgs/Vector3", _VECTOR3),
        ("geometry_msgs/Quaternion", _QUATERNION)),
}


def _header_fields(prefix: str, frame_len: int) -> list:
    return [(f"{prefix}sec", "<i4", ()), (f"{prefix}nanosec", "<u4", ()),
            (f"{prefix}frame_id_len", "<u4", ()), (f"{prefix}frame_id", f"S{frame_len}", ())]


def imu_fields(frame_len: int) -> list:
    """Fields of sensor_msgs/msg/Imu whose frame_id takes ``frame_len`` bytes (including the NUL)."""
    return _header_fields("", frame_len) + [
        ("orientation", "<f8", (4,)), ("orientation_covariance", "<f8", (9,)),
        ("angular_velocity", "<f8", (3,)), ("angular_velocity_covariance", "<f8", (9,)),
        ("linear_acceleration", "<f8", (3,)), ("linear_acceleration_covariance", "<f8", (9,))]


def magnetic_field_fields(frame_len: int) -> list:
    """Fields of sensor_msgs/msg/MagneticField (frame_id of ``frame_len`` bytes including the NUL)."""
    return _header_fields("", frame_len) + [
        ("magnetic_field", "<f8", (3,)), ("magnetic_field_covariance", "<f8", (9,))]


def tf_message_fields(frame_len: int, child_len: int) -> list:
    """Fields of a tf2_msgs/msg/TFMessage holding exactly one TransformStamped."""
    return [("transforms_len", "<u4", ())] + _header_fields("", frame_len) + [
        ("child_frame_id_len", "<u4", ()), ("child_frame_id", f"S{child_len}", ()),
        ("translation", "<f8", (3,)), ("rotation", "<f8", (4,))]


def layout(fields: list, base: int = 0) -> np.dtype:
    """Structured dtype of one CDR message with ``fields`` [(name, numpy type, shape)] after the
    encapsulation header (field ``encapsulation``, 4 bytes) that starts at byte ``base``.

    Each primitive is aligned to its size (strings ``S<n>`` to 1) relative to ``base + 4``.
    """
    names, formats, offsets = ["encapsulation"], ["S4"], [base]
    position = 0
    for name, fmt, shape in fields:
        kind = np.dtype(fmt)
        align = 1 if kind.kind == "S" else kind.itemsize
        position = -(-position // align) * align
        names.append(name)
        formats.append((kind, shape) if shape else kind)
        offsets.append(base + 4 + position)
        position += kind.itemsize * int(np.prod(shape, dtype=int))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": base + 4 + position})


def frame_bytes(frame_id: str) -> bytes:
    """A CDR string's bytes (UTF-8 + NUL) for a frame id."""
    return frame_id.encode() + b"\x00"


def stamp(time: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 seconds -> (sec int64, nanosec int64 in [0, 1e9)), rounded to the nearest nanosecond."""
    time = np.asarray(time, dtype=np.float64)
    sec = np.floor(time)
    nanosec = np.rint((time - sec) * 1e9).astype(np.int64)
    sec = sec.astype(np.int64)
    carry = nanosec >= 1_000_000_000
    sec[carry] += 1
    nanosec[carry] -= 1_000_000_000
    return sec, nanosec


def seconds(sec: np.ndarray, nanosec: np.ndarray) -> np.ndarray:
    """(sec, nanosec) -> float64 seconds."""
    return np.asarray(sec, dtype=np.float64) + np.asarray(nanosec, dtype=np.float64) * 1e-9


def fill_header(messages: np.ndarray, sec, nanosec, frame: bytes) -> None:
    """Set encapsulation (CDR little-endian), stamp and frame_id of structured ``messages`` in place."""
    messages["encapsulation"] = CDR_LE
    messages["sec"] = sec
    messages["nanosec"] = nanosec
    messages["frame_id_len"] = len(frame)
    messages["frame_id"] = frame
