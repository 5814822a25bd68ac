"""``imutool record``: live serial IMU data to MCAP or CSV, with a live view on stderr."""

from __future__ import annotations

import os
import signal
import sys
import time

import click

from imutool.units import unit_names


def _complete_ports(ctx, param, incomplete):
    from click.shell_completion import CompletionItem

    from imutool.devices import list_ports
    return [CompletionItem(device, help=description) for device, description in list_ports()
            if device.startswith(incomplete)]


@click.command("record")
@click.option("--port", "-p", metavar="PORT", shell_complete=_complete_ports,
              help="Serial port, e.g. /dev/ttyUSB0 or COM3 (Tab completes the ports of this machine), "
                   "or a file of captured bytes to replay.")
@click.option("--baud", "-b", type=int, default=115200, show_default=True, help="Baud rate.")
@click.option("--protocol", type=click.Choice(["auto", "csv", "motioncal", "witmotion"]), default="auto",
              show_default=True, help="Wire protocol; auto decides from the first bytes and says what it chose.")
@click.option("--duration", "-d", type=click.FloatRange(min=0, min_open=True), metavar="S",
              help="Stop after S seconds (default: until Ctrl-C).")
@click.option("--output", "-o", default="-", show_default=True, metavar="FILE",
              help="rec.mcap, rec.csv, or - for CSV on stdout.")
@click.option("--columns", metavar="MAP",
              help="Text lines: which field is which, by header/label name or 1-based position, "
                   "e.g. time=1,ax=2,ay=3,az=4,gx=5,gy=6,gz=7.")
@click.option("--prefix", metavar="TEXT", help="Text lines: only lines starting with TEXT carry samples.")
@click.option("--time-unit", type=click.Choice(unit_names("time")), default="s", show_default=True,
              help="Text lines: unit of the device timestamp.")
@click.option("--acc-unit", type=click.Choice(unit_names("acc")), default="m/s^2", show_default=True)
@click.option("--gyr-unit", type=click.Choice(unit_names("gyr")), default="rad/s", show_default=True)
@click.option("--mag-unit", type=click.Choice(unit_names("mag")), default=None,
              help="Magnetometer unit [text: uT; WitMotion: what one count is, default mG].")
@click.option("--timeout", type=click.FloatRange(min=0, min_open=True), default=5.0, show_default=True,
              metavar="S", help="Give up when no valid sample arrives for S seconds (auto-detection: at most 3 s).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object on stdout.")
@click.option("--list-ports", is_flag=True, help="List the serial ports of this machine and exit.")
def command(port, baud, protocol, duration, output, columns, prefix, time_unit, acc_unit, gyr_unit, mag_unit,
            timeout, as_json, list_ports):
    """Record live serial IMU data to MCAP or CSV.

    Understands generic text lines (CSV, tab, space or label:value; 10 numbers = time, acc, gyr, mag;
    9 = acc, gyr, mag; 7 = time, acc, gyr; 6 = acc, gyr; an NMEA-style *hh checksum at the end is
    checked), PJRC MotionCal / Adafruit Raw: and Uni: lines, and WitMotion WT901 0x55 packets. Lines
    that disagree with the stream so far (line noise) are skipped and counted by reason.
    Ctrl-C, SIGTERM, --duration, a closed stdout pipe and an
    unplugged device all finish the file; the summary goes to stderr (stdout with --json).
    Exit code 0 when you or --duration ended it, 1 when the device failed.

    \b
    Examples:
      imutool record --port /dev/ttyUSB0 -o run.mcap
      imutool record --port /dev/ttyACM0 --protocol motioncal --duration 60 -o mag-dance.csv
      imutool record --port /dev/ttyUSB0 --baud 9600 --protocol witmotion -o wt901.mcap
      imutool record --port /dev/ttyUSB0 --columns time=1,ax=2,ay=3,az=4,gx=5,gy=6,gz=7 \\
          --time-unit ms --acc-unit g --gyr-unit deg/s -o run.csv
      imutool record --port /dev/ttyUSB0 | imutool info -
    """
    from imutool.cli.common import console, parse_mapping, print_json
    from imutool.devices import list_ports as ports, stream
    from imutool.devices.recorder import record

    if list_ports:
        found = ports()
        if as_json:
            print_json({"ports": [{"device": d, "description": text} for d, text in found]})
        else:
            for device, text in found:
                click.echo(f"{device}\t{text}")
        return
    if not port:
        raise click.UsageError("--port is required (imutool record --list-ports shows the ports)")
    if as_json and output == "-":
        raise click.UsageError("--json needs -o FILE: stdout already carries the recording")
    if output != "-":
        folder = os.path.dirname(os.path.abspath(output))
        if not os.path.isdir(folder):
            raise click.BadParameter(f"folder {folder} does not exist", param_hint="--output")

    _preload(output)       # import the writer now, not while the device's bytes pile up in the port
    source = stream(port, baud, protocol, columns=parse_mapping(columns), prefix=prefix, time_unit=time_unit,
                    acc_unit=acc_unit, gyr_unit=gyr_unit, mag_unit=mag_unit, timeout=timeout,
                    detect_seconds=min(3.0, timeout))
    err = console()
    stop_flag = {}
    previous = _catch_signals(stop_flag)
    data_on_terminal = output == "-" and sys.stdout.isatty()      # CSV rows would scroll through the view
    view = LiveView(err, port) if err.is_terminal and not data_on_terminal else None
    try:
        if view:
            view.start()
        result = record(source, output, duration=duration, stop=lambda: stop_flag.get("reason"),
                        on_batch=view.update if view else None)
    finally:
        if view:
            view.stop()
        _restore_signals(previous)

    if result.reason == "output closed":
        from imutool.cli.common import _silence_stdout
        _silence_stdout()
    err.print(_summary(result), markup=False, highlight=False, soft_wrap=True)
    if as_json:
        print_json(result.as_dict())
    if not result.clean:
        click.echo(f"imutool: error: {result.message}", err=True)
        sys.exit(1)


def _preload(output) -> None:
    import importlib

    from imutool.formats import format_of
    importlib.import_module("imutool.recording")     # numpy and the Recording model, used by every batch
    kind = format_of(output) if output != "-" else "csv"
    importlib.import_module(f"imutool.formats.{kind}")


def _catch_signals(flag: dict) -> dict:
    """SIGINT/SIGTERM set a stop reason (the loop finishes the file); a second Ctrl-C interrupts at once."""
    def handler(signum, frame):
        if signum == signal.SIGINT and flag.get("reason") == "interrupted":
            raise KeyboardInterrupt
        flag.setdefault("reason", "interrupted" if signum == signal.SIGINT else "terminated")

    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def _restore_signals(previous: dict) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _summary(result) -> str:
    rejected = ", ".join(f"{name} {count}" for name, count in sorted(result.rejected.items()))
    mag = f" ({result.mag_samples} with mag)" if result.mag_samples else ""
    return (f"recorded {result.samples} samples{mag} in {result.duration:.1f} s "
            f"[{result.protocol or 'protocol unknown'}] to {result.output}; "
            f"skipped {sum(result.rejected.values())}{f' ({rejected})' if rejected else ''}; "
            f"ended: {result.message}")


class LiveView:
    """The live rich table on stderr: rates, good and skipped counts, elapsed time, last values."""

    def __init__(self, console, port):
        from rich.live import Live
        self.port = port
        self.live = Live(console=console, refresh_per_second=4, transient=True)
        self.history = []      # (elapsed, samples, mag samples) over the last second
        self.shown = 0.0

    def start(self):
        self.live.start()

    def stop(self):
        self.live.stop()

    def update(self, batch, source):
        now = time.monotonic()
        stats = source.stats()
        self.history.append((stats["elapsed"], stats["samples"], stats["mag_samples"]))
        self.history = [h for h in self.history if h[0] >= stats["elapsed"] - 1.0]
        if len(batch):
            self.last = batch
        if now - self.shown < 0.25:
            return
        self.shown = now
        self.live.update(self._table(stats))

    def _table(self, stats):
        from rich.table import Table
        span = self.history[-1][0] - self.history[0][0]
        imu_rate = (self.history[-1][1] - self.history[0][1]) / span if span > 0 else 0.0
        mag_rate = (self.history[-1][2] - self.history[0][2]) / span if span > 0 else 0.0
        table = Table(title=f"imutool record — {self.port} [{stats['protocol'] or 'detecting…'}]",
                      show_header=False, box=None)
        table.add_row("elapsed", f"{stats['elapsed']:.1f} s")
        table.add_row("rate", f"IMU {imu_rate:.0f} Hz   mag {mag_rate:.0f} Hz")
        table.add_row("samples", f"{stats['samples']} good ({stats['mag_samples']} with mag)")
        rejected = stats["rejected"]
        table.add_row("skipped", f"{sum(rejected.values())}  "
                      + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))
        last = getattr(self, "last", None)
        if last is not None:
            table.add_row("acc m/s²", _vector(last.acc[-1]))
            table.add_row("gyr rad/s", _vector(last.gyr[-1]))
            if last.has_mag:
                table.add_row("mag µT", _vector(last.mag[-1]))
        table.add_row("", "Ctrl-C stops and finishes the file")
        return table


def _vector(values) -> str:
    return "  ".join(f"{v:+9.3f}" for v in values)
