"""`imutool simulate`: a scenario with exact ground truth, written as a recording (+ truth files)."""

from __future__ import annotations

import click

#: kept in step with imutool.simulate.SCENARIOS (a test checks), so --help needs no numpy
SCENARIO_NAMES = ("static", "six-pose", "mag-dance", "figure8", "random", "walk")


class Numbers(click.ParamType):
    """Comma-separated floats: one number or exactly one of ``counts`` numbers."""

    name = "numbers"

    def __init__(self, *counts):
        self.counts = counts

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            numbers = tuple(float(part) for part in str(value).split(","))
        except ValueError:
            self.fail(f"expected numbers separated by commas, got {value!r}", param, ctx)
        if len(numbers) not in (1, *self.counts):
            want = " or ".join(str(c) for c in (1, *self.counts))
            self.fail(f"expected {want} numbers, got {len(numbers)}", param, ctx)
        return numbers


class Gap(click.ParamType):
    name = "start:end"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            start, end = (float(v) for v in str(value).split(":"))
            return start, end
        except ValueError:
            self.fail(f"expected START:END in seconds, e.g. 12.5:14; got {value!r}", param, ctx)


#: --mag-disturbance words (the rest are START:END:N,E,D windows) and --preset names; kept in step with
#: imutool.simulate.sensors.PRESETS (a test checks)
DISTURBANCE_WORDS = ("attached", "indoor")
PRESET_NAMES = ("uncalibrated-mag", "gyro-drift")


class Disturbance(click.ParamType):
    name = "attached|indoor|start:end:N,E,D"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple) or value in DISTURBANCE_WORDS:
            return value
        try:
            start, end, vector = str(value).split(":")
            north, east, down = (float(v) for v in vector.split(","))
            return float(start), float(end), (north, east, down)
        except ValueError:
            self.fail(f"expected attached, indoor or START:END:NORTH,EAST,DOWN (s, s, µT), e.g. 10:15:0,20,0; "
                      f"got {value!r}", param, ctx)


def _soft_iron(numbers):
    """1 number: k·I; 3: diagonal; 6: xx,yy,zz,xy,xz,yz; 9: row-major."""
    import numpy as np

    if len(numbers) == 1:
        return np.eye(3) * numbers[0]
    if len(numbers) == 3:
        return np.diag(numbers)
    if len(numbers) == 6:
        xx, yy, zz, xy, xz, yz = numbers
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
    return np.reshape(numbers, (3, 3))


#: CLI option name -> (SensorErrors field, parameter type, help)
ERROR_OPTIONS = {
    "acc_offset": ("acc_offset", Numbers(3), "Accelerometer offset, m/s² (X,Y,Z or one value)."),
    "acc_scale": ("acc_scale", Numbers(3), "Accelerometer sensitivity per axis (1 = perfect)."),
    "acc_misalignment_deg": ("acc_misalignment_deg", Numbers(3),
                             "Axis misalignment, °: one angle θ (triangular: every pair θ off "
                             "orthogonal); three = xy,xz,yz."),
    "acc_misalignment_shape": ("acc_misalignment_shape", click.Choice(["triangular", "symmetric"]),
                               "triangular (imu_tk: body x = accelerometer x, y in its x–y plane; default) "
                               "or symmetric."),
    "acc_noise": ("acc_noise_density", float, "Accelerometer noise density, m/s²/√Hz."),
    "acc_bias_walk": ("acc_bias_walk", float, "Accelerometer offset random walk, m/s²/√s."),
    "gyro_bias": ("gyro_bias", Numbers(3), "Gyroscope bias at t=0, rad/s (X,Y,Z or one value)."),
    "gyro_bias_walk": ("gyro_bias_walk", float, "Gyroscope bias random walk, rad/s/√s."),
    "gyro_noise": ("gyro_noise_density", float, "Gyroscope noise density, rad/s/√Hz."),
    "gyro_scale": ("gyro_scale", Numbers(3), "Gyroscope sensitivity per axis (1 = perfect)."),
    "gyro_misalignment_deg": ("gyro_misalignment_deg", Numbers(6),
                              "Gyroscope axis misalignment, °: one angle tilts every axis; six = "
                              "xy,xz,yx,yz,zx,zy."),
    "mag_hard_iron": ("mag_hard_iron", Numbers(3), "Magnetometer hard iron, µT."),
    "mag_soft_iron": ("mag_soft_iron", Numbers(3, 6, 9),
                      "Soft-iron distortion (raw = S·field + hard iron): k | diagonal | xx,yy,zz,xy,xz,yz | 9."),
    "mag_noise": ("mag_noise", float, "Magnetometer noise, µT standard deviation."),
    "mag_outliers": ("mag_outliers", float, "Fraction of magnetometer samples with a 20–60 µT spike."),
    "field_strength": ("field_strength", float, "Earth field strength, µT."),
    "inclination": ("field_inclination_deg", float, "Earth field inclination (dip), °."),
    "declination": ("field_declination_deg", float, "Earth field declination, °."),
    "gravity": ("gravity", float, "Gravity, m/s²."),
    "acc_range": ("acc_range", float, "Accelerometer full scale, m/s² (samples clip at ±range; default 16 g)."),
    "gyro_range": ("gyro_range", float, "Gyroscope full scale, rad/s (default 2000 °/s)."),
    "gyro_bias_drift": ("gyro_bias_drift", Numbers(3), "Gyroscope bias change, rad/s per s (linear drift)."),
    "attached_field": ("mag_attached", Numbers(3),
                       "--mag-disturbance attached: the magnet's field, µT in the sensor frame (default: "
                       "20–60 µT drawn from the seed)."),
    "disturbance_at": ("mag_attached_at", float,
                       "--mag-disturbance attached: when the magnet is attached, s (default mid-recording)."),
    "indoor_deg": ("mag_indoor_deg", float,
                   "--mag-disturbance indoor: largest turn of the field, ° (default: 5–20 drawn from the seed)."),
    "indoor_wavelength": ("mag_indoor_wavelength", float,
                          "--mag-disturbance indoor: shortest wavelength of the variation, m (default 2)."),
}


def error_options(command):
    """Add the sensor-error options; the command receives them as ``errors`` (a SensorErrors factory)."""
    for name, (_, kind, text) in reversed(ERROR_OPTIONS.items()):
        command = click.option("--" + name.replace("_", "-"), name, type=kind, default=None, help=text)(command)
    return command


def build_errors(ideal: bool, disturbances, values: dict, presets=(), seed: int = 0):
    """SensorErrors from the defaults (or ``ideal``), then the ``presets`` and the disturbance words
    (values drawn from ``seed``), then the options that were given."""
    from dataclasses import replace

    from imutool.simulate import SensorErrors

    base = SensorErrors.ideal() if ideal else SensorErrors()
    for name in (*presets, *(d for d in disturbances if d in DISTURBANCE_WORDS)):
        base = base.with_preset(name, seed)
    changes = {ERROR_OPTIONS[name][0]: value for name, value in values.items() if value is not None}
    if "mag_soft_iron" in changes:
        changes["mag_soft_iron"] = _soft_iron(changes["mag_soft_iron"])
    windows = tuple(d for d in disturbances if d not in DISTURBANCE_WORDS)
    if windows:
        changes["mag_disturbances"] = windows
    return replace(base, **changes)


def scenario_options(poses, pose_error_deg, coverage, extra) -> dict:
    options = {"poses": poses, "pose_error_deg": pose_error_deg, "coverage": coverage}
    options = {key: value for key, value in options.items() if value is not None}
    for item in extra:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise click.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint="--option")
        try:
            options[key.strip().replace("-", "_")] = float(value)
        except ValueError:
            options[key.strip().replace("-", "_")] = value.strip()
    return options


EPILOG = """\b
Examples:
  imutool simulate six-pose --seed 1 -o six.mcap --truth-calibration truth.yaml
  imutool simulate six-pose --poses 18 --acc-misalignment-deg 1 --pose-error-deg 2 -o multi.csv
  imutool simulate mag-dance --coverage partial --mag-outliers 0.05 --mag-rate 50 -o dance.mcap
  imutool simulate figure8 --duration 30 -o run.mcap --truth truth.csv
  imutool simulate walk --ideal --frame enu -o - | head
  imutool simulate static --option face=-x --option heading_deg=30 -o still.csv
  imutool simulate walk --mag-disturbance attached --disturbance-at 20 -o magnet.mcap --truth t.csv
  imutool simulate walk --mag-disturbance indoor --indoor-deg 15 --preset gyro-drift -o indoor.mcap
  imutool simulate figure8 --preset uncalibrated-mag --seed 3 -o uncal.mcap --json

\b
Scenarios (default duration):
  static      lying still, flat z up (60 s; --option face=+x|…, heading_deg=…)
  six-pose    the six faces in random order, 3–5 s still each, hand motion between
              (≈ 35 s; --poses N adds tilted poses, --pose-error-deg, --option hold=S)
  mag-dance   rotations for magnetometer calibration (60 s; --coverage full|partial)
  figure8     carried along a figure eight, banking (60 s; --option size=M, period=S)
  random      smooth random rotation and translation (60 s; --option intensity=K)
  walk        a walker with turns (60 s; --option speed=, step_rate=, turn_every=, still=)

\b
Default sensor errors: a consumer MEMS IMU (see docs/simulate.md); --ideal starts from a
perfect sensor and the error options then add only what they name."""


@click.command(epilog=EPILOG)
@click.argument("scenario", type=click.Choice(SCENARIO_NAMES), metavar="SCENARIO")
@click.option("-o", "--output", metavar="OUT", help="Recording: .mcap, .csv, or - (stdout).")
@click.option("--format", "fmt", type=click.Choice(["csv", "mcap"]), default=None,
              help="Output format for '-' or an unusual suffix.")
@click.option("--duration", type=float, default=None, metavar="S", help="Seconds (default: per scenario).")
@click.option("--rate", type=float, default=100.0, show_default=True, metavar="HZ", help="IMU sample rate.")
@click.option("--mag-rate", type=float, default=None, metavar="HZ",
              help="Magnetometer rate (default: the IMU rate; 0: no magnetometer).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--frame", type=click.Choice(["ned", "enu"]), default="ned", show_default=True,
              help="Earth frame of the truth.")
@click.option("--poses", type=click.IntRange(min=6), default=None, help="six-pose: number of still poses.")
@click.option("--pose-error-deg", type=float, default=None, help="six-pose: each pose this many ° off its face.")
@click.option("--coverage", type=click.Choice(["full", "partial"]), default=None,
              help="mag-dance: the whole sphere, or yaw with ±20° tilt.")
@click.option("--option", "extra", multiple=True, metavar="KEY=VALUE", help="Other scenario options.")
@click.option("--ideal", is_flag=True, help="Start from a perfect sensor (no errors, no noise).")
@error_options
@click.option("--mag-disturbance", "disturbances", type=Disturbance(), multiple=True,
              help="attached: a magnet becomes attached to the device (a body-fixed field from --disturbance-at on); "
                   "indoor: the field's direction varies with position (--indoor-deg); START:END:N,E,D: add "
                   "N,E,D µT to the earth field from START to END s (repeatable).")
@click.option("--preset", "presets", type=click.Choice(PRESET_NAMES), multiple=True,
              help="uncalibrated-mag: hard iron 20–80 µT, soft iron up to 15 %; gyro-drift: bias 0.5–2 °/s "
                   "drifting 0.3–1 °/s per minute; values drawn from the seed, options override (repeatable).")
@click.option("--gap", "gaps", type=Gap(), multiple=True,
              help="Lose the IMU and magnetometer samples from START to END s (repeatable).")
@click.option("--imus", type=click.IntRange(min=1), default=1, show_default=True, metavar="N",
              help="N IMUs on the body, each with its own noise and biases, turned a few ° and offset in time "
                   "against IMU 0 (MCAP: /imu0/data_raw …; the truth calibration YAML gets their extrinsics).")
@click.option("--imu-fault", "imu_faults", multiple=True, metavar="I:KIND@T",
              help="--imus: IMU I fails from T s: stuck, stuck-x|y|z, clipped[=A,G], biased[=G,A], vibration[=A,F]; "
                   "@START:END for a window (repeatable; docs/multi.md).")
@click.option("--truth", "truth_path", metavar="FILE", help="Write the true orientation (orientation CSV).")
@click.option("--truth-calibration", "truth_cal_path", metavar="FILE",
              help="Write the true calibration (imutool calibration YAML).")
@click.option("--json", "as_json", is_flag=True, help="Print a summary as one JSON object on stdout.")
@click.option("--serve-pty", is_flag=True,
              help="Act as a serial IMU: print a pty path on stdout and stream the recording there until Ctrl-C.")
@click.option("--protocol", type=click.Choice(["csv", "motioncal", "witmotion"]), default="csv", show_default=True,
              help="--serve-pty: wire protocol, byte for byte as the real devices send it.")
@click.option("--serve-rate", type=float, default=None, metavar="HZ", help="--serve-pty: samples/s (default --rate).")
@click.option("--garbage", type=click.FloatRange(0, 1), default=0.0, metavar="P",
              help="--serve-pty: probability per sample of a burst of junk bytes.")
@click.option("--corrupt", type=click.FloatRange(0, 1), default=0.0, metavar="P",
              help="--serve-pty: probability per sample of a damaged line / bad checksum.")
@click.option("--unplug-after", type=click.IntRange(min=0), default=None, metavar="N",
              help="--serve-pty: disappear (close the pty) after N samples.")
def command(scenario, output, fmt, duration, rate, mag_rate, seed, frame, poses, pose_error_deg, coverage, extra,
            ideal, disturbances, presets, gaps, imus, imu_faults, truth_path, truth_cal_path, as_json, serve_pty,
            protocol, serve_rate, garbage, corrupt, unplug_after, **error_values):
    """Simulate SCENARIO with exact ground truth and write the recording to OUT."""
    from imutool.calibration.model import save_calibration
    from imutool.errors import ImutoolError
    from imutool.formats import save, save_orientation
    from imutool.simulate import simulate

    if as_json and "-" in (output, truth_path, truth_cal_path):
        raise ImutoolError("--json prints to stdout: write the outputs to files, not '-'")
    if not output and not serve_pty:
        raise click.UsageError("Missing option '-o' / '--output'.")
    errors = build_errors(ideal, disturbances, error_values, presets, seed)
    options = scenario_options(poses, pose_error_deg, coverage, extra)
    if imus > 1 or imu_faults:
        _simulate_rig(scenario, imus, imu_faults, output, fmt, truth_path, truth_cal_path, as_json, serve_pty,
                      dict(duration=duration, rate=rate, mag_rate=mag_rate, seed=seed, errors=errors, frame=frame,
                           gaps=gaps, **options))
        return
    sim = simulate(scenario, duration=duration, rate=rate, mag_rate=mag_rate, seed=seed, errors=errors,
                   frame=frame, gaps=gaps, **options)
    if output:
        save(sim.recording, output, **({"format": fmt} if fmt else {}))
    if truth_path:
        save_orientation(sim.truth, truth_path)
    if truth_cal_path:
        save_calibration(sim.calibration, truth_cal_path, merge=False)
    if as_json:
        from imutool.cli.common import print_json
        print_json(summary(sim, output, truth_path, truth_cal_path))
    if serve_pty:
        from imutool.devices.fake import serve
        options = {"count": unplug_after, "loop": False} if unplug_after is not None else {}
        serve(sim.recording, protocol, serve_rate or rate, announce=lambda path: click.echo(path),
              garbage=garbage, corrupt=corrupt, **options)


def _simulate_rig(scenario, imus, faults, output, fmt, truth_path, truth_cal_path, as_json, serve_pty, options):
    """--imus N: the rig to one MCAP (a topic per IMU), the body truth, the truth YAML with extrinsics."""
    from imutool.errors import ImutoolError
    from imutool.fileio import atomic_output
    from imutool.formats import format_of, mcap, save_orientation
    from imutool.simulate.rig import simulate_rig

    if serve_pty:
        raise ImutoolError("--serve-pty streams one IMU: it cannot be combined with --imus")
    if (fmt or format_of(output)) != "mcap" or output == "-" and fmt != "mcap":
        raise ImutoolError(f"{output}: --imus writes MCAP (a topic per IMU): give an .mcap output")
    sim = simulate_rig(scenario, imus, faults=faults, **options)
    mcap.write_rig(sim.rig.sensors, output)
    if truth_path:
        save_orientation(sim.truth, truth_path)
    if truth_cal_path:
        with atomic_output(truth_cal_path, "w") as stream:
            stream.write(sim.truth_yaml())
    if as_json:
        from imutool.cli.common import print_json
        doc = summary(sim.reference, output, truth_path, truth_cal_path)
        doc.update(imus=imus, extrinsics=sim.truth_calibration()["extrinsics"],
                   faults=[{"imu": f.imu, "kind": f.kind, "start": f.start, "end": f.end, "values": list(f.values)}
                           for f in sim.faults])
        print_json(doc)


def summary(sim, output, truth_path, truth_cal_path) -> dict:
    rec = sim.recording
    return {"scenario": sim.scenario, "seed": sim.seed, "frame": sim.frame, "output": output,
            "samples": len(rec), "duration": rec.duration, "rate": rec.rate,
            "mag_samples": len(rec.mag_time) if rec.has_mag else 0, "mag_rate": rec.mag_rate if rec.has_mag else None,
            "truth": truth_path, "truth_calibration": truth_cal_path,
            "mag_attached": sim.errors.mag_attached.tolist(), "mag_attached_at": _attached_at(sim),
            "mag_indoor_deg": sim.errors.mag_indoor_deg,
            "gyro_bias": sim.errors.gyro_bias.tolist(), "gyro_bias_drift": sim.errors.gyro_bias_drift.tolist(),
            "mag_hard_iron": sim.errors.mag_hard_iron.tolist(),
            "poses": [{"face": p.face, "start": p.start, "end": p.end, "up": p.up} for p in sim.poses]}


def _attached_at(sim):
    if not sim.errors.mag_attached.any():
        return None
    return sim.trajectory.duration / 2 if sim.errors.mag_attached_at is None else sim.errors.mag_attached_at
