"""WitMotion WT901 packets: manual formulas, checksums, resync, groups, and a 200 Hz device on a pty."""

import io
import math
import struct

import numpy as np
import pytest

from devices_support import motion_recording
from imutool.devices import stream
from imutool.devices.fake import FakeDevice
from imutool.devices.witmotion import WitMotionParser


def packet(kind, a, b, c, d=0, bad=False):
    body = bytes([0x55, kind]) + struct.pack("<4h", a, b, c, d)
    return body + bytes([(sum(body) + bad) & 0xFF])


def group(acc=(0, 0, 2048), gyr=(0, 0, 0), mag=(100, -200, 300)):
    return packet(0x51, *acc, 2512) + packet(0x52, *gyr, 330) + packet(0x53, 0, 0, 0, 0) + packet(0x54, *mag, 0)


def parse(data):
    parser = WitMotionParser()
    return parser.parse(io.BytesIO(data)), parser


def test_manual_formulas():
    # acc v/32768*16*9.8: 2048 -> 9.8 m/s²; gyro v/32768*2000 °/s: 16384 -> 1000 °/s; mag counts as mG
    samples, parser = parse(group(acc=(2048, -1024, 0), gyr=(16384, 0, -164), mag=(450, 0, -10)))
    s = samples[0]
    assert s.acc == pytest.approx((9.8, -4.9, 0))
    assert s.gyr == pytest.approx((math.radians(1000), 0, math.radians(-164 / 32768 * 2000)))
    assert s.mag == pytest.approx((45.0, 0, -1.0))
    assert s.temperature == pytest.approx(25.12)
    assert not parser.rejected


def test_resync_after_garbage_that_contains_the_header_byte():
    data = b"\x55\x51\x00\x55\x55\x52junk" + group() + b"\x55" * 7 + group(acc=(1, 2, 3))
    samples, parser = parse(data)
    assert len(samples) == 2 and samples[1].acc == pytest.approx(tuple(v / 32768 * 16 * 9.8 for v in (1, 2, 3)))
    assert parser.rejected["garbage bytes"] > 0   # (0x55 0x55 right after a packet also counts as a bad packet)


def test_checksum_errors_lose_only_what_they_damage():
    good = group()
    bad_mag = packet(0x51, 1, 1, 1) + packet(0x52, 0, 0, 0) + packet(0x54, 1, 1, 1, bad=True)
    bad_gyr = packet(0x51, 2, 2, 2) + packet(0x52, 0, 0, 0, bad=True) + packet(0x54, 1, 1, 1)
    samples, parser = parse(good + bad_mag + good + bad_gyr + good)
    assert len(samples) == 4                            # the group without gyro is dropped
    assert [s.mag is None for s in samples] == [False, True, False, False]
    assert parser.rejected["checksum error"] == 2 and parser.rejected["incomplete group"] == 1


def test_stream_started_mid_group_and_split_anywhere():
    data = group()[5:] + group(acc=(7, 7, 7)) * 20
    whole, _ = parse(data)
    parser = WitMotionParser()
    pieces = []
    for i in range(0, len(data), 7):
        pieces += parser.feed(data[i:i + 7])
    assert pieces + parser.flush() == whole and len(whole) == 20


def test_time_packet_gives_device_time():
    when = bytes([26, 12, 14, 20, 15, 30]) + struct.pack("<H", 250)
    body = bytes([0x55, 0x50]) + when
    time_packet = body + bytes([sum(body) & 0xFF])
    samples, _ = parse(time_packet + group() + group())
    assert samples[0].time == pytest.approx(1797279330.25) and samples[1].time is None


def test_200_hz_device_on_a_pty_every_sample_in_si():
    rec = motion_recording(400, rate=200, seed=5)
    device = FakeDevice(rec, "witmotion", rate=200, garbage=0.03, corrupt=0.03, seed=2).start()
    batches = []
    try:
        with stream(device.path, timeout=2) as source:
            with pytest.raises(Exception, match="device lost"):
                for batch in source:
                    batches.append(batch)
            assert source.protocol == "witmotion"
            assert source.rejected()["checksum error"] > 0
    finally:
        device.stop()
    acc = np.concatenate([b.acc for b in batches])
    gyr = np.concatenate([b.gyr for b in batches])
    assert len(device.sent) > 360 and len(acc) == len(device.sent)
    assert np.abs(acc - rec.acc[device.sent]).max() <= 0.5 * 16 * 9.8 / 32768 + 1e-12
    assert np.abs(gyr - rec.gyr[device.sent]).max() <= 0.5 * math.radians(2000 / 32768) + 1e-12
    mag_time = np.concatenate([b.mag_time for b in batches])
    mag = np.concatenate([b.mag for b in batches])
    assert len(mag) == len(device.sent_mag)
    assert np.abs(mag - rec.mag[device.sent_mag]).max() <= 0.05 + 1e-9
    assert np.isin(mag_time, np.concatenate([b.time for b in batches])).all()
