"""Magnetometer calibration on synthetic ellipsoids with known hard and soft iron (closed-form truth)."""

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from imutool.calibration import coverage
from imutool.calibration.mag import (calibrate_mag, evaluation_rotations, fit_ellipsoid, fit_sphere,
                                     heading_errors_deg)
from conftest import run_imutool
from imutool.calibration import mag
from imutool.calibration.model import MagCalibration, load_calibration
from imutool.errors import ImutoolError
from imutool.simulate import SensorErrors, simulate

FIELD = 50.0
DIP = np.radians(60.0)
FIELD_NED = FIELD * np.array([np.cos(DIP), 0.0, np.sin(DIP)])
SOFT = np.array([[1.05, 0.04, -0.03], [0.04, 0.95, 0.02], [-0.03, 0.02, 1.0]])
HARD = np.array([20.0, -30.0, 10.0])
TRUTH = MagCalibration(HARD, SOFT, FIELD)


def raw_readings(rotations, soft=SOFT, hard=HARD, noise=0.5, outliers=0.0, seed=0):
    """raw = soft⁻¹ · Rᵀ field + hard + noise, with a share of 20–60 µT spikes in random directions."""
    rng = np.random.default_rng(seed)
    body = rotations.inv().apply(FIELD_NED)
    raw = np.linalg.solve(soft, body.T).T + hard + rng.normal(0, noise, body.shape)
    count = int(outliers * len(raw))
    index = rng.choice(len(raw), count, replace=False)
    spike = rng.normal(size=(count, 3))
    raw[index] += spike / np.linalg.norm(spike, axis=1)[:, None] * rng.uniform(20, 60, (count, 1))
    return raw


def band(n, tilt_deg, seed=1):
    """Yaw all round with roll and pitch within ±tilt_deg (a vehicle that cannot be turned over)."""
    rng = np.random.default_rng(seed)
    angles = np.column_stack([rng.uniform(0, 360, n), rng.uniform(-tilt_deg, tilt_deg, (n, 2))])
    return Rotation.from_euler("ZYX", angles, degrees=True)


def max_heading_error(calibration, tilt_deg=0.0, truth=TRUTH):
    return np.abs(heading_errors_deg(calibration, truth, FIELD_NED, evaluation_rotations(tilt_deg))).max()


def test_sphere_fit_is_exact_on_a_sphere():
    points = Rotation.random(200, random_state=1).apply([0, 0, 7.0]) + [1, -2, 3]
    centre, radius = fit_sphere(points)
    assert np.allclose(centre, [1, -2, 3]) and radius == pytest.approx(7.0)


def test_li_griffiths_recovers_an_exact_ellipsoid():
    w = np.array([[0.5, 0.05, 0.0], [0.05, 0.4, -0.03], [0.0, -0.03, 0.6]])
    units = Rotation.random(300, random_state=2).apply([1.0, 0, 0])
    points = np.linalg.solve(w, units.T).T + [3, 1, -2]   # |W (x - c)| = 1
    centre, fitted = fit_ellipsoid(points)
    assert np.allclose(centre, [3, 1, -2], atol=1e-8) and np.allclose(fitted, w, atol=1e-8)


def test_heading_error_of_a_known_hard_iron_error():
    """A hard-iron error δ along body y at level, yaw 0: the corrected field turns by atan(δ·s / H)."""
    delta = 1.0
    wrong = MagCalibration(HARD + np.linalg.solve(SOFT, [0, delta, 0]), SOFT, FIELD)
    level_north = Rotation.identity(1)
    error = heading_errors_deg(wrong, TRUTH, FIELD_NED, level_north)[0]
    assert abs(error) == pytest.approx(np.degrees(np.arctan(delta / (FIELD * np.cos(DIP)))), rel=1e-9)
    assert max_heading_error(TRUTH, 30) < 1e-9


def test_full_coverage_meets_the_targets():
    raw = raw_readings(Rotation.random(6000, random_state=3))
    fit = calibrate_mag(raw)
    cal = fit.calibration
    assert fit.model == "full" and fit.verdict.level == "good"
    assert np.linalg.norm(cal.hard_iron - HARD) <= 0.1
    assert max_heading_error(cal) <= 0.1
    assert max_heading_error(cal, 30) <= 0.15
    assert np.allclose(cal.soft_iron, cal.soft_iron.T)
    # soft iron equals the truth up to the field scale (fitted field = geometric mean radius)
    assert np.allclose(cal.soft_iron * FIELD / cal.field_strength, SOFT, atol=0.005)
    assert cal.quality["coverage_percent"] == 100.0
    assert cal.quality["residual_rms_percent"] == pytest.approx(100 * 0.5 / FIELD, rel=0.1)


def test_outliers_are_rejected_where_a_plain_fit_fails():
    raw = raw_readings(Rotation.random(6000, random_state=4), outliers=0.05, seed=4)
    fit = calibrate_mag(raw)
    assert max_heading_error(fit.calibration) <= 0.2
    assert 0.03 * len(raw) <= fit.quality["outliers"] <= 0.07 * len(raw)
    centre, w = fit_ellipsoid(raw)  # a plain algebraic fit on the same data is far off
    plain = MagCalibration(centre, w * FIELD, FIELD)
    assert max_heading_error(plain) > 1.0


def test_given_field_strength_scales_the_soft_iron():
    raw = raw_readings(Rotation.random(3000, random_state=5))
    cal = calibrate_mag(raw, field_strength=48.0).calibration
    assert cal.field_strength == 48.0
    assert np.linalg.norm(cal.apply(raw), axis=1).mean() == pytest.approx(48.0, rel=2e-3)


def test_partial_coverage_is_accurate_where_covered_or_refused():
    raw = raw_readings(band(3000, 20))
    fit = calibrate_mag(raw)
    if fit.verdict.accepted:
        assert max_heading_error(fit.calibration, 20) <= 1.5
    else:
        assert "coverage" in fit.verdict.summary() and "rotate about" in fit.verdict.summary()
    assert fit.quality["coverage_halves"]["-Z"] == 0.0


def test_partial_coverage_without_soft_iron_falls_back_and_says_so():
    clean = MagCalibration(HARD, np.eye(3), FIELD)
    raw = raw_readings(band(3000, 20), soft=np.eye(3))
    fit = calibrate_mag(raw)
    assert fit.model in ("hard-iron", "diagonal")
    assert fit.verdict.level == "fair" and "supports only" in fit.verdict.summary()
    assert max_heading_error(fit.calibration, 20, truth=clean) <= 0.5


def test_a_single_plane_of_rotation_is_not_a_confident_fit():
    rotations = Rotation.from_euler("Z", np.linspace(0, 360, 500, endpoint=False)[:, None], degrees=True)
    try:
        fit = calibrate_mag(raw_readings(rotations))
    except ImutoolError as exc:
        assert "rotate" in str(exc)
    else:
        assert not fit.verdict.accepted


def test_a_strong_field_is_flagged_as_a_magnet():
    raw = raw_readings(Rotation.random(2000, random_state=6)) * 3.6   # ≈ 180 µT
    fit = calibrate_mag(raw)
    assert not fit.verdict.accepted and "magnet" in fit.verdict.summary()


@pytest.mark.parametrize("factor, words", [(1000.0, "wrong --mag-unit"), (1e-3, "wrong --mag-unit")])
def test_wrong_units_are_errors(factor, words):
    with pytest.raises(ImutoolError, match=words):
        calibrate_mag(raw_readings(Rotation.random(500, random_state=7)) * factor)


@pytest.mark.parametrize("field", [0.0, 1e6, float("nan")])
def test_implausible_given_field_is_an_error(field):
    with pytest.raises(ImutoolError, match="not a plausible magnetic field"):
        calibrate_mag(raw_readings(Rotation.random(500, random_state=8)), field_strength=field)


def test_nan_samples_are_an_error_naming_the_time():
    raw = raw_readings(Rotation.random(500, random_state=9))
    raw[100, 1] = np.nan
    with pytest.raises(ImutoolError, match=r"NaN \(first at t = 1.000 s\)"):
        calibrate_mag(raw, time=np.arange(500) * 0.01)


def test_saturated_samples_are_an_error():
    rotations = Rotation.from_euler("ZY", np.column_stack([np.linspace(0, 720, 2000), np.linspace(-80, 80, 2000)]),
                                    degrees=True)
    raw = np.clip(raw_readings(rotations, noise=0.1), None, 55.0)
    with pytest.raises(ImutoolError, match="saturated"):
        calibrate_mag(raw)


def test_constant_readings_are_an_error():
    with pytest.raises(ImutoolError, match="every sample is the same"):
        calibrate_mag(np.zeros((100, 3)))


def test_equal_area_cells():
    units = Rotation.random(72000, random_state=10).apply([1.0, 0, 0])
    counts = coverage.cell_counts(units)
    assert counts.sum() == 72000 and abs(counts - 1000).max() < 150   # ≈ 4.5 σ of a Poisson count
    assert np.array_equal(coverage.cell_index(coverage.cell_centres()), np.arange(coverage.CELLS))
    upper = units[units[:, 2] > 0]
    summary = coverage.coverage(upper)
    assert summary["halves"]["-Z"] == 0.0 and summary["halves"]["+Z"] == 100.0 and summary["percent"] == 50.0
    assert "-Z half is empty" in coverage.advice(summary["halves"])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.6, 1.6), st.floats(-80, 80))
def test_any_exact_ellipsoid_is_recovered(seed, stretch, shift):
    """Random rotated, stretched ellipsoids (axis ratio up to 1.6) with any centre: fit and refine are exact."""
    rng = np.random.default_rng(seed)
    axes = Rotation.random(random_state=seed).as_matrix()
    w = axes @ np.diag([1.0, stretch, rng.uniform(0.8, 1.2)]) @ axes.T / 40.0
    centre = np.array([shift, -shift / 2, rng.uniform(-50, 50)])
    units = Rotation.random(400, random_state=seed + 1).apply([1.0, 0, 0])
    points = np.linalg.solve(w, units.T).T + centre
    fit = calibrate_mag(points)
    assert np.allclose(fit.calibration.hard_iron, centre, atol=1e-6)
    soft = fit.calibration.soft_iron / fit.calibration.field_strength
    assert np.allclose(soft, w, atol=1e-8) and fit.model == "full"


# ------------------------------------------------------------------------------ raw counts (issue 12)

TOMI = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "mag" / "tomisuarez2"
requires_tomi = pytest.mark.skipif(not (TOMI / "noisy_raw_data.csv").exists(), reason="../shared/realdata absent")


def tomi_counts():
    """The QMC5883L log (counts) without its preamble ("Fs,50.00", "Initialization time,60", header)."""
    return np.loadtxt(TOMI / "noisy_raw_data.csv", delimiter=",", skiprows=3)


def test_counts_are_fitted_in_counts_and_scaled_to_the_given_field():
    """A simulated sensor reading 10.9 counts per µT (HMC5883L gain 1090/G): the counts fit equals the µT fit."""
    sim = simulate("mag-dance", seed=3, duration=30, errors=SensorErrors(mag_noise=0.5))
    truth = sim.calibration.magnetometer
    counts = sim.recording.mag * 10.9
    fit = mag.calibrate_mag(counts, field_strength=50.0, unit="counts")
    cal = fit.calibration
    assert fit.verdict.level == "good" and cal.quality["unit"] == "counts"
    assert np.allclose(cal.hard_iron, truth.hard_iron * 10.9, atol=0.1 * 10.9)
    gain = 10.9 * np.linalg.det(sim.errors.mag_soft_iron) ** (1 / 3)     # the soft iron's mean scale too
    assert cal.quality["counts_per_uT"] == pytest.approx(gain, rel=0.005)
    norms = np.linalg.norm(cal.apply(counts), axis=1)
    assert np.sqrt(np.mean((norms - 50.0) ** 2)) < 0.015 * 50.0      # 0.5 µT noise: 1 % of the field
    with pytest.raises(ImutoolError, match="give --field-strength"):
        mag.calibrate_mag(counts, unit="counts")


@requires_tomi
def test_real_qmc5883l_counts_match_the_reference_fit(tmp_path):
    """The log's own reference (Dorveaux LS, unit sphere: u = A m + B): the same centre and the same metric
    AᵀA up to scale (the reference is not symmetric, so only AᵀA is comparable), loosely."""
    counts = tomi_counts()
    reference = np.loadtxt(TOMI / "REFERENCE_paramters_mag.csv")
    a, b = reference[:9].reshape(3, 3), reference[9:]
    centre = -np.linalg.solve(a, b)
    path = tmp_path / "qmc.csv"
    lines = ["time,ax,ay,az,gx,gy,gz,mx,my,mz"] + [f"{k / 50:.2f},,,,,,,{x:g},{y:g},{z:g}"
                                                   for k, (x, y, z) in enumerate(counts)]
    path.write_text("\n".join(lines) + "\n")
    refused = run_imutool("calibrate", "mag", path, "--field-strength", "50")
    assert refused.returncode == 1 and "--mag-unit counts" in refused.stderr
    out = tmp_path / "cal.yaml"
    proc = run_imutool("calibrate", "mag", path, "--mag-unit", "counts", "--field-strength", "50", "--force",
                       "-o", out)
    assert proc.returncode == 0, proc.stderr
    cal = load_calibration(out).magnetometer          # poor (6 % residuals: the log is noisy), written by --force
    assert np.linalg.norm(cal.hard_iron - centre) < 0.005 * np.linalg.norm(centre)
    ours, theirs = cal.soft_iron.T @ cal.soft_iron, a.T @ a
    assert np.allclose(ours / np.linalg.det(ours) ** (1 / 3), theirs / np.linalg.det(theirs) ** (1 / 3), atol=0.02)


def test_force_lets_a_field_in_the_wrong_unit_through_with_a_poor_verdict():
    """Samples in mG read as µT (10× too large): an error, unless --force (then poor, scaled to the given field)."""
    sim = simulate("mag-dance", seed=4, duration=30)
    big = sim.recording.mag * 25.0
    with pytest.raises(ImutoolError, match="not a magnetic field in µT"):
        mag.calibrate_mag(big)
    fit = mag.calibrate_mag(big, field_strength=48.0, force=True)
    assert fit.verdict.level == "poor" and fit.calibration.field_strength == 48.0
    norms = np.linalg.norm(fit.calibration.apply(big), axis=1)
    assert np.sqrt(np.mean((norms - 48.0) ** 2)) < 0.015 * 48.0
