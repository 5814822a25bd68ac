"""Many recordings at once: each file one task, run in-process, on a local process pool or on a Dask cluster.

A task never raises: a file that fails becomes a :class:`FileResult` with ``error`` set, the others go on.
Warnings a reader raises for a file (skipped rows, a damaged MCAP) come back in the result, so that a worker
on another machine does not swallow them.

From Python::

    from dask.distributed import Client
    from imutool.batch import fuse_many
    results = fuse_many(paths, "out/", algorithm="vqf", client=Client("tcp://host:8786"))
    failed = [r for r in results if not r.ok]

Dask is optional (``pip install 'imutool[dask]'``); without a client the files run one after another, or
with ``jobs=N`` on a local process pool.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
import warnings
from dataclasses import asdict, dataclass, field

from imutool.errors import ImutoolError


@dataclass
class FileResult:
    """What became of one input: the output written (None for ``info``), an error (None when it worked),
    notes and warnings for the user, a JSON-ready value (``info``: the summary; ``calibrate``: the quality),
    and the task's wall time on its worker (s)."""

    source: str
    output: str | None = None
    error: str | None = None
    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    value: dict | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None

    def to_dict(self) -> dict:
        return {"ok": self.ok, **asdict(self)}


# ------------------------------------------------------------------------------------------------ running tasks

def run_many(task, calls, *, client=None, jobs: int = 1, on_done=None) -> list:
    """``task(*args)`` for each ``args`` of ``calls`` (the first argument is the input's path) → FileResults
    in the order of ``calls``. ``client``: a ``dask.distributed.Client`` (each call one task, run in one
    thread); else ``jobs`` local processes (1: in this process, with its helper threads; more: each task in
    one thread). ``on_done(result)`` is called as each one finishes."""
    calls = [tuple(args) for args in calls]
    on_done = on_done or (lambda result: None)
    if client is not None or (jobs > 1 and len(calls) > 1):
        task = functools.partial(_one_thread, task)
    if client is not None:
        finished = _on_dask(client, task, calls)
    elif jobs > 1 and len(calls) > 1:
        finished = _on_pool(task, calls, min(jobs, len(calls)))
    else:
        finished = ((index, task(*args)) for index, args in enumerate(calls))
    results = [None] * len(calls)
    for index, result in finished:
        results[index] = result
        on_done(result)
    return results


def _one_thread(task, *args):
    """``task(*args)`` without helper threads (``parallel.limited(1)``): on a cluster or a process pool the
    parallelism is across files, and each file's decoding, read-ahead and formatting threads would only
    compete with the other files' tasks for the same cores."""
    from imutool import parallel

    with parallel.limited(1):
        return task(*args)


def _on_dask(client, task, calls):
    from dask.distributed import as_completed

    futures = {client.submit(task, *args, pure=False): index for index, args in enumerate(calls)}
    for future in as_completed(futures):
        index = futures.pop(future)
        try:
            result = future.result()
        except Exception as exc:  # the worker died or the task could not run there: that file fails
            result = FileResult(str(calls[index][0]), error=f"{calls[index][0]}: task failed on the cluster: "
                                                           f"{type(exc).__name__}: {exc}")
        future.release()
        yield index, result


def _on_pool(task, calls, workers):
    import concurrent.futures as cf
    import multiprocessing

    with cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        futures = {pool.submit(task, *args): index for index, args in enumerate(calls)}
        for future in cf.as_completed(futures):
            index = futures[future]
            try:
                result = future.result()
            except Exception as exc:  # a worker process died (killed, out of memory)
                result = FileResult(str(calls[index][0]), error=f"{calls[index][0]}: worker failed: {exc}")
            yield index, result


def guarded(source, output, work) -> FileResult:
    """Run ``work(result)`` for one input, turning its errors and warnings into the result's fields."""
    result = FileResult(str(source), None if output is None else str(output))
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")      # every file's own warnings, not once per worker …
        for category in (DeprecationWarning, PendingDeprecationWarning):
            warnings.simplefilter("ignore", category)   # … and not the libraries' notes to developers
        try:
            work(result)
        except ImutoolError as exc:
            result.error = _named(source, str(exc))
        except OSError as exc:
            where = f"{exc.filename}: " if getattr(exc, "filename", None) else f"{source}: "
            result.error = f"{where}{exc.strerror or exc}"
        except MemoryError:
            result.error = f"{source}: out of memory"
        except Exception as exc:  # a bug for one file must not stop the others; say what it was
            result.error = f"{source}: internal error: {type(exc).__name__}: {exc}"
    result.warnings = list(dict.fromkeys(_named(source, str(w.message)) for w in caught))
    result.seconds = time.perf_counter() - start
    return result


def _named(source, message: str) -> str:
    """``message``, starting with the input's name if it does not mention it."""
    return message if str(source) in message else f"{source}: {message}"


#: Dask settings of the local cluster (its scheduler, workers and client): the event loops' 20 ms tick, the
#: 10 ms statistical profiler, the 500 ms system and 100 ms memory monitors cost 25–30 ms of CPU per 150 ms
#: task (measured: scheduler and client 15 ms, the worker's own threads 8–15 ms); a run without dashboard
#: needs none of them that often.
LOCAL_SETTINGS = {"distributed.admin.tick.interval": "1s", "distributed.admin.system-monitor.interval": "2s",
                  "distributed.worker.memory.monitor-interval": "1s", "distributed.worker.profile.enabled": False}


def _local_client(workers: int):
    """(cluster, client) of a LocalCluster of ``workers`` single-threaded processes, with LOCAL_SETTINGS, whose
    malloc keeps its own trim threshold: Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536, which makes glibc
    hand every freed block above 64 KiB back to the kernel, so that each block a task allocates is fresh
    pages to zero again."""
    import dask
    from dask.distributed import Client, LocalCluster

    environ = {key: value for key, value in dask.config.get("distributed.nanny.pre-spawn-environ").items()
               if key != "MALLOC_TRIM_THRESHOLD_"}
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ, **LOCAL_SETTINGS}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        try:
            return cluster, Client(cluster)
        except BaseException:
            cluster.close()
            raise


@contextlib.contextmanager
def dask_client(scheduler: str, workers: int | None = None):
    """A Dask client: ``"local"`` starts a ``LocalCluster`` of ``workers`` single-threaded processes (default:
    the CPU count), anything else is a scheduler address (``tcp://host:8786``)."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise ImutoolError("--scheduler needs Dask: pip install 'imutool[dask]'") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # dask's start-up chatter (ports in use, …) is not the user's business
        if scheduler == "local":
            cluster, client = _local_client(workers or os.cpu_count() or 1)
        else:
            cluster = None
            try:
                client = Client(scheduler, timeout="5s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise ImutoolError(f"{scheduler}: cannot connect to the Dask scheduler ({exc})") from None
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# -------------------------------------------------------------------------------------------------- the commands

def output_paths(sources, out_dir, suffix: str) -> list:
    """One output per input in ``out_dir``, named after the input (``a/run.mcap`` → ``DIR/run.csv``);
    two inputs that would write the same file are an error (before any work)."""
    os.makedirs(out_dir, exist_ok=True)
    outputs, seen = [], {}
    for source in sources:
        stem = "stdin" if str(source) == "-" else os.path.splitext(os.path.basename(str(source)))[0]
        dest = os.path.join(str(out_dir), stem + suffix)
        if dest in seen:
            raise ImutoolError(f"{source} and {seen[dest]} would both be written to {dest}")
        seen[dest] = source
        outputs.append(dest)
    return outputs


def fuse_file(source, dest, *, options: dict, out_format=None, calibration=None, read_options=None,
              stage=None) -> list:
    """Read, fuse and write one input (``options``: algorithm, frame, mag, restart_gap, params); returns
    notes for the user (gaps, 6D, leading samples without orientation). ``stage(name, long)`` and
    ``stage.progress(done, total)`` follow the work (the CLI's progress bar)."""
    from imutool import formats
    from imutool.fusion import start

    stage = stage or (lambda *a, **k: None)
    long = os.path.isfile(source) and os.path.getsize(source) > (16 << 20)
    if "imus" not in options and (out_format or (formats.format_of(dest) if str(dest) != "-" else "csv")) == "csv":
        notes = _fuse_streamed(source, dest, options, calibration, read_options, stage, long)
        if notes is not None:
            return notes
    stage("reading", long)
    notes = []
    if "imus" in options:       # several IMUs: each sensor's own calibration is applied in the virtual IMU
        recording, notes = virtual_recording(source, read_options, options["imus"], calibration)
        calibration = None
    else:
        recording = formats.load(source, read_options)
    stage("fusing and writing", len(recording) >= 200_000)
    try:
        own = {key: value for key, value in options.items() if key not in ("params", "imus")}
        run = start(recording, calibration=calibration, **own, **options.get("params", {}))
    except ImutoolError as exc:
        raise ImutoolError(_named(source, str(exc))) from None
    ori = run.orientation
    # the filter runs in a thread while the rows it has finished are written
    formats.save_orientation(ori, dest, ready=_followed(run.in_background(), source, stage, len(ori)),
                             recording=recording, **({"format": out_format} if out_format else {}))
    return notes + _fusion_notes(ori.meta, options.get("mag"))


def _fuse_streamed(source, dest, options, calibration, read_options, stage, long) -> list | None:
    """fuse_file's work on a recording streamed block by block (formats.stream, fusion.stream) into a CSV:
    its notes, or None when it cannot be streamed exactly (then nothing was written)."""
    from imutool.formats import csv
    from imutool.formats.stream import open_stream, streamed
    from imutool.fusion.stream import fused

    meta = {}

    def work():
        own = {key: value for key, value in options.items() if key != "params"}
        try:
            found, blocks = fused(open_stream(source, read_options), calibration=calibration,
                                  survey_values=str(dest) == "-", **own, **options.get("params", {}))
            stage("fusing and writing", long or found["samples"] >= 200_000)
            csv.write_orientation_blocks(_progressed(blocks, stage, found["samples"]), dest)
        except ImutoolError as exc:
            raise ImutoolError(_named(source, str(exc))) from None
        meta.update(found)

    return _fusion_notes(meta, options.get("mag")) if streamed(work) else None


def _progressed(blocks, stage, total):
    """``blocks`` (time, quat), their rows counted into ``stage.progress``."""
    done = 0
    for time, quat in blocks:
        done += len(time)
        if hasattr(stage, "progress"):
            stage.progress(done, total)
        yield time, quat


def virtual_recording(source, read_options, names, calibration):
    """The virtual IMU of the sensors ``names`` (None: all) of ``source`` and notes for the user: each
    sensor's extrinsics, time offset and weight, and when one was dropped for disagreeing."""
    import numpy as np

    from imutool.multi import virtual_imu
    from imutool.rig import load_rig

    try:
        recording = virtual_imu(load_rig(source, read_options), calibration, names)
    except ImutoolError as exc:
        raise ImutoolError(_named(source, str(exc))) from None
    info = recording.meta["virtual_imu"]
    notes = [f"virtual IMU of {len(info['sensors'])} sensors in the frame of {info['reference']}"]
    for name, sensor in info["sensors"].items():
        if sensor["source"] == "reference":
            continue
        angle = np.degrees(np.arccos(np.clip((np.trace(sensor["rotation"]) - 1) / 2, -1, 1)))
        sigma = f" ± {sensor['rotation_sigma_deg']:.2g}°" if "rotation_sigma_deg" in sensor else ""
        notes.append(f"{name}: turned {angle:.3f}°{sigma}, time offset {sensor['time_offset'] * 1e3:+.3f} ms "
                     f"({sensor['source']}), weight {sensor['gyro_weight']:.2f}" +
                     (f"; {sensor['note']}" if "note" in sensor else ""))
    for name, sensor in info["sensors"].items():
        if sensor["dropped"]:
            spans = ", ".join(f"{a:.2f}–{b:.2f}" for a, b in sensor["dropped"][:5])
            more = " …" if len(sensor["dropped"]) > 5 else ""
            notes.append(f"{name} dropped (disagrees with the others) at t = {spans}{more} s")
        if sensor["disagrees"]:
            spans = ", ".join(f"{a:.2f}–{b:.2f}" for a, b in sensor["disagrees"][:5])
            notes.append(f"{name} and the other sensor disagree at t = {spans} s (two sensors: no vote)")
    return recording, notes


def _followed(counts, source, stage, total):
    """``counts`` (rows fused) shown as progress, with the input's name put before a fusion error."""
    try:
        for done in counts:
            if hasattr(stage, "progress"):
                stage.progress(done, total)
            yield done
    except ImutoolError as exc:
        raise ImutoolError(_named(source, str(exc))) from None


def _fusion_notes(meta, use_mag) -> list:
    notes = []
    if not meta["mag"] and use_mag is not False:
        notes.append("no magnetometer in the recording: 6D fusion (heading is relative)")
    if meta["restarts"]:
        times = ", ".join(f"{t:.3f}" for t in meta["restarts"][:5])
        more = " …" if len(meta["restarts"]) > 5 else ""
        notes.append(f"{len(meta['restarts'])} gap(s) longer than {meta['restart_gap']:g} s: "
                     f"re-initialised at t = {times}{more} s")
    if meta["unknown"]:
        notes.append(f"{meta['unknown']} leading sample(s) without a usable accelerometer: orientation NaN")
    return notes


def fuse_task(source, dest, options, out_format=None, calibration=None, read_options=None) -> FileResult:
    """One file of :func:`fuse_many` (a task for a worker)."""
    def work(result):
        result.notes = fuse_file(source, dest, options=options, out_format=out_format, calibration=calibration,
                                 read_options=read_options)
    return guarded(source, dest, work)


def fuse_many(paths, out_dir, *, algorithm: str | None = None, params: dict | None = None, frame: str = "ned",
              mag: bool | None = None, restart_gap: float | None = None, calibration=None,
              out_format: str = "csv", read_options=None, client=None, jobs: int = 1, on_done=None) -> list:
    """Fuse each recording of ``paths`` into ``out_dir/NAME.csv`` (or ``.mcap``) → FileResults in input order.

    ``algorithm``, ``params``, ``frame`` (ned|enu), ``mag``, ``restart_gap`` (s) are :func:`imutool.fuse`'s;
    ``calibration`` a YAML path (read on each worker). ``client``: a ``dask.distributed.Client``.
    """
    from imutool.fusion import registry

    algo = registry.get(algorithm)
    given = dict(params or {})
    resolved = algo.resolve(given)
    options = {"algorithm": algo.name, "frame": frame, "mag": mag, "restart_gap": restart_gap,
               "params": {key: resolved[key] for key in given}}
    paths = [os.fspath(p) for p in paths]
    outputs = output_paths(paths, out_dir, "." + out_format)
    calls = [(src, dest, options, out_format, calibration, read_options) for src, dest in zip(paths, outputs)]
    return run_many(fuse_task, calls, client=client, jobs=jobs, on_done=on_done)


def info_task(source, read_options=None) -> FileResult:
    """One file of :func:`info_many`: its summary (:func:`imutool.summary.summarize`) as ``value``."""
    def work(result):
        from imutool.summary import summarize_file
        result.value = summarize_file(source, read_options)
    return guarded(source, None, work)


def info_many(paths, *, read_options=None, client=None, jobs: int = 1, on_done=None) -> list:
    """The summary of each recording of ``paths`` → FileResults (``value``: the summary dict)."""
    calls = [(os.fspath(p), read_options) for p in paths]
    return run_many(info_task, calls, client=client, jobs=jobs, on_done=on_done)


def fit_mag(raw, time, recording, name: str, *, unit: str = "uT", field_strength=None, model: str = "auto",
            force: bool = False, gravity: bool | None = None, imu_calibration=None):
    """``calibrate mag``'s fit of ``raw`` (M,3) at ``time`` (s): with the attitude (``gravity``; None: when
    ``recording`` has acc + gyr over the magnetometer's span and the sphere coverage is partial) or the plain
    ellipsoid. ``recording`` is None live; ``imu_calibration`` a YAML path applied before the attitude."""
    from imutool.calibration import mag as magcal
    from imutool.calibration import magfit

    if gravity:
        if recording is None or unit == "counts" or not magfit.has_attitude(recording):
            raise ImutoolError(f"{name}: --gravity needs a recording (not --port) in µT with accelerometer "
                               f"and gyroscope samples over the magnetometer's time span")
    elif gravity is None:
        gravity = (recording is not None and unit == "uT" and magfit.has_attitude(recording)
                   and magfit.is_partial(raw))
    if not gravity:
        fit = magcal.calibrate_mag(raw, field_strength=field_strength, time=time, model=model, unit=unit,
                                   force=force)
        if (recording is not None and not fit.verdict.accepted and not magfit.has_attitude(recording)
                and magfit.is_partial(raw)):
            magfit.note_no_attitude(fit)
        return fit
    from imutool.calibration.model import load_calibration
    from imutool.missing import drop_nan
    return magfit.calibrate_mag_gravity(
        drop_nan(recording, ("acc", "gyr"), name), field_strength=field_strength, model=model,
        calibration=load_calibration(imu_calibration) if imu_calibration else None)


def calibrate_mag_task(source, dest, fit_options, read_options=None) -> FileResult:
    """One file of :func:`calibrate_mag_many`: the magnetometer fit written to ``dest`` (YAML) unless rejected;
    ``value`` is the fit's quality with its verdict."""
    def work(result):
        import dataclasses

        from imutool.calibration.model import Calibration, save_calibration
        from imutool.formats import load
        from imutool.missing import drop_nan

        options = dataclasses.replace(read_options, require_time=False) if read_options else None
        recording = drop_nan(load(source, options), ("mag",), str(source))
        if not recording.has_mag:
            raise ImutoolError(f"{source}: the recording has no magnetometer samples")
        unit = "counts" if read_options is not None and read_options.mag_unit == "counts" else "uT"
        fit = fit_mag(recording.mag, recording.mag_time, recording, str(source), unit=unit, **fit_options)
        result.value = {**fit.quality, "verdict": fit.verdict.level, "reasons": list(fit.verdict.reasons)}
        if not fit.verdict.accepted and not fit_options["force"]:
            raise ImutoolError(f"magnetometer calibration rejected: {fit.verdict.summary()} "
                               "(--force writes it anyway)")
        save_calibration(Calibration(magnetometer=fit.calibration).with_device_ids(recording.meta), dest)
    return guarded(source, dest, work)


def calibrate_mag_many(paths, out_dir, *, field_strength: float | None = None, model: str = "auto",
                       force: bool = False, gravity: bool | None = None, imu_calibration=None, read_options=None,
                       client=None, jobs: int = 1, on_done=None) -> list:
    """Fit the magnetometer of each recording of ``paths`` into ``out_dir/NAME.yaml`` → FileResults
    (``gravity``, ``imu_calibration``: see :func:`fit_mag`)."""
    paths = [os.fspath(p) for p in paths]
    outputs = output_paths(paths, out_dir, ".yaml")
    fit_options = {"field_strength": field_strength, "model": model, "force": force, "gravity": gravity,
                   "imu_calibration": imu_calibration}
    calls = [(src, dest, fit_options, read_options) for src, dest in zip(paths, outputs)]
    return run_many(calibrate_mag_task, calls, client=client, jobs=jobs, on_done=on_done)
