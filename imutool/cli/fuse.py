"""``imutool fuse``: recordings (+ calibration) → orientation CSV or MCAP."""

from __future__ import annotations

import os
import sys

import click

from imutool.cli.common import input_options
from imutool.cli.many import scheduler_options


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
@scheduler_options
@click.option("--json", "as_json", is_flag=True, help="Several inputs: print the per-file results as JSON.")
@click.option("--list", "list_only", is_flag=True, help="List the algorithms and their parameters, then exit.")
@input_options
def command(inputs, calibration, algorithm, params, frame, use_mag, restart_gap, output, out_format, jobs, imus,
            scheduler, workers, as_json, list_only, read_options):
    """Fuse recordings into orientation (time,qw,qx,qy,qz,roll,pitch,yaw).

    \b
    Examples:
      imutool fuse run.mcap | head                      CSV on stdout (default algorithm)
      imutool fuse run.mcap -c cal.yaml -a madgwick -p beta=0.05 -o ori.csv
      imutool fuse run.mcap --frame enu -o ori.mcap     /imu/data + /tf for Foxglove
      imutool fuse a.mcap b.mcap c.csv -o out/          in parallel, out/a.csv, out/b.csv, out/c.csv
      imutool fuse rig.mcap --imus all -c rig.yaml      several IMUs as one virtual IMU
      imutool fuse logs/*.mcap -o out/ --scheduler tcp://head:8786     one Dask task per file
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
    if "-" in inputs and (len(inputs) > 1 or scheduler):
        raise ImutoolError("stdin ('-') can only be fused alone, without --scheduler")
    pairs = _outputs(inputs, output, out_format)
    from imutool import batch
    from imutool.cli.common import console

    if len(pairs) == 1 and scheduler is None and not as_json:
        (source, dest), stage = pairs[0], _Stages(pairs[0][0])
        try:
            notes = batch.fuse_file(source, dest, options=options, out_format=out_format, calibration=calibration,
                                    read_options=read_options, stage=stage)
        finally:
            stage.done()
        if notes:   # rich only when there is something to print (its import is ~20 ms of start-up)
            _print_notes(console(), source, notes)
        return
    from imutool.cli.many import run_batch

    calls = [(source, dest, options, out_format, calibration, read_options) for source, dest in pairs]
    run_batch("fusing", lambda **how: batch.run_many(batch.fuse_task, calls, **how), len(calls),
              scheduler=scheduler, workers=workers, jobs=jobs or os.cpu_count() or 1, as_json=as_json,
              columns=[("output", lambda result: result.output)])


def _outputs(inputs, output, out_format) -> list[tuple[str, str]]:
    """(input, output) pairs; several inputs need ``-o DIR/``."""
    from imutool.batch import output_paths
    from imutool.errors import ImutoolError

    if not (output.endswith(os.sep) or os.path.isdir(output)):
        if len(inputs) > 1:
            raise ImutoolError(f"{len(inputs)} inputs need an output directory: -o DIR/")
        return [(inputs[0], output)]
    return list(zip(inputs, output_paths(inputs, output, "." + (out_format or "csv"))))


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
