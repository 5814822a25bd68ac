"""Fusion of a recording streamed block by block (``formats.stream``), in constant memory, with the numbers
of :func:`imutool.fusion.fuse` on the whole recording, bit for bit.

What the whole fusion takes from the whole recording is found by a first pass over the stream
(:class:`Survey`): the median time step (exactly: the distinct steps are counted, :class:`StepCounts`), which
sets VQF's sampling time and the default restart gap; the first usable accelerometer sample and the first
magnetometer sample after it (the initial orientation); the sensor checks of ``fusion.start``. The second
pass fuses each block from the filter state the block before left.

Streamed: ``madgwick``, ``mahony``, ``mekf``, online ``vqf``. Not streamed (:class:`Fallback`: the caller
fuses the recording whole): the offline algorithms that use the whole recording at once (``mekf
smooth=true``, ``vqf offline=true``), the other algorithms, recordings with a gap that re-initialises the
filter, and time steps too irregular to count (more than exact.MAX_DISTINCT distinct values).
"""

from __future__ import annotations

import numpy as np

from imutool.errors import ImutoolError
from imutool.exact import StepCounts as _StepCounts
from imutool.exact import TooIrregular
from imutool.formats.stream import Fallback
from imutool.fusion import RESTART_GAP, MIN_GRAVITY, _to_frame, arrays, setup

class StepCounts(_StepCounts):
    """exact.StepCounts; too many distinct steps to count is a :class:`Fallback`."""

    def add(self, steps: np.ndarray) -> None:
        try:
            super().add(steps)
        except TooIrregular as exc:
            raise Fallback(str(exc)) from None


class Survey:
    """What the whole fusion needs to know of the recording before its first sample, from one pass over the
    (calibrated) blocks: sample count, time steps, the first usable accelerometer sample (row and value)
    and the first magnetometer sample after it, and the sums of the sensor checks.

    ``times``: the pass sees only the timestamps (an MCAP's message indexes, no decompression); the rest is
    then found as the fusion reaches it (:meth:`follow`): the first usable accelerometer sample's block
    must then hold the magnetometer sample of the initial orientation, and the sensor checks end the
    fusion (its output discarded) instead of preventing it."""

    def __init__(self, blocks, restart_gap, has_mag: bool, times: bool = False):
        self.n, self.steps, self.has_mag, self.deferred = 0, StepCounts(), has_mag, times
        self.start, self.acc0, self.mag0 = -1, None, None
        self.norm_sum, self.norm_count, self.gyro = 0.0, 0, False
        self.bad_step, last, first_step = None, None, None
        limit = RESTART_GAP if restart_gap is None else restart_gap
        for block in blocks:
            time = block if times else block.time
            steps = np.diff(time, prepend=time[0] if last is None else last)
            if last is None:
                steps = steps[1:]
            if self.bad_step is None and len(steps) and not steps.min() > 0:
                j = int(np.flatnonzero(~(steps > 0))[0])
                if last is None:      # steps[j] = time[j + 1] - time[j]
                    self.bad_step = (self.n + j + 1, float(steps[j]), time[j], time[j + 1])
                else:                 # steps[j] = time[j] - (time[j - 1], or the last block's last)
                    self.bad_step = (self.n + j, float(steps[j]), last if j == 0 else time[j - 1], time[j])
            if first_step is None and len(steps):
                first_step = steps[0]
            if (steps > limit).any():
                raise Fallback("a gap re-initialises the filter")
            self.steps.add(steps)
            if not times:
                self._see(block, self.n)
            last = time[-1]
            self.n += len(time)
        if first_step is not None:
            self.steps.add(np.array([first_step]))     # timesteps: dt[0] = dt[1]

    def _see(self, block, offset: int) -> None:
        """Tally ``block`` (rows from ``offset``): the sensor checks' sums, the first usable samples."""
        norms = np.sqrt(np.einsum("ij,ij->i", block.acc, block.acc))
        finite = norms[np.isfinite(norms)]
        self.norm_sum, self.norm_count = self.norm_sum + float(finite.sum()), self.norm_count + len(finite)
        self.gyro = self.gyro or bool(np.isfinite(block.gyr).any())
        mag = block.mag if block.has_mag else None
        if not self.deferred:
            self.has_mag = self.has_mag or mag is not None
        if self.start < 0:
            row = arrays.first_valid(block.acc)
            if row >= 0:
                self.start, self.acc0 = offset + row, block.acc[row].copy()
        if self.start >= 0 and self.mag0 is None and mag is not None:
            row = arrays.first_valid(mag, max(self.start - offset, 0))
            if row >= 0:
                self.mag0 = mag[row].copy()
        if self.deferred and self.start >= offset and self.mag0 is None and self.has_mag:
            raise Fallback("the initial orientation's magnetometer sample is in a later block")

    def follow(self, blocks):
        """``blocks``, each tallied before it is fused when the survey saw only timestamps; then the checks."""
        if not self.deferred:
            yield from blocks
            return
        offset = 0
        for block in blocks:
            self._see(block, offset)
            offset += len(block)
            yield block
        self._check_values(None)

    def dt(self) -> float:
        """The median time step (s), as np.median of ``arrays.timesteps``."""
        return self.steps.median() if self.n > 1 else 0.01

    def check(self, algo, mag) -> None:
        """fusion.start's errors for the whole recording, in its order (those it can give before the fusion)."""
        from imutool.fusion import _mag_error
        if self.n == 0:
            raise ImutoolError("recording has no IMU samples")
        if self.deferred:      # the errors that come before these are not known yet: the whole fusion says them
            try:
                _mag_error(self.has_mag, algo, mag)
            except ImutoolError:
                raise Fallback("an error after the sensor checks") from None
            if self.bad_step is not None:
                raise Fallback("an error after the sensor checks")
            self.algo = algo
            return
        self._check_values(algo)
        _mag_error(self.has_mag, algo, mag)
        if self.bad_step is not None:
            i, step, t0, t1 = self.bad_step
            what = "does not advance (duplicate timestamp)" if step == 0 else "goes backwards"
            raise ImutoolError(f"time {what} at sample {i} ({t0:.9g} s -> {t1:.9g} s)")

    def _check_values(self, algo) -> None:
        algo = algo or self.algo
        mean = self.norm_sum / self.norm_count if self.norm_count else None
        if mean is not None and mean < MIN_GRAVITY:
            raise ImutoolError(f"mean |a| = {mean:.1f} m/s²: linear acceleration with gravity removed? "
                               f"the filters need the specific force (gravity included, ≈ 9.8 m/s² at rest)")
        if algo.name != "ecompass" and not self.gyro:
            raise ImutoolError("no gyroscope samples (accelerometer/magnetometer only): use -a ecompass")


def fused(stream, algorithm=None, frame: str = "ned", calibration=None, mag: bool | None = None,
          restart_gap: float | None = None, survey_values: bool = False, **params):
    """(meta, blocks): the orientation of ``stream`` (a formats.stream.Stream) as (time (k,), quat (k, 4))
    blocks in ``frame``, the same rows as ``fusion.fuse`` of the whole recording; ``meta`` (algorithm,
    params, frame, mag, restarts, restart_gap, unknown) is complete when the blocks are all taken.
    The survey pass runs here; :class:`Fallback` when the fusion cannot be streamed. An MCAP's survey reads
    its timestamps only, so a Fallback may come with the first block; ``survey_values`` (output that
    cannot be taken back: stdout) reads every block in the survey, so that none can come after it."""
    algo, values, frame, calibration = setup(algorithm, frame, calibration, restart_gap, params)
    kernel = _KERNELS.get(algo.name)
    if kernel is None:
        raise Fallback(f"{algo.name} is fused whole")
    if values.get("smooth") or values.get("offline"):
        raise Fallback("an offline algorithm uses the whole recording at once")

    def blocks():
        for block in stream:
            if calibration is not None:
                block = calibration.apply(block)
            if mag is False and block.mag is not None:
                block = type(block)(block.time, block.acc, block.gyr, None, None, block.temperature, block.meta)
            yield block

    times = None if survey_values else getattr(stream, "times", None)
    if times is not None:
        survey = Survey(times(), restart_gap, stream.paired and mag is not False, times=True)
    else:
        survey = Survey(blocks(), restart_gap, False)
    survey.check(algo, mag)
    meta = {"algorithm": algo.name, "params": values, "frame": frame, "mag": survey.has_mag, "restarts": [],
            "restart_gap": max(RESTART_GAP, 10 * survey.dt()) if restart_gap is None else restart_gap,
            "source": dict(stream.meta), "unknown": 0, "samples": survey.n}
    return meta, _oriented(kernel(survey, algo, values, survey.follow(blocks())), algo.frame, frame, meta)


def _oriented(blocks, native: str, frame: str, meta: dict):
    for time, quat in blocks:
        _to_frame(quat, native, frame)
        arrays.positive_w(quat)
        meta["unknown"] += arrays.nan_rows(quat)
        yield time, quat


def _rows_from_start(survey, blocks):
    """(block, its first row index, the rows from the survey's start on (slice)) of each block."""
    offset = 0
    for block in blocks:
        n = len(block)
        yield block, offset, slice(min(max(survey.start - offset, 0), n), n)
        offset += n


def _steps(block, last):
    dt = np.empty(len(block))
    np.subtract(block.time[1:], block.time[:-1], out=dt[1:])
    dt[0] = block.time[0] - last if last is not None else (dt[1] if len(dt) > 1 else 0.01)
    return dt


def _q0(survey, native: str, mag_used: bool) -> np.ndarray:
    mag = survey.mag0[None] if mag_used and survey.mag0 is not None else None
    return np.ascontiguousarray(arrays.initial_quaternion(survey.acc0[None], mag, native, 0))


def _kernel_filter(name: str):
    """A filter of _kernels (madgwick, mahony) over the blocks, as arrays.kernel_blocks runs it."""
    def run(survey, algo, values, blocks):
        from imutool.fusion import _kernels

        kernel = getattr(_kernels, name)
        args = (float(values["beta"]), values["variant"] == "xio", float(values["zeta"])) if name == "madgwick" \
            else (float(values["kp"]), float(values["ki"]))
        native = algo.frame
        state, last = np.zeros(7), None
        for block, offset, rows in _rows_from_start(survey, blocks):
            quat = np.full((len(block), 4), np.nan)
            dt = _steps(block, last)
            last = block.time[-1]
            a = rows.start
            if offset <= survey.start < offset + len(block):
                state[3:] = _q0(survey, native, block.has_mag)
                quat[a] = state[3:]
                arrays.positive_w(quat[a:a + 1])
                a += 1
            if a < len(block) and survey.start >= 0:
                b = len(block)
                mag = block.mag if block.has_mag else None
                bad = kernel(block.gyr[a:b], block.acc[a:b], None if mag is None else mag[a:b], dt[a:b],
                             state[3:].copy(), quat[a:b], *args, state)
                if bad:
                    name_, index = bad
                    if name_ == "dt":
                        raise ImutoolError(f"dt must be positive and finite, got {float(dt[a + index])!r} at "
                                           f"sample {offset + a + index}")
                    raise ImutoolError(f"{name_}: infinite value at sample {offset + a + index}")
                arrays.positive_w(quat[a:b])
            yield block.time, quat
    return run


def _mekf(survey, algo, values, blocks):
    """The mekf kernel over the blocks, as mekf._blocks runs it (forward only)."""
    from imutool.fusion import _mekf, mekf

    state, last, q0 = np.zeros(_mekf.STATE_SIZE), None, None
    for block, offset, rows in _rows_from_start(survey, blocks):
        quat = np.full((len(block), 4), np.nan)
        dt = _steps(block, last)
        last = block.time[-1]
        if survey.start >= 0 and rows.start < len(block):
            if q0 is None:    # the start is known (the survey, or follow() for this block)
                q0 = _q0(survey, "ned", True)
                keywords = mekf.settings({**mekf._DEFAULTS, **values}, survey.mag0 is not None)
            a = rows.start
            if block.has_mag:
                mag, mag_new = block.mag, None
            else:
                mag, mag_new = block.gyr, np.zeros(len(block), np.uint8)
            steps = dt[a:]
            if offset + a == survey.start:
                steps = steps.copy()
                steps[0] = 0.0
            _mekf.run(block.gyr[a:], block.acc[a:], mag[a:], None if mag_new is None else mag_new[a:], steps, q0,
                      quat[a:], None, None, None, None, state, direction=1.0, **keywords)
            arrays.positive_w(quat[a:])
        yield block.time, quat


def _vqf(survey, algo, values, blocks):
    """The vqf package's online filter over the blocks, as vqf.blocks runs it (the median step as dt)."""
    import vqf as _vqf_package

    from imutool.fusion import vqf

    options = {"tauAcc": values["tau_acc"], "tauMag": values["tau_mag"],
               "motionBiasEstEnabled": values["motion_bias"], "restBiasEstEnabled": values["rest_bias"],
               "magDistRejectionEnabled": values["mag_rejection"]}
    filter_ = _vqf_package.VQF(survey.dt(), **options)
    for block in blocks:
        gyr, acc = vqf._zeros_for_nan(block.gyr), vqf._zeros_for_nan(block.acc)
        mag = vqf._zeros_for_nan(block.mag) if block.has_mag else None
        result = filter_.updateBatch(gyr, acc, mag)
        quat = np.array(result["quat9D" if mag is not None else "quat6D"], dtype=np.float64, order="C")
        arrays.positive_w(quat)
        yield block.time, quat


_KERNELS = {"madgwick": _kernel_filter("madgwick"), "mahony": _kernel_filter("mahony"), "mekf": _mekf,
            "vqf": _vqf}
