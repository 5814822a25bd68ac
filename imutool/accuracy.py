"""Accuracy evaluation of orientation estimators on data sets with truth (issue 9), the parts
``benchmarks/accuracy.py`` is built from and that tuning code can import:

    from imutool import accuracy
    accuracy.score("ekf", "sim-attached-100", mag_noise=30)          # {"total": …, "heading": …, …}
    sets = accuracy.datasets(["broad", "sim-attached-100"])            # name -> DataSet
    accuracy.evaluate(accuracy.ours("ekf", mag_noise=30), sets["broad"]).mean
    accuracy.cross_validate(accuracy.ours, "ekf", {"mag_noise": [20, 40]}, sets["broad"])

Errors are BROAD's (``imutool.metrics``): per case the RMSE (deg) of total, heading and inclination over
the case's mask, ENU; a set's figure is the mean over its cases. An *estimator* is a function
``recording -> (N, 4)`` body→ENU quaternions (w, x, y, z). Parameters chosen from a set's data must be
judged by :func:`cross_validate` (leave one case out), never by their in-sample mean.

Sets (see docs/fusion.md, "How accuracy is measured"):
- ``broad``: the 16 shared BROAD trials (285.7 Hz, optical truth, movement mask);
- ``broad-100``, ``broad-40``: the same resampled (:mod:`imutool.resample`);
- ``sim-<condition>-<rate>``: ``imutool simulate`` static/walk/random/figure8 at 40/100/200 Hz with
  condition calibrated | uncalibrated-mag | attached | indoor | gyro-drift (:data:`CONDITIONS`);
- ``real``: the files in ``../shared/realdata`` that :func:`imutool.load` reads, without truth
  (consistency between algorithms only; :func:`real_files`);
- ``real-attitude``: the PX4 logs there, against the vehicle's own attitude estimate (EKF2's
  ``vehicle_attitude``) and, in a SITL log, its ``vehicle_attitude_groundtruth`` (:func:`real_attitude`);
- ``real-imus``: the logs with several IMUs, each IMU fused on its own and compared with the first one's
  estimate by the same algorithm (:func:`real_imus`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable

import numpy as np

from imutool import metrics

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BROAD_DIR = SHARED / "datasets" / "broad"
REAL_DIR = SHARED / "realdata"
SCENARIOS = ("static", "walk", "random", "figure8")
RATES = (40, 100, 200)
#: 40 seeds no development looked at (seeds 1–40 were used while developing): with 3 seeds a ratio of set
#: means moved by ±3 % with the luck of where each recording starts (indoor: 1.02–1.03 on seeds 1–3, 0.98 over
#: seeds 1–40); the benchmark prints each ratio's 90 % bootstrap interval over the recordings
SEEDS = tuple(range(101, 141))
SIM_DURATION = 60.0
#: condition -> (presets drawn from the seed, sensor sections of the TRUE calibration applied)
CONDITIONS = {
    "calibrated": ((), ("accelerometer", "gyroscope", "magnetometer")),
    "uncalibrated-mag": (("uncalibrated-mag",), ("accelerometer", "gyroscope")),
    "attached": (("attached",), ("accelerometer", "gyroscope", "magnetometer")),
    "indoor": (("indoor",), ("accelerometer", "gyroscope", "magnetometer")),
    "gyro-drift": (("gyro-drift",), ("accelerometer", "magnetometer")),
}
KINDS = ("total", "heading", "inclination")


@dataclass
class Case:
    """One recording (calibrated as the set prescribes), its ENU truth at the IMU times (None: no truth)
    and the mask of samples scored."""
    name: str
    recording: object
    truth: np.ndarray | None = None
    mask: np.ndarray | None = None
    #: without truth: what the estimate is compared with instead — (N, 4) body→ENU quaternions (another
    #: estimator's, e.g. the device's own), or a Recording of another IMU on the same body whose estimate
    #: by the same estimator is the reference (held at this recording's times)
    reference: object = None


@dataclass
class DataSet:
    name: str
    description: str
    cases: list = field(default_factory=list)
    #: without truth: what each case is compared with (the cases' ``reference``, else the vqf package offline)
    compared_with: str = "the vqf package offline"

    @property
    def has_truth(self) -> bool:
        return all(case.truth is not None for case in self.cases)


@dataclass
class Result:
    """Per-case RMSEs {kind: (n,)} of one estimator on one set (``cases``: the names, same order)."""
    cases: list
    errors: dict

    @property
    def mean(self) -> dict:
        return {kind: float(np.mean(values)) for kind, values in self.errors.items()}


# ------------------------------------------------------------------ data sets


def set_names(quick: bool = False) -> list:
    """Every set name, in report order (``quick``: BROAD and the simulated sets at 100 Hz)."""
    rates = (100,) if quick else RATES
    sims = [f"sim-{condition}-{rate}" for condition in CONDITIONS for rate in rates]
    return ["broad", *([] if quick else ["broad-100", "broad-40"]), *sims, "real", "real-attitude", "real-imus"]


def datasets(names, quick: bool = False, log=print) -> dict:
    """{name: DataSet} for ``names`` (see :func:`set_names`); a set whose data is missing is left out with
    a line on ``log``. ``quick``: one seed and 30 s per simulated recording."""
    out = {}
    broad = None
    for name in names:
        if name.startswith("broad"):
            if broad is None:
                broad = list(broad_cases())
            if not broad:
                log(f"{name}: skipped, {BROAD_DIR} not found")
                continue
            rate = None if name == "broad" else float(name.split("-")[1])
            out[name] = DataSet(name, _broad_description(len(broad), rate),
                                broad if rate is None else resampled(broad, rate))
        elif name.startswith("sim-"):
            condition, rate = name[4:].rsplit("-", 1)
            if condition not in CONDITIONS:
                raise ValueError(f"unknown set {name!r} (conditions: {', '.join(CONDITIONS)})")
            out[name] = simulated(condition, float(rate), SEEDS[:1] if quick else SEEDS,
                                  SIM_DURATION / 2 if quick else SIM_DURATION)
        elif name == "real":
            out[name] = real_files(log)
        elif name == "real-attitude":
            out[name] = real_attitude(log)
        elif name == "real-imus":
            out[name] = real_imus(log)
        else:
            raise ValueError(f"unknown set {name!r} (choose from {', '.join(set_names())})")
    return out


@lru_cache(maxsize=None)
def dataset(name: str, quick: bool = False) -> DataSet:
    """The set called ``name``, built once per process (for tuning loops); KeyError when its data is missing."""
    return datasets([name], quick, log=lambda line: None)[name]


def score(algorithm: str, set_name: str, quick: bool = False, **params) -> dict:
    """Mean {total, heading, inclination} RMSE (deg) of imutool ``algorithm`` with ``params`` on a set —
    in-sample for whatever is chosen by it: report a chosen value by :func:`cross_validate`."""
    return evaluate(ours(algorithm, **params), dataset(set_name, quick)).mean


@lru_cache(maxsize=None)
def broad_cases() -> list:
    """The shared BROAD trials as cases (raw, uncalibrated: as the benchmark prescribes; movement mask)."""
    from imutool.broad import load_trial

    cases = []
    for path in sorted(BROAD_DIR.glob("*.hdf5")):
        rec, truth, move = load_trial(path)
        cases.append(Case(path.stem, rec, truth.quat, move))
    return cases


def resampled(cases, rate) -> list:
    """The cases resampled to ``rate`` Hz (:mod:`imutool.resample`; mask: nearest original sample)."""
    from imutool.resample import resample, slerp

    out = []
    for case in cases:
        rec = resample(case.recording, rate)
        time = case.recording.time
        nearest = np.clip(np.round((rec.time - time[0]) * case.recording.rate).astype(int), 0, len(time) - 1)
        out.append(Case(case.name, rec, slerp(time, case.truth, rec.time), case.mask[nearest]))
    return out


def _broad_description(count, rate) -> str:
    base = f"{count} BROAD trials (Laidig et al. 2021), 285.7 Hz, optical truth, movement samples"
    return base if rate is None else f"{base}, resampled to {rate:g} Hz (imutool.resample)"


def simulated(condition: str, rate: float, seeds=SEEDS, duration: float = SIM_DURATION) -> DataSet:
    """``imutool simulate`` of every scenario in :data:`SCENARIOS` for ``seeds``, default MEMS sensor errors,
    the condition's presets, and the true calibration of the condition's sections applied."""
    from imutool.calibration.model import Calibration
    from imutool.simulate import SensorErrors, simulate

    presets, sections = CONDITIONS[condition]
    seeds, cases = list(seeds), []
    for seed, scenario in itertools.product(seeds, SCENARIOS):   # seed first: any prefix has every scenario
        errors = SensorErrors()
        for preset in presets:
            errors = errors.with_preset(preset, seed)
        sim = simulate(scenario, duration=duration, rate=rate, seed=seed, errors=errors, frame="enu")
        calibration = Calibration(**{name: getattr(sim.calibration, name) for name in sections})
        cases.append(Case(f"{scenario} seed {seed}", calibration.apply(sim.recording), sim.truth.quat))
    calibrated = ", ".join(sections)
    span = (f"{seeds[0]}–{seeds[-1]}" if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[-1] + 1))
            else ", ".join(map(str, seeds)))
    text = (f"imutool simulate {'/'.join(SCENARIOS)}, {rate:g} Hz, {duration:g} s, seeds {span}; "
            f"{condition}{' (' + ' + '.join(presets) + ')' if presets else ''}; true calibration applied: {calibrated}")
    return DataSet(f"sim-{condition}-{rate:g}", text, cases)


def real_files(log=print) -> DataSet:
    """The recordings in ``../shared/realdata`` that :func:`imutool.load` reads (with a gyroscope and an
    accelerometer); every other file is skipped with its reason on ``log``. No truth."""
    import imutool

    cases = []
    if not REAL_DIR.is_dir():
        log(f"real: skipped, {REAL_DIR} not found")
    for path in _real_candidates():
        name = str(path.relative_to(REAL_DIR))
        try:
            rec = imutool.load(str(path))
        except Exception as exc:   # every reader's failure is a reason to skip, printed
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            log(f"real: {name} skipped: {reason if len(reason) < 150 else reason[:147] + '...'}")
            continue
        if len(rec) < 100:
            log(f"real: {name} skipped: {len(rec)} IMU samples")
            continue
        cases.append(Case(name, rec))
    return DataSet("real", f"{REAL_DIR}: files imutool.load reads, no truth (agreement with vqf offline)", cases)


def real_attitude(log=print) -> DataSet:
    """The PX4 logs (``.ulg``) in ``../shared/realdata`` with the vehicle's own attitude: one case per log
    against EKF2's ``vehicle_attitude`` (an estimate with GPS, declination and its own calibration: its
    heading is true north, ours magnetic), and one against ``vehicle_attitude_groundtruth`` where a SITL log
    has it. Both are body (FRD) → NED, slerped at the IMU times (ENU here)."""
    import imutool

    cases = []
    for path in sorted(REAL_DIR.rglob("*.ulg")) if REAL_DIR.is_dir() else []:
        name = str(path.relative_to(REAL_DIR))
        try:
            rec = imutool.load(str(path))
            attitudes = _ulog_attitudes(path, rec.time)
        except Exception as exc:
            log(f"real-attitude: {name} skipped: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
            continue
        for topic, quat in attitudes.items():
            cases.append(Case(f"{name} vs {topic}", rec, reference=quat))
    return DataSet("real-attitude", f"{REAL_DIR}: PX4 logs against the vehicle's own attitude (agreement, not "
                                    "accuracy; a SITL log's groundtruth is truth)", cases,
                   "the topic named in the file column (PX4 EKF2's estimate, or SITL groundtruth)")


def _ulog_attitudes(path, time) -> dict:
    """{topic: (N, 4) body→ENU at ``time`` (s since boot)} of the log's attitude topics (pyulog)."""
    import pyulog

    from imutool.rotations import change_frame

    log = pyulog.ULog(str(path), ["vehicle_attitude", "vehicle_attitude_groundtruth"])
    out = {}
    for data in log.data_list:
        stamps = data.data.get("timestamp_sample", data.data["timestamp"])
        if not stamps.any():   # SITL groundtruth logs timestamp_sample as 0
            stamps = data.data["timestamp"]
        quat = np.column_stack([data.data[f"q[{i}]"] for i in range(4)]).astype(float)
        out[data.name] = _at(stamps * 1e-6, change_frame(quat, "ned", "enu"), time)
    return out


def real_imus(log=print) -> DataSet:
    """The files in ``../shared/realdata`` with several IMUs (:func:`imutool.rig.load_rig`: bag topics, PX4
    instances, DataFlash IMU/IMU2, CSV column groups): a case per further IMU, its reference the first IMU
    (the same estimator, at this IMU's times)."""
    from imutool.rig import load_rig

    cases = []
    for path in _real_candidates():
        name = str(path.relative_to(REAL_DIR))
        try:
            rig = load_rig(str(path))
        except Exception:   # not readable: the real set says why
            continue
        if len(rig) < 2:
            continue
        imus = {sensor: rig[sensor] for sensor in rig if len(rig[sensor]) >= 100}
        for sensor in (sensor for sensor in rig if sensor not in imus):
            log(f"real-imus: {name} {sensor} skipped: {len(rig[sensor])} samples")
        first, *others = imus or [None]
        cases += [Case(f"{name} {sensor} vs {first}", imus[sensor], reference=imus[first]) for sensor in others]
    if not cases:
        log("real-imus: no file with several IMUs of 100 samples or more")
    return DataSet("real-imus", f"{REAL_DIR}: several IMUs on one vehicle, each fused alone, against the first "
                                "(agreement between IMUs)", cases, "the same algorithm's estimate from the first IMU")


def _real_candidates() -> list:
    """Every file under REAL_DIR, except that a directory with a ``metadata.yaml`` (a ROS 2 bag) is one."""
    if not REAL_DIR.is_dir():
        return []
    bags = {p.parent for p in REAL_DIR.rglob("metadata.yaml")}
    files = [p for p in REAL_DIR.rglob("*") if p.is_file() and p.name != "README.md"
             and (p.suffix == ".mcap" or not any(bag in p.parents for bag in bags))]
    return sorted([*files, *bags])


# ------------------------------------------------------------------ estimators


def ours(name: str, **params) -> Callable:
    """imutool algorithm ``name`` with ``params`` as an estimator (ENU); NaN rows for a recording without a
    magnetometer when the algorithm needs one (``ecompass`` on a 6-axis log of the real set)."""
    from imutool.fusion import fuse, registry
    needs_mag = registry.algorithms()[name].needs_mag

    def estimate(rec):
        if needs_mag and not rec.has_mag:
            return np.full((len(rec), 4), np.nan)
        return fuse(rec, name, frame="enu", **params).quat
    return estimate


def vqf_online(rec) -> np.ndarray:
    """The vqf package (C++), default parameters, 9D when there is a magnetometer."""
    import vqf
    gyr, acc, mag = _arrays(rec)
    out = vqf.VQF(1 / rec.rate).updateBatch(gyr, acc, mag) if mag is not None else \
        vqf.VQF(1 / rec.rate).updateBatch(gyr, acc)
    return out["quat9D" if mag is not None else "quat6D"]


def vqf_offline(rec) -> np.ndarray:
    """The vqf package's offline (acausal) VQF, default parameters."""
    import vqf
    gyr, acc, mag = _arrays(rec)
    return vqf.offlineVQF(gyr, acc, mag, 1 / rec.rate)["quat9D" if mag is not None else "quat6D"]


def imufusion_ahrs(rec) -> np.ndarray:
    """x-io's imufusion (C, called per sample), default settings, ENU."""
    import imufusion
    ahrs = imufusion.Ahrs()
    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_ENU  # the constructor keyword is ignored in 1.3.3
    ahrs.set_settings(settings)
    ahrs.set_sample_period(1 / rec.rate)
    gyr, acc, mag = _arrays(rec)
    gyr, acc = np.degrees(gyr), acc / 9.80665
    out = np.empty((len(gyr), 4))
    for k in range(len(gyr)):
        if mag is None:
            ahrs.update_no_magnetometer(gyr[k], acc[k])
        else:
            ahrs.update(gyr[k], acc[k], mag[k])
        out[k] = ahrs.get_quaternion()
    return out


def ahrs_madgwick(rec) -> np.ndarray:
    """The pure-Python ahrs package's Madgwick (β = 0.1, its default), started from TRIAD."""
    from ahrs.filters import Madgwick

    from imutool import rotations
    from imutool.fusion import triad
    gyr, acc, mag = _arrays(rec)
    peer = Madgwick(gain=0.1, Dt=1 / rec.rate)
    q = [rotations.change_frame(triad(acc[0], mag[0])[0], "ned", "nwu") if mag is not None else [1.0, 0, 0, 0]]
    for k in range(1, len(gyr)):
        q.append(peer.updateMARG(q[-1], gyr[k], acc[k], mag[k]) if mag is not None else
                 peer.updateIMU(q[-1], gyr[k], acc[k]))
    return rotations.change_frame(np.array(q), "nwu", "enu")


def ahrs_mahony(rec) -> np.ndarray:
    """The pure-Python ahrs package's Mahony (Kp = 0.74, Ki = 0.0012 as imutool's), started from TRIAD."""
    from ahrs.filters import Mahony

    from imutool.fusion import triad
    gyr, acc, mag = _arrays(rec)
    peer = Mahony(k_P=0.74, k_I=0.0012, Dt=1 / rec.rate)
    q = [triad(acc[0], mag[0], frame="enu")[0] if mag is not None else [1.0, 0, 0, 0]]
    for k in range(1, len(gyr)):
        q.append(peer.updateMARG(q[-1], gyr[k], acc[k], mag[k]) if mag is not None else
                 peer.updateIMU(q[-1], gyr[k], acc[k]))
    return np.array(q)


def _arrays(rec):
    """C-contiguous float64 gyr, acc and the magnetometer held at the IMU times (None: none)."""
    mag = None
    if rec.has_mag:
        mag = rec.mag_held()
        bad = ~np.isfinite(mag).all(axis=1)
        if bad.all():
            mag = None
        elif bad.any():   # the peers take no NaN: hold the last good sample (the first good one before it)
            good = np.flatnonzero(~bad)
            mag = mag[good[np.clip(np.searchsorted(good, np.arange(len(mag)), side="right") - 1, 0, None)]]
    as_c = np.ascontiguousarray
    return as_c(rec.gyr, float), as_c(rec.acc, float), (as_c(mag, float) if mag is not None else None)


# ------------------------------------------------------------------ evaluation


def evaluate(estimate: Callable, dataset: DataSet, limit: int | None = None, reference: Callable = None) -> Result:
    """Per-case RMSEs of ``estimate`` on ``dataset`` (its first ``limit`` cases). Without truth, against
    ``reference``'s estimate (default: the vqf package offline): agreement, not accuracy."""
    cases = dataset.cases[:limit]
    errors = {kind: [] for kind in KINDS}
    for case in cases:
        quat = np.asarray(estimate(case.recording), float)
        if case.truth is not None:
            truth = case.truth
        elif isinstance(case.reference, np.ndarray):
            truth = case.reference
        elif case.reference is not None:   # another IMU on the same body, the same estimator
            truth = _at(case.reference.time, np.asarray(estimate(case.reference), float), case.recording.time)
        else:
            truth = np.asarray((reference or vqf_offline)(case.recording))
        for kind, value in metrics.rmse_deg(quat, truth, case.mask).items():
            errors[kind].append(value)
    return Result([case.name for case in cases], {kind: np.array(values) for kind, values in errors.items()})


def _at(time, quat, at) -> np.ndarray:
    """Quaternions ``quat`` at ``time`` slerped at the times ``at`` (NaN outside ``time``)."""
    from imutool.resample import slerp

    out = slerp(time, quat, at)
    out[(at < time[0]) | (at > time[-1])] = np.nan
    return out


def evaluate_chosen(make: Callable, name: str, chosen: list, dataset: DataSet) -> Result:
    """Case i scored with setting ``chosen[i]`` (e.g. the leave-one-out choices made on the same cases at
    another rate: resampled BROAD inherits BROAD's choices, so no trial is scored with its own choice)."""
    parts = [evaluate(make(name, **setting), DataSet(dataset.name, "", [case]))
             for setting, case in zip(chosen, dataset.cases)]
    return Result([case.name for case in dataset.cases],
                  {kind: np.concatenate([p.errors[kind] for p in parts]) for kind in KINDS})


def loto(scores: np.ndarray) -> dict:
    """Leave-one-out choice from a score matrix (settings × cases, lower is better).

    For each case i the setting with the lowest mean over the other cases is chosen and scored on case i.
    Returns {"cv": mean of those held-out scores, "in_sample": lowest mean over all cases,
    "best": index of that setting, "chosen": (cases,) index chosen for each held-out case}.
    """
    scores = np.asarray(scores, float)
    settings, count = scores.shape
    if count < 2:
        raise ValueError("leave-one-out needs at least two cases")
    others = (scores.sum(axis=1, keepdims=True) - scores) / (count - 1)   # [g, i]: mean without case i
    chosen = np.argmin(others, axis=0)
    means = scores.mean(axis=1)
    return {"cv": float(scores[chosen, np.arange(count)].mean()), "in_sample": float(means.min()),
            "best": int(np.argmin(means)), "chosen": chosen}


def grid_settings(grid: dict) -> list:
    """Every combination of a parameter grid {name: [values]} as a list of {name: value}."""
    names = list(grid)
    return [dict(zip(names, values)) for values in itertools.product(*(grid[n] for n in names))]


def cross_validate(make: Callable, name: str, grid: dict, dataset: DataSet) -> dict:
    """Leave-one-case-out cross-validation of estimator ``make(name, **setting)`` over ``grid``.

    The setting is chosen by the mean total RMSE of the other cases; heading and inclination are those of
    the chosen setting on the held-out case. Returns {"cv": {kind: mean}, "in_sample": {kind: mean of the
    best setting over all cases}, "best": setting, "chosen": [setting per case], "per_case": {kind: (n,)}}.
    """
    settings = grid_settings(grid)
    results = [evaluate(make(name, **setting), dataset) for setting in settings]
    scores = {kind: np.array([r.errors[kind] for r in results]) for kind in KINDS}
    choice = loto(scores["total"])
    columns = np.arange(scores["total"].shape[1])
    per_case = {kind: scores[kind][choice["chosen"], columns] for kind in KINDS}
    return {"cv": {kind: float(v.mean()) for kind, v in per_case.items()},
            "in_sample": {kind: float(scores[kind][choice["best"]].mean()) for kind in KINDS},
            "best": settings[choice["best"]], "chosen": [settings[i] for i in choice["chosen"]],
            "per_case": per_case}
