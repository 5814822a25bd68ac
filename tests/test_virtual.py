"""The virtual IMU: alignment, noise-weighted averaging and fault voting, judged against the simulator's truth
(extrinsics, time offsets, true rates, orientation), allantools' Allan deviation and the real imutool command."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import imutool
from imutool import metrics
from imutool.errors import ImutoolError
from imutool.multi import align, load_rig_calibration, virtual_imu
from imutool.recording import Recording
from imutool.simulate import SensorErrors
from imutool.simulate.rig import simulate_rig

DATAFLASH = Path(__file__).resolve().parents[1].parent / "shared" / "realdata" / "dataflash" / "pymavlink_test.BIN"


@pytest.fixture(scope="module")
def four():
    return simulate_rig("figure8", imus=4, seed=1, duration=60, mag_rate=0)


@pytest.fixture(scope="module")
def truth_yaml(four, tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "rig.yaml"
    path.write_text(four.truth_yaml())
    return path


def _sensors(recording):
    return list(recording.meta["virtual_imu"]["sensors"].values())


def test_extrinsics_from_the_data_match_the_truth(four):
    sensors = _sensors(virtual_imu(four.rig))
    for i, sensor in enumerate(sensors):
        error = Rotation.from_matrix(np.array(sensor["rotation"]).T @ four.rotations[i]).magnitude()
        assert np.degrees(error) <= 0.1
        assert abs(sensor["time_offset"] - four.offsets[i]) <= 0.2 / 100
    assert sensors[1]["source"] == "data" and 0 < sensors[1]["rotation_sigma_deg"] < 0.1


def test_time_offset_of_a_known_shift():
    # an independent signal: |ω| of a chirp, the other sensor sampling 3.7 ms late (0.37 periods)
    time = np.arange(3000) / 100.0

    def rec(t):
        gyr = np.stack([np.sin(0.5 * t * (1 + 0.05 * t)), np.cos(0.3 * t), 0.2 * np.sin(1.7 * t)], axis=1)
        return gyr

    reference = Recording(time, np.zeros((3000, 3)), rec(time))
    late = Recording(time, np.zeros((3000, 3)), rec(time + 0.0037))
    offset, peaks = align.time_offset([(reference, late)])
    assert abs(offset - 0.0037) < 0.0002 and peaks[0] > 0.99


def test_ideal_sensors_average_to_the_true_rate(tmp_path):
    sim = simulate_rig("random", imus=3, seed=3, duration=20, mag_rate=0, errors=SensorErrors.ideal())
    virtual = virtual_imu(sim.rig)
    inside = slice(5, -5)
    assert np.abs(virtual.gyr[inside] - sim.gyr_true[0][inside]).max() < 2e-3   # interpolation only
    assert np.abs(virtual.acc[inside] - sim.acc_true[0][inside]).max() < 2e-2


def test_white_noise_density_of_four_is_about_half_of_one(four, truth_yaml):
    import allantools
    virtual = virtual_imu(four.rig, truth_yaml)
    single = four.calibrations[0].apply(four.rig["imu0"])

    def density(values, truth):
        error = (values - truth)[10:-10, 0]
        taus, adev, _, _ = allantools.oadev(error, rate=100.0, data_type="freq", taus=[1.0])[:4]
        return adev[0] * np.sqrt(taus[0])          # σ(τ) = N / √τ

    for kind in ("gyr", "acc"):
        truth = getattr(four, f"{kind}_true")[0]
        ratio = density(getattr(virtual, kind), truth) / density(getattr(single, kind), truth)
        assert ratio <= 0.55, kind


@pytest.mark.parametrize("fault", ["2:stuck@30", "2:clipped@30"])
def test_a_failing_imu_among_three_is_dropped_soon_and_the_orientation_holds(fault, tmp_path):
    clean = simulate_rig("figure8", imus=3, seed=2, duration=60, mag_rate=0)
    sim = simulate_rig("figure8", imus=3, seed=2, duration=60, mag_rate=0, faults=[fault])
    path = tmp_path / "rig.yaml"
    path.write_text(sim.truth_yaml())
    fused_clean, fused = imutool.fuse(clean.rig, calibration=path), imutool.fuse(sim.rig, calibration=path)
    dropped = fused.meta["virtual_imu"]["sensors"]["imu2"]["dropped"]
    assert dropped and 30 - 0.1 <= dropped[0][0] <= 30.5
    assert sum(b - a for a, b in dropped) > 25                       # while it disagrees: to the end
    for name in ("imu0", "imu1"):
        assert not fused.meta["virtual_imu"]["sensors"][name]["dropped"]
    error = metrics.rmse_deg(fused.quat, sim.truth.quat)["inclination"]
    error_clean = metrics.rmse_deg(fused_clean.quat, clean.truth.quat)["inclination"]
    assert error <= 1.1 * error_clean
    single = imutool.fuse(sim.rig["imu2"], calibration=sim.calibrations[2])
    assert metrics.rmse_deg(single.quat, sim.sensor_truth(2).quat)["inclination"] > error


def test_fault_free_sensors_are_never_dropped(four):
    assert not any(sensor["dropped"] for sensor in _sensors(virtual_imu(four.rig)))


def test_two_sensors_report_disagreement_but_drop_nothing():
    sim = simulate_rig("figure8", imus=2, seed=2, duration=30, mag_rate=0, faults=["1:stuck@20"])
    sensors = _sensors(virtual_imu(sim.rig))
    assert not sensors[0]["dropped"] and not sensors[1]["dropped"]
    assert sensors[1]["disagrees"] and 19.9 <= sensors[1]["disagrees"][0][0] <= 20.5


def test_extrinsics_from_the_yaml_are_used(four, truth_yaml):
    sensors = _sensors(virtual_imu(four.rig, truth_yaml))
    assert sensors[2]["source"] == "calibration"
    assert np.allclose(sensors[2]["rotation"], four.rotations[2]) and sensors[2]["time_offset"] == four.offsets[2]


def test_noise_section_sets_the_weights(four, tmp_path):
    import yaml
    doc = four.truth_calibration()
    noise = {"gyroscope": {"noise_density": [1e-3] * 3, "random_walk": [0] * 3, "bias_instability": [0] * 3},
             "sample_rate": 100.0}
    doc["sensors"]["imu3"]["noise"] = noise          # imu3 said to be far noisier than it is
    path = tmp_path / "noisy.yaml"
    path.write_text(yaml.safe_dump(doc))
    weights = [sensor["gyro_weight"] for sensor in _sensors(virtual_imu(four.rig, path))]
    assert weights[3] < 0.05 and abs(weights[0] - weights[1]) < 0.1


def test_select_names_the_reference(four):
    virtual = virtual_imu(four.rig, names=["imu2", "imu0"])
    assert virtual.meta["virtual_imu"]["reference"] == "imu2" and list(virtual.meta["virtual_imu"]["sensors"]) == [
        "imu2", "imu0"]


@pytest.mark.parametrize("text, message", [
    ("extrinsics: {imu1: {rotation: [[1, 0], [0, 1]]}}\n", "not a 3×3 rotation"),
    ("extrinsics: {imu1: {quaternion: [1, 0, 0], time_offset: 0}}\n", "quaternion"),
    ("extrinsics: {imu1: 5}\n", "expected a mapping"),
    ("format: imutool-calibration\nversion: 1\nsensors: {imu1: {gyroscope: {offset: [1, 2]}}}\n", "sensors.imu1"),
])
def test_bad_rig_yaml_is_a_clear_error(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ImutoolError, match=message):
        load_rig_calibration(path)


def test_cli_fuse_imus_all_reports_drops_and_writes_meta(tmp_path, imutool):
    rig, cal, out = tmp_path / "rig.mcap", tmp_path / "rig.yaml", tmp_path / "ori.mcap"
    imutool("simulate", "figure8", "--duration", "20", "--imus", "3", "--imu-fault", "1:stuck@12", "--seed", "2",
            "-o", rig, "--truth-calibration", cal, check=True)
    proc = imutool("fuse", rig, "--imus", "all", "-c", cal, "-o", out, check=True)
    assert "virtual IMU of 3 sensors" in proc.stderr and "imu1 dropped" in proc.stderr
    from mcap.reader import make_reader
    with open(out, "rb") as stream:
        meta = [m for m in make_reader(stream).iter_metadata() if m.name == "imutool"][0].metadata
    assert json.loads(meta["virtual_imu"])["sensors"]["imu1"]["dropped"][0][0] == pytest.approx(12, abs=0.5)


def test_cli_fuse_imus_errors(tmp_path, imutool):
    rig = tmp_path / "rig.mcap"
    imutool("simulate", "static", "--duration", "3", "--imus", "2", "-o", rig, check=True)
    proc = imutool("fuse", rig, "--imus", "imu0,imu7", "-o", tmp_path / "o.csv")
    assert proc.returncode == 1 and "no sensor 'imu7'" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o.csv").exists()
    proc = imutool("fuse", rig, "-o", tmp_path / "o.csv")        # without --imus: one topic must be chosen
    assert proc.returncode == 1 and "several IMU topics" in proc.stderr


@pytest.mark.skipif(not DATAFLASH.exists(), reason="../shared/realdata not present")
def test_dataflash_imu_and_imu2_fuse_with_imus_all(tmp_path, imutool):
    out = tmp_path / "ori.csv"
    proc = imutool("fuse", DATAFLASH, "--imus", "all", "-o", out, check=True)
    assert "virtual IMU of 2 sensors in the frame of IMU" in proc.stderr
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert len(rows) == 45 and np.all(np.isfinite(rows[:, 1:5]))


@pytest.mark.parametrize("dof, probability", [(2, 0.05), (6, 1e-9), (6, 1e-3), (12, 1e-6)])
def test_gate_is_the_chi2_quantile_per_degree_of_freedom(dof, probability):
    from scipy.stats import chi2
    from imutool.multi import vote
    assert vote.gate(dof, probability) == pytest.approx(max(chi2.isf(probability, dof) / dof, 3.0), rel=1e-9)


def test_the_virtual_imus_own_noise_is_the_average_of_four(four, truth_yaml):
    from imutool.simulate import SensorErrors
    noise = virtual_imu(four.rig, truth_yaml).meta["virtual_imu"]["noise"]
    single = SensorErrors()          # every simulated IMU has the default white noise: 1/√4 of it
    assert noise["gyroscope"]["noise_density"][0] == pytest.approx(single.gyro_noise_density / 2, rel=0.1)
    assert noise["accelerometer"]["noise_density"][0] == pytest.approx(single.acc_noise_density / 2, rel=0.1)


def test_fuse_gives_the_virtual_imus_noise_to_mekf_unless_told_otherwise(tmp_path):
    sim = simulate_rig("walk", imus=3, seed=1, duration=20, mag_rate=0)
    path = tmp_path / "rig.yaml"
    path.write_text(sim.truth_yaml())
    virtual = virtual_imu(sim.rig, path)
    density = virtual.meta["virtual_imu"]["noise"]["gyroscope"]["noise_density"][0]      # rad/s/√Hz
    passed = imutool.fuse(sim.rig, "mekf", calibration=path)
    assert np.allclose(passed.quat, imutool.fuse(virtual, "mekf", gyr_noise=np.degrees(density)).quat, atol=1e-12)
    untold = imutool.fuse(virtual, "mekf")                  # mekf's default: one IMU's noise
    assert not np.allclose(passed.quat, untold.quat, atol=1e-3)
    mine = imutool.fuse(sim.rig, "mekf", calibration=path, gyr_noise=0.01)     # explicit wins
    assert np.allclose(mine.quat, untold.quat, atol=1e-12)


def test_one_sensor_has_no_measured_noise():
    sim = simulate_rig("walk", imus=1, seed=2, duration=5)
    assert virtual_imu(sim.rig).meta["virtual_imu"]["noise"] is None


# The C loops of the virtual IMU (imutool/multi/_virtual.c) against numpy doing the same from the equations
# (the former Python implementation of each): equal to rounding.

def test_resample_is_scipys_cubic_hermite_with_centred_slopes_then_the_rotation():
    from scipy.interpolate import CubicHermiteSpline

    from imutool.multi import _virtual
    rng = np.random.default_rng(4)
    at = np.cumsum(rng.uniform(0.005, 0.015, 500))
    values = rng.normal(size=(500, 3))
    slopes = np.empty_like(values)                       # centred differences, one-sided at the ends
    slopes[1:-1] = (values[2:] - values[:-2]) / (at[2:] - at[:-2])[:, None]
    slopes[0] = (values[1] - values[0]) / (at[1] - at[0])
    slopes[-1] = (values[-1] - values[-2]) / (at[-1] - at[-2])
    time = np.concatenate([np.sort(rng.uniform(at[0] - 0.2, at[-1] + 0.2, 700)), at[::7], [at[0], at[-1]],
                           rng.uniform(at[0], at[-1], 50)])          # exact hits, both ends, out of order
    rotation = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    out = np.empty((len(time), 3))
    _virtual.resample(time, at, values, rotation, out)
    inside = (time >= at[0]) & (time <= at[-1])
    expected = np.full((len(time), 3), np.nan)
    expected[inside] = CubicHermiteSpline(at, values, slopes)(time[inside]) @ rotation.T
    assert np.array_equal(np.isnan(out), np.isnan(expected)) and np.isnan(out).any()
    assert np.allclose(out, expected, rtol=0, atol=1e-12, equal_nan=True)


def test_resample_keeps_a_quadratic_exactly_and_falls_back_to_linear_next_to_nan():
    from imutool.multi import _virtual
    at = np.arange(200) * 0.01                           # a uniform grid: centred slopes of a quadratic are exact
    quadratic = np.stack([3 * at ** 2 - at, -at ** 2, 0.5 * at ** 2 + 2], axis=1)
    time = np.linspace(0.0, at[-1], 777)
    out = np.empty((len(time), 3))
    _virtual.resample(time, at, quadratic, np.eye(3), out)
    truth = np.stack([3 * time ** 2 - time, -time ** 2, 0.5 * time ** 2 + 2], axis=1)
    interior = (time >= at[1]) & (time <= at[-2])       # the end intervals have one-sided slopes
    assert np.allclose(out[interior], truth[interior], rtol=0, atol=1e-12)
    values = quadratic.copy()
    values[50, 0] = np.nan            # axis 0: NaN on both intervals touching row 50, linear on the next ones
    _virtual.resample(time, at, values, np.eye(3), out)
    for lo in (48, 51):               # their outer slope would need row 50
        inner = (time > at[lo]) & (time < at[lo + 1])
        assert inner.any()
        assert np.allclose(out[inner, 0], np.interp(time[inner], at[lo:lo + 2], values[lo:lo + 2, 0]), atol=1e-12)
        assert not np.allclose(out[inner, 0], truth[inner, 0], rtol=0, atol=1e-9)   # linear, not the quadratic
    unknown = (time > at[49]) & (time < at[51])
    assert np.isnan(out[unknown]).all()               # the rotation mixes the unknown axis into every one
    other = interior & ~unknown & ~((time > at[48]) & (time < at[49])) & ~((time > at[51]) & (time < at[52]))
    assert np.allclose(out[other], truth[other], rtol=0, atol=1e-12)


def test_correlate_is_numpys_full_correlation_around_lag_zero():
    from imutool.multi import _virtual
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=1001), rng.normal(size=1001)
    out = np.empty(2 * 25 + 1)
    _virtual.correlate(a, b, out)
    full = np.correlate(a, b, "full")               # full[len(b) - 1 + k] = Σ a[n + k] b[n]
    assert np.allclose(out, full[len(b) - 1 - 25:len(b) + 25], rtol=0, atol=1e-10)


def test_moments_are_the_centred_second_moments_of_the_finite_rows():
    from imutool.multi import _virtual
    rng = np.random.default_rng(6)
    a, b = rng.normal(3.0, 1.0, (2000, 3)), rng.normal(-1.0, 2.0, (2000, 3))
    a[10, 1], b[20, 2], b[30, 0] = np.nan, np.inf, np.nan
    out = np.empty((6, 6))
    rows = _virtual.moments(a, b, out)
    both = np.hstack([a, b])
    both = both[np.isfinite(both).all(axis=1)]
    both -= both.mean(axis=0)
    assert rows == 1997 and np.allclose(out, both.T @ both, rtol=1e-12, atol=1e-9)


def _tracked_in_numpy(scaled, valid, offset, threshold, rate, step):
    """The former per-second loop of vote._tracked_chi2, in numpy."""
    pairs, count, dof = scaled.shape
    seconds = -(-count // step)
    padded = np.zeros((pairs, seconds * step, dof))
    padded[:, :count] = scaled
    padded = padded.reshape(pairs, seconds, step, dof)
    ok = np.zeros((pairs, seconds * step), bool)
    ok[:, :count] = valid
    ok = ok.reshape(pairs, seconds, step)
    out = np.zeros((pairs, seconds, step))
    offset = offset.copy()
    for k in range(seconds):
        z = padded[:, k] - offset[:, None]
        chi2 = np.einsum("pbi,pbi->pb", z, z) / dof * ok[:, k]
        out[:, k] = chi2
        agree = ok[:, k] & (chi2 <= threshold)
        used = agree.sum(axis=1)
        mean = np.einsum("pb,pbi->pi", agree, padded[:, k]) / np.maximum(used, 1)[:, None]
        offset += (np.minimum(1.0, used * rate) * (used > 0))[:, None] * (mean - offset)
    return out.reshape(pairs, -1)[:, :count], offset


def test_track_is_the_per_second_loop_in_numpy():
    from imutool.multi import _virtual
    rng = np.random.default_rng(7)
    pairs, count, dof = 3, 1234, 6
    scaled = rng.normal(size=(pairs, count, dof)) + np.linspace(0, 3, count)[None, :, None]    # a drift to track
    scaled[1, 600:700] += 8.0                                                               # a fault
    valid = rng.uniform(size=(pairs, count)) > 0.05
    scaled[~valid] = 0.0
    offset = rng.normal(size=(pairs, dof))
    expected, moved = _tracked_in_numpy(scaled, valid, offset, 3.0, 0.01, 10)
    out = np.empty((pairs, count))
    _virtual.track(scaled, valid, offset, 3.0, 0.01, 10, out)
    assert np.allclose(out, expected, rtol=1e-12, atol=1e-12) and np.allclose(offset, moved, rtol=1e-12, atol=1e-12)
    assert (out[1, 600:700] > 3.0).mean() > 0.9 and (out[0] <= 3.0).mean() > 0.9       # the loop sees both


def test_weighted_mean_and_block_means_are_numpys():
    from imutool.multi import vote
    rng = np.random.default_rng(8)
    stack = rng.normal(size=(3, 1005, 3))
    stack[1, 5:9] = np.nan
    keep = rng.uniform(size=(3, 1005)) > 0.3
    keep[:, 50] = False                                    # nobody: NaN
    variances = np.array([1.0, 0.5, 4.0])
    weights = (1 / variances)[:, None] * (keep & np.isfinite(stack).all(axis=2))
    with np.errstate(invalid="ignore"):                       # 0 / 0 where nobody is kept
        expected = np.einsum("sn,snk->nk", weights, np.nan_to_num(stack)) / weights.sum(axis=0)[:, None]
    found = vote.weighted_mean(stack, variances, keep)
    assert np.isnan(found[50]).all() and np.allclose(found, expected, rtol=1e-12, atol=1e-14, equal_nan=True)
    assert np.allclose(vote.block_means(stack, 10), stack[:, :1000].reshape(3, 100, 10, 3).mean(axis=2),
                       rtol=1e-12, atol=1e-14, equal_nan=True)


@pytest.mark.parametrize("call", [
    lambda v: v.resample(np.zeros(4), np.zeros(5), np.zeros((4, 3)), np.eye(3), np.empty((4, 3))),   # values rows
    lambda v: v.resample(np.zeros(4), np.zeros(4), np.zeros((4, 3)), np.eye(3), np.empty((4, 3), np.float32)),
    lambda v: v.correlate(np.zeros(8), np.zeros(8), np.empty(4)),                                      # even
    lambda v: v.track(np.zeros((1, 4, 6)), np.ones((1, 4), np.uint8), np.zeros((1, 6)), 3.0, 0.1, 1,
                      np.empty((1, 4))),                                                               # not bool
])
def test_the_c_loops_refuse_wrong_shapes_and_types(call):
    from imutool.multi import _virtual
    with pytest.raises(ValueError):
        call(_virtual)
