"""Several IMUs as one virtual IMU (issue 14): accuracy next to the best single IMU of the same run, and cost.

    python benchmarks/bench_multi.py [--seeds 3] [--first-seed 1] [--duration 60] [--only slow|cost] [--repeat 9]

All numbers are against the simulator's truth (``imutool.simulate.rig``), in-sample (nothing is tuned):

1. 4 IMUs, per scenario: white-noise density of the virtual gyroscope and accelerometer over one IMU's
   (Allan deviation at τ = 1 s of the error against the true rate, allantools), the largest extrinsic
   rotation error (°) and time-offset error (sample periods) estimated from the data.
2. Orientation error (RMS, °, 6D, every IMU calibrated with its true calibration, the constant initial
   heading removed) of the virtual IMU over the best single IMU, with the default algorithm and with mekf
   (which takes the virtual IMU's reduced noise as its gyr_noise); ``noisy``: 10× the default white noise
   (a phone-grade IMU). ``ideal 1``: the algorithm on one IMU without any sensor error, the floor that no
   averaging can go below (``floor ratio`` = ideal / best single).
   Then the error budget of one IMU with the default algorithm: white noise × 10, 5, 1, 0.5 and no sensor
   error at all (what the noise costs, and so what averaging can win).
   Then where the noise decides (``--only slow``): still, or slow random motion, with 1–20× the default
   white noise: the total (heading-aligned) and the inclination error over the best single IMU's.
3. A stuck or clipped IMU among 3: when it was dropped (s after the fault) and the orientation error over
   the fault-free run's.
4. Cost: reading the N-topic MCAP (load_rig) + the virtual IMU + one fusion, next to N single-topic reads
   and one fusion of one IMU, for 2, 3 and 4 IMUs (the load average before each line: a shared machine's
   numbers move with it).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace

import numpy as np

import imutool
from imutool import metrics, rotations
from imutool.fusion import registry
from imutool.multi import virtual_imu
from imutool.simulate import SensorErrors
from imutool.simulate.rig import simulate_rig

SCENARIOS = ("static", "walk", "random", "figure8")


def density(values, truth, rate) -> float:
    import allantools
    error = (values - truth)[10:-10].mean(axis=1) * np.sqrt(3)    # the axes' mean, scaled back to one axis
    taus, adev = allantools.oadev(error, rate=rate, data_type="freq", taus=[1.0])[:2]
    return float(adev[0] * np.sqrt(taus[0]))


def heading_aligned_error(orientation, truth) -> float:
    """RMS total error (°) after removing the mean heading difference of the first second (6D: heading is
    relative)."""
    e = rotations.multiply(orientation.quat, rotations.conjugate(truth.quat))
    first = slice(0, 100)
    h = float(np.median(2 * np.arctan2(e[first, 3], e[first, 0])))
    turn = np.broadcast_to([np.cos(-h / 2), 0, 0, np.sin(-h / 2)], orientation.quat.shape)
    return metrics.rmse_deg(rotations.multiply(turn, orientation.quat), truth.quat)["total"]


def truth_file(sim, folder) -> str:
    path = os.path.join(folder, "rig.yaml")
    with open(path, "w") as stream:
        stream.write(sim.truth_yaml())
    return path


def alignment_and_noise(scenario, seed, duration, folder) -> dict:
    from scipy.spatial.transform import Rotation
    sim = simulate_rig(scenario, imus=4, seed=seed, duration=duration, mag_rate=0)
    estimated = virtual_imu(sim.rig).meta["virtual_imu"]["sensors"]
    rotation = max(np.degrees(Rotation.from_matrix(np.array(s["rotation"]).T @ sim.rotations[i]).magnitude())
                   for i, s in enumerate(estimated.values()))
    offset = max(abs(s["time_offset"] - sim.offsets[i]) * 100 for i, s in enumerate(estimated.values()))
    virtual = virtual_imu(sim.rig, truth_file(sim, folder))
    single = sim.calibrations[0].apply(sim.rig["imu0"])
    ratios = {kind: density(getattr(virtual, kind), getattr(sim, f"{kind}_true")[0], 100.0) /
              density(getattr(single, kind), getattr(sim, f"{kind}_true")[0], 100.0) for kind in ("gyr", "acc")}
    return {"rotation": rotation, "offset": offset, **ratios}


def orientation_ratio(scenario, seed, duration, folder, errors=None, algorithm=None) -> tuple:
    """(virtual, best single, mean single, ideal single) orientation errors, °: ``ideal`` is the algorithm on
    the reference IMU of the same rig without any sensor error (no noise, no bias): the least error that any
    averaging of the IMUs could reach (it removes sensor errors, not the algorithm's own)."""
    sim = simulate_rig(scenario, imus=4, seed=seed, duration=duration, mag_rate=0, errors=errors)
    singles = [heading_aligned_error(imutool.fuse(sim.rig[name], algorithm, calibration=sim.calibrations[i]),
                                     sim.sensor_truth(i)) for i, name in enumerate(sim.rig)]
    virtual = heading_aligned_error(imutool.fuse(sim.rig, algorithm, calibration=truth_file(sim, folder)),
                                    sim.truth)
    ideal = simulate_rig(scenario, imus=1, seed=seed, duration=duration, mag_rate=0, errors=SensorErrors.ideal())
    floor = heading_aligned_error(imutool.fuse(ideal.rig["imu0"], algorithm), ideal.truth)
    return virtual, min(singles), float(np.mean(singles)), floor


def noise_controls(scenario, seed, duration, folder) -> tuple:
    """mekf: (virtual IMU with its noise passed, the same with mekf's default gyr_noise, best single IMU,
    best single IMU told half its gyr_noise) orientation errors, °: is it the noise model or the average?"""
    sim = simulate_rig(scenario, imus=4, seed=seed, duration=duration, mag_rate=0)
    path = truth_file(sim, folder)
    default = registry.get("mekf").params["gyr_noise"].default

    def best(**params):
        return min(heading_aligned_error(imutool.fuse(sim.rig[name], "mekf", calibration=sim.calibrations[i],
                                                      **params), sim.sensor_truth(i)) for i, name in enumerate(sim.rig))

    return (heading_aligned_error(imutool.fuse(sim.rig, "mekf", calibration=path), sim.truth),
            heading_aligned_error(imutool.fuse(virtual_imu(sim.rig, path), "mekf"), sim.truth),
            best(), best(gyr_noise=default / 2))


#: the error budget of one IMU: white noise (gyro and acc) scaled by these factors, then no error at all
NOISE_SCALES = (10.0, 5.0, 1.0, 0.5)


def budget(scenario, seed, duration) -> list:
    """Orientation error (°) of the default algorithm on one IMU (the reference of the rig, its true
    calibration applied) with the default errors and the white noise × each of NOISE_SCALES (0.5: what
    perfect averaging of 4 IMUs leaves), then with no sensor error at all."""
    base = SensorErrors()
    cases = [replace(base, gyro_noise_density=k * base.gyro_noise_density, acc_noise_density=k * base.acc_noise_density)
             for k in NOISE_SCALES] + [SensorErrors.ideal()]
    errors = []
    for case in cases:
        sim = simulate_rig(scenario, imus=1, seed=seed, duration=duration, mag_rate=0, errors=case)
        errors.append(heading_aligned_error(imutool.fuse(sim.rig["imu0"], calibration=sim.calibrations[0]),
                                            sim.truth))
    return errors


#: (scenario, its options, white noise × the default) where the noise may decide the orientation error
SLOW_AND_NOISY = [("static", {}, 1.0), ("static", {}, 10.0), ("random", {"intensity": 0.1}, 1.0),
                  ("random", {"intensity": 0.1}, 5.0), ("random", {"intensity": 0.1}, 10.0),
                  ("random", {"intensity": 0.1}, 20.0), ("random", {"intensity": 0.05}, 10.0),
                  ("random", {"intensity": 0.3}, 10.0), ("walk", {}, 10.0), ("figure8", {"period": 40}, 10.0)]


def slow_and_noisy(scenario, options, scale, seed, duration, folder) -> tuple:
    """Default algorithm, 4 IMUs with ``scale`` × the default white noise: (virtual, best single) total
    (heading-aligned) errors, (virtual, best single, ideal IMU) inclination errors, °."""
    base = SensorErrors()
    errors = replace(base, gyro_noise_density=scale * base.gyro_noise_density,
                     acc_noise_density=scale * base.acc_noise_density)
    sim = simulate_rig(scenario, imus=4, seed=seed, duration=duration, mag_rate=0, errors=errors, **options)
    ideal = simulate_rig(scenario, imus=1, seed=seed, duration=duration, mag_rate=0, errors=SensorErrors.ideal(),
                         **options)
    virtual = imutool.fuse(sim.rig, calibration=truth_file(sim, folder))
    singles = [(imutool.fuse(sim.rig[name], calibration=sim.calibrations[i]), sim.sensor_truth(i))
               for i, name in enumerate(sim.rig)]

    def inclination(orientation, truth):
        return metrics.rmse_deg(orientation.quat, truth.quat)["inclination"]

    return (heading_aligned_error(virtual, sim.truth), min(heading_aligned_error(*one) for one in singles),
            inclination(virtual, sim.truth), min(inclination(*one) for one in singles),
            inclination(imutool.fuse(ideal.rig["imu0"]), ideal.truth))


def fault(kind, seed, duration, folder) -> tuple[float, float]:
    clean = simulate_rig("figure8", imus=3, seed=seed, duration=duration, mag_rate=0)
    sim = simulate_rig("figure8", imus=3, seed=seed, duration=duration, mag_rate=0,
                       faults=[f"2:{kind}@{duration / 2:g}"])
    path = truth_file(sim, folder)
    fused, fused_clean = imutool.fuse(sim.rig, calibration=path), imutool.fuse(clean.rig, calibration=path)
    dropped = fused.meta["virtual_imu"]["sensors"]["imu2"]["dropped"]
    delay = dropped[0][0] - duration / 2 if dropped else float("nan")
    error = metrics.rmse_deg(fused.quat, sim.truth.quat)["total"]
    return delay, error / metrics.rmse_deg(fused_clean.quat, clean.truth.quat)["total"]


def cost(imus, duration, folder, repeat=9) -> tuple[float, float]:
    from imutool.formats import mcap
    from imutool.rig import load_rig
    sim = simulate_rig("figure8", imus=imus, seed=1, duration=duration, mag_rate=0)
    path = os.path.join(folder, "cost.mcap")
    mcap.write_rig(sim.rig.sensors, path)

    def ours():
        imutool.fuse(load_rig(path))

    def singles():
        for name in sim.rig:
            imutool.load(path, imu_topic=f"/{name}/data_raw")
        imutool.fuse(sim.rig["imu0"])

    return best([ours, singles], repeat)


def best(calls, repeat) -> list:
    """The shortest of ``repeat`` runs of each call (s), the calls taking turns (a busy moment of a shared
    machine hits both)."""
    runs = [[] for _ in calls]
    for _ in range(repeat):
        for call, times in zip(calls, runs):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
    return [min(times) for times in runs]


def accuracy(args, seeds, folder):
    """Parts 1–3: alignment and noise, orientation, faults."""
    noisy = replace(SensorErrors(), gyro_noise_density=10 * SensorErrors().gyro_noise_density,
                    acc_noise_density=10 * SensorErrors().acc_noise_density)
    print(f"4 IMUs, {args.duration:g} s at 100 Hz, seeds {list(seeds)} (mean; max for the alignment errors); "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'scenario':10} {'gyro N ratio':>12} {'acc N ratio':>12} {'rot err °':>10} {'offset err':>10}")
    for scenario in SCENARIOS:
        rows = [alignment_and_noise(scenario, seed, args.duration, folder) for seed in seeds]
        print(f"{scenario:10} {np.mean([r['gyr'] for r in rows]):12.3f} {np.mean([r['acc'] for r in rows]):12.3f}"
              f" {max(r['rotation'] for r in rows):10.4f} {max(r['offset'] for r in rows):10.3f}")
    print("\nOrientation error (°, 6D, heading of the first second removed): the virtual IMU, the best and the "
          "mean single IMU, and one ideal IMU (no sensor error: the floor of any averaging)")
    print(f"{'algorithm':9} {'scenario':15} {'virtual':>8} {'best 1':>7} {'ratio':>6} {'mean 1':>7} {'ratio':>6}"
          f" {'ideal 1':>8} {'floor ratio':>11}")
    cases = [(None, scenario, None) for scenario in SCENARIOS] + \
            [(None, f"{scenario} noisy", noisy) for scenario in ("static", "walk", "figure8")] + \
            [("mekf", scenario, None) for scenario in SCENARIOS]
    for algorithm, label, errors in cases:
        scenario = label.split()[0]
        ori = np.array([orientation_ratio(scenario, seed, args.duration, folder, errors, algorithm)
                        for seed in seeds])
        name = algorithm or registry.default()
        print(f"{name:9} {label:15} {ori[:, 0].mean():8.3f} {ori[:, 1].mean():7.3f} "
              f"{np.mean(ori[:, 0] / ori[:, 1]):6.2f} {ori[:, 2].mean():7.3f} {np.mean(ori[:, 0] / ori[:, 2]):6.2f}"
              f" {ori[:, 3].mean():8.3f} {np.mean(ori[:, 3] / ori[:, 1]):11.2f}", flush=True)
    controls = np.array([noise_controls("walk", seed, args.duration, folder) for seed in seeds])
    ratios = (controls / controls[:, 2:3]).mean(axis=0)
    print(f"mekf walk controls / best single: virtual {ratios[0]:.2f}, virtual with the default gyr_noise "
          f"{ratios[1]:.2f}, single told half its gyr_noise {ratios[3]:.2f}")
    print(f"\nError budget of one IMU ({registry.default()}, °): white noise × "
          f"{', '.join(f'{k:g}' for k in NOISE_SCALES)} (0.5 ≈ what averaging 4 IMUs leaves), and no error")
    for scenario in SCENARIOS[1:]:
        found = np.mean([budget(scenario, seed, args.duration) for seed in seeds], axis=0)
        print(f"  {scenario:10} " + "  ".join(f"{value:6.3f}" for value in found))
    print("\nOne IMU of 3 fails at half time (figure8): dropped after (s), orientation error / fault-free run")
    for kind in ("stuck", "stuck-z", "clipped", "biased", "vibration"):
        found = np.array([fault(kind, seed, args.duration, folder) for seed in seeds])
        print(f"  {kind:10} dropped after {np.nanmax(found[:, 0]):+.2f} s (worst)   error ratio "
              f"{found[:, 1].max():.3f} (worst)")


def slow(args, seeds, folder):
    print(f"\nWhere the noise decides ({registry.default()}, 4 IMUs, {args.duration:g} s, seeds {list(seeds)}): virtual / "
          f"best single IMU (mean of the seeds' ratios), total (heading-aligned) and inclination; inclination °")
    print(f"{'scenario':34} {'total':>6} {'inclination':>11} {'virtual':>8} {'best 1':>7} {'ideal 1':>8}")
    for scenario, options, scale in SLOW_AND_NOISY:
        found = np.array([slow_and_noisy(scenario, options, scale, seed, args.duration, folder) for seed in seeds])
        label = f"{scenario} {' '.join(f'{k} {v:g}' for k, v in options.items())} noise ×{scale:g}"
        print(f"{label:34} {np.mean(found[:, 0] / found[:, 1]):6.2f} {np.mean(found[:, 2] / found[:, 3]):11.2f} "
              f"{found[:, 2].mean():8.3f} {found[:, 3].mean():7.3f} {found[:, 4].mean():8.3f}", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--first-seed", type=int, default=1, help="seeds first-seed … first-seed + seeds − 1")
    parser.add_argument("--only", choices=("slow", "cost"), help="only the slow-and-noisy cases, or the cost")
    parser.add_argument("--repeat", type=int, default=9, help="runs of each call in the cost (the best counts)")
    args = parser.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    with tempfile.TemporaryDirectory() as folder:
        if args.only is None:
            accuracy(args, seeds, folder)
        if args.only in (None, "slow"):
            slow(args, seeds, folder)
        if args.only not in (None, "cost"):
            return
        print(f"\nCost ({args.duration:g} s at 100 Hz, best of {args.repeat}, taking turns): load_rig + virtual IMU + "
              f"one fusion vs N single-topic reads + one fusion")
        for imus in (2, 3, 4):
            load = os.getloadavg()[0]
            ours, reference = cost(imus, args.duration, folder, args.repeat)
            print(f"  {imus} IMUs: {ours * 1e3:7.1f} ms vs {reference * 1e3:7.1f} ms  ({ours / reference:.2f}×)   "
                  f"load average {load:.1f} on {os.cpu_count()} CPUs", flush=True)


if __name__ == "__main__":
    main()
