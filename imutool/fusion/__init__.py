"""Orientation fusion: ``fuse(recording)`` → Orientation, and the batch filters on bare arrays.

    from imutool.fusion import fuse, madgwick
    ori = fuse(rec, algorithm="madgwick", frame="enu", beta=0.05)
    quat = madgwick(gyr, acc, mag, dt=0.01, beta=0.1)        # (N, 4) [w, x, y, z], NED by default
"""

from __future__ import annotations

import os

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.fusion import arrays, registry
from imutool.fusion.ecompass import ecompass, triad
from imutool.fusion.madgwick import madgwick
from imutool.fusion.mahony import mahony
from imutool.fusion.registry import algorithms
from imutool.orientation import Orientation
from imutool.recording import Recording

__all__ = ["fuse", "algorithms", "madgwick", "mahony", "ecompass", "triad", "RESTART_GAP"]

#: seconds without a sample after which the filter restarts from the accelerometer (+ magnetometer), or
#: 10 sample periods for slow recordings; not called max_gap: an algorithm may have a parameter of that name
RESTART_GAP = 0.5


def fuse(recording: Recording, algorithm: str | None = None, frame: str = "ned", calibration=None,
         mag: bool | None = None, restart_gap: float | None = None, **params) -> Orientation:
    """Orientation (body→earth in ``frame``, "ned" or "enu") of every IMU sample of ``recording``.

    ``algorithm``: a registry name (None → the most accurate on BROAD, ``registry.default()``);
    ``params``: its parameters (``imutool fuse --list``).
    ``calibration``: a Calibration or a YAML path, applied first (``recording`` itself is not modified).
    ``mag``: None uses the magnetometer when the recording has one; True requires it; False runs 6D.
    A gap longer than ``restart_gap`` s (None: 0.5 s or 10 sample periods, the longer) re-initialises the
    filter; the restart times are in ``meta["restarts"]``.
    NaN samples: NaN gyro holds the orientation, NaN acc/mag skips that correction; rows before the first
    usable accelerometer sample are NaN (``meta["unknown"]`` counts them).
    """
    algo = registry.get(algorithm)
    values = algo.resolve(params)
    frame = frame.lower()
    if frame not in rotations.FRAMES:
        raise ImutoolError(f"unknown earth frame {frame!r} (choose from ned, enu)")
    if restart_gap is not None and not restart_gap > 0:
        raise ImutoolError(f"restart_gap must be positive seconds, got {restart_gap!r}")
    if len(recording) == 0:
        raise ImutoolError("recording has no IMU samples")
    if calibration is not None:
        if isinstance(calibration, (str, os.PathLike)):
            from imutool.calibration.model import load_calibration
            calibration = load_calibration(calibration)
        recording = calibration.apply(recording)
    recording = _choose_mag(recording, algo, mag)
    dt = arrays.timesteps(recording.time)
    gaps = np.flatnonzero(dt[1:] > (RESTART_GAP if restart_gap is None else restart_gap)) + 1
    if restart_gap is None:   # >= RESTART_GAP: its gaps are among those found; dt is ours to partition
        steps = dt[gaps]
        restart_gap = max(RESTART_GAP, 10 * _median_in_place(dt))
        gaps = gaps[steps > restart_gap]
    starts = np.concatenate([[0], gaps, [len(recording)]])
    if len(starts) == 2:
        quat = algo.run(recording, values)
    else:
        quat = np.empty((len(recording), 4))
        for a, b in zip(starts[:-1], starts[1:]):
            t1 = recording.time[b] if b < len(recording) else None
            quat[a:b] = algo.run(recording.slice(recording.time[a], t1), values)
    quat = _to_frame(quat, algo.frame, frame)
    meta = {
        "algorithm": algo.name, "params": values, "frame": frame, "mag": recording.has_mag,
        "restarts": recording.time[starts[1:-1]].tolist(), "restart_gap": restart_gap,
        "nan_gyr": arrays.nan_rows(recording.gyr),
        "nan_acc": arrays.nan_rows(recording.acc),
        "unknown": arrays.nan_rows(quat),
        "source": dict(recording.meta),
    }
    return Orientation(recording.time, quat, frame, meta)


def _to_frame(quat: np.ndarray, native: str, frame: str) -> np.ndarray:
    """``arrays.to_frame``, in place when ``quat`` is a filter's own fresh array (one (N, 4) array less to
    allocate: fresh memory is a good part of the run time of a 1 M-sample fuse)."""
    own = quat.dtype == np.float64 and quat.flags.c_contiguous and quat.flags.writeable and quat.flags.owndata
    if native == frame or not own or quat.ndim != 2 or quat.shape[1] != 4:
        return arrays.to_frame(quat, native, frame)
    from imutool.fusion import _kernels
    _kernels.left_multiply(rotations.change_frame([1.0, 0.0, 0.0, 0.0], native, frame), quat, quat)
    return quat


def _median_in_place(values: np.ndarray) -> float:
    """np.median of NaN-free ``values``, which are reordered (no copy; and no np.median, whose NaN check
    imports numpy.ma: 11 ms of start-up)."""
    k = len(values) // 2
    values.partition((k - 1, k) if len(values) % 2 == 0 else k)
    return float((values[k - 1] + values[k]) / 2) if len(values) % 2 == 0 else float(values[k])


def _choose_mag(recording: Recording, algo, mag) -> Recording:
    if mag is False:
        if algo.needs_mag:
            raise ImutoolError(f"{algo.name} needs a magnetometer; it cannot run without (drop --no-mag)")
        if recording.mag is None:
            return recording
        return Recording(recording.time, recording.acc, recording.gyr, None, None, recording.temperature,
                         recording.meta)
    if not recording.has_mag and (mag or algo.needs_mag):
        raise ImutoolError(f"{algo.name}: the recording has no magnetometer samples, so it cannot run 9D "
                           f"(use --no-mag or mag=False for 6D)")
    return recording
