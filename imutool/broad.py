"""Reader for BROAD trials (Laidig et al. 2021, CC-BY-4.0): real IMU data with optical ground truth.

The dataset is not shipped with imutool; tests and benchmarks read it from ``../shared/datasets/broad``.
Needs ``h5py`` (the ``test`` extra).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imutool.orientation import Orientation
from imutool.recording import Recording


def load_trial(path) -> tuple[Recording, Orientation, np.ndarray]:
    """(recording, ENU ground truth, movement mask) of one BROAD ``.hdf5`` trial.

    Times are sample index / sampling_rate (285.714 Hz); the magnetometer shares the IMU timestamps.
    Ground-truth rows where markers were occluded are NaN.
    """
    import h5py

    with h5py.File(path, "r") as f:
        rate = float(f.attrs["sampling_rate"])
        gyr, acc, mag = (np.asarray(f[k], float) for k in ("imu_gyr", "imu_acc", "imu_mag"))
        truth = np.asarray(f["opt_quat"], float)
        movement = np.asarray(f["movement"], bool)
    time = np.arange(len(acc)) / rate
    name = Path(path).stem
    recording = Recording(time=time, acc=acc, gyr=gyr, mag=mag, mag_time=time.copy(),
                          meta={"source": "BROAD", "trial": name})
    return recording, Orientation(time, truth, frame="enu", meta={"trial": name}), movement
