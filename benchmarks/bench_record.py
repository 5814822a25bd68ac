"""Benchmark: `imutool record` over a pty (throughput), and what line noise gets recorded (not part of pytest).

Throughput: the fake device (in this process) sends N = rate × seconds intact samples and then unplugs;
the recorder runs as the real `imutool record` subprocess. For 1 kHz and 10 kHz 9-axis text and 2 kHz
WitMotion, into MCAP and CSV: samples sent vs in the file (zero lost is the target), the sender's delay
(time it needed to send vs nominal, and the time it was blocked by a full pty: a pty holds the sender back
when the reader falls behind, where a real UART would drop bytes; on a loaded machine the sender, a Python
thread of this process, may also fall behind by itself), the recorder's CPU (user + system) as % of one core over its wall time, and its
resident memory. For comparison, a naive pyserial ``readline()`` loop (the usual hobby recorder) on the
1 kHz text device, CPU measured the same way, and `cat` on the 10 kHz text device: the back-pressure that the
machine's load alone puts on the sender.

Noise: N lines of a 1 kHz 10-field text stream (time, acc, gyr, mag), 5 % of them with random bits
flipped, with and without NMEA ``*hh`` checksums, replayed through ``imutool.devices.stream``; counted:
damaged lines recorded as samples (and those with acc/gyr/mag wrong by > 1e-3), intact samples lost —
for imutool's checks and for the rules before them (every field a float, the layout's field count, device
time not going backwards), on the same bytes.

    python benchmarks/bench_record.py                  # 60 s per case, as the target says
    python benchmarks/bench_record.py --seconds 10     # short mode, for a shared machine
    python benchmarks/bench_record.py --cases text10k:mcap,wit2k:csv --no-naive
    python benchmarks/bench_record.py --noise          # line noise only
"""

from __future__ import annotations

import argparse
import io
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import imutool_command  # noqa: E402
from devices_support import motion_recording, noise_counts  # noqa: E402

import imutool  # noqa: E402
from imutool.devices import stream  # noqa: E402
from imutool.devices import witmotion  # noqa: E402
from imutool.devices.fake import FakeDevice  # noqa: E402

#: name -> (protocol, rate Hz, tolerance of the values in the file: acc, gyr)
CASES = {
    "text1k": ("csv", 1000.0, (5e-7, 5e-7)),
    "text10k": ("csv", 10000.0, (5e-7, 5e-7)),
    "wit2k": ("witmotion", 2000.0, (0.5 * witmotion.ACC_SCALE + 1e-9, 0.5 * witmotion.GYR_SCALE + 1e-9)),
}

NAIVE = """
import sys, serial
port = serial.Serial(sys.argv[1], 115200, timeout=1)
out = open(sys.argv[2], "w")
while True:
    try:
        line = port.readline()
    except Exception:
        break
    if not line:
        continue
    out.write(line.decode(errors="replace"))
out.close()
"""


def rss_kib(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def run(command, device) -> dict:
    """Start ``command``, start the device, wait; CPU from wait4's rusage, RSS sampled each second."""
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    start = time.monotonic()
    device.start()
    memory = []
    next_sample = start + 1
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.monotonic() >= next_sample:
            memory.append(rss_kib(proc.pid))
            next_sample += 1
        time.sleep(0.05)
    wall = time.monotonic() - start
    cpu = usage.ru_utime + usage.ru_stime
    return {"wall": wall, "cpu_percent": 100 * cpu / wall, "memory": memory,      # (ru_maxrss would count
            "stderr": proc.stderr.read().decode(errors="replace")}                 # this process, forked)


def sender_delay(device, rate: float) -> tuple[float, float]:
    """(seconds the device needed to send its intact samples, nominal seconds for them)."""
    if len(device.sent_at) < 2:
        return float("nan"), float("nan")
    return device.sent_at[-1] - device.sent_at[0], (len(device.sent_at) - 1) / rate


def throughput(case: str, fmt: str, seconds: float, folder: Path) -> None:
    protocol, rate, tol = CASES[case]
    n = int(seconds * rate)
    source = motion_recording(n, rate=rate)
    out = folder / f"{case}.{fmt}"
    device = FakeDevice(source, protocol, rate=rate, count=n, linger=0.5)
    ours = run(imutool_command() + ["record", "--port", device.path, "--protocol", protocol, "-o", str(out)],
               device)
    device.stop()
    rec = imutool.load(out)
    sent = device.sent
    exact = len(rec) == len(sent) and bool(
        np.abs(rec.acc - source.acc[sent]).max() <= tol[0] and np.abs(rec.gyr - source.gyr[sent]).max() <= tol[1])
    took, nominal = sender_delay(device, rate)
    mem = ours["memory"]
    rss = (f"RSS MiB after 1 s {mem[0] / 1024:.0f}, at end {mem[-1] / 1024:.0f}, max {max(mem) / 1024:.0f}"
           if mem else "RSS not sampled")
    print(f"{case:8s} -> {fmt:4s}  offered {rate:6.0f} Hz  sent {len(sent):6d}  in file {len(rec):6d}  "
          f"lost {len(sent) - len(rec):4d}  exact {exact!s:5s}  sender {took:6.2f} s for {nominal:6.2f} s, "
          f"blocked {device.blocked:5.2f} s  "
          f"CPU {ours['cpu_percent']:5.1f} % of a core  {rss}")
    if len(rec) != len(sent):
        print("   ", ours["stderr"].strip().splitlines()[0])


def naive(seconds: float, folder: Path) -> None:
    rate = 1000.0
    n = int(seconds * rate)
    source = motion_recording(n, rate=rate)
    script, out = folder / "naive.py", folder / "naive.txt"
    script.write_text(NAIVE)
    device = FakeDevice(source, "csv", rate=rate, count=n, linger=0.5)
    result = run([sys.executable, str(script), device.path, str(out)], device)
    device.stop()
    lines = out.read_text().count("\n") - 2      # minus the banner
    took, nominal = sender_delay(device, rate)
    print(f"peer: pyserial readline() loop, text1k -> txt  sent {len(device.sent)}  lines {lines}  "
          f"sender {took:.2f} s for {nominal:.2f} s, blocked {device.blocked:.2f} s  "
          f"CPU {result['cpu_percent']:.1f} % of a core")


def floor(seconds: float, folder: Path) -> None:
    """The 10 kHz text device read by `cat` (C, blocking reads, no parsing): the back-pressure this machine
    puts on the sender by itself, at its current load."""
    rate = 10000.0
    n = int(seconds * rate)
    device = FakeDevice(motion_recording(n, rate=rate), "csv", rate=rate, count=n, linger=0.5)
    result = run(["sh", "-c", f"stty -F {device.path} raw -echo && exec cat {device.path} > /dev/null"], device)
    device.stop()
    took, nominal = sender_delay(device, rate)
    print(f"floor: cat, text10k -> /dev/null  sender {took:.2f} s for {nominal:.2f} s, "
          f"blocked {device.blocked:.2f} s  CPU {result['cpu_percent']:.1f} % of a core")


# ---------------------------------------------------------------------------------------------- noise

_SPLIT = re.compile(r"[,;\t ]+")


def rules_before(data: bytes) -> np.ndarray:
    """The acceptance rules before the stream checks: a line is a sample when it is ASCII, every token is a
    float() and there are as many as the layout's fields, and its time does not go back (k, 10)."""
    rows, last, first = [], -np.inf, True
    for raw in data.splitlines():
        raw = raw.strip()
        if not raw:
            continue
        try:
            values = [float(t) for t in _SPLIT.split(raw.decode("ascii")) if t]
        except (UnicodeDecodeError, ValueError):
            first = not raw.isascii() and first
            continue
        if first:
            first = False
            continue
        if len(values) == 10 and values[0] >= last:
            rows.append(values)
            last = values[0]
    return np.array(rows).reshape(-1, 10)


def rules_now(data: bytes) -> tuple[np.ndarray, dict]:
    with stream(io.BytesIO(data), protocol="csv") as source:
        batches = list(source)
        rejected = source.rejected()
    cat = [np.column_stack([b.time, b.acc, b.gyr, b.mag]) for b in batches]
    return np.concatenate(cat).reshape(-1, 10), rejected


def noise(lines: int) -> None:
    print(f"line noise: {lines} lines of 1 kHz 10-field text (%.6f), 5 % of them with bits flipped")
    for bits in (1, 2):
        for checksum in (False, True):
            recording = motion_recording(lines, rate=1000.0, seed=1)
            device = FakeDevice(recording, "csv", layout=10, flips=0.05, flip_bits=bits, checksum=checksum, seed=3)
            data = device.capture()
            device.unplug()
            label = f"{bits} bit{'s' if bits > 1 else ''}, {'with' if checksum else 'no'} checksum"
            before = noise_counts(rules_before(data), recording, device)
            rows, rejected = rules_now(data)
            now = noise_counts(rows, recording, device)
            for name, counts in (("before", before), ("now", now)):
                print(f"  {label:22s} {name:6s}: {counts['damaged']} damaged lines, {counts['corrupted']:3d} recorded "
                      f"as samples ({counts['wrong_values']:3d} with acc/gyr/mag off by > 1e-3), "
                      f"intact lost {counts['lost']}")
            print(f"  {'':22s} rejected now: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds of data per throughput case")
    parser.add_argument("--cases", default=",".join(f"{c}:{f}" for c in CASES for f in ("mcap", "csv")),
                        help="comma-separated CASE:FORMAT (cases: %s)" % ", ".join(CASES))
    parser.add_argument("--no-naive", action="store_true", help="skip the pyserial readline() comparison")
    parser.add_argument("--noise", action="store_true", help="only the line-noise counts")
    parser.add_argument("--noise-lines", type=int, default=5000)
    args = parser.parse_args()
    print(f"(2 cores shared with other work: numbers taken under load; load average {os.getloadavg()[0]:.1f})")
    noise(args.noise_lines)
    if args.noise:
        return
    print(f"throughput: `imutool record` over a pty, {args.seconds:g} s of data per case")
    with tempfile.TemporaryDirectory() as folder:
        for spec in args.cases.split(","):
            case, fmt = spec.split(":")
            throughput(case, fmt, args.seconds, Path(folder))
        if not args.no_naive:
            naive(args.seconds, Path(folder))
            floor(args.seconds, Path(folder))


if __name__ == "__main__":
    main()
