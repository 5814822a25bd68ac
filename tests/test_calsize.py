"""calibrate mag at any size: the streamed direction subset against the full fit and the simulator's truth,
and its independence of sample order, block size and a slow rotation's duplication."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import run_imutool
from imutool.calibration import mag, subset
from imutool.calibration.model import MagCalibration
from imutool.simulate import SensorErrors, simulate

FIELD_NED = 50.0 * np.array([np.cos(np.radians(60.0)), 0.0, np.sin(np.radians(60.0))])
SOFT = np.array([[1.05, 0.04, -0.03], [0.04, 0.95, 0.02], [-0.03, 0.02, 1.0]])
HARD = np.array([20.0, -30.0, 10.0])
TRUTH = MagCalibration(HARD, SOFT, 50.0)
GRID = Rotation.concatenate([mag.evaluation_rotations(0.0), mag.evaluation_rotations(30.0)])


def readings(rotations, noise=0.4, seed=0):
    """Closed-form raw samples: soft⁻¹ · Rᵀ field + hard + Gaussian noise (µT)."""
    body = rotations.inv().apply(FIELD_NED)
    return np.linalg.solve(SOFT, body.T).T + HARD + np.random.default_rng(seed).normal(0, noise, body.shape)


def quick_dance(n=60_000, seed=0):
    return readings(Rotation.random(n, random_state=seed), seed=seed)


def slow_turn(n, seed=5):
    """A slow rotation: level, yaw turning once round over n samples (a band of directions, many samples)."""
    yaw = np.linspace(0, 360, n, endpoint=False)
    return readings(Rotation.from_euler("ZYX", np.column_stack([yaw, np.zeros(n), np.zeros(n)]), degrees=True),
                    seed=seed)


def heading(calibration):
    return mag.heading_errors_deg(calibration, TRUTH, FIELD_NED, GRID)


def subset_fit(samples, block=50_000):
    streamed = subset.stream(subset.in_blocks(np.arange(len(samples), dtype=float), samples, block))
    return subset.calibrate(streamed)


def test_subset_fit_matches_full_fit_and_truth():
    samples = quick_dance(300_000)
    sub, full = subset_fit(samples), mag.calibrate_mag(samples)
    assert sub.calibration.quality["subset"]["recorded"] == len(samples)
    assert sub.calibration.quality["subset"]["fitted"] <= subset.BANDS * subset.SECTORS * subset.PER_CELL
    assert np.abs(heading(full.calibration)).max() < 0.02                # the full fit, against the truth
    assert np.abs(heading(sub.calibration) - heading(full.calibration)).max() < 0.01
    assert np.linalg.norm(sub.calibration.hard_iron - HARD) < 0.02
    assert sub.verdict.level == "good" and sub.model == "full"


def test_the_cube_means_carry_every_sample():
    """Without the polish on the cube means the subset alone is several times less precise."""
    samples = quick_dance(300_000)
    streamed = subset.stream(subset.in_blocks(np.arange(len(samples), dtype=float), samples))
    mean, count, weight = streamed.means
    assert count.sum() == len(samples)
    assert np.allclose((mean * count[:, None]).sum(axis=0), samples.sum(axis=0))
    bare = mag.calibrate_mag(streamed.values)
    polished = subset.calibrate(streamed)
    assert np.abs(heading(polished.calibration)).max() < np.abs(heading(bare.calibration)).max()


def test_order_and_block_size_do_not_change_the_fit():
    samples = quick_dance(100_000)
    shuffled = samples[np.random.default_rng(3).permutation(len(samples))]
    fits = [subset_fit(samples), subset_fit(shuffled), subset_fit(samples, block=7_001)]
    errors = [heading(fit.calibration) for fit in fits]
    for other in errors[1:]:
        assert np.abs(other - errors[0]).max() < 0.005


def disturbed_turn(n, seed):
    """A slow level turn recorded near a steel desk: the field 2 % stronger along its own direction."""
    return HARD + (slow_turn(n, seed) - HARD) * 1.02


def test_a_slow_rotation_does_not_outweigh_a_quick_one():
    """The band of a slow turn recorded again and again (twice sample for sample, twice anew) adds only
    samples where there are already plenty: the subset keeps few of them and its fit hardly moves, while the
    full fit, weighted by time, follows the band further."""
    quick, turn = quick_dance(40_000), disturbed_turn(100_000, 5)
    once = np.concatenate([quick, turn])
    again = np.concatenate([quick, turn, turn, disturbed_turn(100_000, 6), disturbed_turn(100_000, 8)])
    streamed = subset.stream(subset.in_blocks(np.arange(len(again), dtype=float), again))
    from_band = ~np.isin(subset.priority(streamed.values), subset.priority(quick))
    assert from_band.mean() < 0.2                                   # 91 % of the samples recorded
    moved_subset = np.abs(heading(subset.calibrate(streamed).calibration) - heading(subset_fit(once).calibration))
    moved_full = np.abs(heading(mag.calibrate_mag(again).calibration) - heading(mag.calibrate_mag(once).calibration))
    assert moved_subset.max() < 0.03
    assert moved_full.max() > 0.05


def test_direction_cells_have_equal_area():
    directions = np.random.default_rng(0).normal(size=(2_000_000, 3))
    counts = np.bincount(subset.direction_cells(directions), minlength=subset.BANDS * subset.SECTORS)
    expected = len(directions) / len(counts)
    assert np.abs(counts - expected).max() < 5 * np.sqrt(expected)


def test_priority_depends_on_the_values_only():
    values = np.random.default_rng(1).normal(size=(1000, 3))
    order = np.random.default_rng(2).permutation(1000)
    assert np.array_equal(subset.priority(values)[order], subset.priority(values[order]))
    assert len(np.unique(subset.priority(values))) == 1000


@pytest.fixture(scope="module")
def long_dance(tmp_path_factory):
    """A 250 k-sample simulated mag-dance MCAP (more than SUBSET_FROM) and its simulation."""
    sim = simulate("mag-dance", duration=2500.0, rate=100.0, seed=4, errors=SensorErrors())
    path = tmp_path_factory.mktemp("calsize") / "dance.mcap"
    from imutool.formats import save
    save(sim.recording, path)
    return path, sim


def test_cli_streams_a_long_recording(long_dance):
    path, sim = long_dance
    proc = run_imutool("calibrate", "mag", path, "--json", check=True)
    doc = json.loads(proc.stdout)
    assert doc["quality"]["subset"]["recorded"] == len(sim.recording.mag)
    streamed = MagCalibration(np.array(doc["hard_iron"]), np.array(doc["soft_iron"]), doc["field_strength"])
    full = mag.calibrate_mag(sim.recording.mag).calibration
    truth = sim.calibration.magnetometer
    errors = [mag.heading_errors_deg(cal, truth, sim.earth_field, GRID) for cal in (streamed, full)]
    assert np.abs(errors[1]).max() < 0.05                               # the full fit, against the truth
    assert np.abs(errors[0] - errors[1]).max() < 0.01


def test_blocks_hold_what_the_whole_reader_reads(long_dance):
    from imutool.calibration import blocks
    from imutool.formats import ReadOptions, load

    path, _ = long_dance
    found = blocks.mag_chunks(path, ReadOptions())
    parts = list(found.blocks())
    whole = load(path)
    assert found.recorded == len(whole.mag) and found.has_imu and len(parts) > 1
    assert np.array_equal(np.concatenate([p[0] for p in parts]), whole.mag_time)
    assert np.array_equal(np.concatenate([p[1] for p in parts]), whole.mag)


def test_a_damaged_chunk_is_read_whole_with_the_readers_warning(long_dance, tmp_path):
    """The stream gives up on a chunk that fails its checksum; the whole read skips it and says so, and
    its samples go through the same subset."""
    from imutool.formats.mcap.reader import read_source
    from imutool.formats.mcap.scan import scan_file

    path, _ = long_dance
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(path.read_bytes())
    data, _ = read_source(broken)
    chunk = scan_file(data).chunks[10]
    del data
    with open(broken, "r+b") as stream:
        stream.seek(int(chunk["start"]) + 100)
        stream.write(b"\xff" * 16)
    proc = run_imutool("calibrate", "mag", broken, "--json", check=True)
    assert "is corrupt" in proc.stderr
    recorded = json.loads(proc.stdout)["quality"]["subset"]["recorded"]     # the subset of what was read
    assert len(long_dance[1].recording.mag) - 300 < recorded < len(long_dance[1].recording.mag)


def test_a_recording_without_summary_is_read_whole(tmp_path):
    from imutool.calibration import blocks
    from imutool.formats import ReadOptions

    path = tmp_path / "cut.mcap"
    sim = simulate("mag-dance", duration=20.0, rate=100.0, seed=1)
    from imutool.formats import save
    save(sim.recording, path)
    path.write_bytes(path.read_bytes()[:-200])
    assert blocks.mag_chunks(path, ReadOptions()) is None
