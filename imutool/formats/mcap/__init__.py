"""MCAP recordings, written and read as ROS 2 bags (DESIGN §4; user documentation in docs/mcap.md).

Written: ``/imu/data_raw`` sensor_msgs/msg/Imu (acc m/s², gyr rad/s, orientation_covariance[0] = -1 as
REP-145 asks when there is no orientation) and ``/imu/mag`` sensor_msgs/msg/MagneticField (**tesla** on the
wire, µT inside imutool), frame_id ``imu_link``, CDR little-endian, ``ros2msg`` schemas with the real ROS 2
definitions, zstd chunks of 64 KiB, ``Recording.meta`` as the metadata record ``imutool``, the calibration
YAML as the attachment ``calibration.yaml``. header.stamp and the MCAP log_time are both the sample time.

Read: any MCAP with a sensor_msgs/msg/Imu channel (+ optional sensor_msgs/msg/MagneticField), e.g. real
ROS 2 bags. Time comes from header.stamp (float64 s); log_time is used only when every stamp is zero.
The fast path scans the top-level records into chunk and message-index tables, then decompresses the
chunks and decodes the fixed-layout CDR payloads straight into the result, in C (_mcapfast; numpy when it
is not built); other layouts (frame_id of varying length, big-endian CDR, unchunked files) go through
the mcap library's StreamReader + mcap_ros2 decoder. A truncated file (recorder killed) yields every
complete chunk and a warning. Files are memory-mapped; stdin is read to its end first.
"""

from imutool.formats.mcap.reader import UnsupportedEncoding, read
from imutool.formats.mcap.wire import (
    CALIBRATION_ATTACHMENT, CHUNK_SIZE, FRAME_ID, IMU_TOPIC, IMU_TYPE, MAG_TOPIC, MAG_TYPE, METADATA_NAME,
    ORIENTATION_TOPIC, TF_TOPIC, TF_TYPE, UT_PER_TESLA, WORLD_FRAME)
from imutool.formats.mcap.writer import RecordingWriter, write, write_orientation, write_rig

__all__ = ["read", "write", "write_orientation", "write_rig", "RecordingWriter", "UnsupportedEncoding", "CALIBRATION_ATTACHMENT", "CHUNK_SIZE",
           "FRAME_ID", "IMU_TOPIC", "IMU_TYPE", "MAG_TOPIC", "MAG_TYPE", "METADATA_NAME", "ORIENTATION_TOPIC",
           "TF_TOPIC", "TF_TYPE", "UT_PER_TESLA", "WORLD_FRAME"]
