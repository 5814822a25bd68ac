"""A fake serial IMU on a pseudo-terminal, for tests and demos without hardware.

It streams a :class:`~imutool.Recording` (e.g. from ``imutool.simulate``) in one of the wire protocols,
byte for byte as the real sketches and devices send it, at a chosen rate, with optional banner text,
garbage, corrupted lines / checksum errors, and a disappearance (the master side closes = unplugged).

>>> device = FakeDevice(recording, protocol="witmotion", rate=200).start()   # doctest: +SKIP
>>> device.path     # '/dev/pts/7': open it with pyserial, or `imutool record --port /dev/pts/7`
"""

from __future__ import annotations

import functools
import math
import operator
import os
import random
import select
import struct
import threading
import time
import tty

import numpy as np

from imutool.devices import motioncal, witmotion

PROTOCOLS = ("csv", "motioncal", "witmotion")
BANNERS = {
    "csv": b"IMU logger v1.2\r\nsensors ok\r\n",
    "motioncal": b"Adafruit SensorLab - Sensor Calibration!\r\nLooking for a 9-DOF sensor... found\r\n",
    "witmotion": b"",
}


class FakeDevice:
    """A pty that sends ``recording`` as ``protocol`` at ``rate`` Hz (default: the recording's rate).

    - ``layout`` (csv): 10, 9, 7 or 6 numbers per line (DESIGN §7 defaults); time in s, SI units.
    - ``uni`` (motioncal): follow each ``Raw:`` integer line with its ``Uni:`` line, as calibration.ino does;
      ``raw_floats``: send ``Raw:`` floats with ", " (calibrated_orientation.ino; gyro in °/s).
    - ``garbage``: probability per sample of a burst of junk bytes before it (never contains 0x55, so
      every intact WitMotion packet stays recoverable); ``corrupt``: probability per sample that one of its
      lines / packets is damaged (a wrong checksum for WitMotion); ``flips``: probability per sample that
      ``flip_bits`` random bits of its bytes (CR LF included) are inverted, as line noise does.
    - ``checksum`` (csv): end each line with an NMEA-style ``*hh`` (XOR of the bytes before the ``*``).
    - ``count``: samples to send (default: the whole recording; ``loop`` repeats it forever); then
      ``then="unplug"`` closes the pty (the device disappears) after ``linger`` s, ``"silent"`` keeps it open.
    - ``wait_for_reader``: start sending once the port is opened (nothing is lost to pyserial's input flush).

    ``sent`` lists the indices of the samples sent intact, ``sent_mag`` those whose magnetometer part is intact,
    ``sent_at`` the monotonic time each intact sample was written and ``damaged`` the samples sent damaged;
    ``blocked`` is the time (s) it waited because the reader's buffer was full (back-pressure).
    """

    def __init__(self, recording, protocol: str = "csv", rate: float | None = None, *, layout: int | None = None,
                 uni: bool = True, raw_floats: bool = False, banner: bool | bytes = True, garbage: float = 0.0,
                 corrupt: float = 0.0, flips: float = 0.0, flip_bits: int = 1, checksum: bool = False,
                 count: int | None = None, loop: bool = False, then: str = "unplug",
                 linger: float = 0.3, wait_for_reader: bool = True, seed: int = 0):
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}")
        self.recording, self.protocol = recording, protocol
        self.rate = float(rate or recording.rate)
        self.layout = layout or (9 if recording.has_mag else 6)
        self.uni, self.raw_floats = uni, raw_floats
        self.banner = BANNERS[protocol] if banner is True else (banner or b"")
        self.garbage, self.corrupt, self.flips, self.flip_bits = garbage, corrupt, flips, flip_bits
        self.checksum = checksum
        self.count = len(recording) if count is None else count
        self.loop, self.then, self.linger = loop, then, linger
        self.wait_for_reader = wait_for_reader
        self._random = random.Random(seed)
        self._mag = recording.mag_held() if recording.has_mag else np.zeros((len(recording), 3))
        self._mag_ok = np.isfinite(self._mag).all(axis=1)
        self._mag[~self._mag_ok] = 0.0
        self.sent: list[int] = []
        self.sent_mag: list[int] = []
        self.sent_at: list[float] = []
        self.damaged: list[int] = []
        self.bytes_sent = 0
        self.blocked = 0.0             # s spent waiting for the reader to make room (back-pressure)
        self._stop = threading.Event()
        self._thread = None
        self.master, slave = os.openpty()
        tty.setraw(slave)              # no echo, no CR->LF: the bytes arrive exactly as written
        os.set_blocking(self.master, False)
        self.path = os.ttyname(slave)
        os.close(slave)                # the reader opens it by path; POLLHUP on the master until then

    # -- control ----------------------------------------------------------------------------------
    def start(self) -> "FakeDevice":
        """Serve in a background thread; returns self."""
        self._thread = threading.Thread(target=self.run, name="fake-imu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop sending and close the pty."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        self.unplug()

    def unplug(self) -> None:
        """Close the master side: a reader's next read fails as with a pulled USB cable."""
        if self.master is not None:
            try:
                os.close(self.master)
            except OSError:
                pass
            self.master = None

    def send(self, data: bytes) -> None:
        """Send raw bytes now (e.g. what a device at another baud rate looks like)."""
        self._write(data)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the device has sent everything (True) or ``timeout`` passed (False)."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- serving ----------------------------------------------------------------------------------
    def run(self) -> None:
        """Send the samples (blocking): the rate is kept by the clock, not by the (ignored) baud rate."""
        try:
            if self.wait_for_reader and not self._wait_for_reader():
                return
            self._write(self.banner)
            start = time.monotonic()
            k = 0
            n = len(self.recording)
            while not self._stop.is_set() and (self.loop or k < self.count):
                due = start + k / self.rate
                delay = due - time.monotonic()
                if delay > 0:
                    time.sleep(min(delay, 0.05))
                    continue
                if delay < -0.5:      # held back (no reader, full buffer): go on from now, no burst
                    start -= delay
                self._send(k % n)
                k += 1
            if not self._stop.is_set():
                if self.then == "unplug":
                    self._wait_until_read()
                    time.sleep(self.linger)
                    self.unplug()
                else:
                    self._stop.wait()
        except OSError:          # the pty was closed under us (stop/unplug): nothing more to send
            pass

    def _wait_for_reader(self) -> bool:
        poller = select.poll()
        poller.register(self.master, select.POLLHUP)
        while not self._stop.is_set():
            if not poller.poll(10):
                time.sleep(0.05)   # opened: let pyserial finish configuring and flushing the port
                return True
        return False

    def _wait_until_read(self, timeout: float = 20.0) -> None:
        """Wait until the reader has taken every byte from the pty: closing the master discards unread
        input, which on a busy machine would look like a recorder losing samples it was never given."""
        import fcntl
        import struct
        import termios

        try:
            probe = os.open(self.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        try:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and not self._stop.is_set():
                unread = struct.unpack("i", fcntl.ioctl(probe, termios.FIONREAD, b"\0\0\0\0"))[0]
                if unread == 0:
                    return
                time.sleep(0.02)
        finally:
            os.close(probe)

    def _write(self, data: bytes) -> None:
        """Write all of ``data``, waiting while the reader's buffer is full (a pty never drops bytes)."""
        view = memoryview(data)
        while view:
            if self._stop.is_set():
                raise OSError("stopped")
            try:
                written = os.write(self.master, view)
            except BlockingIOError:
                waited = time.monotonic()
                select.select([], [self.master], [], 0.05)
                self.blocked += time.monotonic() - waited
                continue
            view = view[written:]
        self.bytes_sent += len(data)

    def capture(self, count: int | None = None) -> bytes:
        """The bytes the device would send for its first ``count`` samples (default: ``count``), banner
        first, with the same damage; ``sent``/``damaged`` are filled as if they had been sent."""
        frames = [self.banner]
        for k in range(self.count if count is None else count):
            data, intact, mag_intact = self.frame(k % len(self.recording))
            frames.append(data)
            self._sent(k % len(self.recording), intact, mag_intact)
        return b"".join(frames)

    def frame(self, i: int) -> tuple[bytes, bool, bool]:
        """The bytes of sample ``i`` with the damage asked for (garbage, corruption, bit flips), and whether
        the sample (and its mag) went out intact."""
        junk = self._junk() if self.garbage and self._random.random() < self.garbage else b""
        damaged = self.corrupt and self._random.random() < self.corrupt
        data, intact, mag_intact = self.encode(i, damaged)
        if self.flips and self._random.random() < self.flips:
            data = self.flip(data)
            intact = mag_intact = False
        return junk + data, intact, mag_intact

    def _send(self, i: int) -> None:
        data, intact, mag_intact = self.frame(i)
        self._write(data)
        self._sent(i, intact, mag_intact)

    def _sent(self, i: int, intact: bool, mag_intact: bool) -> None:
        if not intact:
            self.damaged.append(i)
            return
        self.sent.append(i)
        self.sent_at.append(time.monotonic())
        if mag_intact:
            self.sent_mag.append(i)

    def flip(self, data: bytes) -> bytes:
        """``data`` with ``flip_bits`` different random bits inverted."""
        damaged = bytearray(data)
        for bit in self._random.sample(range(8 * len(data)), min(self.flip_bits, 8 * len(data))):
            damaged[bit // 8] ^= 1 << (bit % 8)
        return bytes(damaged)

    def _junk(self) -> bytes:
        size = self._random.randint(3, 40)
        junk = bytes(self._random.choice([b for b in range(256) if b != 0x55]) for _ in range(size))
        junk += bytes([0xFF])       # never valid text
        return junk + b"\r\n" if self.protocol != "witmotion" else junk

    # -- encoding, as the devices do it -----------------------------------------------------------
    def encode(self, i: int, damaged: bool = False) -> tuple[bytes, bool, bool]:
        """Bytes for sample ``i``, and whether the sample (and its mag) is intact on the wire."""
        if self.protocol == "csv":
            line = self._csv(i)
            if damaged:
                line = line.replace(b",", b",x", 1)
            return line, not damaged, not damaged and self.layout in (9, 10) and self._mag_ok[i]
        if self.protocol == "motioncal":
            lines = self._motioncal(i)
            if damaged:
                lines = [line.replace(b",", b",#", 1) for line in lines]
            return b"".join(lines), not damaged, not damaged
        packets = self._witmotion(i)
        broken = self._random.randrange(len(packets)) if damaged else -1
        if broken >= 0:
            p = packets[broken]
            packets[broken] = p[:10] + bytes([(p[10] + 1) & 0xFF])
        kinds = [p[1] for p in packets]
        lost = kinds[broken] if broken >= 0 else None
        intact = lost not in (0x51, 0x52)
        return b"".join(packets), intact, intact and 0x54 in kinds and lost != 0x54

    def _csv(self, i: int) -> bytes:
        r = self.recording
        values = {10: [r.time[i], *r.acc[i], *r.gyr[i], *self._mag[i]], 9: [*r.acc[i], *r.gyr[i], *self._mag[i]],
                  7: [r.time[i], *r.acc[i], *r.gyr[i]], 6: [*r.acc[i], *r.gyr[i]]}[self.layout]
        line = ",".join(f"{v:.6f}" for v in values).encode()
        if self.checksum:
            line += b"*%02X" % functools.reduce(operator.xor, line, 0)
        return line + b"\r\n"

    def _motioncal(self, i: int) -> list[bytes]:
        r = self.recording
        acc, gyr, mag = r.acc[i], r.gyr[i], self._mag[i]
        dps = gyr * 180.0 / math.pi
        if self.raw_floats:       # calibrated_orientation.ino: Serial.print(x, 4) with ", "
            return [b"Raw: " + ", ".join(f"{v:.4f}" for v in (*acc, *dps, *mag)).encode() + b"\r\n"]
        counts = [int(a * 8192 / motioncal.SKETCH_G) for a in acc] + [int(w * 16) for w in dps] \
            + [int(b * 10) for b in mag]
        lines = [b"Raw:" + ",".join(str(c) for c in counts).encode() + b"\r\n"]
        if self.uni:              # Serial.print(float) has 2 decimals; the gyro is printed with 4
            text = [f"{a:.2f}" for a in acc] + [f"{w:.4f}" for w in gyr] + [f"{b:.2f}" for b in mag]
            lines.append(b"Uni:" + ",".join(text).encode() + b"\r\n")
        return lines

    def _witmotion(self, i: int) -> list[bytes]:
        r = self.recording
        temperature = r.temperature[i] if r.temperature is not None and np.isfinite(r.temperature[i]) else 25.0
        acc = r.acc[i] / witmotion.ACC_SCALE
        gyr = r.gyr[i] / witmotion.GYR_SCALE
        roll = math.degrees(math.atan2(r.acc[i][1], r.acc[i][2]))
        pitch = math.degrees(math.atan2(-r.acc[i][0], math.hypot(r.acc[i][1], r.acc[i][2])))
        packets = [_packet(0x51, [*acc, temperature * 100]), _packet(0x52, [*gyr, temperature * 100]),
                   _packet(0x53, [roll / 180 * 32768, pitch / 180 * 32768, 0, 0x1234])]
        if self.recording.has_mag:
            packets.append(_packet(0x54, [*(self._mag[i] / 0.1), temperature * 100]))   # counts of 1 mG
        return packets


def _packet(kind: int, values) -> bytes:
    ints = [int(max(-32768, min(32767, round(v)))) for v in values]
    body = bytes([witmotion.HEADER, kind]) + struct.pack("<4h", *ints)
    return body + bytes([witmotion.checksum(body)])


def serve(recording, protocol: str = "csv", rate: float | None = None, announce=print, **options) -> None:
    """Serve ``recording`` on a new pty until Ctrl-C (repeating it unless ``loop=False``), announcing the path.

    For ``imutool simulate SCENARIO --serve-pty``: ``announce(path)`` prints it on stdout.
    """
    options.setdefault("loop", True)
    device = FakeDevice(recording, protocol, rate, **options)
    announce(device.path)
    try:
        device.run()
    except KeyboardInterrupt:
        pass
    finally:
        device.stop()
