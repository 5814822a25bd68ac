"""MCAP write/read throughput: imutool's bulk numpy paths next to the mcap library's per-message ones.

    python benchmarks/bench_mcap.py [--samples 1000000] [--subset 50000]

A recording of N IMU samples at 200 Hz plus magnetometer at 50 Hz (N/4 samples) is written with
``imutool.formats.mcap.write`` and read back with ``imutool.load`` (best of --repeat runs; wall and CPU time),
also in a fresh process (``python -c "import imutool; imutool.load(...)"``: start-up and imports included,
as the CLI sees it); the top-level scan alone is timed too, and the read of a copy with one damaged message
index entry (every chunk's records walked in Python, then decoded again: the cost of recovering).
The peers, in the same run: the mcap library's reader (``make_reader`` + mcap_ros2 ``DecoderFactory``,
``iter_decoded_messages``) and mcap_ros2's ``Writer`` (per-message CDR encoder), both measured on the first
--subset IMU samples (+ their mag samples) and extrapolated linearly to N — they are ~100× slower,
and per-message cost does not depend on file length.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def recording(n: int):
    from imutool.recording import Recording
    rng = np.random.default_rng(0)
    t = np.arange(n) / 200.0
    mag_time = np.arange(n // 4) / 50.0 + 0.001
    return Recording(time=t, acc=rng.normal(0, 3, (n, 3)), gyr=rng.normal(0, 1, (n, 3)),
                     mag=rng.normal(0, 40, (len(mag_time), 3)), mag_time=mag_time, meta={"device": "bench"})


def best(call, repeat: int) -> tuple[float, float]:
    """(wall s, CPU s) of the fastest of ``repeat`` runs (CPU time shows what contention hides)."""
    runs = []
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        call()
        runs.append((time.perf_counter() - wall, time.process_time() - cpu))
    return min(runs)


def fresh_process_read(path: str, repeat: int) -> tuple[float, float]:
    """(wall s, CPU s) of the fastest ``imutool.load`` in a new Python process (start-up and imports included)."""
    script = ("import os, time; w, c = time.perf_counter(), time.process_time(); import imutool; "
              f"imutool.load({path!r}); print(time.perf_counter() - w, time.process_time() - c)")
    runs = [tuple(map(float, subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                                            check=True).stdout.split())) for _ in range(repeat)]
    return min(runs)


def scan_time(path: str, repeat: int) -> tuple[float, float]:
    """(wall s, CPU s) of the top-level scan alone (chunk and message-index tables) of the memory-mapped file."""
    from imutool.formats.mcap import reader as mcapreader, scan as mcapscan

    def scan():
        data, _ = mcapreader.read_source(path)
        mcapscan.scan_file(data)
    return best(scan, repeat)


def damaged_copy(path: str, dest: str) -> None:
    """``path`` with its first IMU message index's second offset overwritten by its first (same length):
    the read then walks every chunk's records (the audit) and warns."""
    from mcap.reader import make_reader
    data = bytearray(open(path, "rb").read())
    summary = make_reader(open(path, "rb")).get_summary()
    imu = next(c.id for c in summary.channels.values() if c.topic == "/imu/data_raw")
    pairs = summary.chunk_indexes[0].message_index_offsets[imu] + 15
    data[pairs + 16:pairs + 32] = data[pairs:pairs + 16]
    with open(dest, "wb") as stream:
        stream.write(data)


def damaged_read(path: str, repeat: int) -> tuple[float, float]:
    import warnings
    import imutool
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return best(lambda: imutool.load(path), repeat)


def library_read(path: str) -> int:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    imu = 0
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages():
            if channel.topic == "/imu/data_raw":
                imu += 1
                message.linear_acceleration.x   # touch the decoded values
    return imu


def library_write(rec, path: str) -> None:
    from imutool.formats import cdr
    from mcap_ros2.writer import Writer
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=64 * 1024)
        imu = writer.register_msgdef("sensor_msgs/msg/Imu", cdr.DEFINITIONS["sensor_msgs/msg/Imu"])
        mag = writer.register_msgdef("sensor_msgs/msg/MagneticField", cdr.DEFINITIONS["sensor_msgs/msg/MagneticField"])
        events = sorted([(t, 0, i) for i, t in enumerate(rec.time)] + [(t, 1, i) for i, t in enumerate(rec.mag_time)])
        for t, kind, i in events:
            ns = int(round(t * 1e9))
            header = {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": "imu_link"}
            if kind == 0:
                a, g = rec.acc[i], rec.gyr[i]
                writer.write_message("/imu/data_raw", imu, {
                    "header": header, "orientation_covariance": [-1.0] + [0.0] * 8,
                    "angular_velocity": {"x": g[0], "y": g[1], "z": g[2]},
                    "linear_acceleration": {"x": a[0], "y": a[1], "z": a[2]}}, log_time=ns)
            else:
                m = rec.mag[i] * 1e-6
                writer.write_message("/imu/mag", mag, {"header": header,
                                                       "magnetic_field": {"x": m[0], "y": m[1], "z": m[2]}}, log_time=ns)
        writer.finish()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--subset", type=int, default=50_000, help="IMU samples for the per-message peers")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    import imutool
    from imutool.formats import mcap as mcapfmt
    from imutool.formats.mcap import reader as mcapreader

    rec = recording(args.samples)
    subset = rec.slice(None, rec.time[min(args.subset, args.samples) - 1] + 1e-6)
    with tempfile.TemporaryDirectory() as tmp:
        path, sub_path, peer_path, damaged_path = (os.path.join(tmp, name) for name in (
            "big.mcap", "sub.mcap", "peer.mcap", "damaged.mcap"))
        write_s = best(lambda: mcapfmt.write(rec, path), args.repeat)
        size = os.path.getsize(path)
        read_s = best(lambda: imutool.load(path), args.repeat)
        fresh_s = fresh_process_read(path, args.repeat)
        scan_s = scan_time(path, args.repeat)
        back = imutool.load(path)
        assert len(back) == len(rec) and np.array_equal(back.acc, rec.acc), "round trip failed"
        damaged_copy(path, damaged_path)
        damaged_s = damaged_read(damaged_path, args.repeat)
        from imutool.formats import ReadOptions
        mcapfmt.write(subset, sub_path)
        sub_data = open(sub_path, "rb").read()
        general_s = best(lambda: mcapreader.read_bytes(sub_data, "sub", ReadOptions(), general=True), 1)
        lib_read_s = best(lambda: library_read(sub_path), 1)
        lib_write_s = best(lambda: library_write(subset, peer_path), 1)

    n, k = args.samples, len(subset)
    print(f"MCAP, {n:,} IMU samples at 200 Hz + {len(rec.mag_time):,} mag samples at 50 Hz "
          f"({size / 1e6:.1f} MB, zstd chunks of 64 KiB); best of {args.repeat} runs")
    print(f"{'':46s}{'wall s':>9s}{'IMU samples/s':>15s}{'CPU s':>9s}{'per CPU s':>12s}")
    rows = [
        ("imutool read (fast path: C scan + C decode)", read_s, n),
        ("  same, in a fresh process (start-up incl.)", fresh_s, n),
        ("  of which the top-level scan (C)", scan_s, n),
        ("  one index entry damaged (audit + re-read)", damaged_s, n),
        ("imutool write (bulk numpy CDR + chunks)", write_s, n),
        ("imutool read, general path (mcap lib)  *", general_s, k),
        ("mcap make_reader + mcap_ros2 decoder   *", lib_read_s, k),
        ("mcap_ros2 Writer (per message)         *", lib_write_s, k),
    ]
    for name, (wall, cpu), count in rows:
        print(f"{name:46s}{wall * n / count:9.3f}{count / wall:15,.0f}{cpu * n / count:9.3f}{count / cpu:12,.0f}")
    print(f"* measured once on the first {k:,} IMU samples (+ their mag samples), seconds extrapolated to {n:,}")
    print(f"load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
