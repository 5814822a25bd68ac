"""`fusion.Run`: fusing block by block while a writer follows (what `imutool fuse` does), against one-shot fuse()."""

import dataclasses
import time

import pytest

from imutool import formats, fusion
from imutool.errors import ImutoolError
from imutool.fusion import ekf as ekf_module
from test_fusion import simulate


@pytest.fixture
def small_blocks(monkeypatch):
    from imutool.formats import csv
    monkeypatch.setattr(ekf_module, "BLOCK", 1500)   # many filter blocks, writer blocks across them
    monkeypatch.setattr(csv, "WRITE_BLOCK", 4000)


def test_writing_follows_the_filter_and_gives_the_same_file(tmp_path, small_blocks):
    def slow(recording, params, out):   # a writer that did not wait for its rows would find them unfilled
        for done in ekf_module.blocks(recording, params, out):
            time.sleep(0.002)
            yield done

    rec, _ = simulate(n=20000, noise=0.002)
    formats.save_orientation(fusion.fuse(rec, "ekf", frame="enu"), tmp_path / "whole.csv")
    run = fusion.start(rec, "ekf", frame="enu")
    run.algo = dataclasses.replace(run.algo, blocks=slow)
    counts = run.in_background()
    formats.save_orientation(run.orientation, tmp_path / "followed.csv", ready=counts)
    assert (tmp_path / "followed.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()
    assert run.orientation.meta["unknown"] == 0 and run.orientation.meta["nan_gyr"] == 0


def test_counts_cover_every_segment_after_a_restart(small_blocks):
    rec, _ = simulate(n=6000, noise=0.002)
    rec.time[4000:] += 3.0     # a gap: the filter restarts at sample 4000
    counts = list(fusion.start(rec, "ekf"))
    assert counts == sorted(counts) and counts[-1] == len(rec) and 4000 in counts
    assert fusion.fuse(rec, "ekf").meta["restarts"] == [rec.time[4000]]


def test_an_error_during_the_run_leaves_no_file(tmp_path, small_blocks):
    def failing(recording, params, out):
        for done in ekf_module.blocks(recording, params, out):
            if done > 5000:
                raise ImutoolError("sample 5000 is bad")
            yield done

    rec, _ = simulate(n=20000, noise=0.002)
    run = fusion.start(rec, "ekf")
    run.algo = dataclasses.replace(run.algo, blocks=failing)
    with pytest.raises(ImutoolError, match="sample 5000 is bad"):
        formats.save_orientation(run.orientation, tmp_path / "failed.csv", ready=run.in_background())
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("mag", [True, False])
def test_vqf_block_by_block_is_one_vqf_run(monkeypatch, mag):
    """vqf's blocks feed one VQF object in pieces: the same as the vqf package's own updateBatch over the whole
    recording (NaN rows passed as zeros, as the wrapper does), 9D and 6D."""
    import numpy as np
    import vqf

    from imutool.fusion import vqf as vqf_module
    rec, _ = simulate(n=5000, noise=0.002)
    rec.acc[1200:1210] = np.nan
    if not mag:
        rec = dataclasses.replace(rec, mag=None, mag_time=None)
    monkeypatch.setattr(vqf_module, "BLOCK", 777)
    ori = fusion.fuse(rec, "vqf", frame="enu")
    acc = np.where(np.isnan(rec.acc), 0.0, rec.acc)
    dt = np.median(np.diff(rec.time))    # fuse()'s constant step for vqf
    direct = vqf.VQF(dt).updateBatch(rec.gyr, acc, rec.mag if mag else None)["quat9D" if mag else "quat6D"]
    assert np.array_equal(ori.quat, fusion.arrays.positive_w(direct))   # the same rotations, with w >= 0
    assert len(list(fusion.start(rec, "vqf"))) == -(-len(rec) // 777)


@pytest.mark.parametrize("name, params", [("madgwick", {}), ("madgwick", {"variant": "xio", "zeta": 0.01}),
                                          ("mahony", {"ki": 0.02}), ("madgwick", {"mag": False})])
def test_madgwick_and_mahony_block_by_block_equal_one_call(monkeypatch, name, params):
    """The kernels hand their unnormalised quaternion and bias/integral to the next call: block by block gives
    the rows of one call bit for bit (NaN rows, a late first sample, 9D and 6D)."""
    import numpy as np

    from imutool.fusion import arrays, registry
    rec, _ = simulate(n=5000, noise=0.002, bias=(0.01, -0.02, 0.005))
    rec.acc[:2] = np.nan         # starts at sample 2
    rec.acc[1200:1210] = np.nan
    rec.gyr[3000:3003] = np.nan
    params = dict(params)
    if not params.pop("mag", True):
        rec = dataclasses.replace(rec, mag=None, mag_time=None)
    algo = registry.get(name)
    values = algo.resolve(params)
    whole = algo.run(rec, values)
    monkeypatch.setattr(arrays, "BLOCK", 333)
    out = np.full((len(rec), 4), 7.0)
    counts = list(algo.blocks(rec, values, out))
    assert counts[0] == 3 and counts[-1] == len(rec) and len(counts) == 2 + (len(rec) - 3) // 333
    assert np.array_equal(out, whole, equal_nan=True)
