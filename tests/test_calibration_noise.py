"""Allan deviation against allantools (the peer library) and noise parameters against the simulator's
stated densities (`SensorErrors`: white-noise density N, bias random walk K)."""

import json

import numpy as np
import pytest
import yaml

from conftest import run_imutool
from imutool import save
from imutool.calibration import noise
from imutool.calibration.model import Calibration, NoiseCalibration, load_calibration, save_calibration
from imutool.simulate import SensorErrors, simulate

#: crossovers near τ = 1 s, so 30 min show both slopes well (the 2 h case is in the benchmark)
ERRORS = SensorErrors(gyro_noise_density=1.75e-4, gyro_bias_walk=3e-4, acc_noise_density=2.5e-3,
                      acc_bias_walk=4e-3)


@pytest.fixture(scope="module")
def still(tmp_path_factory):
    sim = simulate("static", duration=1800, rate=100, mag_rate=0, seed=7, errors=ERRORS)
    path = tmp_path_factory.mktemp("noise") / "still.mcap"
    save(sim.recording, path)
    return sim, path


def test_overlapping_allan_deviation_equals_allantools():
    allantools = pytest.importorskip("allantools")
    rng = np.random.default_rng(1)
    n = 30000
    values = rng.normal(0, 0.02, (n, 3)) + np.cumsum(rng.normal(0, 1e-4, (n, 3)), axis=0) + [0.1, -2.0, 9.8]
    ours = noise.allan_deviation(values, rate=200.0)
    for axis in range(3):
        taus, adev, _, counts = allantools.oadev(values[:, axis], rate=200.0, data_type="freq", taus=ours.tau)
        assert np.allclose(taus, ours.tau) and np.array_equal(counts, ours.terms)
        assert np.max(np.abs(adev / ours.adev[:, axis] - 1)) < 1e-9
    assert np.all(ours.low < ours.adev) and np.all(ours.adev < ours.high)
    # the interval widens with τ (fewer independent averages)
    width = np.log(ours.high[:, 0] / ours.low[:, 0])
    assert width[-1] > 5 * width[0]


def test_allan_deviation_of_white_noise_falls_as_one_over_root_tau():
    """Physics: white noise of density N has σ(τ) = N/√τ; within the 68 % interval at most τ."""
    rng = np.random.default_rng(2)
    density, rate = 0.01, 100.0
    ours = noise.allan_deviation(rng.normal(0, density * np.sqrt(rate), 100000), rate)
    expected = density / np.sqrt(ours.tau)
    inside = (ours.low <= expected) & (expected <= ours.high)
    assert inside.mean() > 0.55


def test_noise_parameters_match_the_simulated_densities(still):
    sim, _ = still
    fit = noise.characterise(sim.recording)
    cal = fit.calibration
    assert cal.sample_rate == pytest.approx(100.0)
    for found, density, walk in ((cal.gyroscope, ERRORS.gyro_noise_density, ERRORS.gyro_bias_walk),
                                 (cal.accelerometer, ERRORS.acc_noise_density, ERRORS.acc_bias_walk)):
        assert np.allclose(found["noise_density"], density, rtol=0.1)
        assert np.allclose(found["random_walk"], walk, rtol=0.1)
        # no flicker noise simulated: the flat part is where white noise and walk cross, σ_min ≈ √(2 N K/√3)
        assert np.allclose(found["bias_instability"] * 0.664, np.sqrt(2 * density * walk / np.sqrt(3)), rtol=0.2)
    assert fit.verdict.level == "good"


def test_the_full_model_fit_reads_n_and_k_off_an_exact_curve_with_a_crossover_inside():
    """IEEE 952's σ² = N²/τ + C + K²τ/3 evaluated exactly (crossover at 30 s, a flat term): the fit over every τ
    gives back N and K, where reading the ±½ slopes as lines would be biased by the neighbouring terms."""
    tau = np.logspace(-2, 3, 60)
    density, flat, walk = 1.75e-4, 2e-10, 1e-5
    sigma = np.sqrt(density ** 2 / tau + flat + walk ** 2 * tau / 3)
    curve = noise.AllanDeviation(tau, sigma[:, None], sigma[:, None], sigma[:, None], np.ones_like(tau),
                                 np.full_like(tau, 50.0))
    found = noise.parameters(curve)
    assert found["noise_density"][0] == pytest.approx(density, rel=1e-6)
    assert found["random_walk"][0] == pytest.approx(walk, rel=1e-6)
    assert not found["notes"]


def test_a_short_recording_gives_an_upper_bound_for_the_random_walk():
    sim = simulate("static", duration=120, rate=100, mag_rate=0, seed=3, errors=SensorErrors(gyro_bias_walk=1e-6))
    fit = noise.characterise(sim.recording)
    assert fit.verdict.level == "fair" and "is an upper bound" in fit.verdict.summary()
    assert np.all(fit.calibration.gyroscope["random_walk"] > 1e-6)


def test_cli_noise_yaml_plot_and_kalibr_export(still, tmp_path):
    sim, path = still
    out, png, imu_yaml = tmp_path / "cal.yaml", tmp_path / "allan.png", tmp_path / "imu.yaml"
    proc = run_imutool("calibrate", "noise", path, "-o", out, "--plot", png, "--json", check=True)
    result = json.loads(proc.stdout)
    assert result["sensor"] == "noise" and result["sample_rate"] == pytest.approx(100.0)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cal = load_calibration(out)
    assert np.allclose(cal.noise.gyroscope["noise_density"], ERRORS.gyro_noise_density, rtol=0.1)
    run_imutool("export", out, "--to", "kalibr", "--rostopic", "/imu0", "-o", imu_yaml, check=True)
    doc = yaml.safe_load(imu_yaml.read_text())
    assert doc["rostopic"] == "/imu0" and doc["update_rate"] == pytest.approx(100.0)
    assert doc["gyroscope_noise_density"] == pytest.approx(ERRORS.gyro_noise_density, rel=0.1)
    assert doc["gyroscope_random_walk"] == pytest.approx(ERRORS.gyro_bias_walk, rel=0.1)
    assert doc["accelerometer_noise_density"] == pytest.approx(ERRORS.acc_noise_density, rel=0.1)
    assert doc["accelerometer_random_walk"] == pytest.approx(ERRORS.acc_bias_walk, rel=0.1)


def test_noise_section_round_trip_and_merge(tmp_path):
    path = tmp_path / "cal.yaml"
    sim = simulate("static", duration=10, seed=1)
    save_calibration(Calibration(gyroscope=sim.calibration.gyroscope), path)
    values = {"noise_density": np.array([1.0, 2, 3]), "random_walk": np.array([4.0, 5, 6]),
              "bias_instability": np.array([7.0, 8, 9])}
    save_calibration(Calibration(noise=NoiseCalibration(values, values, 200.0)), path)
    back = load_calibration(path)
    assert back.gyroscope is not None and back.noise.sample_rate == 200.0
    assert np.array_equal(back.noise.accelerometer["bias_instability"], [7, 8, 9])
    assert "# noise: Allan deviation per axis" in path.read_text()


@pytest.mark.parametrize("scenario, options, message", [
    ("six-pose", ["--duration", "90"], "the device moved"),
    ("static", ["--duration", "100", "--gap", "40:41"], "not evenly spaced"),
    ("static", ["--duration", "30"], "at least 60 s of stillness"),
])
def test_cli_refuses_what_allan_deviation_cannot_use(tmp_path, scenario, options, message):
    rec = tmp_path / "rec.csv"
    run_imutool("simulate", scenario, *options, "--mag-rate", "0", "-o", rec, check=True)
    proc = run_imutool("calibrate", "noise", rec, "-o", tmp_path / "cal.yaml")
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1 and message in proc.stderr
    assert not (tmp_path / "cal.yaml").exists()


def test_kalibr_export_needs_the_noise_section(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(Calibration(gyroscope=simulate("static", duration=10).calibration.gyroscope), path)
    proc = run_imutool("export", path, "--to", "kalibr")
    assert proc.returncode == 1 and "calibrate noise" in proc.stderr


def _continuous_bound(density, walk, duration, rate):
    """The Cramér–Rao bound of K written independently of imutool: Whittle's Fisher information of the
    continuous two-sided spectrum S(f) = N² + K²/(2πf)² (IEEE 952) at the Fourier frequencies j/T up to f_s/2."""
    f = np.arange(1, int(duration * rate / 2) + 1) / duration
    spectrum = density ** 2 + walk ** 2 / (2 * np.pi * f) ** 2
    d = np.stack([np.ones_like(f), 1 / (2 * np.pi * f) ** 2]) / spectrum
    return 0.5 * np.sqrt(np.linalg.inv(d @ d.T)[1, 1]) / walk ** 2


def test_random_walk_bound_agrees_with_the_continuous_spectrum():
    """The bound from the exact spectrum of the sampled differences equals the continuous-spectrum one (the
    information on K lies far below Nyquist): 7.0 % for 2 h of the simulator's default gyroscope."""
    for density, walk in ((1.75e-4, 1e-5), (2.5e-3, 4e-4), (1e-3, 1e-3)):
        ours = noise.random_walk_bound(density, walk, 7200.0, 200.0)
        assert ours == pytest.approx(_continuous_bound(density, walk, 7200.0, 200.0), rel=0.02)
    assert noise.random_walk_bound(1.75e-4, 1e-5, 7200.0, 200.0) == pytest.approx(0.070, abs=0.001)
    assert noise.random_walk_bound(1.75e-4, 1e-5, 7200.0, 200.0, flicker=True) > 0.085


def test_spectral_maximum_likelihood_reaches_the_cramer_rao_bound():
    """Monte Carlo over 24 records of white noise + rate random walk (drawn here with numpy, as the simulator
    defines them: per-sample σ = N√f_s, walk steps K/√f_s): the scatter of K is that of an efficient
    estimator (within the sampling error of 24 draws), unbiased, and N is within 2 % (σ ≈ 0.4 %)."""
    density, walk, rate, samples = 1e-3, 1e-3, 100.0, 200_000
    bound = _continuous_bound(density, walk, samples / rate, rate)
    errors, flicker = [], []
    for seed in range(24):
        rng = np.random.default_rng(100 + seed)
        values = (rng.normal(0, density * np.sqrt(rate), samples)
                  + np.cumsum(rng.normal(0, walk / np.sqrt(rate), samples)))
        white, flat, walked = noise.spectral_terms(values, rate)[0]
        assert np.sqrt(white) == pytest.approx(density, rel=0.02)
        errors.append(np.sqrt(walked) / walk - 1)
        flicker.append(flat > 0)
    errors = np.array(errors)
    assert 0.6 * bound < errors.std() < 1.4 * bound
    assert abs(errors.mean()) < 3 * bound / np.sqrt(len(errors))
    assert np.mean(flicker) <= 0.25          # the flicker term is kept only when the data ask for it


def test_spectral_fit_keeps_flicker_noise_when_it_is_there():
    """White noise + flicker of spectrum B²/(2πf) (shaped here in the frequency domain): the flicker term is
    kept, its Allan level C = (2 ln 2/π) B² comes back, and N is not pulled up by it."""
    rate, samples, density, level = 100.0, 2 ** 18, 1e-3, 1e-3
    rng = np.random.default_rng(5)
    f = np.fft.rfftfreq(samples, 1 / rate)
    shape = np.zeros_like(f)
    shape[1:] = np.sqrt(level ** 2 / (2 * np.pi * f[1:]) * rate * samples / 2)   # two-sided → rfft amplitude
    spectrum = shape * (rng.normal(size=len(f)) + 1j * rng.normal(size=len(f)))
    flicker = np.fft.irfft(spectrum, samples)
    values = rng.normal(0, density * np.sqrt(rate), samples) + flicker
    white, flat, _ = noise.spectral_terms(values, rate)[0]
    assert np.sqrt(white) == pytest.approx(density, rel=0.03)
    assert flat == pytest.approx(2 * np.log(2) / np.pi * level ** 2, rel=0.3)
