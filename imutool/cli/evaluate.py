"""``imutool evaluate``: orientation estimate + ground truth → error report."""

from __future__ import annotations

import click


@click.command("evaluate")
@click.argument("estimate", metavar="ESTIMATE")
@click.option("--truth", required=True, metavar="TRUTH", help="Ground-truth orientation CSV.")
@click.option("--from", "t0", type=float, metavar="T0", help="Only samples with time >= T0 (s).")
@click.option("--to", "t1", type=float, metavar="T1", help="Only samples with time < T1 (s).")
@click.option("--frame", "estimate_frame", type=click.Choice(["ned", "enu"]), default=None,
              help="Earth frame of ESTIMATE (fuse --frame; default: ned, or the file's '# frame:' line).")
@click.option("--truth-frame", type=click.Choice(["ned", "enu"]), default=None,
              help="Earth frame of TRUTH (simulate --frame; default: ned, or the file's '# frame:' line).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object on stdout.")
def command(estimate, truth, t0, t1, estimate_frame, truth_frame, as_json):
    """Total, heading and inclination error of ESTIMATE against TRUTH (degrees).

    Both are orientation CSVs (time,qw,qx,qy,qz,…), rows paired by time. An orientation CSV does not
    name its earth frame: give --frame / --truth-frame when they are not NED (the --frame given to
    fuse and simulate); the estimate is re-expressed in the truth's frame.
    Error quaternion q_est ⊗ q_true⁻¹: total = 2·acos|w|, heading = 2·atan|z/w|,
    inclination = 2·acos√(w²+z²) (the BROAD benchmark's metric).

    \b
    Examples:
      imutool evaluate ori.csv --truth truth.csv
      imutool evaluate ori.csv --truth truth.csv --from 10 --json
      imutool evaluate ori-enu.csv --frame enu --truth truth.csv
    """
    from imutool.cli.common import console, print_json
    from imutool.formats import load_orientation
    from imutool.fusion.evaluation import evaluate

    est, ref = load_orientation(estimate), load_orientation(truth)
    est.frame = estimate_frame or est.frame
    ref.frame = truth_frame or ref.frame
    result = evaluate(est, ref, t0, t1)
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
