"""devices.stream on a real pty with pyserial: batches, timing, errors, and what closing does."""

import io
import select
import time

import numpy as np
import pytest
import serial

from devices_support import motion_recording
from imutool.devices import DeviceError, list_ports, stream
from imutool.devices.fake import FakeDevice
from imutool.errors import ImutoolError


def test_batches_come_every_tenth_of_a_second_even_without_data():
    device = FakeDevice(motion_recording(100), "csv", rate=50, count=0, then="silent", banner=False).start()
    try:
        with stream(device.path, timeout=1.0) as source:
            start, sizes = time.monotonic(), []
            with pytest.raises(DeviceError, match="no data for 1 s") as error:
                for batch in source:
                    sizes.append(len(batch))
            assert error.value.reason == "no data"
            assert 5 <= len(sizes) <= 13 and not any(sizes)
            assert 0.95 < time.monotonic() - start < 2.5
    finally:
        device.stop()


def test_host_time_is_monotonic_and_follows_the_device_rate():
    rec = motion_recording(100, rate=100)
    device = FakeDevice(rec, "csv", rate=100).start()
    try:
        with stream(device.path) as source:
            batches = []
            with pytest.raises(DeviceError, match="device lost"):
                for batch in source:
                    batches.append(batch)
            assert source.meta()["time_source"] == "host monotonic"
    finally:
        device.stop()
    t = np.concatenate([b.time for b in batches])
    assert len(t) == 100 and np.all(np.diff(t) > 0)
    assert (t[-1] - t[0]) == pytest.approx(99 / 100, abs=0.1)
    assert all(b.meta["protocol"] == "csv" for b in batches)


def test_device_timestamps_are_used_when_present():
    rec = motion_recording(60, rate=100)
    device = FakeDevice(rec, "csv", rate=200, layout=10).start()
    try:
        with stream(device.path) as source:
            batches = []
            with pytest.raises(DeviceError):
                for batch in source:
                    batches.append(batch)
    finally:
        device.stop()
    t = np.concatenate([b.time for b in batches])
    assert np.abs(t - rec.time[device.sent]).max() < 1e-6


def test_closing_the_stream_closes_the_port():
    device = FakeDevice(motion_recording(1000), "csv", rate=100).start()
    try:
        source = stream(device.path)
        next(source)
        source.close()
        poller = select.poll()
        poller.register(device.master, select.POLLHUP)
        assert poller.poll(1000)          # no reader any more
        assert serial.Serial(device.path, exclusive=True).close() is None   # free again
    finally:
        device.stop()


def test_request_stop_ends_after_a_last_batch_with_everything_received():
    device = FakeDevice(motion_recording(1000), "witmotion", rate=200).start()
    try:
        with stream(device.path) as source:
            total = 0
            for i, batch in enumerate(source):
                total += len(batch)
                if i == 5:
                    source.request_stop()
            assert total == source.samples > 50
    finally:
        device.stop()


def test_missing_and_busy_ports_are_clear_errors(tmp_path):
    with pytest.raises(ImutoolError, match="/dev/ttyNOPE: no such serial port"):
        stream("/dev/ttyNOPE")
    device = FakeDevice(motion_recording(10), "csv")
    try:
        holder = serial.Serial(device.path, exclusive=True)
        with pytest.raises(ImutoolError, match="port is busy"):
            stream(device.path)
        holder.close()
    finally:
        device.unplug()
    assert isinstance(list_ports(), list)


def test_undetectable_protocol_and_wrong_baud():
    device = FakeDevice(motion_recording(10), "csv", count=0, then="silent", banner=bytes(range(128, 255)) * 40)
    device.start()
    try:
        with stream(device.path, detect_seconds=0.3) as source:
            with pytest.raises(DeviceError, match="cannot detect the protocol.*wrong --baud") as error:
                list(source)
            assert error.value.reason == "undetectable"
    finally:
        device.stop()


def test_a_file_of_captured_bytes_replays(tmp_path):
    rec = motion_recording(50)
    device = FakeDevice(rec, "witmotion")
    data = b"".join(device.encode(i)[0] for i in range(50))
    device.unplug()
    capture = tmp_path / "capture.bin"
    capture.write_bytes(data)
    for source in (io.BytesIO(data), str(capture)):
        batches = list(stream(source))
        assert sum(len(b) for b in batches) == 50 and batches[-1].meta["protocol"] == "witmotion"
        np.testing.assert_allclose(np.concatenate([b.acc for b in batches]), rec.acc, atol=0.003)


def test_device_time_going_backwards_or_repeating_is_skipped_and_counted():
    lines = b"boot\r\n" + b"".join(f"{t},0,0,9.8,0,0,0\r\n".encode() for t in (1.0, 2.0, 1.5, 3.0, 3.0))
    with stream(io.BytesIO(lines)) as source:
        t = np.concatenate([b.time for b in source])
        assert t.tolist() == [1.0, 2.0, 3.0]                 # strictly increasing device time
        assert source.rejected()["time went backwards"] == 1
        assert source.rejected()["repeated timestamp"] == 1  # 0.1 s resolution: a repeat is no real sample


def times_through_stream(times, fmt="{:.4f}"):
    lines = b"boot\r\n" + b"".join(f"{fmt.format(t)},0,0,9.8,0,0,0\r\n".encode() for t in times)
    with stream(io.BytesIO(lines)) as source:
        return np.concatenate([b.time for b in source]).tolist(), source.rejected()


def test_a_flipped_timestamp_digit_is_rejected_and_costs_no_intact_sample():
    times = [round(0.001 * i, 4) for i in range(100)]
    flipped = list(times)
    flipped[40] = 0.0480           # 0.0400: a digit flipped upwards, far ahead
    flipped[60] = 0.0620           # 0.0600: flipped by two periods only, the next sample fits before it
    flipped[80] = 8.0800           # 0.0800: a leading digit
    kept, rejected = times_through_stream(flipped)
    assert kept == [t for i, t in enumerate(times) if i not in (40, 60, 80)]
    assert rejected == {"banner or text": 1, "time jump": 2, "time out of order": 1}


def test_a_device_that_pauses_or_loses_lines_keeps_its_samples():
    times = [0.001 * i for i in range(50)] + [5.0 + 0.001 * i for i in range(50)]
    del times[20:23]                # three lines lost on the wire
    kept, rejected = times_through_stream(times)
    assert kept == pytest.approx(times) and rejected == {"banner or text": 1}


def test_coarse_timestamps_may_repeat():
    ms = [int(i * 0.8) for i in range(200)]        # millis() at 1.25 kHz: every fifth value repeats
    kept, rejected = times_through_stream(ms, fmt="{:d}")
    assert kept == ms and rejected == {"banner or text": 1}
