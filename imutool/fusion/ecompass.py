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
