"""Input checks and set-up shared by the batch filters: array shapes, time steps, initial orientation."""

from __future__ import annotations

import numpy as np

from imutool import rotations
from imutool.errors import ImutoolError


def shaped(name: str, value, n: int | None = None) -> np.ndarray:
    """(N, 3) contiguous float64 (no copy when ``value`` is one); the values are not looked at."""
    array = np.ascontiguousarray(value, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3 or (n is not None and len(array) != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ImutoolError(f"{name}: expected shape {want}, got {array.shape}")
    return array


def vectors(name: str, value, n: int | None = None) -> np.ndarray:
    """(N, 3) contiguous float64; NaN allowed (a missing sample), inf is an error."""
    array = shaped(name, value, n)
    if not np.isfinite(array.sum()) and np.isinf(array).any():  # the sum is the cheap test (NaN: look closer)
        bad = np.flatnonzero(np.isinf(array).any(axis=1))
        raise ImutoolError(f"{name}: infinite value at sample {bad[0]}")
    return array


def timesteps(time) -> np.ndarray:
    """Per-sample dt (s) from timestamps: dt[i] = t[i] − t[i−1], dt[0] = dt[1] (unused by the filters, which
    start at sample 0 from their initial orientation).

    Time that does not advance (duplicate timestamp) or goes back is an error naming the sample.
    """
    time = np.asarray(time, dtype=np.float64)
    dt = np.empty(len(time))
    steps = dt[1:]
    np.subtract(time[1:], time[:-1], out=steps)   # one (N,) array, no temporaries
    if len(steps) and not steps.min() > 0:
        bad = np.flatnonzero(~(steps > 0))
        i = bad[0] + 1
        what = "does not advance (duplicate timestamp)" if steps[bad[0]] == 0 else "goes backwards"
        raise ImutoolError(f"time {what} at sample {i} ({time[i - 1]:.9g} s -> {time[i]:.9g} s)")
    if len(dt):
        dt[0] = steps[0] if len(steps) else 0.01
    return dt


def step_array(dt, n: int) -> np.ndarray:
    """dt given as a scalar or (N,) array of seconds → (N,) float64, positive from sample 1 on (dt[0] is
    not used: the filters start at sample 0 from their initial orientation)."""
    steps = np.array(np.broadcast_to(np.asarray(dt, dtype=np.float64), (n,)))
    if n > 1 and not (steps[1:].min() > 0 and np.isfinite(steps[1:].sum())):
        bad = np.flatnonzero(~(np.isfinite(steps[1:]) & (steps[1:] > 0)))
        if bad.size:
            raise ImutoolError(f"dt must be positive and finite, got {steps[bad[0] + 1]!r} at sample {bad[0] + 1}")
    if n:
        steps[0] = steps[1] if n > 1 else 0.01
    return steps


def prepare(gyr, acc, mag=None, dt=None, time=None):
    """Checked (gyr, acc, mag or None, dt (N,)) for a kernel that does not check its samples itself:
    :func:`samples`, then the vectors scanned for inf and dt made a checked (N,) array."""
    gyr, acc, mag, dt = samples(gyr, acc, mag, dt, time)
    for name, rows in (("gyr", gyr), ("acc", acc), ("mag", mag)):
        if rows is not None:
            vectors(name, rows)
    return gyr, acc, mag, step_array(dt, len(gyr))


def samples(gyr, acc, mag=None, dt=None, time=None):
    """(gyr, acc, mag or None, dt) for a kernel that checks the values itself (see :func:`run_kernel`): only
    the shapes are checked here, nothing is scanned or copied. ``dt`` comes back as a float (checked here) or
    an (N,) float64 array; exactly one of ``dt``/``time`` must be given."""
    gyr = shaped("gyr", gyr)
    acc = shaped("acc", acc, len(gyr))
    mag = None if mag is None else shaped("mag", mag, len(gyr))
    if (dt is None) == (time is None):
        raise ImutoolError("give either dt (s, scalar or per sample) or time (s, per sample)")
    if time is not None:
        time = np.asarray(time, dtype=np.float64)
        if time.shape != (len(gyr),):
            raise ImutoolError(f"time: expected shape ({len(gyr)},), got {time.shape}")
        return gyr, acc, mag, timesteps(time)
    return gyr, acc, mag, steps(dt, len(gyr))


def steps(dt, n: int):
    """dt (s) as the kernels take it: a float, checked here, or an (N,) float64 array, checked by the kernel
    (dt[0] is not used: the filters start at sample 0 from their initial orientation)."""
    value = np.asarray(dt, dtype=np.float64)
    if value.shape == (n,) and n > 1:
        return np.ascontiguousarray(value)
    if value.size != 1 and value.shape != (n,):
        raise ImutoolError(f"dt: expected a scalar or shape ({n},), got {value.shape}")
    step = float(value.reshape(-1)[-1]) if value.size else 0.01
    if n > 1 and not 0 < step < np.inf:
        raise ImutoolError(f"dt must be positive and finite, got {step!r} at sample 1")
    return step


def bad_sample(gyr, acc, mag, dt, stop: int):
    """(name, index) of the first bad value in rows < ``stop`` (an infinite gyr/acc/mag value; a dt[k], k ≥ 1,
    not positive and finite; at one sample in that order), None when there is none: the kernels' own check,
    for the rows they do not run over."""
    found = []
    for rank, (name, rows) in enumerate((("gyr", gyr), ("acc", acc), ("mag", mag))):
        if rows is not None:
            bad = np.flatnonzero(np.isinf(rows[:stop]).any(axis=1))
            found += [(int(bad[0]), rank, name)] if bad.size else []
    if isinstance(dt, np.ndarray):
        head = dt[1:stop]
        bad = np.flatnonzero(~((head > 0) & (head < np.inf)))
        found += [(int(bad[0]) + 1, 3, "dt")] if bad.size else []
    return (min(found)[2], min(found)[0]) if found else None


def bad_value(name: str, index: int, dt) -> ImutoolError:
    """The user-facing error for a kernel's (name, index) report."""
    if name == "dt":
        return ImutoolError(f"dt must be positive and finite, got {float(dt[index])!r} at sample {index}")
    return ImutoolError(f"{name}: infinite value at sample {index}")


def first_valid(rows, start: int = 0) -> int:
    """Index of the first row at or after ``start`` with a finite, non-zero vector (−1 if none).

    Looks at growing blocks, so a valid first sample costs nothing on a long recording."""
    size = 256
    while start < len(rows):
        block = rows[start:start + size]
        ok = np.isfinite(block).all(axis=1) & (np.abs(block).sum(axis=1) > 0)
        if ok.any():
            return start + int(np.argmax(ok))
        start, size = start + size, size * 4
    return -1


def initial_quaternion(acc, mag=None, frame: str = "ned", start: int = 0) -> np.ndarray:
    """TRIAD orientation (4,) at sample ``start`` in earth ``frame`` (the construction of
    :func:`imutool.fusion.ecompass.triad`, compiled).

    The heading comes from the first finite magnetometer sample at or after ``start``; without one, the
    sensor x axis (y if x is near vertical) projected on the horizontal plane is taken as north (yaw = 0).
    """
    from imutool.fusion import _kernels

    a = np.ascontiguousarray(acc[start:start + 1], dtype=np.float64)
    row = -1 if mag is None else first_valid(mag, start)
    if row >= 0:
        m = np.ascontiguousarray(mag[row:row + 1], dtype=np.float64)
    else:
        m = np.array([[1.0, 0.0, 0.0]]) if abs(a[0, 0]) < 0.9 * np.linalg.norm(a[0]) else np.array([[0.0, 1.0, 0.0]])
    q = np.empty((1, 4))
    _kernels.ecompass(a, m, q, 0.0, np.inf)
    return to_frame(q, "ned", frame)[0]


def start_quaternion(q0, acc, mag, frame: str, native: str) -> tuple[np.ndarray, int]:
    """(q0 in the kernel's ``native`` frame, index of the first sample to run from).

    ``q0`` (given in ``frame``) or, when None, TRIAD of the first valid sample.
    """
    if q0 is not None:
        q0 = np.asarray(q0, dtype=np.float64).reshape(4)
        if not np.all(np.isfinite(q0)) or not np.linalg.norm(q0) > 0:
            raise ImutoolError(f"q0 must be a finite non-zero quaternion [w, x, y, z], got {q0.tolist()}")
        return np.ascontiguousarray(rotations.change_frame(q0 / np.linalg.norm(q0), frame, native)), 0
    start = first_valid(acc)
    if start < 0:
        return np.array([1.0, 0.0, 0.0, 0.0]), len(acc)
    return np.ascontiguousarray(initial_quaternion(acc, mag, native, start)), start


def run_kernel(kernel, gyr, acc, mag, dt, q0, start: int, *args) -> np.ndarray:
    """(N, 4) output of ``kernel``: row ``start`` is ``q0`` (the orientation at that sample), the filter
    updates from the next sample on; rows before ``start`` are NaN (orientation unknown).

    ``dt``: a float or (N,) array (:func:`samples`). The kernel checks the samples it runs over, this function
    the rows up to ``start``: an infinite value or a bad dt is an ImutoolError naming the array and sample.
    """
    n = len(gyr)
    bad = bad_sample(gyr, acc, mag, dt, start + 1)
    if bad:
        raise bad_value(*bad, dt)
    out = np.empty((n, 4))
    out[:start] = np.nan
    if start < n:
        out[start] = q0
        s = start + 1
        bad = kernel(gyr[s:], acc[s:], None if mag is None else mag[s:], dt if isinstance(dt, float) else dt[s:],
                     q0, out[s:], *args)
        if bad:
            raise bad_value(bad[0], bad[1] + s, dt)
    return out


#: samples per kernel call when a recording is fused block by block (``kernel_blocks``)
BLOCK = 1 << 16


def kernel_blocks(kernel, recording, out: np.ndarray, native: str, *args):
    """Algorithm.blocks of a filter of _kernels (madgwick, mahony) over a Recording: :func:`run_kernel`'s rows
    in the kernel's ``native`` frame written into ``out``, BLOCK samples per call, yielding the rows done.
    The kernel's (7,) state carries its (3,) state (zeros at first) and its unnormalised quaternion from one
    call to the next, so the rows are those of one call, bit for bit. ``args``: the kernel's parameters."""
    gyr, acc, mag = recording.gyr, recording.acc, held_mag(recording)   # checked by Recording
    dt = timesteps(recording.time)
    n = len(gyr)
    q0, start = start_quaternion(None, acc, mag, native, native)
    out[:start] = np.nan
    if start == n:
        yield n
        return
    out[start] = q0
    positive_w(out[start:start + 1])
    state = np.zeros(7)
    state[3:] = q0
    yield start + 1
    for a in range(start + 1, n, BLOCK):
        b = min(a + BLOCK, n)
        bad = kernel(gyr[a:b], acc[a:b], None if mag is None else mag[a:b], dt[a:b], state[3:].copy(), out[a:b],
                     *args, state)
        if bad:
            raise bad_value(bad[0], bad[1] + a, dt)
        positive_w(out[a:b])
        yield b


def nan_rows(values) -> int:
    """Number of rows of ``values`` (N, k) holding a NaN."""
    if np.isfinite(values.sum()):     # the cheap test (inf is excluded before): no NaN at all
        return 0
    return int(np.isnan(values).any(axis=1).sum())


def held_mag(recording):
    """(N, 3) magnetometer in force at each IMU sample (zero-order hold), None without magnetometer."""
    if not recording.has_mag:
        return None
    if len(recording.mag_time) == len(recording.time) and np.array_equal(recording.mag_time, recording.time):
        return recording.mag
    return recording.mag_held()


def state(name: str, value) -> np.ndarray:
    """A filter's (3,) state vector: zeros, or the caller's float64 array (updated in place)."""
    if value is None:
        return np.zeros(3)
    if not (isinstance(value, np.ndarray) and value.dtype == np.float64 and value.shape == (3,)
            and value.flags.c_contiguous and value.flags.writeable):
        raise ValueError(f"{name} must be a writable float64 array of shape (3,)")
    return value


def to_frame(quat, native: str, frame: str, in_place: bool = False) -> np.ndarray:
    """Kernel output in its ``native`` earth frame re-expressed in ``frame`` (no copy when equal; overwritten
    with ``in_place``, for a kernel's own fresh (N, 4) float64 array).

    The same as ``rotations.change_frame`` (p ⊗ q for a constant p), compiled."""
    from imutool.fusion import _kernels

    if native == frame.lower():
        return quat
    p = rotations.change_frame([1.0, 0.0, 0.0, 0.0], native, frame)
    quat = np.ascontiguousarray(quat, dtype=np.float64)
    out = quat if in_place else np.empty_like(quat)
    _kernels.left_multiply(p, quat, out)
    return out


def positive_w(quat: np.ndarray) -> np.ndarray:
    """The one sign convention of every algorithm's output: q and −q are the same rotation; rows with w < 0
    are negated in place, so that w ≥ 0 (NaN rows stay NaN). Returns ``quat``."""
    np.negative(quat, out=quat, where=quat[:, :1] < 0)
    return quat
