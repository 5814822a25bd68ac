"""Compare an orientation estimate with ground truth (the BROAD error metric, imutool.metrics)."""

from __future__ import annotations

import numpy as np

from imutool import metrics
from imutool.errors import ImutoolError
from imutool.orientation import Orientation


def evaluate(estimate: Orientation, truth: Orientation, t0: float | None = None, t1: float | None = None,
             tolerance: float = 1e-6) -> dict:
    """RMSE / mean / max of total, heading and inclination error (deg) over ``t0 <= time < t1``.

    Rows are paired by timestamp (within ``tolerance`` s); the estimate is re-expressed in the truth's
    earth frame first. NaN rows (occluded truth, unknown estimate) are left out of the statistics.
    """
    estimate = estimate.in_frame(truth.frame) if estimate.frame != truth.frame else estimate
    j = np.clip(np.searchsorted(truth.time, estimate.time), 1, max(len(truth.time) - 1, 1))
    j = np.where(np.abs(truth.time[j - 1] - estimate.time) <= np.abs(truth.time[j] - estimate.time), j - 1, j) \
        if len(truth.time) > 1 else np.zeros(len(estimate.time), int)
    paired = np.abs(truth.time[j] - estimate.time) <= tolerance if len(truth.time) else np.zeros(0, bool)
    window = np.ones(len(estimate.time), bool)
    if t0 is not None:
        window &= estimate.time >= t0
    if t1 is not None:
        window &= estimate.time < t1
    keep = paired & window
    q_est, q_true = estimate.quat[keep], truth.quat[j[keep]]
    valid = np.isfinite(q_est).all(axis=1) & np.isfinite(q_true).all(axis=1)
    if not valid.any():
        raise ImutoolError("no estimate sample has a ground-truth sample at the same time"
                           + (" in the --from/--to window" if t0 is not None or t1 is not None else ""))
    summary = metrics.error_summary(q_est[valid], q_true[valid])
    return {**summary, "samples": int(valid.sum()), "unpaired": int((~paired & window).sum()),
            "nan": int((~valid).sum()), "frame": truth.frame,
            "from": float(estimate.time[keep][valid][0]), "to": float(estimate.time[keep][valid][-1])}
