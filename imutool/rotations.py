"""Quaternion, Euler and earth-frame helpers (on top of scipy.spatial.transform.Rotation).

Convention (DESIGN §2): Hamilton quaternions, scalar first [w, x, y, z], rotating sensor-frame
vectors into the earth frame: v_earth = q ⊗ v_sensor ⊗ q*. Euler angles are yaw-pitch-roll
(intrinsic Z-Y-X). Earth frames: "ned" (default), "enu", and "nwu" (used by some peer libraries).
"""

from __future__ import annotations

import numpy as np

# scipy is imported on first use: it takes ~0.25 s, and the quaternion products and frame changes below
# (all that `imutool fuse` needs) do not use it.

from imutool.errors import ImutoolError

_S = np.sqrt(0.5)
#: q_to ⊗ q_from-frame orientation: the rotation taking earth frame "from" coordinates to "to".
_FRAME_CHANGE = {
    ("ned", "enu"): np.array([0.0, _S, _S, 0.0]),   # x_e = y_n, y_e = x_n, z_e = -z_n
    ("enu", "ned"): np.array([0.0, _S, _S, 0.0]),   # its own inverse (180° about (1,1,0)/√2)
    ("nwu", "enu"): np.array([_S, 0.0, 0.0, _S]),   # +90° about z
    ("enu", "nwu"): np.array([_S, 0.0, 0.0, -_S]),
    ("nwu", "ned"): np.array([0.0, 1.0, 0.0, 0.0]),  # 180° about x (north stays)
    ("ned", "nwu"): np.array([0.0, 1.0, 0.0, 0.0]),
}
FRAMES = ("ned", "enu", "nwu")


def to_scipy(quat) -> "Rotation":
    """scipy Rotation from [w, x, y, z] quaternion(s)."""
    from scipy.spatial.transform import Rotation

    quat = np.asarray(quat, dtype=float)
    return Rotation.from_quat(quat[..., [1, 2, 3, 0]])


def from_scipy(rotation: "Rotation") -> np.ndarray:
    """[w, x, y, z] quaternion(s) of a scipy Rotation."""
    return np.ascontiguousarray(rotation.as_quat()[..., [3, 0, 1, 2]])


def multiply(p, q) -> np.ndarray:
    """Hamilton product p ⊗ q of [w, x, y, z] quaternions (broadcasting over leading axes)."""
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def conjugate(q) -> np.ndarray:
    """q* (the inverse of a unit quaternion)."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def rotate(q, v) -> np.ndarray:
    """q ⊗ v ⊗ q*: sensor-frame vector(s) v (…, 3) into the earth frame."""
    return to_scipy(q).apply(v)


def euler_deg(quat) -> np.ndarray:
    """(N, 3) [roll, pitch, yaw] in degrees (yaw-pitch-roll, intrinsic Z-Y-X) of [w, x, y, z] quaternions."""
    yaw_pitch_roll = to_scipy(quat).as_euler("ZYX", degrees=True)
    return yaw_pitch_roll[..., ::-1].copy()


def from_euler_deg(roll, pitch, yaw) -> np.ndarray:
    """[w, x, y, z] from roll, pitch, yaw in degrees (yaw-pitch-roll, intrinsic Z-Y-X)."""
    angles = np.stack(np.broadcast_arrays(yaw, pitch, roll), axis=-1)
    from scipy.spatial.transform import Rotation
    return from_scipy(Rotation.from_euler("ZYX", angles, degrees=True))


def change_frame(quat, source: str, target: str) -> np.ndarray:
    """Re-express body→earth quaternions from earth frame ``source`` in earth frame ``target``."""
    source, target = source.lower(), target.lower()
    for name in (source, target):
        if name not in FRAMES:
            raise ImutoolError(f"unknown earth frame {name!r} (choose from {', '.join(FRAMES)})")
    if source == target:
        return np.array(quat, dtype=float)
    return multiply(_FRAME_CHANGE[(source, target)], quat)


def normalize(quat) -> np.ndarray:
    """Unit quaternions with a non-negative scalar part."""
    quat = np.array(quat, dtype=float)
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return np.where(quat[..., :1] < 0, -quat, quat)
