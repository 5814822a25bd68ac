"""Direction-stratified subsets of magnetometer samples, built block by block in bounded memory.

An ellipsoid fit needs every direction the device pointed in, not every sample: a slow rotation over hours
carries no more information than a quick one, yet in a least-squares fit over all samples it outweighs it.
:class:`SphereSubset` keeps a bounded, order-free selection that any number of samples can stream through:

1. **Cubes** (while streaming; the centre is not known yet): raw space is cut into cubes of side h = 2^L
   (raw units; nested grids, so a coarser level is the floor of a finer one). Each cube keeps the sum
   and number of its samples, and its ``per_voxel`` samples of smallest priority, a hash of the sample's
   bits (so the choice does not depend on order, block boundaries or duplication), with the cube's count
   spread over them as weights. When more than ``voxels`` cubes are occupied, L grows (by about what the
   count says) and the cubes are merged into the coarser ones. The table is in C (``_subset.c``).
2. **Directions** (at the end): the kept samples are centred on their sphere fit and binned by the
   direction of the centred field into ``BANDS × SECTORS`` equal-area cells (bands of equal height in z:
   Archimedes). Each cell keeps ``per_cell`` samples, drawn by weight (Efraimidis–Spirakis keys −ln u / w
   with u from the same hash): within a cell the samples keep their recorded proportions (field vs
   spikes), across cells every direction counts alike. These are real samples: the robust fit, its
   outlier rejection and verdict see the noise as recorded.
3. **Cube means** (:meth:`SphereSubset.means`): every sample's information for the final polish, weighted
   by count, capped per direction cell.

:func:`stream` and :func:`calibrate` run a recording's blocks through it into ``calibrate_mag``;
:func:`stream_chunks` reads a long file's chunks as a growing stratified sample until coverage and fit stop
changing; :func:`fit_file` and :func:`fit_samples` are what ``calibrate mag`` calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BANDS, SECTORS = 24, 48          # direction cells: 1152 of 4π/1152 sr (≈ 6° across)
PER_CELL = 32                    # samples kept per direction cell (≤ 36,864 in all)
VOXELS = 1 << 15                 # occupied raw-space cubes before the grid coarsens
PER_VOXEL = 4                    # visits kept per cube
_COORD_BITS = 16                 # per axis in the cube key: |raw| / h < 2^15
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def priority(values: np.ndarray) -> np.ndarray:
    """A pseudo-random uint64 per row of ``values`` (N, 3) float64, a function of its bits only
    (splitmix64 finaliser of the three words combined)."""
    words = np.ascontiguousarray(values, dtype=np.float64).view(np.uint64)
    with np.errstate(over="ignore"):
        mixed = words[:, 0] * _GOLDEN ^ words[:, 1]
        mixed = mixed * _GOLDEN ^ words[:, 2]
        mixed ^= mixed >> np.uint64(30)
        mixed *= np.uint64(0xBF58476D1CE4E5B9)
        mixed ^= mixed >> np.uint64(27)
        mixed *= np.uint64(0x94D049BB133111EB)
        mixed ^= mixed >> np.uint64(31)
    return mixed


_WEIGHTS = np.array([1 << (2 * _COORD_BITS), 1 << _COORD_BITS, 1], np.int64)


def _cube_keys(values: np.ndarray, level: int) -> np.ndarray:
    """int64 key of the cube of side 2^level holding each row of ``values`` (the coordinates made positive
    before truncation, so truncation is the floor)."""
    q = (values * 2.0 ** -level + float(1 << (_COORD_BITS - 1))).astype(np.int64)
    return q @ _WEIGHTS


def _level_for(largest: float) -> int:
    """The finest level whose cube coordinates of values up to ``largest`` fit the key."""
    return int(np.ceil(np.log2(max(largest, 1e-300) / 2.0 ** (_COORD_BITS - 2)))) if largest > 0 else -64


def _start_level(values: np.ndarray, voxels: int) -> int:
    """A first cube level from the first block: its RMS spread cut into about ``voxels`` cubes of a shell
    (only a start: the grid coarsens when more cubes are occupied)."""
    spread = float(np.sqrt(np.mean(np.sum((values - values.mean(axis=0)) ** 2, axis=1))))
    return int(np.floor(np.log2(spread * np.sqrt(4 * np.pi / voxels)))) if spread > 0 else -64


class SphereSubset:
    """Streams (N, 3) samples (with their times) into a bounded direction-stratified subset.

    ``add(values, time)`` for each block in recording order; ``result()`` → (values (n, 3), time (n,)),
    ``means()`` → every sample's information as cube means; ``total`` the samples seen. Memory: a table of
    4 × ``voxels`` cubes with ``per_voxel`` samples each (≈ 20 MB by default), whatever was added.
    """

    def __init__(self, per_cell: int = PER_CELL, voxels: int = VOXELS, per_voxel: int = PER_VOXEL):
        self.per_cell, self.voxels, self.per_voxel = per_cell, voxels, per_voxel
        self.level = -64
        self.total = 0
        self._table = _table(1 << int(np.ceil(np.log2(4 * voxels))), per_voxel)

    def add(self, values, time=None) -> None:
        """Add a block of finite samples ``values`` (k, 3) at ``time`` (k,) s (None: sample numbers)."""
        values = np.ascontiguousarray(values, np.float64)
        if not len(values):
            return
        time = np.arange(self.total, self.total + len(values), dtype=np.float64) if time is None else \
            np.ascontiguousarray(time, np.float64)
        if not self.total:
            self.level = _start_level(values, self.voxels)
        self.total += len(values)
        needed = _level_for(max(float(values.max()), -float(values.min())))
        if needed > self.level:
            self._coarsen(needed - self.level)
        prio, ones, start = priority(values), np.ones(len(values)), 0
        while start < len(values):
            keys = _cube_keys(values[start:], self.level)
            used, occupied = _insert(self._table, keys, prio[start:], values[start:], time[start:], values[start:],
                                     ones[start:], self.voxels)
            start += used
            if occupied > self.voxels:
                # cubes on a shell go as h⁻²: jump to about the level that fits (at least one)
                self._coarsen(max(1, int(np.ceil(0.5 * np.log2(occupied / self.voxels)))))

    def _coarsen(self, steps: int) -> None:
        """Merge the table into cubes 2^steps times larger (and further while too many are occupied)."""
        (mean, count), (values, time, prio, _) = self._cubes(), self._samples()
        while True:
            self.level += steps
            self._table = _table(len(self._table[0]), self.per_voxel)
            none = np.full(len(mean), np.iinfo(np.uint64).max, np.uint64)
            _insert(self._table, _cube_keys(mean, self.level), none, mean, np.zeros(len(mean)),
                    mean * count[:, None], count, len(values) + len(mean))
            _, occupied = _insert(self._table, _cube_keys(values, self.level), prio, values, time,
                                  np.zeros_like(values), np.zeros(len(values)), len(values) + len(mean))
            if occupied <= self.voxels:
                return
            steps = max(1, int(np.ceil(0.5 * np.log2(occupied / self.voxels))))

    def _cubes(self) -> tuple[np.ndarray, np.ndarray]:
        keys, sums, counts = self._table[:3]
        used = keys >= 0
        return sums[used] / counts[used][:, None], counts[used]

    def _samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The kept samples: (values, time, priority, weight: their cube's count shared among them)."""
        keys, _, counts, prio, values, time = self._table
        used = keys >= 0
        prio, values, time = prio[used], values[used], time[used]
        held = prio != np.iinfo(np.uint64).max
        weight = np.repeat((counts[used] / np.maximum(held.sum(axis=1), 1))[:, None], self.per_voxel, axis=1)
        return values[held], time[held], prio[held], weight[held]

    def means(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mean (K, 3), count (K,), weight (K,)) of the samples in each occupied cube: every sample counted
        once. The weight is the count, capped per direction cell: a cell holding more than the median
        cell's samples has its cubes' weights scaled down to that (a slow rotation counts as a quick one)."""
        from imutool.calibration.mag import fit_sphere

        mean, count = self._cubes()
        if len(mean) < 4:
            return mean, count, count.copy()
        cells = direction_cells(mean - fit_sphere(self._samples()[0])[0])
        per_cell = np.bincount(cells, weights=count)
        cap = float(np.median(per_cell[per_cell > 0]))
        return mean, count, count * np.minimum(1.0, cap / per_cell[cells])

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """The subset: at most ``per_cell`` samples per equal-area direction cell, in time order."""
        from imutool.calibration.mag import fit_sphere

        values, time, prio, weight = self._samples()
        if len(values) < 4:
            return values, time
        cells = direction_cells(values - fit_sphere(values)[0])
        uniform = (prio >> np.uint64(11)).astype(np.float64) * 2.0 ** -53 + 2.0 ** -54
        order = np.lexsort((-np.log(uniform) / weight, cells))
        first = np.flatnonzero(np.concatenate(([True], cells[order][1:] != cells[order][:-1])))
        position = np.arange(len(order)) - np.repeat(first, np.diff(np.append(first, len(order))))
        kept = order[position < self.per_cell]
        kept = kept[np.argsort(time[kept], kind="stable")]
        return values[kept], time[kept]


def _table(capacity: int, per_voxel: int) -> tuple:
    """An empty cube table (see _subset.c): keys, sums, counts, priorities, samples, times."""
    return (np.full(capacity, -1, np.int64), np.zeros((capacity, 3)), np.zeros(capacity),
            np.full((capacity, per_voxel), np.iinfo(np.uint64).max, np.uint64), np.zeros((capacity, per_voxel, 3)),
            np.zeros((capacity, per_voxel)))


def _insert(table, keys, prio, values, time, sums, counts, limit) -> tuple[int, int]:
    """_subset.insert: (rows consumed, cubes occupied)."""
    from imutool.calibration import _subset
    return _subset.insert(keys, prio, values, time, np.ascontiguousarray(sums), np.ascontiguousarray(counts),
                          *table, limit)


def direction_cells(vectors: np.ndarray) -> np.ndarray:
    """Equal-area cell (0 … BANDS·SECTORS − 1) of the direction of each row of ``vectors`` (N, 3)."""
    length = np.linalg.norm(vectors, axis=1)
    z = np.clip(vectors[:, 2] / np.where(length > 0, length, 1.0), -1.0, 1.0)
    band = np.minimum(((z + 1.0) * (BANDS / 2.0)).astype(np.int64), BANDS - 1)
    azimuth = np.arctan2(vectors[:, 1], vectors[:, 0]) % (2 * np.pi)
    sector = np.minimum((azimuth * (SECTORS / (2 * np.pi))).astype(np.int64), SECTORS - 1)
    return band * SECTORS + sector


# ------------------------------------------------------------------------------------------ magnetometer fit

#: Recordings with more magnetometer samples than this are fitted on a subset (fewer: on every sample).
SUBSET_FROM = 200_000


#: A file's chunks are read as a growing stratified sample (:func:`stream_chunks`) from this many samples on.
SAMPLE_FROM = 1_000_000
#: Samples of the first stratified sample of chunks; each further round doubles what was read.
FIRST_ROUND = 250_000
#: Rounds stop when the last one moved the quick fit's corrected directions by at most this (degrees) …
STABLE_DEG = 0.004
#: … and added at most this share (or 3) of new occupied direction cells.
STABLE_CELLS = 0.01


@dataclass
class Streamed:
    """What a pass over a recording's magnetometer blocks keeps: the subset (µT, s), the cube ``means``
    (mean, count, weight: see :meth:`SphereSubset.means`), the finite samples seen, the NaN samples dropped,
    and (for a file's chunks) the samples the file records and how many of its chunks were read, of all."""
    values: np.ndarray
    time: np.ndarray
    means: tuple
    total: int
    dropped: int
    recorded: int | None = None
    chunks: tuple | None = None


class _Stream:
    """Blocks into a :class:`SphereSubset`, NaN samples dropped (one warning at the end), a saturated axis
    looked for on the way."""

    def __init__(self, name: str, unit: str):
        self.name, self.subset, self.watch = name, SphereSubset(), _Saturation(unit)
        self.dropped, self.first_bad, self.last_bad = 0, None, None

    def feed(self, blocks) -> None:
        from imutool.calibration.quality import check_samples

        for time, values in blocks:
            if not np.isfinite(values.sum()):      # (a sum of finite values that overflows is looked at too)
                nan = np.isnan(values).any(axis=1)
                if nan.any():
                    self.dropped += int(nan.sum())
                    self.first_bad = time[nan][0] if self.first_bad is None else self.first_bad
                    self.last_bad = time[nan][-1]
                    time, values = time[~nan], values[~nan]
                check_samples(values, "magnetometer", time)        # an infinite value is an error, as before
            self.watch.check(values, time)
            self.subset.add(values, time)

    def finish(self, of: str = "") -> Streamed:
        if self.dropped and self.subset.total:
            import warnings

            from imutool.missing import DroppedSamplesWarning
            warnings.warn(f"{self.name + ': ' if self.name else ''}dropped {self.dropped} of "
                          f"{self.dropped + self.subset.total} magnetometer samples{of} with NaN "
                          f"(t = {self.first_bad:.6g} s to {self.last_bad:.6g} s) before the fit",
                          DroppedSamplesWarning, stacklevel=3)
        values, time = self.subset.result()
        return Streamed(values, time, self.subset.means(), self.subset.total, self.dropped)


def stream(blocks, name: str = "", unit: str = "µT") -> Streamed:
    """Pass (time (k,) s, mag (k, 3)) ``blocks`` through a :class:`SphereSubset`, dropping NaN samples
    (one :class:`~imutool.missing.DroppedSamplesWarning`) and checking for a saturated axis on the way."""
    streaming = _Stream(name, unit)
    streaming.feed(blocks)
    return streaming.finish()


def stream_chunks(found, name: str = "", unit: str = "µT") -> Streamed:
    """The chunks of ``found`` (:class:`~imutool.calibration.blocks.MagChunks`) streamed in rounds of a
    nested stratified sample over the whole recording (:func:`chunk_rounds`): ≈ :data:`FIRST_ROUND` samples,
    then each round as many chunks again, until a round changes neither the coverage (occupied direction
    cells, and no half-sphere left partial) nor the quick fit on the cube means (:func:`_stable`) — or
    every chunk is read. Fewer than :data:`SAMPLE_FROM` samples: every chunk."""
    streaming, done, before = _Stream(name, unit), 0, None
    per_chunk = found.recorded / max(len(found.chunks), 1)
    rounds = chunk_rounds(len(found.chunks), FIRST_ROUND / per_chunk if found.recorded >= SAMPLE_FROM else None)
    for numbers in rounds:
        streaming.feed(found.blocks(None if len(numbers) == len(found.chunks) else numbers))
        done += len(numbers)
        if done == len(found.chunks):
            break
        now = _progress(streaming.subset)
        if before is not None and now is not None and _stable(before, now):
            break
        before = now
    of = "" if done == len(found.chunks) else f" read (of {found.recorded})"
    streamed = streaming.finish(of)
    streamed.recorded, streamed.chunks = found.recorded, (done, len(found.chunks))
    return streamed


def chunk_rounds(count: int, first: float | None, seed: int = 0x5EED) -> list[np.ndarray]:
    """Chunk numbers 0 … ``count`` − 1 in rounds (each ascending) of a nested jittered stratification:
    the first round has one chunk drawn in each of ``2^j`` equal strata of the recording (the fewest strata
    holding ≥ ``first`` chunks), each later round halves the strata and draws one chunk in every half that
    has none yet, so every round together with those before it is spread evenly over the whole recording
    and doubles what was read. ``first`` None: one round of every chunk. Drawn from a fixed seed."""
    if first is None or count <= 1:
        return [np.arange(count)]
    depth = int(np.ceil(np.log2(count)))
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, count, 1)                   # one chunk in the one stratum of 2^depth
    rounds, size = [picks], 1 << depth
    while size > 1:
        half = size // 2
        lower = picks // size * size                    # each pick's stratum, split in halves
        other = np.where(picks - lower < half, lower + half, lower)
        other = other[other < count]
        new = other + (rng.random(len(other)) * np.minimum(half, count - other)).astype(np.int64)
        picks, size = np.sort(np.concatenate([picks, new])), half
        rounds.append(np.sort(new))
    start = next((k for k in range(len(rounds)) if sum(len(r) for r in rounds[:k + 1]) >= first), len(rounds) - 1)
    return [np.sort(np.concatenate(rounds[:start + 1]))] + rounds[start + 1:]


def _progress(subset: SphereSubset):
    """(occupied direction cells, whether a half-sphere is partly covered, the quick fit (c, W) on the cube
    means in raw units) of what ``subset`` holds — None when no ellipsoid fits it yet."""
    from imutool.calibration import magfit
    from imutool.calibration.mag import fit_ellipsoid, fit_sphere, polish
    from imutool.errors import ImutoolError

    values = subset._samples()[0]
    if len(values) < 16:
        return None
    cells = len(np.unique(direction_cells(values - fit_sphere(values)[0])))
    mean, _, weight = subset.means()
    shift = mean.mean(axis=0)
    size = float(np.sqrt(np.mean(np.sum((mean - shift) ** 2, axis=1))))
    try:
        centre, w = fit_ellipsoid((mean - shift) / size)
    except ImutoolError:
        return None
    centre, w, _ = polish((mean - shift) / size, centre, w, weights=weight)
    return cells, magfit.is_partial(values), (shift + size * centre, w / size)


def _stable(before, now) -> bool:
    """Whether the round from ``before`` to ``now`` (:func:`_progress`) changed nothing that matters: no
    partial half-sphere, at most :data:`STABLE_CELLS` new cells, corrected directions within
    :data:`STABLE_DEG`."""
    (cells0, _, fit0), (cells1, partial, fit1) = before, now
    return (not partial and cells1 - cells0 <= max(3, STABLE_CELLS * cells1)
            and direction_change_deg(fit0, fit1) <= STABLE_DEG)


def direction_change_deg(fit0, fit1, points: int = 2000) -> float:
    """The largest angle (degrees) between the directions two fits (c, W) (|W (x − c)| = 1) give one
    raw reading x, over readings on the first fit's ellipsoid in ``points`` spread directions."""
    (c0, w0), (c1, w1) = fit0, fit1
    k = np.arange(points) + 0.5
    z = 1 - 2 * k / points
    azimuth = np.pi * (1 + 5 ** 0.5) * k                # a Fibonacci sphere
    u = np.column_stack([np.sqrt(1 - z * z) * np.cos(azimuth), np.sqrt(1 - z * z) * np.sin(azimuth), z])
    v = (np.linalg.solve(w0, u.T).T + c0 - c1) @ w1.T
    cosine = np.sum(u * v, axis=1) / np.linalg.norm(v, axis=1)
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max())


def calibrate(streamed: Streamed, **options):
    """:func:`imutool.calibration.mag.calibrate_mag` on the subset, polished on the cube means; the quality
    gets ``subset``: the samples recorded, read (finite ones: the cube means hold them) and fitted, the
    cubes, and for a file's chunks how many were read of all."""
    from imutool.calibration.mag import calibrate_mag

    fit = calibrate_mag(streamed.values, time=streamed.time, means=streamed.means, **options)
    recorded = streamed.total + streamed.dropped if streamed.recorded is None else streamed.recorded
    fit.calibration.quality["subset"] = {"recorded": int(recorded), "read": int(streamed.total),
                                         "fitted": int(len(streamed.values)), "cubes": int(len(streamed.means[1])),
                                         **({"chunks": list(streamed.chunks)} if streamed.chunks else {})}
    return fit


def fit_file(path, read_options, *, gravity=None, unit: str = "uT", **options):
    """``calibrate mag`` of a recording file in bounded memory: (fit, the samples fitted), or None when the
    file is to be read whole — it is not streamed (:func:`imutool.calibration.blocks.mag_chunks`), has at
    most :data:`SUBSET_FROM` magnetometer samples, or is for the attitude-aided fit (see :func:`_plain`).
    From :data:`SAMPLE_FROM` samples on its chunks are read as a growing stratified sample
    (:func:`stream_chunks`)."""
    from imutool.calibration import blocks

    found = None if gravity else blocks.mag_chunks(path, read_options)
    if found is None or found.recorded <= SUBSET_FROM:
        return None
    try:
        streamed = stream_chunks(found, str(path), "counts" if unit == "counts" else "µT")
    except blocks.NotStreamed:
        return None
    if not _plain(streamed, gravity, found.has_imu, unit):
        return None
    return calibrate(streamed, unit=unit, **options), streamed.values


def fit_samples(raw, time, recording, name: str, *, gravity=None, unit: str = "uT", **options):
    """The same for samples already read (``recording``: the one they are from, None live): (fit, the
    samples fitted), or None for at most :data:`SUBSET_FROM` samples or the attitude-aided fit."""
    from imutool.calibration import magfit

    if gravity or len(raw) <= SUBSET_FROM:
        return None
    streamed = stream(in_blocks(time, raw), name, "counts" if unit == "counts" else "µT")
    if not _plain(streamed, gravity, recording is not None and magfit.has_attitude(recording), unit):
        return None
    return calibrate(streamed, unit=unit, **options), streamed.values


def _plain(streamed: Streamed, gravity, has_imu: bool, unit: str) -> bool:
    """Whether the plain ellipsoid fit is the one wanted: not ``gravity``, and with ``gravity`` None not a
    recording with IMU samples whose (subset's) sphere coverage is partial (as ``batch.fit_mag`` decides)."""
    from imutool.calibration import magfit
    return not gravity and not (gravity is None and has_imu and unit == "uT" and magfit.is_partial(streamed.values))


def in_blocks(time, values, size: int = 1 << 16):
    """(time, values) of an in-memory recording as blocks of ``size`` samples."""
    for start in range(0, len(values), size):
        yield time[start:start + size], values[start:start + size]


class _Saturation:
    """quality.check_saturation block by block: a block is checked when it holds a run of samples at the
    largest or smallest value of an axis seen so far (a clipped axis stays there while the device turns)."""

    def __init__(self, unit: str):
        self.unit = unit
        self.high, self.low = np.full(3, -np.inf), np.full(3, np.inf)

    def check(self, values, time) -> None:
        from imutool.calibration.quality import check_saturation

        if not len(values):
            return
        high, low = values.max(axis=0), values.min(axis=0)
        self.high, self.low = np.maximum(self.high, high), np.minimum(self.low, low)
        for axis in range(3):
            for extreme, best in ((high[axis], self.high[axis]), (low[axis], self.low[axis])):
                if extreme == best and np.count_nonzero(values[:, axis] == extreme) >= 5:
                    check_saturation(values, "magnetometer", self.unit, time)
                    return
