"""``ekf``: error-state (multiplicative) Kalman filter on the orientation quaternion with gyro-bias states.

Error state x = [δθ, δb] (6): q_true = Exp(δθ) ⊗ q with δθ in the earth frame (NED), b_true = b + δb
(Markley 2003, "Attitude error representations for Kalman filtering"; Solà 2017, "Quaternion kinematics for
the error-state Kalman filter", §7). Propagation with the bias-corrected gyro, F = [[I, −R·dt], [0, I]],
Q = diag(σ_g²·dt·I, σ_b²·dt·I). Gravity update z = (−a_e,y, a_e,x)/g from a_e = R·a (unnormalised, so linear
acceleration that averages out does not bias the tilt); heading-only magnetometer update with the tilt rows of
its gain zeroed (a magnetic disturbance never tilts the estimate directly). Updates that disagree with the
model are rejected — accelerometer: | |ā| − g | or the Mahalanobis distance of ā too large, ā being the
specific force low-passed in the earth frame (sustained linear acceleration); magnetometer: |m| or the dip
away from the reference, or the heading innovation too large (magnetic disturbance) — and after a recovery
time without an accepted update the sensor is trusted again (the magnetometer adopts the new field as its
reference). The loop is the C extension ``imutool.fusion._ekf``; equations and decisions in docs/ekf.md.
"""

from __future__ import annotations

import numpy as np

from imutool.errors import ImutoolError
from imutool.fusion import arrays
from imutool.fusion.base import Algorithm, Param

PARAMS = {
    "gyr_noise": Param(0.2, "gyroscope noise density incl. unmodelled errors, deg/s/√Hz", 1e-4, 100.0),
    "bias_walk": Param(0.002, "gyro-bias random walk, deg/s/√s", 0.0, 10.0),
    "bias_init": Param(0.5, "1σ of the initial gyro bias (estimate starts at 0), deg/s", 0.0, 100.0),
    "acc_noise": Param(5.0, "1σ accelerometer disagreement with gravity (noise + typical linear acc), m/s²",
                       1e-4, 100.0),
    "acc_tau": Param(3.0, "time constant of the earth-frame low pass the accelerometer checks use (0: none), s",
                     0.0, 100.0),
    "acc_shock": Param(1e9, "skip a single accelerometer sample when | |a| − gravity | exceeds this "
                            "(default off), m/s²",
                       0.0, 1e9),
    "acc_norm_tol": Param(3.0, "reject the accelerometer when | |low-passed a| − gravity | exceeds this, m/s²",
                          0.0, 100.0),
    "acc_gate": Param(9.21, "reject the accelerometer when the low-passed tilt's Mahalanobis distance² "
                            "exceeds this (χ², 2 dof)",
                      0.0, 1e9),
    "acc_recovery": Param(10.0, "after this long without an accepted accelerometer update, accept it again, s",
                          0.0, 1e9),
    "mag_noise": Param(40.0, "1σ heading noise of one magnetometer sample, deg", 1e-3, 180.0),
    "mag_norm_tol": Param(0.05, "reject the magnetometer when |m| departs from the reference by this fraction",
                          0.0, 10.0),
    "mag_dip_tol": Param(3.0, "reject the magnetometer when the dip angle departs from the reference, deg",
                         0.0, 180.0),
    "mag_gate": Param(9.0, "reject the magnetometer when its heading innovation² / variance exceeds this",
                      0.0, 1e9),
    "mag_recovery": Param(30.0, "after this long without an accepted magnetometer update, adopt the field, s",
                          0.0, 1e9),
    "gravity": Param(9.81, "local gravity, m/s²", 1.0, 100.0),
    "init_tilt": Param(5.0, "1σ of the initial inclination (from the first accelerometer sample), deg",
                       1e-3, 180.0),
    "init_heading": Param(10.0, "1σ of the initial heading (from the first magnetometer sample), deg",
                          1e-3, 360.0),
    "max_gap": Param(1.0, "a time step longer than this re-initialises the orientation covariance, s",
                     0.0, 1e9),
}

_DEFAULTS = {key: param.default for key, param in PARAMS.items()}

#: samples per kernel call when a recording is fused block by block (``blocks``): ~15 ms of work each
BLOCK = 1 << 16


def ekf(gyr, acc, mag=None, dt=None, *, time=None, mag_new=None, q0=None, frame: str = "ned",
        return_bias: bool = False, return_flags: bool = False, **params):
    """Run the filter over whole arrays; returns (N, 4) body→earth [w, x, y, z] in ``frame``.

    gyr (N, 3) rad/s, acc (N, 3) m/s² (specific force), mag (N, 3) any unit or None (6D), one row per IMU
    sample (zero-order hold); ``mag_new`` (N,) bool marks the rows holding a new magnetometer sample
    (default: every row), so that a sample is used once; NaN rows are skipped. Either ``dt`` (s, scalar or
    (N,); dt[k] is the step from sample k−1 to k) or ``time`` (N,) s. ``q0``: initial orientation in ``frame``
    (default: TRIAD of the first usable sample; rows before it are NaN). ``params``: see ``PARAMS`` (degrees
    and SI units). ``return_bias`` adds the (N, 3) gyro-bias estimate in rad/s; ``return_flags`` adds (N,)
    uint8 flags (1 acc used, 2 mag used, 4 acc rejected, 8 mag rejected, 16 recovery, 32 gap).
    """
    unknown = sorted(set(params) - set(PARAMS))
    if unknown:
        raise ImutoolError(f"ekf: unknown parameter {unknown[0]!r} (parameters: {', '.join(sorted(PARAMS))})")
    gyr, acc, mag, dt = arrays.prepare(gyr, acc, mag, dt=dt, time=time)
    n = len(gyr)
    quat = np.empty((n, 4))
    bias = np.empty((n, 3)) if return_bias else None
    flags = np.zeros(n, np.uint8) if return_flags else None
    for _ in _blocks(gyr, acc, mag, mag_new, dt, q0, frame, {**_DEFAULTS, **params}, quat, bias, flags, max(n, 1)):
        pass
    quat = arrays.positive_w(arrays.to_frame(quat, "ned", frame, in_place=True))
    extra = [x for x, wanted in ((bias, return_bias), (flags, return_flags)) if wanted]
    return (quat, *extra) if extra else quat


def _blocks(gyr, acc, mag, mag_new, dt, q0, frame, p, quat, bias, flags, block):
    """Fill quat (N, 4) body→NED (and bias, flags when not None) ``block`` samples per kernel call, yielding
    the number of rows done after each call. Inputs as checked by ``arrays.prepare``."""
    from imutool.fusion import _ekf

    n = len(gyr)
    if mag_new is not None:
        mag_new = np.ascontiguousarray(mag_new, dtype=bool).reshape(n).view(np.uint8)
    if mag is None:   # 6D: no row holds a magnetometer sample (gyr stands in for the unread mag buffer)
        mag, mag_new = gyr, np.zeros(n, np.uint8)
    given = q0 is not None
    seen = _new_mag_rows(mag, mag_new)
    q0, start = arrays.start_quaternion(q0, acc, mag if len(seen) else None, frame, "ned")
    heading_known = given or bool(len(seen) and seen[-1] >= start)
    for out in (quat, bias):
        if out is not None:
            out[:start] = np.nan
    if start:
        yield start
    if start == n:
        return
    rad = np.radians
    settings = dict(
        gyr_var=rad(p["gyr_noise"]) ** 2, bias_var=rad(p["bias_walk"]) ** 2,
        acc_var=(p["acc_noise"] / p["gravity"]) ** 2, mag_var=rad(p["mag_noise"]) ** 2,
        gravity=p["gravity"], acc_norm_tol=p["acc_norm_tol"], acc_gate=p["acc_gate"],
        acc_recovery=p["acc_recovery"], mag_norm_tol=p["mag_norm_tol"], mag_dip_tol=rad(p["mag_dip_tol"]),
        mag_gate=p["mag_gate"], mag_recovery=p["mag_recovery"], max_gap=p["max_gap"],
        init_tilt_var=rad(p["init_tilt"]) ** 2,
        init_heading_var=rad(p["init_heading"] if heading_known else 180.0) ** 2,
        init_bias_var=rad(p["bias_init"]) ** 2, acc_tau=p["acc_tau"], acc_shock=p["acc_shock"])
    state = np.zeros(_ekf.STATE_SIZE)
    for a in range(start, n, block):
        b = min(a + block, n)
        steps = dt[a:b]
        if a == start:   # the filter starts at sample ``start`` from q0: no step into it
            steps = steps.copy()
            steps[0] = 0.0
        _ekf.run(gyr[a:b], acc[a:b], mag[a:b], None if mag_new is None else mag_new[a:b], steps, q0, quat[a:b],
                 None if bias is None else bias[a:b], None if flags is None else flags[a:b], state, **settings)
        yield b


def _new_mag_rows(mag, mag_new) -> np.ndarray:
    """Index of the first and the last row holding a new usable (finite, non-zero) magnetometer sample; empty
    when there is none. ``mag_new`` None: every row is new."""
    if mag_new is None:
        first = arrays.first_valid(mag)
        if first < 0:
            return np.array([], int)
        last = len(mag) - 1 - arrays.first_valid(mag[::-1])
        return np.array([first, last])
    rows = np.flatnonzero(mag_new)
    usable = rows[np.isfinite(mag[rows]).all(axis=1) & (np.abs(mag[rows]).sum(axis=1) > 0)]
    return usable[[0, -1]] if len(usable) else usable


def recording_inputs(recording) -> tuple:
    """(gyr, acc, mag held, mag_new, dt) of a Recording; mag_new marks the IMU row where each mag sample is new
    (None: every row)."""
    time = recording.time
    dt = arrays.timesteps(time)
    if not recording.has_mag:
        return recording.gyr, recording.acc, None, None, dt
    if recording.mag_shares_time:
        return recording.gyr, recording.acc, recording.mag, None, dt   # every row has its own new sample
    index = recording.mag_index()
    mag_new = (index >= 0) & (index != np.concatenate(([-1], index[:-1])))
    return recording.gyr, recording.acc, recording.mag_held(), mag_new, dt


def run(recording, params: dict) -> np.ndarray:
    """Algorithm.run: (N, 4) body→NED quaternions of a calibrated Recording (6D without magnetometer)."""
    gyr, acc, mag, mag_new, dt = recording_inputs(recording)
    return ekf(gyr, acc, mag, dt, mag_new=mag_new, frame="ned", **params)


def blocks(recording, params: dict, out: np.ndarray):
    """Algorithm.blocks: fill ``out`` (N, 4) with the body→NED quaternions of ``run``, ``BLOCK`` samples at a
    time, yielding the number of rows done after each block."""
    gyr, acc, mag, mag_new, dt = recording_inputs(recording)   # a Recording's arrays are checked already
    yield from _blocks(gyr, acc, mag, mag_new, dt, None, "ned", {**_DEFAULTS, **params}, out, None, None, BLOCK)


ALGORITHM = Algorithm(
    name="ekf",
    doc="error-state Kalman filter: quaternion + gyro bias, gravity and heading updates with disturbance rejection",
    run=run,
    blocks=blocks,
    frame="ned",
    params=PARAMS,
)
