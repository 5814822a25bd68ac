"""VQF (Laidig & Seel 2023) through the ``vqf`` package's compiled batch API.

VQF's native earth frame is ENU; units rad/s, m/s², any magnetometer unit. It needs one constant sampling
time: the median step of the recording is used (fuse() re-initialises at gaps). VQF skips zero acc/mag
vectors, so NaN acc/mag rows are passed as zeros (no correction); a NaN gyro row is passed as zero rate.
"""

from __future__ import annotations

import numpy as np

from imutool.errors import ImutoolError
from imutool.fusion import arrays
from imutool.fusion.base import Algorithm, Param

NATIVE = "enu"


def vqf(gyr, acc, mag=None, dt: float = 0.01, frame: str = "ned", offline: bool = False, **params) -> np.ndarray:
    """(N, 4) body→earth [w, x, y, z] in earth ``frame``; ``dt`` the constant sampling time in s.

    mag None → 6D. ``params`` are VQF parameters by their vqf names (tauAcc, tauMag, ...).
    ``offline`` uses the acausal offlineVQF (future samples inform each estimate).
    """
    import vqf as _vqf

    gyr = _zeros_for_nan(arrays.vectors("gyr", gyr))
    acc = _zeros_for_nan(arrays.vectors("acc", acc, len(gyr)))
    mag = None if mag is None else _zeros_for_nan(arrays.vectors("mag", mag, len(gyr)))
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ImutoolError(f"vqf: dt must be a positive number of seconds, got {dt!r}")
    if len(gyr) == 0:
        return np.empty((0, 4))
    if offline:
        result = _vqf.offlineVQF(gyr, acc, mag, dt, params or None)
    else:
        result = _vqf.VQF(dt, **params).updateBatch(gyr, acc, mag)
    quat = np.ascontiguousarray(result["quat9D" if mag is not None else "quat6D"])
    return arrays.positive_w(arrays.to_frame(quat, NATIVE, frame))


def _zeros_for_nan(values: np.ndarray) -> np.ndarray:
    bad = np.isnan(values).any(axis=1)
    if bad.any():
        values = values.copy()
        values[bad] = 0.0
    return values


#: samples per updateBatch call when a recording is fused block by block (``blocks``)
BLOCK = 1 << 16


def run(recording, params) -> np.ndarray:
    dt, mag, options = _inputs(recording, params)
    return vqf(recording.gyr, recording.acc, mag, dt, NATIVE, params["offline"], **options)


def blocks(recording, params, out: np.ndarray):
    """Algorithm.blocks: ``run``'s (N, 4) ENU quaternions into ``out``, BLOCK samples per updateBatch call
    of one VQF object (which keeps its state between calls), yielding the rows done; the acausal offline
    VQF needs the whole recording at once."""
    if params["offline"]:
        out[:] = run(recording, params)
        yield len(out)
        return
    import vqf as _vqf

    dt, mag, options = _inputs(recording, params)
    gyr = _zeros_for_nan(arrays.vectors("gyr", recording.gyr))
    acc = _zeros_for_nan(arrays.vectors("acc", recording.acc))
    mag = None if mag is None else _zeros_for_nan(arrays.vectors("mag", mag))
    filter_ = _vqf.VQF(dt, **options)
    for a in range(0, len(gyr), BLOCK):
        b = min(a + BLOCK, len(gyr))
        result = filter_.updateBatch(gyr[a:b], acc[a:b], None if mag is None else mag[a:b])
        out[a:b] = result["quat9D" if mag is not None else "quat6D"]
        arrays.positive_w(out[a:b])
        yield b


def _inputs(recording, params) -> tuple:
    """(constant dt s, held magnetometer or None, vqf options) of a Recording."""
    dt = float(np.median(arrays.timesteps(recording.time)))
    options = {"tauAcc": params["tau_acc"], "tauMag": params["tau_mag"],
               "motionBiasEstEnabled": params["motion_bias"], "restBiasEstEnabled": params["rest_bias"],
               "magDistRejectionEnabled": params["mag_rejection"]}
    return dt, arrays.held_mag(recording), options


ALGORITHM = Algorithm(
    name="vqf",
    doc="VQF (Laidig & Seel 2023): bias estimation and magnetic disturbance rejection (vqf package).",
    run=run,
    blocks=blocks,
    frame=NATIVE,
    params={
        "tau_acc": Param(3.0, "accelerometer low-pass time constant, s", 0.0, 1000.0),
        "tau_mag": Param(9.0, "magnetometer time constant, s", 0.0, 1000.0),
        "motion_bias": Param(True, "estimate gyro bias during motion"),
        "rest_bias": Param(True, "estimate gyro bias at rest"),
        "mag_rejection": Param(True, "reject magnetic disturbances"),
        "offline": Param(False, "acausal offline VQF (uses future samples)"),
    },
)
