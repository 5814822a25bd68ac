"""`calibrate mag` at any size: the streamed direction subset next to the full fit, same files, same run.

    python benchmarks/bench_calsize.py [--sizes 1e6,1e7] [--keep DIR] [--no-full-above N]

For each size a 200 Hz mag-dance MCAP (IMU + magnetometer at every sample) is simulated in segments of
≤ 1 M samples with the same sensor errors (`imutool.simulate`, default MEMS errors, seed = segment), so
the true calibration is known. Two processes are timed on it (CPU = user + system of the child, peak RSS
from `wait4`):

- **subset**: `imutool calibrate mag FILE --json` (the magnetometer channel of a growing stratified sample
  of the file's chunks streamed into `imutool.calibration.subset` until coverage and fit are stable, fitted
  on the direction subset and polished on the cube means; "read" is the samples it read);
- **floor**: every chunk of the file decompressed (Python + zstandard), nothing decoded: the magnetometer
  messages share their chunks with the IMU's, so no reader of every sample can do with less;
- **full**: what `calibrate mag` did before: `imutool.load` of the whole file and `calibrate_mag` on every
  sample (in a `python -c` child).

Heading error: for each orientation of a grid (yaw 0…350° in 10° steps, level and at roll/pitch ±30°)
the exact raw reading is made from the TRUE calibration, corrected with the fitted one, levelled with the
true roll and pitch, and its heading compared with the true yaw (`mag.heading_errors_deg`); the maximum
|error| over the grid is printed for each fit, and the largest difference between the two fits' errors.
Accuracy is in-sample (fitted and judged on the same recording's truth). The machine's load average is
printed: numbers taken on a shared machine are CPU time, not wall time, for that reason.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

SEGMENT = 1_000_000
RATE = 200.0

FULL_FIT = """
import json, sys
from imutool.formats import load
from imutool.calibration.mag import calibrate_mag
rec = load(sys.argv[1])
fit = calibrate_mag(rec.mag, time=rec.mag_time)
c = fit.calibration
print(json.dumps({"hard_iron": c.hard_iron.tolist(), "soft_iron": c.soft_iron.tolist(),
                  "field_strength": c.field_strength, "quality": c.quality}))
"""

#: The floor: every chunk of the file decompressed (the magnetometer messages share chunks with the IMU's).
FLOOR = """
import json, sys
from imutool.formats.mcap.reader import read_source
from imutool.formats.mcap.scan import decompress, scan_file
data, _ = read_source(sys.argv[1])
scan = scan_file(data)
print(json.dumps(sum(len(decompress(data, scan.chunk(k))) for k in range(len(scan.chunks)))))
"""


def simulate_file(path: str, samples: int) -> None:
    """A mag-dance of ``samples`` IMU + magnetometer samples at RATE Hz, written segment by segment."""
    from imutool.formats import open_writer
    from imutool.simulate import simulate

    with open_writer(path, meta={"device": "bench_calsize"}) as writer:
        for seed, start in enumerate(range(0, samples, SEGMENT)):
            count = min(SEGMENT, samples - start)
            rec = simulate("mag-dance", duration=count / RATE, rate=RATE, seed=seed).recording
            offset = start / RATE
            writer.add_imu(rec.time + offset, rec.acc, rec.gyr, rec.mag)


def truth():
    """The true magnetometer calibration and earth field (NED, µT): the errors do not depend on the seed."""
    from imutool.simulate import simulate
    sim = simulate("mag-dance", duration=10.0, rate=RATE, seed=0)
    return sim.calibration.magnetometer, sim.earth_field


def timed(command: list) -> tuple[dict, float, float]:
    """Run ``command``; (its JSON output, CPU s, peak RSS MiB)."""
    with tempfile.TemporaryFile() as out:
        child = subprocess.Popen(command, stdout=out, stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(child.pid, 0)
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        text = out.read().decode()
    if child.returncode:
        raise SystemExit(f"{' '.join(command)} failed ({child.returncode})")
    return json.loads(text), usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def heading_max(doc: dict, true_cal, field) -> tuple[np.ndarray, float]:
    """The heading errors (°) of the fit ``doc`` over the grid, and their largest magnitude."""
    from imutool.calibration import mag
    from imutool.calibration.model import MagCalibration

    from scipy.spatial.transform import Rotation

    cal = MagCalibration(np.array(doc["hard_iron"]), np.array(doc["soft_iron"]), doc["field_strength"])
    grid = Rotation.concatenate([mag.evaluation_rotations(0.0), mag.evaluation_rotations(30.0)])
    errors = mag.heading_errors_deg(cal, true_cal, field, grid)
    return errors, float(np.abs(errors).max())


def main() -> None:
    if sys.argv[1:2] == ["--simulate"]:
        simulate_file(sys.argv[2], int(sys.argv[3]))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="1e6,1e7", help="magnetometer samples per file, comma separated")
    parser.add_argument("--keep", metavar="DIR", help="keep (and reuse) the simulated files in DIR")
    parser.add_argument("--no-full-above", type=float, default=float("inf"), metavar="N",
                        help="skip the full fit for files larger than N samples (it needs ≈ 400 B/sample)")
    args = parser.parse_args()
    sizes = [int(float(s)) for s in args.sizes.split(",")]
    true_cal, field = truth()
    folder = args.keep or tempfile.mkdtemp(prefix="bench_calsize-")
    os.makedirs(folder, exist_ok=True)
    print(f"load average {', '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"{'samples':>10} {'fit':>7} {'CPU s':>8} {'peak MiB':>9} {'read':>9} {'fitted':>8} {'heading max °':>14} "
          f"{'vs full °':>10}")
    for size in sizes:
        path = os.path.join(folder, f"dance-{size}.mcap")
        if not os.path.exists(path):   # in a child: a child's peak RSS counts its parent's before exec
            subprocess.run([sys.executable, __file__, "--simulate", path, str(size)], check=True)
        _, floor_cpu, _ = timed([sys.executable, "-c", FLOOR, path])
        print(f"{size:>10} {'floor':>7} {floor_cpu:>8.2f}   (every chunk decompressed, nothing decoded)")
        sub, sub_cpu, sub_rss = timed([sys.executable, "-m", "imutool", "calibrate", "mag", path, "--json"])
        sub_errors, sub_max = heading_max(sub, true_cal, field)
        fitted = sub["quality"].get("subset", {}).get("fitted", sub["quality"]["samples"])
        read = sub["quality"].get("subset", {}).get("read", size)
        full_row = ""
        if size <= args.no_full_above:
            full, full_cpu, full_rss = timed([sys.executable, "-c", FULL_FIT, path])
            full_errors, full_max = heading_max(full, true_cal, field)
            diff = float(np.abs(sub_errors - full_errors).max())
            full_row = f"{size:>10} {'full':>7} {full_cpu:>8.2f} {full_rss:>9.0f} {size:>9} {size:>8} {full_max:>14.4f}"
        else:
            diff = float("nan")
        print(f"{size:>10} {'subset':>7} {sub_cpu:>8.2f} {sub_rss:>9.0f} {read:>9} {fitted:>8} {sub_max:>14.4f} "
              f"{diff:>10.4f}")
        if full_row:
            print(full_row)
        sys.stdout.flush()
        if not args.keep:
            os.remove(path)
    if not args.keep:
        os.rmdir(folder)


if __name__ == "__main__":
    main()
