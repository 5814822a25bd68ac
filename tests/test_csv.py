"""CSV reader/writer: hand-written files with known values, foreign files with units, errors, round trips."""

import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.formats import ReadOptions, _csvformat
from imutool.formats import csv as csvformat
from imutool.orientation import Orientation
from imutool.recording import Recording

G = 9.80665


def write_text(tmp_path, text, name="run.csv", mode="w"):
    path = tmp_path / name
    if mode == "wb":
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def read(path, **options):
    return csvformat.read(str(path), ReadOptions(**options))


NATIVE = """time,ax,ay,az,gx,gy,gz,mx,my,mz
0.00,0.1,-0.2,9.81,0.01,0.02,-0.03,20.5,-3.25,40
0.01,0.2,-0.1,9.80,0.02,0.01,-0.02,,,
0.015,,,,,,,21.5,-3.5,41
0.02,0.3,0.0,9.79,0.03,0.00,-0.01,,,
"""


def test_native_file_with_mag_on_imu_rows_and_mag_only_rows(tmp_path):
    rec = read(write_text(tmp_path, NATIVE))
    assert rec.time.tolist() == [0.0, 0.01, 0.02]
    assert rec.acc.tolist() == [[0.1, -0.2, 9.81], [0.2, -0.1, 9.80], [0.3, 0.0, 9.79]]
    assert rec.gyr.tolist() == [[0.01, 0.02, -0.03], [0.02, 0.01, -0.02], [0.03, 0.0, -0.01]]
    assert rec.mag_time.tolist() == [0.0, 0.015]
    assert rec.mag.tolist() == [[20.5, -3.25, 40.0], [21.5, -3.5, 41.0]]
    assert rec.temperature is None
    assert rec.meta["raw_units"] == {"time": "s", "acc": "m/s^2", "gyr": "rad/s", "mag": "uT"}


def test_file_without_mag_and_with_temperature_nan_and_comments(tmp_path):
    text = ("# exported by a test\n\ntime,ax,ay,az,gx,gy,gz,temperature\r\n"
            "1,1,2,3,4,5,6,25.5\r\n\r\n# a comment row\n2,nan,2,3,,5,6,26\r\n")
    rec = read(write_text(tmp_path, text))
    assert rec.mag is None
    assert rec.time.tolist() == [1.0, 2.0]
    assert rec.temperature.tolist() == [25.5, 26.0]
    assert math.isnan(rec.acc[1, 0]) and math.isnan(rec.gyr[1, 0])
    assert rec.acc[1, 1:].tolist() == [2.0, 3.0]


def test_foreign_semicolon_file_with_units(tmp_path):
    text = ('"t_ms";"AccX";"AccY";"AccZ";"GyrX";"GyrY";"GyrZ";"MagX";"MagY";"MagZ";"status"\n'
            "1000;0;0;1;180;-90;0;0.5;-0.25;0.4;ok\n"
            "1009;0.5;-1;2;360;0;45;;;;still ok\n")
    rec = read(write_text(tmp_path, text, "log.txt"),
               columns={"time": "t_ms", "ax": "AccX", "ay": "AccY", "az": "AccZ", "gx": "GyrX", "gy": "GyrY",
                        "gz": "GyrZ", "mx": "MagX", "my": "MagY", "mz": "MagZ"},
               time_unit="ms", acc_unit="g", gyr_unit="deg/s", mag_unit="gauss")
    assert rec.time.tolist() == [1.0, 1.009]   # divided by 1000: the nearest doubles (1009 * 0.001 is not)
    np.testing.assert_allclose(rec.acc, [[0, 0, G], [0.5 * G, -G, 2 * G]], rtol=1e-15)
    np.testing.assert_allclose(rec.gyr, [[math.pi, -math.pi / 2, 0], [2 * math.pi, 0, math.pi / 4]], rtol=1e-15)
    np.testing.assert_allclose(rec.mag, [[50.0, -25.0, 40.0]], rtol=1e-15)
    np.testing.assert_allclose(rec.mag_time, [1.0])
    assert rec.meta["raw_units"] == {"time": "ms", "acc": "g", "gyr": "deg/s", "mag": "gauss"}
    assert rec.meta["csv"] == {"delimiter": ";", "header": ["t_ms", "AccX", "AccY", "AccZ", "GyrX", "GyrY", "GyrZ",
                                                        "MagX", "MagY", "MagZ", "status"],
                               "columns": {"time": "t_ms", "ax": "AccX", "ay": "AccY", "az": "AccZ", "gx": "GyrX",
                                           "gy": "GyrY", "gz": "GyrZ", "mx": "MagX", "my": "MagY", "mz": "MagZ"}}


def test_decimal_comma_with_semicolons(tmp_path):
    text = "time;ax;ay;az;gx;gy;gz\n0,5;-1,25;0;9,81;1e-3;0,000001;2,5E-2\n"
    rec = read(write_text(tmp_path, text))
    assert rec.time.tolist() == [0.5]
    assert rec.acc.tolist() == [[-1.25, 0.0, 9.81]] and rec.gyr.tolist() == [[1e-3, 1e-6, 2.5e-2]]


def test_header_errors_show_garbage_safely(tmp_path):
    path = write_text(tmp_path, bytes(range(1, 9)) + b"," + b"x" * 100 + b"," * 30 + b"\n", mode="wb")
    with pytest.raises(ImutoolError) as info:
        read(path)
    assert str(info.value).isprintable() and "…" in str(info.value) and len(str(info.value)) < 400


def test_a_header_name_mapped_twice_is_an_error(tmp_path):
    path = write_text(tmp_path, "t,X,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n")
    with pytest.raises(ImutoolError, match="'X' is mapped to both ax and mx"):
        read(path, columns={"time": "t", "ax": "X", "mx": "X"})


@pytest.mark.parametrize("separator", ["\t", " ", "  \t "])
def test_tab_and_blank_separated_files(tmp_path, separator):
    rows = ["time ax ay az gx gy gz", " 0 1 2 3 4 5 6 ", "0.5 -1 -2 -3 -4 -5 -6"]
    rec = read(write_text(tmp_path, "\n".join(r.strip().replace(" ", separator) for r in rows)))
    assert rec.acc.tolist() == [[1, 2, 3], [-1, -2, -3]]
    assert rec.time.tolist() == [0.0, 0.5]


def test_quoted_fields_may_hold_the_delimiter(tmp_path):
    text = ('time,note,ax,ay,az,gx,gy,gz\n'
            '0,"still, on the ""table""",1,2,3,4,5,6\n'
            '1, "moved" ,"7",8,9,10,11,12\n')
    rec = read(write_text(tmp_path, text))
    assert rec.acc.tolist() == [[1, 2, 3], [7, 8, 9]] and rec.gyr[1].tolist() == [10, 11, 12]


def test_utf8_bom_and_upper_case_header(tmp_path):
    path = write_text(tmp_path, "\ufeffTime,AX,AY,AZ,GX,GY,GZ\n0,1,2,3,4,5,6\n".encode(), mode="wb")
    assert read(path).acc.tolist() == [[1, 2, 3]]


@pytest.mark.parametrize("token, value", [
    ("1e-320", 1e-320), ("-0", 0.0), ("+5", 5.0), (".5", 0.5), ("5.", 5.0), ("1E5", 1e5),
    ("123456789012345678901234567890", 1.2345678901234568e29), ("0.1000000000000000055511151231257827", 0.1),
    ("2.2250738585072014e-308", 2.2250738585072014e-308), ("1.7976931348623157e308", 1.7976931348623157e308),
    ("0.30000000000000004", 0.30000000000000004), ("9007199254740993", 9007199254740992.0),
])
def test_number_parser_agrees_with_python(token, value):
    out, lines = np.empty((1, 1)), np.empty(1, dtype=np.int64)
    assert _csvformat.parse(f"{token}\n".encode(), out, lines, [0], 1, ord(","), False) == (1, 0, None)
    assert out[0, 0] == value == float(token)


@pytest.mark.parametrize("token", ["abc", "1.2.3", "1e", "0x10", "--1", "1,5e3x", "e5", "."])
def test_number_parser_rejects_garbage(token):
    out, lines = np.empty((1, 1)), np.empty(1, dtype=np.int64)
    rows, skipped, bad = _csvformat.parse(f"{token}\n".encode(), out, lines, [0], 1, ord(";"), False)
    assert rows == 0 and bad[3] == 0


def test_formatter_reads_back_exactly_with_python_float():
    rng = np.random.default_rng(7)
    values = rng.normal(size=(20000, 6)) * 10.0 ** rng.uniform(-14, 24, size=(20000, 6))
    values[:8, 0] = [0.1, 0.07, 1e-7, 1e300, 5e-324, -0.0, 123.456, 2.0 ** 60]
    text = _csvformat.format_rows(values, 6, [-1] * 6).decode()
    back = np.array([[float(v) for v in line.split(",")] for line in text.splitlines()])
    assert np.array_equal(back, values)
    assert text.split(",")[0] == "0.1" and text.splitlines()[1].startswith("0.07,")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=8))
def test_any_double_survives_format_then_parse(values):
    table = np.array(values)[None, :]
    text = _csvformat.format_rows(table, len(values), [-1] * len(values))
    assert [float(v) for v in text.decode().strip().split(",")] == values
    out, lines = np.empty((1, len(values))), np.empty(1, dtype=np.int64)
    assert _csvformat.parse(text, out, lines, range(len(values)), len(values), ord(","), False)[0] == 1
    assert out[0].tolist() == values


@pytest.mark.parametrize("style", [repr, "{:.15g}".format, "{:.17e}".format, "{:.9f}".format])
def test_parser_reads_other_tools_numbers_like_python_float(style):
    rng = np.random.default_rng(8)
    values = rng.normal(size=(20000, 5)) * 10.0 ** rng.uniform(-12, 22, size=(20000, 5))
    text = "".join(",".join(style(float(v)) for v in row) + "\n" for row in values)
    expected = np.array([[float(v) for v in line.split(",")] for line in text.splitlines()])
    out, lines = np.empty((20000, 5)), np.empty(20000, dtype=np.int64)
    assert _csvformat.parse(text.encode(), out, lines, range(5), 5, ord(","), False) == (20000, 0, None)
    assert np.array_equal(out, expected)


def test_bad_number_names_file_line_and_column(tmp_path):
    path = write_text(tmp_path, "time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.1,1,2,3,abc,5,6\n")
    with pytest.raises(ImutoolError, match=r"^.*run\.csv line 3: column 'gx': 'abc' is not a number$"):
        read(path)


def test_bad_row_in_a_later_chunk_has_the_right_line_number(tmp_path, monkeypatch):
    monkeypatch.setattr(csvformat, "CHUNK", 64)
    body = "".join(f"{i * 0.01:.2f},1,2,3,4,5,6\n" for i in range(100))
    path = write_text(tmp_path, "time,ax,ay,az,gx,gy,gz\n" + body + "1.00,1,2,3,4,5,x7\n")
    with pytest.raises(ImutoolError, match=r"line 102: column 'gz': 'x7' is not a number"):
        read(path)
    path = write_text(tmp_path, "time,ax,ay,az,gx,gy,gz\n" + body)
    rec = read(path)
    assert len(rec) == 100 and rec.time[-1] == 0.99


def test_incomplete_last_line_of_a_killed_writer_is_dropped_with_a_warning(tmp_path):
    text = "time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.01,1,2,3,4,5,6\n0.02,1,2,3,4"
    with pytest.warns(csvformat.TruncatedLineWarning, match="line 4: dropped an incomplete last line"):
        rec = read(write_text(tmp_path, text))
    assert rec.time.tolist() == [0.0, 0.01]
    # a complete last row without newline is kept; an incomplete row that is not last is an error
    assert read(write_text(tmp_path, text + ",5,6")).time.tolist() == [0.0, 0.01, 0.02]
    with pytest.raises(ImutoolError, match="line 4: row has 5 field"):
        read(write_text(tmp_path, text + "\n"))


def test_stdin_is_read_in_chunks_into_arrays_not_python_objects(monkeypatch):
    """Peak memory stays near twice the parsed arrays (chunks + final join): no per-row Python objects,
    no whole-text copy. 200 k rows as Python lists of floats alone would take > 55 MB."""
    import io
    import sys
    import tracemalloc

    monkeypatch.setattr(csvformat, "CHUNK", 1 << 16)
    rows = 200_000
    body = "".join(f"{i / 1000!r},0.25,-0.5,9.75,0.001,0.002,0.003\n" for i in range(rows))
    reads = []

    class Stdin(io.BytesIO):
        def read(self, size=-1):
            reads.append(size)
            return super().read(size)

    monkeypatch.setattr(sys, "stdin", type("FakeStdin", (), {"buffer": Stdin(("time,ax,ay,az,gx,gy,gz\n" + body)
                                                                              .encode())})())
    tracemalloc.start()
    try:
        rec = csvformat.read("-")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    parsed = rec.time.nbytes + rec.acc.nbytes + rec.gyr.nbytes
    assert len(rec) == rows and rec.time[-1] == (rows - 1) / 1000
    assert max(reads) == 1 << 16 and len(reads) > 100
    assert peak < 2.5 * parsed, (peak, parsed)


def test_skip_bad_rows_counts_and_warns(tmp_path):
    text = ("time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.1,1,2,3,abc,5,6\n0.2,1,2,3\n,1,2,3,4,5,6\n"
            "0.3,7,8,9,10,11,12\n")
    with pytest.warns(csvformat.SkippedRowsWarning, match="skipped 3 bad row"):
        rec = read(write_text(tmp_path, text), skip_bad_rows=True)
    assert rec.time.tolist() == [0.0, 0.3]
    assert rec.acc[1].tolist() == [7, 8, 9]
    assert rec.meta["skipped_rows"] == 3


@pytest.mark.parametrize("text, message", [
    ("", "empty file"),
    ("\n\n", "no header row"),
    ("0,1,2,3,4,5,6\n", "line 1: no header row"),
    ("time,ax,ay,az,gx,gy,gz\n", "no data rows"),
    ("time,ax,ay,gx,gy,gz\n0,1,2,3,4,5\n", "header lacks column(s) az (found: time, ax, ay, gx, gy, gz)"),
    ("t,a,b\n0,1,2\n", "header lacks column(s) time, ax, ay, az, gx, gy, gz (found: t, a, b); map them"),
    ("time,ax,ay,az,gx,gy,gz,mx,my\n", "header lacks column(s) mz"),
    ("time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5\n", "line 2: row has 6 field(s), the header has 7"),
    ("time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6,7\n", "line 2: row has more fields than the header"),
    ("time,ax,ay,az,gx,gy,gz\n,1,2,3,4,5,6\n", "line 2: column 'time' is empty"),
    ("time,ax,ay,az,gx,gy,gz\n1,,,,,,\n", "line 2: row has a time but no values"),
    ("time,ax,ay,az,gx,gy,gz,mx,my,mz\n1,1,2,3,4,5,6,1,,3\n", "line 2: magnetometer columns"),
    ("time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.2,1,2,3,4,5,6\n0.1,1,2,3,4,5,6\n",
     "line 4: time goes backwards (0.2 -> 0.1, line 3)"),
    ("time,ax,ay,az,gx,gy,gz,mx,my,mz\n0,1,2,3,4,5,6,nan,2,3\n0.2,,,,,,,1,2,3\nnan,,,,,,,1,2,3\n",
     "line 4: magnetometer time is not finite"),
    ("time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,inf\n", "infinite value"),
])
def test_garbage_gives_one_clear_error(tmp_path, text, message):
    with pytest.raises(ImutoolError, match=re.escape(message)) as info:
        read(write_text(tmp_path, text))
    assert "\n" not in str(info.value) and "run.csv" in str(info.value)


def test_a_sensor_the_file_lacks_is_mapped_to_dash_and_reads_as_nan(tmp_path):
    path = write_text(tmp_path, "t,x,y,z\n0,0,0,1\n0.5,0,1,0\n")
    rec = read(path, columns={"time": "t", "ax": "x", "ay": "y", "az": "z", "gx": "-", "gy": "-", "gz": "-"},
               acc_unit="g")
    assert rec.acc.tolist() == [[0, 0, G], [0, G, 0]]
    assert np.isnan(rec.gyr).all() and rec.gyr.shape == (2, 3)


def test_an_orientation_csv_is_not_a_recording(tmp_path):
    ori = Orientation([0.0], [[1.0, 0, 0, 0]])
    csvformat.write_orientation(ori, tmp_path / "o.csv")
    with pytest.raises(ImutoolError, match="this is an orientation CSV, not a recording$"):
        read(tmp_path / "o.csv")


def test_column_map_errors_name_the_problem(tmp_path):
    path = write_text(tmp_path, "t,AccX,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n")
    expected = "lacks column(s) ax, AccY (for ay) (found: t, AccX, ay, az, gx, gy, gz)"
    with pytest.raises(ImutoolError, match=re.escape(expected)):
        read(path, columns={"time": "t", "ay": "AccY"})
    with pytest.raises(ImutoolError, match="unknown name.*bogus"):
        read(path, columns={"bogus": "t"})
    assert read(path, columns={"time": "t", "ax": "AccX"}).acc.tolist() == [[1, 2, 3]]


def random_recording(n=3000, seed=3, temperature=True):
    rng = np.random.default_rng(seed)
    time = np.cumsum(rng.uniform(0.001, 0.01, n)) + 1.7e9 * (seed % 2)
    mag_time = np.sort(np.concatenate([time[::4], rng.uniform(time[0], time[-1], n // 10)]))
    acc = rng.normal(0, 9.81, (n, 3))
    gyr = rng.normal(0, 1, (n, 3)) * 10.0 ** rng.uniform(-8, 1, (n, 3))
    acc[5] = np.nan          # a sample whose accelerometer is missing
    acc[6], gyr[6] = np.nan, np.nan   # a sample with no IMU values at all
    return Recording(time, acc, gyr, rng.normal(0, 40, (len(mag_time), 3)), mag_time,
                     rng.normal(25, 3, n) if temperature else None, {"device": "test"})


@pytest.mark.parametrize("seed", [3, 4])
def test_write_read_round_trip_is_exact(tmp_path, seed):
    rec = random_recording(seed=seed)
    csvformat.write(rec, tmp_path / "out.csv")
    back = read(tmp_path / "out.csv")
    for name in ("time", "acc", "gyr", "mag_time", "mag", "temperature"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)


def test_writer_puts_mag_on_the_imu_row_of_the_same_time(tmp_path):
    rec = Recording([0.0, 0.5, 1.0], [[1, 2, 3]] * 3, [[0.5, 0.25, 0.125]] * 3,
                    [[10, 20, 30], [11, 21, 31], [12, 22, 32], [13, 23, 33]], [0.5, 0.75, 1.0, 1.0])
    csvformat.write(rec, tmp_path / "m.csv")
    assert (tmp_path / "m.csv").read_text() == (
        "time,ax,ay,az,gx,gy,gz,mx,my,mz\n"
        "0,1,2,3,0.5,0.25,0.125,,,\n"
        "0.5,1,2,3,0.5,0.25,0.125,10,20,30\n"
        "0.75,,,,,,,11,21,31\n"
        "1,1,2,3,0.5,0.25,0.125,12,22,32\n"
        "1,,,,,,,13,23,33\n")


def test_failed_write_leaves_no_file(tmp_path, monkeypatch):
    def explode(*args):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(_csvformat, "format_rows", explode)
    (tmp_path / "keep.csv").write_text("old content")
    with pytest.raises(ImutoolError, match=r"keep.csv: cannot write \(No space left on device\)"):
        csvformat.write(random_recording(200), tmp_path / "keep.csv")
    assert (tmp_path / "keep.csv").read_text() == "old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.csv"]


def test_streaming_writer_is_readable_before_close_and_merges_mag(tmp_path):
    path = tmp_path / "live.csv"
    writer = csvformat.RecordingWriter(str(path), meta={"port": "/dev/ttyUSB0"})
    writer.add_imu([0.0, 0.01], [[0, 0, 9.8]] * 2, [[0.1, 0.2, 0.3]] * 2, mag=[[1, 2, 3], [np.nan] * 3])
    writer.add_mag([0.015], [[4, 5, 6]])
    writer.add_imu([0.02], [[0, 0, 9.7]], [[0.0, 0.0, 0.0]])
    # the recorder is killed here: no close(); all but the last batch (held for its mag) is in the file
    rec = read(path)
    assert rec.time.tolist() == [0.0, 0.01]
    assert rec.mag_time.tolist() == [0.0, 0.015]
    assert rec.mag.tolist() == [[1, 2, 3], [4, 5, 6]]
    writer.close()
    writer.close()
    assert read(path).time.tolist() == [0.0, 0.01, 0.02]
    assert (writer.samples, writer.mag_samples) == (3, 2)


def test_streaming_writer_orders_a_batch_with_its_mag_only_samples(tmp_path):
    path = tmp_path / "live.csv"
    with csvformat.RecordingWriter(str(path)) as writer:   # the recorder's pattern: IMU batch, then mag
        writer.add_imu([0.0, 0.01, 0.02], [[0, 0, 9.8]] * 3, [[0, 0, 0]] * 3, mag=[[np.nan] * 3, [1, 1, 1],
                                                                                    [np.nan] * 3])
        writer.add_mag([0.005, 0.02], [[2, 2, 2], [3, 3, 3]])
        writer.add_imu([0.03], [[0, 0, 9.8]], [[0, 0, 0]])
    assert [line.split(",")[0] for line in path.read_text().splitlines()[1:]] == [
        "0", "0.005", "0.01", "0.02", "0.02", "0.03"]
    rec = read(path)
    assert rec.mag_time.tolist() == [0.005, 0.01, 0.02] and rec.mag[:, 0].tolist() == [2, 1, 3]


def test_reader_sorts_magnetometer_rows_written_late(tmp_path):
    text = ("time,ax,ay,az,gx,gy,gz,mx,my,mz\n0,1,2,3,4,5,6,,,\n0.01,1,2,3,4,5,6,7,7,7\n"
            "0.02,1,2,3,4,5,6,,,\n0.005,,,,,,,5,5,5\n0.015,,,,,,,8,8,8\n")
    rec = read(write_text(tmp_path, text))
    assert rec.time.tolist() == [0.0, 0.01, 0.02]
    assert rec.mag_time.tolist() == [0.005, 0.01, 0.015] and rec.mag[:, 0].tolist() == [5, 7, 8]


def test_orientation_round_trip_and_angles_match_scipy(tmp_path):
    rng = np.random.default_rng(11)
    quat = rng.normal(size=(500, 4))
    quat[:3] = rotations.from_euler_deg([0, 30, -20], [90, -90, 89.995], [-90, 10, 45])  # gimbal lock
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    ori = Orientation(np.arange(500) * 0.01, quat, frame="enu")
    csvformat.write_orientation(ori, tmp_path / "o.csv")
    lines = (tmp_path / "o.csv").read_text().splitlines()
    assert lines[0] == "time,qw,qx,qy,qz,roll,pitch,yaw"
    table = np.loadtxt(tmp_path / "o.csv", delimiter=",", skiprows=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # scipy warns about gimbal lock
        expected = rotations.euler_deg(quat)
    np.testing.assert_allclose(table[:, 5:], expected, atol=1e-5)
    back = csvformat.read_orientation(str(tmp_path / "o.csv"))
    np.testing.assert_array_equal(back.time, ori.time)
    np.testing.assert_allclose(back.quat, quat, atol=5e-10, rtol=0)


def test_orientation_without_frame_line_is_ned_and_euler_optional(tmp_path):
    path = write_text(tmp_path, "time,qw,qx,qy,qz\n0,1,0,0,0\n1,0.5,0.5,0.5,0.5\n")
    back = csvformat.read_orientation(str(path))
    assert back.frame == "ned" and back.quat.tolist() == [[1, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]]
    with pytest.raises(ImutoolError, match="lacks column"):
        csvformat.read_orientation(str(write_text(tmp_path, "time,w,x,y,z\n0,1,0,0,0\n")))
    with pytest.raises(ImutoolError, match="line 3: column 'qy' is empty"):
        csvformat.read_orientation(str(write_text(tmp_path, "time,qw,qx,qy,qz\n0,1,0,0,0\n1,1,0,,0\n")))
    with pytest.raises(ImutoolError, match="unknown earth frame 'xyz'"):
        csvformat.read_orientation(str(write_text(tmp_path, "# frame: xyz\ntime,qw,qx,qy,qz\n0,1,0,0,0\n")))


# --------------------------------------------------------------------------- limits (issue 10)

MEMORY_PROBE = """
import resource, sys
from imutool.errors import ImutoolError
from imutool.formats import csv as csvformat
csvformat.read(sys.argv[2])                       # a small file first: imports, arrays, the usual peak
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    csvformat.read(sys.argv[1])
    print("read", end=" ")
except ImutoolError as exc:
    print(exc, end=" | ")
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
"""


@pytest.mark.parametrize("where", ["header", "data"])
def test_one_long_line_is_refused_within_bounded_memory(tmp_path, where):
    import subprocess
    import sys
    small = write_text(tmp_path, NATIVE, name="small.csv")
    path = tmp_path / "long.csv"
    with open(path, "wb") as out:   # 64 MiB in one line (it cost ~640 MB before the error)
        out.write(b"time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n" if where == "data" else b"time,")
        for _ in range(64):
            out.write(b"1," * (1 << 19))
        out.write(b"\n")
    proc = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(path), str(small)], capture_output=True,
                          text=True, timeout=120)
    message, _, grown_mb = proc.stdout.rpartition(" ")
    assert f"line {3 if where == 'data' else 1}: line longer than 64 KiB" in message, proc.stdout + proc.stderr
    assert int(grown_mb) <= 40   # a few 4 MiB chunks, not the line (64 MB)


def test_line_length_limit_holds_inside_a_chunk_and_names_the_line(tmp_path):
    text = "time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.1," + "1" * 70000 + ",2,3,4,5,6\n"
    with pytest.raises(ImutoolError, match="run.csv line 3: line longer than 64 KiB"):
        read(write_text(tmp_path, text))
    with pytest.raises(ImutoolError, match="line 3: line longer than 64 KiB"):   # never skipped
        read(write_text(tmp_path, text), skip_bad_rows=True)


def test_a_bare_carriage_return_in_the_header_is_one_line_error(tmp_path):
    for text in (b"time,ax,ay\raz,gx,gy,gz\n0,1,2,3,4,5,6\n", b"time,ax,ay,az,gx,gy,gz\r0,1,2,3,4,5,6\r"):
        with pytest.raises(ImutoolError, match=r"line 1: the header contains a carriage return .*tr '\\r' '\\n'"):
            read(write_text(tmp_path, text, mode="wb"))


@pytest.mark.parametrize("token", ["1" + "0" * 199, "0." + "1" * 200, "-" + "9" * 300 + "e-300",
                                   "0." + "0" * 400 + "1e401"])
def test_long_numbers_are_read_like_python_float(tmp_path, token):
    # in the time column: 1e199 is beyond any accelerometer's range (Recording's value bounds)
    rec = read(write_text(tmp_path, f"time,ax,ay,az,gx,gy,gz\n{token},1,2,3,4,5,6\n"))
    assert rec.time[0] == float(token)


def test_overflow_to_infinity_names_row_and_column(tmp_path):
    text = "time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.1,1,2,3,4," + "9" * 400 + ",6\n"
    with pytest.raises(ImutoolError, match=r"run.csv line 3: column 'gy': infinite value '9{20}"):
        read(write_text(tmp_path, text))


@pytest.mark.parametrize("text, options, message", [
    ("# only a comment\n", {}, "no header row"),
    ("# a comment\n#another\n", {"no_header": True, "columns": {"mx": "1"}}, "no data rows"),
    ("Fs,50\n", {"no_header": True, "columns": {"mx": "1"}}, "no data rows"),
])
def test_files_with_comments_or_preamble_only(tmp_path, text, options, message):
    with pytest.raises(ImutoolError, match=message):
        read(write_text(tmp_path, text), **options)
