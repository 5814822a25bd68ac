"""``imutool evaluate``: orientation estimate + ground truth → error report."""

from __future__ import annotations

import click


@click.command("evaluate")
@click.argument("estimate", metavar="ESTIMATE")
@click.option("--truth", required=True, metavar="TRUTH", help="Ground-truth orientation CSV.")
@click.option("--from", "t0", type=float, metavar="T0", help="Only samples with time >= T0 (s).")
@click.option("--to", "t1", type=float, metavar="T1", help="Only samples with time < T1 (s).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object on stdout.")
def command(estimate, truth, t0, t1, as_json):
    """Total, heading and inclination error of ESTIMATE against TRUTH (degrees).

    Both are orientation CSVs (time,qw,qx,qy,qz,…; '# frame:' line honoured), rows paired by time.
    Error quaternion q_est ⊗ q_true⁻¹: total = 2·acos|w|, heading = 2·atan|z/w|,
    inclination = 2·acos√(w²+z²) (the BROAD benchmark's metric).

    \b
    Examples:
      imutool evaluate ori.csv --truth truth.csv
      imutool evaluate ori.csv --truth truth.csv --from 10 --json
    """
    from imutool.cli.common import console, print_json
    from imutool.formats import load_orientation
    from imutool.fusion.evaluation import evaluate

    result = evaluate(load_orientation(estimate), load_orientation(truth), t0, t1)
    if as_json:
        print_json(result)
        return
    from rich.table import Table

    table = Table()
    table.add_column("error (deg)")
    for kind in ("total", "heading", "inclination"):
        table.add_column(kind, justify="right")
    for stat in ("rmse", "mean", "max"):
        table.add_row(stat, *(f"{result[stat][k]:.3f}" for k in ("total", "heading", "inclination")))
    con = console()
    con.print(f"{estimate} vs {truth}: {result['samples']} samples, {result['from']:.3f}–{result['to']:.3f} s "
              f"({result['frame'].upper()})", markup=False, highlight=False)
    con.print(table)
    if result["unpaired"]:
        con.print(f"note: {result['unpaired']} estimate samples have no truth sample at the same time",
                  markup=False, highlight=False)
