"""Absolute orientation from accelerometer + magnetometer (TRIAD / e-compass); initialises every filter.

down = -acc/|acc| (acc is specific force: at rest it points up), east = down × mag, north = east × down.
The rows of the sensor-frame (north, east, down) triad form the DCM sensor→NED.
"""

from __future__ import annotations

import numpy as np

from imutool import rotations


def triad(acc, mag=None, frame: str = "ned") -> np.ndarray:
    """(N, 4) body→earth [w, x, y, z] from acc (N, 3) m/s² and mag (N, 3) any unit (sensor frame).

    Without ``mag`` the heading is arbitrary (chosen so that yaw = 0). Rows with a zero or NaN vector give NaN.
    """
    acc = np.atleast_2d(np.asarray(acc, float))
    down = -acc / np.linalg.norm(acc, axis=1, keepdims=True)
    if mag is None:
        # any horizontal reference: the sensor x axis projected on the horizontal plane (x fallback: y)
        ref = np.where(np.abs(down[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        north = ref - np.sum(ref * down, axis=1, keepdims=True) * down
        north /= np.linalg.norm(north, axis=1, keepdims=True)
        east = np.cross(down, north)
    else:
        mag = np.atleast_2d(np.asarray(mag, float))
        east = np.cross(down, mag)
        east /= np.linalg.norm(east, axis=1, keepdims=True)
        north = np.cross(east, down)
    dcm = np.stack([north, east, down], axis=1)  # rows: earth axes in sensor coordinates = R_sensor→earth
    quat = np.full((len(acc), 4), np.nan)
    ok = np.all(np.isfinite(dcm), axis=(1, 2))
    if ok.any():
        from scipy.spatial.transform import Rotation
        quat[ok] = rotations.from_scipy(Rotation.from_matrix(dcm[ok]))
    return rotations.change_frame(quat, "ned", frame) if frame != "ned" else quat


STANDARD_GRAVITY = 9.80665  # m/s²


def ecompass(acc, mag, min_g: float = 0.9, max_g: float = 1.1, frame: str = "ned") -> np.ndarray:
    """(N, 4) body→earth [w, x, y, z] from acc (N, 3) m/s² and mag (N, 3) any unit, sample by sample.

    Same construction as :func:`triad` (compiled). A sample whose |acc| is outside [min_g, max_g] g, or with
    a NaN/zero vector, is not trusted: the last good orientation is held (NaN before the first good one).
    """
    from imutool.fusion import _kernels, arrays

    acc = arrays.shaped("acc", acc)
    mag = arrays.shaped("mag", mag, len(acc))
    out = np.empty((len(acc), 4))
    bad = _kernels.ecompass(acc, mag, out, min_g * STANDARD_GRAVITY, max_g * STANDARD_GRAVITY)
    if bad:
        raise arrays.bad_value(*bad, None)
    return arrays.positive_w(arrays.to_frame(out, "ned", frame, in_place=True))


def _run(recording, params) -> np.ndarray:
    if not params["min_g"] < params["max_g"]:
        from imutool.errors import ImutoolError
        raise ImutoolError(f"ecompass: min_g ({params['min_g']}) must be below max_g ({params['max_g']})")
    from imutool.fusion import arrays
    return ecompass(recording.acc, arrays.held_mag(recording), params["min_g"], params["max_g"])


def _algorithm():
    from imutool.fusion.base import Algorithm, Param
    return Algorithm(
        name="ecompass",
        doc="Accelerometer + magnetometer only (TRIAD per sample); holds the last good sample.",
        run=_run,
        frame="ned",
        needs_mag=True,
        params={
            "min_g": Param(0.9, "lowest trusted |acc|, in g", 0.0, 10.0),
            "max_g": Param(1.1, "highest trusted |acc|, in g", 0.0, 10.0),
        },
    )


ALGORITHM = _algorithm()
