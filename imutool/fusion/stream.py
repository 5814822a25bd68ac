"""Fusion of a recording streamed block by block (``formats.stream``), in constant memory, with the numbers
of :func:`imutool.fusion.fuse` on the whole recording, bit for bit.

What the whole fusion takes from the whole recording is found by a first pass over the stream
(:class:`Survey`): the median time step (exactly: the distinct steps are counted, :class:`StepCounts`), which
sets VQF's sampling time and the default restart gap; the first usable accelerometer sample and the first
magnetometer sample after it (the initial orientation); the sensor checks of ``fusion.start``. The second
pass fuses each block from the filter state the block before left.

A gap that re-initialises the filter (``restart_gap``) cuts the recording into segments, each fused from a
fresh filter as ``fusion.Run`` does: the survey keeps the steps of the pieces between the gaps that might
(longer than RESTART_GAP, or the restart_gap given), so that each segment's median step is known once the
whole recording's decides which gaps restart.

Streamed: ``madgwick``, ``mahony``, ``mekf``, online ``vqf``. Not streamed (:class:`Fallback`: the caller
fuses the recording whole): the offline algorithms that use the whole recording at once (``mekf
smooth=true``, ``vqf offline=true``), the other algorithms, and time steps too irregular to count (more
than exact.MAX_DISTINCT distinct values).
"""

from __future__ import annotations

import numpy as np

from imutool import parallel
from imutool.errors import ImutoolError
from imutool.exact import StepCounts as _StepCounts
from imutool.exact import TooIrregular
from imutool.formats.stream import Fallback
from imutool.fusion import MIN_GRAVITY, RESTART_GAP, _to_frame, arrays, setup


class StepCounts(_StepCounts):
    """exact.StepCounts; too many distinct steps to count is a :class:`Fallback`."""

    def _merge(self, values: np.ndarray, counts: np.ndarray) -> None:
        try:
            super()._merge(values, counts)
        except TooIrregular as exc:
            raise Fallback(str(exc)) from None


class Piece:
    """Rows of the recording between two steps longer than the restart limit: its first row and that
    row's time and step (the gap; None for the first piece), its other steps (counted), and, surveyed,
    its first usable accelerometer sample (row, value), the first usable magnetometer sample at or after
    it, and its first usable magnetometer sample at all."""

    def __init__(self, row: int, time: float, gap):
        self.row, self.time, self.gap, self.steps, self.first_step = row, time, gap, StepCounts(), None
        self.acc = self.mag_after = self.mag_first = None


class Segment:
    """Rows ``row`` … ``end`` − 1 fused from one fresh filter: ``start`` (the first usable accelerometer
    sample, −1: none yet), ``acc0`` and ``mag0`` for its initial orientation, ``dt`` its median step (s);
    ``state``: the filter's, kept by the kernel."""

    def __init__(self, row: int, end: int, dt: float, pieces: list):
        self.row, self.end, self.dt, self.state = row, end, dt, None
        self.start, self.acc0, self.mag0 = -1, None, None
        for k, piece in enumerate(pieces):
            if piece.acc is not None:
                self.start, self.acc0 = piece.acc
                later = (p.mag_first for p in pieces[k + 1:] if p.mag_first is not None)
                self.mag0 = piece.mag_after if piece.mag_after is not None else next(later, None)
                break


class Survey:
    """What the whole fusion needs to know of the recording before its first sample, from one pass over the
    (calibrated) blocks: sample count, time steps (of the whole and of each :class:`Piece`), each piece's
    first usable samples, the sensor checks' sums; then (:meth:`check`) the :class:`Segment` s.

    ``times``: the pass sees only the timestamps (an MCAP's message indexes, no decompression); the rest is
    then found as the fusion reaches it (:meth:`split`): the block holding a segment's first usable
    accelerometer sample must then hold the magnetometer sample of its initial orientation, and the sensor
    checks end the fusion (its output discarded) instead of preventing it."""

    def __init__(self, blocks, restart_gap, has_mag: bool, times: bool = False):
        self.n, self.steps, self.has_mag, self.deferred = 0, StepCounts(), has_mag, times
        self.restart_gap, self.pieces, self.segments = restart_gap, [], []
        self.norm_sum, self.norm_count, self.gyro = 0.0, 0, False
        self.bad_step, last = None, None
        limit = RESTART_GAP if restart_gap is None else restart_gap
        for block in blocks:
            time = block if times else block.time
            if not len(time):
                continue
            steps = np.empty(len(time))        # steps[i]: into row i; the first row of all has none
            np.subtract(time[1:], time[:-1], out=steps[1:])
            steps[0] = time[0] - last if last is not None else np.nan
            self._bad(steps, time, last)
            if last is None:
                self.pieces.append(Piece(0, float(time[0]), None))
            cuts = sorted({0, len(time), *np.flatnonzero(steps > limit).tolist()})
            for lo, hi in zip(cuts[:-1], cuts[1:]):
                if lo > 0 or (last is not None and steps[0] > limit):
                    self.pieces.append(Piece(self.n + lo, float(time[lo]), float(steps[lo])))
                piece = self.pieces[-1]
                inner = steps[lo + 1:hi] if self.n + lo == piece.row else steps[lo:hi]
                if piece.first_step is None and len(inner):
                    piece.first_step = float(inner[0])
                piece.steps.add(inner)
                if not times:
                    self._see(piece, block, lo, hi)
            self.steps.add(steps[1:] if last is None else steps)
            if not times:
                self._tally(block)
            last = time[-1]
            self.n += len(time)
        if self.n > 1:       # timesteps: dt[0] = dt[1], the step into the second row
            first = self.pieces[0].first_step
            self.steps.add(np.array([first if first is not None else self.pieces[1].gap]))

    def _bad(self, steps, time, last) -> None:
        """Note the first step that is not positive (the whole fusion's error, said in :meth:`check`)."""
        head = steps[1:] if last is None else steps
        if self.bad_step is None and len(head) and not head.min() > 0:
            j = int(np.flatnonzero(~(head > 0))[0]) + (1 if last is None else 0)
            before = time[j - 1] if j > 0 else last
            self.bad_step = (self.n + j, float(steps[j]), before, time[j])

    def _tally(self, block) -> None:
        norms = np.sqrt(np.einsum("ij,ij->i", block.acc, block.acc))
        finite = norms[np.isfinite(norms)]
        self.norm_sum, self.norm_count = self.norm_sum + float(finite.sum()), self.norm_count + len(finite)
        self.gyro = self.gyro or bool(np.isfinite(block.gyr).any())
        if not self.deferred:
            self.has_mag = self.has_mag or block.has_mag

    @staticmethod
    def _see(piece, block, lo: int, hi: int) -> None:
        """The first usable samples of ``piece`` among rows lo:hi of ``block``."""
        mag = block.mag[lo:hi] if block.has_mag else None
        if piece.acc is None:
            row = arrays.first_valid(block.acc[lo:hi])
            if row >= 0:
                piece.acc = (block.row0 + lo + row, block.acc[lo + row].copy())
                if mag is not None:
                    after = arrays.first_valid(mag, row)
                    piece.mag_after = mag[after].copy() if after >= 0 else None
        elif piece.mag_after is None and mag is not None:
            after = arrays.first_valid(mag)
            piece.mag_after = mag[after].copy() if after >= 0 else None
        if piece.mag_first is None and mag is not None:
            first = arrays.first_valid(mag)
            piece.mag_first = mag[first].copy() if first >= 0 else None

    def check(self, algo, mag) -> None:
        """fusion.start's errors for the whole recording, in its order (those it can give before the
        fusion), then the segments."""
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
        else:
            self._check_values(algo)
            _mag_error(self.has_mag, algo, mag)
            if self.bad_step is not None:
                i, step, t0, t1 = self.bad_step
                what = "does not advance (duplicate timestamp)" if step == 0 else "goes backwards"
                raise ImutoolError(f"time {what} at sample {i} ({t0:.9g} s -> {t1:.9g} s)")
        self._segments()

    def _segments(self) -> None:
        """The segments: the pieces joined where their gap does not restart the filter (fusion.Run's rule)."""
        whole = self.steps.median() if self.n > 1 else 0.01
        self.restart = max(RESTART_GAP, 10 * whole) if self.restart_gap is None else self.restart_gap
        groups = []
        for piece in self.pieces:
            if piece.gap is None or piece.gap > self.restart:
                groups.append([piece])
            else:
                groups[-1].append(piece)
        for k, pieces in enumerate(groups):
            end = groups[k + 1][0].row if k + 1 < len(groups) else self.n
            self.segments.append(Segment(pieces[0].row, end, _median_step(pieces), pieces))

    def restarts(self) -> list:
        """The times (s) at which the filter is re-initialised (fusion.Run's ``meta["restarts"]``)."""
        return [self._time_at(segment.row) for segment in self.segments[1:]]

    def _time_at(self, row: int) -> float:
        return next(p.time for p in self.pieces if p.row == row)

    def split(self, blocks):
        """(block, [(segment, lo, hi)]) of each block: its rows lo:hi that belong to each segment; with a
        timestamps-only survey the block is first tallied and each segment's start found in it."""
        offset, k = 0, 0
        for block in blocks:
            n = len(block)
            block.row0 = offset
            if self.deferred:
                self._tally(block)
            slices = []
            lo = 0
            while lo < n:
                while self.segments[k].end <= offset + lo:
                    k += 1
                segment = self.segments[k]
                hi = min(n, segment.end - offset)
                if self.deferred and segment.start < 0:
                    self._find_start(segment, block, lo, hi)
                slices.append((segment, lo, hi))
                lo = hi
            offset += n
            yield block, slices
        if self.deferred:
            self._check_values(None)

    def _find_start(self, segment, block, lo: int, hi: int) -> None:
        row = arrays.first_valid(block.acc[lo:hi])
        if row < 0:
            return
        segment.start, segment.acc0 = block.row0 + lo + row, block.acc[lo + row].copy()
        if self.has_mag:
            mag = block.mag[lo:hi] if block.has_mag else np.empty((0, 3))
            after = arrays.first_valid(mag, row)
            if after < 0:
                raise Fallback("the initial orientation's magnetometer sample is in a later block")
            segment.mag0 = mag[after].copy()

    def _check_values(self, algo) -> None:
        algo = algo or self.algo
        mean = self.norm_sum / self.norm_count if self.norm_count else None
        if mean is not None and mean < MIN_GRAVITY:
            raise ImutoolError(f"mean |a| = {mean:.1f} m/s²: linear acceleration with gravity removed? "
                               f"the filters need the specific force (gravity included, ≈ 9.8 m/s² at rest)")
        if algo.name != "ecompass" and not self.gyro:
            raise ImutoolError("no gyroscope samples (accelerometer/magnetometer only): use -a ecompass")


def _median_step(pieces) -> float:
    """np.median of ``arrays.timesteps`` of the rows of ``pieces`` (one segment): every step but the one into
    its first row, and the second row's step again (dt[0] = dt[1]); 0.01 s for a single sample."""
    counts, second = StepCounts(), None
    for k, piece in enumerate(pieces):
        counts.merge(piece.steps)
        if k:
            counts.add(np.array([piece.gap]))
        if second is None:
            second = piece.first_step if piece.first_step is not None else (
                pieces[k + 1].gap if k + 1 < len(pieces) else None)
    if second is None:
        return 0.01
    counts.add(np.array([second]))
    return counts.median()


def fused(stream, algorithm=None, frame: str = "ned", calibration=None, mag: bool | None = None,
          restart_gap: float | None = None, survey_values: bool = False, **params):
    """(meta, blocks): the orientation of ``stream`` (a formats.stream.Stream) as (time (k,), quat (k, 4))
    blocks in ``frame``, the same rows as ``fusion.fuse`` of the whole recording; ``meta`` (algorithm,
    params, frame, mag, restarts, restart_gap, unknown, samples) is complete when the blocks are all taken.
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
        offset = 0
        for block in stream:
            if calibration is not None:
                block = calibration.apply(block)
            if mag is False and block.mag is not None:
                block = type(block)(block.time, block.acc, block.gyr, None, None, block.temperature, block.meta)
            block.row0, offset = offset, offset + len(block)
            yield block

    times = None if survey_values else getattr(stream, "times", None)
    second = blocks
    if times is not None:
        survey = Survey(times(), restart_gap, stream.paired and mag is not False, times=True)
    else:
        kept = _Kept(blocks())
        survey = Survey(kept, restart_gap, False)
        if kept.blocks is not None:     # all of it held: the fusion's pass need not read the file again
            second = kept.replay
    survey.check(algo, mag)
    meta = {"algorithm": algo.name, "params": values, "frame": frame, "mag": survey.has_mag,
            "restarts": survey.restarts(), "restart_gap": survey.restart, "source": dict(stream.meta),
            "unknown": 0, "samples": survey.n}
    return meta, _oriented(kernel(values, _ahead(survey.split(second()))), algo.frame, frame, meta)


class _Kept:
    """The blocks of ``blocks`` passed on and held while they hold at most KEEP_BYTES (a CSV parsed once for
    the survey and the fusion when it is small; ``blocks`` None once it was too large)."""

    def __init__(self, blocks):
        self._source, self.blocks, self._bytes = blocks, [], 0

    def __iter__(self):
        for block in self._source:
            if self.blocks is not None:
                self._bytes += sum(a.nbytes for a in (block.time, block.acc, block.gyr, block.mag,
                                                      block.mag_time) if a is not None)
                if self._bytes <= KEEP_BYTES:
                    self.blocks.append(block)
                else:
                    self.blocks = None
            yield block

    def replay(self):
        blocks, self.blocks = self.blocks, None
        yield from blocks


#: the most bytes of parsed samples held from the survey pass for the fusion's (a CSV of ~1 M samples)
KEEP_BYTES = 96 << 20


def _ahead(items, depth: int = 2):
    """``items`` taken from their iterator by a thread, up to ``depth`` ahead: the next block is read,
    calibrated and split while the filter (whose kernel releases the GIL) runs over this one. An exception
    of the iterator comes out where it was raised, after the items before it. Single-threaded work
    (``parallel.limited(1)``): ``items`` themselves."""
    import queue
    import threading

    if parallel.threads(2) < 2:
        yield from items
        return

    ready, stop, end = queue.Queue(depth), threading.Event(), object()

    def produce():
        try:
            for item in items:
                ready.put((item, None))
                if stop.is_set():
                    return
            ready.put((end, None))
        except BaseException as exc:   # noqa: BLE001 — handed to the consumer
            ready.put((end, exc))

    thread = threading.Thread(target=produce, name="imutool-read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item, error = ready.get()
            if item is end:
                if error is not None:
                    raise error
                return
            yield item
    finally:
        stop.set()
        while thread.is_alive():   # unblock a producer waiting to put, until it sees ``stop``
            try:
                ready.get(timeout=0.05)
            except queue.Empty:
                pass


def _oriented(blocks, native: str, frame: str, meta: dict):
    for time, quat in blocks:
        _to_frame(quat, native, frame)
        arrays.positive_w(quat)
        meta["unknown"] += arrays.nan_rows(quat)
        yield time, quat


def _steps(block, last):
    """dt of each row of ``block`` (the first from ``last``, the block before's last time, when there is one)."""
    dt = np.empty(len(block))
    np.subtract(block.time[1:], block.time[:-1], out=dt[1:])
    dt[0] = block.time[0] - last if last is not None else (dt[1] if len(dt) > 1 else 0.01)
    return dt


def _q0(segment, native: str, mag_used: bool) -> np.ndarray:
    mag = segment.mag0[None] if mag_used and segment.mag0 is not None else None
    return np.ascontiguousarray(arrays.initial_quaternion(segment.acc0[None], mag, native, 0))


def _from_start(segment, block, lo: int, hi: int):
    """The first row of lo:hi of ``block`` that the segment's filter runs over (None: none of them)."""
    if segment.start < 0 or segment.start >= block.row0 + hi:
        return None
    return max(segment.start - block.row0, lo)


def _kernel_filter(name: str):
    """A filter of _kernels (madgwick, mahony) over the blocks, as arrays.kernel_blocks runs it per segment."""
    def run(values, split):
        from imutool.fusion import _kernels
        from imutool.fusion.registry import get

        kernel = getattr(_kernels, name)
        args = (float(values["beta"]), values["variant"] == "xio", float(values["zeta"])) if name == "madgwick" \
            else (float(values["kp"]), float(values["ki"]))
        native, last = get(name).frame, None
        for block, slices in split:
            quat = np.full((len(block), 4), np.nan)
            dt = _steps(block, last)
            last = block.time[-1]
            mag = block.mag if block.has_mag else None
            for segment, lo, hi in slices:
                a = _from_start(segment, block, lo, hi)
                if a is None:
                    continue
                if block.row0 + a == segment.start:
                    segment.state = np.zeros(7)
                    segment.state[3:] = _q0(segment, native, mag is not None)
                    quat[a] = segment.state[3:]
                    arrays.positive_w(quat[a:a + 1])
                    a += 1
                if a < hi:
                    state = segment.state
                    bad = kernel(block.gyr[a:hi], block.acc[a:hi], None if mag is None else mag[a:hi], dt[a:hi],
                                 state[3:].copy(), quat[a:hi], *args, state)
                    if bad:
                        raise _bad_value(bad, dt, a, block.row0)
                    arrays.positive_w(quat[a:hi])
            yield block.time, quat
    return run


def _bad_value(bad, dt, a: int, row0: int) -> ImutoolError:
    name, index = bad
    if name == "dt":
        return ImutoolError(f"dt must be positive and finite, got {float(dt[a + index])!r} at sample "
                            f"{row0 + a + index}")
    return ImutoolError(f"{name}: infinite value at sample {row0 + a + index}")


def _mekf(values, split):
    """The mekf kernel over the blocks, as mekf._blocks runs it per segment (forward only)."""
    from imutool.fusion import _mekf, mekf

    last = None
    for block, slices in split:
        quat = np.full((len(block), 4), np.nan)
        dt = _steps(block, last)
        last = block.time[-1]
        if block.has_mag:
            mag, mag_new = block.mag, None
        else:
            mag, mag_new = block.gyr, np.zeros(len(block), np.uint8)
        for segment, lo, hi in slices:
            a = _from_start(segment, block, lo, hi)
            if a is None:
                continue
            steps = dt[a:hi]
            if segment.state is None:      # its first rows: the filter starts from q0, no step into them
                segment.q0 = _q0(segment, "ned", True)
                segment.keywords = mekf.settings({**mekf._DEFAULTS, **values}, segment.mag0 is not None)
                segment.state = np.zeros(_mekf.STATE_SIZE)
                steps = steps.copy()
                steps[0] = 0.0
            _mekf.run(block.gyr[a:hi], block.acc[a:hi], mag[a:hi], None if mag_new is None else mag_new[a:hi],
                      steps, segment.q0, quat[a:hi], None, None, None, None, segment.state, direction=1.0,
                      **segment.keywords)
            arrays.positive_w(quat[a:hi])
        yield block.time, quat


def _vqf(values, split):
    """The vqf package's online filter over the blocks, as vqf.blocks runs it per segment (its median step
    as dt)."""
    import vqf as _vqf_package

    from imutool.fusion import vqf

    options = {"tauAcc": values["tau_acc"], "tauMag": values["tau_mag"],
               "motionBiasEstEnabled": values["motion_bias"], "restBiasEstEnabled": values["rest_bias"],
               "magDistRejectionEnabled": values["mag_rejection"]}
    for block, slices in split:
        gyr, acc = vqf._zeros_for_nan(block.gyr), vqf._zeros_for_nan(block.acc)
        mag = vqf._zeros_for_nan(block.mag) if block.has_mag else None
        quat = np.empty((len(block), 4))
        for segment, lo, hi in slices:
            if segment.state is None:
                segment.state = _vqf_package.VQF(segment.dt, **options)
            result = segment.state.updateBatch(gyr[lo:hi], acc[lo:hi], None if mag is None else mag[lo:hi])
            quat[lo:hi] = result["quat9D" if mag is not None else "quat6D"]
        arrays.positive_w(quat)
        yield block.time, quat


_KERNELS = {"madgwick": _kernel_filter("madgwick"), "mahony": _kernel_filter("mahony"), "mekf": _mekf,
            "vqf": _vqf}
