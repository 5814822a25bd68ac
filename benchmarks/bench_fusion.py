"""Speed of the fusion algorithms next to the peers, measured in the same run.

    python benchmarks/bench_fusion.py [--samples 1000000] [--skip-e2e | --e2e-only]

In-process samples/s (best of 5 interleaved rounds, wall clock) on one synthetic 100 Hz recording. The peers: vqf (C++ batch),
imufusion (C, one Python call per sample) and ahrs (pure Python) — the last two run on a subset and are
extrapolated (said so in the table). End to end: `imutool fuse` on a MCAP of the same samples → CSV file,
best wall time of 3 runs (with its CPU time, user + system).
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

G = 9.80665


def recording(n: int, seed: int = 0):
    """Smooth random motion (exactly integrated) with sensor noise, 100 Hz, NED, field 20/0/45 µT."""
    from scipy.spatial.transform import Rotation

    from imutool.recording import Recording

    rng = np.random.default_rng(seed)
    dt = 0.01
    t = np.arange(n) * dt
    omega = np.stack([np.sin(0.7 * t), 0.8 * np.cos(0.5 * t), 0.6 * np.sin(0.3 * t + 1)], axis=1)
    rot = Rotation.from_rotvec(np.cumsum(omega * dt, axis=0))  # not the exact composition; fine for speed
    acc = rot.inv().apply([0.0, 0.0, -G]) + rng.normal(0, 0.05, (n, 3))
    mag = rot.inv().apply([20.0, 0.0, 45.0]) + rng.normal(0, 0.3, (n, 3))
    gyr = omega + rng.normal(0, 0.005, (n, 3))
    return Recording(t, acc, gyr, mag, t.copy())


def best_of(fn, repeat=3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def ours(rec):
    from imutool import fusion
    from imutool.fusion import arrays, registry

    dt = arrays.timesteps(rec.time)
    mag = rec.mag_held()
    from imutool.fusion import _kernels

    out, q0, state = np.empty((len(rec), 4)), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    rows = {
        "madgwick 9D, C loop alone": lambda: _kernels.madgwick(rec.gyr, rec.acc, mag, dt, q0, out, 0.1, False,
                                                               0.0, state),   # no checks, no TRIAD, out reused
        "madgwick 9D (paper)": lambda: fusion.madgwick(rec.gyr, rec.acc, mag, dt=dt, frame="nwu"),
        "madgwick 9D (xio)": lambda: fusion.madgwick(rec.gyr, rec.acc, mag, dt=dt, variant="xio", frame="nwu"),
        "madgwick 6D": lambda: fusion.madgwick(rec.gyr, rec.acc, None, dt=dt, frame="nwu"),
        "mahony 9D": lambda: fusion.mahony(rec.gyr, rec.acc, mag, dt=dt, ki=0.01, frame="nwu"),
        "ecompass": lambda: fusion.ecompass(rec.acc, mag),
    }
    if "ekf" in registry.algorithms():
        algo = registry.get("ekf")
        params = algo.resolve({})
        rows["ekf 9D"] = lambda: algo.run(rec, params)
    if "mekf" in registry.algorithms():
        algo = registry.get("mekf")
        params = algo.resolve({})
        smoothed = algo.resolve({"smooth": True})
        rows["mekf 9D"] = lambda: algo.run(rec, params)
        rows["mekf 9D smooth=true (offline, two passes)"] = lambda: algo.run(rec, smoothed)
    rows[f"fuse() default ({registry.default()})"] = lambda: fusion.fuse(rec)
    rows["fuse() madgwick, NED out"] = lambda: fusion.fuse(rec, "madgwick")
    return rows


def interleaved(rows: dict, n: int, rounds: int = 5) -> dict:
    """Best time of each row over ``rounds`` round-robin passes (so a load spike hits every row alike), passes
    alternately forward and backward: the first (N, 4) allocation after vqf's many large frees gets fresh,
    page-faulting memory (~3 ms per 1 M samples), and that should not always be the same row's."""
    best = {name: float("inf") for name in rows}
    for r in range(rounds):
        for name in (list(rows) if r % 2 == 0 else list(rows)[::-1]):
            best[name] = min(best[name], best_of(rows[name], 1))
    return {name: (n / seconds, "") for name, seconds in best.items()}


def slow_peers(rec, subset_imufusion=50_000, subset_ahrs=5_000):
    out = {}
    mag = rec.mag_held()
    try:
        import imufusion
    except ImportError:
        imufusion = None
    if imufusion:
        n = min(subset_imufusion, len(rec))
        gyr, acc, m = np.degrees(rec.gyr[:n]), rec.acc[:n] / G, mag[:n]

        def run_imufusion():
            ahrs = imufusion.Ahrs()
            ahrs.set_sample_period(0.01)
            for k in range(n):
                ahrs.update(gyr[k], acc[k], m[k])
                ahrs.get_quaternion()
        out["imufusion 9D (per-sample calls)"] = (n / best_of(run_imufusion, 1), f"{n} samples, extrapolated")
    try:
        from ahrs.filters import Madgwick
    except ImportError:
        Madgwick = None
    if Madgwick:
        n = min(subset_ahrs, len(rec))
        out["ahrs Madgwick 9D (Python)"] = (
            n / best_of(lambda: Madgwick(gyr=rec.gyr[:n], acc=rec.acc[:n], mag=mag[:n], frequency=100.0), 1),
            f"{n} samples, extrapolated")
    return out


def timed_run(args, remove: Path | None = None) -> tuple[float, float]:
    """(wall s, CPU s: user + system) of one run of the command ``args``; ``remove`` (the output of the
    previous run) is deleted first, so that every run writes a new file (replacing a 100 MB file costs
    the kernel ~40 ms of freeing its pages, which only the second and later runs would pay)."""
    import resource

    if remove is not None and remove.exists():
        remove.unlink()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(args, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def end_to_end(rec, workdir: Path, repeat: int = 3) -> dict:
    """``imutool fuse`` MCAP → CSV in a subprocess (start-up included): best wall time of ``repeat`` runs."""
    import imutool
    from imutool import formats

    try:
        from imutool.formats import mcap  # noqa: F401
        source = workdir / "bench.mcap"
    except ImportError:
        source = workdir / "bench.csv"
    imutool.save(rec, source)
    exe = Path(sys.executable).with_name("imutool")
    cmd = [str(exe) if exe.exists() else sys.executable] + ([] if exe.exists() else ["-m", "imutool"])
    results = {}
    for algorithm in (None, "mekf", "madgwick"):
        out = workdir / f"ori-{algorithm}.csv"
        args = cmd + ["fuse", str(source), "-o", str(out)] + (["-a", algorithm] if algorithm else [])
        wall, cpu = min(timed_run(args, remove=out) for _ in range(repeat))
        assert len(formats.load_orientation(out)) == len(rec)
        results[f"imutool fuse {source.suffix[1:].upper()}→CSV, {algorithm or 'default'}"] = (
            len(rec) / wall, f"{wall:.2f} s wall, {cpu:.2f} s CPU, {source.stat().st_size / 1e6:.0f} MB in")
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--skip-e2e", action="store_true")
    parser.add_argument("--e2e-only", action="store_true", help="only the end-to-end runs of `imutool fuse`")
    args = parser.parse_args(argv)
    rec = recording(args.samples)
    if args.e2e_only:
        with tempfile.TemporaryDirectory() as tmp:
            rows = end_to_end(rec, Path(tmp))
        print(f"{args.samples} samples at 100 Hz, {os.cpu_count()} CPUs, load average "
              f"{os.getloadavg()[0]:.2f}, end to end best of 3\n")
        for name, (rate, note) in rows.items():
            print(f"| {name:34} | {rate / 1e6:11.2f} | {note} |")
        return
    import vqf

    mag = rec.mag_held()
    fast = {**ours(rec), "vqf 9D (C++ batch)": lambda: vqf.VQF(0.01).updateBatch(rec.gyr, rec.acc, mag)}
    rows = {**interleaved(fast, len(rec)), **slow_peers(rec)}
    if not args.skip_e2e:
        with tempfile.TemporaryDirectory() as tmp:
            rows.update(end_to_end(rec, Path(tmp)))
    vqf_rate = rows["vqf 9D (C++ batch)"][0]
    print(f"{args.samples} samples at 100 Hz, {os.cpu_count()} CPUs, best of 5 interleaved rounds "
          f"(imufusion/ahrs subsets: 1 run; end to end: best of 3), load average {os.getloadavg()[0]:.2f}\n")
    print(f"| {'what':34} | {'M samples/s':>11} | {'× vqf':>6} | note |")
    print(f"|{'-' * 36}|{'-' * 13}|{'-' * 8}|------|")
    for name, (rate, note) in rows.items():
        print(f"| {name:34} | {rate / 1e6:11.2f} | {rate / vqf_rate:6.2f} | {note} |")


if __name__ == "__main__":
    main()
