"""``imutool info``: what a recording holds (rate, duration, gaps, channels, value ranges)."""

import click

from imutool.cli.common import input_options, print_json
from imutool.cli.many import scheduler_options


@click.command()
@click.argument("paths", nargs=-1, required=True, metavar="FILE...")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object (several files: "
              "a list of {source, ok, error, value: summary, …}).")
@scheduler_options
@input_options(require_time=False)
def command(paths, as_json, scheduler, workers, read_options):
    """Summarise recordings (.mcap, .csv, ROS bag, .ulg, DataFlash .bin; '-' reads stdin).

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
      imutool info logs/*.mcap --json --scheduler local --workers 4

    A file with several IMUs (MCAP topics /imu0/data_raw, /imu1/…; DataFlash IMU, IMU2) lists every
    sensor, each with its summary (--json: the first's keys plus "sensors": {name: summary}).

    Known CSV dialects (EuRoC, x-io, phyphox, rostopic echo -p, Sensor Logger, units in the header)
    need no --columns; the summary names the dialect it read.
    """
    from imutool.errors import ImutoolError
    from imutool.summary import format_file_summary, summarize_file

    if "-" in paths and (len(paths) > 1 or scheduler):
        raise ImutoolError("stdin ('-') can only be summarised alone, without --scheduler")
    if len(paths) == 1 and scheduler is None:
        summary = summarize_file(paths[0], read_options)
        if as_json:
            print_json(summary)
        else:
            click.echo(format_file_summary(summary, "<stdin>" if paths[0] == "-" else paths[0]))
        return
    from imutool import batch
    from imutool.cli.many import run_batch

    run_batch("summarising", lambda **how: batch.info_many(paths, read_options=read_options, **how), len(paths),
              scheduler=scheduler, workers=workers, as_json=as_json,
              text=lambda result: format_file_summary(result.value, result.source) + "\n")
