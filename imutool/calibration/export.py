"""Export a calibration in the conventions of the tools people already use.

imutool:     mag = soft_iron @ (raw − hard_iron) [µT]; acc = matrix @ (raw − offset) [m/s²];
             gyr = matrix @ (raw − offset) [rad/s]
ArduPilot:   mag = M (raw + COMPASS_OFS) with OFS in mGauss → COMPASS_OFS = −hard_iron·10, COMPASS_DIA = diag,
             COMPASS_ODI = (xy, xz, yz); INS_ACCOFFS (m/s², subtracted), INS_ACCSCAL (diagonal), INS_GYROFFS (rad/s)
PX4:         CAL_MAG0_xOFF (gauss, subtracted) = +hard_iron/100, CAL_MAG0_xSCALE = diag, CAL_MAG0_xODIAG =
             (xy, xz, yz); CAL_ACC0_xOFF (m/s²), CAL_ACC0_xSCALE, CAL_GYRO0_xOFF (rad/s); CAL_MAG0_ID,
             CAL_ACC0_ID, CAL_GYRO0_ID = the sensors' device ids (PX4 applies a slot only to the sensor whose
             device id matches it)
imu_calib:   acc = SM · raw − bias → SM = matrix (row-major 9), bias = SM · offset
Kalibr:      imu.yaml: accelerometer_/gyroscope_ noise_density and random_walk (one number: the largest
             axis), rostopic, update_rate (the noise section's sample rate)
C header:    const float arrays with the imutool equations
MotionCal:   68-byte packet 0x75 0x54, 16 float32 LE (accel_zerog[3] m/s², gyro_zerorate[3] rad/s,
             mag_hardiron[3] µT, mag_field µT, softiron xx yy zz xy xz yz), CRC-16 (poly 0xA001 reflected,
             init 0xFFFF) little-endian over the first 66 bytes
"""

from __future__ import annotations

import struct

import numpy as np

from imutool.calibration.model import Calibration
from imutool.errors import ImutoolError

TARGETS = ("ardupilot", "px4", "imu_calib", "c-header", "motioncal", "kalibr")
MOTIONCAL_HEADER = b"\x75\x54"
UT_PER_GAUSS = 100.0


def export(calibration: Calibration, target: str, **options) -> bytes:
    """The calibration as ``target`` expects it (text targets are UTF-8 bytes). ``options``: kalibr
    ``rostopic``; px4 ``device_ids``."""
    if target not in TARGETS:
        raise ImutoolError(f"unknown export target {target!r} (choose from {', '.join(TARGETS)})")
    function = {"ardupilot": ardupilot, "px4": px4, "imu_calib": imu_calib, "c-header": c_header,
                "motioncal": motioncal_packet, "kalibr": kalibr}[target]
    result = function(calibration, **options)
    return result if isinstance(result, bytes) else result.encode()


def dropped(cal: Calibration, target: str) -> list[str]:
    """What ``target`` cannot hold of ``cal``, one sentence each (the exporters write the rest)."""
    notes = []
    acc, gyr, mag = cal.accelerometer, cal.gyroscope, cal.magnetometer
    acc_cross = acc is not None and not _is_diagonal(acc.matrix)
    acc_scale = acc is not None and not np.allclose(acc.matrix, np.eye(3), atol=1e-12)
    gyr_matrix = gyr is not None and gyr.matrix is not None
    soft_asymmetric = mag is not None and not np.allclose(mag.soft_iron, np.asarray(mag.soft_iron).T, atol=1e-9)
    if target in ("ardupilot", "px4"):
        if acc_cross:
            notes.append(f"{_TOOL[target]} has no accelerometer cross-axis terms: the misalignment (off-diagonal "
                         f"matrix entries) is dropped, only the offset and the diagonal scale are exported")
        if gyr_matrix:
            notes.append(f"{_TOOL[target]} has no gyroscope scale or misalignment: only the gyroscope offset is "
                         f"exported")
    if target in ("ardupilot", "px4", "motioncal") and soft_asymmetric:
        notes.append("the soft iron is not symmetric: exported its symmetric part")
    if target == "motioncal":
        if acc_scale:
            notes.append("MotionCal holds only an accelerometer offset: the accelerometer matrix is dropped")
        if gyr_matrix:
            notes.append("MotionCal holds only a gyroscope offset: the gyroscope matrix is dropped")
    if target == "imu_calib":
        left = [name for name in ("gyroscope", "magnetometer") if getattr(cal, name) is not None]
        if left:
            notes.append(f"imu_calib calibrates only the accelerometer: the {' and '.join(left)} section"
                         f"{'s are' if len(left) > 1 else ' is'} not exported")
    if target != "kalibr" and cal.noise is not None:
        notes.append(f"{_TOOL[target]} takes no noise parameters: the noise section is not exported")
    if target == "kalibr":
        left = [name for name in ("accelerometer", "gyroscope", "magnetometer") if getattr(cal, name) is not None]
        if left:
            notes.append(f"Kalibr's imu.yaml holds only the noise model: the {', '.join(left)} calibration "
                         f"is not exported")
    return notes


_TOOL = {"ardupilot": "ArduPilot", "px4": "PX4", "imu_calib": "imu_calib", "motioncal": "MotionCal",
         "c-header": "the C header", "kalibr": "Kalibr"}


def _is_diagonal(matrix) -> bool:
    return bool(np.abs(matrix - np.diag(np.diag(matrix))).max() <= 1e-9)


def _off_diagonal(matrix) -> list[float]:
    """(xy, xz, yz) of a symmetric matrix (averaged with its transpose)."""
    m = (np.asarray(matrix) + np.asarray(matrix).T) / 2
    return [m[0, 1], m[0, 2], m[1, 2]]


def _require(calibration, *names):
    if not any(getattr(calibration, n) is not None for n in names):
        raise ImutoolError("the calibration has no accelerometer, gyroscope or magnetometer section")


def ardupilot(cal: Calibration) -> str:
    """ArduPilot ``.parm`` lines ``NAME,VALUE`` (Mission Planner / MAVProxy param files)."""
    head = "# imutool calibration for ArduPilot (load with Mission Planner or MAVProxy 'param load')"
    # COMPASS_OFS is added by ArduPilot and in mGauss: −hard_iron · 10
    names = {"mag_offset": "COMPASS_OFS_{}", "mag_diag": "COMPASS_DIA_{}", "mag_offdiag": "COMPASS_ODI_{}",
             "acc_offset": "INS_ACCOFFS_{}", "acc_scale": "INS_ACCSCAL_{}", "gyr_offset": "INS_GYROFFS_{}"}
    return _parameter_file(cal, "ardupilot", head, names, -10.0, "{name},{value:.7g}")


PX4_ID_PARAMETERS = {"mag": ("magnetometer", "CAL_MAG0_ID", "sensor_mag"),
                     "acc": ("accelerometer", "CAL_ACC0_ID", "sensor_accel"),
                     "gyro": ("gyroscope", "CAL_GYRO0_ID", "sensor_gyro")}


def px4_device_ids(cal: Calibration, given: dict | None = None) -> dict:
    """{"mag"|"acc"|"gyro": device id} for each section of ``cal``: from ``given`` (e.g. ``--device-id``),
    else the file's ``sensor.device_ids``; an error names how to read a missing one on the vehicle."""
    known = dict((cal.sensor or {}).get("device_ids") or {})
    known.update(given or {})
    ids = {}
    for key, (section, parameter, topic) in PX4_ID_PARAMETERS.items():
        if getattr(cal, section) is None:
            continue
        value = known.get(key)
        if value is None:
            raise ImutoolError(f"px4: no device id for the {section}: PX4 uses a calibration slot only for the "
                               f"sensor whose device id equals {parameter}; give --device-id {key}=ID (read it on "
                               f"the vehicle with 'listener {topic}' (device_id) or from the {parameter} parameter)")
        try:
            ids[key] = int(value)
        except (TypeError, ValueError):
            raise ImutoolError(f"px4: the {section} device id must be an integer, got {value!r}") from None
    return ids


def px4(cal: Calibration, device_ids: dict | None = None) -> str:
    """PX4 ``param set NAME VALUE`` lines (for the MAVLink console / nsh), with the CAL_*0_ID of each
    section's sensor (see :func:`px4_device_ids`)."""
    ids = px4_device_ids(cal, device_ids)
    head = "# imutool calibration for PX4 (paste into the MAVLink console)"
    # CAL_MAG0_xOFF is subtracted by PX4 and in gauss: +hard_iron / 100
    names = {"mag_offset": "CAL_MAG0_{}OFF", "mag_diag": "CAL_MAG0_{}SCALE", "mag_offdiag": "CAL_MAG0_{}ODIAG",
             "acc_offset": "CAL_ACC0_{}OFF", "acc_scale": "CAL_ACC0_{}SCALE", "gyr_offset": "CAL_GYRO0_{}OFF"}
    text = _parameter_file(cal, "px4", head, names, 1.0 / UT_PER_GAUSS, "param set {name} {value:.7g}")
    return text + "".join(f"param set {PX4_ID_PARAMETERS[key][1]} {value}\n" for key, value in ids.items())


def _parameter_file(cal: Calibration, target: str, head: str, names: dict, mag_offset_per_ut: float,
                    line: str) -> str:
    """Autopilot parameters: per-axis offsets/scales, soft iron as diagonal + (xy, xz, yz); the hard iron
    multiplied by ``mag_offset_per_ut`` (the target's unit and sign); one ``line`` per parameter."""
    _require(cal, "accelerometer", "gyroscope", "magnetometer")
    lines, params = [head] + [f"# note: {note}" for note in dropped(cal, target)], []

    def axes(key, values):
        params.extend((names[key].format(axis), value) for axis, value in zip("XYZ", values))

    if cal.magnetometer:
        m = cal.magnetometer
        axes("mag_offset", np.asarray(m.hard_iron) * mag_offset_per_ut)
        axes("mag_diag", np.diag(m.soft_iron))
        axes("mag_offdiag", _off_diagonal(m.soft_iron))
    if cal.accelerometer:
        a = cal.accelerometer
        axes("acc_offset", a.offset)
        axes("acc_scale", np.diag(a.matrix))
    if cal.gyroscope:
        axes("gyr_offset", cal.gyroscope.offset)
    lines += [line.format(name=name, value=value) for name, value in params]
    return "\n".join(lines) + "\n"


def imu_calib(cal: Calibration) -> str:
    """The ROS imu_calib YAML (accelerometer only): a = SM · raw − bias."""
    import yaml

    if cal.accelerometer is None:
        raise ImutoolError("imu_calib needs an accelerometer section (it calibrates only the accelerometer)")
    a = cal.accelerometer
    sm = np.asarray(a.matrix, float)
    doc = {"SM": sm.reshape(-1).tolist(), "bias": (sm @ a.offset).tolist()}
    notes = "".join(f"# note: {note}\n" for note in dropped(cal, "imu_calib"))
    return ("# imutool calibration for imu_calib: a = SM * raw - bias\n" + notes
            + yaml.safe_dump(doc, default_flow_style=None))


def kalibr(cal: Calibration, rostopic: str = "/imu/data_raw") -> str:
    """Kalibr's ``imu.yaml`` (continuous-time noise densities and random walks; the largest axis of each)."""
    noise = cal.noise
    if noise is None or noise.gyroscope is None or noise.accelerometer is None:
        raise ImutoolError("kalibr needs the noise section with gyroscope and accelerometer (run "
                           "'imutool calibrate noise STILL.mcap -o cal.yaml' on a long still recording)")
    value = {f"{sensor}_{key}": float(np.max(getattr(noise, sensor)[key]))
             for sensor in ("accelerometer", "gyroscope") for key in ("noise_density", "random_walk")}
    lines = ["# imutool noise model for Kalibr (Allan deviation; the largest of the three axes)"]
    lines += [f"# note: {note}" for note in dropped(cal, "kalibr")]
    lines += [f"accelerometer_noise_density: {value['accelerometer_noise_density']:.6g}  # m/s^2/sqrt(Hz)",
              f"accelerometer_random_walk: {value['accelerometer_random_walk']:.6g}  # m/s^3/sqrt(Hz)",
              f"gyroscope_noise_density: {value['gyroscope_noise_density']:.6g}  # rad/s/sqrt(Hz)",
              f"gyroscope_random_walk: {value['gyroscope_random_walk']:.6g}  # rad/s^2/sqrt(Hz)",
              f"rostopic: {rostopic}",
              f"update_rate: {noise.sample_rate:.6g}  # Hz"]
    return "\n".join(lines) + "\n"


def c_header(cal: Calibration) -> str:
    """A C99 header with the calibration as ``static const float`` arrays and the equations."""
    _require(cal, "accelerometer", "gyroscope", "magnetometer")
    out = ["/* imutool calibration (generated) */", "#ifndef IMUTOOL_CALIBRATION_H",
           "#define IMUTOOL_CALIBRATION_H", ""]

    def lit(value):
        text = f"{value:.9g}"
        return text + ("f" if any(c in text for c in ".en") else ".0f")

    def vec(name, values, unit):
        body = ", ".join(lit(v) for v in values)
        out.append(f"static const float {name}[3] = {{{body}}};  /* {unit} */")

    def mat(name, matrix):
        rows = ", ".join("{" + ", ".join(lit(v) for v in row) + "}" for row in np.asarray(matrix))
        out.append(f"static const float {name}[3][3] = {{{rows}}};")

    if cal.accelerometer:
        out.append("/* acc = ACC_MATRIX * (raw - ACC_OFFSET), m/s^2 */")
        vec("IMUTOOL_ACC_OFFSET", cal.accelerometer.offset, "m/s^2")
        mat("IMUTOOL_ACC_MATRIX", cal.accelerometer.matrix)
    if cal.gyroscope:
        out.append("/* gyr = GYR_MATRIX * (raw - GYR_OFFSET), rad/s */")
        vec("IMUTOOL_GYR_OFFSET", cal.gyroscope.offset, "rad/s")
        mat("IMUTOOL_GYR_MATRIX", np.eye(3) if cal.gyroscope.matrix is None else cal.gyroscope.matrix)
    if cal.magnetometer:
        out.append("/* mag = MAG_SOFT_IRON * (raw - MAG_HARD_IRON), uT */")
        vec("IMUTOOL_MAG_HARD_IRON", cal.magnetometer.hard_iron, "uT")
        mat("IMUTOOL_MAG_SOFT_IRON", cal.magnetometer.soft_iron)
        out.append(f"static const float IMUTOOL_MAG_FIELD = {lit(cal.magnetometer.field_strength)};  /* uT */")
    out += ["", "#endif /* IMUTOOL_CALIBRATION_H */", ""]
    return "\n".join(out)


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16 with the reflected polynomial 0xA001 (CRC-16/MODBUS when started at 0xFFFF)."""
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def motioncal_packet(cal: Calibration) -> bytes:
    """MotionCal's 68-byte calibration packet; missing sections are sent as zero offsets / identity."""
    _require(cal, "accelerometer", "gyroscope", "magnetometer")
    zerog = cal.accelerometer.offset if cal.accelerometer else np.zeros(3)
    zerorate = cal.gyroscope.offset if cal.gyroscope else np.zeros(3)
    if cal.magnetometer:
        m = cal.magnetometer
        hard, field = m.hard_iron, m.field_strength
        soft = (np.asarray(m.soft_iron) + np.asarray(m.soft_iron).T) / 2
    else:
        hard, field, soft = np.zeros(3), 50.0, np.eye(3)
    values = [*zerog, *zerorate, *hard, field, soft[0, 0], soft[1, 1], soft[2, 2], soft[0, 1], soft[0, 2],
              soft[1, 2]]
    body = MOTIONCAL_HEADER + struct.pack("<16f", *values)
    return body + struct.pack("<H", crc16(body))


def parse_motioncal_packet(packet: bytes) -> dict:
    """Decode a MotionCal packet (checks the header and the CRC) into its named fields."""
    if len(packet) != 68 or packet[:2] != MOTIONCAL_HEADER:
        raise ImutoolError("not a MotionCal calibration packet (68 bytes starting 0x75 0x54)")
    if crc16(packet) != 0:
        raise ImutoolError("MotionCal packet: CRC mismatch")
    v = struct.unpack("<16f", packet[2:66])
    soft = np.array([[v[10], v[13], v[14]], [v[13], v[11], v[15]], [v[14], v[15], v[12]]])
    return {"accel_zerog": v[0:3], "gyro_zerorate": v[3:6], "mag_hardiron": v[6:9], "mag_field": v[9],
            "mag_softiron": soft}


def write_to_port(packet: bytes, port: str, baud: int = 115200) -> None:
    """Send ``packet`` to a serial device (MotionCal's 'send calibration')."""
    import serial

    try:
        with serial.Serial(port, baud, timeout=1, write_timeout=2) as device:
            device.write(packet)
            device.flush()
    except (serial.SerialException, OSError) as exc:
        raise ImutoolError(f"{port}: cannot send the calibration ({exc})") from None
