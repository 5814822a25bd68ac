"""MotionCal / Adafruit Raw: and Uni: lines: formulas, pairing, and a 100 Hz device on a real pty."""

import io
import math

import numpy as np
import pytest

from devices_support import motion_recording
from imutool.devices import stream
from imutool.devices.fake import FakeDevice
from imutool.devices.motioncal import MotionCalParser

DEG = math.pi / 180


def parse(data: bytes):
    parser = MotionCalParser()
    return parser.parse(io.BytesIO(data)), parser


def test_raw_integers_use_the_adafruit_sketch_scales():
    # int(a*8192/9.8): 8192 -> 9.8 m/s²; int(w_dps*16): 160 -> 10 °/s; int(B*10): 455 -> 45.5 µT
    samples, _ = parse(b"Raw:0,-4096,8192,160,0,-16,455,-100,0\r\n")
    s = samples[0]
    assert s.acc == pytest.approx((0, -4.9, 9.8))
    assert s.gyr == pytest.approx((10 * DEG, 0, -1 * DEG))
    assert s.mag == pytest.approx((45.5, -10.0, 0))
    assert s.time is None


def test_raw_floats_are_si_with_gyro_in_degrees():
    samples, parser = parse(b"Raw: 0.1200, -0.0500, 9.8100, 10.0000, 0.0000, -1.5000, 20.5, -3.25, 40.0\r\n")
    s = samples[0]
    assert s.acc == pytest.approx((0.12, -0.05, 9.81))
    assert s.gyr == pytest.approx((10 * DEG, 0, -1.5 * DEG))
    assert s.mag == pytest.approx((20.5, -3.25, 40.0))
    assert "floats" in parser.raw_units["Raw"]


def test_a_raw_uni_pair_is_one_sample_taken_from_uni():
    data = (b"Adafruit SensorLab - Sensor Calibration!\r\n"
            b"Raw:0,0,8192,16,0,0,455,0,0\r\nUni:0.01,0.02,9.81,0.0175,0.0000,0.0000,45.51,0.00,0.00\r\n"
            b"Raw:0,0,8191,16,0,0,455,0,0\r\nUni:0.03,0.02,9.80,0.0174,0.0000,0.0000,45.52,0.00,0.00\r\n")
    samples, parser = parse(data)
    assert len(samples) == 2
    assert samples[0].acc == (0.01, 0.02, 9.81) and samples[1].mag == (45.52, 0.0, 0.0)
    assert samples[0].gyr[0] == 0.0175      # Uni gyro is rad/s
    assert parser.rejected == {"other line": 1}


def test_lone_raw_lines_and_damaged_lines():
    data = b"aw:1,2,3\r\nRaw:1,2,3,4,5,6,7,8,9\r\nRaw:1,2,3\r\nRaw:1,2,x,4,5,6,7,8,9\r\nRaw:9,2,3,4,5,6,7,8,9\r\n"
    samples, parser = parse(data)
    assert [round(s.acc[0] * 8192 / 9.8) for s in samples] == [1, 9]
    assert parser.rejected == {"other line": 1, "wrong field count": 1, "bad number": 1}


@pytest.mark.parametrize("uni", [False, True])
def test_100_hz_device_on_a_pty_every_sample_in_si(uni):
    rec = motion_recording(150, rate=100, seed=3)
    device = FakeDevice(rec, "motioncal", rate=100, uni=uni, garbage=0.05, corrupt=0.03, seed=1).start()
    batches = []
    try:
        with stream(device.path, protocol="auto", timeout=2) as source:
            with pytest.raises(Exception, match="device lost"):     # the fake unplugs after its last sample
                for batch in source:
                    batches.append(batch)
            assert source.protocol == "motioncal"
    finally:
        device.stop()
    acc = np.concatenate([b.acc for b in batches])
    gyr = np.concatenate([b.gyr for b in batches])
    mag = np.concatenate([b.mag for b in batches])
    sent = device.sent
    assert len(sent) > 130 and len(acc) == len(sent)
    if uni:      # 2 decimals for acc and mag, 4 for gyro rad/s
        tol = (0.005 + 1e-9, 0.00005 + 1e-9, 0.005 + 1e-9)
    else:        # truncated counts: one count of 9.8/8192 m/s², 1/16 °/s, 0.1 µT
        tol = (9.8 / 8192, DEG / 16, 0.1)
    assert np.abs(acc - rec.acc[sent]).max() <= tol[0]
    assert np.abs(gyr - rec.gyr[sent]).max() <= tol[1]
    assert np.abs(mag - rec.mag[sent]).max() <= tol[2]
