"""The ``imutool`` command line: a click group whose subcommands are imported only when used."""

from __future__ import annotations

import importlib
import os
import sys

# Set before numpy loads OpenBLAS: the command line's matrices are small (a 10-column least squares at
# most), and OpenBLAS's idle worker threads busy-wait after start-up, ~0.1 s of a core per run that the
# readers, filters and writers need on a small machine. A user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import click  # noqa: E402

#: name -> (module defining ``command``, one-line help shown by ``imutool --help`` without importing it)
COMMANDS = {
    "record": ("imutool.cli.record", "Record live serial IMU data to MCAP or CSV."),
    "calibrate": ("imutool.cli.calibrate", "Calibrate accelerometer, gyroscope, magnetometer, noise."),
    "fuse": ("imutool.cli.fuse", "Fuse a recording into orientation (CSV or MCAP)."),
    "simulate": ("imutool.cli.simulate", "Simulate a scenario with exact ground truth."),
    "info": ("imutool.cli.info", "Summarise a recording: rate, duration, gaps, channels."),
    "convert": ("imutool.cli.convert", "Convert a recording between CSV and MCAP."),
    "evaluate": ("imutool.cli.evaluate", "Compare an orientation estimate with ground truth."),
    "export": ("imutool.cli.export", "Export a calibration to ArduPilot, PX4, imu_calib, C or MotionCal."),
}


class LazyGroup(click.Group):
    """Imports a subcommand's module only when that subcommand runs; turns user errors into one line."""

    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        try:
            module = importlib.import_module(COMMANDS[name][0])
        except ModuleNotFoundError as exc:
            if exc.name != COMMANDS[name][0]:
                raise
            return None  # not built yet in this checkout
        return module.command

    def format_commands(self, ctx, formatter):
        rows = [(name, COMMANDS[name][1]) for name in self.list_commands(ctx)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def invoke(self, ctx):
        from imutool.cli.common import run_guarded
        return run_guarded(lambda: super(LazyGroup, self).invoke(ctx), debug=ctx.params.get("debug", False))


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show Python tracebacks for errors.")
@click.version_option(package_name="imutool")
def main(debug):
    """imutool — IMU recording, calibration and sensor fusion.

    \b
    Examples:
      imutool simulate figure8 --duration 30 -o run.mcap --truth truth.csv
      imutool info run.mcap
      imutool calibrate mag sample_data/mag-dance.mcap -o cal.yaml
      imutool fuse run.mcap -c cal.yaml -o orientation.csv
      imutool evaluate orientation.csv --truth truth.csv

    stdout carries data, stderr carries messages. Shell completion:
    eval "$(_IMUTOOL_COMPLETE=bash_source imutool)" (zsh_source, fish_source for other shells).
    """


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
