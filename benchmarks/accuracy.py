"""Accuracy of every imutool algorithm next to the vqf package (online and offline), imufusion and ahrs,
on data nobody tuned on: BROAD (leave-one-trial-out cross-validated), BROAD resampled to 100 and 40 Hz,
simulated scenarios under five sensor/field conditions at 40/100/200 Hz, and the shared real files.

    python benchmarks/accuracy.py [--quick] [--sets broad,sim-attached-100,…] [--ahrs] [--json FILE]
                                  [--write-docs]

Per set a table (mean of per-recording RMSE, BROAD's metric, deg; ×vqf = ratio to the vqf package online
from the same run), then a summary: each algorithm's total-error ratio to vqf on every set with truth and
its worst ratio (issue 9: the default is the algorithm with the lowest worst ratio). Sets and their
contents: docs/fusion.md, "How accuracy is measured"; the data and the estimators: imutool/accuracy.py.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from imutool import accuracy
from imutool.fusion import registry

REFERENCE = "vqf package"
#: parameters whose defaults were chosen from BROAD's 16 trials: the grid their leave-one-trial-out
#: cross-validation chooses from (the default is in it). An Algorithm may declare its own
#: ``tuning_grid``; algorithms in neither are reported as is (defaults from physics or publications).
TUNED = {
    "ekf": {"gyr_noise": [0.1, 0.2, 0.4], "acc_noise": [2.5, 5.0, 10.0], "mag_noise": [20.0, 40.0, 80.0]},
    "mahony": {"kp": [0.37, 0.74, 1.5], "ki": [0.0, 0.0012, 0.005]},   # BROAD's best single setting
}
#: cases per set for the pure-Python ahrs filters (≈ 10 k samples/s)
AHRS_CASES = 4


def estimators(with_ahrs: bool) -> dict:
    """{label: (estimator, algorithm name for CV or None, case limit or None)}."""
    rows = {}
    for name in registry.algorithms():
        label = f"imutool {name}" + (" (default)" if name == registry.default() else "")
        rows[label] = (accuracy.ours(name), name, None)
    rows["imutool vqf offline=true"] = (accuracy.ours("vqf", offline=True), None, None)
    if "mekf" in registry.algorithms():
        rows["imutool mekf smooth=true"] = (accuracy.ours("mekf", smooth=True), None, None)
    rows[REFERENCE] = (accuracy.vqf_online, None, None)
    rows["vqf package offline"] = (accuracy.vqf_offline, None, None)
    rows["imufusion"] = (accuracy.imufusion_ahrs, None, None)
    if with_ahrs:
        rows["ahrs Madgwick"] = (accuracy.ahrs_madgwick, None, AHRS_CASES)
        rows["ahrs Mahony"] = (accuracy.ahrs_mahony, None, AHRS_CASES)
    return rows


def tuning_grid(name) -> dict | None:
    """The grid the defaults of ``name`` were chosen from (None: not chosen from data)."""
    algorithm = registry.algorithms().get(name) if name else None
    if algorithm is None:
        return None
    return getattr(algorithm, "tuning_grid", None) or TUNED.get(name)


def run_set(dataset, rows, cv_choices) -> dict:
    """{label: row dict} for one set; tuned algorithms cross-validated on BROAD and its resamplings."""
    out = {}
    for label, (estimate, name, limit) in rows.items():
        t0 = time.perf_counter()
        grid = tuning_grid(name)
        row = {"limit": limit}
        if grid and dataset.name == "broad":
            cv = accuracy.cross_validate(accuracy.ours, name, grid, dataset)
            cv_choices[name] = cv["chosen"]
            default = accuracy.evaluate(estimate, dataset)
            row.update(mean=cv["cv"], in_sample=default.mean, best_in_sample=cv["in_sample"], best=cv["best"],
                       per_case=cv["per_case"]["total"].tolist(), validation=f"LOTO over {_size(grid)} settings")
        elif grid and dataset.name.startswith("broad-") and name in cv_choices:
            result = accuracy.evaluate_chosen(accuracy.ours, name, cv_choices[name], dataset)
            default = accuracy.evaluate(estimate, dataset)
            row.update(mean=result.mean, in_sample=default.mean, per_case=result.errors["total"].tolist(),
                       validation="settings chosen on the other trials at 285.7 Hz")
        else:
            result = accuracy.evaluate(estimate, dataset, limit)
            row.update(mean=result.mean, per_case=result.errors["total"].tolist(),
                       validation="defaults as is" if dataset.has_truth else f"agreement with {dataset.compared_with}")
        row["seconds"] = time.perf_counter() - t0
        out[label] = row
    reference = np.asarray(out[REFERENCE]["per_case"])
    for row in out.values():
        n = row["limit"] or len(reference)
        base = float(np.mean(reference[:n]))
        row["ratio"] = float(np.mean(row["per_case"][:n]) / base) if base > 0 else float("nan")
        row["ratio_90"] = ratio_interval(np.asarray(row["per_case"][:n]), reference[:n])
    return out


def ratio_interval(errors, reference, draws: int = 2000) -> list:
    """90 % bootstrap interval of mean(errors) / mean(reference), recordings resampled in pairs."""
    if len(errors) < 2 or not np.all(np.isfinite(errors)):
        return [float("nan")] * 2
    pick = np.random.default_rng(0).integers(0, len(errors), (draws, len(errors)))
    ratios = errors[pick].mean(axis=1) / reference[pick].mean(axis=1)
    return [float(q) for q in np.quantile(ratios, [0.05, 0.95])]


def _size(grid):
    return int(np.prod([len(v) for v in grid.values()]))


def set_table(dataset, results) -> str:
    truth = dataset.has_truth
    head = f"### {dataset.name}: {dataset.description} ({len(dataset.cases)} recordings)"
    if truth:
        lines = [head, "", "| algorithm | total | ×vqf | ×vqf 90 % | heading | inclination | in-sample total | validation | s |",
                 "|---|---:|---:|---:|---:|---:|---:|---|---:|"]
    else:
        lines = [head, "", "| algorithm | total | heading | inclination | s |", "|---|---:|---:|---:|---:|"]
    for label, row in sorted(results.items(), key=lambda item: item[1]["mean"]["total"]):
        m = row["mean"]
        subset = f" (first {row['limit']} recordings)" if row["limit"] and row["limit"] < len(dataset.cases) else ""
        if truth:
            in_sample = f"{row['in_sample']['total']:.3f}" if "in_sample" in row else "="
            low, high = row["ratio_90"]
            lines.append(f"| {label}{subset} | {m['total']:.3f} | {row['ratio']:.2f} | {low:.2f}–{high:.2f} | "
                         f"{m['heading']:.3f} | "
                         f"{m['inclination']:.3f} | {in_sample} | {row['validation']} | {row['seconds']:.1f} |")
        else:
            lines.append(f"| {label}{subset} | {m['total']:.3f} | {m['heading']:.3f} | {m['inclination']:.3f} | "
                         f"{row['seconds']:.1f} |")
    if not truth:
        labels = list(results)
        lines += ["", f"No truth: total RMS difference (deg) to {dataset.compared_with}, per file; consistency, "
                  "not accuracy.", "", "| file | samples | Hz | " + " | ".join(labels) + " |",
                  "|---|---:|---:|" + "---:|" * len(labels)]
        for index, case in enumerate(dataset.cases):
            lines.append(f"| {case.name} | {len(case.recording)} | {case.recording.rate:.0f} | "
                         + " | ".join(f"{results[label]['per_case'][index]:.2f}" for label in labels) + " |")
    return "\n".join(lines)


def summary_table(all_results: dict) -> str:
    """Algorithms × sets (with truth): ratio of mean total RMSE to the vqf package; worst ratio; sorted."""
    sets = [name for name, (dataset, _) in all_results.items() if dataset.has_truth]
    labels = list(next(iter(all_results.values()))[1])
    worst = {label: max(all_results[s][1][label]["ratio"] for s in sets) for label in labels}
    lines = ["| algorithm | worst | its 90 % | " + " | ".join(map(short_name, sets)) + " |",
             "|---|---:|---:|" + "---:|" * len(sets)]
    for label in sorted(labels, key=lambda lab: worst[lab]):
        at = max(sets, key=lambda s: all_results[s][1][label]["ratio"])
        low, high = all_results[at][1][label].get("ratio_90", [float("nan")] * 2)
        lines.append(f"| {label} | **{worst[label]:.2f}** | {low:.2f}–{high:.2f} | "
                     + " | ".join(f"{all_results[s][1][label]['ratio']:.2f}" for s in sets) + " |")
    return "\n".join(lines)


SHORT = {"sim-": "", "uncalibrated-mag": "uncal", "calibrated": "cal", "attached": "magnet", "gyro-drift": "drift"}


def short_name(name: str) -> str:
    """Column label of a set: sim-uncalibrated-mag-40 → uncal-40."""
    for long, short in SHORT.items():
        name = name.replace(long, short)
    return name


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one seed, 30 s, 100 Hz only, no resampled BROAD")
    parser.add_argument("--sets", help="comma-separated set names (default: all; see --list)")
    parser.add_argument("--list", action="store_true", help="print the set names and exit")
    parser.add_argument("--ahrs", action="store_true",
                        help=f"add the pure-Python ahrs filters (first {AHRS_CASES} recordings of each set)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--write-docs", action="store_true", help="put the summary into docs/fusion.md")
    args = parser.parse_args(argv)
    if args.list:
        print("\n".join(accuracy.set_names()))
        return
    names = args.sets.split(",") if args.sets else accuracy.set_names(args.quick)
    rows = estimators(args.ahrs)
    started = time.perf_counter()
    datasets = accuracy.datasets(names, args.quick)
    if any(n.startswith("broad-") for n in datasets) and "broad" not in datasets and accuracy.BROAD_DIR.is_dir():
        datasets = {**accuracy.datasets(["broad"]), **datasets}   # resampled sets inherit BROAD's CV choices
    all_results, cv_choices = {}, {}
    for name, dataset in datasets.items():
        if not dataset.cases:
            print(f"{name}: no recordings, skipped\n")
            continue
        results = run_set(dataset, rows, cv_choices)
        all_results[name] = (dataset, results)
        print(set_table(dataset, results), "\n", flush=True)
    if not any(d.has_truth for d, _ in all_results.values()):
        sys.exit("no set with truth was run")
    summary = summary_table(all_results)
    notes = ("Columns: broad (CV), broad resampled to 100/40 Hz, then simulated condition-rate (cal = calibrated, "
             "uncal = uncalibrated magnetometer, magnet = attached mid-recording, indoor = field varying with "
             "position, drift = gyro bias 0.5–2 °/s drifting). "
             f"Ratio of mean total RMSE to the {REFERENCE} (vqf.VQF(Ts).updateBatch, defaults) in the same run; "
             "BROAD rows of tuned algorithms are leave-one-trial-out cross-validated"
             + (f"; ahrs filters on the first {AHRS_CASES} recordings of each set, ratio on the same ones"
                if args.ahrs else "; ahrs not run (--ahrs)") + f". {time.perf_counter() - started:.0f} s.")
    print("## Summary: ratio to the vqf package (lower is better; default = lowest worst ratio)\n")
    print(summary + "\n\n" + notes)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({name: {"description": d.description, "cases": [c.name for c in d.cases], "results": r}
                       for name, (d, r) in all_results.items()}, f, indent=1, default=_plain)
    if args.write_docs:
        write_docs(summary + "\n\n" + notes)


def _plain(value):
    return value.tolist() if isinstance(value, np.ndarray) else float(value)


def write_docs(text: str):
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "docs" / "fusion.md"
    start, end = "<!-- accuracy-summary:start -->", "<!-- accuracy-summary:end -->"
    doc = path.read_text()
    if start not in doc:
        sys.exit(f"{path}: no {start} marker")
    head, rest = doc.split(start, 1)
    path.write_text(f"{head}{start}\n{text}\n{end}{rest.split(end, 1)[1]}")


if __name__ == "__main__":
    main()
