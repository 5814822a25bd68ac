"""Streaming (formats.stream, fusion.stream): `fuse` and `convert` of imutool's MCAP and CSV read block by block
must write the bytes the whole-file path writes (imutool.load, fusion.fuse, save / save_orientation: the
code that held the whole recording), at any block boundaries; what cannot be streamed exactly falls back to
the whole path with its warnings. The oracle of every test is that whole path on the same file."""

import filecmp
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

import imutool
from imutool import batch, formats
from imutool.formats import csv as csvfmt
from imutool.formats import stream as streamfmt
from imutool.formats.mcap import fast
from imutool.formats.stream import Fallback, open_stream
from imutool.fusion import fuse
from imutool.fusion.stream import StepCounts
from imutool.simulate import simulate

from conftest import run_imutool

ALGORITHMS = ["vqf", "mekf", "madgwick", "mahony"]


@pytest.fixture(scope="module")
def recording():
    """A simulated 200 Hz figure-8 with the simulator's sensor errors (60 s: several MCAP windows)."""
    return simulate("figure8", duration=60.0, rate=200.0, seed=3).recording


@pytest.fixture(scope="module")
def files(recording, tmp_path_factory):
    root = tmp_path_factory.mktemp("stream")
    paths = {"mcap": root / "rec.mcap", "csv": root / "rec.csv"}
    for path in paths.values():
        imutool.save(recording, path)
    return paths


def whole_fusion(source, dest, **options):
    """Today's whole-file path: the recording loaded, fused and written whole."""
    formats.save_orientation(fuse(imutool.load(source), **options), dest)


def streamed_fusion(source, dest, algorithm, calibration=None, mag=None, frame="ned", **params):
    """batch's streamed fusion; fails the test when it fell back to the whole path."""
    options = {"algorithm": algorithm, "frame": frame, "mag": mag, "restart_gap": None, "params": params}
    notes = batch._fuse_streamed(str(source), str(dest), options, calibration, None, lambda *a: None, False)
    assert notes is not None, "fell back to the whole-file path"
    return notes


def same_file(a, b) -> bool:
    return filecmp.cmp(a, b, shallow=False)


@pytest.mark.parametrize("kind", ["mcap", "csv"])
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_streamed_fusion_writes_the_whole_paths_bytes(files, kind, algorithm, tmp_path):
    streamed_fusion(files[kind], tmp_path / "s.csv", algorithm)
    whole_fusion(files[kind], tmp_path / "w.csv", algorithm=algorithm)
    assert same_file(tmp_path / "s.csv", tmp_path / "w.csv")


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_blocks_cut_at_odd_places(files, kind, tmp_path, monkeypatch):
    """One chunk per MCAP window, 3-chunk windows, CSV pieces of a prime number of bytes: the same bytes."""
    whole_fusion(files[kind], tmp_path / "w.csv", algorithm="mekf")
    whole_fusion(files[kind], tmp_path / "wv.csv", algorithm="vqf")
    for group_bytes, window, chunk in ((1, 1, 7919), (150_000, 3, 100_003)):
        monkeypatch.setattr(fast, "GROUP_BYTES", group_bytes)
        monkeypatch.setattr(streamfmt, "WINDOW_GROUPS", window)
        monkeypatch.setattr(csvfmt, "CHUNK", chunk)
        sizes = [len(block) for block in open_stream(files[kind])]
        assert len(sizes) > 3 and len(set(sizes)) > 1 and sum(sizes) == 12000
        streamed_fusion(files[kind], tmp_path / "s.csv", "mekf")
        assert same_file(tmp_path / "s.csv", tmp_path / "w.csv")
        streamed_fusion(files[kind], tmp_path / "s.csv", "vqf")
        assert same_file(tmp_path / "s.csv", tmp_path / "wv.csv")


@pytest.mark.parametrize("keep", [0, 200_000])
def test_a_csv_too_large_to_hold_is_read_again_for_the_fusion_to_the_same_bytes(files, tmp_path, monkeypatch, keep):
    """The survey holds a CSV's parsed blocks for the fusion up to KEEP_BYTES; beyond (none held, or the
    first few, then dropped) the file is parsed a second time: the same bytes as the whole path."""
    from imutool.fusion import stream as fusionstream

    monkeypatch.setattr(fusionstream, "KEEP_BYTES", keep)
    monkeypatch.setattr(csvfmt, "CHUNK", 100_003)
    parsed = []
    blocks = streamfmt.CsvStream.blocks

    def counted(self, *args, **kwargs):
        parsed.append(1)
        return blocks(self, *args, **kwargs)
    monkeypatch.setattr(streamfmt.CsvStream, "blocks", counted)
    for algorithm in ("mekf", "vqf"):
        whole_fusion(files["csv"], tmp_path / "w.csv", algorithm=algorithm)
        parsed.clear()
        streamed_fusion(files["csv"], tmp_path / "s.csv", algorithm)
        assert same_file(tmp_path / "s.csv", tmp_path / "w.csv")
        assert len(parsed) == 2, "parsed once: held although too large"
    monkeypatch.setattr(fusionstream, "KEEP_BYTES", 1 << 30)
    parsed.clear()
    streamed_fusion(files["csv"], tmp_path / "s.csv", "vqf")
    assert same_file(tmp_path / "s.csv", tmp_path / "w.csv") and len(parsed) == 1


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_blocks_hold_the_whole_reads_samples(files, kind, monkeypatch):
    monkeypatch.setattr(csvfmt, "CHUNK", 30011)
    monkeypatch.setattr(fast, "GROUP_BYTES", 50_000)
    whole = imutool.load(files[kind])
    blocks = list(open_stream(files[kind]))
    assert len(blocks) > 2
    for name in ("time", "acc", "gyr", "mag", "mag_time"):
        np.testing.assert_array_equal(np.concatenate([getattr(b, name) for b in blocks]), getattr(whole, name))


def test_options_calibration_frame_and_6d(files, tmp_path):
    cal = Path(__file__).parent.parent / "sample_data" / "figure8-calibration.yaml"   # all three sensors
    for kind in ("mcap", "csv"):
        for options in ({"calibration": str(cal)}, {"mag": False}, {"frame": "enu"}):
            for algorithm in ("mekf", "madgwick"):
                streamed_fusion(files[kind], tmp_path / "s.csv", algorithm, **options)
                whole_fusion(files[kind], tmp_path / "w.csv", algorithm=algorithm, **options)
                assert same_file(tmp_path / "s.csv", tmp_path / "w.csv"), (kind, options, algorithm)


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_cli_fuse_and_convert_write_the_whole_paths_bytes(files, kind, tmp_path):
    run_imutool("fuse", files[kind], "-a", "mekf", "-o", tmp_path / "s.csv", check=True)
    whole_fusion(files[kind], tmp_path / "w.csv", algorithm="mekf")
    assert same_file(tmp_path / "s.csv", tmp_path / "w.csv")
    run_imutool("convert", files[kind], tmp_path / "c.csv", check=True)
    imutool.save(imutool.load(files[kind]), tmp_path / "d.csv")
    assert same_file(tmp_path / "c.csv", tmp_path / "d.csv")


def test_convert_keeps_the_temperature_column(recording, tmp_path):
    rec = imutool.Recording(recording.time, recording.acc, recording.gyr, recording.mag, recording.mag_time,
                            20.0 + np.sin(recording.time), {})
    imutool.save(rec, tmp_path / "t.csv")
    stream = open_stream(tmp_path / "t.csv")
    assert stream.temperature
    csvfmt.write_blocks(stream, tmp_path / "s.csv", stream.has_mag, stream.temperature)
    imutool.save(imutool.load(tmp_path / "t.csv"), tmp_path / "w.csv")
    assert same_file(tmp_path / "s.csv", tmp_path / "w.csv")


def test_what_cannot_be_streamed_falls_back_to_the_same_output(recording, tmp_path):
    """Magnetometer rows at their own times, the offline smoother."""
    own = simulate("figure8", duration=20.0, rate=200.0, seed=4).recording
    mag_apart = imutool.Recording(own.time, own.acc, own.gyr, own.mag[::4], own.time[::4] + 0.001, None, {})
    cases = [(mag_apart, "mcap", {}), (mag_apart, "csv", {}), (own, "mcap", {"smooth": "true"})]
    for rec, kind, params in cases:
        path = tmp_path / f"in.{kind}"
        imutool.save(rec, path)
        (tmp_path / "s.csv").unlink(missing_ok=True)
        options = {"algorithm": "mekf", "frame": "ned", "mag": None, "restart_gap": None, "params": params}
        assert batch._fuse_streamed(str(path), str(tmp_path / "s.csv"), options, None, None, lambda *a: None,
                                    False) is None
        assert not (tmp_path / "s.csv").exists()
        run_imutool("fuse", path, "-a", "mekf", *[f"-p{k}={v}" for k, v in params.items()], "-o",
                    tmp_path / "s.csv", check=True)
        whole_fusion(path, tmp_path / "w.csv", algorithm="mekf", **params)
        assert same_file(tmp_path / "s.csv", tmp_path / "w.csv"), (kind, params)


def gapped(rate: float, cuts, seed: int = 8):
    """A simulated recording at ``rate`` Hz with the samples of each (start, stop) row range of ``cuts``
    removed (gaps), and NaN accelerometer rows after the second gap (a segment starts late)."""
    own = simulate("walk", duration=4000 / rate, rate=rate, seed=seed).recording
    keep = np.ones(len(own), bool)
    for a, b in cuts:
        keep[a:b] = False
    acc = own.acc[keep].copy()
    rows = np.flatnonzero(keep)
    late = np.flatnonzero(rows >= cuts[1][1])[:3]
    acc[late] = np.nan
    return imutool.Recording(own.time[keep], acc, own.gyr[keep], own.mag[keep], own.time[keep], None, {})


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_gaps_restart_each_segment_as_the_whole_fusion_does(kind, tmp_path, monkeypatch):
    """Gaps that restart the filter (one leaving a single-sample segment, two in a row), at 200 Hz and at
    10 Hz (where the default restart gap is 10 steps, so a 0.7 s gap does not restart), the default and
    a given restart gap, blocks cut at odd places: the same bytes and the same restart notes."""
    monkeypatch.setattr(fast, "GROUP_BYTES", 40_000)
    monkeypatch.setattr(csvfmt, "CHUNK", 20011)
    cases = [(gapped(200.0, [(500, 700), (1500, 1800), (1801, 1990), (2500, 2620)]), None),
             (gapped(200.0, [(500, 700), (1500, 1800)]), 0.3),
             (gapped(10.0, [(500, 507), (1500, 1530)]), None)]
    for rec, restart_gap in cases:
        path = tmp_path / f"gaps.{kind}"
        imutool.save(rec, path)
        for algorithm in ALGORITHMS:
            options = {"algorithm": algorithm, "frame": "ned", "mag": None, "restart_gap": restart_gap,
                       "params": {}}
            notes = batch._fuse_streamed(str(path), str(tmp_path / "s.csv"), options, None, None,
                                         lambda *a: None, False)
            assert notes is not None, "fell back"
            ori = fuse(imutool.load(path), algorithm=algorithm, restart_gap=restart_gap)
            formats.save_orientation(ori, tmp_path / "w.csv")
            assert same_file(tmp_path / "s.csv", tmp_path / "w.csv"), (algorithm, restart_gap)
            assert notes == batch._fusion_notes(ori.meta, None)
            assert ori.meta["restarts"] and any("re-initialised" in note for note in notes)


def whole_warnings(path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rec = imutool.load(path)
    return rec, [f"imutool: warning: {w.message}" for w in caught]


def cli_warnings(stderr: str) -> list:
    return [line for line in stderr.splitlines() if line.startswith("imutool: warning:")]


def damaged_files(files, tmp_path):
    """(name, path) of damaged copies of the MCAP: cut mid-chunk, a chunk's bytes flipped, a metadata byte
    changed (only the data section CRC says so)."""
    data = files["mcap"].read_bytes()
    out = []
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])
    out.append(cut)
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x55
    (tmp_path / "flipped.mcap").write_bytes(bytes(flipped))
    out.append(tmp_path / "flipped.mcap")
    meta = bytearray(data)
    at = data.index(b"imutool_version") if b"imutool_version" in data else data.index(b"source")
    meta[at] ^= 0x01
    (tmp_path / "meta.mcap").write_bytes(bytes(meta))
    out.append(tmp_path / "meta.mcap")
    return out


def test_damaged_mcap_gives_the_whole_reads_warnings_and_samples(files, tmp_path):
    for path in damaged_files(files, tmp_path):
        rec, said = whole_warnings(path)
        assert said, path.name        # each damage is one the whole read warns about
        result = run_imutool("fuse", path, "-a", "mekf", "-o", tmp_path / "s.csv")
        assert result.returncode == 0, result.stderr
        assert cli_warnings(result.stderr) == said
        formats.save_orientation(fuse(rec, algorithm="mekf"), tmp_path / "w.csv")
        assert same_file(tmp_path / "s.csv", tmp_path / "w.csv"), path.name
        result = run_imutool("convert", path, tmp_path / "c.csv")
        assert cli_warnings(result.stderr) == said
        imutool.save(rec, tmp_path / "d.csv")
        assert same_file(tmp_path / "c.csv", tmp_path / "d.csv"), path.name


def test_a_data_section_crc_mismatch_is_warned_by_the_stream_itself(files, tmp_path):
    path = damaged_files(files, tmp_path)[2]
    _, said = whole_warnings(path)
    assert any("the data section fails its CRC" in line for line in said)
    stream = open_stream(path)                  # not a fallback: the chunks are intact
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert sum(len(b) for b in stream) == 12000
    assert [f"imutool: warning: {w.message}" for w in caught] == said


def test_an_error_found_late_leaves_no_output(recording, tmp_path):
    """Gravity removed: the MCAP stream finds it while fusing (its survey saw only timestamps); the error is
    the whole path's, exit 1, and no half-written file is left."""
    rec = imutool.Recording(recording.time, recording.acc * 0.1, recording.gyr, recording.mag,
                            recording.mag_time, None, {})
    for kind in ("mcap", "csv"):
        path = tmp_path / f"g.{kind}"
        imutool.save(rec, path)
        result = run_imutool("fuse", path, "-a", "mekf", "-o", tmp_path / "out.csv")
        assert result.returncode == 1
        assert re.search(r"mean \|a\| = 1\.\d m/s²: linear acceleration with gravity removed\?", result.stderr)
        assert not (tmp_path / "out.csv").exists()


def test_stdin_and_foreign_formats_are_not_streamed(files, tmp_path):
    with pytest.raises(Fallback):
        open_stream("-")
    (tmp_path / "x.ulg").write_bytes(b"ULog\x01\x12\x35" + b"\0" * 64)
    with pytest.raises(Fallback):
        open_stream(tmp_path / "x.ulg")


def test_step_counts_median_is_numpys(recording):
    rng = np.random.default_rng(5)
    for steps in (np.diff(recording.time), rng.choice([0.004, 0.005, 0.0051], 10001), rng.random(777),
                  np.array([0.3]), np.array([0.2, 0.1])):
        counts = StepCounts()
        for piece in np.array_split(steps, 7):
            if len(piece):
                counts.add(piece)
        assert counts.median() == np.median(steps)


def test_fuse_to_stdout_is_the_files_bytes(files, tmp_path):
    """stdout cannot be taken back: the stream is surveyed whole first (a fallback comes before any byte)."""
    own = simulate("figure8", duration=5.0, rate=200.0, seed=6).recording
    apart = imutool.Recording(own.time, own.acc, own.gyr, own.mag[::3], own.time[::3] + 0.002, None, {})
    imutool.save(apart, tmp_path / "apart.mcap")
    for path in (files["mcap"], files["csv"], tmp_path / "apart.mcap"):
        shown = run_imutool("fuse", path, "-a", "mekf", check=True).stdout
        whole_fusion(path, tmp_path / "w.csv", algorithm="mekf")
        assert shown == (tmp_path / "w.csv").read_bytes(), path.name
    shown = run_imutool("convert", files["mcap"], "-", check=True).stdout
    imutool.save(imutool.load(files["mcap"]), tmp_path / "d.csv")
    assert shown == (tmp_path / "d.csv").read_bytes()


def summaries(path, monkeypatch):
    """(streamed summary at odd block boundaries, the whole recording's summary) as JSON text."""
    import json

    from imutool.summary import summarize, summarize_stream

    monkeypatch.setattr(csvfmt, "CHUNK", 9973)
    monkeypatch.setattr(fast, "GROUP_BYTES", 30_000)
    stream = open_stream(path)
    assert len(list(stream.blocks(paired=False))) > 2
    return json.dumps(summarize_stream(stream)), json.dumps(summarize(imutool.load(path)))


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_info_streamed_is_the_whole_summary(kind, tmp_path, monkeypatch):
    import json

    """Gaps (listed in a second pass), repeated stamps, magnetometer at its own rate with a gap of its own,
    NaN rows, a temperature column (CSV): the streamed summary is the whole one to the last bit."""
    own = simulate("walk", duration=40.0, rate=200.0, seed=7).recording
    keep = np.ones(len(own), bool)
    for start in (900, 3000, 3010, 5000):
        keep[start:start + 7] = False
    time = own.time[keep]
    time[100] = time[99]                                       # a repeated timestamp
    acc = own.acc[keep].copy()
    acc[200:205] = np.nan
    mag_rows = np.flatnonzero(keep)[::2]
    mag_rows = mag_rows[(own.time[mag_rows] < 12) | (own.time[mag_rows] > 14)]
    rec = imutool.Recording(time, acc, own.gyr[keep], own.mag[mag_rows], own.time[mag_rows] + 0.0013,
                            20 + time / 100 if kind == "csv" else None, {})
    path = tmp_path / f"gaps.{kind}"
    imutool.save(rec, path)
    streamed, whole = summaries(path, monkeypatch)
    assert streamed == whole
    gaps = json.loads(whole)
    assert gaps["gaps"]["count"] == 5 and gaps["repeated_times"] == 1     # 4 cut out, 1 after the repeat
    assert gaps["mag_gaps"]["count"] >= 1 and gaps["missing"]["acc"] == 5


def test_info_cli_reads_a_stream(files):
    """`imutool info --json` of the streamed files: the whole recording's summary (exact means and jitter
    checked against numpy within rounding: an independent computation)."""
    import json

    from imutool.summary import summarize

    for path in files.values():
        shown = json.loads(run_imutool("info", path, "--json", check=True).stdout)
        rec = imutool.load(path)
        assert shown == json.loads(json.dumps(summarize(rec)))
        assert shown["ranges"]["ax"]["mean"] == pytest.approx(np.mean(rec.acc[:, 0]), rel=1e-14)
        steps = np.diff(rec.time)
        assert shown["jitter"] == pytest.approx(steps.std(), rel=1e-6, abs=1e-18)


def test_exact_sum_and_std_are_the_correctly_rounded_ones():
    """Oracle: Python's exact rational arithmetic (fractions) on the same doubles, whatever the blocks."""
    import math
    from fractions import Fraction

    from imutool.exact import ExactSum

    rng = np.random.default_rng(9)
    values = np.concatenate([rng.normal(0, 1, 3000) * 10.0 ** rng.integers(-300, 300, 3000),
                             [5e-324, -2.5e-310, 1.0, -1.0, 1e308]])
    total = ExactSum()
    for piece in np.array_split(values, 11):
        total.add(piece)
    assert total.mean() == float(sum(map(Fraction, values.tolist())) / len(values))
    steps = rng.choice([0.004, 0.005, 0.0051], 5000) + rng.normal(0, 1e-7, 5000)
    counts = StepCounts()
    for piece in np.array_split(steps, 5):
        counts.add(piece)
    exact = [Fraction(v) for v in steps.tolist()]
    mean = sum(exact) / len(exact)
    assert counts.std(np.ones(len(counts.values), bool)) == math.sqrt(float(sum((v - mean) ** 2 for v in exact)
                                                                           / len(exact)))


def test_read_ahead_keeps_the_order_and_the_place_of_an_error_and_stops_with_its_consumer():
    import threading

    from imutool.fusion.stream import _ahead

    def items():
        yield from range(5)
        raise ValueError("after five")

    seen = []
    with pytest.raises(ValueError, match="after five"):
        for item in _ahead(items()):
            seen.append(item)
    assert seen == [0, 1, 2, 3, 4]
    produced = []

    def endless():
        while True:
            produced.append(len(produced))
            yield produced[-1]

    for item in _ahead(endless(), depth=2):
        if item == 3:
            break
    assert not any(t.name == "imutool-read-ahead" and t.is_alive() for t in threading.enumerate())
    assert len(produced) <= 3 + 2 + 2     # the consumer's items, the queue, one waiting to be put


@pytest.mark.parametrize("kind", ["mcap", "csv"])
def test_one_thread_writes_the_same_bytes_and_starts_no_thread(files, kind, tmp_path, monkeypatch):
    """parallel.limited(1) (a Dask task, a -j pool's process): no decoding, read-ahead or formatting thread
    is started, and the output is the whole path's, byte for byte."""
    import threading

    from imutool import parallel

    monkeypatch.setattr(fast, "GROUP_BYTES", 50_000)       # several windows, blocks and CSV jobs
    monkeypatch.setattr(csvfmt, "CHUNK", 100_003)
    started = []
    start = threading.Thread.start

    def counted(self):
        started.append(self.name)
        return start(self)
    monkeypatch.setattr(threading.Thread, "start", counted)
    for algorithm in ("vqf", "mekf"):
        whole_fusion(files[kind], tmp_path / "w.csv", algorithm=algorithm)
        started.clear()
        with parallel.limited(1):
            streamed_fusion(files[kind], tmp_path / "s.csv", algorithm)
        assert started == [] and same_file(tmp_path / "s.csv", tmp_path / "w.csv")
        streamed_fusion(files[kind], tmp_path / "s.csv", algorithm)
        assert started, "the unlimited run starts its helper threads"


def test_csv_chunks_parsed_in_threads_keep_the_rows_errors_and_warnings_in_file_order(files, tmp_path, monkeypatch):
    """Chunks parsed a few ahead in threads (the C parser without the GIL): the same samples as one thread,
    the first bad line named (not a later one parsed first), and a cut-off last line warned only when the
    file got that far. The oracle: the file read in one thread, and the line numbers written."""
    from imutool import parallel

    monkeypatch.setattr(csvfmt, "CHUNK", 30011)
    monkeypatch.setattr(csvfmt, "PARSE_THREADS", 4)
    with parallel.limited(1):
        alone = imutool.load(files["csv"])
    threaded = imutool.load(files["csv"])
    for name in ("time", "acc", "gyr", "mag"):
        np.testing.assert_array_equal(getattr(threaded, name), getattr(alone, name))
    lines = files["csv"].read_bytes().split(b"\n")
    for bad in (5000, 9000):      # two bad lines in later chunks, and the last line cut off
        lines[bad] = lines[bad].replace(b",", b",x", 1)
    broken = tmp_path / "broken.csv"
    broken.write_bytes(b"\n".join(lines[:-2]) + b"\n" + lines[-2][:20])
    with warnings.catch_warnings(record=True) as caught, pytest.raises(imutool.ImutoolError, match="line 5001:"):
        warnings.simplefilter("always")
        imutool.load(broken)
    assert not [w for w in caught if issubclass(w.category, csvfmt.TruncatedLineWarning)]
    original = files["csv"].read_bytes().split(b"\n")
    broken.write_bytes(b"\n".join(original[:-2]) + b"\n" + original[-2][:20])
    with pytest.warns(csvfmt.TruncatedLineWarning, match=f"line {len(lines) - 1}: dropped an incomplete last line"):
        assert len(imutool.load(broken).time) == len(alone.time) - 1
