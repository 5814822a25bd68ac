"""Calibration accuracy and speed on `imutool.simulate` data with known truth (issue 4 targets).

    python benchmarks/bench_calibration.py [--seeds 5]

Heading error (degrees): for each orientation of a grid — yaw 0…350° in 10° steps, level and at
roll/pitch ±30° (±20° for partial coverage, about the dance's z-up attitude) — the exact raw reading is made from the TRUE calibration,
corrected with the fitted one, levelled with the TRUE roll and pitch and its heading atan2(−m_y, m_x)
compared with the true yaw (`imutool.calibration.mag.heading_errors_deg`); the maximum |error| over the
grid is reported, the worst over the seeds. Tilt error (degrees): the angle between the corrected and the
true specific force over 2000 random orientations (`imutool.calibration.accel.tilt_errors_deg`), RMS and
max, worst over the seeds.

Partial coverage also runs `calibrate mag --gravity` (the attitude of a 6D fusion fixes the earth field in
the world frame), on the uncalibrated IMU and with `calibrate imu` of 20 poses of the same sensor applied
first (`-c imu.yaml`), next to the plain fit it replaces.

Baselines from the same run (classic methods, written here from their definitions; no peer library
offers a magnetometer fit on arrays): a plain Li–Griffiths algebraic ellipsoid fit, a linear sphere fit
(hard iron only) and the hobby min/max per-axis fit.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from imutool.calibration import accel, gyro, imu, mag, magfit, noise
from imutool.calibration.model import Calibration, MagCalibration
from imutool.simulate import SensorErrors, simulate


def plain_li_griffiths(raw):
    centre, w = mag.fit_ellipsoid(raw)
    fitted = np.linalg.det(w) ** (-1 / 3)
    return MagCalibration(centre, fitted * w, fitted)


def sphere_only(raw):
    centre, radius = mag.fit_sphere(raw)
    return MagCalibration(centre, np.eye(3), radius)


def min_max(raw):
    top, bottom = raw.max(axis=0), raw.min(axis=0)
    centre, half = (top + bottom) / 2, (top - bottom) / 2
    return MagCalibration(centre, np.diag(half.mean() / half), half.mean())


def ours(raw):
    fit = mag.calibrate_mag(raw)
    return fit.calibration if fit.verdict.accepted else fit


def forced(raw):
    """What `--force` writes when the verdict is poor."""
    return mag.calibrate_mag(raw).calibration


def gravity(sim):
    """`calibrate mag --gravity`: the attitude of a 6D fusion of the uncalibrated IMU, its accelerometer offset
    and gyroscope bias fitted through the fusion's sensitivity."""
    fit = magfit.calibrate_mag_gravity(sim.recording)
    return fit.calibration if fit.verdict.accepted else fit


def gravity_fixed_attitude(sim):
    """The plain attitude model it replaces: the fused attitude taken as exact (no IMU errors fitted)."""
    fit = magfit.calibrate_mag_gravity(sim.recording, imu_errors=False)
    return fit.calibration if fit.verdict.accepted else fit


def gravity_calibrated_imu(sim):
    """`calibrate imu` on a 20-pose recording of the same sensor (another seed), then `--gravity -c`."""
    poses = simulate("six-pose", seed=sim.seed + 100, poses=20, errors=sim.errors, mag_rate=0)
    fit = imu.calibrate(poses.recording)
    cal = Calibration(accelerometer=fit.accel.calibration, gyroscope=fit.gyro.calibration)
    result = magfit.calibrate_mag_gravity(sim.recording, calibration=cal)
    return result.calibration if result.verdict.accepted else result


METHODS = {"imutool": ours, "imutool --force": forced, "plain Li-Griffiths": plain_li_griffiths,
           "sphere (hard iron)": sphere_only, "min/max": min_max}
#: methods that need the whole recording (the attitude), not the magnetometer samples alone
GRAVITY_METHODS = {"imutool --gravity": gravity, "--gravity, attitude as fused": gravity_fixed_attitude,
                   "imutool --gravity -c imu.yaml": gravity_calibrated_imu}


#: body z up (the partial dance's attitude): the evaluation grid is turned onto it, so the partial case is
#: judged where the device was, not on the upside-down hemisphere it never saw
Z_UP = Rotation.from_rotvec([np.pi, 0.0, 0.0])


def flown_attitudes(sim):
    """The true body → NED attitudes at the magnetometer samples (scipy ``Rotation``)."""
    from scipy.spatial.transform import Slerp

    from imutool import rotations

    time = sim.recording.mag_time
    time = time[(time >= sim.truth.time[0]) & (time <= sim.truth.time[-1])]
    return Slerp(sim.truth.time, rotations.to_scipy(sim.truth.quat))(time)


def mag_case(name, seeds, tilt, upright=False, with_attitude=False, first_seed=0, **options):
    errors = options.pop("errors")
    methods = {name: (lambda sim, f=f: f(sim.recording.mag)) for name, f in METHODS.items()}
    if with_attitude:
        methods.update(GRAVITY_METHODS)
    rows = {m: [] for m in methods}
    honesty = {m: [] for m in methods}      # (claimed heading σ, actual RMS heading error) at the attitudes flown
    for seed in range(first_seed, first_seed + seeds):
        sim = simulate("mag-dance", seed=seed, errors=errors, **options)
        truth = sim.calibration.magnetometer
        for method, function in methods.items():
            result = function(sim)
            if not isinstance(result, MagCalibration):
                rows[method].append(("refused", result.verdict.summary()))
                continue
            turn = Z_UP if upright else Rotation.identity()
            level = np.abs(mag.heading_errors_deg(result, truth, sim.earth_field,
                                                  mag.evaluation_rotations(0) * turn)).max()
            tilted = np.abs(mag.heading_errors_deg(result, truth, sim.earth_field,
                                                   mag.evaluation_rotations(tilt) * turn)).max()
            rows[method].append((np.linalg.norm(result.hard_iron - truth.hard_iron), level, tilted))
            if "heading_std_deg" in result.quality:
                flown = mag.heading_errors_deg(result, truth, sim.earth_field, flown_attitudes(sim))
                honesty[method].append((result.quality["heading_std_deg"], np.sqrt(np.mean(flown ** 2))))
    print(f"\n{name} (seeds {first_seed}–{first_seed + seeds - 1})")
    print(f"  {'method':30s} {'hard-iron err µT':>17s} {'level heading °':>16s} {f'±{tilt:g}° heading °':>17s}"
          f" {'mean ±' + f'{tilt:g}°':>9s}")
    for method, results in rows.items():
        refused = [r for r in results if r[0] == "refused"]
        fitted = np.array([r for r in results if r[0] != "refused"], float)
        if len(fitted):
            worst = fitted.max(axis=0)
            line = (f"  {method:30s} {worst[0]:17.3f} {worst[1]:16.3f} {worst[2]:17.3f} "
                    f"{fitted[:, 2].mean():9.3f}")
        else:
            line = f"  {method:30s} {'—':>17s} {'—':>16s} {'—':>17s} {'—':>9s}"
        if refused:
            line += f"   refused {len(refused)}/{len(results)}: {refused[0][1]}"
        print(line)
    for method, pairs in honesty.items():
        if pairs:
            claimed, actual = np.array(pairs).T
            print(f"  {method}: heading σ claimed {claimed.min():.3f}–{claimed.max():.3f}°, actual RMS error at the "
                  f"attitudes flown {actual.min():.3f}–{actual.max():.3f}°; RMS of actual/claimed "
                  f"{np.sqrt(np.mean((actual / claimed) ** 2)):.2f} (1 = honest)")


def accel_case(seeds):
    """Tilt error against a truth in the field's convention (triangular misalignment, imu_tk frame)."""
    rotations = Rotation.random(2000, random_state=0)
    cases = (("1° symmetric misalignment, faces 2° off", SensorErrors(acc_misalignment_deg=1.0,
                                                                         acc_misalignment_shape="symmetric"),
              (("six-pose", 6), ("multi-pose-symmetric", 18), ("multi-pose", 18))),
             ("1° triangular misalignment, 3 % scale, faces 2° off "
              "(target multi-pose: rms ≤ 0.05°, max ≤ 0.1°)",
              SensorErrors(acc_misalignment_deg=1.0, acc_scale=(1.03, 0.97, 1.03)),
              (("six-pose", 6), ("multi-pose-symmetric", 18), ("multi-pose", 18))))
    for title, errors, methods in cases:
        print(f"\naccelerometer, {title} (tilt error °, worst over seeds)")
        for method, poses in methods:
            rms, worst = [], []
            for seed in range(seeds):
                sim = simulate("six-pose", seed=seed, poses=poses, pose_error_deg=2.0, errors=errors, mag_rate=0)
                fit = accel.calibrate(sim.recording, method=method)
                err = accel.tilt_errors_deg(fit.calibration, sim.calibration.accelerometer, rotations)
                rms.append(np.sqrt(np.mean(err ** 2)))
                worst.append(err.max())
            print(f"  {method:22s} ({poses:2d} poses)  rms {max(rms):.3f}   max {max(worst):.3f}")


def gyro_case(seeds):
    """Gyroscope from 20 poses: E = matrix · G_true − I; scale error max |E_ii|, misalignment max |E_ij|."""
    errors = SensorErrors(acc_misalignment_deg=1.0, acc_scale=(1.03, 0.97, 1.03), gyro_scale=(1.02, 0.98, 1.01),
                          gyro_misalignment_deg=(0.5, -0.3, 0.4, 0.2, -0.6, 0.3))
    print("\ngyroscope, 20 poses with hand rotations, 2 % scale, ≤ 0.6° misalignment (targets: scale ≤ 0.1 %, "
          "misalignment ≤ 0.05°, bias ≤ 0.01 °/s; worst over seeds)")
    rows = {"imutool rotations": [], "bias only (longest still)": []}
    for seed in range(seeds):
        sim = simulate("six-pose", seed=seed, poses=20, errors=errors, mag_rate=0)
        fits = {"imutool rotations": imu.calibrate(sim.recording).gyro.calibration,
                "bias only (longest still)": gyro.calibrate(sim.recording, min_duration=1.0).calibration}
        for name, cal in fits.items():
            matrix = np.eye(3) if cal.matrix is None else cal.matrix
            e = matrix @ errors.gyro_matrix - np.eye(3)
            bias = np.degrees(np.abs(cal.offset - sim.calibration.gyroscope.offset).max())
            rows[name].append((100 * np.abs(np.diag(e)).max(), np.degrees(np.abs(e - np.diag(np.diag(e))).max()),
                               bias))
    for name, values in rows.items():
        worst = np.max(values, axis=0)
        print(f"  {name:26s} scale {worst[0]:.4f} %   misalignment {worst[1]:.4f}°   bias {worst[2]:.5f} °/s")


def slope_reading(allan):
    """The plain method `calibrate noise` replaces (IEEE Std 952's graphical reading): N from the line of slope
    −½ at τ = 1 s, K from the line of slope +½ at τ = 3 s, each line through the τ where its term carries
    ≥ 90 % of the fitted model's variance (weighted by the degrees of freedom). (N, K) per axis."""
    values = []
    for axis in range(allan.adev.shape[1]):
        sigma = allan.adev[:, axis]
        white, flat, walk = noise._terms(allan.tau, sigma, allan.dof)
        model = white / allan.tau + flat + walk * allan.tau / 3
        lines = []
        for share, slope, at in ((white / allan.tau / model, -0.5, 1.0), (walk * allan.tau / 3 / model, 0.5, 3.0)):
            mask = share >= noise.DOMINANT
            if not mask.any():
                mask = np.arange(len(allan.tau)) == np.argmin(np.abs(np.log(allan.tau / at)))
            level = np.log(sigma[mask]) - slope * np.log(allan.tau[mask] / at)
            lines.append(np.exp(np.average(level, weights=allan.dof[mask])))
        values.append(lines)
    return np.array(values).T


def noise_case(seeds):
    """2 h still at 200 Hz: N and K per axis against the simulated densities (`calibrate noise`: maximum
    likelihood of the spectrum), next to the methods it replaces (the weighted fit of the Allan curve, the slope
    reading), the white noise from a still period's standard deviation (std/√rate, what `calibrate gyro`
    reports) and the Cramér–Rao bound of K for the recording (the statistics of 2 h)."""
    import os

    from scipy.stats import norm

    cases = (("crossover ≈ 3 s: gyro K 1e-4, accel K 1.5e-3",
              SensorErrors(gyro_bias_walk=1e-4, acc_bias_walk=1.5e-3)),
             ("default gyro K 1e-5 (crossover 30 s), accel K 4e-4 (11 s)", SensorErrors(acc_bias_walk=4e-4)))
    for title, errors in cases:
        print(f"\nnoise, 2 h still at 200 Hz, {title} (target: N and K within 10 %; worst |error| over seeds and "
              f"axes)")
        keys = ("N", "K", "N allan", "K allan", "N slopes", "K slopes")
        worst = {(sensor, key): 0.0 for sensor in ("gyro", "acc") for key in keys}
        worst[("gyro", "N from std")] = 0.0
        seconds = []
        for seed in range(seeds):
            sim = simulate("static", duration=7200, rate=200, mag_rate=0, seed=seed, errors=errors)
            start, start_cpu = time.perf_counter(), time.process_time()
            fit = noise.characterise(sim.recording)
            seconds.append((time.perf_counter() - start, time.process_time() - start_cpu))
            cal = fit.calibration
            for sensor, name, density, walk in (("gyro", "gyroscope", errors.gyro_noise_density, errors.gyro_bias_walk),
                                                ("acc", "accelerometer", errors.acc_noise_density, errors.acc_bias_walk)):
                slopes = slope_reading(fit.allan[name])
                curve = noise.parameters(fit.allan[name])
                found = {"N": getattr(cal, name)["noise_density"], "K": getattr(cal, name)["random_walk"],
                         "N allan": curve["noise_density"], "K allan": curve["random_walk"],
                         "N slopes": slopes[0], "K slopes": slopes[1]}
                for key, value in found.items():
                    truth = density if key.startswith("N") else walk
                    worst[(sensor, key)] = max(worst[(sensor, key)], float(np.max(np.abs(value / truth - 1))))
            std = sim.recording.gyr[:2000].std(axis=0) / np.sqrt(200.0)
            worst[("gyro", "N from std")] = max(worst[("gyro", "N from std")],
                                                float(np.max(np.abs(std / errors.gyro_noise_density - 1))))
        axes = 3 * seeds
        for sensor, density, walk in (("gyro", errors.gyro_noise_density, errors.gyro_bias_walk),
                                      ("acc", errors.acc_noise_density, errors.acc_bias_walk)):
            bound = noise.random_walk_bound(density, walk, 7200.0, 200.0)
            with_flicker = noise.random_walk_bound(density, walk, 7200.0, 200.0, flicker=True)
            # an efficient estimator's worst of `axes` independent axes: median and P(≤ 10 %)
            median = norm.ppf(0.5 ** (1 / axes) / 2 + 0.5) * bound
            reach = (2 * norm.cdf(0.1 / bound) - 1) ** axes
            print(f"  {sensor:4s} spectral ML: N {100 * worst[(sensor, 'N')]:.1f} %  K {100 * worst[(sensor, 'K')]:.1f} %"
                  f"   | Allan-curve fit (replaced): N {100 * worst[(sensor, 'N allan')]:.1f} %  "
                  f"K {100 * worst[(sensor, 'K allan')]:.1f} %   | slope reading: N {100 * worst[(sensor, 'N slopes')]:.1f} %  "
                  f"K {100 * worst[(sensor, 'K slopes')]:.1f} %")
            print(f"       Cramér–Rao bound of K for 2 h: 1σ {100 * bound:.1f} % ({100 * with_flicker:.1f} % with a "
                  f"flicker level fitted too); an efficient estimator's worst of {axes} axes: median "
                  f"{100 * median:.0f} %, ≤ 10 % with probability {reach:.2f}")
        print(f"  gyro N from a still period's std/√rate (the plain estimate): {100 * worst[('gyro', 'N from std')]:.1f} %")
        wall, cpu = np.max(seconds, axis=0)
        print(f"  time for 1.44 M samples × 6 axes: {wall:.2f} s wall, {cpu:.2f} s CPU (worst; load average "
              f"{os.getloadavg()[0]:.1f})")
    try:
        import allantools
    except ImportError:
        return
    values = sim.recording.gyr[:, 0]
    factors = noise.averaging_factors(len(values))
    start = time.perf_counter()
    ours = noise.allan_deviation(values, 200.0, factors)
    mine = time.perf_counter() - start
    start = time.perf_counter()
    _, theirs, _, _ = allantools.oadev(values, rate=200.0, data_type="freq", taus=factors / 200.0)
    peer = time.perf_counter() - start
    print(f"  one axis, {len(factors)} τ: imutool {mine:.2f} s, allantools.oadev {peer:.2f} s; largest relative "
          f"difference {np.max(np.abs(theirs / ours.adev - 1)):.1e}")


def speed_case():
    sim = simulate("mag-dance", seed=0, duration=100, mag_rate=1000)
    raw = sim.recording.mag
    import os

    cpu, wall = [], []
    for _ in range(3):
        start, start_cpu = time.perf_counter(), time.process_time()
        mag.calibrate_mag(raw)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    start = time.process_time()
    plain_li_griffiths(raw)
    plain = time.process_time() - start
    print(f"\nspeed: {len(raw)} magnetometer samples (best of 3; load average {os.getloadavg()[0]:.1f}): "
          f"imutool full pipeline {min(cpu):.3f} s CPU, {min(wall):.3f} s wall; plain Li-Griffiths alone "
          f"{plain:.3f} s CPU")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=0,
                        help="partial case: first seed (the dev seeds the method was developed on are 10–17; "
                             "--first-seed 10 --seeds 20 runs 10–29)")
    parser.add_argument("--only", choices=("mag", "partial", "accel", "gyro", "noise", "speed"),
                        help="run one part (partial: the partial-coverage magnetometer case alone)")
    args = parser.parse_args()
    run = (lambda part: args.only in (None, part))
    errors = SensorErrors(mag_noise=0.5)
    if run("mag"):
        mag_case("magnetometer, full coverage, 0.5 µT noise (targets: hard iron ≤ 0.1 µT, level heading ≤ 0.1°)",
                 args.seeds, 30, errors=errors)
        mag_case("magnetometer, 5 % outliers of 20–60 µT (target: heading ≤ 0.2°)", args.seeds, 30,
                 errors=SensorErrors(mag_noise=0.5, mag_outliers=0.05))
    if run("mag") or args.only == "partial":
        mag_case("magnetometer, partial coverage: yaw + ±20° tilt, z up as in the dance (targets: plain ±20° "
                 "heading ≤ 1.5° or a refusal; --gravity ≤ 0.5°)", args.seeds, 20, upright=True,
                 with_attitude=True, first_seed=args.first_seed, errors=errors, coverage="partial")
    if run("accel"):
        accel_case(args.seeds)
    if run("gyro"):
        gyro_case(args.seeds)
    if run("noise"):
        noise_case(args.seeds)
    if run("speed"):
        speed_case()


if __name__ == "__main__":
    main()
