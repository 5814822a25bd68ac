"""``mekf``: orientation Kalman filter that learns the gyroscope bias, the magnetometer bias and the local field.

Error state (11): earth-frame attitude error, gyro bias, magnetometer (hard-iron) bias in the body frame, and
the local field's strength and dip (north, down). The magnetometer bias is observable from rotation measured by
the gyroscope (Troni & Whitcomb 2013; PX4 EKF2 and ArduPilot EKF3 estimate the same body-frame offsets), so an
uncalibrated sensor or a magnet attached to the device is learnt, not rejected. A disturbed field — one that
disagrees with the gyro-propagated field, or whose norm, dip or heading depart from the states by more than
the tolerance plus the current uncertainty — is skipped; a lasting disturbance re-opens the bias, which is
learnt again from rotation while the gyroscope keeps the heading: the heading neither freezes nor adopts the
disturbed field as north. At rest (VQF's rest criteria) the gyro reading measures the bias. Every parameter is
a physical noise density or a time constant, so the filter behaves alike at 40 Hz and 1 kHz. ``smooth=true``
runs the same model backward in time and combines both passes (two-filter smoother) for recorded files.
Equations and sources: docs/mekf.md; the loop is the C extension ``imutool.fusion._mekf``.
"""

from __future__ import annotations

import numpy as np

from imutool.errors import ImutoolError
from imutool.fusion import arrays
from imutool.fusion.base import Algorithm, Param
from imutool.fusion.ekf import _new_mag_rows, recording_inputs

PARAMS = {
    "gyr_noise": Param(0.01, "gyroscope white-noise density (data sheets: 0.003–0.015; the rest update), °/s/√Hz",
                       1e-5, 10.0),
    "gyr_bias_walk": Param(0.001, "gyroscope bias random walk, °/s/√s", 0.0, 10.0),
    "gyr_bias_init": Param(1.0, "1σ of the initial gyroscope bias (zero-rate offset), °/s", 0.0, 100.0),
    "acc_noise": Param(2.0, "accelerometer disagreement with gravity (linear acceleration ~1–2 m/s² RMS over ~1 s), "
                            "m/s²/√Hz", 1e-4, 100.0),
    "tau_acc": Param(3.0, "time constant of the tilt correction by gravity, s", 0.01, 1000.0),
    "tau_mag": Param(9.0, "time constant of the heading correction by the magnetometer, s", 0.01, 1000.0),
    "acc_tau": Param(1.0, "low pass of the earth-frame specific force that measures (and checks) the tilt, s",
                     0.0, 100.0),
    "acc_norm_tol": Param(2.0, "skip gravity while | |low-passed a| − g | exceeds this, m/s²", 0.0, 100.0),
    "acc_recovery": Param(10.0, "trust gravity again after this long without an accepted sample, s", 0.0, 1e9),
    "mag_bias_init": Param(1.0, "1σ of the magnetometer bias at the start (residual of a calibration: ArduPilot "
                                "accepts up to 1.6 µT RMS), µT", 0.0, 1e4),
    "mag_bias_reopen": Param(50.0, "1σ of the magnetometer bias when a lasting disturbance re-opens it (hard "
                                   "iron of an uncalibrated sensor or a magnet: 20–80), µT", 0.0, 1e4),
    "mag_bias_walk": Param(0.02, "magnetometer bias random walk, µT/√s", 0.0, 100.0),
    "field_init": Param(10.0, "1σ of the field's strength and dip states set from the first sample (it may be "
                              "disturbed; the Earth's field is 25–65), µT", 0.0, 1e4),
    "field_walk": Param(0.05, "random walk of the local field's strength and dip, µT/√s", 0.0, 100.0),
    "mag_norm_tol": Param(0.1, "skip the magnetometer when |m − bias| departs from the field by this fraction",
                          0.0, 10.0),
    "mag_dip_tol": Param(5.0, "… or its dip departs from the field's by this, °", 0.0, 180.0),
    "mag_heading_tol": Param(5.0, "… or its heading departs from the gyro-propagated one by this, °", 0.0, 180.0),
    "mag_track": Param(1.0, "… or it departs by mag_norm_tol from the field seen so far rotated with the gyro, "
                            "followed over this time constant, s", 0.0, 1000.0),
    "mag_recovery": Param(10.0, "re-open the magnetometer bias when most samples are skipped for ~this long "
                                "(low-passed fraction > ½), s", 0.01, 1e9),
    "rest_tau": Param(0.5, "low pass of the rest detection, s", 0.001, 100.0),
    "rest_gyr": Param(2.0, "at rest: bias-corrected low-passed rate below this, °/s", 0.0, 1000.0),
    "rest_acc": Param(0.5, "at rest: accelerometer deviation from its low pass below this, m/s²", 0.0, 100.0),
    "rest_time": Param(1.5, "at rest after this long below both thresholds, s", 0.0, 1e9),
    "rest_turn": Param(0.2, "… and while gravity's direction in the body frame turned at most this fast (sway "
                            "that averages out; a slow rotation below rest_gyr is motion, not bias), °/s",
                       0.0, 1000.0),
    "gravity": Param(9.81, "local gravity, m/s²", 1.0, 100.0),
    "init_tilt": Param(20.0, "1σ of the initial inclination (first accelerometer sample; 20°: 3.5 m/s² of "
                             "motion), °", 1e-3, 180.0),
    "init_heading": Param(30.0, "1σ of the initial heading apart from the magnetometer bias (it inherits the "
                                "tilt error), °", 1e-3, 360.0),
    "max_gap": Param(1.0, "a longer time step re-opens the orientation covariance, s", 0.0, 1e9),
    "smooth": Param(False, "offline: forward and backward pass combined (uses future samples)"),
}

_DEFAULTS = {key: param.default for key, param in PARAMS.items()}

#: samples per kernel call when a recording is fused block by block
BLOCK = 1 << 16


def settings(p: dict, heading_known: bool = True) -> dict:
    """The kernel's SI keywords from the parameters ``p`` (degrees, µT, s)."""
    rad = np.radians
    tilt = p["acc_noise"] / p["gravity"]          # rad/√Hz
    orient = tilt / p["tau_acc"]                  # rad/s/√Hz: K = √(q/r) = 1/τ
    return dict(
        orient_psd=orient ** 2, gyr_psd=rad(p["gyr_noise"]) ** 2, bias_psd=rad(p["gyr_bias_walk"]) ** 2,
        cbias_psd=p["mag_bias_walk"] ** 2, field_psd=p["field_walk"] ** 2, acc_psd=tilt ** 2,
        mag_psd=(p["tau_mag"] * orient) ** 2,
        gravity=p["gravity"], acc_tau=p["acc_tau"], acc_norm_tol=p["acc_norm_tol"], acc_recovery=p["acc_recovery"],
        mag_norm_tol=p["mag_norm_tol"], mag_dip_tol=rad(p["mag_dip_tol"]), mag_heading_tol=rad(p["mag_heading_tol"]),
        mag_recovery=p["mag_recovery"], rest_tau=p["rest_tau"], rest_gyr=rad(p["rest_gyr"]),
        rest_acc=p["rest_acc"], rest_time=p["rest_time"], rest_turn=rad(p["rest_turn"]), max_gap=p["max_gap"],
        init_tilt_var=rad(p["init_tilt"]) ** 2,
        init_heading_var=rad(p["init_heading"] if heading_known else 180.0) ** 2,
        init_bias_var=rad(p["gyr_bias_init"]) ** 2, init_cbias_var=p["mag_bias_init"] ** 2,
        reopen_cbias_var=p["mag_bias_reopen"] ** 2, init_field_var=p["field_init"] ** 2,
        mag_track=p["mag_track"])


def mekf(gyr, acc, mag=None, dt=None, *, time=None, mag_new=None, q0=None, frame: str = "ned",
         return_bias: bool = False, return_mag_bias: bool = False, return_flags: bool = False, **params):
    """Run the filter over whole arrays; returns (N, 4) body→earth [w, x, y, z] in ``frame`` (w ≥ 0).

    gyr (N, 3) rad/s, acc (N, 3) m/s² (specific force), mag (N, 3) µT or None (6D); ``mag_new`` (N,) bool
    marks the rows holding a new magnetometer sample (default: every row). Either ``dt`` (s, scalar or (N,);
    dt[k] the step from sample k−1 to k) or ``time`` (N,) s. ``q0``: initial orientation in ``frame``
    (default: TRIAD of the first usable sample; rows before it are NaN). ``params``: ``PARAMS``.
    ``return_bias`` adds the (N, 3) gyro bias (rad/s), ``return_mag_bias`` the (N, 3) magnetometer bias (µT),
    ``return_flags`` (N,) uint8 flags (1 acc used, 2 mag used, 4 acc skipped, 8 mag skipped, 16 recovery,
    32 gap, 64 rest) — of the forward pass when smoothing.
    """
    unknown = sorted(set(params) - set(PARAMS))
    if unknown:
        raise ImutoolError(f"mekf: unknown parameter {unknown[0]!r} (parameters: {', '.join(sorted(PARAMS))})")
    gyr, acc, mag, dt = arrays.prepare(gyr, acc, mag, dt=dt, time=time)
    n = len(gyr)
    quat = np.empty((n, 4))
    extra = {"bias": np.empty((n, 3)) if return_bias else None,
             "cbias": np.empty((n, 3)) if return_mag_bias else None,
             "flags": np.zeros(n, np.uint8) if return_flags else None}
    for _ in _blocks(gyr, acc, mag, mag_new, dt, q0, frame, {**_DEFAULTS, **params}, quat, extra, max(n, 1)):
        pass
    quat = arrays.positive_w(arrays.to_frame(quat, "ned", frame, in_place=True))
    wanted = [extra[key] for key, on in (("bias", return_bias), ("cbias", return_mag_bias),
                                         ("flags", return_flags)) if on]
    return (quat, *wanted) if wanted else quat


def _blocks(gyr, acc, mag, mag_new, dt, q0, frame, p, quat, extra, block):
    """Fill quat (N, 4) body→NED (and the arrays of ``extra`` that are not None) ``block`` samples per kernel
    call, yielding the rows done; with ``p["smooth"]`` the whole recording in one forward and one backward
    pass. Inputs as checked by ``arrays.prepare``."""
    from imutool.fusion import _mekf

    n = len(gyr)
    if mag_new is not None:
        mag_new = np.ascontiguousarray(mag_new, dtype=bool).reshape(n).view(np.uint8)
    if mag is None:   # 6D: no row holds a magnetometer sample
        mag, mag_new = gyr, np.zeros(n, np.uint8)
    given = q0 is not None
    seen = _new_mag_rows(mag, mag_new)
    q0, start = arrays.start_quaternion(q0, acc, mag if len(seen) else None, frame, "ned")
    keywords = settings(p, given or bool(len(seen) and seen[-1] >= start))
    quat[:start] = np.nan
    for key in ("bias", "cbias"):
        if extra.get(key) is not None:
            extra[key][:start] = np.nan
    if start:
        yield start
    if start == n:
        return
    state = np.zeros(_mekf.STATE_SIZE)
    smooth = p["smooth"]
    cov = np.empty((n - start, 6)) if smooth else None
    for a in range(start, n, n if smooth else block):
        b = n if smooth else min(a + block, n)
        steps = dt[a:b]
        if a == start:   # the filter starts at sample ``start`` from q0: no step into it
            steps = steps.copy()
            steps[0] = 0.0
        _mekf.run(gyr[a:b], acc[a:b], mag[a:b], None if mag_new is None else mag_new[a:b], steps, q0, quat[a:b],
                  *(None if extra.get(key) is None else extra[key][a:b] for key in ("bias", "cbias")),
                  cov, None if extra.get("flags") is None else extra["flags"][a:b], state, direction=1.0,
                  **keywords)
        if smooth:
            _smooth(gyr[a:b], acc[a:b], mag[a:b], None if mag_new is None else mag_new[a:b], steps, quat[a:b],
                    cov, state, keywords)
        arrays.positive_w(quat[a:b])
        yield b


def _smooth(gyr, acc, mag, mag_new, steps, quat, cov, state, keywords):
    """Replace the forward estimate ``quat`` (with its covariance ``cov``) by the two-filter smoothed one: the
    filter runs back to the first sample from its final gyro bias, with the magnetometer bias and the field
    restarted from their priors (what the magnetometer sees may have changed at an instant: a magnet) and a
    re-opened orientation covariance; both estimates are weighted by their covariances."""
    from imutool.fusion import _mekf

    back, back_cov = np.empty_like(quat), np.empty_like(cov)
    _mekf.reverse(state, **{key: keywords[key] for key in ("init_tilt_var", "init_heading_var", "init_cbias_var",
                                                           "init_field_var")})
    _mekf.run(gyr, acc, mag, mag_new, steps, quat[-1], back, None, None, back_cov, None, state,
              **{**keywords, "direction": -1.0})
    _mekf.combine(quat, cov, back, back_cov, quat)


def from_noise(noise) -> dict:
    """Parameters from a calibration's measured noise section (Allan deviation, per axis: the axes' mean):
    the gyroscope's white-noise density and bias random walk. The accelerometer's white noise is not used:
    ``acc_noise`` is dominated by linear acceleration, which a still measurement does not see."""
    gyro = _field(noise, "gyroscope")
    params = {}
    for key, name in (("gyr_noise", "noise_density"), ("gyr_bias_walk", "random_walk")):
        value = _field(gyro, name)
        if value is not None:
            params[key] = float(np.degrees(np.mean(np.asarray(value, dtype=float))))
    return params


def _field(section, name):
    """``section[name]`` or ``section.name`` (a dict or an object from the YAML), None when absent."""
    if section is None:
        return None
    return section.get(name) if isinstance(section, dict) else getattr(section, name, None)


def run(recording, params: dict) -> np.ndarray:
    """Algorithm.run: (N, 4) body→NED quaternions of a calibrated Recording (6D without magnetometer)."""
    gyr, acc, mag, mag_new, dt = recording_inputs(recording)
    return mekf(gyr, acc, mag, dt, mag_new=mag_new, frame="ned", **params)


def blocks(recording, params: dict, out: np.ndarray):
    """Algorithm.blocks: ``run``'s rows into ``out`` BLOCK samples at a time (smoothing: all at once)."""
    gyr, acc, mag, mag_new, dt = recording_inputs(recording)
    yield from _blocks(gyr, acc, mag, mag_new, dt, None, "ned", {**_DEFAULTS, **params}, out, {}, BLOCK)


ALGORITHM = Algorithm(
    name="mekf",
    doc="Kalman filter learning gyro bias, magnetometer bias (hard iron) and the local field; smooth=true offline",
    run=run,
    blocks=blocks,
    frame="ned",
    params=PARAMS,
    from_noise=from_noise,
    # chosen while looking at BROAD (and the simulator): reported leave-one-trial-out cross-validated
    tuning_grid={"mag_bias_init": [0.5, 1.0, 2.0, 10.0, 30.0], "acc_tau": [0.3, 1.0, 3.0]},
)
