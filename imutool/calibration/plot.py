"""The ``--plot`` PNG of a magnetometer fit: raw vs corrected samples in three projections and |field|.

Needs matplotlib (the optional ``plot`` extra), imported only here.
"""

from __future__ import annotations

import numpy as np

from imutool.errors import ImutoolError


def plot_mag(raw, calibration, inliers, path) -> None:
    """Write a PNG to ``path``: XY/XZ/YZ projections of raw and corrected samples (µT), outliers marked,
    and the histogram of |corrected| against the field strength."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImutoolError("--plot needs matplotlib: pip install 'imutool[plot]'") from None
    from imutool.fileio import atomic_output

    raw = np.asarray(raw, float)
    inliers = np.asarray(inliers, bool)
    corrected = calibration.apply(raw)
    q = calibration.quality
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.4))
    for ax, (i, j, name) in zip(axes[:3], ((0, 1, "XY"), (0, 2, "XZ"), (1, 2, "YZ"))):
        ax.scatter(raw[inliers, i], raw[inliers, j], s=1, c="tab:red", alpha=0.4, label="raw")
        ax.scatter(corrected[inliers, i], corrected[inliers, j], s=1, c="tab:blue", alpha=0.4, label="corrected")
        if (~inliers).any():
            ax.scatter(raw[~inliers, i], raw[~inliers, j], s=6, marker="x", c="k", label="outliers")
        circle = np.linspace(0, 2 * np.pi, 200)
        ax.plot(calibration.field_strength * np.cos(circle), calibration.field_strength * np.sin(circle),
                "k--", lw=0.7)
        ax.set_aspect("equal")
        ax.set_title(f"{name} projection (µT)")
        ax.set_xlabel(f"{name[0]} µT")
        ax.set_ylabel(f"{name[1]} µT")
    axes[0].legend(loc="upper right", markerscale=6, fontsize=8)
    norms = np.linalg.norm(corrected[inliers], axis=1)
    axes[3].hist(norms, bins=60, color="tab:blue")
    axes[3].axvline(calibration.field_strength, color="k", ls="--")
    axes[3].set_title("|corrected| (µT)")
    fig.suptitle(f"magnetometer: {q.get('model', '?')} model, verdict {q.get('verdict', '?')}, coverage "
                 f"{q.get('coverage_percent', 0):.0f} %, residual {q.get('residual_rms_percent', 0):.2f} % of "
                 f"{calibration.field_strength:.1f} µT, {q.get('outliers', 0)} outliers")
    fig.tight_layout()
    with atomic_output(path, "wb") as stream:
        fig.savefig(stream, format="png", dpi=90)
    plt.close(fig)
