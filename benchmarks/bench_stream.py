"""Many recordings through imutool.batch.fuse_many (in-process, Dask LocalCluster of 1 and 2 workers), and
the peak memory of `imutool info`, `convert`, `fuse` against the recording's size.

    python benchmarks/bench_stream.py [--files 8] [--samples 100000] [--rss 1e6,3e6]

Many files: the wall time of each way, the speed-up of 2 workers over 1, and Dask's cost per file:
(wall of 1 worker − Σ the tasks' own wall times) / files. Memory: each command run alone in a fresh
process on a simulated 200 Hz figure-8 MCAP of each size, its peak RSS (getrusage of the child), wall and
CPU time, and bytes per sample. --rss '' skips it.
"""

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

import imutool
from imutool import batch

IMUTOOL = [os.path.join(os.path.dirname(sys.executable), "imutool")]


def simulated(path, samples):
    """A simulated ``samples``-long 200 Hz figure-8 recording written to ``path`` (MCAP)."""
    from imutool.simulate import simulate

    imutool.save(simulate("figure8", duration=samples / 200.0, rate=200.0, seed=1).recording, path)
    return path


def recordings(root, files, samples):
    """``files`` hard links of one simulated recording, with distinct names."""
    paths = [simulated(os.path.join(root, "rec000.mcap"), samples)]
    for index in range(1, files):
        paths.append(os.path.join(root, f"rec{index:03d}.mcap"))
        os.link(paths[0], paths[-1])
    return paths


def timed(paths, out, client=None):
    start = time.perf_counter()
    results = batch.fuse_many(paths, out, client=client)
    wall = time.perf_counter() - start
    assert all(r.ok for r in results), [r.error for r in results if not r.ok]
    return wall, sum(r.seconds for r in results)


def many_files(root, files, samples):
    from dask.distributed import Client, LocalCluster

    paths = recordings(root, files, samples)
    rows = [("in-process", *timed(paths, os.path.join(root, "seq")))]
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          dashboard_address=None) as cluster, Client(cluster) as client:
            timed(paths[:workers], os.path.join(root, "warm"), client)  # imports on each worker
            rows.append((f"dask local, {workers} worker(s)", *timed(paths, os.path.join(root, f"w{workers}"), client)))
    print(f"{files} files × {samples} samples (200 Hz MCAP → CSV, default algorithm), {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"{'':28s} {'wall s':>8s} {'Σ task s':>9s} {'per file ms':>12s}")
    for name, wall, tasks in rows:
        print(f"{name:28s} {wall:8.2f} {tasks:9.2f} {1000 * wall / files:12.1f}")
    print(f"2 workers / 1 worker speed-up: {rows[1][1] / rows[2][1]:.2f}×;  Dask's cost per file (1 worker): "
          f"{1000 * (rows[1][1] - rows[1][2]) / files:.1f} ms wall;  in-process: "
          f"{1000 * (rows[0][1] - rows[0][2]) / files:.1f} ms")


#: runs its arguments and prints their peak RSS (KiB): a fresh parent per command, so nothing else is counted
_PEAK = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL, "
         "stderr=subprocess.DEVNULL); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def peak(command) -> tuple:
    """(peak RSS MiB, wall s, CPU s) of ``command`` run alone."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _PEAK, *command], check=True, capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime   # includes the ≈ 20 ms wrapper
    return int(out.stdout) / 1024, wall, cpu


def memory(root, sizes):
    print(f"\npeak RSS of one command (fresh process), simulated 200 Hz MCAP, load {os.getloadavg()[0]:.1f}")
    print(f"{'samples':>10s} {'MCAP MiB':>9s}  {'command':8s} {'RSS MiB':>8s} {'B/sample':>9s} {'wall s':>7s} "
          f"{'CPU s':>6s}")
    for samples in sorted(sizes):
        path = simulated(os.path.join(root, f"m{samples}.mcap"), samples)
        size = os.path.getsize(path) / 2 ** 20
        for name, args in (("info", ["info", path]), ("convert", ["convert", path, os.path.join(root, "c.csv")]),
                           ("fuse", ["fuse", path, "-o", os.path.join(root, "f.csv")])):
            rss, wall, cpu = peak(IMUTOOL + args)
            print(f"{samples:10d} {size:9.0f}  {name:8s} {rss:8.0f} {rss * 2 ** 20 / samples:9.0f} {wall:7.2f} "
                  f"{cpu:6.2f}")
        for name in ("c.csv", "f.csv", os.path.basename(path)):
            os.remove(os.path.join(root, name))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=8)
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--rss", default="1e6,3e6", help="Recording sizes (samples) for the memory table.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        if args.files:
            many_files(root, args.files, args.samples)
        sizes = [int(float(s)) for s in args.rss.split(",") if s.strip()]
        if sizes:
            memory(root, sizes)


if __name__ == "__main__":
    main()
