"""Magnetic environments and gyroscope drift of the simulator against physics: the field at the device's
position turned into the sensor frame by the true orientation, a body-fixed magnet, a linear bias drift."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imutool.errors import ImutoolError
from imutool.simulate import SCENARIOS, SensorErrors, simulate
from imutool.simulate import sensors
from test_simulate import angle_between, integrate_rk4


def body_from_earth(quat, vectors):
    """R(q)ᵀ v for body→earth quaternions (w, x, y, z), by scipy."""
    return Rotation.from_quat(np.asarray(quat)[:, [1, 2, 3, 0]]).apply(np.array(vectors, float), inverse=True)


def angle_deg(a, b):
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_position_is_the_double_integral_of_the_acceleration(scenario):
    sim = simulate(scenario, duration=None if scenario == "six-pose" else 20.0, rate=200.0, seed=4,
                   errors=SensorErrors.ideal())
    dt = 1e-3
    t = np.arange(0, sim.trajectory.duration, dt)
    position = sim.trajectory.positions(t)
    second_difference = (position[2:] - 2 * position[1:-1] + position[:-2]) / dt ** 2
    assert np.abs(second_difference - sim.trajectory.acceleration(t[1:-1])).max() < 2e-3


def test_an_attached_magnet_is_a_body_fixed_offset_from_its_time_on():
    magnet = np.array([20.0, -30.0, 25.0])
    sim = simulate("random", duration=20, seed=2, errors=SensorErrors.ideal(mag_attached=magnet, mag_attached_at=7.5))
    rec = sim.recording
    earth = body_from_earth(sim.truth.quat, np.broadcast_to(sim.earth_field, (len(rec), 3)))
    after = rec.mag_time >= 7.5
    assert np.allclose(rec.mag[~after], earth[~after], atol=1e-9)
    assert np.allclose(rec.mag[after] - earth[after], magnet, atol=1e-9)
    assert np.array_equal(sim.mag_disturbed, after)
    default = simulate("random", duration=20, seed=2, errors=SensorErrors.ideal(mag_attached=magnet))
    assert np.array_equal(default.mag_disturbed, default.recording.mag_time >= 10.0)   # mid-recording


def test_an_attached_magnet_goes_through_the_soft_iron_like_any_field_at_the_sensor():
    errors = SensorErrors.ideal(mag_attached=(0, 40.0, 0), mag_attached_at=0.0, mag_hard_iron=(5, 6, 7),
                                mag_soft_iron=np.diag([1.1, 0.9, 1.0]))
    sim = simulate("static", duration=1, seed=0, errors=errors)
    field = body_from_earth(sim.truth.quat[:1], sim.earth_field[None])[0] + (0, 40, 0)
    assert np.allclose(sim.recording.mag, np.diag([1.1, 0.9, 1.0]) @ field + (5, 6, 7), atol=1e-9)


def test_indoor_field_turns_the_earth_field_by_at_most_the_angle_and_depends_on_position_only():
    errors = SensorErrors.ideal(mag_indoor_deg=15.0, mag_indoor_wavelength=3.0)
    walk = simulate("walk", duration=60, seed=5, errors=errors)
    world = walk.mag_world
    assert np.allclose(np.linalg.norm(world, axis=1), 50.0)
    deviation = angle_deg(world, np.broadcast_to(walk.earth_field, world.shape))
    assert deviation.max() <= 15.0 + 1e-9 and np.ptp(deviation) > 5.0          # it varies along the walk
    assert np.allclose(walk.recording.mag, body_from_earth(walk.truth.quat, world), atol=1e-9)
    still = walk.still[: len(world)]                                            # walk starts standing: one place
    assert still.sum() > 50 and np.ptp(world[still], axis=0).max() < 1e-9
    loop = simulate("figure8", duration=24, rate=50, seed=1, errors=errors, period=8.0)
    one_period = 8 * 50                                                         # the same places every loop
    assert np.abs(loop.mag_world[one_period:] - loop.mag_world[:-one_period]).max() < 1e-6
    assert np.ptp(angle_deg(loop.mag_world, np.broadcast_to(loop.earth_field, loop.mag_world.shape))) > 1.0


def test_indoor_field_in_enu_is_the_ned_field_in_enu():
    errors = SensorErrors.ideal(mag_indoor_deg=10.0)
    ned, enu = (simulate("walk", duration=15, seed=3, errors=errors, frame=f) for f in ("ned", "enu"))
    assert np.allclose(enu.mag_world, ned.mag_world[:, [1, 0, 2]] * (1, 1, -1))
    assert np.allclose(enu.recording.mag, ned.recording.mag)


def test_gyro_drift_is_linear_and_the_corrected_gyro_still_integrates_to_the_truth():
    drift, bias0 = np.array([1e-3, -2e-3, 5e-4]), np.array([0.02, -0.01, 0.03])
    sim = simulate("random", duration=10, rate=1000, seed=1,
                   errors=SensorErrors.ideal(gyro_bias=bias0, gyro_bias_drift=drift))
    t = sim.recording.time[:, None]
    assert np.allclose(sim.recording.gyr - sim.gyr_true, bias0 + drift * t, atol=1e-12)
    assert np.allclose(sim.gyro_bias, bias0 + drift * t, atol=1e-12)
    assert np.allclose(sim.calibration.gyroscope.offset, bias0 + drift * sim.recording.time.mean(), atol=1e-12)
    integrated = integrate_rk4(sim.truth.quat[0], (sim.recording.gyr - sim.gyro_bias).tolist(), 1e-3)
    assert angle_between(integrated, sim.truth.quat[::2][:len(integrated)]).max() < 1e-6


def test_presets_draw_within_their_stated_ranges_and_leave_the_motion_alone():
    for seed in range(20):
        mag = SensorErrors.ideal().with_preset("uncalibrated-mag", seed)
        assert 20 <= np.linalg.norm(mag.mag_hard_iron) <= 80
        gains = np.linalg.eigvalsh(mag.mag_soft_iron)
        assert np.all(np.abs(gains - 1) <= 0.15) and np.allclose(mag.mag_soft_iron, mag.mag_soft_iron.T)
        gyro = SensorErrors.ideal().with_preset("gyro-drift", seed)
        assert 0.5 <= np.degrees(np.linalg.norm(gyro.gyro_bias)) <= 2.0
        assert 0.3 <= np.degrees(np.linalg.norm(gyro.gyro_bias_drift)) * 60 <= 1.0 and gyro.gyro_bias_walk > 0
        assert 20 <= np.linalg.norm(SensorErrors.ideal().with_preset("attached", seed).mag_attached) <= 60
        assert 5 <= SensorErrors.ideal().with_preset("indoor", seed).mag_indoor_deg <= 20
    again, other = (SensorErrors().with_preset("uncalibrated-mag", seed) for seed in (3, 4))
    assert np.array_equal(again.mag_hard_iron, SensorErrors().with_preset("uncalibrated-mag", 3).mag_hard_iron)
    assert not np.array_equal(again.mag_hard_iron, other.mag_hard_iron)
    plain = simulate("walk", duration=10, seed=3)
    disturbed = simulate("walk", duration=10, seed=3, errors=SensorErrors().with_preset("indoor", 3))
    assert np.array_equal(plain.truth.quat, disturbed.truth.quat)
    assert np.array_equal(plain.recording.acc, disturbed.recording.acc)


def test_bad_environment_values_are_one_line_errors():
    for bad in ({"mag_attached_at": -1.0}, {"mag_indoor_deg": 120.0}, {"mag_indoor_wavelength": 0.0},
                {"gyro_bias_drift": (1, 2)}, {"mag_attached": np.nan}):
        with pytest.raises(ImutoolError, match="SensorErrors"):
            SensorErrors(**bad)
    with pytest.raises(ImutoolError, match="unknown preset"):
        SensorErrors().with_preset("magnets")


def test_cli_names_match_the_library():
    from imutool.cli.simulate import DISTURBANCE_WORDS, PRESET_NAMES
    assert set(DISTURBANCE_WORDS) | set(PRESET_NAMES) == set(sensors.PRESETS)


def test_cli_attached_magnet_indoor_field_and_presets_are_the_library_ones(imutool, tmp_path):
    pytest.importorskip("imutool.formats.csv")
    import imutool as api

    out = tmp_path / "walk.csv"
    proc = imutool("simulate", "walk", "--duration", 12, "--seed", 4, "--mag-disturbance", "attached",
                   "--disturbance-at", 5, "--mag-disturbance", "indoor", "--indoor-deg", 12,
                   "--preset", "gyro-drift", "--preset", "uncalibrated-mag", "-o", out, "--json", check=True)
    summary = json.loads(proc.stdout)
    errors = (SensorErrors().with_preset("gyro-drift", 4).with_preset("uncalibrated-mag", 4)
              .with_preset("attached", 4).with_preset("indoor", 4))
    errors = __import__("dataclasses").replace(errors, mag_attached_at=5.0, mag_indoor_deg=12.0)
    expected = simulate("walk", duration=12, seed=4, errors=errors)
    assert summary["mag_attached_at"] == 5.0 and summary["mag_indoor_deg"] == 12.0
    assert 20 <= np.linalg.norm(summary["mag_attached"]) <= 60
    rec = api.load(out)
    assert np.allclose(rec.mag, expected.recording.mag, atol=1e-6)
    assert np.allclose(rec.gyr, expected.recording.gyr, atol=1e-9)


def test_cli_bad_disturbance_values_fail_cleanly(imutool, tmp_path):
    out = tmp_path / "x.csv"
    proc = imutool("simulate", "static", "--mag-disturbance", "attached", "--disturbance-at", -2, "-o", out)
    assert proc.returncode == 1 and "mag_attached_at" in proc.stderr and proc.stderr.count("\n") == 1
    proc = imutool("simulate", "static", "--mag-disturbance", "magnet", "-o", out)
    assert proc.returncode == 2 and "attached, indoor" in proc.stderr
    assert not out.exists()
