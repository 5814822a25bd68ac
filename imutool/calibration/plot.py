"""The ``--plot`` PNGs: a magnetometer fit (raw vs corrected samples in three projections and |field|) and
Allan deviation curves with the noise parameters' lines.

Needs matplotlib (the optional ``plot`` extra), imported only here.
"""

from __future__ import annotations

import numpy as np

from imutool.errors import ImutoolError


def _pyplot():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImutoolError("--plot needs matplotlib: pip install 'imutool[plot]'") from None
    return plt


def _save(fig, path) -> None:
    from imutool.fileio import atomic_output

    with atomic_output(path, "wb") as stream:
        fig.savefig(stream, format="png", dpi=90)


def plot_mag(raw, calibration, inliers, path) -> None:
    """Write a PNG to ``path``: XY/XZ/YZ projections of raw and corrected samples (µT), outliers marked,
    and the histogram of |corrected| against the field strength."""
    plt = _pyplot()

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
    _save(fig, path)
    plt.close(fig)


_UNITS = {"gyroscope": ("rad/s", "rad/s/√Hz", "rad/s²/√Hz"),
          "accelerometer": ("m/s²", "m/s²/√Hz", "m/s³/√Hz")}


def plot_allan(allan: dict, noise, path) -> None:
    """Write a PNG to ``path``: per sensor (``allan``: name → AllanDeviation) the Allan deviation of each
    axis with its 68 % interval, and the fitted −½ (N/√τ) and +½ (K√(τ/3)) lines of ``noise``."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(allan), figsize=(7.5 * len(allan), 5), squeeze=False)
    for ax, (name, curve) in zip(axes[0], allan.items()):
        unit, density, walk = _UNITS[name]
        found = getattr(noise, name)
        for axis, colour in zip(range(3), ("tab:red", "tab:green", "tab:blue")):
            label = "xyz"[axis]
            ax.fill_between(curve.tau, curve.low[:, axis], curve.high[:, axis], color=colour, alpha=0.15, lw=0)
            text = (f"{label}: N {found['noise_density'][axis]:.3g} {density}, "
                    f"K {found['random_walk'][axis]:.3g} {walk}")
            ax.loglog(curve.tau, curve.adev[:, axis], color=colour, label=text)
            ax.loglog(curve.tau, found["noise_density"][axis] / np.sqrt(curve.tau), color=colour, ls=":", lw=0.8)
            ax.loglog(curve.tau, found["random_walk"][axis] * np.sqrt(curve.tau / 3), color=colour, ls="--", lw=0.8)
        ax.set_title(f"{name}: overlapping Allan deviation (68 % interval)")
        ax.set_xlabel("τ (s)")
        ax.set_ylabel(f"σ(τ) ({unit})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
