"""Accuracy on the 16 shared BROAD trials: every imutool algorithm (default parameters, one set for all
trials) and the peers, mean of the per-trial RMSEs (BROAD metric, movement samples, ENU).

    python benchmarks/broad_accuracy.py [--ahrs] [--write-docs]

--ahrs adds the pure-Python ahrs filters (minutes); --write-docs puts the table into docs/fusion.md
(between its broad-table markers), which is where the README's table comes from.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import broad_trials  # noqa: E402

from imutool import metrics, rotations  # noqa: E402
from imutool.broad import load_trial  # noqa: E402
from imutool.fusion import fuse, registry, triad  # noqa: E402

G = 9.80665


def candidates(with_ahrs: bool) -> dict:
    """{label: estimate(recording) -> (N, 4) ENU quaternions}."""
    rows = {f"imutool {name}" + (" (default)" if name == registry.default() else ""):
            (lambda rec, name=name: fuse(rec, name, frame="enu").quat) for name in registry.algorithms()}
    rows["imutool madgwick β=0.12 xio (the published setting; README: 5.195)"] = \
        lambda rec: fuse(rec, "madgwick", frame="enu", beta=0.12, variant="xio").quat
    rows["imutool madgwick β=0.12 paper"] = lambda rec: fuse(rec, "madgwick", frame="enu", beta=0.12).quat
    rows["imutool mahony Ki=0 (no bias estimation)"] = lambda rec: fuse(rec, "mahony", frame="enu", ki=0.0).quat
    rows["imutool vqf offline=true (acausal)"] = lambda rec: fuse(rec, "vqf", frame="enu", offline=True).quat
    rows["peer vqf.VQF (C++), defaults (README: 2.397)"] = _vqf
    rows["peer imufusion 1.3.3, defaults (gain 0.5, rejection on)"] = _imufusion
    if with_ahrs:
        rows["peer ahrs Madgwick β=0.12 (NWU)"] = _ahrs_madgwick
        rows["peer ahrs Mahony Kp=0.74 Ki=0.0012 (ENU)"] = _ahrs_mahony
    return rows


def _vqf(rec):
    import vqf
    return vqf.VQF(1 / 285.714).updateBatch(rec.gyr, rec.acc, rec.mag)["quat9D"]


def _imufusion(rec):
    import imufusion
    ahrs = imufusion.Ahrs()
    settings = imufusion.AhrsSettings()
    settings.convention = imufusion.CONVENTION_ENU  # the constructor keyword is ignored in 1.3.3
    ahrs.set_settings(settings)
    ahrs.set_sample_period(1 / 285.714)
    gyr, acc = np.degrees(rec.gyr), rec.acc / G
    out = np.empty((len(rec), 4))
    for k in range(len(rec)):
        ahrs.update(gyr[k], acc[k], rec.mag[k])
        out[k] = ahrs.get_quaternion()
    return out


def _ahrs_madgwick(rec):
    from ahrs.filters import Madgwick
    peer = Madgwick(gain=0.12, Dt=1 / 285.714)
    q = [rotations.change_frame(triad(rec.acc[0], rec.mag[0])[0], "ned", "nwu")]
    for k in range(1, len(rec)):
        q.append(peer.updateMARG(q[-1], rec.gyr[k], rec.acc[k], rec.mag[k]))
    return rotations.change_frame(np.array(q), "nwu", "enu")


def _ahrs_mahony(rec):
    from ahrs.filters import Mahony
    peer = Mahony(k_P=0.74, k_I=0.0012, Dt=1 / 285.714)
    q = [triad(rec.acc[0], rec.mag[0], frame="enu")[0]]
    for k in range(1, len(rec)):
        q.append(peer.updateMARG(q[-1], rec.gyr[k], rec.acc[k], rec.mag[k]))
    return np.array(q)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ahrs", action="store_true", help="include the (slow) pure-Python ahrs filters")
    parser.add_argument("--write-docs", action="store_true", help="replace the table in docs/fusion.md")
    args = parser.parse_args(argv)
    trials = [load_trial(path) for path in broad_trials()]
    if not trials:
        sys.exit("../shared/datasets/broad not found")
    results = {}
    for label, estimate in candidates(args.ahrs).items():
        t0 = time.perf_counter()
        errors = [metrics.rmse_deg(estimate(rec), truth.quat, move) for rec, truth, move in trials]
        mean = {k: float(np.mean([e[k] for e in errors])) for k in ("total", "heading", "inclination")}
        results[label] = (mean, time.perf_counter() - t0)
    lines = [f"{len(trials)} BROAD trials, mean of per-trial RMSE (deg), movement samples, ENU", "",
             "| algorithm | total | heading | inclination | time (s) |", "|---|---:|---:|---:|---:|"]
    for label, (mean, seconds) in sorted(results.items(), key=lambda item: item[1][0]["total"]):
        lines.append(f"| {label} | {mean['total']:.3f} | {mean['heading']:.3f} | {mean['inclination']:.3f} | "
                     f"{seconds:.1f} |")
    print("\n".join(lines))
    if args.write_docs:
        write_docs("\n".join(lines[2:]))


def write_docs(table: str, path=Path(__file__).resolve().parents[1] / "docs" / "fusion.md"):
    start, end = "<!-- broad-table:start -->", "<!-- broad-table:end -->"
    text = path.read_text()
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{table}\n{end}{tail}")


if __name__ == "__main__":
    main()
