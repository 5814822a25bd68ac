"""Many recordings through imutool.batch.fuse_many: in-process, Dask LocalCluster with 1 and 2 workers.

    python benchmarks/bench_stream.py [--files 8] [--samples 100000]

Prints wall time of each way, the speed-up of 2 workers over 1, and the per-file overhead of a Dask task:
(wall of 1 worker − Σ the tasks' own wall times) / files. Takes a few seconds per 8 files of 100 k samples.
"""

import argparse
import os
import tempfile
import time

import imutool
from imutool import batch


def recordings(root, files, samples):
    """``files`` copies of a simulated ``samples``-long 200 Hz figure-8 recording (MCAP), distinct names."""
    from imutool.simulate import simulate

    sim = simulate("figure8", duration=samples / 200.0, rate=200.0, seed=1)
    first = os.path.join(root, "rec000.mcap")
    imutool.save(sim.recording, first)
    paths = [first]
    for index in range(1, files):
        paths.append(os.path.join(root, f"rec{index:03d}.mcap"))
        os.link(first, paths[-1])
    return paths


def timed(paths, out, client=None):
    start = time.perf_counter()
    results = batch.fuse_many(paths, out, client=client)
    wall = time.perf_counter() - start
    assert all(r.ok for r in results), [r.error for r in results if not r.ok]
    return wall, sum(r.seconds for r in results)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=8)
    parser.add_argument("--samples", type=int, default=100_000)
    args = parser.parse_args()
    from dask.distributed import Client, LocalCluster

    with tempfile.TemporaryDirectory() as root:
        paths = recordings(root, args.files, args.samples)
        rows = [("in-process", *timed(paths, os.path.join(root, "seq")))]
        for workers in (1, 2):
            with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as cluster, Client(cluster) as client:
                timed(paths[:workers], os.path.join(root, "warm"), client)  # imports on each worker
                rows.append((f"dask local, {workers} worker(s)", *timed(paths, os.path.join(root, f"w{workers}"), client)))
    print(f"{args.files} files × {args.samples} samples (200 Hz MCAP → CSV, default algorithm), {os.cpu_count()} CPUs")
    print(f"{'':28s} {'wall s':>8s} {'Σ task s':>9s} {'per file ms':>12s}")
    for name, wall, tasks in rows:
        print(f"{name:28s} {wall:8.2f} {tasks:9.2f} {1000 * wall / args.files:12.1f}")
    one, two = rows[1][1], rows[2][1]
    overhead = (rows[1][1] - rows[1][2]) / args.files
    print(f"2 workers / 1 worker speed-up: {one / two:.2f}×;  Dask overhead per file (1 worker): "
          f"{1000 * overhead:.1f} ms wall;  in-process overhead per file: "
          f"{1000 * (rows[0][1] - rows[0][2]) / args.files:.1f} ms")


if __name__ == "__main__":
    main()
