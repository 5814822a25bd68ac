"""The accuracy harness's pieces against known answers: leave-one-out on hand-computed and analytic score
matrices, the resampler against closed-form signals and the simulator's exact truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from imutool import accuracy
from imutool.recording import Recording
from imutool.resample import integrate, resample, slerp
from imutool.simulate import SensorErrors, simulate


def brute_force_loto(scores):
    """Leave-one-out written out plainly: for each case, the setting best on the others, scored on it."""
    held_out = []
    for i in range(scores.shape[1]):
        others = [np.mean([row[j] for j in range(scores.shape[1]) if j != i]) for row in scores]
        held_out.append(scores[int(np.argmin(others)), i])
    return float(np.mean(held_out))


def test_loto_on_a_hand_computed_example():
    # setting 0 is excellent on three cases and bad on the fourth; setting 1 is 2 everywhere.
    # In sample setting 1 wins (2 < 3). Leaving case 3 out, setting 0 wins and scores 9 on it.
    result = accuracy.loto([[1, 1, 1, 9], [2, 2, 2, 2]])
    assert result["in_sample"] == 2.0 and result["best"] == 1
    assert list(result["chosen"]) == [1, 1, 1, 0]
    assert result["cv"] == pytest.approx((2 + 2 + 2 + 9) / 4)


def test_loto_matches_the_plain_loop_and_is_never_below_the_in_sample_best():
    rng = np.random.default_rng(0)
    for _ in range(50):
        scores = rng.gamma(2.0, size=(rng.integers(1, 6), rng.integers(2, 9)))
        result = accuracy.loto(scores)
        assert result["cv"] == pytest.approx(brute_force_loto(scores))
        assert result["cv"] >= result["in_sample"] - 1e-12
    with pytest.raises(ValueError):
        accuracy.loto([[1.0]])


def heading_rotation(deg, n):
    return np.tile(Rotation.from_euler("z", deg, degrees=True).as_quat()[[3, 0, 1, 2]], (n, 1))


def test_cross_validate_chooses_a_heading_offset_by_the_other_cases():
    # estimator "offset" reports a constant heading of `offset` degrees; case i's truth is heading c_i,
    # so every error is exactly |offset - c_i| (heading = total, no inclination)
    headings = [0.0, 1.0, 2.0, 9.0, 4.0]
    rec = Recording(np.arange(10) * 0.01, np.tile([0, 0, 9.81], (10, 1)), np.zeros((10, 3)))
    dataset = accuracy.DataSet("toy", "", [accuracy.Case(f"c{h}", rec, heading_rotation(h, 10)) for h in headings])

    def make(name, offset):
        return lambda recording: heading_rotation(offset, len(recording))

    grid = {"offset": [0.0, 2.5, 9.0]}
    result = accuracy.cross_validate(make, "offset", grid, dataset)
    scores = np.abs(np.subtract.outer(grid["offset"], headings))
    assert result["cv"]["total"] == pytest.approx(brute_force_loto(scores), abs=1e-6)
    assert result["cv"]["heading"] == pytest.approx(result["cv"]["total"], abs=1e-6)
    assert result["cv"]["inclination"] == pytest.approx(0.0, abs=1e-6)
    assert result["in_sample"]["total"] == pytest.approx(scores.mean(axis=1).min(), abs=1e-6)
    assert result["best"] == {"offset": 2.5}
    assert result["chosen"][3] == {"offset": 2.5} and result["per_case"]["total"][3] == pytest.approx(6.5, abs=1e-6)


def test_grid_settings_are_every_combination():
    assert accuracy.grid_settings({"a": [1, 2], "b": ["x"]}) == [{"a": 1, "b": "x"}, {"a": 2, "b": "x"}]


def uniform_recording(rate, seconds, gyr_fn, acc_fn):
    t = np.arange(int(seconds * rate)) / rate
    return Recording(t, acc_fn(t), gyr_fn(t), acc_fn(t) * 5, t.copy())


def test_resampled_gyro_is_the_mean_rate_of_each_new_interval():
    fs, f, amp = 2000 / 7, 0.7, 2.0    # BROAD's rate; a 0.7 Hz swing of 2 rad/s about x on top of 0.3 rad/s

    def gyr(t):
        return np.column_stack([0.3 + amp * np.sin(2 * np.pi * f * t), 0 * t, 0 * t])

    rec = uniform_recording(fs, 30, gyr, lambda t: np.tile([0.0, 0, 9.81], (len(t), 1)))
    out = resample(rec, 40)
    assert out.rate == pytest.approx(40) and out.time[0] == 0 and out.time[-1] <= rec.time[-1]
    # sample k covers (t_{k-1}, t_k]: the original rectangles are centred half a sample early
    end, dt = out.time + 0.5 / fs, 1 / 40
    mean_rate = 0.3 + amp * (np.cos(2 * np.pi * f * (end - dt)) - np.cos(2 * np.pi * f * end)) / (2 * np.pi * f * dt)
    assert np.abs(out.gyr[1:, 0] - mean_rate[1:]).max() < 1e-3
    assert np.abs(out.gyr[:, 1:]).max() < 1e-12


def test_resampled_acc_keeps_the_band_and_removes_what_would_alias():
    def acc(t):
        return np.column_stack([np.sin(2 * np.pi * 3 * t), np.sin(2 * np.pi * 60 * t), 9.81 + 0 * t])

    rec = uniform_recording(2000 / 7, 20, lambda t: np.zeros((len(t), 3)), acc)
    for rate in (100, 40):
        out = resample(rec, rate)
        inner = slice(rate, -rate)        # away from the filter's edge transients
        assert np.abs(out.acc[inner, 0] - np.sin(2 * np.pi * 3 * out.time[inner])).max() < 5e-3
        assert np.abs(out.acc[inner, 1]).max() < 1e-2          # 60 Hz is above both new Nyquist frequencies
        assert np.abs(out.acc[inner, 2] - 9.81).max() < 1e-3
        assert np.allclose(out.mag, out.acc * 5)


def test_resampled_acc_is_right_up_to_the_edges():
    # an offset, a slope and a slow swing: every new sample, the first and the last included, is the
    # analytic value (a zero-padded filter would give about half of the 9.81 m/s² at both ends)
    def acc(t):
        x = 9.81 + 0.3 * t + np.sin(2 * np.pi * 0.7 * t + 0.4)
        return np.column_stack([x, -x, 0 * t])

    rec = uniform_recording(2000 / 7, 20, lambda t: np.zeros((len(t), 3)), acc)
    for rate in (100, 40):
        out = resample(rec, rate)
        assert np.abs(out.acc - acc(out.time)).max() < 5e-3


def test_integrating_the_resampled_gyro_follows_the_simulated_truth():
    sim = simulate("random", duration=20, rate=1000, seed=2, errors=SensorErrors.ideal())
    out = resample(sim.recording, 100)
    start = Rotation.from_quat(sim.truth.quat[0, [1, 2, 3, 0]])
    original = integrate(sim.recording.time, sim.recording.gyr)
    resampled = integrate(out.time, out.gyr)
    at_new = slerp(sim.recording.time, original, out.time)
    consistency = 2 * np.degrees(np.arccos(np.clip(np.abs(np.sum(resampled * at_new, axis=1)), 0, 1)))
    assert consistency.max() < 1e-5                                     # the definition, to rounding
    truth = Rotation.from_quat(slerp(sim.recording.time, sim.truth.quat, out.time)[:, [1, 2, 3, 0]])
    body = start * Rotation.from_quat(resampled[:, [1, 2, 3, 0]])
    assert np.degrees((truth.inv() * body).magnitude()).max() < 0.5   # first-order at 1 kHz


def test_prefix_product_equals_the_step_by_step_product():
    rng = np.random.default_rng(1)
    time = np.cumsum(rng.uniform(0.004, 0.006, size=300))
    gyr = rng.normal(size=(300, 3))
    step = Rotation.identity()
    expected = [step]
    for k in range(1, 300):
        step = step * Rotation.from_rotvec(gyr[k] * (time[k] - time[k - 1]))
        expected.append(step)
    got = Rotation.from_quat(integrate(time, gyr)[:, [1, 2, 3, 0]])
    assert np.degrees((Rotation.concatenate(expected).inv() * got).magnitude()).max() < 1e-9


def test_slerp_hits_the_ends_the_midpoint_and_keeps_nan():
    quat = np.array([[1.0, 0, 0, 0], Rotation.from_euler("z", 90, degrees=True).as_quat()[[3, 0, 1, 2]],
                     [np.nan] * 4])
    out = slerp([0.0, 1.0, 2.0], quat, [0.0, 0.5, 1.0, 1.5])
    angles = Rotation.from_quat(out[:3, [1, 2, 3, 0]]).as_euler("xyz", degrees=True)[:, 2]
    assert np.allclose(angles, [0, 45, 90]) and np.isnan(out[3]).all()


def test_simulated_sets_apply_the_conditions_calibration():
    calibrated = accuracy.simulated("calibrated", 50, seeds=(1,), duration=4)
    uncalibrated = accuracy.simulated("uncalibrated-mag", 50, seeds=(1,), duration=4)
    assert [c.name for c in calibrated.cases] == [f"{s} seed 1" for s in accuracy.SCENARIOS]
    static = calibrated.cases[0].recording
    assert np.abs(np.linalg.norm(static.mag, axis=1).mean() - 50) < 0.5   # true calibration: the earth field
    assert np.abs(static.gyr.mean(axis=0)).max() < 2e-3                    # mean bias removed
    raw = uncalibrated.cases[0].recording
    assert np.abs(np.linalg.norm(raw.mag, axis=1).mean() - 50) > 5        # hard iron 20–80 µT left in
    assert calibrated.has_truth and len(calibrated.cases[1].truth) == len(calibrated.cases[1].recording)


def test_without_truth_the_score_is_agreement_with_the_reference():
    pytest.importorskip("vqf")
    sim = simulate("walk", duration=10, rate=100, seed=1, frame="enu")
    dataset = accuracy.DataSet("real", "", [accuracy.Case("walk", sim.calibration.apply(sim.recording))])
    assert not dataset.has_truth
    same = accuracy.evaluate(accuracy.vqf_offline, dataset)
    assert same.mean["total"] < 1e-5                 # arccos near 1: ~1e-7° of rounding
    other = accuracy.evaluate(accuracy.ours("madgwick"), dataset)
    assert other.mean["total"] > 0.1


def load_benchmark():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "accuracy.py"
    spec = importlib.util.spec_from_file_location("accuracy_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_summary_ranks_by_the_worst_ratio_over_the_sets_with_truth_only():
    bench = load_benchmark()
    rec = Recording(np.arange(3) * 0.01, np.tile([0, 0, 9.81], (3, 1)), np.zeros((3, 3)))
    with_truth = accuracy.DataSet("sim-attached-40", "", [accuracy.Case("a", rec, np.zeros((3, 4)))])
    other = accuracy.DataSet("broad", "", [accuracy.Case("b", rec, np.zeros((3, 4)))])
    real = accuracy.DataSet("real", "", [accuracy.Case("r", rec)])
    ratios = {"sim-attached-40": {"A": 0.5, "B": 0.9}, "broad": {"A": 1.4, "B": 1.0}, "real": {"A": 0.1, "B": 9.0}}
    table = bench.summary_table({name: (dataset, {label: {"ratio": r} for label, r in ratios[name].items()})
                                 for name, dataset in (("sim-attached-40", with_truth), ("broad", other),
                                                       ("real", real))})
    rows = [line for line in table.splitlines() if line.startswith("| A") or line.startswith("| B")]
    assert rows[0].startswith("| B | **1.00**") and rows[1].startswith("| A | **1.40**")   # real is ignored
    assert "magnet-40" in table.splitlines()[0] and "real" not in table.splitlines()[0]


def test_a_reference_imu_is_fused_by_the_same_estimator_and_held_at_this_imus_times():
    # two IMUs on one body: the same motion (one seed), the second sampled at other times (its own noise).
    # Against the first IMU's estimate the second agrees to a degree; turned 10° about the vertical
    # (its earth frame rotated), the disagreement is the 10°, all of it heading.
    one = simulate("figure8", duration=20, rate=100, seed=4, frame="enu")
    two = simulate("figure8", duration=20, rate=97, seed=4, frame="enu")
    first, second = (one.calibration.apply(one.recording), two.calibration.apply(two.recording))
    case = accuracy.Case("second vs first", second, reference=first)
    agreement = accuracy.evaluate(accuracy.ours("mekf"), accuracy.DataSet("r", "", [case]))
    assert agreement.mean["total"] < 1.5

    turn = np.array([np.cos(np.radians(5)), 0, 0, np.sin(np.radians(5))])      # 10° about z (ENU up)

    def turned(rec):
        from imutool import rotations
        return rotations.multiply(turn, accuracy.ours("mekf")(rec))
    cases = [accuracy.Case("x", second, reference=accuracy._at(first.time, turned(first), second.time))]
    result = accuracy.evaluate(accuracy.ours("mekf"), accuracy.DataSet("r", "", cases))
    assert abs(result.mean["heading"] - 10) < 1.5 and result.mean["inclination"] < 1.0
    # at a reference's own times: outside them NaN, half-way the half rotation (scipy's slerp)
    quarter = Rotation.from_rotvec([0, 0, np.pi / 2]).as_quat()[[3, 0, 1, 2]]
    at = accuracy._at(np.array([0.0, 2.0]), np.array([[1.0, 0, 0, 0], quarter]), np.array([-1.0, 1.0, 3.0]))
    assert np.isnan(at[[0, 2]]).all()
    assert np.allclose(at[1], Rotation.from_rotvec([0, 0, np.pi / 4]).as_quat()[[3, 0, 1, 2]])


def test_px4_logs_are_compared_with_the_vehicles_own_attitude_and_a_sitl_groundtruth():
    from realdata_support import REALDATA
    if not REALDATA.is_dir():
        pytest.skip("../shared/realdata not present")
    dataset = accuracy.datasets(["real-attitude"], log=lambda line: None)["real-attitude"]
    names = [case.name for case in dataset.cases]
    assert any(name.endswith("vs vehicle_attitude_groundtruth") for name in names)
    result = accuracy.evaluate(accuracy.ours("mekf"), dataset)
    # our tilt agrees within a degree with the SITL vehicle's truth and with PX4 EKF2's own estimate
    # (headings differ by the declination PX4 applies and a magnetometer filter cannot know: not judged)
    for name, tilt in zip(names, result.errors["inclination"]):
        assert tilt < 1.0, name


def test_real_imus_compares_each_imu_of_a_rig_file_with_the_first(tmp_path, monkeypatch):
    # a file of two IMUs on one body (one simulated motion, each IMU with its own rate and noise): the second
    # is a case whose reference is the first; fused alone they agree within a degree, but not to the 0 of an
    # IMU compared with itself
    from imutool.formats import mcap

    sims = [simulate("figure8", duration=20, rate=rate, seed=4) for rate in (100, 97)]
    mcap.write_rig({f"imu{k}": sim.calibration.apply(sim.recording) for k, sim in enumerate(sims)},
                   tmp_path / "rig.mcap")
    monkeypatch.setattr(accuracy, "REAL_DIR", tmp_path)
    dataset = accuracy.real_imus(log=lambda line: None)
    assert [case.name for case in dataset.cases] == ["rig.mcap imu1 vs imu0"]
    total = accuracy.evaluate(accuracy.ours("mekf"), dataset).errors["total"][0]
    assert 0.01 < total < 1.0, total
