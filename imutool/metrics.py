"""Orientation error metrics (the BROAD benchmark's definitions, Laidig et al. 2021).

Error quaternion q_e = q_est ⊗ q_true⁻¹ (both body→earth, same earth frame, z vertical):
total = 2·acos(|w|), heading = 2·atan(|z/w|), inclination = 2·acos(√(w²+z²)); degrees.
"""

from __future__ import annotations

import numpy as np

from imutool import rotations


def error_angles_deg(q_est, q_true) -> dict[str, np.ndarray]:
    """Per-sample total, heading and inclination error in degrees (NaN where either input is NaN)."""
    q_est = np.asarray(q_est, float)
    q_true = np.asarray(q_true, float)
    q_est = q_est / np.linalg.norm(q_est, axis=-1, keepdims=True)
    q_true = q_true / np.linalg.norm(q_true, axis=-1, keepdims=True)
    w, _, _, z = np.moveaxis(rotations.multiply(q_est, rotations.conjugate(q_true)), -1, 0)
    w_abs = np.abs(w)
    total = 2.0 * np.arccos(np.clip(w_abs, 0.0, 1.0))
    heading = 2.0 * np.arctan(np.abs(z) / np.maximum(w_abs, 1e-300))
    inclination = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return {name: np.degrees(value) for name, value in
            (("total", total), ("heading", heading), ("inclination", inclination))}


def rmse_deg(q_est, q_true, mask=None) -> dict[str, float]:
    """Root-mean-square total/heading/inclination errors (deg) over ``mask`` (bool), NaN rows ignored."""
    errors = error_angles_deg(q_est, q_true)
    keep = np.ones(len(errors["total"]), bool) if mask is None else np.asarray(mask, bool)
    return {name: float(np.sqrt(np.nanmean(value[keep] ** 2))) for name, value in errors.items()}


def error_summary(q_est, q_true, mask=None) -> dict[str, dict[str, float]]:
    """{"rmse": {...}, "max": {...}, "mean": {...}} of total/heading/inclination errors in degrees."""
    errors = error_angles_deg(q_est, q_true)
    keep = np.ones(len(errors["total"]), bool) if mask is None else np.asarray(mask, bool)
    return {
        "rmse": {k: float(np.sqrt(np.nanmean(v[keep] ** 2))) for k, v in errors.items()},
        "mean": {k: float(np.nanmean(v[keep])) for k, v in errors.items()},
        "max": {k: float(np.nanmax(v[keep])) for k, v in errors.items()},
    }
