"""Shared pieces of the CLI: error handling, stderr console, input/unit options, JSON output."""

from __future__ import annotations

import functools
import json
import os
import sys

import click

from imutool.errors import ImutoolError


def run_guarded(call, debug: bool = False):
    """Run a command; user errors become ``imutool: error: …`` on stderr and exit code 1,
    library warnings (skipped rows, truncated files) one ``imutool: warning: …`` line each."""
    if not debug:
        import warnings
        warnings.showwarning = _show_warning
    try:
        return call()
    except (click.ClickException, click.exceptions.Exit, click.Abort, SystemExit):
        raise
    except ImutoolError as exc:
        if debug:
            raise
        fail(str(exc))
    except BrokenPipeError:
        _silence_stdout()
        sys.exit(0)
    except KeyboardInterrupt:
        if debug:
            raise
        fail("interrupted")
    except (OSError, MemoryError) as exc:
        if debug:
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        fail(f"{where}{exc.strerror or exc}")


def _show_warning(message, category, filename, lineno, file=None, line=None):
    click.echo(f"imutool: warning: {message}", err=True)


def fail(message: str):
    """Print one error line to stderr and exit 1."""
    click.echo(f"imutool: error: {message}", err=True)
    sys.exit(1)


def _silence_stdout():
    """After a closed pipe: point stdout at /dev/null so the interpreter's final flush stays quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def console():
    """A rich console on stderr (plain, no colour or animation when stderr is not a terminal)."""
    from rich.console import Console
    return Console(stderr=True)


def print_json(obj) -> None:
    """One JSON object on stdout (numpy values converted)."""
    click.echo(json.dumps(obj, default=_json_default))


def _json_default(value):
    import numpy as np
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def parse_mapping(text: str | None, what: str = "--columns") -> dict:
    """``"time=t_ms,ax=AccX"`` -> ``{"time": "t_ms", "ax": "AccX"}``."""
    mapping = {}
    for item in filter(None, (part.strip() for part in (text or "").split(","))):
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise click.BadParameter(f"expected NAME=VALUE, got {item!r}", param_hint=what)
        mapping[key.strip()] = value.strip()
    return mapping


def input_options(command=None, *, require_time: bool = True):
    """Options for reading recordings (CSV column maps, units, rate, header; MCAP topics); adds
    ``read_options``. ``@input_options(require_time=False)``: a CSV without time or rate is read anyway
    (its time is the sample number), for commands that do not need time."""
    if command is None:
        return functools.partial(input_options, require_time=require_time)
    from imutool.units import unit_names  # light module, no numpy

    options = [
        click.option("--columns", metavar="MAP",
                     help="Foreign CSV column map, e.g. time=t_ms,ax=AccX,ay=AccY,az=AccZ,gx=GyrX,… "
                          "(with --no-header by position: mx=1,my=2,mz=3). Known dialects need none."),
        click.option("--time-unit", type=click.Choice(unit_names("time") + ["samples"]), default="s",
                     show_default=True, help="samples: a sample counter (packet numbers), timed by --rate."),
        click.option("--acc-unit", type=click.Choice(unit_names("acc")), default="m/s^2", show_default=True),
        click.option("--gyr-unit", type=click.Choice(unit_names("gyr")), default="rad/s", show_default=True),
        click.option("--mag-unit", type=click.Choice(unit_names("mag")), default="uT", show_default=True),
        click.option("--rate", type=click.FloatRange(min=0, min_open=True), metavar="HZ",
                     help="CSV sample rate, for a file without time column or with time in samples."),
        click.option("--no-header", is_flag=True, help="The CSV has no header row: --columns by position."),
        click.option("--skip-bad-rows", is_flag=True, help="Skip (and count) CSV rows that do not parse."),
        click.option("--imu-topic", metavar="TOPIC",
                     help="The IMU to read: a bag/MCAP sensor_msgs/Imu topic, a ULog topic[:instance] "
                          "(sensor_combined, sensor_accel:1), a DataFlash IMU, IMU2 or IMU:1."),
        click.option("--mag-topic", metavar="TOPIC",
                     help="The magnetometer: a MagneticField topic (default: the one next to the IMU), "
                          "ULog sensor_mag[:N] / vehicle_magnetometer, DataFlash MAG, MAG2 or MAG:1."),
    ]

    @functools.wraps(command)
    def wrapper(*args, columns, time_unit, acc_unit, gyr_unit, mag_unit, rate, no_header, skip_bad_rows,
                imu_topic, mag_topic, **kwargs):
        from imutool.formats import ReadOptions
        kwargs["read_options"] = ReadOptions(
            columns=parse_mapping(columns), time_unit=time_unit, acc_unit=acc_unit, gyr_unit=gyr_unit,
            mag_unit=mag_unit, skip_bad_rows=skip_bad_rows, imu_topic=imu_topic, mag_topic=mag_topic,
            rate=rate, no_header=no_header, require_time=require_time)
        return command(*args, **kwargs)

    for option in reversed(options):
        wrapper = option(wrapper)
    return wrapper
