"""--protocol auto: deciding from the first bytes."""

import os
import struct

import pytest

from devices_support import motion_recording
from imutool.devices.detect import detect
from imutool.devices.fake import FakeDevice


def device_bytes(protocol, n=20, **options):
    device = FakeDevice(motion_recording(n), protocol, **options)
    try:
        return device.banner + b"".join(device.encode(i)[0] for i in range(n))
    finally:
        device.unplug()


@pytest.mark.parametrize("protocol", ["csv", "motioncal", "witmotion"])
def test_each_protocol_is_recognised_even_when_cut_anywhere(protocol):
    data = device_bytes(protocol)
    for start in (0, 1, 5, 17):
        assert detect(data[start:])[0] == protocol


def test_raw_float_lines_are_motioncal_and_label_lines_are_csv():
    assert detect(device_bytes("motioncal", raw_floats=True))[0] == "motioncal"
    assert detect(b"x\nax:1 ay:2 az:3 gx:4 gy:5 gz:6\nax:1 ay:2 az:3 gx:4 gy:5 gz:6\n")[0] == "csv"


def test_not_decided_on_too_little_evidence():
    assert detect(b"")[0] is None
    assert detect(b"1,2,3,4,5,6,7,8,9\r\n1,2,3")[0] is None            # the first line may be cut
    packet = bytes([0x55, 0x51]) + struct.pack("<4h", 0, 0, 2048, 0)
    packet += bytes([sum(packet) & 0xFF])
    assert detect(packet * 2)[0] is None


def test_garbage_is_reported_as_a_probable_baud_problem():
    protocol, why = detect(bytes(range(128, 256)) * 8 + os.urandom(64).replace(b"\x55", b""))
    assert protocol is None and "wrong --baud" in why
    assert detect(b"hello\r\nworld\r\nthis is text\r\n")[0] is None
