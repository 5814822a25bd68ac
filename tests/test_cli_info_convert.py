"""`imutool info` and `imutool convert` run as real subprocesses: summaries, pipes, garbage in."""

import json

import numpy as np
import pytest

from conftest import run_imutool
from imutool.formats import csv as csvformat
from imutool.recording import Recording
from imutool.summary import summarize, timing


def regular_csv(n=1000, rate=100.0, gap_at=None, gap_samples=0, mag_every=4):
    """Hand-built CSV text: IMU at ``rate`` with one gap of ``gap_samples`` missing samples, mag every k-th row."""
    index = np.arange(n + gap_samples)
    if gap_at is not None:
        index = np.concatenate([index[:gap_at], index[gap_at + gap_samples:]])
    lines = ["time,ax,ay,az,gx,gy,gz,mx,my,mz"]
    for row, i in enumerate(index[:n]):
        mag = f"{20 + row % 7},{-5 - row % 3},{40}" if row % mag_every == 0 else ",,"
        lines.append(f"{float(i) / rate!r},{row % 5 - 2},0.5,9.81,0.01,-0.02,{0.001 * (row % 11)},{mag}")
    return "\n".join(lines) + "\n"


def test_summary_timing_on_known_steps():
    time = np.array([0.0, 0.01, 0.02, 0.03, 0.06, 0.07, 0.07, 0.08])
    result = timing(time)
    assert result["samples"] == 8 and result["duration"] == pytest.approx(0.08)
    assert result["rate"] == pytest.approx(100.0)
    assert result["repeated_times"] == 1
    assert result["gaps"]["count"] == 1
    assert result["gaps"]["longest"] == pytest.approx(0.03)
    assert result["gaps"]["longest_at"] == pytest.approx(0.03)
    assert result["gaps"]["missing_samples"] == 2


def test_summary_ranges_channels_and_mag():
    rec = Recording([0, 1, 2, 3], [[1, -2, 3], [4, 5, 6], [np.nan] * 3, [0, 0, 0]], np.zeros((4, 3)),
                    [[10, 20, 30], [-10, 0, 30]], [0.0, 2.0])
    summary = summarize(rec)
    assert summary["channels"] == ["acc", "gyr", "mag"]
    assert summary["missing"] == {"acc": 1, "gyr": 0, "mag": 0}
    assert summary["ranges"]["ax"] == {"min": 0.0, "max": 4.0, "mean": pytest.approx(5 / 3)}
    assert summary["ranges"]["my"] == {"min": 0.0, "max": 20.0, "mean": 10.0}
    assert (summary["mag_samples"], summary["mag_rate"]) == (2, 0.5)
    json.dumps(summary)


def test_info_json_on_a_hand_made_file(tmp_path):
    path = tmp_path / "run.csv"
    path.write_text(regular_csv(n=1000, rate=100.0, gap_at=500, gap_samples=25))
    proc = run_imutool("info", path, "--json", check=True)
    info = json.loads(proc.stdout)
    assert info["samples"] == 1000 and info["mag_samples"] == 250
    assert info["duration"] == pytest.approx(10.24)
    assert info["rate"] == pytest.approx(100.0)
    assert info["mag_rate"] == pytest.approx(25.0)
    assert info["gaps"]["count"] == 1 and info["gaps"]["missing_samples"] == 25
    assert info["gaps"]["longest_at"] == pytest.approx(4.99)
    assert info["ranges"]["ax"]["min"] == -2 and info["ranges"]["ax"]["max"] == 2
    assert info["channels"] == ["acc", "gyr", "mag"]
    assert proc.stderr == ""


def test_info_text_from_stdin():
    proc = run_imutool("info", "-", input=regular_csv(n=200, rate=50.0).encode(), check=True)
    text = proc.stdout.decode()
    assert "200 IMU, 50 magnetometer" in text
    assert "50 Hz median" in text and "12.5 Hz median" in text
    assert "<stdin>" in text and proc.stderr == ""


def test_info_reads_a_multi_chunk_stdin_with_a_bad_row_near_the_end():
    rows = 120_000   # 4.8 MB: more than one 4 MiB chunk
    body = "".join(f"{i / 1000!r},0.25,-0.5,9.75,0.001,0.002,0.003\n" for i in range(rows))
    text = "time,ax,ay,az,gx,gy,gz\n" + body
    info = json.loads(run_imutool("info", "-", "--json", input=text.encode(), check=True).stdout)
    assert info["samples"] == rows and info["rate"] == pytest.approx(1000.0)
    assert info["ranges"]["az"] == {"min": 9.75, "max": 9.75, "mean": 9.75}
    proc = run_imutool("info", "-", input=(text + "120.0,1,2,3,4,5,six\n").encode())
    assert proc.returncode == 1
    assert proc.stderr == f"imutool: error: <stdin> line {rows + 2}: column 'gz': 'six' is not a number\n"


def test_info_foreign_csv_with_units_from_stdin():
    text = "t_ms;AccX;AccY;AccZ;GyrX;GyrY;GyrZ\n0;0;0;1;90;0;0\n5;0;0;-1;-90;0;0\n10;0;0.5;1;0;0;0\n"
    proc = run_imutool("info", "-", "--json", "--columns",
                       "time=t_ms,ax=AccX,ay=AccY,az=AccZ,gx=GyrX,gy=GyrY,gz=GyrZ", "--time-unit", "ms",
                       "--acc-unit", "g", "--gyr-unit", "deg/s", input=text.encode(), check=True)
    info = json.loads(proc.stdout)
    assert info["rate"] == pytest.approx(200.0)
    assert info["ranges"]["az"]["min"] == pytest.approx(-9.80665)
    assert info["ranges"]["gx"]["max"] == pytest.approx(np.pi / 2)
    assert info["meta"]["raw_units"]["acc"] == "g"


def test_skip_bad_rows_warns_in_one_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.01,1,2,x,4,5,6\n0.02,1,2,3,4,5,6\n")
    proc = run_imutool("info", path, "--json", "--skip-bad-rows")
    assert proc.returncode == 0
    assert json.loads(proc.stdout)["samples"] == 2
    assert proc.stderr.strip() == f"imutool: warning: {path}: skipped 1 bad row(s)"


def test_convert_csv_to_csv_and_through_pipes(tmp_path):
    source = tmp_path / "in.csv"
    source.write_text(regular_csv(n=300))
    run_imutool("convert", source, tmp_path / "out.csv", check=True)
    first = csvformat.read(str(source))
    second = csvformat.read(str(tmp_path / "out.csv"))
    for name in ("time", "acc", "gyr", "mag_time", "mag"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    piped = run_imutool("convert", "-", "-", input=source.read_bytes(), check=True)
    assert piped.stdout == (tmp_path / "out.csv").read_bytes()
    run_imutool("convert", "-", tmp_path / "from-stdin.csv", input=source.read_bytes(), check=True)
    assert (tmp_path / "from-stdin.csv").read_bytes() == piped.stdout


def test_convert_foreign_csv_into_native_units(tmp_path):
    source = tmp_path / "log.tsv"
    source.write_text("ms\tax_g\tay_g\taz_g\tgx_dps\tgy_dps\tgz_dps\n1000\t0\t0\t1\t180\t0\t0\n")
    run_imutool("convert", source, tmp_path / "native.csv", "--columns",
                "time=ms,ax=ax_g,ay=ay_g,az=az_g,gx=gx_dps,gy=gy_dps,gz=gz_dps", "--time-unit", "ms",
                "--acc-unit", "g", "--gyr-unit", "deg/s", check=True)
    assert (tmp_path / "native.csv").read_text() == (
        "time,ax,ay,az,gx,gy,gz\n1,0,0,9.80665,3.141592653589793,0,0\n")


def test_csv_mcap_csv_round_trip(tmp_path):
    pytest.importorskip("imutool.formats.mcap")
    source = tmp_path / "in.csv"
    rng = np.random.default_rng(5)
    time = np.arange(2000) / 200.0
    rec = Recording(time, rng.normal(0, 9.8, (2000, 3)), rng.normal(0, 1, (2000, 3)),
                    rng.normal(0, 40, (500, 3)), time[::4] + 0.001)
    csvformat.write(rec, source)
    run_imutool("convert", source, tmp_path / "mid.mcap", check=True)
    run_imutool("convert", tmp_path / "mid.mcap", tmp_path / "back.csv", check=True)
    back = csvformat.read(str(tmp_path / "back.csv"))
    for name in ("time", "acc", "gyr", "mag_time", "mag"):
        np.testing.assert_allclose(getattr(back, name), getattr(rec, name), rtol=0, atol=1e-9, err_msg=name)
    piped = run_imutool("convert", source, "-", "--format", "mcap", check=True)
    assert piped.stdout.startswith(b"\x89MCAP0\r\n")
    info = json.loads(run_imutool("info", "-", "--json", input=piped.stdout, check=True).stdout)
    assert (info["samples"], info["mag_samples"]) == (2000, 500)


GARBAGE = {
    "empty": (b"", "empty file"),
    "blank": (b"\n \n", "no header row"),
    "no-header": (b"0,1,2,3,4,5,6\n1,1,2,3,4,5,6\n", "line 1: no header row"),
    "wrong-header": (b"t,x,y,z\n0,1,2,3\n", "header lacks column(s) time, ax, ay, az, gx, gy, gz (found: t, x, y, z)"),
    "text-in-numbers": (b"time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.01,1,2,3,abc,5,6\n",
                        "line 3: column 'gx': 'abc' is not a number"),
    "backwards": (b"time,ax,ay,az,gx,gy,gz\n0.02,1,2,3,4,5,6\n0.01,1,2,3,4,5,6\n",
                  "line 3: time goes backwards (0.02 -> 0.01, line 2)"),
    "binary": (bytes(range(256)) * 4, "binary content, not CSV text"),
}


@pytest.mark.parametrize("case", sorted(GARBAGE))
@pytest.mark.parametrize("command", ["info", "convert"])
def test_garbage_is_one_line_exit_1_and_no_output(tmp_path, case, command):
    content, message = GARBAGE[case]
    path = tmp_path / "bad.csv"
    path.write_bytes(content)
    out = tmp_path / "out.mcap" if case == "backwards" else tmp_path / "out.csv"
    args = ["info", path] if command == "info" else ["convert", path, out]
    proc = run_imutool(*args)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("imutool: error: ")
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == b""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_garbage_on_stdin_names_stdin():
    proc = run_imutool("convert", "-", "-", input=b"time,ax,ay,az,gx,gy,gz\n0,1,2,3,4,5,6\n0.1,1,2,3,4,5,oops\n")
    assert proc.returncode == 1
    assert proc.stderr == "imutool: error: <stdin> line 3: column 'gz': 'oops' is not a number\n"
    assert proc.stdout == b""


def test_convert_refuses_unknown_output_suffix_before_reading(tmp_path):
    source = tmp_path / "in.csv"
    source.write_text(regular_csv(n=10))
    proc = run_imutool("convert", source, tmp_path / "out.xyz")
    assert proc.returncode == 1 and "unknown file type" in proc.stderr
    assert not (tmp_path / "out.xyz").exists()


def test_missing_input_file(tmp_path):
    proc = run_imutool("info", tmp_path / "nope.csv")
    assert proc.returncode == 1 and proc.stderr.strip().endswith("nope.csv: no such file")


@pytest.mark.parametrize("name", ["six-pose.mcap", "static.csv"])
def test_a_named_pipe_reads_like_the_file(tmp_path, name):
    """`imutool info <(cat x.mcap)`: a named pipe is peeked for its format, not read twice (what is read from
    a pipe is gone), and gives the same summary as the file itself."""
    import os
    import threading
    from pathlib import Path

    source = Path(__file__).resolve().parents[1] / "sample_data" / name
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)

    def feed():
        with open(fifo, "wb") as stream:   # blocks until imutool opens the pipe for reading
            stream.write(source.read_bytes())
    writer = threading.Thread(target=feed, daemon=True)
    writer.start()
    piped = json.loads(run_imutool("info", "--json", fifo, check=True).stdout)
    writer.join(timeout=30)
    direct = json.loads(run_imutool("info", "--json", source, check=True).stdout)
    for summary in (piped, direct):   # everything but the name of the input
        summary.pop("file", None)
        summary.get("meta", {}).pop("source", None)
    assert piped == direct and piped["samples"] > 1000
