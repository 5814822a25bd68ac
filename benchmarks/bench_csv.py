"""CSV speed: imutool's reader/writer (C parser and formatter) next to numpy's loadtxt/savetxt, same data, same run.

    python benchmarks/bench_csv.py [--samples 1000000]

Recording: IMU at 200 Hz with a magnetometer sample on every 4th row (10 columns, full double precision).
Orientation: time,qw,qx,qy,qz,roll,pitch,yaw as written by `imutool fuse`. Prints rows per CPU second
(best of 3; CPU time, because the machine is shared).
numpy has no way to write or read the empty fields of the sparse mag columns, so its timings use a
dense 10-column table of the same values (it does less work than imutool).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from imutool.formats import csv as csvformat
from imutool.orientation import Orientation
from imutool.recording import Recording


def best(function, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        start = time.process_time()
        function()
        times.append(time.process_time() - start)
    return min(times)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    n = parser.parse_args().samples
    rng = np.random.default_rng(0)
    t = np.arange(n) / 200.0
    rec = Recording(t, rng.normal(0, 9.8, (n, 3)), rng.normal(0, 1, (n, 3)), rng.normal(0, 40, (n // 4, 3)),
                    t[::4])
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    ori = Orientation(t, quat)
    dense = np.column_stack([t, rec.acc, rec.gyr, rec.mag_held()])
    dense[:4] = np.nan_to_num(dense[:4])
    rows = len(rec.time)  # every mag time matches an IMU time: one row per IMU sample

    with tempfile.TemporaryDirectory() as tmp:
        rec_path, ori_path, np_path = (os.path.join(tmp, name) for name in ("r.csv", "o.csv", "np.csv"))
        results = [
            ("imutool write (recording)", best(lambda: csvformat.write(rec, rec_path)), rows),
            ("imutool read (recording)", best(lambda: csvformat.read(rec_path)), rows),
            ("imutool write_orientation", best(lambda: csvformat.write_orientation(ori, ori_path)), n),
            ("imutool read_orientation", best(lambda: csvformat.read_orientation(ori_path)), n),
        ]
        size = os.path.getsize(rec_path)
        one = min(n, 200_000)   # numpy is slow: time a slice and scale
        results.append(("np.savetxt %.17g (dense)",
                        best(lambda: np.savetxt(np_path, dense[:one], fmt="%.17g", delimiter=","), 1), one))
        results.append(("np.loadtxt (dense)", best(lambda: np.loadtxt(np_path, delimiter=","), 1), one))
        back = csvformat.read(rec_path)
        exact = all(np.array_equal(getattr(back, k), getattr(rec, k)) for k in ("time", "acc", "gyr", "mag"))

    print(f"{n} samples, recording CSV {size / 1e6:.0f} MB, round trip bit-exact: {exact}")
    for label, seconds, count in results:
        print(f"  {label:<28} {count / seconds / 1e6:7.2f} M rows/s   ({seconds:.3f} s for {count} rows)")


if __name__ == "__main__":
    main()
