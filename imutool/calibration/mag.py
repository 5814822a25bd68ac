"""Magnetometer calibration: hard iron b and symmetric soft iron A with corrected = A (raw − b), µT.

Pipeline (all on points centred and scaled to unit size, for conditioning):

1. linear sphere fit (start, and coverage of the sphere);
2. Li & Griffiths (2004) ellipsoid-specific least squares (a quadric constrained to be an ellipsoid);
3. geometric refinement with ``scipy.optimize.least_squares`` and a Huber loss; the residual is the radial
   distance from the ellipsoid measured in raw space, |d| (1 − 1/|W d|) with d = raw − b;
4. outlier rejection (median absolute deviation of the residuals) and a refit on the inliers.

The model is chosen by coverage and by the parameters' standard errors: ``full`` (b + symmetric A),
``diagonal`` (b + per-axis scale) or ``hard-iron`` (b only, A = scalar), so poor coverage gives a fit with
fewer, well-determined parameters instead of a confident wrong matrix. A is scaled so |corrected| equals
the field strength (given, or the fitted one: the geometric mean of the ellipsoid's semi-axes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from imutool.calibration import coverage as cov
from imutool.calibration.model import MagCalibration
from imutool.calibration.quality import FAIR, GOOD, POOR, Verdict, check_samples, check_saturation, robust_sigma
from imutool.errors import ImutoolError

MODELS = ("full", "diagonal", "hard-iron")
MIN_SAMPLES = 50
#: Standard error (degrees) of the corrected field direction over the covered samples, per verdict.
DIRECTION_STD = {"good": 0.1, "fair": 0.2}
OUTLIER_SIGMAS = 4.0
EARTH_FIELD = (15.0, 95.0)   # µT, what a compass can expect (ArduPilot's accepted range)
FIELD_LIMITS = (1.0, 1000.0)  # µT, beyond this the units are wrong
MIN_SPREAD = 8.0              # µT RMS about the mean: less means the device hardly turned


@dataclass
class MagFit:
    """A magnetometer fit: the calibration, the verdict, which samples were inliers and the model used."""
    calibration: MagCalibration
    verdict: Verdict
    inliers: np.ndarray
    model: str

    @property
    def quality(self) -> dict:
        return self.calibration.quality


# ----------------------------------------------------------------------------------------------- algebraic fits

def fit_sphere(points) -> tuple[np.ndarray, float]:
    """Linear least-squares sphere |x − c| = r: returns (c, r)."""
    p = np.asarray(points, float)
    design = np.column_stack([2 * p, np.ones(len(p))])
    solution, *_ = np.linalg.lstsq(design, np.einsum("ij,ij->i", p, p), rcond=None)
    centre = solution[:3]
    return centre, float(np.sqrt(max(solution[3] + centre @ centre, 0.0)))


def fit_ellipsoid(points) -> tuple[np.ndarray, np.ndarray]:
    """Li & Griffiths (2004) ellipsoid-specific fit; returns (c, W) with the ellipsoid |W (x − c)| = 1.

    Quadric a x² + b y² + c z² + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z + d = 0 under the constraint
    4J − I² = 1 (k = 4), solved as the eigenvector of C⁻¹(S11 − S12 S22⁻¹ S21) with a positive eigenvalue.
    """
    p = np.asarray(points, float)
    x, y, z = p.T
    design = np.column_stack([x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z,
                              np.ones(len(p))])
    s = design.T @ design
    s11, s12, s22 = s[:6, :6], s[:6, 6:], s[6:, 6:]
    constraint = np.zeros((6, 6))
    constraint[:3, :3] = [[-1, 1, 1], [1, -1, 1], [1, 1, -1]]
    constraint[3:, 3:] = -4 * np.eye(3)
    try:
        s22_s21 = np.linalg.solve(s22, s12.T)
        values, vectors = np.linalg.eig(np.linalg.solve(constraint, s11 - s12 @ s22_s21))
    except np.linalg.LinAlgError:
        raise ImutoolError("magnetometer: the samples do not span an ellipsoid (rotate the device "
                           "about all three axes)") from None
    values = values.real
    if not np.any(values > 0):
        raise ImutoolError("magnetometer: no ellipsoid fits the samples (rotate about all three axes)")
    v1 = vectors[:, np.argmax(values)].real
    v2 = -s22_s21 @ v1
    a, b, c, f, g, h = v1
    quadric = np.array([[a, h, g], [h, b, f], [g, f, c]])
    linear, const = v2[:3], v2[3]
    centre = -np.linalg.solve(quadric, linear)
    quadric = quadric / (centre @ quadric @ centre - const)
    eigen, basis = np.linalg.eigh(quadric)
    if np.any(eigen <= 0):
        raise ImutoolError("magnetometer: the fitted surface is not an ellipsoid (rotate about all three axes)")
    return centre, (basis * np.sqrt(eigen)) @ basis.T


# -------------------------------------------------------------------------------------- geometric refinement

_BASIS = {
    "full": [np.diag([1.0, 0, 0]), np.diag([0, 1.0, 0]), np.diag([0, 0, 1.0]),
             np.array([[0, 1.0, 0], [1, 0, 0], [0, 0, 0]]), np.array([[0, 0, 1.0], [0, 0, 0], [1, 0, 0]]),
             np.array([[0, 0, 0], [0, 0, 1.0], [0, 1, 0]])],
    "diagonal": [np.diag([1.0, 0, 0]), np.diag([0, 1.0, 0]), np.diag([0, 0, 1.0])],
    "hard-iron": [np.eye(3)],
}


def _pack(model, centre, w):
    if model == "full":
        shape = [w[0, 0], w[1, 1], w[2, 2], w[0, 1], w[0, 2], w[1, 2]]
    elif model == "diagonal":
        shape = np.diag(w).tolist()
    else:
        shape = [float(np.linalg.det(w)) ** (1 / 3)]
    return np.concatenate([centre, shape])


def _unpack(model, theta):
    w = sum(value * basis for value, basis in zip(theta[3:], _BASIS[model]))
    return theta[:3], w


def radial_residuals(points, centre, w) -> np.ndarray:
    """Raw-space radial distance of each point from the ellipsoid |W (x − c)| = 1 (positive outside)."""
    d = np.asarray(points, float) - centre
    return np.linalg.norm(d, axis=1) * (1.0 - 1.0 / np.linalg.norm(d @ w, axis=1))


#: For each model, the (row, column) pairs of the symmetric matrix entries its shape parameters set.
_ENTRIES = {"full": [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)], "diagonal": [(0, 0), (1, 1), (2, 2)]}


def _residuals_and_jacobian(theta, points, model):
    centre, w = _unpack(model, theta)
    d = points - centre
    u = d @ w
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    n = np.sqrt(np.einsum("ij,ij->i", u, u))
    residual = length * (1.0 - 1.0 / n)
    jac = np.empty((len(points), len(theta)))
    factor = length / n ** 3
    jac[:, :3] = -(d / length[:, None]) * (1.0 - 1.0 / n)[:, None] - factor[:, None] * (u @ w)
    if model == "hard-iron":
        jac[:, 3] = factor * np.einsum("ij,ij->i", u, d)
    else:
        for k, (i, j) in enumerate(_ENTRIES[model]):   # ∂n/∂W_ij · n = u_i d_j + u_j d_i (i ≠ j)
            jac[:, 3 + k] = factor * (u[:, i] * d[:, j] + (u[:, j] * d[:, i] if i != j else 0.0))
    return residual, jac


def polish(points, centre, w, model: str = "full", steps: int = 4, weights=None):
    """Gauss–Newton steps with backtracking on outlier-free points (normal equations: fast for 10⁵ points).

    ``weights`` (N,): of each point's squared residual (None: 1). Returns (c, W, J); a step is taken only
    when it lowers the (weighted) sum of squared residuals.
    """
    root = 1.0 if weights is None else np.sqrt(np.asarray(weights, float))
    theta = _pack(model, centre, w)

    def weighted(theta):
        residual, jac = _residuals_and_jacobian(theta, points, model)
        return residual * root, jac * (root if weights is None else root[:, None])

    residual, jac = weighted(theta)
    cost = residual @ residual
    for _ in range(steps):
        step = np.linalg.lstsq(jac.T @ jac, -jac.T @ residual, rcond=1e-12)[0]
        if not np.all(np.isfinite(step)):
            break
        for _ in range(8):
            trial = theta + step
            trial_residual = radial_residuals(points, *_unpack(model, trial)) * root
            trial_cost = trial_residual @ trial_residual
            if np.isfinite(trial_cost) and trial_cost < cost:
                break
            step = step / 4
        else:
            break
        improvement = (cost - trial_cost) / cost
        theta, cost = trial, trial_cost
        residual, jac = weighted(theta)
        if improvement < 1e-9:
            break
    centre, w = _unpack(model, theta)
    return centre, w, jac


def refine(points, centre, w, model: str = "full", f_scale: float | None = None):
    """Geometric least squares (Huber loss with scale ``f_scale``) from a start (c, W); returns (c, W, J).

    ``J`` is the Jacobian of the residuals at the solution (for standard errors).
    """
    from scipy.optimize import least_squares

    points = np.asarray(points, float)
    cache = {}

    def fun(theta):
        cache["r"], cache["j"] = _residuals_and_jacobian(theta, points, model)
        cache["theta"] = theta
        return cache["r"]

    def jac(theta):
        if cache.get("theta") is not theta:
            fun(theta)
        return cache["j"]

    theta0 = _pack(model, centre, w)
    kwargs = {"loss": "huber", "f_scale": f_scale} if f_scale else {}
    result = least_squares(fun, theta0, jac=jac, method="trf", x_scale="jac", max_nfev=100, **kwargs)
    centre, w = _unpack(model, result.x)
    return centre, w, result.jac


def _start(points, model):
    """Algebraic start for ``model``: the ellipsoid fit for full/diagonal, the sphere fit for hard iron."""
    if model == "hard-iron":
        centre, radius = fit_sphere(points)
        return centre, np.eye(3) / radius
    centre, w = fit_ellipsoid(points)
    if model == "diagonal":
        w = np.diag(np.sqrt(np.diag(w @ w)))
    return centre, w


def _robust_fit(points, model, simpler=None, subsample: int = 5000):
    """Fit ``model``; returns (c, W, inlier mask, J at the inliers, residual RMS).

    The start is the algebraic fit, or the solution of a ``simpler`` nested model (c, W) when that fits
    the points better (so a richer model never ends worse than a simpler one). The robust rounds (Huber
    fit, MAD rejection, refit) run on at most ``subsample`` evenly spaced points; then every sample is
    classified by MAD and Gauss–Newton polishes the fit on all inliers.
    """
    part = points[:: -(-len(points) // subsample)]
    starts = [simpler] if simpler is not None else []
    try:
        starts.append(_start(part, model))
    except ImutoolError:
        if not starts:
            raise
    scores = [np.median(np.abs(radial_residuals(part, c, w))) for c, w in starts]
    centre, w = starts[int(np.argmin(scores))]
    residuals = radial_residuals(part, centre, w)
    sigma = robust_sigma(residuals)
    for round_ in range(2):
        inliers = _inlier_mask(residuals, sigma)
        centre, w, _ = refine(part[inliers], centre, w, model, f_scale=max(1.5 * sigma, 1e-9))
        residuals = radial_residuals(part, centre, w)
        sigma = robust_sigma(residuals[inliers])
    inliers = _inlier_mask(radial_residuals(points, centre, w), sigma)
    centre, w, jac = polish(points[inliers], centre, w, model)
    residuals = radial_residuals(points[inliers], centre, w)
    return centre, w, inliers, jac, float(np.sqrt(np.mean(residuals ** 2)))


def _inlier_mask(residuals, sigma):
    centred = np.abs(residuals - np.median(residuals))
    return centred <= OUTLIER_SIGMAS * max(sigma, 1e-9)


def _uncertainty(points, inliers, centre, w, jac, rms, model):
    """Standard errors from the Jacobian: (direction std in degrees over the covered samples, condition).

    The parameter covariance rms² (JᵀJ)⁻¹ is propagated to the direction of each corrected sample:
    this is how far the calibrated field direction can be off where the device was actually turned.
    """
    normal = jac.T @ jac
    if not np.all(np.isfinite(normal)):
        return float("inf"), float("inf")
    column = np.sqrt(np.diag(normal))
    condition = float(np.linalg.cond(normal / np.outer(column, column)))
    try:
        covariance = rms ** 2 * np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    sample = points[inliers][:: max(1, int(inliers.sum()) // 2000)]
    d = sample - centre
    c = d @ w
    length = np.linalg.norm(c, axis=1)
    u = c / length[:, None]
    dc = np.empty((len(d), 3, len(jac[0])))
    dc[:, :, :3] = -w
    for k, basis in enumerate(_BASIS[model]):
        dc[:, :, 3 + k] = d @ basis
    project = np.eye(3) - u[:, :, None] * u[:, None, :]
    g = np.einsum("nij,njk->nik", project, dc) / length[:, None, None]
    variance = np.einsum("nik,kl,nil->n", g, covariance, g)
    return float(np.degrees(np.sqrt(np.mean(variance)))), condition


# ------------------------------------------------------------------------------------------------- pipeline

def calibrate_mag(mag, field_strength: float | None = None, time=None, model: str = "auto", unit: str = "uT",
                  force: bool = False, means=None) -> MagFit:
    """Calibrate from raw magnetometer samples ``mag`` (N, 3) µT at ``time`` (N,) s (optional).

    ``field_strength`` (µT) scales the soft iron so |corrected| equals it; by default the fitted field.
    ``model`` is "auto" (best supported by the data), or one of :data:`MODELS` to force it.
    ``unit="counts"``: ``mag`` is in raw sensor counts; the fit runs in counts and the soft iron maps counts
    to µT with |corrected| = ``field_strength`` (required); the hard iron stays in counts.
    ``force``: samples that do not look like a field in µT give a poor verdict instead of an error.
    ``means``: (mean (K, 3), count (K,), weight (K,)) of every recorded sample in small cubes, when ``mag``
    is a subset of them (:mod:`imutool.calibration.subset`): the chosen fit is polished on those means.
    Raises :class:`ImutoolError` for unusable input; a poor fit comes back with ``verdict.level == "poor"``.
    """
    if model != "auto" and model not in MODELS:
        raise ImutoolError(f"unknown magnetometer model {model!r} (choose from auto, {', '.join(MODELS)})")
    if unit not in ("uT", "counts"):
        raise ImutoolError(f"magnetometer unit must be 'uT' or 'counts', got {unit!r}")
    if unit == "counts":
        return _in_counts(mag, field_strength, time, model, means)
    raw, shift, size = _checked(mag, time, field_strength, force)
    points = (raw - shift) / size

    fits = {}

    def attempt(name, simpler=None):
        try:
            centre, w, inliers, jac, rms = _robust_fit(points, name, simpler)
        except ImutoolError:
            if model != "auto":
                raise
            return
        if not np.all(np.isfinite(w)) or np.linalg.eigvalsh((w + w.T) / 2).min() <= 0:
            if model != "auto":
                raise ImutoolError(f"magnetometer: the {name} fit is not an ellipsoid (rotate about all three "
                                   f"axes)")
            return
        direction_std, condition = _uncertainty(points, inliers, centre, w, jac, rms, name)
        if name not in fits or rms < fits[name][3]:
            fits[name] = (centre, w, inliers, rms, direction_std, condition)

    if model != "auto":
        attempt(model)
    else:
        attempt("full")
        if "full" not in fits or fits["full"][4] > DIRECTION_STD["good"]:
            # not well determined: fit the nested models, each started from the simpler one's solution
            for name, simpler in (("hard-iron", None), ("diagonal", "hard-iron"), ("full", "diagonal")):
                attempt(name, fits[simpler][:2] if simpler in fits else None)
    if not fits:
        raise ImutoolError("magnetometer: no ellipsoid or sphere fits the samples (rotate the device about "
                           "all three axes)")
    name = _choose(fits) if model == "auto" else model
    if means is not None:
        fits[name] = _polished(fits[name], means, shift, size, name)
    return _result(raw, shift, size, name, fits, field_strength, force)


def _polished(fit, means, shift, size, model):
    """``fit`` polished on the cube ``means`` (µT, with counts and weights) within the inlier band of its
    ellipsoid (a cube's mean is pulled towards the cube's own centre, within the noise, so the band is the
    samples' one)."""
    centre, w, inliers, rms, *rest = fit
    points, weights = (means[0] - shift) / size, means[2]
    residuals = radial_residuals(points, centre, w)
    keep = np.abs(residuals - np.median(residuals)) <= OUTLIER_SIGMAS * max(rms, 1e-9)
    if keep.sum() > 3 * len(_BASIS[model]) + 9:
        centre, w, _ = polish(points[keep], centre, w, model, steps=8, weights=weights[keep])
    return (centre, w, inliers, rms, *rest)


def _in_counts(mag, field_strength, time, model, means=None) -> MagFit:
    """The fit on counts scaled to µT by ``field_strength`` / (sphere-fit radius), expressed back in counts:
    corrected = S (k·raw − k·h) = (k S)(raw − h)."""
    if field_strength is None:
        raise ImutoolError("magnetometer in counts: give --field-strength (the local field in µT, e.g. from a "
                           "world magnetic model calculator) to scale the counts")
    raw = check_samples(mag, "magnetometer", time, minimum=MIN_SAMPLES)
    _, radius = fit_sphere(raw)
    if not radius > 0:
        raise ImutoolError("magnetometer: the samples do not span a sphere (rotate the device about all axes)")
    per_count = field_strength / radius
    if means is not None:
        means = (means[0] * per_count, *means[1:])
    fit = calibrate_mag(raw * per_count, field_strength, time, model, means=means)
    cal = fit.calibration
    counts = cal.quality["fitted_field"] / per_count          # the ellipsoid's mean semi-axis, counts
    cal.quality.update(unit="counts", fitted_field_counts=round(counts, 4),
                       counts_per_uT=round(counts / field_strength, 6))
    fit.calibration = MagCalibration(cal.hard_iron / per_count, cal.soft_iron * per_count, cal.field_strength,
                                     cal.quality)
    return fit


def _checked(mag, time, field_strength, force=False):
    """(raw, mean, RMS spread about it) after the input checks shared by the fits; ``force`` lets samples
    that are not a field in µT through (the verdict then says so)."""
    if field_strength is not None:
        _check_given_field(field_strength)
    raw = check_samples(mag, "magnetometer", time, minimum=MIN_SAMPLES)
    check_saturation(raw, "magnetometer", "µT", time)
    shift = raw.mean(axis=0)
    size = float(np.sqrt(np.mean(np.sum((raw - shift) ** 2, axis=1))))
    if size <= 1e-9 * max(1.0, float(np.abs(shift).max())):
        raise ImutoolError("magnetometer: every sample is the same: is the sensor connected and was the "
                           "device rotated?")
    if float(np.median(np.linalg.norm(raw, axis=1))) < FIELD_LIMITS[0] and not force:
        raise ImutoolError(f"magnetometer: the samples are below {FIELD_LIMITS[0]:g} µT, not a magnetic field in "
                           f"µT: wrong --mag-unit? (raw counts: --mag-unit counts --field-strength µT; "
                           f"--force fits them anyway)")
    if size < MIN_SPREAD:
        raise ImutoolError(f"magnetometer: the samples span only {size:.1f} µT (RMS about their mean): the device "
                           f"hardly turned; rotate it through all orientations (slow figure-eights)")
    return raw, shift, size


def _choose(fits) -> str:
    """The full model when it is well determined; else the simplest model that fits as well as it does.

    "As well" is an F-test: the simpler model's residual variance may exceed the full model's by no more
    than chance allows for its Δp fewer parameters over N inliers (4·Δp/N), plus 0.1 %.
    """
    if "full" not in fits or fits["full"][4] <= DIRECTION_STD["good"]:
        return "full" if "full" in fits else next(iter(fits))
    full_var, count = fits["full"][3] ** 2, int(fits["full"][2].sum())
    for name in ("hard-iron", "diagonal"):
        if name not in fits:
            continue
        extra = 9 - (4 if name == "hard-iron" else 6)
        if (fits[name][3] ** 2 <= full_var * (1 + 4 * extra / count + 1e-3)
                and fits[name][4] <= DIRECTION_STD["fair"]):
            return name
    return "full"


def _check_given_field(field_strength):
    low, high = FIELD_LIMITS
    if not np.isfinite(field_strength) or not low <= field_strength <= high:
        raise ImutoolError(f"field strength {field_strength:g} µT is not a plausible magnetic field "
                           f"(Earth's is 25–65 µT; give it in µT)")


def _result(raw, shift, size, model, fits, given, force=False) -> MagFit:
    centre, w, inliers, rms, direction_std, condition = fits[model]
    hard_iron = shift + size * centre
    w_raw = w / size
    fitted = float(np.linalg.det(w_raw)) ** (-1 / 3)
    low, high = FIELD_LIMITS
    if not low <= fitted <= high and not force:
        raise ImutoolError(f"magnetometer: the fitted field is {fitted:.3g} µT, not a magnetic field in µT: "
                           f"wrong --mag-unit? (raw counts: --mag-unit counts --field-strength µT; --force fits "
                           f"them anyway)")
    strength = float(given) if given is not None else fitted
    soft_iron = strength * w_raw
    corrected = (raw[inliers] - hard_iron) @ soft_iron.T
    norms = np.linalg.norm(corrected, axis=1)
    residual_percent = float(100 * np.sqrt(np.mean((norms - strength) ** 2)) / strength)
    covered = cov.coverage(corrected / norms[:, None])
    quality = {
        "model": model,
        "samples": int(len(raw)),
        "outliers": int((~inliers).sum()),
        "residual_rms_percent": round(residual_percent, 4),
        "coverage_percent": round(covered["percent"], 1),
        "coverage_halves": {k: round(v, 1) for k, v in covered["halves"].items()},
        "fitted_field": round(fitted, 4),
        "direction_std_deg": round(direction_std, 4),
        "condition": round(condition, 2),
        "residual_rms_by_model": {name: round(100 * fit[3] * size / fitted, 4) for name, fit in fits.items()},
    }
    verdict = _judge(quality, fitted, given)
    quality.update(verdict.to_dict())
    return MagFit(MagCalibration(hard_iron, soft_iron, strength, quality), verdict, inliers, model)


def check_field(verdict: Verdict, fitted: float, given) -> None:
    """Add to ``verdict`` when the fitted field (µT) is not Earth's or disagrees with the ``given`` one."""
    low, high = EARTH_FIELD
    if not low <= fitted <= high:
        verdict.add(POOR, f"field {fitted:.0f} µT: a magnet or iron nearby, or the wrong --mag-unit? "
                          f"(Earth's field is 25–65 µT)")
    if given is not None and abs(fitted - given) > 0.25 * given:
        verdict.add(FAIR, f"the fitted field {fitted:.1f} µT differs from the given {given:.1f} µT by more "
                          f"than 25 %: check the units and the local field value")


def _judge(quality: dict, fitted: float, given) -> Verdict:
    """Verdict with reasons a person can act on."""
    verdict = Verdict()
    check_field(verdict, fitted, given)
    advice = cov.advice(quality["coverage_halves"])
    covered = f"coverage {quality['coverage_percent']:.0f} %"
    model = quality["model"]
    if model == "diagonal":
        verdict.add(FAIR, f"{covered} supports only a diagonal soft iron (the data show no cross-axis terms)"
                    + (f"; {advice}" if advice else ""))
    elif model == "hard-iron":
        verdict.add(FAIR, f"{covered} supports only the hard iron (the data show no soft iron)"
                    + (f"; {advice}" if advice else ""))
    spread = quality["direction_std_deg"]
    if spread > DIRECTION_STD["fair"]:
        verdict.add(POOR, f"{covered} leaves the fit undetermined (direction uncertainty ±{spread:.2f}°): "
                    + (advice or "rotate the device about all three axes"))
    elif spread > DIRECTION_STD["good"]:
        verdict.add(FAIR, f"{covered}: the fit holds for the attitudes covered (direction uncertainty "
                          f"±{spread:.2f}°)" + (f"; for a better fit {advice}" if advice else ""))
    rms = quality["residual_rms_percent"]
    if rms > 5:
        verdict.add(POOR, f"residuals are {rms:.1f} % of the field: the field changed during the recording "
                          f"(iron moved, motors or currents on?) or the sensor is very noisy")
    elif rms > 2:
        verdict.add(FAIR, f"residuals are {rms:.1f} % of the field (noisy sensor or a disturbed field)")
    share = quality["outliers"] / quality["samples"]
    if share > 0.2:
        verdict.add(POOR, f"{100 * share:.0f} % of the samples are outliers: the field was disturbed "
                          f"(magnet, motor, steel) during the recording")
    elif share > 0.01:
        verdict.add(GOOD, f"{quality['outliers']} outliers ({100 * share:.1f} %) ignored")
    return verdict


# ---------------------------------------------------------------------------------------------- evaluation

def heading_errors_deg(calibration: MagCalibration, truth: MagCalibration, field_ned, rotations) -> np.ndarray:
    """Heading error (degrees, signed) of ``calibration`` at each orientation in ``rotations``.

    For each body→NED rotation R (a scipy ``Rotation`` of K orientations) the exact raw reading is made
    from the true correction ``truth`` (raw = truth.soft_iron⁻¹ · Rᵀ field_ned + truth.hard_iron, no noise),
    corrected with ``calibration``, levelled with the *true* roll and pitch, and its heading
    atan2(−m_y, m_x) compared with the true yaw. Tilt-compensation uses the truth so that only the
    magnetometer calibration is measured.
    """
    from scipy.spatial.transform import Rotation

    field_ned = np.asarray(field_ned, float)
    body = rotations.inv().apply(field_ned) * (truth.field_strength / np.linalg.norm(field_ned))
    raw = np.linalg.solve(truth.soft_iron, body.T).T + truth.hard_iron
    corrected = calibration.apply(raw)
    yaw, pitch, roll = rotations.as_euler("ZYX").T
    levelled = Rotation.from_euler("ZYX", np.column_stack([np.zeros_like(yaw), pitch, roll])).apply(corrected)
    heading = np.arctan2(-levelled[:, 1], levelled[:, 0])
    return np.degrees((heading - yaw + np.pi) % (2 * np.pi) - np.pi)


def evaluation_rotations(tilt_deg: float = 0.0, step_deg: float = 10.0):
    """Orientations for :func:`heading_errors_deg`: yaw 0…360° in ``step_deg`` at roll/pitch ±``tilt_deg``."""
    from scipy.spatial.transform import Rotation

    yaw = np.arange(0.0, 360.0, step_deg)
    tilts = [(0.0, 0.0)] if tilt_deg == 0 else [(tilt_deg, 0), (-tilt_deg, 0), (0, tilt_deg), (0, -tilt_deg)]
    angles = [(y, p, r) for r, p in tilts for y in yaw]
    return Rotation.from_euler("ZYX", angles, degrees=True)
