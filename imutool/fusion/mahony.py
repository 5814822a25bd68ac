"""Mahony's explicit complementary filter (Mahony, Hamel, Pflimlin 2008) with an integral term.

Each sample: e = a × v̂ + m × ŵ (measured × estimated directions in the body frame), integral += Ki·e·dt,
q ← normalise(q + ½ q ⊗ (ω + Kp·e + integral)·dt). The integral term converges to −(gyro bias).
Native earth frame NWU (field reference in the x-z plane, from the current estimate as in the x-io code).
"""

from __future__ import annotations

import numpy as np

from imutool.fusion import arrays
from imutool.fusion.base import Algorithm, Param

NATIVE = "nwu"


def mahony(gyr, acc, mag=None, dt=None, kp: float = 0.5, ki: float = 0.0, q0=None, frame: str = "ned",
           time=None, integral=None) -> np.ndarray:
    """(N, 4) body→earth [w, x, y, z] in earth ``frame`` from (N, 3) arrays.

    gyr rad/s; acc and mag any unit; mag None → 6D, NaN mag rows → 6D for that sample. ``kp`` rad/s,
    ``ki`` rad/s²; ``integral``: a float64 (3,) array, rad/s, the initial integral term, updated in place to
    its final value (≈ −gyro bias; default zeros). Other arguments as
    :func:`imutool.fusion.madgwick`.
    """
    from imutool.fusion import _kernels

    gyr, acc, mag, dt = arrays.samples(gyr, acc, mag, dt, time)
    q0, start = arrays.start_quaternion(q0, acc, mag, frame, NATIVE)
    state = arrays.state("mahony: integral", integral)
    out = arrays.run_kernel(_kernels.mahony, gyr, acc, mag, dt, q0, start, float(kp), float(ki), state)
    return arrays.positive_w(arrays.to_frame(out, NATIVE, frame, in_place=True))


def run(recording, params) -> np.ndarray:
    mag = arrays.held_mag(recording)
    return mahony(recording.gyr, recording.acc, mag, dt=arrays.timesteps(recording.time), frame=NATIVE,
                  kp=params["kp"], ki=params["ki"])


def blocks(recording, params, out):
    """Algorithm.blocks: ``run``'s rows into ``out``, a block at a time (the same numbers)."""
    from imutool.fusion import _kernels
    yield from arrays.kernel_blocks(_kernels.mahony, recording, out, NATIVE, float(params["kp"]),
                                    float(params["ki"]))


ALGORITHM = Algorithm(
    name="mahony",
    doc="Mahony explicit complementary filter with proportional and integral gains.",
    run=run,
    blocks=blocks,
    frame=NATIVE,
    params={
        # the BROAD benchmark's best single setting (Laidig et al. 2021)
        "kp": Param(0.74, "proportional gain, rad/s", 0.0, 100.0),
        "ki": Param(0.0012, "integral gain (gyro-bias estimation), rad/s²", 0.0, 100.0),
    },
)
