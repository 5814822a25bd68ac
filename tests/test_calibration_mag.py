"""Magnetometer calibration on synthetic ellipsoids with known hard and soft iron (closed-form truth)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from imutool.calibration import coverage
from imutool.calibration.mag import (calibrate_mag, evaluation_rotations, fit_ellipsoid, fit_sphere,
                                     heading_errors_deg)
from imutool.calibration.model import MagCalibration
from imutool.errors import ImutoolError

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
