"""The `ekf` filter against closed-form truth (constant rotation about a fixed axis), scipy and BROAD."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import broad_trials, requires_broad
from imutool import metrics, rotations
from imutool.fusion import ekf as ekf_module
from imutool.fusion.ekf import ALGORITHM, ekf
from imutool.recording import Recording

G = 9.81
DIP = np.radians(60.0)
MAG_NED = 45.0 * np.array([np.cos(DIP), 0.0, np.sin(DIP)])  # µT, north and down
RATE = 200.0


def trajectory(duration=60.0, axis=(1.0, 2.0, 3.0), speed_dps=20.0, start=(10.0, -20.0, 30.0), seed=0,
               noise=True):
    """Exact sensor data of a constant body rate about a fixed axis: R(t) = R0 · exp(ω t), NED.

    Returns time, gyr (rad/s), acc (m/s², specific force), mag (µT) and the true body→NED quaternions.
    """
    rng = np.random.default_rng(seed)
    time = np.arange(int(duration * RATE)) / RATE
    omega = np.radians(speed_dps) * np.asarray(axis, float) / np.linalg.norm(axis)
    truth = Rotation.from_euler("ZYX", start[::-1], degrees=True) * Rotation.from_rotvec(np.outer(time, omega))
    gyr = np.tile(omega, (len(time), 1))
    acc = truth.inv().apply([0.0, 0.0, -G])
    mag = truth.inv().apply(MAG_NED)
    if noise:
        gyr = gyr + rng.normal(0, np.radians(0.05), gyr.shape)
        acc = acc + rng.normal(0, 0.05, acc.shape)
        mag = mag + rng.normal(0, 0.3, mag.shape)
    return time, gyr, acc, mag, rotations.from_scipy(truth)


def errors(q, truth, start_s=0.0):
    e = metrics.error_angles_deg(q, truth)
    k = int(start_s * RATE)
    return {name: float(np.max(v[k:])) for name, v in e.items()}


def test_tracks_exact_trajectory_from_triad_start():
    time, gyr, acc, mag, truth = trajectory()
    q = ekf(gyr, acc, mag, dt=1 / RATE)
    assert q.shape == (len(time), 4)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert errors(q, truth)["total"] < 1.0


def test_converges_from_wrong_initial_orientation():
    time, gyr, acc, mag, truth = trajectory()
    wrong = rotations.multiply(rotations.from_euler_deg(25.0, -20.0, 60.0), truth[0])
    q = ekf(gyr, acc, mag, dt=1 / RATE, q0=wrong, init_tilt=30.0, init_heading=60.0)
    assert metrics.error_angles_deg(wrong, truth[0])["total"] > 50.0
    assert errors(q, truth, start_s=20.0)["total"] < 1.5


def test_started_in_a_disturbed_field_it_recovers_and_adopts_the_clean_one():
    """Started next to a magnet (reference learned there); after it, the gates reject the clean field until
    mag_recovery seconds have passed, then the filter adopts it and the heading converges."""
    time, gyr, acc, mag, truth = trajectory(duration=120.0)
    bad, on = disturbed_mag(mag, time, truth, t0=0.0, t1=10.0)
    q, flags = ekf(gyr, acc, bad, dt=1 / RATE, return_flags=True, mag_recovery=30.0)
    after = time >= 10.0
    assert np.mean(flags[after & (time < 40.0)] & 8 > 0) > 0.9   # the clean field disagrees with the reference
    recovered = np.flatnonzero(flags & 16)
    assert recovered.size and 39.0 < time[recovered[0]] < 42.0   # ... until the recovery time was over
    assert errors(q[:int(10 * RATE)], truth[:int(10 * RATE)])["heading"] > 40.0  # fooled at first
    assert errors(q, truth, start_s=110.0)["heading"] < 4.0


def test_estimates_a_constant_gyro_bias():
    time, gyr, acc, mag, truth = trajectory(duration=90.0)
    bias = np.radians([0.8, -0.5, 0.3])
    q, estimate = ekf(gyr + bias, acc, mag, dt=1 / RATE, return_bias=True)
    assert estimate.shape == (len(time), 3)
    assert np.degrees(np.abs(estimate[-1] - bias)).max() < 0.05
    assert np.degrees(np.abs(estimate[0])).max() < 0.1  # it started from zero
    assert errors(q, truth, start_s=30.0)["total"] < 1.0


def test_6d_mode_keeps_inclination_without_magnetometer():
    time, gyr, acc, mag, truth = trajectory()
    bias = np.radians([0.3, 0.2, -0.2])
    q = ekf(gyr + bias, acc, None, dt=1 / RATE)
    assert errors(q, truth, start_s=10.0)["inclination"] < 1.0


def disturbed_mag(mag, time, truth, t0=20.0, t1=35.0):
    """A magnet next to the sensor: a constant 25 µT extra field along earth east from t0 to t1."""
    out = mag.copy()
    on = (time >= t0) & (time < t1)
    out[on] += rotations.to_scipy(truth[on]).inv().apply([0.0, 25.0, 0.0])
    return out, on


def test_magnetic_disturbance_is_rejected_and_never_tilts():
    time, gyr, acc, mag, truth = trajectory()
    bad, on = disturbed_mag(mag, time, truth)
    clean = ekf(gyr, acc, mag, dt=1 / RATE)
    q, flags = ekf(gyr, acc, bad, dt=1 / RATE, return_flags=True)
    naive = ekf(gyr, acc, bad, dt=1 / RATE, mag_norm_tol=10.0, mag_dip_tol=180.0, mag_gate=1e9)
    e_q, e_naive, e_clean = (metrics.error_angles_deg(x, truth) for x in (q, naive, clean))
    assert np.mean(flags[on] & 8 > 0) > 0.95
    # heading: the undetected disturbance (atan(25/22.5) ≈ 48°) pulls the naive filter far off
    assert e_naive["heading"][on].max() > 20.0
    assert e_q["heading"][on].max() < 0.2 * e_naive["heading"][on].max()
    assert e_q["heading"][on].max() < 2.0
    # inclination: the rejecting filter's stays exactly where the clean run's is (the naive filter's tilts
    # through its gyro-bias states, which the heading innovation corrupts)
    assert np.max(np.abs(e_q["inclination"] - e_clean["inclination"])) < 0.2


def with_linear_acceleration(acc, time, truth, accel_ned, t0=20.0, t1=30.0):
    """The sensor accelerating by ``accel_ned`` (m/s², earth frame) from t0 to t1: specific force += R⁻¹ a."""
    out = acc.copy()
    on = (time >= t0) & (time < t1)
    out[on] += rotations.to_scipy(truth[on]).inv().apply(accel_ned)
    return out, on


NO_ACC_CHECKS = {"acc_norm_tol": 1e9, "acc_gate": 1e9}


def test_sustained_linear_acceleration_is_rejected_by_the_norm_check():
    """A hard 1 g horizontal acceleration for 10 s: |low-passed a| leaves gravity ± acc_norm_tol."""
    time, gyr, acc, mag, truth = trajectory()
    bad, on = with_linear_acceleration(acc, time, truth, [8.0, 6.0, 0.0])
    naive = ekf(gyr, bad, mag, dt=1 / RATE, **NO_ACC_CHECKS)
    e_naive = errors(naive, truth, start_s=19.0)["inclination"]
    assert e_naive > 20.0
    # defaults (tuned for BROAD's fast hand-held motion: 3-s low pass, 3 m/s²): some help only
    q, flags = ekf(gyr, bad, mag, dt=1 / RATE, return_flags=True)
    assert np.mean(flags[on] & 4 > 0) > 0.3
    assert errors(q, truth, start_s=19.0)["inclination"] < 0.9 * e_naive
    # a vehicle-like configuration (1-s low pass, 1.5 m/s²) keeps most of the tilt error out
    q, flags = ekf(gyr, bad, mag, dt=1 / RATE, return_flags=True, acc_tau=1.0, acc_norm_tol=1.5)
    assert np.mean(flags[on] & 4 > 0) > 0.85
    assert errors(q, truth, start_s=19.0)["inclination"] < 0.3 * e_naive


def test_linear_acceleration_is_rejected_by_the_mahalanobis_gate():
    """A trusting configuration (acc_noise 0.3 m/s²): a 3 m/s² horizontal push barely changes |a|, the gate sees it."""
    time, gyr, acc, mag, truth = trajectory()
    bad, on = with_linear_acceleration(acc, time, truth, [3.0, 0.0, 0.0], t0=20.0, t1=28.0)
    trusting = {"acc_noise": 0.3, "acc_norm_tol": 1e9, "acc_tau": 0.2}
    q, flags = ekf(gyr, bad, mag, dt=1 / RATE, return_flags=True, **trusting)
    naive = ekf(gyr, bad, mag, dt=1 / RATE, **{**trusting, **NO_ACC_CHECKS})
    assert np.mean(flags[on] & 4 > 0) > 0.8
    assert not np.any(flags & 16)  # 8 s < acc_recovery: no recovery
    e_q, e_naive = (errors(x, truth, start_s=19.0)["inclination"] for x in (q, naive))
    assert e_naive > 10.0
    assert e_q < 0.3 * e_naive


def test_shocks_are_skipped_when_asked():
    """Shocks of 40 m/s², 50 ms every second, all along north: acc_shock drops them sample by sample."""
    time, gyr, acc, mag, truth = trajectory()
    shock = (time % 1.0) >= 0.95
    bad, _ = with_linear_acceleration(acc, time, truth, [40.0, 0.0, 0.0], t0=0.0, t1=np.inf)
    bad = np.where(shock[:, None], bad, acc)
    q, flags = ekf(gyr, bad, mag, dt=1 / RATE, return_flags=True, acc_shock=15.0)
    naive = ekf(gyr, bad, mag, dt=1 / RATE, **NO_ACC_CHECKS)
    assert np.all(flags[shock] & 4) and not np.any(flags[~shock] & 4)
    e_q, e_naive = (errors(x, truth, start_s=10.0)["inclination"] for x in (q, naive))
    assert e_naive > 3.0
    assert e_q < 1.0


def test_agrees_with_ahrs_ekf_and_beats_it_with_a_gyro_bias():
    """Oracle: ahrs.filters.EKF on identical input (its accelerometer points down: -acc; its magnetic reference
    is given as our 60° dip, not Munich's). It is a different EKF — quaternion state without bias, full
    normalised vectors as measurements — so the outputs agree to within its accuracy, not bit for bit."""
    ahrs = pytest.importorskip("ahrs")
    time, gyr, acc, mag, truth = trajectory(duration=30.0)
    for bias, agree in ((np.zeros(3), 1.0), (np.radians([0.8, -0.5, 0.3]), None)):
        ref = ahrs.filters.EKF(gyr=gyr + bias, acc=-acc, mag=mag, frequency=RATE, frame="NED",
                               magnetic_ref=np.degrees(DIP), q0=truth[0]).Q
        ours = ekf(gyr + bias, acc, mag, dt=1 / RATE, q0=truth[0])
        e_ref, e_ours = errors(ref, truth, 10.0)["total"], errors(ours, truth, 10.0)["total"]
        if agree:
            assert e_ref < 1.0 and e_ours < 1.0
            assert errors(ours, ref)["total"] < agree
        else:  # a 1°/s bias: our bias states absorb it, ahrs's filter cannot
            assert e_ours < 0.6 * e_ref


def test_enu_output_matches_independently_built_enu_truth():
    time, gyr, acc, mag, truth = trajectory()
    ned_to_enu = Rotation.from_matrix([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    truth_enu = rotations.from_scipy(ned_to_enu * rotations.to_scipy(truth))
    q = ekf(gyr, acc, mag, dt=1 / RATE, frame="enu")
    assert errors(q, truth_enu)["total"] < 1.0
    assert ALGORITHM.frame == "ned"


def test_algorithm_uses_each_slower_magnetometer_sample_once():
    time, gyr, acc, mag, truth = trajectory(duration=30.0)
    every = 4  # magnetometer at 50 Hz
    recording = Recording(time, acc, gyr, mag[::every], time[::every])
    q = ALGORITHM.run(recording, ALGORITHM.resolve({}))
    assert errors(q, truth)["total"] < 1.0
    gyr_, acc_, held, new, dt = ekf_module.recording_inputs(recording)
    assert new.sum() == len(time[::every]) and np.all(new[::every])
    assert np.array_equal(held[1::every], mag[::every])  # zero-order hold between samples
    # the same samples re-applied at every IMU step would give another (overconfident) result
    again = ekf(gyr, acc, held, dt, mag_new=np.ones(len(time), bool))
    assert not np.allclose(again, q)


def test_nan_samples_and_gaps_do_not_poison_the_output():
    time, gyr, acc, mag, truth = trajectory(duration=30.0)
    gyr, acc, mag = gyr.copy(), acc.copy(), mag.copy()
    acc[1000:1010] = np.nan
    mag[2000:2100] = np.nan
    dt = np.full(len(time), 1 / RATE)
    dt[3000] = 5.0  # a gap: the orientation covariance is re-initialised
    q, flags = ekf(gyr, acc, mag, dt=dt, return_flags=True)
    assert np.all(np.isfinite(q))
    assert flags[3000] & 32
    assert errors(q[:3000], truth[:3000])["total"] < 1.0


def test_unknown_parameter_is_a_clear_error():
    from imutool.errors import ImutoolError
    with pytest.raises(ImutoolError, match="unknown parameter 'beta'"):
        ekf(np.zeros((3, 3)), np.tile([0, 0, G], (3, 1)), dt=0.01, beta=0.1)
    assert ALGORITHM.resolve({"acc_noise": "3"})["acc_noise"] == 3.0


@pytest.mark.parametrize("scenario", ["random", "walk"])
def test_simulated_mems_imu_with_a_magnet_passing_by(scenario):
    """imutool.simulate: default MEMS errors, accelerometer and magnetometer calibrated with the true
    calibration, gyro bias NOT removed, a 25 µT disturbance from 20 s to 35 s."""
    import dataclasses

    from imutool.simulate import SensorErrors, simulate

    errors = SensorErrors(mag_disturbances=((20.0, 35.0, (0.0, 25.0, 0.0)),))
    sim = simulate(scenario, seed=1, rate=200.0, errors=errors)
    recording = dataclasses.replace(sim.calibration, gyroscope=None).apply(sim.recording)
    gyr, acc, mag, mag_new, dt = ekf_module.recording_inputs(recording)
    q, bias = ekf(gyr, acc, mag, dt, mag_new=mag_new, return_bias=True)
    assert metrics.rmse_deg(q, sim.truth.quat)["total"] < 2.5
    assert np.degrees(np.abs(bias[-1] - sim.gyro_bias[-1])).max() < 0.2


@requires_broad
def test_broad_mean_total_rmse_within_target():
    from imutool.broad import load_trial

    totals = []
    for path in broad_trials():
        recording, truth, movement = load_trial(path)
        quat = rotations.change_frame(ALGORITHM.run(recording, ALGORITHM.resolve({})), ALGORITHM.frame, "enu")
        totals.append(metrics.rmse_deg(quat, truth.quat, movement)["total"])
    assert len(totals) == 16
    assert np.mean(totals) <= 3.0


@pytest.mark.parametrize("block", [1, 997, 1 << 16])
def test_block_by_block_equals_one_run(monkeypatch, block):
    """Run in blocks (so that writing can follow the filter), the state carried between kernel calls gives
    the very same numbers as one call: with NaNs, a gap, a slower magnetometer and a late first sample."""
    time, gyr, acc, mag, truth = trajectory(duration=20.0)
    acc, mag = acc.copy(), mag.copy()
    acc[:3] = np.nan          # the filter starts at sample 3
    acc[1000:1010] = np.nan
    mag[2000:2100] = np.nan
    time = time.copy()
    time[2500:] += 2.0        # a 2 s gap: covariance re-initialised (max_gap 1 s)
    recording = Recording(time, acc, gyr, mag[::4], time[::4])
    params = ALGORITHM.resolve({})
    whole = ALGORITHM.run(recording, params)
    monkeypatch.setattr(ekf_module, "BLOCK", block)
    out = np.full((len(time), 4), 7.0)
    counts = list(ALGORITHM.blocks(recording, params, out))
    assert counts[0] == 3 and counts[-1] == len(time) and counts == sorted(counts)
    assert np.array_equal(out, whole, equal_nan=True)
    assert np.isnan(out[:3]).all() and np.isfinite(out[3:]).all()
