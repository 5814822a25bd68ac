"""``imutool export CAL.yaml --to TARGET``: a calibration in another tool's conventions."""

from __future__ import annotations

import click

TARGETS = ("ardupilot", "px4", "imu_calib", "c-header", "motioncal", "kalibr")


@click.command(name="export")
@click.argument("calibration", metavar="CAL.yaml", type=click.Path(dir_okay=False))
@click.option("--to", "target", type=click.Choice(TARGETS), required=True, help="Target tool.")
@click.option("-o", "--output", metavar="FILE", type=click.Path(dir_okay=False), default="-",
              show_default=True, help="Output file ('-' = stdout).")
@click.option("--port", "-p", metavar="PORT", help="motioncal: send the packet to this serial device.")
@click.option("--baud", type=int, default=115200, show_default=True, help="Baud rate for --port.")
@click.option("--rostopic", default="/imu/data_raw", show_default=True, help="kalibr: the IMU topic.")
@click.option("--device-id", "device_ids", metavar="SENSOR=ID", multiple=True,
              help="px4: the device id of mag, acc or gyro (repeatable), e.g. mag=396825; read it with "
                   "'listener sensor_mag' or the CAL_MAG0_ID parameter.")
def command(calibration, target, output, port, baud, rostopic, device_ids):
    """Export a calibration to ArduPilot, PX4, imu_calib, a C header, MotionCal or Kalibr.

    What the target cannot hold (e.g. accelerometer misalignment for ArduPilot and PX4) is named in a
    warning on stderr and in a comment in the file.

    \b
    Examples:
      imutool export cal.yaml --to ardupilot -o compass.parm
      imutool export cal.yaml --to px4 --device-id mag=396825 --device-id acc=1310988 --device-id gyro=1310988
      imutool export cal.yaml --to c-header -o calibration.h
      imutool export cal.yaml --to motioncal -o cal.bin
      imutool export cal.yaml --to motioncal --port /dev/ttyACM0
      imutool export cal.yaml --to kalibr --rostopic /imu0 -o imu.yaml
    """
    import sys

    from imutool.calibration import export as exporter
    from imutool.calibration.model import load_calibration
    from imutool.errors import ImutoolError
    from imutool.fileio import atomic_output

    if port and target != "motioncal":
        raise click.UsageError("--port is only for --to motioncal")
    if device_ids and target != "px4":
        raise click.UsageError("--device-id is only for --to px4")
    options = {"kalibr": {"rostopic": rostopic}, "px4": {"device_ids": _device_ids(device_ids)}}.get(target, {})
    cal = load_calibration(calibration)
    data = exporter.export(cal, target, **options)
    for note in exporter.dropped(cal, target):
        click.echo(f"imutool: warning: {note}", err=True)
    if port:
        exporter.write_to_port(data, port, baud)
        click.echo(f"imutool: sent the {len(data)}-byte MotionCal calibration packet to {port}", err=True)
        return
    if target == "motioncal" and output == "-" and sys.stdout.isatty():
        raise ImutoolError("the MotionCal packet is binary: give -o FILE or --port, or redirect stdout")
    with atomic_output(output, "wb") as stream:
        stream.write(data)


def _device_ids(items) -> dict:
    ids = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key.strip() not in ("mag", "acc", "gyro"):
            raise click.BadParameter(f"expected mag=ID, acc=ID or gyro=ID, got {item!r}", param_hint="--device-id")
        try:
            ids[key.strip()] = int(value, 0)
        except ValueError:
            raise click.BadParameter(f"the device id must be an integer, got {value!r}",
                                     param_hint="--device-id") from None
    return ids
