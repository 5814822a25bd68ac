"""mekf against simulated truth (attached magnet, uncalibrated sensor, rest, rates), block by block, the
smoother, the default rule, w ≥ 0 and the input checks of fuse."""

import dataclasses

import numpy as np
import pytest

from conftest import run_imutool
from imutool import fusion, metrics
from imutool.fusion import mekf as mekf_module
from imutool.fusion import registry
from imutool.fusion.ekf import recording_inputs
from imutool.recording import Recording
from imutool.simulate import SensorErrors, simulate

CALIBRATED = dataclasses.replace(SensorErrors(), mag_hard_iron=(0.0, 0.0, 0.0), mag_soft_iron=np.eye(3))
MAGNET = np.array([30.0, -20.0, 15.0])   # µT, body frame


def total(q, truth) -> float:
    return metrics.rmse_deg(q, truth)["total"]


def with_magnet(rec, t0: float, offset) -> Recording:
    """The recording with a body-fixed field offset from ``t0`` on (a magnet attached to the device)."""
    mag = rec.mag.copy()
    mag[rec.mag_time >= t0] += offset
    return Recording(rec.time, rec.acc, rec.gyr, mag, rec.mag_time, rec.temperature, rec.meta)


def run(rec, **params):
    gyr, acc, mag, mag_new, dt = recording_inputs(rec)
    return mekf_module.mekf(gyr, acc, mag, dt, mag_new=mag_new, return_bias=True, return_mag_bias=True, **params)


def test_attached_magnet_is_learnt_as_the_magnetometer_bias():
    sim = simulate("random", duration=60, rate=100, seed=1, errors=CALIBRATED)
    rec = with_magnet(sim.recording, 20.0, MAGNET)
    q, _, cbias = run(rec)
    assert np.linalg.norm(cbias[-1] - MAGNET) < 4.0, cbias[-1]
    late = rec.time > 45
    assert metrics.rmse_deg(q[late], sim.truth.quat[late])["heading"] < 6.0


def test_uncalibrated_hard_iron_is_learnt_from_rotation():
    """Troni & Whitcomb: with rotation the bias is observable; the simulator's hard iron (soft iron off, so
    that the bias is exactly the hard iron) is the estimate's truth."""
    errors = dataclasses.replace(SensorErrors(), mag_soft_iron=np.eye(3))
    sim = simulate("random", duration=60, rate=100, seed=2, errors=errors)
    q, _, cbias = run(sim.recording)
    assert np.linalg.norm(cbias[-1] - np.asarray(errors.mag_hard_iron)) < 4.0, cbias[-1]
    late = sim.recording.time > 30
    assert metrics.rmse_deg(q[late], sim.truth.quat[late])["heading"] < 6.0


def test_gyro_bias_is_learnt_at_rest():
    sim = simulate("static", duration=30, rate=100, seed=3, errors=CALIBRATED)
    _, bias, _ = run(sim.recording)
    assert np.degrees(np.abs(bias[-1] - sim.gyro_bias[-1])).max() < 0.02, (bias[-1], sim.gyro_bias[-1])


def test_a_magnet_attached_to_a_still_device_moves_the_bias_not_the_heading():
    """Lying still, a magnet appears at 30 s: with no rotation the offset cannot be told from a heading change,
    and the gyroscope says the device did not turn. At rest the orientation walks only by the gyro's noise,
    so the heading keeps what it had (oracle: the simulator's truth; with the motion's larger process noise
    the heading slid 2–3.6° on these seeds)."""
    from imutool.calibration.model import Calibration
    for seed in (1, 4, 7):
        errors = SensorErrors().with_preset("attached", seed)
        sim = simulate("static", duration=60, rate=100, seed=seed, errors=errors)
        rec = Calibration(**{name: getattr(sim.calibration, name)
                             for name in ("accelerometer", "gyroscope", "magnetometer")}).apply(sim.recording)
        q = mekf_module.mekf(rec.gyr, rec.acc, rec.mag, time=rec.time)
        late = rec.time > 30
        assert metrics.rmse_deg(q[late], sim.truth.quat[late])["heading"] < 1.0, seed


def test_the_same_motion_at_40_200_1000_hz_gives_close_errors():
    """Densities and time constants: the error does not depend on the sample rate."""
    errors = [total(fusion.fuse(sim.recording, "mekf").quat, sim.truth.quat)
              for sim in (simulate("figure8", duration=60, rate=rate, seed=1, errors=CALIBRATED)
                          for rate in (40, 200, 1000))]
    assert max(errors) - min(errors) < 0.25 * min(errors) + 0.3, errors


def test_vqf_package_on_the_same_input_is_no_better_with_a_calibrated_sensor():
    """Peer oracle: the vqf package (its defaults) on identical samples; mekf is at least as close to the truth."""
    sim = simulate("figure8", duration=60, rate=100, seed=4, errors=CALIBRATED)
    ours = total(fusion.fuse(sim.recording, "mekf").quat, sim.truth.quat)
    peer = total(fusion.fuse(sim.recording, "vqf").quat, sim.truth.quat)
    assert ours <= peer


def test_smoother_is_closer_to_the_truth_than_the_forward_pass():
    sim = simulate("random", duration=60, rate=100, seed=5, errors=CALIBRATED)
    forward = total(fusion.fuse(sim.recording, "mekf").quat, sim.truth.quat)
    smoothed = total(fusion.fuse(sim.recording, "mekf", smooth=True).quat, sim.truth.quat)
    assert smoothed < forward


@pytest.mark.parametrize("scenario", ["static", "walk"])
def test_smoother_keeps_the_heading_through_an_attached_magnet(scenario):
    # the magnet is there from the backward pass's start: that pass must learn it (or say it cannot: no
    # rotation, heading unknown) rather than carry the forward's final bias into the samples before it
    sim = simulate(scenario, duration=60, rate=100, seed=8, errors=CALIBRATED)
    rec = with_magnet(sim.recording, 30.0, MAGNET)
    forward = total(fusion.fuse(rec, "mekf").quat, sim.truth.quat)
    smoothed = total(fusion.fuse(rec, "mekf", smooth=True).quat, sim.truth.quat)
    assert smoothed < forward + 0.25 and smoothed < 3.0


def test_block_by_block_is_bit_identical_to_one_call(monkeypatch):
    sim = simulate("walk", duration=30, rate=100, seed=6)
    rec = with_magnet(sim.recording, 10.0, MAGNET)
    whole = fusion.fuse(rec, "mekf").quat
    monkeypatch.setattr(mekf_module, "BLOCK", 777)
    run_ = fusion.start(rec, "mekf")
    counts = list(run_)
    assert len(counts) > 3
    assert np.array_equal(run_.orientation.quat, whole)


def test_every_algorithm_returns_w_non_negative_and_the_same_rotation():
    sim = simulate("random", duration=20, rate=100, seed=7)
    for name, algo in registry.algorithms().items():
        for frame in ("ned", "enu"):
            q = fusion.fuse(sim.recording, name, frame=frame).quat
            rows = np.isfinite(q).all(axis=1)
            assert (q[rows, 0] >= 0).all(), (name, frame)
            raw = fusion.arrays.to_frame(algo.run(sim.recording, algo.resolve({})), algo.frame, frame)
            assert np.allclose(np.abs(np.sum(q[rows] * raw[rows], axis=1)), 1.0), (name, frame)


def test_default_rule_is_vqf_until_an_own_filter_is_never_worse(monkeypatch):
    assert registry.default() == ("vqf" if min(registry.WORST_RATIO.values()) > 1.0 else
                                  min(registry.WORST_RATIO, key=registry.WORST_RATIO.get))
    monkeypatch.setattr(registry, "WORST_RATIO", {"mekf": 1.3, "ekf": 3.3})
    assert registry.default() == "vqf" and "no own filter" in registry.why_default()
    monkeypatch.setattr(registry, "WORST_RATIO", {"mekf": 0.97, "ekf": 3.3})
    assert registry.default() == "mekf" and registry.get().name == "mekf"


def test_calibration_noise_sets_the_gyro_noise_model(tmp_path):
    """A calibration YAML's noise section (Allan deviation in rad/s/√Hz and rad/s²/√Hz, per axis) becomes
    mekf's °/s/√Hz and °/s/√s (the axes' mean); a parameter given explicitly wins."""
    from imutool.calibration.model import Calibration, NoiseCalibration, save_calibration

    gyro = {"noise_density": np.array([1e-4, 2e-4, 3e-4]), "random_walk": np.full(3, 1e-5),
            "bias_instability": np.full(3, 5e-5)}
    save_calibration(Calibration(noise=NoiseCalibration(gyroscope=gyro, sample_rate=200.0)), tmp_path / "cal.yaml")
    rec = simulate("static", duration=3, rate=100, seed=9).recording
    params = fusion.fuse(rec, "mekf", calibration=tmp_path / "cal.yaml").meta["params"]
    assert params["gyr_noise"] == pytest.approx(np.degrees(2e-4))
    assert params["gyr_bias_walk"] == pytest.approx(np.degrees(1e-5))
    given = fusion.fuse(rec, "mekf", calibration=tmp_path / "cal.yaml", gyr_noise=0.05)
    assert given.meta["params"]["gyr_noise"] == 0.05
    assert fusion.fuse(rec, "mekf").meta["params"]["gyr_noise"] == mekf_module.PARAMS["gyr_noise"].default


def test_fuse_refuses_an_accelerometer_without_gravity(tmp_path):
    sim = simulate("walk", duration=2, rate=100, seed=8, errors=SensorErrors.ideal())
    rec = sim.recording
    linear = Recording(rec.time, np.full_like(rec.acc, 0.3 / np.sqrt(3)), rec.gyr, rec.mag, rec.mag_time)
    from imutool import formats
    formats.save(linear, tmp_path / "linear.csv")
    proc = run_imutool("fuse", tmp_path / "linear.csv", "-o", tmp_path / "out.csv")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert "mean |a| = 0.3 m/s²: linear acceleration with gravity removed?" in proc.stderr
    assert not (tmp_path / "out.csv").exists()


def test_fuse_without_gyroscope_points_to_ecompass(tmp_path):
    lines = ["time,ax,ay,az,gx,gy,gz,mx,my,mz"] + [f"{k / 100},0,0,9.8,,,,20,0,40" for k in range(10)]
    (tmp_path / "accmag.csv").write_text("\n".join(lines) + "\n")
    proc = run_imutool("fuse", tmp_path / "accmag.csv", "-o", tmp_path / "out.csv")
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and "use -a ecompass" in proc.stderr
    assert run_imutool("fuse", tmp_path / "accmag.csv", "-a", "ecompass", "-o", tmp_path / "out.csv").returncode == 0
