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


# ------------------------------------------------------------------- a long file's chunks, sampled in rounds

def segments_file(path, segments, errors, rate=100.0):
    """An imutool MCAP of simulated ``segments`` (scenario, duration s, seed) one after the other, with the
    same sensor ``errors`` (or a list: each segment's, the same calibration); returns the true magnetometer
    calibration and earth field (NED µT)."""
    from imutool.formats import open_writer

    offset = 0.0
    with open_writer(path, meta={"device": "test_calsize"}) as writer:
        for k, (scenario, duration, seed) in enumerate(segments):
            sim = simulate(scenario, duration=duration, rate=rate, seed=seed,
                           errors=errors[k] if isinstance(errors, list) else errors)
            writer.add_imu(sim.recording.time + offset, sim.recording.acc, sim.recording.gyr, sim.recording.mag)
            offset += duration
    return sim.calibration.magnetometer, sim.earth_field


def sampled_and_full(path, monkeypatch):
    """The sampled fit of ``path`` (rounds from 10 k samples on) and the full fit on every sample (the
    whole reader, calibrate_mag): their calibrations and the sampled fit's quality."""
    from imutool.formats import ReadOptions, load

    monkeypatch.setattr(subset, "SAMPLE_FROM", 100_000)
    monkeypatch.setattr(subset, "FIRST_ROUND", 10_000)
    fit, _ = subset.fit_file(path, ReadOptions(), field_strength=None, model="auto", force=False)
    full = mag.calibrate_mag(load(path).mag).calibration
    return fit.calibration, full, fit.calibration.quality["subset"]


QUIET = SensorErrors(mag_noise=0.05)      # 8 × less noise: the rounds stop within a test's 300 k samples


def test_chunk_rounds_are_nested_strata_over_the_whole_recording():
    rounds = subset.chunk_rounds(1000, 16)
    assert np.array_equal(np.sort(np.concatenate(rounds)), np.arange(1000))      # each chunk once
    assert len(rounds[0]) >= 16
    for k in range(1, len(rounds) + 1):
        read = np.sort(np.concatenate(rounds[:k]))
        stratum = 1024 // 2 ** (int(np.ceil(np.log2(len(rounds[0])))) + k - 1)
        assert np.array_equal(np.unique(read // stratum), np.arange(-(-1000 // stratum)))   # one in each
    assert [len(r) for r in subset.chunk_rounds(5, None)] == [5]


def test_a_long_recording_is_fitted_on_a_sample_of_its_chunks(tmp_path, monkeypatch):
    path = tmp_path / "dance.mcap"
    truth, field = segments_file(path, [("mag-dance", 1000.0, seed) for seed in range(3)], QUIET)
    sampled, full, said = sampled_and_full(path, monkeypatch)
    assert said["recorded"] == 300_000 and said["read"] < 0.6 * said["recorded"]
    assert said["chunks"][0] < said["chunks"][1]
    errors = [mag.heading_errors_deg(cal, truth, field, GRID) for cal in (sampled, full)]
    assert np.abs(errors[1]).max() < 0.01                                 # the full fit, against the truth
    assert np.abs(errors[0] - errors[1]).max() < 0.01


def test_a_rotation_in_one_part_of_the_recording_is_not_missed(tmp_path, monkeypatch):
    """Lying still for 47 minutes with a 3-minute dance in the middle: the first round's chunks barely
    touch the dance, its coverage is partial, and the rounds go on until the dance's directions are in."""
    path = tmp_path / "still.mcap"
    truth, field = segments_file(path, [("static", 1400.0, 1), ("mag-dance", 200.0, 2), ("static", 1400.0, 3)],
                                 QUIET)
    sampled, full, said = sampled_and_full(path, monkeypatch)
    errors = [mag.heading_errors_deg(cal, truth, field, GRID) for cal in (sampled, full)]
    assert np.abs(errors[1]).max() < 0.02
    assert np.abs(errors[0] - errors[1]).max() < 0.01
    assert sampled.quality["coverage_percent"] >= full.quality["coverage_percent"] - 1


def test_a_disturbed_stretch_weighs_as_in_the_full_fit(tmp_path, monkeypatch):
    """A dance with two minutes near a steel desk (a 4 µT field added) in its second third: the rounds see
    the fit move and read on, and the fit stays within 0.01° of the full fit's."""
    path = tmp_path / "disturbed.mcap"
    desk = SensorErrors(mag_noise=0.05, mag_disturbances=((400.0, 520.0, (3.0, -2.0, 1.5)),))
    truth, field = segments_file(path, [("mag-dance", 1000.0, 4), ("mag-dance", 1000.0, 5), ("mag-dance", 1000.0, 6)],
                                 [QUIET, desk, QUIET])
    sampled, full, said = sampled_and_full(path, monkeypatch)
    errors = [mag.heading_errors_deg(cal, truth, field, GRID) for cal in (sampled, full)]
    assert np.abs(errors[0] - errors[1]).max() < 0.01


# ------------------------------------------------------------------------ still segments, block by block

def in_pieces(recording, size):
    """A ``blocks()`` callable over ``recording`` in pieces of ``size`` samples."""
    def blocks():
        for start in range(0, len(recording.time), size):
            part = slice(start, start + size)
            yield recording.time[part], recording.acc[part], recording.gyr[part]
    return blocks


@pytest.mark.parametrize("scenario, seed", [("six-pose", 0), ("six-pose", 7), ("walk", 1), ("static", 2)])
def test_streamed_still_segments_are_the_whole_arrays(scenario, seed):
    """Block boundaries anywhere (a window crossing them, a run crossing them): the same segments as the
    whole-array path, means and standard deviations to rounding."""
    from imutool.calibration import stillness

    rec = simulate(scenario, duration=None if scenario == "six-pose" else 60.0, rate=200.0, seed=seed).recording
    whole = stillness.still_segments(rec.time, rec.acc, rec.gyr)
    assert whole
    for size in (997, 4096, len(rec.time)):
        got = stillness.still_segments_streamed(in_pieces(rec, size))
        assert [(s.start, s.stop, s.t0, s.t1) for s in got] == [(s.start, s.stop, s.t0, s.t1) for s in whole]
        for a, b in zip(got, whole):
            for name in ("acc_mean", "acc_std", "gyr_mean", "gyr_std"):
                assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("suffix", [".mcap", ".csv"])
def test_calibrate_accel_of_a_large_file_streams_its_poses(tmp_path, monkeypatch, suffix):
    """A real six-pose MCAP or CSV read block by block (the stream reader, four passes) gives the poses and
    the fit of the whole read, and both recover the simulated accelerometer errors."""
    from imutool.calibration import accel, stillness
    from imutool.formats import ReadOptions, load, save

    sim = simulate("six-pose", rate=200.0, seed=3)
    path = tmp_path / f"six{suffix}"
    save(sim.recording, path)
    assert accel.find_poses_file(path, ReadOptions()) is None                  # small: read whole
    monkeypatch.setattr(stillness, "STREAM_FROM_BYTES", 0)
    poses = accel.find_poses_file(path, ReadOptions())
    rec = load(path)
    every = accel.find_poses(rec.time, rec.acc, rec.gyr)
    assert [(p.t0, p.t1, p.samples) for p in poses] == [(p.t0, p.t1, p.samples) for p in every]
    whole, streamed = accel.calibrate(rec), accel.calibrate(None, poses=poses)
    assert np.allclose(streamed.calibration.offset, whole.calibration.offset, rtol=0, atol=1e-9)
    assert np.allclose(streamed.calibration.offset, sim.calibration.accelerometer.offset, atol=0.02)


def test_calibrate_gyro_of_a_large_file_streams(tmp_path, monkeypatch):
    """Still, then dancing: the streamed fit (bias, noise, the field's turn while still) is the whole
    read's, and the bias the simulated one; a dance that never stands still is refused alike."""
    from imutool.calibration import gyro, stillness
    from imutool.errors import ImutoolError
    from imutool.formats import ReadOptions, load

    path = tmp_path / "still.mcap"
    segments_file(path, [("static", 30.0, 1), ("mag-dance", 30.0, 2)], SensorErrors(), rate=200.0)
    monkeypatch.setattr(stillness, "STREAM_FROM_BYTES", 0)
    streamed, whole = gyro.calibrate_file(path, ReadOptions()), gyro.calibrate(load(path))
    assert np.allclose(streamed.calibration.offset, whole.calibration.offset, rtol=0, atol=1e-12)
    mine, theirs = streamed.calibration.quality, whole.calibration.quality
    assert mine.keys() == theirs.keys() and mine["reasons"] == theirs["reasons"]
    for key in ("samples", "duration", "t0", "t1", "mag_turn_deg", "noise_std", "bias_std"):
        assert np.allclose(mine[key], theirs[key], rtol=1e-9, atol=0)
    assert "mag_turn_deg" in streamed.calibration.quality
    assert np.allclose(streamed.calibration.offset, SensorErrors().gyro_bias, atol=2e-3)
    walk = tmp_path / "walk.mcap"
    segments_file(walk, [("mag-dance", 30.0, 3)], SensorErrors(), rate=200.0)
    with pytest.raises(ImutoolError) as streamed_error:
        gyro.calibrate_file(walk, ReadOptions())
    with pytest.raises(ImutoolError) as whole_error:
        gyro.calibrate(load(walk))
    assert str(streamed_error.value) == str(whole_error.value)
