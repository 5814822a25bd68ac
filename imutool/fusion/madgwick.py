"""Madgwick's gradient-descent orientation filter (S. Madgwick, 2010 internal report), 6D and 9D.

Each sample: q̇ = ½ q ⊗ ω − β ∇f/‖∇f‖ with f the accelerometer (and magnetometer) objective, then
q ← normalise(q + q̇·dt). Native earth frame NWU (gravity reference +z, field reference in the x-z plane).

``variant="paper"`` follows the report's equations; ``variant="xio"`` reproduces the original x-io C code,
whose variables named ``_2bx/_2bz`` hold bx/bz (the field reference is half the paper's), which is what the
published BROAD numbers were computed with.
"""

from __future__ import annotations

import numpy as np

from imutool.fusion import arrays
from imutool.fusion.base import Algorithm, Param

NATIVE = "nwu"
VARIANTS = ("paper", "xio")


def madgwick(gyr, acc, mag=None, dt=None, beta: float = 0.1, variant: str = "paper", q0=None,
             frame: str = "ned", time=None, zeta: float = 0.0, bias=None) -> np.ndarray:
    """(N, 4) body→earth [w, x, y, z] in earth ``frame`` from (N, 3) arrays.

    gyr rad/s; acc and mag any unit (directions only); mag None → 6D; a NaN mag row → 6D for that sample
    (pass ``Recording.mag_held()`` for a zero-order hold). ``dt`` s (scalar or (N,)) or ``time`` s (N,).
    ``beta`` rad/s. ``q0``: orientation at the first sample in ``frame`` (default: TRIAD of the first sample);
    the filter updates from the second sample on (row i uses the gyro rate over (t[i-1], t[i]]).
    ``zeta`` rad/s²: the report's gyro-bias drift compensation (§3.6; 0 = off); ``bias``: a float64 (3,)
    array, rad/s, the initial bias estimate, updated in place to its final value (default zeros).
    """
    from imutool.fusion import _kernels

    if variant not in VARIANTS:
        raise ValueError(f"madgwick: variant must be one of {VARIANTS}, got {variant!r}")
    gyr, acc, mag, dt = arrays.samples(gyr, acc, mag, dt, time)
    q0, start = arrays.start_quaternion(q0, acc, mag, frame, NATIVE)
    state = arrays.state("madgwick: bias", bias)
    out = arrays.run_kernel(_kernels.madgwick, gyr, acc, mag, dt, q0, start, float(beta), variant == "xio",
                            float(zeta), state)
    return arrays.positive_w(arrays.to_frame(out, NATIVE, frame, in_place=True))


def run(recording, params) -> np.ndarray:
    mag = arrays.held_mag(recording)
    return madgwick(recording.gyr, recording.acc, mag, dt=arrays.timesteps(recording.time), frame=NATIVE,
                    beta=params["beta"], variant=params["variant"], zeta=params["zeta"])


def blocks(recording, params, out):
    """Algorithm.blocks: ``run``'s rows into ``out``, a block at a time (the same numbers)."""
    from imutool.fusion import _kernels
    yield from arrays.kernel_blocks(_kernels.madgwick, recording, out, NATIVE, float(params["beta"]),
                                    params["variant"] == "xio", float(params["zeta"]))


ALGORITHM = Algorithm(
    name="madgwick",
    doc="Madgwick gradient-descent filter (2010 report; variant=xio: the x-io C code).",
    run=run,
    blocks=blocks,
    frame=NATIVE,
    params={
        "beta": Param(0.1, "gain of the gradient step, rad/s", 0.0, 10.0),
        "zeta": Param(0.0, "gyro-bias drift gain (report §3.6), rad/s²; 0 = off", 0.0, 10.0),
        "variant": Param("paper", "paper: the report's equations; xio: the x-io C code (bx/bz halved)",
                         choices=VARIANTS),
    },
)
