"""``imutool info``: what a recording holds (rate, duration, gaps, channels, value ranges)."""

import click

from imutool.cli.common import input_options, print_json


@click.command()
@click.argument("path", metavar="FILE")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
@input_options(require_time=False)
def command(path, as_json, read_options):
    """Summarise a recording (.mcap, .csv, ROS bag, .ulg, DataFlash .bin; '-' reads stdin).

    Prints sample counts, duration, median rate and jitter, gaps (steps longer than 1.5 median steps),
    magnetometer samples and rate, channels and per-axis value ranges, as text or (--json) as one
    JSON object with the keys samples, duration, rate, jitter, gaps, mag_samples, mag_rate, ranges, …

    \b
    Examples:
      imutool info run.mcap
      imutool info run.csv --json
      imutool info flight.ulg --imu-topic sensor_accel:1
      imutool info robot.bag --imu-topic /ardrone/imu      (picks /ardrone/mag)
      imutool simulate static -o - | imutool info -
      imutool info log.csv --columns time=t_ms,ax=AccX,ay=AccY,az=AccZ,gx=GyrX,gy=GyrY,gz=GyrZ \\
          --time-unit ms --acc-unit g --gyr-unit deg/s
      imutool info CalInertialAndMag.csv --rate 256     # x-IMU packet numbers
      imutool info mag.txt --no-header --columns mx=1,my=2,mz=3 --rate 50

    A file with several IMUs (MCAP topics /imu0/data_raw, /imu1/…; DataFlash IMU, IMU2) lists every
    sensor, each with its summary (--json: the first's keys plus "sensors": {name: summary}).

    Known CSV dialects (EuRoC, x-io, phyphox, rostopic echo -p, Sensor Logger, units in the header)
    need no --columns; the summary names the dialect it read.
    """
    from imutool.rig import load_rig
    from imutool.summary import format_summary, summarize

    rig = load_rig(path, read_options)
    summaries = {name: summarize(recording) for name, recording in rig.sensors.items()}
    name = "<stdin>" if path == "-" else path
    first = summaries[rig.reference]
    if as_json:
        print_json(first if len(rig) == 1 else dict(first, sensors=summaries))
    elif len(rig) == 1:
        click.echo(format_summary(first, name))
    else:
        click.echo(f"{name}: {len(rig)} IMUs: {', '.join(rig.names)} (reference {rig.reference})\n")
        click.echo("\n".join(format_summary(summary, f"{name} [{sensor}]") for sensor, summary in summaries.items()))
