"""The virtual IMU: several IMUs of one body (a :class:`~imutool.rig.Rig`) fused into one better IMU.

    from imutool.multi import virtual_imu
    rec = virtual_imu(rig, calibration="rig.yaml")      # a Recording in the reference sensor's frame
    rec.meta["virtual_imu"]                               # extrinsics, noise, weights, dropped intervals

Steps: each sensor's own calibration; its time offset (cross-correlation of |ω|) and rotation to the
reference (Wahba on the gyroscope vectors), unless the calibration's ``extrinsics`` give them; its samples
interpolated to the reference's timestamps and turned into the reference frame; each sensor's white
noise (the calibration's ``noise`` section, else measured against the others); a χ² vote that drops a
sensor while it disagrees with the others (three or more sensors); the noise-weighted mean, whose own
white noise is ``meta["virtual_imu"]["noise"]`` (a calibration's noise section: ``imutool.fuse`` gives it
to filters with a noise model, such as mekf's gyr_noise).

Calibration YAML for a rig: the top-level sections are the reference sensor's (a single IMU's file);
``sensors: {NAME: {accelerometer: …, gyroscope: …, noise: …}}`` those of the others; ``extrinsics:
{NAME: {rotation: 3×3 | quaternion: [w, x, y, z], time_offset: s}}`` with v_ref = rotation · v_sensor and a
sample stamped t taken at reference time t + time_offset.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from imutool.errors import ImutoolError
from imutool.multi import _virtual, align, vote

__all__ = ["virtual_imu", "RigCalibration", "load_rig_calibration", "FAULT_WINDOW"]

#: differences the vote ignores, gyroscope rad/s and accelerometer m/s² (a tenth of a 16-bit count at
#: ±2000 °/s and ±16 g)
RESOLUTION = (1e-4, 5e-4)
#: seconds of samples the χ² vote averages
FAULT_WINDOW = 0.1
#: a rotation estimated less precisely than this (1 σ, °) is not used: the motion does not show it
MAX_ROTATION_SIGMA = 1.0
#: … or explains less than this fraction of the reference's rate variance
MIN_EXPLAINED = 0.9
#: |ω| correlation and explained fraction of the rotation above which the whole overlap's estimate stands
WELL_ALIGNED = (0.95, 0.99)
#: s of data per segment the extrinsics are estimated on
SEGMENT = 5.0


@dataclass
class RigCalibration:
    """Per sensor: ``sensors`` name → Calibration (None key: the reference's, the top-level sections) and
    ``extrinsics`` name → (rotation 3×3 sensor → reference, time offset s)."""
    sensors: dict = field(default_factory=dict)
    extrinsics: dict = field(default_factory=dict)

    def of(self, name: str, is_reference: bool):
        return self.sensors.get(name, self.sensors.get(None) if is_reference else None)


def load_rig_calibration(source) -> RigCalibration:
    """A rig calibration from a YAML path (or a parsed document); errors name the file and the field."""
    import yaml

    from imutool.calibration.model import FORMAT, SECTIONS, from_dict, load_calibration

    if isinstance(source, RigCalibration):
        return source
    if not isinstance(source, (str, os.PathLike)):
        return RigCalibration({None: source})             # a Calibration: the reference's
    path = os.fspath(source)
    load_calibration(path) if _has_sections(path) else None   # validates the top level, clear errors
    with open(path, encoding="utf-8") as stream:
        doc = yaml.safe_load(stream)
    cal = RigCalibration()
    if any(name in doc for name in SECTIONS):
        cal.sensors[None] = from_dict(doc, path)
    for name, sections in (doc.get("sensors") or {}).items():
        if not isinstance(sections, dict):
            raise ImutoolError(f"{path}: sensors.{name} must be a mapping")
        cal.sensors[str(name)] = from_dict({"format": FORMAT, "version": doc.get("version", 1), **sections},
                                           f"{path}: sensors.{name}")
    for name, sec in (doc.get("extrinsics") or {}).items():
        cal.extrinsics[str(name)] = _extrinsic(sec, f"{path}: extrinsics.{name}")
    if not cal.sensors and not cal.extrinsics:
        raise ImutoolError(f"{path}: no calibration section, sensors or extrinsics")
    return cal


def _has_sections(path) -> bool:
    import yaml

    from imutool.calibration.model import SECTIONS
    try:
        with open(path, encoding="utf-8") as stream:
            doc = yaml.safe_load(stream)
    except FileNotFoundError:
        raise ImutoolError(f"{path}: no such calibration file") from None
    except (yaml.YAMLError, UnicodeDecodeError):
        return True          # load_calibration says what is wrong
    if not isinstance(doc, dict):
        return True
    return any(name in doc for name in SECTIONS)


def _extrinsic(sec, where) -> tuple[np.ndarray, float]:
    from scipy.spatial.transform import Rotation

    if not isinstance(sec, dict):
        raise ImutoolError(f"{where}: expected a mapping with rotation or quaternion, and time_offset")
    try:
        if "rotation" in sec:
            matrix = np.array(sec["rotation"], float)
            if matrix.shape != (3, 3) or not np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-6) or \
                    np.linalg.det(matrix) < 0:
                raise ImutoolError(f"{where}.rotation: not a 3×3 rotation matrix")
        elif "quaternion" in sec:
            w, x, y, z = np.array(sec["quaternion"], float)
            matrix = Rotation.from_quat([x, y, z, w]).as_matrix()
        else:
            matrix = np.eye(3)
        offset = float(sec.get("time_offset", 0.0))
    except (TypeError, ValueError):
        raise ImutoolError(f"{where}: rotation is 3×3 numbers, quaternion [w, x, y, z], time_offset s") from None
    if not (np.all(np.isfinite(matrix)) and np.isfinite(offset)):
        raise ImutoolError(f"{where}: not finite")
    return matrix, offset


def virtual_imu(rig, calibration=None, names=None):
    """The rig's sensors ``names`` (None/'all': every one; the first is the reference) as one
    :class:`~imutool.Recording` at the reference's timestamps and in its frame, with
    ``meta["virtual_imu"]``: per sensor the extrinsics (and whether estimated), noise, weight and the
    intervals [[start, end], …] s it was dropped."""
    from imutool.recording import Recording

    rig = rig.select(names)
    cal = load_rig_calibration(calibration) if calibration is not None else RigCalibration()
    sensors = {}
    for name, recording in rig.sensors.items():
        own = cal.of(name, name == rig.reference)
        sensors[name] = own.apply(recording) if own is not None else recording
    reference = sensors[rig.reference]
    time = reference.time
    info, gyr, acc = {}, np.empty((len(sensors), len(time), 3)), np.empty((len(sensors), len(time), 3))
    for k, (name, recording) in enumerate(sensors.items()):
        rotation, offset, how = _extrinsics(reference, recording, cal.extrinsics.get(name), name == rig.reference)
        info[name] = dict(how, rotation=rotation.tolist(), time_offset=offset)
        at = recording.time + offset
        _on(time, at, recording.gyr, rotation, gyr[k])
        _on(time, at, recording.acc, rotation, acc[k])
    rate = reference.rate
    window = max(1, int(round(FAULT_WINDOW * rate))) if len(time) > 1 else 1
    threshold = vote.gate(6)
    stat = vote.disagreement([gyr, acc], window, rate / window if len(time) > 1 else 1.0, threshold, RESOLUTION)
    drop = vote.per_sample(vote.dropped(stat, threshold), window, len(time))
    keep = ~drop
    found = {kind: _variances(kind, stack if keep.all() else np.where(keep[:, :, None], stack, np.nan), sensors,
                              cal, rig.reference, rate)
             for kind, stack in (("gyroscope", gyr), ("accelerometer", acc))}       # measured where kept
    variances = {kind: values for kind, (values, _) in found.items()}
    known = {kind: values for kind, (values, ok) in found.items() if ok}
    for k, name in enumerate(sensors):
        info[name].update(
            gyro_noise_density=float(np.sqrt(variances["gyroscope"][k] / rate)),
            acc_noise_density=float(np.sqrt(variances["accelerometer"][k] / rate)),
            gyro_weight=float((1 / variances["gyroscope"][k]) / (1 / variances["gyroscope"]).sum()),
            dropped=vote.intervals(time, drop[k]),
            disagrees=vote.intervals(time, vote.per_sample(stat[k, 1 - k] > threshold, window, len(time)))
            if len(sensors) == 2 else [])
    mag, mag_time = _magnetometer(sensors, info)
    meta = dict(reference.meta, virtual_imu={"reference": rig.reference, "sensors": info,
                                             "gate": threshold, "window_s": window / rate
                                             if len(time) > 1 else 0.0,
                                             "noise": _noise(known, rate)})
    return Recording(time, vote.weighted_mean(acc, variances["accelerometer"], keep),
                     vote.weighted_mean(gyr, variances["gyroscope"], keep), mag, mag_time, meta=meta)


def _extrinsics(reference, recording, given, is_reference) -> tuple[np.ndarray, float, dict]:
    """(rotation sensor → reference, time offset s, how they were found) of one sensor.

    Estimated on the whole overlap; when that does not fit well (:data:`WELL_ALIGNED`), on segments of
    :data:`SEGMENT` s: the time offset on the runs of segments whose |ω| correlate well, the rotation on
    those of them that it explains well, so that a sensor failing for part of the recording is aligned on
    the rest."""
    if is_reference:
        return np.eye(3), 0.0, {"source": "reference"}
    if given is not None:
        return given[0], given[1], {"source": "calibration"}
    offset, rotation, sigma, explained, peak = _estimate(reference, recording)
    if peak >= WELL_ALIGNED[0] and explained >= WELL_ALIGNED[1] and sigma <= MAX_ROTATION_SIGMA:
        return rotation, offset, {"source": "data", "correlation": peak, "rotation_sigma_deg": sigma,
                                  "rotation_explained": explained}    # the usual case: one pass
    start, stop = max(reference.time[0], recording.time[0]), min(reference.time[-1], recording.time[-1])
    count = max(1, int((stop - start) // SEGMENT))
    edges = np.linspace(start, stop, count + 1)
    parts = [(reference.slice(a, b), recording.slice(a, b)) for a, b in zip(edges[:-1], edges[1:])]
    _, peaks = align.time_offset(parts)
    good = [k for k, peak in enumerate(peaks) if peak >= align.MIN_PEAK]
    how = {"source": "data", "correlation": float(np.median(peaks)), "segments": f"{len(good)} of {count}"}
    if not good:
        how["note"] = f"|ω| correlates poorly ({how['correlation']:.2f}): no time offset estimated"
        good = list(range(count))
    # the offset again on runs of good segments joined (all of the overlap when every segment is good)
    runs = [(edges[run[0]], edges[run[-1] + 1]) for run in np.split(good, np.flatnonzero(np.diff(good) > 1) + 1)]
    offset, _ = align.time_offset([(reference.slice(a, b), recording.slice(a, b)) for a, b in runs])
    pairs = [(ref.gyr, _on(ref.time, own.time + offset, own.gyr)) for ref, own in (parts[k] for k in good)]
    fits = [align.relative_rotation(a, b) for a, b in pairs]
    chosen = [pair for pair, fit in zip(pairs, fits) if fit[2] >= MIN_EXPLAINED] or pairs
    rotation, sigma, explained = align.relative_rotation(np.concatenate([a for a, _ in chosen]),
                                                         np.concatenate([b for _, b in chosen]))
    how.update(rotation_sigma_deg=sigma, rotation_explained=explained)
    if not (sigma <= MAX_ROTATION_SIGMA and explained >= MIN_EXPLAINED):
        rotation = np.eye(3)
        how["note"] = (how.get("note", "") + "; " if "note" in how else "") + \
            f"the motion does not show the rotation (σ {sigma:.2g}°, explains {max(explained, 0):.0%}): " \
            f"identity assumed; give extrinsics"
    return rotation, offset, how


def _estimate(reference, recording):
    """(offset, rotation, σ °, explained fraction, |ω| correlation) on the whole overlap."""
    offset, peaks = align.time_offset([(reference, recording)])
    rotation, sigma, explained = align.relative_rotation(
        reference.gyr, _on(reference.time, recording.time + offset, recording.gyr))
    return offset, rotation, sigma, explained, peaks[0]


def _on(time, at, values, rotation=None, out=None) -> np.ndarray:
    """``values`` (M, 3) sampled at ``at`` interpolated (cubic Hermite per axis, C ``_virtual.resample``) to ``time`` and turned by
    ``rotation`` (v → R v; None: as they are), into ``out`` (N, 3) when given; NaN outside."""
    if rotation is None and out is None and len(at) == len(time) and np.array_equal(at, time):
        return values
    out = np.empty((len(time), 3)) if out is None else out
    _virtual.resample(np.ascontiguousarray(time, float), np.ascontiguousarray(at, float),
                      np.ascontiguousarray(values, float),
                      np.ascontiguousarray(np.eye(3) if rotation is None else rotation, float), out)
    return out


def _variances(kind, stack, sensors, cal, reference, rate) -> tuple[np.ndarray, bool]:
    """(per-sample white-noise variance of each sensor: its calibration's noise section, else measured
    against the others; whether every one is known — else the unknown ones are 1: equal weights)."""
    measured, tried, known = None, False, True
    out = []
    for k, name in enumerate(sensors):
        own = cal.of(name, name == reference)
        noise = getattr(getattr(own, "noise", None), kind, None) if own is not None else None
        if noise is not None:
            out.append(float(np.mean(np.asarray(noise["noise_density"]) ** 2)) * rate)
            continue
        if not tried:
            measured, tried = vote.noise_variances(stack), True
        known = known and measured is not None
        out.append(float(measured[k]) if measured is not None else 1.0)
    out = np.array(out)
    return np.maximum(out, max(1e-3 * out.max(), 1e-300)), known    # noiseless: a large, finite weight


def _noise(variances: dict, rate: float) -> dict:
    """The virtual IMU's white noise while every sensor is kept, as a calibration's ``noise`` section
    (noise_density per axis, unit/√Hz; None when not known): the weighted mean's variance is 1 / Σ 1/σᵢ².
    Filters with a noise model take it from there (``Algorithm.from_noise``)."""
    section = {kind: {"noise_density": [float(np.sqrt(1 / (1 / v).sum() / rate))] * 3}
               for kind, v in variances.items()}
    return dict(section, sample_rate=float(rate)) if section else None


def _magnetometer(sensors, info):
    """The first sensor's magnetometer that has one, turned into the reference frame, at reference times."""
    for name, recording in sensors.items():
        if recording.has_mag:
            rotation = np.array(info[name]["rotation"])
            info[name]["magnetometer"] = True
            mag_time = recording.mag_time + info[name]["time_offset"]
            keep = mag_time >= 0 if mag_time.min() < 0 <= recording.mag_time.min() else slice(None)
            return recording.mag[keep] @ rotation.T, mag_time[keep]
    return None, None
