"""``imutool convert``: the same recording in another format (CSV ⇄ MCAP)."""

import click

from imutool.cli.common import input_options


@click.command()
@click.argument("source", metavar="IN")
@click.argument("dest", metavar="OUT")
@click.option("--format", "out_format", type=click.Choice(["csv", "mcap"]),
              help="Output format (default: from OUT's suffix; CSV for '-').")
@input_options
def command(source, dest, out_format, read_options):
    """Convert a recording between CSV and MCAP ('-' for stdin/stdout).

    The input format comes from IN's suffix or content; foreign CSVs are read with --columns and the unit
    options and written in imutool's units. The output is written atomically: on an error no OUT is left.

    \b
    Examples:
      imutool convert run.mcap run.csv
      imutool convert run.csv run.mcap
      cat run.csv | imutool convert - - --format mcap > run.mcap
      imutool convert log.csv run.mcap --columns time=t_ms,ax=AccX,ay=AccY,az=AccZ,gx=GyrX,gy=GyrY,gz=GyrZ \\
          --time-unit ms --acc-unit g --gyr-unit deg/s
    """
    from imutool.formats import convert, format_of

    if dest != "-" and out_format is None:
        format_of(dest)  # an unknown suffix fails before the input is read
    convert(source, dest, read_options, out_format)
