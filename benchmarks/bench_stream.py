"""Many recordings through imutool.batch.fuse_many (in-process, Dask LocalCluster of 1 and 2 workers), the
peak memory of `imutool info`, `convert`, `fuse` against the recording's size, and `fuse` end to end next to
the I/O floor and a pandas script.

    python benchmarks/bench_stream.py [--files 8] [--samples 100000] [--rss 1e6,1e7] [--csv-max 1e7]
                                      [--e2e 1e6] [--keep DIR]

Many files (--files 0 skips): the wall time of each way (in-process with each file's own helper threads, as one
`imutool fuse` after another; in-process in one thread, as a Dask task runs; Dask LocalCluster of 1 and 2
workers), the speed-up of 2 workers over 1 and over the in-process run with its threads, and Dask's cost per
file: (wall of 1 worker − Σ the tasks' own wall times) / files, and in CPU: (CPU of this process — client and
scheduler — and of the workers, minus the CPU of the same tasks run in-process in one thread) / files.
Memory (--rss '' skips): each command run alone in a fresh process on a 200 Hz figure-8 recording of each
size (MCAP, and CSV up to --csv-max samples), its peak RSS (getrusage of the child), wall and CPU time, and
bytes per sample. The recordings are written a piece at a time (one simulated piece of at most 1 M samples,
repeated with its times shifted), so that 100 M samples need no more memory than 1 M. End to end (--e2e N, 0
skips): `imutool fuse` of an N-sample MCAP → CSV with `-a mekf` and `-a vqf` (the default marked), next to
the floor of the same run: `cat` of the file, `zstd -d` of its chunks' compressed bytes and `dd` of the
output's size; CSV input (both) next to a script of pandas.read_csv + the vqf package + numpy.savetxt. Wall
times are the best of 3 runs, CPU times the least.
"""

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

import imutool
from imutool import batch, parallel

IMUTOOL = [os.path.join(os.path.dirname(sys.executable), "imutool")]


def simulated(path, samples):
    """A simulated ``samples``-long 200 Hz figure-8 recording written to ``path`` (MCAP)."""
    from imutool.simulate import simulate

    imutool.save(simulate("figure8", duration=samples / 200.0, rate=200.0, seed=1).recording, path)
    return path


PIECE = 1_000_000     # samples simulated at most; longer recordings repeat them with their times shifted
_PIECES = {}


def generated(path, samples):
    """``path`` (.mcap or .csv) written through imutool's streaming writer a batch at a time: a figure-8 of
    ``samples`` 200 Hz samples made of repeated pieces of at most PIECE samples (memory: one piece)."""
    from imutool.formats import open_writer
    from imutool.simulate import simulate

    n = min(samples, PIECE)
    if n not in _PIECES:
        _PIECES[n] = simulate("figure8", duration=n / 200.0, rate=200.0, seed=1).recording
    piece = _PIECES[n]
    period = n / 200.0
    with open_writer(path) as writer:
        for start in range(0, samples, n):
            k, shift = min(n, samples - start), (start // n) * period
            for a in range(0, k, 65536):
                b = min(a + 65536, k)
                writer.add_imu(piece.time[a:b] + shift, piece.acc[a:b], piece.gyr[a:b], piece.mag[a:b])
    return path


def recordings(root, files, samples):
    """``files`` hard links of one simulated recording, with distinct names."""
    paths = [simulated(os.path.join(root, "rec000.mcap"), samples)]
    for index in range(1, files):
        paths.append(os.path.join(root, f"rec{index:03d}.mcap"))
        os.link(paths[0], paths[-1])
    return paths


def _cpu() -> float:
    """CPU seconds (user + system) of the calling process, all its threads."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def timed(paths, out, client=None, threads=None):
    """(wall s, Σ of the tasks' own wall s, CPU s of this process and the workers) of fuse_many over ``paths``;
    ``threads``: the in-process run's limit."""
    workers = (lambda: sum(client.run(_cpu).values())) if client is not None else (lambda: 0.0)
    cpu = _cpu() + workers()
    start = time.perf_counter()
    with parallel.limited(threads):
        results = batch.fuse_many(paths, out, client=client)
    wall = time.perf_counter() - start
    cpu = _cpu() + workers() - cpu
    assert all(r.ok for r in results), [r.error for r in results if not r.ok]
    return wall, sum(r.seconds for r in results), cpu


def _spin(_=None) -> float:
    """Wall seconds of a fixed pure-Python loop (no memory, no I/O)."""
    start, total = time.perf_counter(), 0
    for i in range(5_000_000):
        total += i
    return time.perf_counter() - start


def machine_scaling() -> float:
    """How much more work 2 processes get done at once than 1 right now (2.0: two free cores): the most 2
    workers can give on this machine at this moment, whatever the software."""
    import multiprocessing

    alone = min(_spin() for _ in range(2))
    with multiprocessing.get_context("fork").Pool(2) as pool:
        both = max(pool.map(_spin, range(2)))
    return 2 * alone / both


def many_files(root, files, samples):
    paths = recordings(root, files, samples)
    timed(paths[:2], os.path.join(root, "warm"))
    rows = [("in-process, its threads", *timed(paths, os.path.join(root, "seq"))),
            ("in-process, one thread", *timed(paths, os.path.join(root, "one"), threads=1))]
    for workers in (1, 2):
        with batch.dask_client("local", workers) as client:    # the LocalCluster `--scheduler local` starts
            timed(paths[:workers], os.path.join(root, "warm"), client)  # imports on each worker
            rows.append((f"dask local, {workers} worker(s)", *timed(paths, os.path.join(root, f"w{workers}"), client)))
    print(f"{files} files × {samples} samples (200 Hz MCAP → CSV, default algorithm), {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}; Dask tasks run in one thread each")
    print(f"{'':28s} {'wall s':>8s} {'Σ task s':>9s} {'per file ms':>12s} {'files/s':>8s} {'CPU ms/file':>12s}")
    for name, wall, tasks, cpu in rows:
        print(f"{name:28s} {wall:8.2f} {tasks:9.2f} {1000 * wall / files:12.1f} {files / wall:8.2f} "
              f"{1000 * cpu / files:12.1f}")
    (_, threaded, *_), (_, one, one_tasks, one_cpu), (_, w1, w1_tasks, w1_cpu), (_, w2, _, w2_cpu) = rows
    print(f"2 processes of a pure-Python loop at once do {machine_scaling():.2f}× the work of one (the machine's "
          f"own scaling now: the most 2 workers can give)")
    print(f"2 workers / 1 worker speed-up: {w1 / w2:.2f}×;  2 workers / in-process with its threads (one `imutool "
          f"fuse` after another): {threaded / w2:.2f}×;  Dask's cost per file (1 worker): "
          f"{1000 * (w1 - w1_tasks) / files:.1f} ms wall, {1000 * (w1_cpu - one_cpu) / files:.1f} ms CPU (client, "
          f"scheduler and worker against the same tasks in-process; 2 workers: "
          f"{1000 * (w2_cpu - one_cpu) / files:.1f} ms);  in-process: {1000 * (one - one_tasks) / files:.1f} ms wall")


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


def memory(root, sizes, csv_max):
    print(f"\npeak RSS of one command (fresh process), 200 Hz figure-8, {os.cpu_count()} CPUs, "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"{'samples':>10s} {'input':>5s} {'MiB':>7s}  {'command':8s} {'RSS MiB':>8s} {'B/sample':>9s} {'wall s':>7s} "
          f"{'CPU s':>6s}")
    for samples in sorted(sizes):
        for kind in ("mcap", "csv"):
            if kind == "csv" and samples > csv_max:
                continue
            path = generated(os.path.join(root, f"m{samples}.{kind}"), samples)
            size = os.path.getsize(path) / 2 ** 20
            out = os.path.join(root, "out.csv")
            for name, args in (("info", ["info", path]), ("convert", ["convert", path, out]),
                               ("fuse", ["fuse", path, "-o", out])):
                rss, wall, cpu = peak(IMUTOOL + args)
                print(f"{samples:10d} {kind:>5s} {size:7.0f}  {name:8s} {rss:8.0f} {rss * 2 ** 20 / samples:9.1f} "
                      f"{wall:7.2f} {cpu:6.2f}", flush=True)
                if os.path.exists(out):
                    os.remove(out)
            os.remove(path)


def wall(command, **kwargs) -> float:
    """Best wall time (s) of 3 runs of ``command`` (a list, or a shell string with shell=True)."""
    return timed_runs(command, **kwargs)[0]


def timed_runs(command, **kwargs) -> tuple:
    """(best wall s, least CPU s: user + system of the command and its children) of 3 runs of ``command``; the
    CPU time does not grow with the machine's load as the wall time does."""
    best, cpu = float("inf"), float("inf")
    for _ in range(3):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, **kwargs)
        best = min(best, time.perf_counter() - start)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = min(cpu, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return best, cpu


_PANDAS_SCRIPT = """
import sys, numpy as np, pandas as pd
from vqf import VQF
frame = pd.read_csv(sys.argv[1])
t = frame["time"].to_numpy()
cols = lambda names: np.ascontiguousarray(frame[names].to_numpy(dtype=float))
out = VQF(float(np.median(np.diff(t)))).updateBatch(cols(["gx", "gy", "gz"]), cols(["ax", "ay", "az"]),
                                                   cols(["mx", "my", "mz"]))
np.savetxt(sys.argv[2], np.column_stack([t, out["quat9D"]]), delimiter=",", fmt="%.9f",
           header="time,qw,qx,qy,qz", comments="")
"""


def chunk_frames(path, dest) -> int:
    """The compressed bytes of every chunk of the MCAP ``path`` (zstd frames, concatenated: one zstd
    stream) written to ``dest``; returns their uncompressed size."""
    import mmap

    from imutool.formats.mcap.scan import scan_file

    with open(path, "rb") as stream, open(dest, "wb") as out:
        data = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
        scan = scan_file(data)
        for k in range(len(scan.chunks)):
            out.write(data[scan.chunk(k).data])
        return int(scan.chunks["usize"].sum())


def end_to_end(root, samples):
    path = generated(os.path.join(root, "e2e.mcap"), samples)
    out = os.path.join(root, "e2e.csv")
    frames = os.path.join(root, "chunks.zst")
    chunk_frames(path, frames)
    rows = [(_named(algorithm), wall(IMUTOOL + ["fuse", path, "-o", out, "-a", algorithm])) for algorithm in ALGORITHMS]
    out_mib = os.path.getsize(out) / 2 ** 20
    cat = wall(f"cat {path} > /dev/null", shell=True)
    zstd = wall(["zstd", "-d", "-q", "-c", frames])
    dd = wall(f"dd if=/dev/zero of={root}/dd.out bs=1M count={max(1, round(out_mib))} status=none", shell=True)
    floor = cat + zstd + dd
    print(f"\nend to end, {samples} samples 200 Hz MCAP ({os.path.getsize(path) / 2 ** 20:.0f} MiB) → CSV "
          f"({out_mib:.0f} MiB), best of 3, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    print(f"floor: cat {cat:.3f} s + zstd -d of the chunks {zstd:.3f} s + dd of the output {dd:.3f} s = {floor:.3f} s")
    for name, seconds in rows:
        print(f"{name:28s} {seconds:6.2f} s  {samples / seconds / 1e6:5.2f} M samples/s  {seconds / floor:4.2f}× floor")
    csv_in = generated(os.path.join(root, "e2e-in.csv"), samples)
    script = os.path.join(root, "pandas_vqf.py")
    with open(script, "w") as stream:
        stream.write(_PANDAS_SCRIPT)
    theirs, their_cpu = timed_runs([sys.executable, script, csv_in, os.path.join(root, "pandas.csv")])
    print(f"CSV input ({os.path.getsize(csv_in) / 2 ** 20:.0f} MiB): pandas.read_csv + vqf + savetxt {theirs:.2f} s "
          f"wall, {their_cpu:.2f} s CPU")
    for algorithm in ALGORITHMS:
        ours, cpu = timed_runs(IMUTOOL + ["fuse", csv_in, "-o", out, "-a", algorithm])
        print(f"  {_named(algorithm):28s} {ours:.2f} s wall: {theirs / ours:.1f}× faster;  {cpu:.2f} s CPU: "
              f"{their_cpu / cpu:.1f}× less")


#: the algorithms fused end to end, each named (the default among them marked)
ALGORITHMS = ("mekf", "vqf")


def _named(algorithm: str) -> str:
    from imutool.fusion import registry
    return f"imutool fuse -a {algorithm}" + (" (default)" if registry.get(None).name == algorithm else "")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--files", type=int, default=8)
    parser.add_argument("--samples", type=int, default=100_000)
    parser.add_argument("--rss", default="1e6,1e7", help="Recording sizes (samples) for the memory table.")
    parser.add_argument("--csv-max", type=float, default=1e7, help="Largest CSV input in the memory table.")
    parser.add_argument("--e2e", type=float, default=1e6, help="Samples of the end-to-end run (0: skip).")
    parser.add_argument("--keep", help="Work in this directory (large files need room), not a temporary one.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.keep) as root:
        if args.files:
            many_files(root, args.files, args.samples)
        if args.e2e:
            end_to_end(root, int(args.e2e))
        sizes = [int(float(s)) for s in args.rss.split(",") if s.strip()]
        if sizes:
            memory(root, sizes, args.csv_max)


if __name__ == "__main__":
    main()
