"""``imutool fuse``: recordings (+ calibration) → orientation CSV or MCAP."""

from __future__ import annotations

import os
import sys

import click

from imutool.cli.common import input_options

LONG_FILE_BYTES = 16 << 20  # progress is shown for inputs this large …
LONG_SAMPLES = 200_000      # … or this long


def _params(values) -> dict:
    params = {}
    for item in values:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint="--param")
        params[key.strip()] = value.strip()
    return params


@click.command("fuse")
@click.argument("inputs", nargs=-1, metavar="INPUT...")
@click.option("-c", "--calibration", metavar="YAML", help="Calibration file applied before fusion.")
@click.option("-a", "--algorithm", metavar="NAME", help="Fusion algorithm (default: see --list).")
@click.option("-p", "--param", "params", multiple=True, metavar="KEY=VALUE", help="Algorithm parameter (repeatable).")
@click.option("--frame", type=click.Choice(["ned", "enu"]), default="ned", show_default=True,
              help="Earth frame of the output orientation.")
@click.option("--mag/--no-mag", "use_mag", default=None,
              help="--mag: require the magnetometer (9D; an error without one); --no-mag: ignore it (6D, heading "
                   "relative). Default: use it when the recording has one.")
@click.option("--restart-gap", type=float, metavar="S",
              help="A gap longer than this re-initialises the filter (default: 0.5 s or 10 sample periods).")
@click.option("-o", "--output", default="-", show_default=True, metavar="OUT",
              help="Output file (.csv or .mcap), '-' for stdout, or a directory DIR/ (one file per input).")
@click.option("--format", "out_format", type=click.Choice(["csv", "mcap"]),
              help="Output format for stdout and directories (default csv; files: from the suffix).")
@click.option("-j", "--jobs", type=click.IntRange(1), help="Inputs processed in parallel (default: CPU count).")
@click.option("--imus", metavar="all|A,B,…",
              help="Fuse several IMUs of the input (MCAP topics /imu0/…, DataFlash IMU, IMU2) into one virtual IMU "
                   "in the first one's frame: aligned, noise-weighted, a disagreeing one dropped (docs/multi.md).")
@click.option("--list", "list_only", is_flag=True, help="List the algorithms and their parameters, then exit.")
@input_options
def command(inputs, calibration, algorithm, params, frame, use_mag, restart_gap, output, out_format, jobs, imus,
            list_only, read_options):
    """Fuse recordings into orientation (time,qw,qx,qy,qz,roll,pitch,yaw).

    \b
    Examples:
      imutool fuse run.mcap | head                      CSV on stdout (default algorithm)
      imutool fuse run.mcap -c cal.yaml -a madgwick -p beta=0.05 -o ori.csv
      imutool fuse run.mcap --frame enu -o ori.mcap     /imu/data + /tf for Foxglove
      imutool fuse a.mcap b.mcap c.csv -o out/          in parallel, out/a.csv, out/b.csv, out/c.csv
      imutool fuse rig.mcap --imus all -c rig.yaml      several IMUs as one virtual IMU
      imutool fuse --list                               algorithms, parameters, defaults
    """
    from imutool.errors import ImutoolError
    from imutool.fusion import registry

    if list_only:
        click.echo(_listing(registry.algorithms()), nl=False)
        return
    if not inputs:
        raise click.UsageError("give at least one INPUT (or --list)")
    if restart_gap is not None and restart_gap <= 0:
        raise click.BadParameter("must be positive seconds", param_hint="--restart-gap")
    algo = registry.get(algorithm)
    # fuse()'s own options; the parameters given (checked here) go in options["params"], so that a
    # calibration's noise section can set the others
    given = _params(params)
    resolved = algo.resolve(given)
    options = {"algorithm": algo.name, "frame": frame, "mag": use_mag, "restart_gap": restart_gap,
               "params": {key: resolved[key] for key in given}}
    if imus:
        options["imus"] = None if imus.strip() == "all" else [name.strip() for name in imus.split(",")]
    if calibration and imus:
        from imutool.multi import load_rig_calibration
        load_rig_calibration(calibration)   # validate once, before any work
    elif calibration:
        from imutool.calibration.model import load_calibration
        load_calibration(calibration)  # validate once, before any work
    if "-" in inputs and len(inputs) > 1:
        raise ImutoolError("stdin ('-') can only be fused alone")
    jobs_list = _outputs(inputs, output, out_format)
    from imutool.cli.common import console

    if len(jobs_list) == 1:
        source, dest = jobs_list[0]
        notes = _fuse_one(source, dest, out_format, calibration, read_options, options, _Stages(source))
        if notes:   # rich only when there is something to print (its import is ~20 ms of start-up)
            _print_notes(console(), source, notes)
        return
    _run_parallel(console(), jobs_list, out_format, calibration, read_options, options, jobs)


def _outputs(inputs, output, out_format) -> list[tuple[str, str]]:
    """(input, output) pairs; several inputs need ``-o DIR/``."""
    from imutool.errors import ImutoolError

    is_dir = output.endswith(os.sep) or os.path.isdir(output)
    if not is_dir:
        if len(inputs) > 1:
            raise ImutoolError(f"{len(inputs)} inputs need an output directory: -o DIR/")
        return [(inputs[0], output)]
    os.makedirs(output, exist_ok=True)
    suffix = "." + (out_format or "csv")
    pairs, seen = [], {}
    for source in inputs:
        stem = "stdin" if source == "-" else os.path.splitext(os.path.basename(source))[0]
        dest = os.path.join(output, stem + suffix)
        if dest in seen:
            raise ImutoolError(f"{source} and {seen[dest]} would both be written to {dest}")
        seen[dest] = source
        pairs.append((source, dest))
    return pairs


def _maybe_terminal() -> bool:
    """Whether rich may take stderr for a terminal (checked without importing rich)."""
    return sys.stderr.isatty() or os.environ.get("TTY_COMPATIBLE") == "1" or bool(os.environ.get("FORCE_COLOR"))


class _Stages:
    """Progress on stderr, only on a terminal and for long files: reading (a pulsing bar), then fusing and
    writing (a bar of the rows done)."""

    def __init__(self, name):
        self.con, self.name, self.bar, self.task = None, name, None, None

    def __call__(self, stage, long: bool):
        if not long or not _maybe_terminal():
            return
        if self.con is None:
            from imutool.cli.common import console
            self.con = console()
        if not self.con.is_terminal:
            return
        if self.bar is None:
            from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn
            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), TaskProgressColumn(),
                                TimeElapsedColumn(), console=self.con, transient=True)
            self.bar.start()
            self.task = self.bar.add_task(f"{self.name}: {stage}", total=None)
        else:
            self.bar.update(self.task, description=f"{self.name}: {stage}")

    def progress(self, done: int, total: int):
        if self.bar is not None:
            self.bar.update(self.task, completed=done, total=total)

    def done(self):
        if self.bar is not None:
            self.bar.stop()


def _fuse_one(source, dest, out_format, calibration, read_options, options, stage=None) -> list[str]:
    """Read, fuse and write one input; returns notes for the user (gaps, 6D, unknown rows)."""
    from imutool import formats
    from imutool.errors import ImutoolError
    from imutool.fusion import start

    stage = stage or (lambda *a, **k: None)
    try:
        stage("reading", os.path.isfile(source) and os.path.getsize(source) > LONG_FILE_BYTES)
        notes = []
        if "imus" in options:
            recording, notes = _virtual(source, read_options, options["imus"], calibration)
            calibration = None          # each sensor's own is applied
        else:
            recording = formats.load(source, read_options)
        stage("fusing and writing", len(recording) >= LONG_SAMPLES)
        try:
            own = {key: value for key, value in options.items() if key not in ("params", "imus")}
            run = start(recording, calibration=calibration, **own, **options["params"])
        except ImutoolError as exc:
            raise ImutoolError(f"{source}: {exc}") from None
        ori = run.orientation
        # the filter runs in a thread while the rows it has finished are written
        formats.save_orientation(ori, dest, ready=_followed(run.in_background(), source, stage, len(ori)),
                                 recording=recording, **({"format": out_format} if out_format else {}))
    finally:
        if hasattr(stage, "done"):
            stage.done()
    if not ori.meta["mag"] and options["mag"] is not False:
        notes.append("no magnetometer in the recording: 6D fusion (heading is relative)")
    if ori.meta["restarts"]:
        times = ", ".join(f"{t:.3f}" for t in ori.meta["restarts"][:5])
        more = " …" if len(ori.meta["restarts"]) > 5 else ""
        notes.append(f"{len(ori.meta['restarts'])} gap(s) longer than {ori.meta['restart_gap']:g} s: "
                     f"re-initialised at t = {times}{more} s")
    if ori.meta["unknown"]:
        notes.append(f"{ori.meta['unknown']} leading sample(s) without a usable accelerometer: orientation NaN")
    return notes


def _virtual(source, read_options, names, calibration):
    """The virtual IMU of the input's sensors ``names`` (None: all) and notes: extrinsics, drops."""
    import numpy as np

    from imutool.errors import ImutoolError
    from imutool.multi import virtual_imu
    from imutool.rig import load_rig

    try:
        recording = virtual_imu(load_rig(source, read_options), calibration, names)
    except ImutoolError as exc:
        raise ImutoolError(f"{source}: {exc}") from None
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
    from imutool.errors import ImutoolError
    try:
        for done in counts:
            if hasattr(stage, "progress"):
                stage.progress(done, total)
            yield done
    except ImutoolError as exc:
        raise ImutoolError(f"{source}: {exc}") from None


def _worker(source, dest, out_format, calibration, read_options, options):
    from imutool.errors import ImutoolError
    try:
        return _fuse_one(source, dest, out_format, calibration, read_options, options), None
    except ImutoolError as exc:
        return None, str(exc)
    except OSError as exc:
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return None, f"{where}{exc.strerror or exc}"


def _run_parallel(con, pairs, out_format, calibration, read_options, options, jobs):
    import concurrent.futures as cf
    import multiprocessing

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from imutool.errors import ImutoolError

    workers = min(jobs or os.cpu_count() or 1, len(pairs))
    failed = 0
    with cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
        futures = {pool.submit(_worker, s, d, out_format, calibration, read_options, options): (s, d)
                   for s, d in pairs}
        columns = (TextColumn("fusing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
        with Progress(*columns, console=con, disable=not con.is_terminal, transient=True) as progress:
            task = progress.add_task("fuse", total=len(pairs))
            for future in cf.as_completed(futures):
                source, dest = futures[future]
                notes, error = future.result()
                if error:
                    failed += 1
                    con.print(f"imutool: error: {error}", markup=False, highlight=False)
                else:
                    _print_notes(con, source, notes)
                progress.advance(task)
    if failed:
        raise ImutoolError(f"{failed} of {len(pairs)} inputs failed")


def _print_notes(con, source, notes):
    for note in notes:
        con.print(f"note: {source}: {note}", markup=False, highlight=False)


def _listing(table) -> str:
    from imutool.fusion import registry

    lines = [f"default: {registry.why_default()}", ""]
    for name, algo in table.items():
        default = "  (default)" if name == registry.default() else ""
        lines.append(f"{name}{default}  [{algo.frame.upper()} native{', needs mag' if algo.needs_mag else ''}]")
        lines.append(f"    {algo.doc}")
        for key, param in algo.params.items():
            rng = f" {'|'.join(param.choices)}" if param.choices else (
                f" [{param.low:g}, {param.high:g}]" if param.low is not None else "")
            lines.append(f"    --param {key}={param.default}{rng}  {param.doc}")
        lines.append("")
    return "\n".join(lines)
