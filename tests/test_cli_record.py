"""`imutool record` end to end: the real command in a subprocess, reading a fake device on a real pty."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

import imutool
from conftest import imutool_command, run_imutool
from devices_support import motion_recording, noise_counts
from imutool.recording import Recording
from imutool.devices.fake import FakeDevice

DEG = np.pi / 180


def start_record(*args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(imutool_command() + ["record", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, **kwargs)


def wait_for_samples(device, count, timeout=10.0):
    end = time.monotonic() + timeout
    while len(device.sent) < count and time.monotonic() < end:
        time.sleep(0.02)


def assert_prefix_of_sent(rec, device, source, atol):
    """The file holds exactly the first len(rec) samples the device sent intact, in order."""
    n = len(rec)
    assert 0 < n <= len(device.sent)
    sent = device.sent[:n]
    np.testing.assert_allclose(rec.acc, source.acc[sent], atol=atol[0], rtol=0)
    np.testing.assert_allclose(rec.gyr, source.gyr[sent], atol=atol[1], rtol=0)


CSV_TOL = (5e-7 + 1e-12, 5e-7 + 1e-12)


def test_duration_with_garbage_json_summary(tmp_path):
    source = motion_recording(2000, rate=200)
    out = tmp_path / "run.csv"
    with FakeDevice(source, "csv", rate=200, garbage=0.05, corrupt=0.05) as device:
        proc = run_imutool("record", "--port", device.path, "--duration", 1.5, "-o", out, "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    rec = imutool.load(out)
    assert summary["reason"] == "duration" and summary["clean"] and summary["protocol"] == "csv"
    assert summary["samples"] == len(rec) == len(rec.mag) and 250 < len(rec) < 340
    assert summary["rejected"]["not text"] > 0 and summary["rejected"]["banner or text"] > 2
    assert_prefix_of_sent(rec, device, source, CSV_TOL)
    np.testing.assert_allclose(rec.mag, source.mag[device.sent[:len(rec)]], atol=5e-7, rtol=0)
    assert np.all(np.diff(rec.time) > 0)
    assert "recorded" in proc.stderr and "duration" in proc.stderr
    assert not proc.stderr.count("\x1b[")        # no live display when stderr is not a terminal


def test_unplugged_device_keeps_every_sample_and_exits_1(tmp_path):
    source = motion_recording(300, rate=200)
    out = tmp_path / "wt.csv"
    with FakeDevice(source, "witmotion", rate=200, corrupt=0.02, garbage=0.02, count=300) as device:
        proc = run_imutool("record", "--port", device.path, "-o", out)
    assert proc.returncode == 1
    assert "device lost" in proc.stderr.splitlines()[-1] and "Traceback" not in proc.stderr
    rec = imutool.load(out)
    assert len(rec) == len(device.sent) > 280             # every sample sent is in the file
    assert_prefix_of_sent(rec, device, source, (0.5 * 16 * 9.8 / 32768, 0.5 * 2000 / 32768 * DEG))
    assert len(rec.mag) == len(device.sent_mag)


def test_motioncal_raw_lines_end_to_end(tmp_path):
    source = motion_recording(150, rate=100)
    out = tmp_path / "mc.csv"
    with FakeDevice(source, "motioncal", rate=100, uni=False, count=150) as device:
        proc = run_imutool("record", "--port", device.path, "--protocol", "motioncal", "-o", out)
    assert proc.returncode == 1 and "device lost" in proc.stderr
    rec = imutool.load(out)
    assert len(rec) == len(device.sent) == 150
    assert_prefix_of_sent(rec, device, source, (9.8 / 8192, DEG / 16))
    assert np.abs(rec.mag - source.mag).max() <= 0.1


@pytest.mark.parametrize("sig, reason", [(signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated")])
def test_signals_finish_the_file(tmp_path, sig, reason):
    source = motion_recording(4000, rate=500)
    out = tmp_path / "sig.csv"
    with FakeDevice(source, "csv", rate=500, layout=10) as device:
        proc = start_record("--port", device.path, "-o", out, "--json")
        wait_for_samples(device, 400)
        sent_before = sum(t < time.monotonic() - 0.3 for t in device.sent_at)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 0, stderr.decode()
    summary = json.loads(stdout)
    assert summary["reason"] == reason
    rec = imutool.load(out)
    assert len(rec) == summary["samples"] >= sent_before > 150
    assert_prefix_of_sent(rec, device, source, CSV_TOL)
    np.testing.assert_allclose(rec.time, source.time[device.sent[:len(rec)]], atol=5e-7)   # device time


def test_closed_stdout_pipe_ends_cleanly():
    source = motion_recording(4000, rate=500)
    with FakeDevice(source, "csv", rate=500) as device:
        proc = start_record("--port", device.path)
        header = proc.stdout.readline()
        first = proc.stdout.readline()
        proc.stdout.close()             # like `| head -2`
        proc.wait(timeout=10)
        stderr = proc.stderr.read().decode()
    assert header.startswith(b"time,ax,ay,az") and first.count(b",") == 9
    assert proc.returncode == 0, stderr
    assert "pipe closed" in stderr and "Traceback" not in stderr


def test_bad_port_busy_port_and_bad_options(tmp_path):
    proc = run_imutool("record", "--port", "/dev/ttyNOPE", "-o", tmp_path / "x.csv")
    assert proc.returncode == 1 and proc.stderr.startswith("imutool: error: /dev/ttyNOPE: no such serial port")
    device = FakeDevice(motion_recording(10), "csv")
    try:
        import serial
        holder = serial.Serial(device.path, exclusive=True)
        proc = run_imutool("record", "--port", device.path, "-o", tmp_path / "x.csv")
        holder.close()
    finally:
        device.unplug()
    assert proc.returncode == 1 and "port is busy" in proc.stderr and len(proc.stderr.splitlines()) == 1
    assert run_imutool("record", "--port", "/dev/null", "--json").returncode == 2
    assert not list(tmp_path.iterdir())


def test_silent_device_and_undetectable_protocol(tmp_path):
    out = tmp_path / "x.csv"
    with FakeDevice(motion_recording(10), "csv", count=0, then="silent", banner=False) as device:
        proc = run_imutool("record", "--port", device.path, "--timeout", 1, "-o", out)
    assert proc.returncode == 1 and "no data for 1 s" in proc.stderr.splitlines()[-1]
    with FakeDevice(motion_recording(10), "csv", count=0, then="silent", banner=os.urandom(3000)) as device:
        proc = run_imutool("record", "--port", device.path, "--timeout", 1, "-o", out)
    assert proc.returncode == 1 and "cannot detect the protocol" in proc.stderr
    assert "--protocol" in proc.stderr.splitlines()[-1]
    assert not out.exists()          # nothing was recorded, so no empty file either


def test_wrong_baud_garbage_with_explicit_protocol_keeps_what_was_recorded(tmp_path):
    source = motion_recording(100, rate=100)
    out = tmp_path / "x.csv"
    junk = bytes(b for b in os.urandom(6000) if b not in (10, 13))
    with FakeDevice(source, "csv", rate=100, count=100, then="silent") as device:
        device.linger = 0
        proc = start_record("--port", device.path, "--protocol", "csv", "--timeout", 1, "-o", out)
        wait_for_samples(device, 100)
        time.sleep(0.1)
        device.send(junk)       # the device starts talking at another baud rate
        stdout, stderr = proc.communicate(timeout=10)
    assert proc.returncode == 1 and b"no valid samples for 1 s" in stderr
    assert len(imutool.load(out)) == len(device.sent) == 100


def test_list_ports_completion_and_help():
    proc = run_imutool("record", "--list-ports", "--json")
    assert proc.returncode == 0
    ports = [p["device"] for p in json.loads(proc.stdout)["ports"]]
    env = dict(os.environ, _IMUTOOL_COMPLETE="bash_complete", COMP_WORDS="imutool record --port /dev/",
               COMP_CWORD="3")
    done = subprocess.run(imutool_command(), env=env, capture_output=True, text=True, timeout=30)
    completed = [line.split(",", 1)[1] for line in done.stdout.splitlines()]
    assert completed == [p for p in ports if p.startswith("/dev/")]
    proc = run_imutool("record", "--help")
    assert proc.returncode == 0 and b"--protocol [auto|csv|motioncal|witmotion]" in proc.stdout


def test_simulate_serve_pty_feeds_record(tmp_path):
    """`imutool simulate … --serve-pty` is a WitMotion device; `record` gets the simulated samples back."""
    scenario = ["simulate", "mag-dance", "--duration", "3", "--rate", "200", "--seed", "4"]
    truth = tmp_path / "sim.csv"
    run_imutool(*scenario, "-o", truth, check=True)
    server = subprocess.Popen(imutool_command() + [*scenario, "--serve-pty", "--protocol", "witmotion", "--serve-rate", "200", "--unplug-after", "300"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        path = server.stdout.readline().decode().strip()
        assert path.startswith("/dev/")
        out = tmp_path / "rec.mcap"
        proc = run_imutool("record", "--port", path, "-o", out)
        assert server.wait(timeout=10) == 0
    finally:
        server.kill()
    assert proc.returncode == 1 and "device lost" in proc.stderr        # it was unplugged after 300 samples
    rec, sim = imutool.load(out), imutool.load(truth)
    assert len(rec) == 300 and rec.meta.get("protocol") == "witmotion"
    np.testing.assert_allclose(rec.acc, sim.acc[:300], atol=0.5 * 16 * 9.8 / 32768 + 1e-9, rtol=0)
    np.testing.assert_allclose(rec.gyr, sim.gyr[:300], atol=0.5 * 2000 / 32768 * DEG + 1e-9, rtol=0)
    np.testing.assert_allclose(rec.mag, sim.mag_held()[:300], atol=0.05 + 1e-9, rtol=0)


def test_sigkill_loses_at_most_the_last_64_kib_mcap_chunk(tmp_path):
    source = motion_recording(8000, rate=1000)
    out = tmp_path / "killed.mcap"
    with FakeDevice(source, "csv", rate=1000) as device:
        proc = start_record("--port", device.path, "-o", out)
        wait_for_samples(device, 2000)
        sent_before = sum(t < time.monotonic() - 0.3 for t in device.sent_at)
        proc.kill()
        proc.wait(timeout=10)
    with pytest.warns(UserWarning, match="truncated MCAP"):
        rec = imutool.load(out)
    # a sensor_msgs/Imu message alone is > 300 bytes, so one 64 KiB chunk holds < 219 samples
    assert sent_before - 65536 // 300 <= len(rec) <= len(device.sent)
    assert_prefix_of_sent(rec, device, source, CSV_TOL)


def test_mcap_output_keeps_device_metadata(tmp_path):
    source = motion_recording(100, rate=200)
    out = tmp_path / "meta.mcap"
    with FakeDevice(source, "witmotion", rate=200, count=100) as device:
        proc = run_imutool("record", "--port", device.path, "-o", out)
    assert proc.returncode == 1
    rec = imutool.load(out)
    assert len(rec) == 100 and rec.meta["protocol"] == "witmotion" and rec.meta["port"] == device.path


def test_a_capture_file_replays_through_record(tmp_path):
    source = motion_recording(80)
    device = FakeDevice(source, "motioncal", uni=True)
    capture = tmp_path / "capture.bin"
    capture.write_bytes(device.banner + b"".join(device.encode(i)[0] for i in range(80)))
    device.unplug()
    out = tmp_path / "replay.csv"
    proc = run_imutool("record", "--port", capture, "-o", out, "--json")
    assert proc.returncode == 0 and json.loads(proc.stdout)["reason"] == "end of input"
    rec = imutool.load(out)
    assert len(rec) == 80 and np.abs(rec.acc - source.acc).max() <= 0.005 + 1e-9


def test_a_devices_temperature_is_kept_in_csv(tmp_path):
    """WitMotion sends the temperature with every packet (int16 / 100 °C): a CSV recording keeps it in its
    temperature column, sample by sample."""
    base = motion_recording(200, rate=200)
    temperature = 21.0 + 4.0 * np.sin(np.arange(200) / 30.0)
    source = Recording(base.time, base.acc, base.gyr, base.mag, base.mag_time, temperature)
    out = tmp_path / "temp.csv"
    with FakeDevice(source, "witmotion", rate=200, count=200) as device:
        proc = run_imutool("record", "--port", device.path, "-o", out)
    assert proc.returncode == 1 and "device lost" in proc.stderr
    rec = imutool.load(out)
    assert len(rec) == len(device.sent) == 200 and rec.temperature is not None
    np.testing.assert_allclose(rec.temperature, temperature[device.sent], atol=0.005 + 1e-9, rtol=0)


def recorded_rows(path) -> np.ndarray:
    rec = imutool.load(path)
    return np.column_stack([rec.time, rec.acc, rec.gyr, rec.mag_held()])


@pytest.mark.parametrize("checksum", [False, True])
def test_bit_flipped_lines_are_rejected_with_counts(tmp_path, checksum):
    """Line noise on a 1 kHz text device over a pty: every damaged line that the stream's own structure
    can tell is rejected and counted; with NMEA checksums no damaged line gets into the file."""
    source = motion_recording(3000, rate=1000, seed=2)
    out = tmp_path / "noisy.csv"
    with FakeDevice(source, "csv", rate=1000, layout=10, flips=0.05, checksum=checksum, count=3000, seed=5) as device:
        proc = run_imutool("record", "--port", device.path, "--protocol", "csv", "-o", out, "--json")
    assert proc.returncode == 1 and "device lost" in proc.stderr, proc.stderr
    summary = json.loads(proc.stdout)
    counts = noise_counts(recorded_rows(out), source, device)
    assert counts["damaged"] > 100 and counts["lost"] <= 2            # intact lines are not thrown out
    rejected = summary["rejected"]
    assert summary["samples"] == counts["intact"] + counts["corrupted"] + counts["survived"]
    assert rejected["not text"] > 10 and rejected.get("checksum error", 0) > (80 if checksum else -1)
    if checksum:
        assert counts["corrupted"] == 0
    else:   # digits flipped into other digits are numbers like any other: only a checksum tells
        assert counts["wrong_values"] < 0.25 * counts["damaged"]
    assert np.all(np.diff(imutool.load(out).time) > 0)


@pytest.mark.parametrize("protocol, rate, fmt", [("csv", 10000, "mcap"), ("witmotion", 2000, "csv")])
def test_no_intact_sample_is_lost_at_a_high_rate(tmp_path, protocol, rate, fmt):
    """A bounded count of samples at 10 kHz text / 2 kHz WitMotion: every one is in the file."""
    n = 15000 if protocol == "csv" else 4000
    source = motion_recording(n, rate=rate, seed=3)
    out = tmp_path / f"fast.{fmt}"
    with FakeDevice(source, protocol, rate=rate, count=n, linger=0.5) as device:
        proc = run_imutool("record", "--port", device.path, "--protocol", protocol, "-o", out)
    assert proc.returncode == 1 and "device lost" in proc.stderr, proc.stderr
    rec = imutool.load(out)
    assert len(rec) == len(device.sent) == n
    atol = CSV_TOL if protocol == "csv" else (0.5 * 16 * 9.8 / 32768 + 1e-9, 0.5 * 2000 / 32768 * DEG + 1e-9)
    assert_prefix_of_sent(rec, device, source, atol)
