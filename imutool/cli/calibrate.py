"""``imutool calibrate accel|mag|gyro``: calibrate from a recording or live from a device (--port)."""

from __future__ import annotations

import functools

import click

from imutool.cli.common import input_options
from imutool.cli.many import scheduler_options


def _source_options(command=None, *, many: bool = False):
    """INPUT or --port (+ --baud, --protocol), -o, --json. ``many``: INPUT... (``inputs``, with -o DIR/ and
    --scheduler for several) instead of one ``input``."""
    if command is None:
        return functools.partial(_source_options, many=many)
    options = [
        click.argument("inputs", nargs=-1, metavar="[INPUT...]") if many else
        click.argument("input", required=False, metavar="[INPUT]"),
        click.option("--port", "-p", metavar="PORT", help="Calibrate live from this serial device instead."),
        click.option("--baud", type=int, default=115200, show_default=True, help="Serial baud rate (--port)."),
        click.option("--protocol", default="auto", show_default=True, help="Wire protocol (--port)."),
        click.option("-o", "--output", metavar="CAL.yaml", type=click.Path(dir_okay=many),
                     help="Calibration file to write (other sections in it are kept). Default: YAML on stdout."
                          + (" Several inputs: a directory DIR/ (DIR/NAME.yaml each)." if many else "")),
        click.option("--force", is_flag=True, help="Write the calibration even when the verdict is poor."),
        click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object on stdout."),
    ]

    @functools.wraps(command)
    def wrapper(*args, port, **kwargs):
        given = kwargs["inputs"] if many else kwargs["input"] is not None
        if bool(given) == (port is not None):
            raise click.UsageError("give either a recording INPUT or --port (not both)")
        return command(*args, port=port, **kwargs)

    if many:
        wrapper = scheduler_options(wrapper)
    for option in reversed(options):
        wrapper = option(wrapper)
    return input_options(wrapper)


@click.group(name="calibrate")
def command():
    """Calibrate accelerometer, magnetometer, gyroscope (or accelerometer + gyroscope together: imu)
    or the sensor noise into a calibration YAML.

    \b
    Examples:
      imutool calibrate mag sample_data/mag-dance.mcap -o cal.yaml --plot mag.png
      imutool calibrate accel sample_data/six-pose.mcap -o cal.yaml --method multi-pose
      imutool calibrate gyro still.csv -o cal.yaml
      imutool calibrate imu poses.mcap -o cal.yaml
      imutool calibrate noise still-2h.mcap -o cal.yaml --plot allan.png
      imutool calibrate mag --port /dev/ttyACM0 -o cal.yaml
    """


@command.command("mag")
@_source_options(many=True)
@click.option("--field-strength", type=float, metavar="µT",
              help="Local field strength (µT): scale the soft iron to it. Default: the fitted field.")
@click.option("--model", type=click.Choice(["auto", "full", "diagonal", "hard-iron"]), default="auto",
              show_default=True, help="Soft-iron model; auto picks what the coverage supports.")
@click.option("--plot", metavar="OUT.png", type=click.Path(dir_okay=False),
              help="Write a PNG of raw vs corrected samples (needs the 'plot' extra).")
@click.option("--coverage", "target", type=click.FloatRange(1, 100), default=80.0, show_default=True,
              help="Live: stop when this percent of the sphere is covered.")
@click.option("--gravity/--no-gravity", default=None,
              help="Fit with the attitude from the gyroscope + accelerometer (the earth field fixed in the world "
                   "frame: vehicle compasses, yaw + small tilt). Default: on when the recording has them and the "
                   "sphere coverage is partial.")
@click.option("-c", "--calibration", "imu_calibration", metavar="CAL.yaml", type=click.Path(dir_okay=False),
              help="--gravity: accelerometer and gyroscope calibration applied before the attitude is fused "
                   "(from 'calibrate imu'; an uncalibrated accelerometer limits the fit to about a degree).")
def mag(inputs, port, baud, protocol, output, force, as_json, scheduler, workers, read_options, field_strength, model,
        plot, target, gravity, imu_calibration):
    """Fit magnetometer hard iron and soft iron (ellipsoid fit with outlier rejection).

    Raw-count magnetometers (QMC5883L, HMC5883L logs): --mag-unit counts --field-strength µT fits in counts
    and scales the soft iron so the corrected field is in µT (the hard iron stays in counts).

    Vehicles (car, boat, aircraft: all headings, ±20–25° tilt) cannot be turned over: --gravity uses the
    attitude of a 6D fusion so the earth field's norm and dip are fixed (automatic for such recordings).

    \b
    Examples:
      imutool calibrate mag rec.mcap -o cal.yaml
      imutool calibrate mag rec.csv --field-strength 48.5 --plot mag.png --json
      imutool calibrate mag qmc5883l.csv --mag-unit counts --field-strength 48.5
      imutool calibrate mag flight.ulg --gravity -o cal.yaml
      imutool calibrate mag drive.mcap --gravity -c imu.yaml -o cal.yaml
      imutool calibrate mag fleet/*.mcap -o cals/ --scheduler local     cals/NAME.yaml for each input
    """
    from imutool.batch import fit_mag
    from imutool.calibration import mag as magcal
    from imutool.calibration import subset
    from imutool.calibration.model import Calibration
    from imutool.errors import ImutoolError

    if field_strength is not None:
        magcal._check_given_field(field_strength)
    if scheduler and port:
        raise click.UsageError("--scheduler runs recording INPUTs, not --port")
    if len(inputs) > 1 or scheduler:
        return _mag_many(inputs, output, force, as_json, scheduler, workers, read_options, field_strength, model,
                         plot, gravity, imu_calibration)
    input = inputs[0] if inputs else None
    options = {"unit": "counts" if read_options.mag_unit == "counts" else "uT", "field_strength": field_strength,
               "model": model, "force": force, "gravity": gravity}
    recording = None      # (a file fitted streamed has no Recording: no device ids from it)
    streamed = None if input is None else subset.fit_file(input, read_options, **options)   # a direction subset
    if streamed is None:
        if input is not None:
            recording = _load(input, read_options, ("mag",), need_time=False)
            if not recording.has_mag:
                raise ImutoolError(f"{input}: the recording has no magnetometer samples")
            raw, time = recording.mag, recording.mag_time
        else:
            raw, time = _live_mag(port, baud, protocol, read_options, target)
        streamed = subset.fit_samples(raw, time, recording, str(input or port), **options)
    if streamed is not None:
        fit, raw = streamed
    else:
        fit = fit_mag(raw, time, recording, str(input or port), imu_calibration=imu_calibration, **options)
    cal = fit.calibration
    if plot:
        from imutool.calibration.plot import plot_mag
        plot_mag(raw, cal, fit.inliers, plot)
    _finish("magnetometer", Calibration(magnetometer=cal), fit.verdict, output, force, as_json, _mag_rows(cal),
            recording)


def _mag_many(inputs, output, force, as_json, scheduler, workers, read_options, field_strength, model, plot, gravity,
              imu_calibration):
    """Several recordings (or --scheduler): DIR/NAME.yaml for each, a table of the fits."""
    import os

    from imutool import batch
    from imutool.cli.many import run_batch
    from imutool.errors import ImutoolError

    if not output or not (output.endswith(os.sep) or os.path.isdir(output)):
        raise ImutoolError("several inputs (or --scheduler) need an output directory: -o DIR/")
    if plot or "-" in inputs:
        raise ImutoolError("--plot and stdin ('-') take a single INPUT, without --scheduler")
    columns = [("output", lambda r: r.output), ("model", lambda r: r.value["model"]),
               ("rms %", lambda r: f"{r.value['residual_rms_percent']:.2f}"),
               ("coverage %", lambda r: f"{r.value['coverage_percent']:.0f}"), ("verdict", lambda r: r.value["verdict"])]
    run_batch("calibrating", lambda **how: batch.calibrate_mag_many(
        inputs, output, field_strength=field_strength, model=model, force=force, gravity=gravity,
        imu_calibration=imu_calibration, read_options=read_options, **how),
        len(inputs), scheduler=scheduler, workers=workers, as_json=as_json, columns=columns)


@command.command("accel")
@_source_options
@click.option("--method", type=click.Choice(["six-pose", "multi-pose", "multi-pose-symmetric"]), default="six-pose",
              show_default=True, help="six-pose: per-axis offset and scale; multi-pose: offset, scale and "
              "misalignment (lower-triangular matrix, imu_tk convention) from ≥ 9 poses; multi-pose-symmetric: "
              "the older symmetric matrix.")
@click.option("--gravity", type=float, default=9.80665, show_default=True, help="Local gravity, m/s².")
@click.option("--hold", type=float, default=1.5, show_default=True, help="Seconds a pose must be held still.")
def accel(input, port, baud, protocol, output, force, as_json, read_options, method, gravity, hold):
    """Fit accelerometer offset and scale (six-pose) or offset + 3×3 matrix (multi-pose).

    From a recording the still poses and faces are found automatically. Live, the guide shows which
    faces are still needed and captures each one when the device has been still for --hold seconds.

    \b
    Examples:
      imutool calibrate accel six-pose.mcap -o cal.yaml
      imutool calibrate accel --port /dev/ttyUSB0 --method multi-pose -o cal.yaml
    """
    from imutool.calibration import accel as accelcal
    from imutool.calibration.model import Calibration

    recording = None
    poses = None if input is None else accelcal.find_poses_file(input, read_options, min(hold, 1.0))   # large
    if poses is not None:
        fit = accelcal.calibrate(None, method=method, gravity=gravity, poses=poses)
    elif input is not None:
        recording = _load(input, read_options, ("acc",))
        fit = accelcal.calibrate(recording, method=method, gravity=gravity, min_duration=min(hold, 1.0))
    else:
        fit = _live_accel(port, baud, protocol, read_options, method, gravity, hold)
    cal = fit.calibration
    rows = [("method", cal.method), ("offset m/s²", _vec(cal.offset)), ("matrix", _mat(cal.matrix)),
            ("poses", str(cal.quality["poses"])), ("residual rms m/s²", f"{cal.quality['residual_rms']:.4f}")]
    _finish("accelerometer", Calibration(accelerometer=cal), fit.verdict, output, force, as_json, rows, recording)


@command.command("gyro")
@_source_options
@click.option("--duration", type=float, default=5.0, show_default=True,
              help="Live: seconds of stillness to average.")
def gyro(input, port, baud, protocol, output, force, as_json, read_options, duration):
    """Gyroscope bias and noise from a still period (refused when the device moved).

    \b
    Examples:
      imutool calibrate gyro still.mcap -o cal.yaml
      imutool calibrate gyro --port /dev/ttyACM0 --duration 10 -o cal.yaml
    """
    from imutool.calibration import gyro as gyrocal
    from imutool.calibration.model import Calibration

    recording = None
    fit = None if input is None else gyrocal.calibrate_file(input, read_options)     # a large file, streamed
    if fit is None and input is not None:
        recording = _load(input, read_options, ("acc", "gyr"))
        fit = gyrocal.calibrate(recording)
    elif input is None:
        fit = _live_gyro(port, baud, protocol, read_options, duration)
    cal = fit.calibration
    rows = [("offset rad/s", _vec(cal.offset, 6)), ("noise std rad/s", _vec(cal.quality["noise_std"], 6)),
            ("still period", f"{cal.quality['t0']:.1f}–{cal.quality['t1']:.1f} s ({cal.quality['samples']} samples)")]
    _finish("gyroscope", Calibration(gyroscope=cal), fit.verdict, output, force, as_json, rows, recording)


@command.command("imu")
@_source_options
@click.option("--gravity", type=float, default=9.80665, show_default=True, help="Local gravity, m/s².")
@click.option("--hold", type=float, default=1.5, show_default=True, help="Seconds a pose must be held still.")
@click.option("--poses", "target", type=click.IntRange(12, 100), default=20, show_default=True,
              help="Live: still poses to collect.")
def imu(input, port, baud, protocol, output, force, as_json, read_options, gravity, hold, target):
    """Accelerometer and gyroscope from one recording of ≥ 12 still poses with hand rotations between them.

    The accelerometer gets offset, scale and misalignment (multi-pose, imu_tk frame); the gyroscope gets
    its bias from the still poses and its scale and misalignment from the rotations between them
    (Tedaldi et al. 2014 / imu_tk). Hold each pose still for 2 s, then rotate to a new face or tilt.
    Live (--port), the guide says when to hold still and when to rotate.

    \b
    Examples:
      imutool simulate six-pose --poses 20 --gyro-scale 1.02,0.98,1.01 -o poses.mcap
      imutool calibrate imu poses.mcap -o cal.yaml
      imutool calibrate imu --port /dev/ttyACM0 --poses 20 -o cal.yaml
    """
    from imutool.calibration import imu as imucal
    from imutool.calibration.model import Calibration

    if input is not None:
        recording = _load(input, read_options, ("acc", "gyr"))
    else:
        recording = _live_imu(port, baud, protocol, read_options, hold, target)
    fit = imucal.calibrate(recording, gravity=gravity, min_duration=min(hold, 1.0))
    acc, gyr = fit.accel.calibration, fit.gyro.calibration
    rows = [("accelerometer offset m/s²", _vec(acc.offset)), ("accelerometer matrix", _mat(acc.matrix)),
            ("gyroscope offset rad/s", _vec(gyr.offset, 6)), ("gyroscope matrix", _mat(gyr.matrix)),
            ("poses / rotations", f"{gyr.quality['poses']} / {gyr.quality['rotations']}"),
            ("residuals", f"{acc.quality['residual_rms']:.4f} m/s², {gyr.quality['residual_rms_deg']:.3f}°")]
    _finish("imu", Calibration(accelerometer=acc, gyroscope=gyr), fit.verdict, output, force, as_json, rows,
            recording)


@command.command("noise")
@click.argument("input", metavar="STILL")
@click.option("-o", "--output", metavar="CAL.yaml", type=click.Path(dir_okay=False),
              help="Calibration file to write (other sections in it are kept). Default: YAML on stdout.")
@click.option("--plot", metavar="OUT.png", type=click.Path(dir_okay=False),
              help="Write a PNG of the Allan deviation curves (needs the 'plot' extra).")
@click.option("--per-decade", type=click.IntRange(2, 50), default=10, show_default=True,
              help="Averaging times per decade of τ.")
@click.option("--force", is_flag=True, help="Write the result even when the verdict is poor.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object on stdout.")
@input_options
def noise(input, output, plot, per_decade, force, as_json, read_options):
    """Noise densities, random walks and bias instabilities from a long still recording (Allan deviation).

    Record the device lying still, untouched, at a steady temperature: an hour or more shows the
    random walk (a few minutes give the white noise only). The YAML gets a `noise` section;
    `imutool export --to kalibr` turns it into Kalibr's imu.yaml.

    \b
    Examples:
      imutool calibrate noise still-2h.mcap -o cal.yaml --plot allan.png
      imutool export cal.yaml --to kalibr -o imu.yaml
    """
    from imutool.calibration import noise as noisecal
    from imutool.calibration.model import Calibration

    fit = noisecal.characterise(_load(input, read_options, ("acc", "gyr")), per_decade=per_decade)
    cal = fit.calibration
    if plot:
        from imutool.calibration.plot import plot_allan
        plot_allan(fit.allan, cal, plot)
    rows = [("sample rate", f"{cal.sample_rate:.6g} Hz"), ("duration", f"{cal.quality['duration']:.0f} s")]
    for name in ("gyroscope", "accelerometer"):
        values = getattr(cal, name)
        if values is not None:
            rows += [(f"{name} {key.replace('_', ' ')}", _vec(values[key], 7)) for key in values]
    _finish("noise", Calibration(noise=cal), fit.verdict, output, force, as_json, rows)


# ----------------------------------------------------------------------------------------------- helpers

def _load(path, read_options, sensors, need_time=True):
    """The recording, without the samples in which ``sensors`` have NaN (dropped with a warning)."""
    import dataclasses

    from imutool.formats import load
    from imutool.missing import drop_nan
    if not need_time:
        read_options = dataclasses.replace(read_options, require_time=False)
    return drop_nan(load(path, read_options), sensors, "<stdin>" if path == "-" else str(path))


def _check_verdict(sensor, verdict, force):
    from imutool.errors import ImutoolError
    if not verdict.accepted and not force:
        raise ImutoolError(f"{sensor} calibration rejected: {verdict.summary()} (--force writes it anyway)")


def _finish(sensor, calibration, verdict, output, force, as_json, rows, recording=None):
    """Refuse a poor fit (unless --force), write/print the calibration, render the summary on stderr.

    ``sensor`` names the section; "imu" writes the accelerometer and gyroscope sections (JSON: both).
    ``recording``: the input, whose ``meta["device_ids"]`` go into ``sensor.device_ids``."""
    from imutool.calibration.model import save_calibration
    from imutool.cli.common import console, print_json

    _check_verdict(sensor, verdict, force)
    if recording is not None:
        calibration = calibration.with_device_ids(recording.meta)
    doc = calibration.to_dict()
    if output:
        save_calibration(calibration, output)
    elif not as_json:
        click.echo(calibration.to_yaml(), nl=False)
    if as_json:
        if sensor == "imu":
            body = {name: doc[name] for name in ("accelerometer", "gyroscope")}
            body["verdict"], body["reasons"] = verdict.level, list(verdict.reasons)
        else:
            body = doc[sensor]
        print_json({"sensor": sensor, **body, "output": output})
    out = console()
    if out.is_terminal:
        from rich.table import Table
        table = Table(title=f"{sensor} calibration", show_header=False)
        for name, value in rows:
            table.add_row(name, value)
        table.add_row("verdict", f"{verdict.level}: {verdict.summary()}")
        out.print(table)
    elif verdict.level != "good":
        click.echo(f"imutool: {sensor} {verdict.level}: {verdict.summary()}", err=True)


def _subset_row(said: dict) -> str:
    """How many samples a subset fit read and fitted, of those recorded."""
    read = said.get("read", said["recorded"])
    of = f"{read} read of {said['recorded']}" if read < said["recorded"] else f"of {said['recorded']}"
    sampled = "chunks" in said and read < said["recorded"]
    chunks = f", {said['chunks'][0]} of {said['chunks'][1]} chunks" if sampled else ""
    return f"{said['fitted']} {of} (direction subset{chunks}, polished on {said['cubes']} cube means)"


def _mag_rows(cal):
    q = cal.quality
    return [("model", q["model"]), ("hard iron µT", _vec(cal.hard_iron)), ("soft iron", _mat(cal.soft_iron)),
            ("field µT", f"{cal.field_strength:.2f} (fitted {q['fitted_field']:.2f})"),
            ("residual rms", f"{q['residual_rms_percent']:.2f} % of the field"),
            ("coverage", f"{q['coverage_percent']:.0f} % of the sphere"),
            ("outliers", f"{q['outliers']} of {q['samples']}"),
            *([("samples fitted", _subset_row(q["subset"]))] if "subset" in q else []),
            *_uncertainty_rows(q)]


def _uncertainty_rows(q):
    if q.get("method") != "gravity":
        return [("direction uncertainty", f"±{q['direction_std_deg']:.3f}°")]
    return [("method", f"gravity: attitude from {q['attitude']}"),
            ("headings / tilt", f"{q['yaw_span_deg']:.0f}° / ±{q['tilt_range_deg']:.0f}°"),
            ("dip", f"{q['dip_deg']:.2f}°"), ("heading uncertainty", f"±{q['heading_std_deg']:.3f}°"),
            ("condition", f"{q['condition']:.3g}")]


def _vec(values, digits=4):
    return "[" + ", ".join(f"{v:.{digits}f}" for v in values) + "]"


def _mat(matrix):
    return "\n".join(_vec(row) for row in matrix)


# ------------------------------------------------------------------------------------------------- live

def _open_stream(port, baud, protocol, read_options):
    try:
        from imutool.devices import stream
    except ImportError:
        from imutool.errors import ImutoolError
        raise ImutoolError("--port needs the devices module, which this build does not have") from None
    return stream(port, baud=baud, protocol=protocol, acc_unit=read_options.acc_unit,
                  gyr_unit=read_options.gyr_unit, mag_unit=None if read_options.mag_unit == "uT" else
                  read_options.mag_unit)


def _run_live(guide, port, baud, protocol, read_options):
    """Feed device batches to ``guide`` until it is done or Ctrl-C; render its status on stderr."""
    from rich.live import Live

    from imutool.cli.common import console

    out = console()
    with _open_stream(port, baud, protocol, read_options) as source, \
            Live(guide.render(), console=out, refresh_per_second=8, transient=False) as live:
        try:
            for batch in source:
                guide.feed(batch)
                live.update(guide.render())
                if guide.done:
                    break
        except KeyboardInterrupt:
            pass
    return guide


def _live_mag(port, baud, protocol, read_options, target):
    from imutool.calibration.live import MagGuide
    guide = _run_live(_Rendered(MagGuide(target=target)), port, baud, protocol, read_options)
    return guide.inner.samples()


def _live_accel(port, baud, protocol, read_options, method, gravity, hold):
    from imutool.calibration.live import AccelGuide
    guide = _run_live(_Rendered(AccelGuide(method=method, hold=hold)), port, baud, protocol, read_options)
    return guide.inner.result(gravity)


def _live_imu(port, baud, protocol, read_options, hold, target):
    from imutool.calibration.live import ImuGuide
    guide = _run_live(_Rendered(ImuGuide(hold=hold, target=target)), port, baud, protocol, read_options)
    return guide.inner.recording()


def _live_gyro(port, baud, protocol, read_options, duration):
    from imutool.calibration.live import GyroGuide
    guide = _run_live(_Rendered(GyroGuide(duration=duration)), port, baud, protocol, read_options)
    return guide.inner.result()


class _Rendered:
    """A live guide plus its rich rendering (the guide itself holds no printing)."""

    def __init__(self, inner):
        self.inner = inner

    @property
    def done(self):
        return self.inner.done

    def feed(self, batch):
        self.inner.feed(batch)

    def render(self):
        from rich.text import Text
        return Text("\n".join(self.inner.status_lines()))
