"""Orientation fusion: ``fuse(recording)`` → Orientation, and the batch filters on bare arrays.

    from imutool.fusion import fuse, madgwick
    ori = fuse(rec, algorithm="madgwick", frame="enu", beta=0.05)
    quat = madgwick(gyr, acc, mag, dt=0.01, beta=0.1)        # (N, 4) [w, x, y, z], NED by default
"""

from __future__ import annotations

import os

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError
from imutool.fusion import arrays, registry
from imutool.fusion.ecompass import ecompass, triad
from imutool.fusion.madgwick import madgwick
from imutool.fusion.mahony import mahony
from imutool.fusion.registry import algorithms
from imutool.orientation import Orientation
from imutool.recording import Recording

__all__ = ["fuse", "start", "Run", "algorithms", "madgwick", "mahony", "ecompass", "triad", "RESTART_GAP"]

#: seconds without a sample after which the filter restarts from the accelerometer (+ magnetometer), or
#: 10 sample periods for slow recordings; not called max_gap: an algorithm may have a parameter of that name
RESTART_GAP = 0.5


def fuse(recording: Recording, algorithm: str | None = None, frame: str = "ned", calibration=None,
         mag: bool | None = None, restart_gap: float | None = None, **params) -> Orientation:
    """Orientation (body→earth in ``frame``, "ned" or "enu") of every IMU sample of ``recording``.

    ``algorithm``: a registry name (None → ``registry.default()``, chosen by its rule); ``params``: its
    parameters (``imutool fuse --list``). Every algorithm's quaternions have w ≥ 0.
    ``calibration``: a Calibration or a YAML path, applied first (``recording`` itself is not modified); its
    measured ``noise`` section, when present, sets the noise parameters the algorithm has (``from_noise``)
    that ``params`` does not give.
    ``mag``: None uses the magnetometer when the recording has one; True requires it; False runs 6D.
    A gap longer than ``restart_gap`` s (None: 0.5 s or 10 sample periods, the longer) re-initialises the
    filter; the restart times are in ``meta["restarts"]``.
    NaN samples: NaN gyro holds the orientation, NaN acc/mag skips that correction; rows before the first
    usable accelerometer sample are NaN (``meta["unknown"]`` counts them).
    A :class:`~imutool.rig.Rig` (several IMUs) is fused as its virtual IMU (:func:`imutool.multi.virtual_imu`,
    ``calibration`` its rig calibration), in the reference sensor's frame; ``meta["virtual_imu"]`` tells how.
    """
    run = start(recording, algorithm, frame, calibration, mag, restart_gap, **params)
    for _ in run:
        pass
    return run.orientation


def start(recording: Recording, algorithm: str | None = None, frame: str = "ned", calibration=None,
          mag: bool | None = None, restart_gap: float | None = None, **params) -> "Run":
    """A :func:`fuse` checked and set up but not run: iterating the :class:`Run` fuses it block by block."""
    from imutool.rig import Rig
    rig = isinstance(recording, Rig)
    algo, values, frame, own = setup(algorithm, frame, None if rig else calibration, restart_gap, params)
    if len(recording) == 0:
        raise ImutoolError("recording has no IMU samples")
    if rig:
        from imutool.multi import load_rig_calibration, virtual_imu
        recording = virtual_imu(recording, load_rig_calibration(calibration) if calibration is not None else None)
        own = None          # each sensor's own was applied
        noise = recording.meta["virtual_imu"]["noise"]      # the average's (≈ 1/√N of one sensor's)
        if noise is not None and algo.from_noise is not None:    # explicit parameters win
            values = algo.resolve({**algo.from_noise(noise), **params})
    if own is not None:
        recording = own.apply(recording)
    _check_sensors(recording, algo)
    run = Run(_choose_mag(recording, algo, mag), algo, values, frame, restart_gap)
    if "virtual_imu" in recording.meta:     # how several IMUs became this one: kept with the output
        run.orientation.meta["virtual_imu"] = recording.meta["virtual_imu"]
    return run


def setup(algorithm, frame: str, calibration, restart_gap, params: dict) -> tuple:
    """(algorithm, its parameter values, frame, Calibration or None) of a fusion, checked; a calibration's
    measured noise sets the parameters that ``params`` does not give. ``calibration`` a Calibration, a YAML
    path, or (a rig's) anything else, passed on."""
    algo = registry.get(algorithm)
    values = algo.resolve(params)
    frame = frame.lower()
    if frame not in rotations.FRAMES:
        raise ImutoolError(f"unknown earth frame {frame!r} (choose from ned, enu)")
    if restart_gap is not None and not restart_gap > 0:
        raise ImutoolError(f"restart_gap must be positive seconds, got {restart_gap!r}")
    if isinstance(calibration, (str, os.PathLike)):
        from imutool.calibration.model import load_calibration
        calibration = load_calibration(calibration)
    noise = getattr(calibration, "noise", None)
    if noise is not None and algo.from_noise is not None:   # measured noise; explicit parameters win
        values = algo.resolve({**algo.from_noise(noise), **params})
    return algo, values, frame, calibration


#: a mean |a| below this cannot include gravity (9.8 m/s²), m/s²
MIN_GRAVITY = 4.0


def _check_sensors(recording: Recording, algo) -> None:
    """An accelerometer that does not measure gravity, or no gyroscope for a filter that needs one, is an
    error that says what to do."""
    norms = np.sqrt(np.einsum("ij,ij->i", recording.acc, recording.acc))
    finite = norms[np.isfinite(norms)]
    if len(finite) and float(finite.mean()) < MIN_GRAVITY:
        raise ImutoolError(f"mean |a| = {finite.mean():.1f} m/s²: linear acceleration with gravity removed? "
                           f"the filters need the specific force (gravity included, ≈ 9.8 m/s² at rest)")
    if algo.name != "ecompass" and not np.isfinite(recording.gyr).any():
        raise ImutoolError("no gyroscope samples (accelerometer/magnetometer only): use -a ecompass")


class Run:
    """One fusion of a recording. ``orientation`` holds the output from the start (rows not yet fused are
    undefined); iterating fuses it, yielding the number of leading rows that are final (in the output frame),
    so that a writer can follow the filter; ``meta`` is complete when the iteration ends."""

    def __init__(self, recording: Recording, algo, values: dict, frame: str, restart_gap: float | None):
        self.recording, self.algo, self.values = recording, algo, values
        dt = arrays.timesteps(recording.time)
        gaps = np.flatnonzero(dt[1:] > (RESTART_GAP if restart_gap is None else restart_gap)) + 1
        if restart_gap is None:   # >= RESTART_GAP: its gaps are among those found; dt is ours to partition
            steps = dt[gaps]
            restart_gap = max(RESTART_GAP, 10 * _median_in_place(dt))
            gaps = gaps[steps > restart_gap]
        self.starts = np.concatenate([[0], gaps, [len(recording)]]).astype(int)
        meta = {"algorithm": algo.name, "params": values, "frame": frame, "mag": recording.has_mag,
                "restarts": recording.time[self.starts[1:-1]].tolist(), "restart_gap": restart_gap,
                "source": dict(recording.meta)}
        self.orientation = Orientation(recording.time, np.empty((len(recording), 4)), frame, meta)

    def __iter__(self):
        rec, ori = self.recording, self.orientation
        done = 0
        for a, b in zip(self.starts[:-1], self.starts[1:]):
            segment = rec if b - a == len(rec) else rec.slice(rec.time[a], rec.time[b] if b < len(rec) else None)
            for stop in self._segment_rows(segment, a, b):
                _to_frame(ori.quat[done:a + stop], self.algo.frame, ori.frame)
                arrays.positive_w(ori.quat[done:a + stop])
                done = a + stop
                yield done
        ori.meta.update(nan_gyr=arrays.nan_rows(rec.gyr), nan_acc=arrays.nan_rows(rec.acc),
                        unknown=arrays.nan_rows(ori.quat))

    def in_background(self):
        """Iterate this run in a thread of its own (the filters release the GIL), yielding its counts here as
        they come; its error is raised here. Leaving the loop early stops the thread after its block."""
        import queue
        import threading

        counts, stop = queue.SimpleQueue(), threading.Event()

        def work():
            try:
                for done in self:
                    counts.put(done)
                    if stop.is_set():
                        return
                counts.put(None)
            except BaseException as exc:   # handed to the consumer, raised there
                counts.put(exc)

        thread = threading.Thread(target=work, name="imutool-fuse", daemon=True)
        thread.start()
        try:
            while (item := counts.get()) is not None:
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()

    def _segment_rows(self, segment: Recording, a: int, b: int):
        """The algorithm's rows of ``segment`` as rows a:b of the output (native frame), block by block when
        it can; an algorithm without blocks over the whole recording hands over its own array (no copy)."""
        if self.algo.blocks is not None:
            yield from self.algo.blocks(segment, self.values, self.orientation.quat[a:b])
            return
        quat = self.algo.run(segment, self.values)
        own = quat.dtype == np.float64 and quat.flags.c_contiguous and quat.flags.writeable and quat.flags.owndata
        if b - a == len(self.orientation) and own and quat.shape == (b - a, 4):
            self.orientation.quat = quat
        else:
            self.orientation.quat[a:b] = quat
        yield b - a


def _to_frame(quat: np.ndarray, native: str, frame: str) -> None:
    """Re-express the rows ``quat`` (a C-contiguous block of a fresh (N, 4) array) from the ``native`` earth
    frame in ``frame``, in place (compiled p ⊗ q, as ``arrays.to_frame``)."""
    if native != frame and len(quat):
        from imutool.fusion import _kernels
        _kernels.left_multiply(rotations.change_frame([1.0, 0.0, 0.0, 0.0], native, frame), quat, quat)


def _median_in_place(values: np.ndarray) -> float:
    """np.median of NaN-free ``values``, which are reordered (no copy; and no np.median, whose NaN check
    imports numpy.ma: 11 ms of start-up)."""
    k = len(values) // 2
    values.partition((k - 1, k) if len(values) % 2 == 0 else k)
    return float((values[k - 1] + values[k]) / 2) if len(values) % 2 == 0 else float(values[k])


def _choose_mag(recording: Recording, algo, mag) -> Recording:
    _mag_error(recording.has_mag, algo, mag)
    if mag is False and recording.mag is not None:
        return Recording(recording.time, recording.acc, recording.gyr, None, None, recording.temperature,
                         recording.meta)
    return recording


def _mag_error(has_mag: bool, algo, mag) -> None:
    """The error when ``mag`` (None: use it if there, True: require it, False: ignore it) and the
    algorithm's needs do not fit a recording with (``has_mag``) or without magnetometer samples."""
    if mag is False:
        if algo.needs_mag:
            raise ImutoolError(f"{algo.name} needs a magnetometer; it cannot run without (drop --no-mag)")
        return
    if not has_mag and (mag or algo.needs_mag):
        raise ImutoolError(f"{algo.name}: the recording has no magnetometer samples, so it cannot run 9D "
                           f"(use --no-mag or mag=False for 6D)")
