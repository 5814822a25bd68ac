"""`imutool fuse` and `imutool evaluate` end to end, as a user runs them (real subprocess, real files)."""

import json
import subprocess

import numpy as np
import pytest

from conftest import imutool_command, run_imutool
from test_fusion import G, simulate

pytest.importorskip("imutool.formats.csv", reason="the CSV format is not in this checkout yet")

import imutool  # noqa: E402
from imutool import metrics, rotations  # noqa: E402
from imutool.orientation import Orientation  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A simulated recording (CSV) with its truth (orientation CSV, NED)."""
    root = tmp_path_factory.mktemp("fuse")
    rec, truth = simulate(n=4000, noise=0.002)
    imutool.save(rec, root / "run.csv")
    imutool.save_orientation(Orientation(rec.time, truth), root / "truth.csv")
    return root, rec, truth


def read_csv(text: bytes):
    lines = [line for line in text.decode().splitlines() if not line.startswith("#")]
    assert lines[0] == "time,qw,qx,qy,qz,roll,pitch,yaw"
    return np.loadtxt(lines[1:], delimiter=",")


def error_deg(quat, truth):
    return metrics.error_angles_deg(quat, truth)["total"]


def test_fuse_to_stdout_tracks_the_truth(data):
    root, rec, truth = data
    proc = run_imutool("fuse", root / "run.csv", check=True)
    table = read_csv(proc.stdout)
    assert np.array_equal(table[:, 0], rec.time)
    assert np.sqrt(np.mean(error_deg(table[:, 1:5], truth)[500:] ** 2)) < 0.5
    euler = rotations.euler_deg(table[:, 1:5])
    assert np.allclose(table[:, 5:8], euler, atol=1e-5) and proc.stderr == ""


def test_algorithm_params_and_frame_reach_the_filter(data):
    root, rec, truth = data
    proc = run_imutool("fuse", root / "run.csv", "-a", "madgwick", "-p", "beta=0.05", "-p", "variant=xio",
                       "--frame", "enu", check=True)
    table = read_csv(proc.stdout)
    want = imutool.fusion.madgwick(rec.gyr, rec.acc, rec.mag, time=rec.time, beta=0.05, variant="xio",
                                   frame="enu")
    assert np.max(np.abs(table[:, 1:5] - want)) < 2e-9
    assert proc.stdout.startswith(b"time,qw,qx,qy,qz,roll,pitch,yaw\n")  # header first: PlotJuggler, pandas


def test_closed_pipe_is_quiet(data):
    root, _, _ = data
    proc = subprocess.Popen(imutool_command() + ["fuse", str(root / "run.csv")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    head = [proc.stdout.readline() for _ in range(3)]
    proc.stdout.close()
    assert proc.wait(timeout=60) == 0
    assert head[0].startswith(b"time,") and proc.stderr.read() == b""


def test_several_inputs_in_parallel_each_to_its_own_file(data, tmp_path):
    root, rec, truth = data
    imutool.save(imutool.Recording(rec.time, rec.acc, rec.gyr), tmp_path / "sixd.csv")
    out = tmp_path / "out"
    proc = run_imutool("fuse", root / "run.csv", tmp_path / "sixd.csv", "-a", "mahony", "-o", f"{out}/", "-j", "2",
                       check=True)
    assert sorted(p.name for p in out.iterdir()) == ["run.csv", "sixd.csv"]
    assert "sixd.csv: no magnetometer in the recording: 6D" in proc.stderr
    full = imutool.load_orientation(out / "run.csv")
    six = imutool.load_orientation(out / "sixd.csv")
    assert np.sqrt(np.mean(error_deg(full.quat, truth)[500:] ** 2)) < 1.0
    assert metrics.rmse_deg(six.quat, truth)["inclination"] < 1.0


def test_restart_gap_and_algorithm_params_do_not_collide(data, tmp_path):
    """ekf has its own max_gap parameter; fuse's gap limit is --restart-gap."""
    root, rec, _ = data
    keep = np.r_[0:1000, 1300:4000]
    imutool.save(imutool.Recording(rec.time[keep], rec.acc[keep], rec.gyr[keep], rec.mag[keep], rec.time[keep]),
                 tmp_path / "gap.csv")
    assert "re-initialised at t = 13.000 s" in run_imutool("fuse", tmp_path / "gap.csv", "-o", tmp_path / "a.csv",
                                                         check=True).stderr
    quiet = run_imutool("fuse", tmp_path / "gap.csv", "--restart-gap", "5", "-o", tmp_path / "b.csv", check=True)
    assert quiet.stderr == ""


def test_calibration_is_applied(data, tmp_path):
    root, rec, truth = data
    offset = np.array([0.04, -0.03, 0.02])
    imutool.save(imutool.Recording(rec.time, rec.acc, rec.gyr + offset, rec.mag, rec.mag_time), tmp_path / "b.csv")
    (tmp_path / "cal.yaml").write_text(
        "format: imutool-calibration\nversion: 1\ngyroscope:\n  offset: [0.04, -0.03, 0.02]\n")
    args = ["-a", "mahony", "-p", "ki=0"]
    calibrated = read_csv(run_imutool("fuse", tmp_path / "b.csv", "-c", tmp_path / "cal.yaml", *args, check=True).stdout)
    clean = read_csv(run_imutool("fuse", root / "run.csv", *args, check=True).stdout)
    biased = read_csv(run_imutool("fuse", tmp_path / "b.csv", *args, check=True).stdout)
    assert np.max(np.abs(calibrated - clean)) < 1e-6
    assert np.max(error_deg(biased[:, 1:5], clean[:, 1:5])) > 0.5


def test_mcap_output_has_imu_data_and_tf(data, tmp_path):
    pytest.importorskip("imutool.formats.mcap")
    from mcap.reader import make_reader

    root, rec, _ = data
    run_imutool("fuse", root / "run.csv", "-o", tmp_path / "ori.mcap", check=True)
    with open(tmp_path / "ori.mcap", "rb") as stream:
        counts = make_reader(stream).get_summary().statistics.channel_message_counts
        topics = {c.id: c.topic for c in make_reader(open(tmp_path / "ori.mcap", "rb")).get_summary().channels.values()}
    assert {topics[k]: v for k, v in counts.items()} == {"/imu/data": len(rec), "/tf": len(rec)}


def test_list_names_every_algorithm():
    out = run_imutool("fuse", "--list", check=True).stdout.decode()
    for name in ("madgwick", "mahony", "vqf", "ecompass", "beta=0.1", "variant=paper", "(default)"):
        assert name in out


@pytest.mark.parametrize("args,message", [
    (["-a", "kalman9000"], "unknown algorithm 'kalman9000'"),
    (["-a", "madgwick", "-p", "gain=3"], "unknown parameter 'gain'"),
    (["-a", "madgwick", "-p", "beta=fast"], "beta must be a float"),
    (["-a", "ecompass", "--no-mag"], "needs a magnetometer"),
    (["-c", "{bad_cal}"], "cal.yaml: accelerometer.matrix must have shape (3, 3)"),
    (["{sixd}", "-a", "ecompass"], "no magnetometer samples"),
    (["{sixd}", "--mag"], "no magnetometer samples, so it cannot run 9D"),
    (["{inf}"], "inf.csv"),
    (["{dup}"], "dup.csv: time does not advance (duplicate timestamp) at sample 2"),
    (["{nofile}"], "nothing.csv"),
    (["{run}", "{run}"], "need an output directory"),
])
def test_bad_input_is_one_line_and_exit_1(data, tmp_path, args, message):
    root, rec, _ = data
    (tmp_path / "cal.yaml").write_text("format: imutool-calibration\nversion: 1\n"
                                       "accelerometer: {offset: [0, 0, 0], matrix: [1, 0, 0]}\n")
    imutool.save(imutool.Recording(rec.time[:50], rec.acc[:50], rec.gyr[:50]), tmp_path / "sixd.csv")
    time = rec.time[:50].copy()
    time[2] = time[1]
    imutool.save(imutool.Recording(time, rec.acc[:50], rec.gyr[:50]), tmp_path / "dup.csv")
    text = (tmp_path / "sixd.csv").read_text().splitlines()
    fields = text[5].split(",")
    fields[2] = "inf"
    (tmp_path / "inf.csv").write_text("\n".join(text[:5] + [",".join(fields)] + text[6:]) + "\n")
    names = {"inf": tmp_path / "inf.csv", "bad_cal": tmp_path / "cal.yaml", "sixd": tmp_path / "sixd.csv", "dup": tmp_path / "dup.csv",
             "nofile": tmp_path / "nothing.csv", "run": root / "run.csv"}
    args = [str(a).format(**names) for a in args]
    if not any(a.endswith(".csv") for a in args):
        args.insert(0, str(root / "run.csv"))
    proc = run_imutool("fuse", *args, "-o", tmp_path / "o.csv") if "{run}" not in str(args) else None
    proc = proc or run_imutool("fuse", *args)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.count("\n") == 1 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o.csv").exists()


def test_evaluate_reports_the_broad_metric(data, tmp_path):
    root, rec, truth = data
    # an estimate with a known earth-frame error q_e = Rz(2°) ⊗ Rx(1°): heading 2°, inclination 1°,
    # total 2·acos(cos 1° · cos 0.5°); written in ENU to check the frame handling too
    est = rotations.multiply(rotations.from_euler_deg(1.0, 0.0, 2.0), truth)
    imutool.save_orientation(Orientation(rec.time, est, "ned").in_frame("enu"), tmp_path / "est.csv")
    proc = run_imutool("evaluate", tmp_path / "est.csv", "--frame", "enu", "--truth", root / "truth.csv", "--json",
                       check=True)
    result = json.loads(proc.stdout)
    assert result["rmse"]["heading"] == pytest.approx(2.0, abs=1e-4)
    assert result["rmse"]["inclination"] == pytest.approx(1.0, abs=1e-4)
    total = 2 * np.degrees(np.arccos(np.cos(np.radians(1.0)) * np.cos(np.radians(0.5))))
    assert result["max"]["total"] == pytest.approx(total, abs=1e-4)
    assert result["samples"] == len(rec)
    part = json.loads(run_imutool("evaluate", tmp_path / "est.csv", "--frame", "enu", "--truth", root / "truth.csv",
                                  "--from", "10", "--to", "20", "--json", check=True).stdout)
    assert part["samples"] == 1000 and part["from"] == pytest.approx(10.0)
    human = run_imutool("evaluate", tmp_path / "est.csv", "--frame", "enu", "--truth", root / "truth.csv", check=True)
    wrong = json.loads(run_imutool("evaluate", tmp_path / "est.csv", "--truth", root / "truth.csv", "--json").stdout)
    assert wrong["rmse"]["inclination"] > 90  # ENU read as NED: the frame option is what makes it right
    assert human.stdout == b"" and "inclination" in human.stderr


def test_stdin_and_mcap_inputs_give_the_same_orientation(data, tmp_path):
    pytest.importorskip("imutool.formats.mcap")
    root, rec, _ = data
    imutool.save(rec, tmp_path / "run.mcap")
    from_file = run_imutool("fuse", root / "run.csv", "-a", "madgwick", check=True).stdout
    from_stdin = run_imutool("fuse", "-", "-a", "madgwick", input=(root / "run.csv").read_bytes(), check=True).stdout
    from_mcap = run_imutool("fuse", tmp_path / "run.mcap", "-a", "madgwick", check=True).stdout
    assert from_stdin == from_file
    assert np.max(np.abs(read_csv(from_mcap) - read_csv(from_file))) < 1e-6


def test_against_the_simulators_truth(tmp_path):
    """`imutool simulate` writes its own truth: an independent check of conventions and of the whole pipe."""
    from imutool.fusion.evaluation import evaluate

    for scenario, duration in (("static", "5"), ("random", "30")):
        run_imutool("simulate", scenario, "--duration", duration, "--ideal", "--mag-rate", "25",
                    "-o", tmp_path / f"{scenario}.mcap", "--truth", tmp_path / f"{scenario}-truth.csv", check=True)
    cases = [("static", "ecompass", "ned", 0.01), ("static", "madgwick", "enu", 0.01), ("static", "vqf", "ned", 0.01),
             ("random", "mahony", "enu", 5.0), ("random", "vqf", "ned", 5.0)]
    for scenario, algorithm, frame, limit in cases:
        out = tmp_path / f"{scenario}-{algorithm}.csv"
        run_imutool("fuse", tmp_path / f"{scenario}.mcap", "-a", algorithm, "--frame", frame, "-o", out, check=True)
        truth = imutool.load_orientation(tmp_path / f"{scenario}-truth.csv")
        estimate = imutool.load_orientation(out)
        estimate.frame = frame  # an orientation CSV does not name its frame: it is the one fuse was given
        result = evaluate(estimate, truth, t0=5 if scenario == "random" else None)
        assert result["rmse" if scenario == "random" else "max"]["total"] < limit, (scenario, algorithm, result)


def test_long_file_shows_progress_on_a_terminal_only(tmp_path):
    """A long recording shows a bar of the rows fused and written on a terminal's stderr; piped, stderr
    stays empty (the file is the same either way)."""
    import os

    from imutool.recording import Recording
    n = 250_000      # > LONG_SAMPLES
    time = np.arange(n) * 0.01
    rec = Recording(time, np.tile([0.0, 0.0, -G], (n, 1)), np.zeros((n, 3)), np.tile([20.0, 0.0, 45.0], (n, 1)),
                    time)
    imutool.save(rec, tmp_path / "long.mcap")
    env = dict(os.environ, TTY_COMPATIBLE="1", COLUMNS="100")
    shown = subprocess.run(imutool_command() + ["fuse", str(tmp_path / "long.mcap"), "-o", str(tmp_path / "a.csv")],
                           capture_output=True, env=env, timeout=120)
    assert shown.returncode == 0
    stderr = shown.stderr.decode(errors="replace")
    assert "long.mcap: fusing and writing" in stderr and "100%" in stderr
    quiet = run_imutool("fuse", tmp_path / "long.mcap", "-o", tmp_path / "b.csv", check=True)
    assert quiet.stderr == ""
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    assert len(imutool.load_orientation(tmp_path / "a.csv")) == n
