"""Benchmark: `imutool record` of a 1 kHz 9-axis CSV device over a pty (not part of pytest).

The fake device (in this process) sends N = rate × seconds intact lines and then unplugs; the recorder
runs as the real `imutool record` subprocess. Reported: samples sent vs in the file (zero lost is the
target), the recorder's CPU (user + system) as % of one core over its wall time, and its resident memory
over time (flat is the target). For comparison, the same device read by a naive pyserial ``readline()``
loop (the usual hobby recorder) in a subprocess, CPU measured the same way.

    python benchmarks/bench_record.py              # 60 s, as the target says
    python benchmarks/bench_record.py --seconds 10 --format mcap
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import imutool_command  # noqa: E402
from devices_support import motion_recording  # noqa: E402

import imutool  # noqa: E402
from imutool.devices.fake import FakeDevice  # noqa: E402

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
    return {"wall": wall, "cpu_percent": 100 * cpu / wall, "memory": memory, "peak_kib": usage.ru_maxrss,
            "stderr": proc.stderr.read().decode(errors="replace")}


def sending_time(device) -> float:
    return device.sent_at[-1] - device.sent_at[0] if device.sent_at else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--format", choices=["csv", "mcap"], default="csv")
    parser.add_argument("--no-naive", action="store_true", help="skip the pyserial readline() comparison")
    args = parser.parse_args()
    n = int(args.seconds * args.rate)
    source = motion_recording(n, rate=args.rate)
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / f"bench.{args.format}"
        device = FakeDevice(source, "csv", rate=args.rate, count=n, linger=0.5)
        ours = run(imutool_command() + ["record", "--port", device.path, "-o", str(out)], device)
        device.stop()
        rec = imutool.load(out)
        sent = device.sent
        lost = len(sent) - len(rec)
        exact = len(rec) == len(sent) and np.allclose(rec.acc, source.acc[sent], atol=5e-7, rtol=0)
        mem = ours["memory"]
        print(f"imutool record: {args.rate:.0f} Hz 9-axis CSV over a pty, {args.seconds:.0f} s, -> {args.format}")
        print(f"  samples sent {len(sent)}, in the file {len(rec)}, lost {lost}, values exact: {exact}")
        print(f"  recorder CPU {ours['cpu_percent']:.1f} % of one core over {ours['wall']:.1f} s wall")
        if mem:
            tenth = mem[min(len(mem) - 1, max(0, len(mem) // 10))]
            print(f"  recorder RSS MiB: after 1 s {mem[0] / 1024:.1f}, at 10 % {tenth / 1024:.1f}, "
                  f"at end {mem[-1] / 1024:.1f}, peak {ours['peak_kib'] / 1024:.1f}")
        print(f"  device needed {sending_time(device):.1f} s to send {args.seconds:.0f} s of data "
              "(longer = the reader held it back through pty flow control; a real UART would drop bytes)")
        print("  " + ours["stderr"].strip().splitlines()[0])

        if not args.no_naive:
            naive_out = Path(folder) / "naive.txt"
            script = Path(folder) / "naive.py"
            script.write_text(NAIVE)
            device = FakeDevice(source, "csv", rate=args.rate, count=n, linger=0.5)
            naive = run([sys.executable, str(script), device.path, str(naive_out)], device)
            device.stop()
            lines = naive_out.read_text().count("\n") - 2      # minus the banner
            print("pyserial readline() loop (peer baseline), same device and run:")
            print(f"  lines received {lines} of {len(device.sent)}, "
                  f"CPU {naive['cpu_percent']:.1f} % of one core over {naive['wall']:.1f} s wall")
            print(f"  device needed {sending_time(device):.1f} s to send {args.seconds:.0f} s of data")


if __name__ == "__main__":
    main()
