"""Magnetometer calibration with the attitude known (``calibrate mag --gravity``): vehicle compasses.

A car, boat or aircraft turns through all headings but tilts only ±20–25°: the raw samples lie on a band
of the ellipsoid and a sphere/ellipsoid fit is ill-conditioned. With the body attitude R_k (body → NED)
from a 6D fusion of gyroscope and accelerometer (offline VQF, magnetometer off) the earth field is fixed
in the world frame, B = (cos δ, 0, sin δ) (dip δ, unit length in the fit), and every sample predicts its
own vector (residuals in raw space, µT):

    m_k = b + M R_k(c)ᵀ R_z(α_k)ᵀ B,   α_k = α₀ + α₁ (t_k − t̄)

M = A⁻¹ (A the soft iron, corrected = A (raw − b), symmetric: the rotation part of a soft iron is not
observable), b the hard iron. Nuisance parameters: the yaw α₀ of the fused attitude (a 6D fusion does not
know north), its drift rate α₁, the dip δ, and the IMU errors c = (accelerometer offset o, m/s²; gyroscope
bias β, rad/s) that the fused attitude inherits. An accelerometer offset tilts the levelled attitude by an
amount that depends on the attitude (the vertical part o_z as a gain on the tilt, which also stands for the
difference of the vertical and horizontal scale factors), and a horizontal gyroscope bias tilts it by the
filter's lag; both are filtered by the fusion's own dynamics, so their effect is taken from the fusion
itself: R_k(c) ≈ R_k(c₀) Exp(Φ_k c), Φ_k the (3 × 6) body-frame sensitivity of the fused attitude to the
correction c applied to the raw samples, by finite differences of six extra fusions (VQF's own bias estimation
off). The fit is repeated about the new c (the fusion re-run, :data:`TILT_TIME_CONSTANTS` rounds: VQF's tilt
time constant 3 s while the gyroscope bias is unknown, then 10 s with it corrected, Φ taken again; the fitted
drift α₁ is handed to the z bias after each round). What yaw and small tilts cannot determine is constrained:
the z bias only through α₁ (its other effect on the attitude is the same heading offset and drift); the IMU
errors have Gaussian priors of a consumer sensor's data-sheet tolerances (:data:`IMU_PRIOR`). A correction
beyond any MEMS sensor's is not fused: the fit stops there and the verdict refuses it. The vertical
field enters through M R_kᵀ e₃, which makes M's z column observable from yaw-only data, and the tilt
variation separates M₃₃ from b_z.

The start is linear (no drift, no IMU error): A m_k − c − R_kᵀ w = 0 is homogeneous in (A, c = A b, w); for a
given w the best (A, c) is linear least squares, and the unit w that leaves the least residual is the
smallest eigenvector of the 3×3 Schur complement. ``scipy.optimize.least_squares`` then fits everything.
The soft-iron shape (full, diagonal, hard-iron) is chosen by an F-test as in :mod:`imutool.calibration.mag`;
the verdict by the yaw span, the condition number, the heading uncertainty propagated from the parameter
covariance (a block sandwich, which counts the fused attitude's slow errors) and the attitude error left beyond the sensor
noise (an uncalibrated accelerometer or gyroscope: calibrate them first, ``calibration=``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from imutool.calibration import coverage as cov
from imutool.calibration import mag as plain
from imutool.calibration.model import MagCalibration
from imutool.calibration.quality import FAIR, GOOD, POOR, Verdict, robust_sigma
from imutool.errors import ImutoolError

#: heading standard error (degrees, 1σ, over the attitudes flown) per verdict
HEADING_STD = {"good": 0.1, "fair": 0.25}
#: yaw span (degrees) below which the hard iron cannot be told from the field: refused
MIN_YAW_SPAN = 90.0
#: yaw span below which the verdict is at most fair
FULL_YAW_SPAN = 270.0
#: normalised condition number beyond which the fit is refused (a parameter combination is not in the data)
MAX_CONDITION = 1e6
#: attitude error (degrees RMS beyond the magnetometer noise) above which the verdict is fair / poor
GOOD_ATTITUDE_ERROR, MAX_ATTITUDE_ERROR = 0.1, 2.0
FIT_SAMPLES = 6000
#: IMU errors beyond any MEMS sensor's (offset ≈ 0.2 g, bias ≈ 11 °/s; the fitted vertical offset also carries
#: the scale factors' tilt gain): the linearised attitude cannot explain the field, the fit is refused
MAX_ACCELEROMETER_OFFSET, MAX_GYROSCOPE_BIAS = 2.0, 0.2      # m/s², rad/s
#: VQF's tilt time constant tauAcc (s) per round: the default 3 s while the gyroscope bias is unknown, then
#: 10 s once it is corrected (the gyroscope can then be trusted longer, and linear acceleration, which the
#: fusion takes for tilt, is filtered ~3× more); the sensitivity is taken again when it changes
TILT_TIME_CONSTANTS = (3.0, 3.0, 3.0, 10.0, 10.0)
#: finite-difference steps of the IMU correction c: accelerometer offset (m/s²), gyroscope bias (rad/s)
IMU_STEPS = np.array([0.05, 0.05, 0.05, 1e-3, 1e-3, 1e-3])
#: prior σ of the IMU errors (data-sheet tolerances of a consumer MEMS IMU, MPU-9250 class: zero-g offset
#: ±60 mg on x, y and ±80 mg on z, with the ±3 % sensitivity tolerance of 1 g on z, which the z offset also
#: carries; zero-rate offset ±5 °/s): accelerometer offset m/s², gyroscope bias rad/s
IMU_PRIOR = np.array([0.6, 0.6, 0.85, 0.087, 0.087, 0.087])
IMU_ERROR_NAMES = ("accelerometer x offset", "accelerometer y offset", "accelerometer z offset",
                   "gyroscope x bias", "gyroscope y bias")
#: IMU errors fitted as terms of their own: accelerometer offset, x and y gyroscope bias (not the z bias)
FITTED_IMU_ERRORS = 5
ALGORITHM = "vqf"
#: block length (s) of the covariance's scores: twice the fusion's tilt time constant (VQF tauAcc = 3 s),
#: so a block holds most of the correlation of the fused attitude's errors
BLOCK_SECONDS = 6.0
#: fusion parameters: offline (acausal, forward and backward) VQF has the smoothest yaw drift; its own gyro
#: bias estimation off, so the attitude is a near-linear function of the bias fitted here
_PARAMS = {"vqf": {"offline": True, "motion_bias": False, "rest_bias": False}}
_SHAPE_COUNT = {"full": 6, "diagonal": 3, "hard-iron": 1}


def attitude_at(recording, times, algorithm: str = ALGORITHM, tau_acc: float | None = None):
    """Body → NED attitude (scipy ``Rotation``) at ``times`` (s) from a 6D fusion (magnetometer off).

    Returns (rotations, mask): ``mask`` marks the times inside the fused IMU span (others are dropped).
    """
    from scipy.spatial.transform import Rotation, Slerp

    from imutool import rotations
    from imutool.fusion import fuse

    params = dict(_PARAMS.get(algorithm, {}), **({"tau_acc": tau_acc} if tau_acc else {}))
    orientation = fuse(recording, algorithm, frame="ned", mag=False, **params)
    known = np.all(np.isfinite(orientation.quat), axis=1)
    time, quat = orientation.time[known], orientation.quat[known]
    if len(time) < 2:
        raise ImutoolError("magnetometer --gravity: the 6D fusion gave no attitude (no usable IMU samples)")
    keep, first = np.unique(time, return_index=True)
    inside = (times >= keep[0]) & (times <= keep[-1])
    slerp = Slerp(keep, rotations.to_scipy(quat[first]))
    return (slerp(times[inside]) if inside.any() else Rotation.identity(0)), inside


def _corrected(recording, correction):
    """``recording`` with the accelerometer offset ``correction[:3]`` (m/s²) and the gyroscope bias
    ``correction[3:]`` (rad/s) subtracted."""
    return replace(recording, acc=recording.acc - correction[:3], gyr=recording.gyr - correction[3:])


def attitude_sensitivity(recording, times, base, algorithm: str = ALGORITHM, tau_acc: float | None = None):
    """Φ (N, 3, 6): the body-frame rotation vector by which the fused attitude ``base`` (a scipy ``Rotation``
    at ``times``, inside the IMU span) moves per unit of the IMU correction c, R_k(c + δ) ≈ R_k(c) Exp(Φ_k δ),
    by forward differences of :data:`IMU_STEPS` (six fusions, taken once). In the body frame Φ does not change
    when a later fusion's heading differs (the z bias removed): a world-frame Φ would point the tilt the
    horizontal biases cause along the first fusion's drifting heading.
    """
    phi = np.empty((len(base), 3, len(IMU_STEPS)))
    for j, step in enumerate(IMU_STEPS):
        moved, _ = attitude_at(_corrected(recording, step * np.eye(len(IMU_STEPS))[j]), times, algorithm, tau_acc)
        phi[:, :, j] = (base.inv() * moved).as_rotvec() / step
    return phi


def _padded(found, count) -> np.ndarray:
    """The fitted IMU correction (without the z bias) as all :data:`IMU_STEPS` entries (zeros after)."""
    return np.concatenate([found, np.zeros(count - len(found))])


def _plausible(correction) -> bool:
    """True when the IMU correction (accelerometer offset m/s², gyroscope bias rad/s) is a MEMS sensor's."""
    return bool(np.linalg.norm(correction[:3]) <= MAX_ACCELEROMETER_OFFSET
                and np.linalg.norm(correction[3:]) <= MAX_GYROSCOPE_BIAS)


def _yaw_rate_per_bias(phi, body_to_world, time) -> float:
    """Heading drift (rad/s) of the fused attitude per rad/s of the gyroscope's z bias: the slope in time of
    the vertical part of its sensitivity. The yaw drift α₁ fitted (an exact rotation, where Φ c is only
    linear) is handed to the bias this way, so the next fusion has almost none left to linearise."""
    return float(np.polyfit(time, np.einsum("nj,nj->n", body_to_world[:, 2], phi[:, :, 5]), 1)[0])


def has_attitude(recording) -> bool:
    """True when ``recording`` has accelerometer and gyroscope samples overlapping its magnetometer's."""
    if not recording.has_mag or len(recording.time) < 2:
        return False
    usable = np.all(np.isfinite(recording.acc), axis=1) & np.all(np.isfinite(recording.gyr), axis=1)
    if usable.sum() < 2:
        return False
    overlap = (recording.mag_time >= recording.time[0]) & (recording.mag_time <= recording.time[-1])
    return bool(overlap.mean() > 0.5)


def note_no_attitude(fit) -> None:
    """Add to a refused plain ``fit`` of a recording without IMU samples that the vehicle method needs them
    (a flight log with the IMU not logged: the plain fit is all that the file allows)."""
    fit.verdict.add(POOR, "the recording has no accelerometer and gyroscope samples, so --gravity (the attitude: "
                          "vehicles, all headings with small tilts) cannot be used; log the IMU too (ArduPilot: "
                          "IMU in LOG_BITMASK)")
    fit.calibration.quality.update(fit.verdict.to_dict())


def is_partial(raw) -> bool:
    """True when the raw field directions leave a half-sphere under 25 % covered (about the sphere fit)."""
    centre, _ = plain.fit_sphere(raw)
    d = np.asarray(raw, float) - centre
    return cov.advice(cov.coverage(d / np.linalg.norm(d, axis=1)[:, None])["halves"]) is not None


# --------------------------------------------------------------------------------------------- the model

def _field_in_body(body_to_world, phi, dip, yaw, correction):
    """R_k(c)ᵀ R_z(α_k)ᵀ (cos δ, 0, sin δ) for each sample: (N, 3), the attitude moved by the IMU correction
    ``correction`` through its body-frame sensitivity ``phi`` (small angles: v − (Φ_k c) × v, v = R_kᵀ w)."""
    world = np.column_stack([np.cos(dip) * np.cos(yaw), -np.cos(dip) * np.sin(yaw), np.full_like(yaw, np.sin(dip))])
    body = np.einsum("nji,nj->ni", body_to_world, world)
    return body - np.cross(phi @ correction, body)


def _unpack(theta, model):
    """θ = (b 3, M's shape k, δ, α₀, α₁, c 6) → (b, M = A⁻¹, δ, α₀, α₁, IMU correction c: accelerometer
    offset m/s², gyroscope bias rad/s)."""
    k = _SHAPE_COUNT[model]
    b, shape, (dip, yaw0, drift), correction = theta[:3], theta[3:3 + k], theta[3 + k:6 + k], theta[6 + k:]
    m = sum(value * basis for value, basis in zip(shape, plain._BASIS[model]))
    return b, m, dip, yaw0, drift, correction


def _residuals(theta, raw, body_to_world, phi, dt, model):
    """Raw-space residuals m_k − b − M R_k(c)ᵀ R_z(α_k)ᵀ B (µT; the attitude is noise-free in the model, so
    the noisy samples are not regressors: no errors-in-variables bias as with A (m_k − b) − …)."""
    b, m, dip, yaw0, drift, correction = _unpack(theta, model)
    predicted = _field_in_body(body_to_world, phi, dip, yaw0 + drift * dt, correction)
    return (raw - b - predicted @ m.T).ravel()


def linear_start(raw, body_to_world):
    """Closed-form (A, b, w) of A m_k − A b = R_kᵀ w with |w| = 1, A symmetric, A positive definite.

    The design is [D₁ | D₂] for the unknowns (A's six entries, c = A b) and w; minimising |D₁ x + D₂ w|
    over x leaves wᵀ S w, S = D₂ᵀ D₂ − D₂ᵀ D₁ (D₁ᵀ D₁)⁻¹ D₁ᵀ D₂, minimised by S's smallest eigenvector.
    """
    n = len(raw)
    d1 = np.zeros((n, 3, 9))
    for k, basis in enumerate(plain._BASIS["full"]):
        d1[:, :, k] = raw @ basis.T
    d1[:, :, 6:] = -np.eye(3)
    d2 = -np.transpose(body_to_world, (0, 2, 1))       # −R_kᵀ
    d1, d2 = d1.reshape(3 * n, 9), d2.reshape(3 * n, 3)
    solve = np.linalg.lstsq(d1, d2, rcond=None)[0]     # (D₁ᵀD₁)⁻¹ D₁ᵀ D₂
    schur = d2.T @ d2 - (d2.T @ d1) @ solve
    w = np.linalg.eigh((schur + schur.T) / 2)[1][:, 0]
    x = -solve @ w
    a = sum(value * basis for value, basis in zip(x[:6], plain._BASIS["full"]))
    if np.linalg.det(a) < 0:
        a, x, w = -a, -x, -w
    return a, np.linalg.solve(a, x[6:]), w


def _start_theta(model, a, b, w, imu_count=len(IMU_STEPS)):
    a = np.linalg.inv(a)     # M = A⁻¹
    if model == "full":
        shape = [a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2], a[1, 2]]
    elif model == "diagonal":
        shape = list(np.diag(a))
    else:
        shape = [abs(np.linalg.det(a)) ** (1 / 3)]
    dip = np.arcsin(np.clip(w[2], -1, 1))
    return np.concatenate([b, shape, [dip, np.arctan2(-w[1], w[0]), 0.0], np.zeros(imu_count)])


# ------------------------------------------------------------------------------------------------ fitting

def _fit(raw, body_to_world, phi, dt, model, theta0, prior=None):
    """Robust fit of one model: least squares, MAD rejection of whole samples, refit. Returns a dict.

    ``prior`` (applied, weight): the IMU correction already applied to the fusion and σ_noise / σ_prior per
    fitted IMU error; the total correction (applied + fitted) is then drawn towards zero like a Gaussian
    prior of that σ (rows appended to the residuals, so the covariance is the posterior's).
    """
    from scipy.optimize import least_squares

    def objective(theta, *args):
        rows = _residuals(theta, *args)
        if prior is None or not len(prior[1]):
            return rows
        return np.concatenate([rows, (prior[0] + theta[-len(prior[1]):]) * prior[1]])

    keep = np.ones(len(raw), bool)
    for _ in range(2):
        result = least_squares(objective, theta0, args=(raw[keep], body_to_world[keep], phi[keep], dt[keep],
                                                        model), method="lm", x_scale="jac")
        theta0 = result.x
        error = np.linalg.norm(_residuals(theta0, raw, body_to_world, phi, dt, model).reshape(-1, 3), axis=1)
        keep = np.abs(error - np.median(error)) <= plain.OUTLIER_SIGMAS * max(robust_sigma(error), 1e-9)
    result = least_squares(objective, theta0, args=(raw[keep], body_to_world[keep], phi[keep], dt[keep], model),
                           method="lm", x_scale="jac")
    residual = result.fun[:3 * int(keep.sum())].reshape(-1, 3)
    return {"theta": result.x, "jac": result.jac, "residual": residual, "inliers": keep, "time": dt[keep],
            "rms": float(np.sqrt(np.mean(residual ** 2)))}


def _covariance(fit):
    """Parameter covariance from the scores of :data:`BLOCK_SECONDS` blocks, H⁻¹ (Σ_b g_b g_bᵀ) H⁻¹ with
    H = JᵀJ and g_b = J_bᵀ r_b the block's score (a block-HAC "sandwich"), the prior rows' information added
    as is; the lag-1 correlation ρ of the residuals; and the condition of the column-scaled JᵀJ.

    The residuals are mostly the magnetometer's white noise, but the fused attitude errs slowly (linear
    acceleration, the filter's lag) in a way that correlates with the weakly determined parameters; rms²(JᵀJ)⁻¹
    assumes independent rows and was 2–6× too small on simulated partial coverage. Within a block the
    scores of such slow errors add up, so their share of the parameter error is counted.
    """
    jac, residual = fit["jac"], fit["residual"]
    normal = jac.T @ jac
    column = np.sqrt(np.diag(normal))
    condition = float(np.linalg.cond(normal / np.outer(column, column)))
    centred = residual - residual.mean(axis=0)
    rho = float(np.clip(np.sum(centred[1:] * centred[:-1]) / max(np.sum(centred ** 2), 1e-300), 0.0, 0.99))
    rows = residual.size
    blocks = np.floor((fit["time"] - fit["time"].min()) / BLOCK_SECONDS).astype(int)
    scores = np.zeros((blocks.max() + 1, jac.shape[1]))
    np.add.at(scores, np.repeat(blocks, 3), jac[:rows] * residual.reshape(-1, 1))
    prior = jac[rows:].T @ jac[rows:] * fit["rms"] ** 2
    try:
        inverse = np.linalg.inv(normal)
        covariance = inverse @ (scores.T @ scores + prior) @ inverse
    except np.linalg.LinAlgError:
        covariance = np.full_like(normal, np.inf)
    return covariance, condition, rho


def heading_std_deg(theta, covariance, raw, body_to_world, model) -> float:
    """RMS over the samples of the heading standard error (degrees) of the calibrated compass.

    The heading of the corrected field levelled with the attitude, atan2(L_y, L_x) with L = R_k A (m_k − b),
    is differentiated by b and A's parameters; the nuisance parameters enter through the covariance.
    """
    b, m, *_ = _unpack(theta, model)
    a = np.linalg.inv(m)
    k = _SHAPE_COUNT[model]
    d = raw - b
    grad = np.empty((len(raw), 3, 3 + k))
    grad[:, :, :3] = -a
    for j, basis in enumerate(plain._BASIS[model]):     # ∂A = −A ∂M A
        grad[:, :, 3 + j] = -(d @ a.T) @ (a @ basis).T
    levelled = np.einsum("nij,nj->ni", body_to_world, d @ a.T)
    dl = np.einsum("nij,njk->nik", body_to_world, grad)
    horizontal = levelled[:, 0] ** 2 + levelled[:, 1] ** 2
    dh = (levelled[:, 0, None] * dl[:, 1] - levelled[:, 1, None] * dl[:, 0]) / horizontal[:, None]
    block = covariance[:3 + k, :3 + k]
    return float(np.degrees(np.sqrt(np.mean(np.einsum("ni,ij,nj->n", dh, block, dh)))))


def noise_sigma(raw) -> float:
    """Magnetometer noise σ per axis (µT) from second differences of the samples (variance 6σ² for white
    noise; the motion adds little to a second difference)."""
    return float(np.sqrt(np.mean(np.diff(raw, n=2, axis=0) ** 2) / 6.0))


def attitude_error_deg(raw, rms, field) -> float:
    """RMS angle (degrees) by which the attitude misses the field: the residual beyond the sensor noise.

    The noise σ per axis is estimated from second differences of the samples (variance 6σ² for white
    noise; the motion adds little to a second difference); the rest of the residual RMS is attitude error.
    """
    noise = noise_sigma(raw)
    return float(np.degrees(np.sqrt(max(rms ** 2 - noise ** 2, 0.0)) / field))


def yaw_span_deg(body_to_world) -> float:
    """Degrees of heading covered: 360° minus the largest gap between the samples' yaw angles."""
    yaw = np.sort(body_to_world_yaw(body_to_world))
    gaps = np.diff(np.concatenate([yaw, [yaw[0] + 360.0]]))
    return float(360.0 - gaps.max())


def body_to_world_yaw(body_to_world) -> np.ndarray:
    """Yaw (degrees, 0…360) of the body x axis projected on the horizontal plane (or of y when x is vertical)."""
    x = body_to_world[:, :, 0]
    return np.degrees(np.arctan2(x[:, 1], x[:, 0])) % 360.0


def tilt_range_deg(body_to_world) -> float:
    """Largest angle (degrees) between the samples' vertical directions and their mean."""
    up = body_to_world[:, 2, :]                     # NED down in the body frame: row 3 of R
    mean = up.mean(axis=0)
    mean /= np.linalg.norm(mean)
    return float(np.degrees(np.arccos(np.clip(up @ mean, -1, 1))).max())


def calibrate_mag_gravity(recording, field_strength: float | None = None, model: str = "auto",
                          algorithm: str = ALGORITHM, calibration=None, imu_errors: bool = True) -> plain.MagFit:
    """Hard and soft iron from a recording with magnetometer, accelerometer and gyroscope (see module doc).

    ``field_strength`` (µT) scales the soft iron so |corrected| equals it (default: the fitted field);
    ``model``: "auto" or one of :data:`imutool.calibration.mag.MODELS`; ``calibration``: a Calibration whose
    accelerometer and gyroscope sections correct the IMU before the fusion (its magnetometer section is not
    used); ``imu_errors`` False takes the fused attitude as exact (no accelerometer offset or gyroscope bias
    fitted: the plain attitude model, for comparison). A fit the data cannot carry comes
    back with a poor verdict saying why; unusable input raises :class:`ImutoolError`.
    """
    if model != "auto" and model not in plain.MODELS:
        raise ImutoolError(f"unknown magnetometer model {model!r} (choose from auto, {', '.join(plain.MODELS)})")
    if not has_attitude(recording):
        raise ImutoolError("magnetometer --gravity: the recording needs accelerometer and gyroscope samples "
                           "over the magnetometer's time span (for the attitude)")
    raw_all, _, _ = plain._checked(recording.mag, recording.mag_time, field_strength, False)
    if calibration is not None:
        from imutool.calibration.model import Calibration
        recording = Calibration(accelerometer=calibration.accelerometer, gyroscope=calibration.gyroscope).apply(
            recording)
    names = [model] if model != "auto" else ["hard-iron", "diagonal", "full"]
    rotations, inside = attitude_at(recording, recording.mag_time, algorithm)
    if inside.sum() < plain.MIN_SAMPLES:
        raise ImutoolError(f"magnetometer --gravity: only {int(inside.sum())} magnetometer samples lie within "
                           f"the IMU's time span")
    # too few headings (refused below) cannot carry the IMU errors either
    imu_errors = imu_errors and yaw_span_deg(rotations.as_matrix()) >= MIN_YAW_SPAN
    times = recording.mag_time
    phi = (attitude_sensitivity(recording, times, rotations, algorithm) if imu_errors
           else np.zeros((len(rotations), 3, 0)))
    correction = np.zeros(phi.shape[2])
    # the z bias enters through the drift α₁ alone: its other effect on the fused attitude is the same
    # heading offset and drift (correlation −1.0 with α₀ and α₁), so it is not fitted as a separate term
    fitted = min(phi.shape[2], FITTED_IMU_ERRORS)
    step = -(-int(inside.sum()) // FIT_SAMPLES)
    weight = noise_sigma(raw_all[inside]) / IMU_PRIOR[:fitted]
    rounds = len(TILT_TIME_CONSTANTS) if imu_errors else 1
    for iteration in range(rounds):
        if iteration and _plausible(proposed):   # the fusion again, with the IMU correction found so far
            correction = proposed
            tau = TILT_TIME_CONSTANTS[iteration]
            rotations, _ = attitude_at(_corrected(recording, correction), times, algorithm, tau)
            if tau != TILT_TIME_CONSTANTS[iteration - 1]:
                phi = attitude_sensitivity(_corrected(recording, correction), times, rotations, algorithm, tau)
        elif iteration:      # not a sensor's error: fit once more about the last fusion, the verdict refuses
            break
        every = (raw_all[inside], rotations.as_matrix(), phi[:, :, :fitted], times[inside])
        raw, matrices, phi_fit, time = (values[::step] for values in every)
        centre_time = time.mean()
        dt = time - centre_time
        a0, b0, w0 = linear_start(raw, matrices)
        if iteration < rounds - 1:     # the correction, with the most general soft iron
            fit = _fit(raw, matrices, phi_fit, dt, names[-1], _start_theta(names[-1], a0, b0, w0, fitted),
                       (correction[:fitted], weight))
            *_, drift, found = _unpack(fit["theta"], names[-1])
            proposed = correction + _padded(found, len(correction))
            proposed[5] += drift / _yaw_rate_per_bias(phi[::step], matrices, time)

    fits = {}
    for name in names:
        fits[name] = _fit(raw, matrices, phi_fit, dt, name, _start_theta(name, a0, b0, w0, fitted),
                          (correction[:fitted], weight))
        fits[name]["covariance"], fits[name]["condition"], fits[name]["rho"] = _covariance(fits[name])
        fits[name]["heading_std"] = heading_std_deg(fits[name]["theta"], fits[name]["covariance"],
                                                    raw[fits[name]["inliers"]], matrices[fits[name]["inliers"]],
                                                    name)
    chosen = model if model != "auto" else _choose(fits)
    inliers = np.zeros(len(raw_all), bool)
    inliers[inside] = _classify(fits[chosen], every, centre_time, chosen)
    return _result(raw_all, raw, matrices, fits, chosen, field_strength, inliers, algorithm, correction)


def _classify(fit, every, centre_time, model) -> np.ndarray:
    """Inlier mask of every sample in ``every`` = (raw, attitude matrices, sensitivities, time) under the fit."""
    raw, matrices, phi, time = every
    error = np.linalg.norm(_residuals(fit["theta"], raw, matrices, phi, time - centre_time, model).reshape(-1, 3),
                           axis=1)
    sigma = robust_sigma(error[::max(1, len(error) // FIT_SAMPLES)])
    return np.abs(error - np.median(error)) <= plain.OUTLIER_SIGMAS * max(sigma, 1e-9)


def _choose(fits) -> str:
    """The simplest shape whose residual variance is within chance (F-test, 4·Δp/N + 0.1 %) of the full one."""
    full_var, count = fits["full"]["rms"] ** 2, int(fits["full"]["inliers"].sum())
    for name in ("hard-iron", "diagonal"):
        extra = _SHAPE_COUNT["full"] - _SHAPE_COUNT[name]
        if fits[name]["rms"] ** 2 <= full_var * (1 + 4 * extra / (3 * count) + 1e-3):
            return name
    return "full"


def _result(raw_all, raw, matrices, fits, model, given, inliers, algorithm, correction) -> plain.MagFit:
    fit = fits[model]
    b, m, dip, yaw0, drift, found = _unpack(fit["theta"], model)
    correction = correction + _padded(found, len(correction))
    imu_std = np.sqrt(np.diag(fit["covariance"]))[len(fit["theta"]) - len(found):]
    a = np.linalg.inv(m)
    fitted = abs(float(np.linalg.det(a))) ** (-1 / 3)
    strength = float(given) if given is not None else fitted
    corrected = (raw[fit["inliers"]] - b) @ (strength * a).T
    norms = np.linalg.norm(corrected, axis=1)
    covered = cov.coverage(corrected / norms[:, None])
    quality = {
        "model": model,
        "method": "gravity",
        "attitude": f"{algorithm} 6D (gyroscope + accelerometer)",
        "samples": int(len(raw_all)),
        "fit_samples": int(len(raw)),
        "outliers": int((~fit["inliers"]).sum()),
        "residual_rms_percent": round(100 * fit["rms"] / fitted, 4),
        "coverage_percent": round(covered["percent"], 1),
        "coverage_halves": {k: round(v, 1) for k, v in covered["halves"].items()},
        "yaw_span_deg": round(yaw_span_deg(matrices), 1),
        "tilt_range_deg": round(tilt_range_deg(matrices), 1),
        "fitted_field": round(fitted, 4),
        "positive_definite": bool(np.linalg.eigvalsh(m).min() > 0),
        "dip_deg": round(float(np.degrees(dip)), 3),
        "yaw_drift_deg_per_s": round(float(np.degrees(drift)), 4),
        "imu_errors_fitted": bool(len(correction)),
        "accelerometer_offset": [round(float(v), 4) for v in correction[:3]],
        "gyroscope_bias": [round(float(v), 6) for v in correction[3:]],
        # 1σ of the fitted IMU terms (accelerometer offset x y z, gyroscope bias x y; the z bias is the drift)
        # and the data-sheet priors they were drawn to
        "imu_error_std": [round(float(v), 6) for v in imu_std],
        "imu_prior_std": [float(v) for v in IMU_PRIOR[:len(found)]],
        "heading_std_deg": round(fit["heading_std"], 4),
        "hard_iron_std": [round(float(v), 4) for v in np.sqrt(np.diag(fit["covariance"])[:3])],
        "condition": round(fit["condition"], 2),
        "residual_correlation": round(fit["rho"], 3),
        "attitude_error_deg": round(attitude_error_deg(raw[fit["inliers"]], fit["rms"], fitted), 3),
        "residual_rms_by_model": {name: round(100 * f["rms"] / fitted, 4) for name, f in fits.items()},
    }
    verdict = _judge(quality, fitted, given)
    quality.update(verdict.to_dict())
    return plain.MagFit(MagCalibration(b, strength * a, strength, quality), verdict, inliers, model)


def _judge(quality: dict, fitted: float, given) -> Verdict:
    """Observability verdict: yaw coverage, condition number, heading uncertainty, residuals, field."""
    verdict = Verdict()
    plain.check_field(verdict, fitted, given)
    if not quality["positive_definite"]:
        verdict.add(POOR, "the fitted soft iron is not positive definite (not an ellipsoid): the data do not "
                          "determine it")
    span = quality["yaw_span_deg"]
    if span < MIN_YAW_SPAN:
        verdict.add(POOR, f"the heading turned through only {span:.0f}°: the hard iron cannot be told from the "
                          f"earth field; turn through at least {MIN_YAW_SPAN:.0f}° (a full circle is best)")
    elif span < FULL_YAW_SPAN:
        verdict.add(FAIR, f"the heading turned through {span:.0f}°: drive or fly a full circle for a better fit")
    condition = quality["condition"]
    if condition > MAX_CONDITION:
        verdict.add(POOR, f"condition number {condition:.1e}: the attitudes flown do not separate the "
                          f"{quality['model']} soft iron from the hard iron")
    spread = quality["heading_std_deg"]
    if spread > HEADING_STD["fair"]:
        verdict.add(POOR, f"heading uncertainty ±{spread:.2f}° (1σ from the fit's covariance): the data do not "
                          f"determine the {quality['model']} fit; turn through more headings and tilts")
    elif spread > HEADING_STD["good"]:
        verdict.add(FAIR, f"heading uncertainty ±{spread:.2f}° (1σ from the fit's covariance)")
    attitude = quality["attitude_error_deg"]
    if attitude > MAX_ATTITUDE_ERROR:
        verdict.add(POOR, f"the attitude misses the field by {attitude:.1f}° RMS beyond the sensor noise: the "
                          f"field was disturbed or the gyroscope/accelerometer are wrong")
    elif attitude > GOOD_ATTITUDE_ERROR:
        verdict.add(FAIR, f"the 6D attitude misses the field by {attitude:.2f}° RMS beyond the sensor noise: the "
                          f"fit is good to about a degree of heading (calibrate the accelerometer and gyroscope "
                          f"first: -c)")
    correction = np.array(quality["accelerometer_offset"] + quality["gyroscope_bias"])
    if quality["imu_errors_fitted"] and not _plausible(correction):
        offset, bias = np.linalg.norm(correction[:3]), np.linalg.norm(correction[3:])
        verdict.add(POOR, f"the IMU errors the attitude would need (accelerometer offset {offset:.2g} m/s², "
                          f"gyroscope bias {np.degrees(bias):.2g} °/s) are beyond any MEMS sensor's: the attitude "
                          f"does not explain the field (magnetometer axes not the IMU's, or a disturbed field?)")
    held = [name for name, std, prior in zip(IMU_ERROR_NAMES, quality["imu_error_std"], quality["imu_prior_std"])
            if std > 0.5 * prior]
    if held:
        verdict.add(GOOD, f"the recording hardly determines the {', '.join(held)}: the data-sheet prior holds it "
                          f"(imu_prior_std)")
    if quality["model"] != "full":
        verdict.add(GOOD, f"the data show no more soft iron than the {quality['model']} model")
    rms = quality["residual_rms_percent"]
    if rms > 5:
        verdict.add(POOR, f"residuals are {rms:.1f} % of the field: the field changed during the recording "
                          f"(iron moved, motors or currents on?) or the attitude is wrong")
    elif rms > 2:
        verdict.add(FAIR, f"residuals are {rms:.1f} % of the field (noisy sensor, disturbed field or attitude "
                          f"errors)")
    share = quality["outliers"] / max(quality["fit_samples"], 1)
    if share > 0.2:
        verdict.add(POOR, f"{100 * share:.0f} % of the samples are outliers: the field was disturbed during "
                          f"the recording")
    return verdict
