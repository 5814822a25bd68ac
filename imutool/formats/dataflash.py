"""ArduPilot DataFlash logs (``.bin``), read with pymavlink.

IMU: ``IMU`` messages (``GyrX..Z`` rad/s, ``AccX..Z`` m/s², temperature ``T`` °C), one instance: logs since
ArduPilot 4.0 carry it in the field ``I``, older ones log ``IMU``, ``IMU2``, ``IMU3``. Magnetometer: ``MAG``
(``MagX..Z`` in milligauss, ×0.1 → µT), ``I`` or ``MAG2``/``MAG3`` the same way. ``MagX..Z`` are the field
as ArduPilot corrected it: the offsets it added (``OfsX..Z``, the ``COMPASS_OFS`` parameters; motor
compensation ``MOfsX..Z``/``MOX..Z``) are kept in ``meta["dataflash"]``. Time: ``TimeUS`` µs since boot, or
``TimeMS`` ms in old logs. A log without IMU messages reads as a magnetometer-only recording.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
import tempfile
import warnings

import numpy as np

from imutool.errors import ImutoolError

UT_PER_MILLIGAUSS = 0.1
#: the parameters holding each sensor instance's device id ({} is "" for instance 0, else instance + 1)
ID_PARAMETERS = {"acc": "INS_ACC{}_ID", "gyro": "INS_GYR{}_ID", "mag": "COMPASS_DEV_ID{}"}
MAGIC = b"\xa3\x95"        # every message starts with these two bytes


def _spec(text: str | None, base: str) -> int | None:
    """'IMU' / 'IMU2' / 'IMU:1' (``base`` 'IMU') -> the instance number 0 / 1 / 1."""
    if text is None:
        return None
    found = re.fullmatch(rf"{base}(\d?)(?::(\d+))?", text.strip().upper())
    if not found or (found[1] and found[2]):
        raise ImutoolError(f"topic {text!r}: expected {base}, {base}2, {base}3 or {base}:N")
    return int(found[2]) if found[2] else (int(found[1]) - 1 if found[1] else 0)


@contextlib.contextmanager
def _stderr_captured():
    """What is written to stderr meanwhile (by Python or C code, file descriptor 2) and by Python to stdout,
    kept from the user."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink, contextlib.redirect_stderr(io.StringIO()) as python, \
            contextlib.redirect_stdout(python):       # some of its complaints go to stdout, which is data
        os.dup2(sink.fileno(), 2)
        try:
            yield python
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            python.write(sink.read().decode(errors="replace"))


def _forward_reader():
    """pymavlink's binary reader, made to refuse a message that does not move it forward: a damaged FMT
    record declaring a length below the 3-byte header makes pymavlink step back and read it forever."""
    from pymavlink import DFReader

    class ForwardReader(DFReader.DFReader_binary):
        def _parse_next(self):
            start = self.offset
            message = super()._parse_next()
            if message is not None and self.offset <= start:
                raise ValueError(f"the message at byte {start:,} is shorter than its header (a damaged FMT record)")
            return message

    return ForwardReader


class _Log:
    """The messages of one DataFlash log, by name, as lists of pymavlink messages."""

    def __init__(self, name: str):
        self.name = name
        with _stderr_captured() as chatter:   # pymavlink prints bad headers (Python and its Cython indexer)
            try:
                self.reader = _forward_reader()(name, zero_time_base=False)
                self.messages = {}
                wanted = [f"{base}{n}" for base in ("IMU", "MAG") for n in ("", "2", "3")]
                while (message := self.reader.recv_match(type=wanted)) is not None:
                    self.messages.setdefault(message.get_type(), []).append(message)
            except OSError:
                raise
            except Exception as exc:    # pymavlink raises bare Exception (and others) for a damaged FMT
                raise ImutoolError(f"{name}: a damaged DataFlash log ({' '.join(str(exc).split())}); "
                                   f"pymavlink cannot read it") from None
        self.damaged = bool(chatter.getvalue())
        self.parameters = dict(self.reader.params)      # PARM messages: the last value of each


    def truncated(self) -> bool:
        """Whether the last record runs past the end of the file."""
        offsets = [(found[-1], kind) for kind, found in enumerate(self.reader.offsets) if found]
        if not offsets:
            return False
        last, kind = max(offsets)
        return last + self.reader.formats[kind].len > self.reader.data_len

    def instance(self, base: str, instance: int) -> list:
        """The messages of ``base`` ('IMU', 'MAG') of one instance (field I, or the name IMU2…)."""
        plain = self.messages.get(base, [])
        if plain and "I" in plain[0].get_fieldnames():
            return [m for m in plain if m.I == instance]
        return self.messages.get(base if instance == 0 else f"{base}{instance + 1}", [])

    def instances(self, base: str) -> list:
        plain = self.messages.get(base, [])
        if plain and "I" in plain[0].get_fieldnames():
            return sorted({m.I for m in plain})
        return [k for k, suffix in enumerate(("", "2", "3")) if self.messages.get(base + suffix)]


def _time(messages: list) -> np.ndarray:
    """Seconds since boot: TimeUS (µs), or TimeMS (ms) in old logs."""
    if "TimeUS" in messages[0].get_fieldnames():
        return _columns(messages, ("TimeUS",))[:, 0] * 1e-6
    return _columns(messages, ("TimeMS",))[:, 0] * 1e-3


def _columns(messages: list, names) -> np.ndarray:
    try:
        rows = [[getattr(m, name) for name in names] for m in messages]
    except AttributeError as exc:       # a damaged FMT record: the message lacks the field
        raise ImutoolError(f"a damaged DataFlash log: {messages[0].get_type()} messages have no field "
                           f"{exc.name or exc}") from None
    return np.array(rows, dtype=np.float64).reshape(-1, len(names))


def _open(name: str, stacklevel: int = 4) -> _Log:
    """The parsed log (a warning when it is truncated or damaged)."""
    with open(name, "rb") as stream:
        if stream.read(2) != MAGIC:
            raise ImutoolError(f"{name}: not an ArduPilot DataFlash log (it does not start with the bytes A3 95)")
    log = _Log(name)
    truncated = log.truncated()
    log.reader.close()
    if truncated or log.damaged:
        warnings.warn(f"{name}: the log is truncated or damaged: read every complete message", stacklevel=stacklevel)
    return log


def read(path, options):
    """Read a DataFlash log into a :class:`~imutool.Recording` (SI units, mag in µT, time in s since boot)."""
    name = str(path)
    log = _open(name)
    imu_instance = _spec(options.imu_topic, "IMU") or 0
    mag_instance = _spec(options.mag_topic, "MAG") or 0
    imu, mag = log.instance("IMU", imu_instance), log.instance("MAG", mag_instance)
    found = f"IMU instances {log.instances('IMU') or 'none'}, MAG instances {log.instances('MAG') or 'none'}"
    if options.imu_topic is not None and not imu:
        raise ImutoolError(f"{name}: no IMU instance {imu_instance} in the log ({found})")
    if options.mag_topic is not None and not mag:
        raise ImutoolError(f"{name}: no MAG instance {mag_instance} in the log ({found})")
    if not imu and not mag:
        raise ImutoolError(f"{name}: no IMU or MAG messages in the log (was IMU and compass logging off? "
                           f"set LOG_BITMASK)")
    meta = {"source": name, "format": "dataflash", "topics": {}, "dataflash": {}}
    if imu:
        meta["topics"]["imu"] = f"IMU instance {imu_instance}"
    if mag:
        meta["topics"]["mag"] = f"MAG instance {mag_instance}"
    ids = _device_ids(log.parameters, imu_instance if imu else None, mag_instance if mag else None)
    if ids:
        meta["device_ids"] = ids
    try:
        return _recording(imu, mag, meta)
    except ImutoolError as exc:     # a damaged format; time going backwards (a log of several boots)
        raise ImutoolError(f"{name}: {exc}") from None


def read_instances(path) -> dict:
    """Every IMU instance of a log from one parse: {'IMU': Recording, 'IMU2': …}; the magnetometer
    (instance 0) goes with the first."""
    name = str(path)
    log = _open(name, stacklevel=4)
    instances = log.instances("IMU") or [None]      # None: a magnetometer-only log
    if instances == [None] and not log.instance("MAG", 0):
        raise ImutoolError(f"{name}: no IMU or MAG messages in the log (was IMU and compass logging off? "
                           f"set LOG_BITMASK)")
    recordings = {}
    for k in instances:
        label = "IMU" if not k else f"IMU{k + 1}"
        meta = {"source": name, "format": "dataflash", "topics": {}, "dataflash": {}}
        if k is not None:
            meta["topics"]["imu"] = f"IMU instance {k}"
        mag = log.instance("MAG", 0) if k == instances[0] else []
        if mag:
            meta["topics"]["mag"] = "MAG instance 0"
        ids = _device_ids(log.parameters, k, 0 if mag else None)
        if ids:
            meta["device_ids"] = ids
        try:
            recordings[label] = _recording(log.instance("IMU", k) if k is not None else [], mag, meta)
        except ImutoolError as exc:
            raise ImutoolError(f"{name}: {label}: {exc}") from None
    return recordings


def _device_ids(parameters: dict, imu_instance: int | None, mag_instance: int | None) -> dict:
    """{"acc", "gyro", "mag": device id} of the instances read (None: not read), from the INS_ACC_ID,
    INS_GYR_ID and COMPASS_DEV_ID parameters (INS_ACC2_ID, COMPASS_DEV_ID2… for the others); 0 is unknown."""
    chosen = {"acc": imu_instance, "gyro": imu_instance, "mag": mag_instance}
    ids = {}
    for sensor, instance in chosen.items():
        if instance is not None:
            value = parameters.get(ID_PARAMETERS[sensor].format(str(instance + 1) if instance else ""))
            if value:
                ids[sensor] = int(value)
    return ids


def _recording(imu: list, mag: list, meta: dict):
    from imutool.recording import Recording
    time, acc, gyr, temperature = np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), None
    if imu:
        time = _time(imu)
        gyr = _columns(imu, ("GyrX", "GyrY", "GyrZ"))
        acc = _columns(imu, ("AccX", "AccY", "AccZ"))
        if "T" in imu[0].get_fieldnames():
            temperature = _columns(imu, ("T",))[:, 0]
    else:
        meta.setdefault("notes", []).append("no IMU messages in the log: a magnetometer-only recording")
    mag_time = mag_values = None
    if mag:
        mag_time = _time(mag)
        mag_values = _columns(mag, ("MagX", "MagY", "MagZ")) * UT_PER_MILLIGAUSS
        fields = mag[0].get_fieldnames()
        for key, names in (("mag_offsets_mGauss", ("OfsX", "OfsY", "OfsZ")),
                           ("mag_motor_offsets_mGauss", ("MOfsX", "MOfsY", "MOfsZ")),
                           ("mag_motor_offsets_mGauss", ("MOX", "MOY", "MOZ"))):
            if all(name in fields for name in names):     # the last logged values
                meta["dataflash"][key] = _columns(mag[-1:], names)[0].tolist()
        meta.setdefault("notes", []).append(
            "MAG MagX..Z include the offsets OfsX..Z (COMPASS_OFS) ArduPilot applied: raw = Mag - Ofs")
    return Recording(time=time, acc=acc, gyr=gyr, mag=mag_values, mag_time=mag_time, temperature=temperature,
                     meta=meta)
