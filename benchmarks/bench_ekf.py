"""Speed and accuracy of `ekf`, next to vqf (C++) and ahrs.filters.EKF measured in the same run.

    python benchmarks/bench_ekf.py            # speed on 1 M samples + the BROAD table (if the dataset is there)
    python benchmarks/bench_ekf.py --speed    # speed only
    python benchmarks/bench_ekf.py --sensitivity   # BROAD mean with each main parameter halved / doubled

Speed: in-process samples/s on a 1 M-sample, 285.7 Hz 9D recording (BROAD trial 07 tiled, or synthetic),
best of 3 (CPU time of the call). ahrs runs a Python loop, so it is timed on 20 k samples.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from imutool import metrics, rotations  # noqa: E402
from imutool.fusion.ekf import ALGORITHM, ekf, recording_inputs  # noqa: E402

N = 1_000_000
RATE = 285.714


def sample_data(n=N):
    """(gyr, acc, mag) of n samples: a BROAD trial tiled when available, else a synthetic tumble."""
    from conftest import broad_trials
    trials = broad_trials()
    if trials:
        from imutool.broad import load_trial
        rec = load_trial(trials[3])[0]
        reps = n // len(rec) + 1
        return tuple(np.ascontiguousarray(np.tile(x, (reps, 1))[:n]) for x in (rec.gyr, rec.acc, rec.mag))
    t = np.arange(n) / RATE
    gyr = np.stack([np.sin(t), np.cos(0.7 * t), 0.3 * np.sin(0.2 * t)], axis=1)
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    mag = np.tile([20.0, 0.0, -40.0], (n, 1))
    return gyr, acc, mag


def best_of(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def speed():
    gyr, acc, mag = sample_data()
    dt = np.full(len(gyr), 1 / RATE)
    rows = []
    seconds = best_of(lambda: ekf(gyr, acc, mag, dt))
    rows.append(("imutool ekf 9D (C)", len(gyr) / seconds))
    seconds = best_of(lambda: ekf(gyr, acc, None, dt))
    rows.append(("imutool ekf 6D (C)", len(gyr) / seconds))
    from vqf import VQF
    seconds = best_of(lambda: VQF(1 / RATE).updateBatch(gyr, acc, mag))
    rows.append(("vqf 9D (C++ updateBatch)", len(gyr) / seconds))
    try:
        from ahrs.filters import EKF
        m = 20_000
        seconds = best_of(lambda: EKF(gyr=gyr[:m], acc=-acc[:m], mag=mag[:m], frequency=RATE, frame="NED"),
                          repeat=1)
        rows.append(("ahrs EKF 9D (Python)", m / seconds))
    except ImportError:
        pass
    print(f"speed, {len(gyr):,} samples, in-process (samples/s):")
    for name, rate in rows:
        print(f"  {name:28s} {rate / 1e6:8.3f} M")


def accuracy():
    from conftest import broad_trials
    from imutool.broad import load_trial
    from vqf import VQF
    trials = broad_trials()
    if not trials:
        print("BROAD not present: accuracy skipped")
        return
    print("\nBROAD, mean total / heading / inclination RMSE (deg), default parameters, from the first sample:")
    print(f"  {'trial':48s} {'ekf':>22s} {'vqf':>8s}")
    ours, theirs = [], []
    for path in trials:
        rec, truth, movement = load_trial(path)
        quat = rotations.change_frame(ALGORITHM.run(rec, ALGORITHM.resolve({})), ALGORITHM.frame, "enu")
        e = metrics.rmse_deg(quat, truth.quat, movement)
        v = VQF(1 / rec.rate).updateBatch(np.ascontiguousarray(rec.gyr), np.ascontiguousarray(rec.acc),
                                          np.ascontiguousarray(rec.mag))["quat9D"]
        ev = metrics.rmse_deg(v, truth.quat, movement)
        ours.append([e["total"], e["heading"], e["inclination"]])
        theirs.append(ev["total"])
        print(f"  {path.stem:48s} {e['total']:6.3f} {e['heading']:6.3f} {e['inclination']:6.3f}   "
              f"{ev['total']:6.3f}")
    ours, theirs = np.array(ours), np.array(theirs)
    undisturbed = np.array(["undisturbed" in p.stem for p in trials])
    for label, keep in (("all 16", slice(None)), ("undisturbed", undisturbed), ("disturbed", ~undisturbed)):
        mean = ours[keep].mean(axis=0)
        print(f"  mean {label:43s} {mean[0]:6.3f} {mean[1]:6.3f} {mean[2]:6.3f}   {theirs[keep].mean():6.3f}")


def sensitivity():
    """Overfitting check: the BROAD mean total RMSE with each main default halved and doubled."""
    from conftest import broad_trials
    from imutool.broad import load_trial
    data = [load_trial(path) for path in broad_trials()]
    inputs = [(recording_inputs(rec), truth.quat, movement) for rec, truth, movement in data]

    def mean_total(**params):
        totals = []
        for (gyr, acc, mag, new, dt), truth, movement in inputs:
            quat = ekf(gyr, acc, mag, dt, mag_new=new, frame="enu", **params)
            totals.append(metrics.rmse_deg(quat, truth, movement)["total"])
        return np.mean(totals)

    print(f"\nBROAD mean total RMSE (deg) with one parameter changed; defaults: {mean_total():.3f}")
    print(f"  {'parameter':14s} {'default':>8s} {'× 0.5':>8s} {'× 2':>8s}")
    for key in ("gyr_noise", "bias_walk", "bias_init", "acc_noise", "acc_tau", "acc_norm_tol", "mag_noise",
                "mag_norm_tol", "mag_dip_tol", "mag_gate", "mag_recovery", "acc_recovery"):
        value = ALGORITHM.params[key].default
        print(f"  {key:14s} {value:8g} {mean_total(**{key: value * 0.5}):8.3f} "
              f"{mean_total(**{key: value * 2}):8.3f}", flush=True)


if __name__ == "__main__":
    if "--sensitivity" in sys.argv:
        sensitivity()
        sys.exit()
    speed()
    if "--speed" not in sys.argv:
        accuracy()
