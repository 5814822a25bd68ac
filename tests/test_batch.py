"""Many recordings at once (imutool.batch, --scheduler): a real Dask LocalCluster of 2 worker processes, real
simulated MCAP/CSV files, the real `imutool` command. The oracle for each file is the same file run alone
(the single-input path, unchanged since before batches existed) and the simulator's truth."""

import json
import os

import numpy as np
import pytest

from conftest import run_imutool

import imutool  # noqa: E402
from imutool import batch, metrics  # noqa: E402
from imutool.simulate import simulate  # noqa: E402
from imutool.summary import summarize  # noqa: E402

distributed = pytest.importorskip("dask.distributed", reason="dask[distributed] (the 'dask' extra) not installed")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Three small simulated recordings (MCAP, CSV, MCAP), their simulations, and a broken file."""
    root = tmp_path_factory.mktemp("batch")
    sims = {"fig.mcap": simulate("figure8", duration=20, seed=1),
            "dance.csv": simulate("mag-dance", duration=20, seed=2),
            "walk.mcap": simulate("walk", duration=20, seed=3)}
    for name, sim in sims.items():
        imutool.save(sim.recording, root / name)
    (root / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 40)  # magic, then nothing readable
    return root, sims


@pytest.fixture(scope="module")
def client():
    with batch.dask_client("local", 2) as client:     # the LocalCluster `--scheduler local` starts
        yield client


def _worker_environment():
    return {key: os.environ.get(key) for key in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS")}


def test_local_workers_keep_mallocs_own_trim_threshold(client):
    # Dask's default MALLOC_TRIM_THRESHOLD_=65536 hands every freed block > 64 KiB back to the kernel: each
    # block a task allocates is then fresh pages to fault in and zero (1 worker: 6.07 s → 5.10 s for 40
    # files, benchmarks/bench_stream.py). Dask's other settings stay.
    environments = client.run(_worker_environment)
    assert len(environments) == 2
    assert all(env == {"MALLOC_TRIM_THRESHOLD_": None, "OMP_NUM_THREADS": "1"} for env in environments.values())


def _dask_settings():
    import dask
    return {key: dask.config.get(key) for key in batch.LOCAL_SETTINGS}


def _callback_seconds(dask_worker=None, dask_scheduler=None):
    """The period (s) of the event-loop tick and the system monitor of a worker or the scheduler."""
    server = dask_worker or dask_scheduler
    return {name: server.periodic_callbacks[name].callback_time / 1000 for name in ("tick", "monitor")}


def test_the_local_cluster_runs_its_monitors_seldom(client):
    # the 20 ms event-loop tick, the 10 ms profiler and the 100/500 ms monitors cost 25–30 ms CPU per 150 ms
    # task (benchmarks/bench_stream.py prints Dask's CPU per file): off or slowed in the workers and in the
    # scheduler (which runs in this process, where the settings are not left set)
    assert all(found == batch.LOCAL_SETTINGS for found in client.run(_dask_settings).values())
    assert all(found == {"tick": 1.0, "monitor": 2.0} for found in client.run(_callback_seconds).values())
    assert client.run_on_scheduler(_callback_seconds) == {"tick": 1.0, "monitor": 2.0}
    assert _dask_settings() != batch.LOCAL_SETTINGS


def test_fuse_many_on_two_workers_matches_each_file_fused_alone(files, client, tmp_path):
    root, sims = files
    paths = [root / name for name in sims] + [root / "broken.mcap"]
    done = []
    results = batch.fuse_many(paths, tmp_path / "out", client=client, on_done=done.append)
    assert [r.source for r in results] == [str(p) for p in paths] and len(done) == len(paths)
    assert [r.ok for r in results] == [True, True, True, False]
    assert "broken.mcap" in results[-1].error and not (tmp_path / "out" / "broken.csv").exists()
    assert len({pid for pid in client.run(os.getpid).values()}) == 2  # two worker processes, not threads
    for name, sim in sims.items():
        alone = tmp_path / f"alone-{name}.csv"
        run_imutool("fuse", root / name, "-o", alone, check=True)
        written = tmp_path / "out" / (os.path.splitext(name)[0] + ".csv")
        assert written.read_bytes() == alone.read_bytes()
        ori = imutool.load_orientation(written)
        assert metrics.rmse_deg(ori.quat, sim.truth.quat)["inclination"] < 4.0  # uncalibrated simulated sensors


def _threads_task(source):
    """A task reporting how many threads imutool's work may use where it runs."""
    from imutool import parallel
    return batch.FileResult(source, value={"threads": parallel.threads(8)})


def test_tasks_on_a_cluster_or_a_pool_run_in_one_thread_in_process_with_their_own(client):
    # across files the parallelism is the workers': a task's helper threads would only compete with them
    def on_worker(source):       # defined here: pickled by value for the workers, which cannot import this file
        from imutool import batch, parallel
        return batch.FileResult(source, value={"threads": parallel.threads(8)})

    calls = [("a",), ("b",), ("c",)]
    assert [r.value["threads"] for r in batch.run_many(on_worker, calls, client=client)] == [1, 1, 1]
    assert [r.value["threads"] for r in batch.run_many(_threads_task, calls, jobs=2)] == [1, 1, 1]
    assert [r.value["threads"] for r in batch.run_many(_threads_task, calls)] == [8, 8, 8]


def test_a_readers_warning_on_a_worker_comes_back_with_its_file(files, client, tmp_path):
    root, _ = files
    whole = (root / "fig.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(whole[:len(whole) * 2 // 3])  # the recorder was killed
    result, = batch.info_many([tmp_path / "cut.mcap"], client=client)
    assert result.ok and result.warnings and all(w.startswith(str(tmp_path / "cut.mcap")) for w in result.warnings)
    assert any("truncated" in w or "incomplete" in w for w in result.warnings), result.warnings
    assert 0 < result.value["samples"] < 2000


def test_info_many_equals_the_summary_of_each_file(files, client):
    root, sims = files
    results = batch.info_many([root / name for name in sims], client=client)
    for result, sim in zip(results, sims.values()):
        assert result.ok
        assert result.value["samples"] == len(sim.recording.time)
        assert result.value == summarize(imutool.load(result.source))


def test_calibrate_mag_many_recovers_the_true_hard_iron(files, client, tmp_path):
    from imutool.calibration.model import load_calibration

    root, sims = files
    results = batch.calibrate_mag_many([root / "dance.csv", root / "broken.mcap"], tmp_path / "cal", client=client)
    assert results[0].ok and not results[1].ok and "broken.mcap" in results[1].error
    fitted = load_calibration(results[0].output).magnetometer
    truth = sims["dance.csv"].calibration.magnetometer
    assert np.linalg.norm(fitted.hard_iron - truth.hard_iron) < 1.0  # µT, of a field of ≈ 50 µT


def test_cli_scheduler_local_reports_each_failure_and_goes_on(files, tmp_path):
    root, sims = files
    names = list(sims)
    proc = run_imutool("fuse", *(root / n for n in names), root / "broken.mcap", tmp_path / "missing.csv",
                       "-o", f"{tmp_path / 'out'}/", "--scheduler", "local", "--workers", "2", "--json")
    assert proc.returncode == 1
    doc = json.loads(proc.stdout)
    rows = doc["results"]
    assert (doc["inputs"], doc["failed"]) == (5, 2)
    assert [row["ok"] for row in rows] == [True, True, True, False, False]
    assert sorted(os.listdir(tmp_path / "out")) == sorted(os.path.splitext(n)[0] + ".csv" for n in names)
    errors = [line for line in proc.stderr.splitlines() if line.startswith("imutool: error:")]
    assert any("broken.mcap" in line for line in errors) and any("missing.csv" in line for line in errors)
    assert errors[-1].startswith("imutool: error: 2 of 5 inputs failed") and "Traceback" not in proc.stderr


def test_cli_calibrate_mag_many_writes_one_yaml_per_accepted_fit(files, tmp_path):
    """A figure-8 covers 14 % of the sphere: its fit is rejected (as alone), the mag dance's is written."""
    root, sims = files
    proc = run_imutool("calibrate", "mag", root / "dance.csv", root / "fig.mcap", "-o", f"{tmp_path}/")
    assert proc.returncode == 1 and os.listdir(tmp_path) == ["dance.yaml"] and proc.stdout == b""
    alone = run_imutool("calibrate", "mag", root / "fig.mcap", "-o", tmp_path / "alone.yaml")
    assert alone.returncode == 1 and "rejected" in alone.stderr and not (tmp_path / "alone.yaml").exists()
    assert f"imutool: error: {root / 'fig.mcap'}: magnetometer calibration rejected" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == f"imutool: error: 1 of 2 inputs failed ({root / 'fig.mcap'})"


def test_cli_info_many_json_sequential(files, tmp_path):
    root, sims = files
    proc = run_imutool("info", *(root / n for n in sims), "--json", check=True)
    rows = json.loads(proc.stdout)["results"]
    assert [row["value"]["samples"] for row in rows] == [len(s.recording.time) for s in sims.values()]


def test_unreachable_scheduler_is_one_line(files):
    root, sims = files
    proc = run_imutool("info", root / "fig.mcap", "--scheduler", "tcp://127.0.0.1:9", timeout=60)
    assert proc.returncode == 1 and proc.stderr.startswith("imutool: error: tcp://127.0.0.1:9: cannot connect")
    assert len(proc.stderr.strip().splitlines()) == 1


def test_the_cli_imports_dask_only_for_scheduler():
    import subprocess
    import sys
    code = ("import sys, imutool.cli.fuse, imutool.cli.info, imutool.cli.calibrate; "
            "print(any(m.split('.')[0] in ('dask', 'distributed') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


@pytest.mark.parametrize("args, message", [
    (("fuse", "x.mcap", "--workers", "2"), "--workers sets the size of --scheduler local"),
    (("calibrate", "mag", "--port", "/dev/null", "--scheduler", "local"), "--scheduler runs recording INPUTs"),
    (("fuse", "-", "--scheduler", "local"), "stdin ('-') can only be fused alone, without --scheduler"),
    (("calibrate", "mag", "a.csv", "b.csv", "-o", "cal.yaml"), "several inputs (or --scheduler) need an output"),
])
def test_scheduler_usage_errors_before_any_work(args, message, tmp_path):
    proc = run_imutool(*args, cwd=tmp_path)
    assert proc.returncode in (1, 2) and message in proc.stderr and "Traceback" not in proc.stderr
    assert os.listdir(tmp_path) == []
