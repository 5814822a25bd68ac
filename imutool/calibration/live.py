"""Live calibration guides: state machines fed with Recording batches (no device, no printing here).

Each guide has ``feed(batch)``, ``done``, ``status_lines()`` (what a person should do now, plain text)
and a result method. The CLI feeds them the batches of :func:`imutool.devices.stream` and renders
``status_lines()``; tests feed them a simulated recording in chunks.
"""

from __future__ import annotations

import numpy as np

from imutool.calibration import accel as accelcal
from imutool.calibration import coverage as cov
from imutool.calibration import stillness
from imutool.units import STANDARD_GRAVITY


class _Window:
    """The last ``seconds`` of IMU samples, and whether they are still (thresholds adapt to the noise)."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.time = np.empty(0)
        self.acc = np.empty((0, 3))
        self.gyr = np.empty((0, 3))
        self.floor_acc = np.inf
        self.floor_gyr = np.inf
        self.start = 0

    def add(self, time, acc, gyr):
        self.time = np.concatenate([self.time, time])
        self.acc = np.vstack([self.acc, acc])
        self.gyr = np.vstack([self.gyr, gyr])
        keep = self.time >= self.time[-1] - self.seconds if len(self.time) else slice(None)
        self.time, self.acc, self.gyr = self.time[keep], self.acc[keep], self.gyr[keep]

    def still_for(self) -> float:
        """Seconds (up to the window length) that the device has been still at the end of the window."""
        if len(self.time) < 5:
            return 0.0
        step = max(3, len(self.time) // 6)
        acc_std = _blocks_std(self.acc, step)
        self.floor_acc = min(self.floor_acc, float(acc_std.min()))
        still = acc_std <= np.clip(4 * self.floor_acc, *stillness.ACC_LIMITS)
        if np.all(np.isfinite(self.gyr)):
            gyr_std = _blocks_std(self.gyr, step)
            self.floor_gyr = min(self.floor_gyr, float(gyr_std.min()))
            still &= gyr_std <= np.clip(4 * self.floor_gyr, *stillness.GYR_LIMITS)
        moving = np.flatnonzero(~still)
        first_still_block = moving[-1] + 1 if moving.size else 0
        self.start = len(self.time) - (len(still) - first_still_block) * step
        if self.start >= len(self.time):
            return 0.0
        return float(self.time[-1] - self.time[self.start])

    def still_part(self):
        """(acc, time) of the still samples at the end (after :meth:`still_for`)."""
        return self.acc[self.start:], self.time[self.start:]


def _blocks_std(values, step):
    """Per-block (from the end backwards, ``step`` samples each) max-axis std, oldest block first."""
    n = (len(values) // step) * step
    blocks = values[len(values) - n:].reshape(-1, step, values.shape[1])
    return blocks.std(axis=1).max(axis=1)


class AccelGuide:
    """Guides the six faces (six-pose) or ≥ ``target`` distinct poses (multi-pose), any order.

    A pose is captured when the device has been still for ``hold`` s; a face already captured is
    rejected; after a capture the device must move before the next one.
    """

    def __init__(self, method: str = "six-pose", hold: float = 1.5, target: int = 15):
        self.method, self.hold, self.target = method, hold, target
        self.window = _Window(hold + 0.5)
        self.poses: list[accelcal.Pose] = []
        self.message = "put the device down on any face and hold it still"
        self.state = "moving"        # moving | holding | captured
        self.progress = 0.0

    @property
    def faces(self) -> dict:
        return accelcal.faces(self.poses)

    @property
    def done(self) -> bool:
        if self.method == "six-pose":
            return not accelcal.missing_faces(self.faces)
        return not accelcal.missing_faces(self.faces) and len(self.poses) >= self.target

    def feed(self, batch) -> None:
        if len(batch) == 0:
            return
        self.window.add(batch.time, batch.acc, batch.gyr)
        still = self.window.still_for()
        if self.state == "captured":
            if still < 0.5 * self.hold:
                self.state = "moving"
            return
        if still <= 0.0:
            self.state, self.progress = "moving", 0.0
            self.message = "motion detected"
            return
        self.state, self.progress = "holding", min(1.0, still / self.hold)
        if still >= self.hold:
            self._capture()

    def _capture(self):
        acc, time = self.window.still_part()
        pose = accelcal.Pose(acc.mean(axis=0), acc.std(axis=0), len(time), float(time[0]), float(time[-1]))
        face, angle = pose.face, pose.face_angle
        self.state = "captured"
        if self.method == "six-pose":
            if angle > accelcal.FACE_TOLERANCE:
                self.message = f"not a face ({angle:.0f}° off {face}): lay the device flat on a face"
                return
            if face in self.faces:
                self.message = f"{face} is already done: turn to another face"
                return
        elif any(_angle(pose.mean, p.mean) < accelcal.DISTINCT_ANGLE for p in self.poses):
            self.message = "this pose is already done: turn to a new one"
            return
        self.poses.append(pose)
        self.message = f"captured {face}" if angle <= accelcal.FACE_TOLERANCE else "captured a tilted pose"

    def status_lines(self) -> list[str]:
        done = self.faces
        marks = "  ".join(f"{face} {'✓' if face in done else '·'}" for face in stillness.FACES)
        lines = [f"faces: {marks}"]
        if self.method != "six-pose":
            lines.append(f"poses: {len(self.poses)}/{self.target} (tilted poses on edges and corners count)")
        if self.state == "holding":
            bar = "█" * int(20 * self.progress) + "░" * (20 - int(20 * self.progress))
            lines.append(f"hold still {bar} {self.progress * self.hold:.1f}/{self.hold:.1f} s")
        else:
            lines.append(self.message)
        return lines

    def result(self, gravity: float = STANDARD_GRAVITY):
        if self.method == "six-pose":
            return accelcal.six_pose(self.poses, gravity)
        return accelcal.multi_pose(self.poses, gravity,
                                   "symmetric" if self.method == "multi-pose-symmetric" else "triangular")


def _angle(a, b) -> float:
    cosine = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))))


class MagGuide:
    """Collects magnetometer samples while the person rotates the device.

    Coverage is counted on the directions from a sphere fit of the samples so far, in the equal-area
    cells of :mod:`~imutool.calibration.coverage`; ``cells()`` gives the (bands × sectors) filled map.
    Once ``target`` % is covered the full fit runs now and then; the guide is done when its verdict is good.
    """

    def __init__(self, target: float = 80.0, min_samples: int = 300):
        self.target, self.min_samples = target, min_samples
        self._mag: list[np.ndarray] = []
        self._time: list[np.ndarray] = []
        self.count = 0
        self.percent = 0.0
        self.halves: dict = {}
        self._filled = np.zeros(cov.CELLS, bool)
        self._since = 0
        self._fitted_at = 0
        self.verdict = None

    def feed(self, batch) -> None:
        if batch.mag is None or len(batch.mag) == 0:
            return
        ok = np.all(np.isfinite(batch.mag), axis=1)
        self._mag.append(batch.mag[ok])
        self._time.append(batch.mag_time[ok])
        self.count += int(ok.sum())
        self._since += int(ok.sum())
        if self.count >= 20 and self._since >= max(10, self.count // 20):
            self._since = 0
            self._update()

    def _update(self):
        from imutool.calibration.mag import fit_sphere
        raw, _ = self.samples()
        part = raw[:: max(1, len(raw) // 5000)]
        centre, _ = fit_sphere(part)
        d = raw - centre
        norms = np.linalg.norm(d, axis=1)
        units = d[norms > 0] / norms[norms > 0, None]
        self._filled = cov.cell_counts(units) > 0
        summary = cov.coverage(units)
        self.percent, self.halves = summary["percent"], summary["halves"]
        if self.percent >= self.target and self.count >= self.min_samples and \
                self.count >= 1.25 * self._fitted_at:
            self._fitted_at = self.count
            from imutool.calibration.mag import calibrate_mag
            from imutool.errors import ImutoolError
            try:
                self.verdict = calibrate_mag(raw).verdict
            except ImutoolError:
                self.verdict = None

    def samples(self):
        """(raw (M, 3) µT, time (M,) s) collected so far."""
        if not self._mag:
            return np.empty((0, 3)), np.empty(0)
        return np.vstack(self._mag), np.concatenate(self._time)

    def cells(self) -> np.ndarray:
        """(BANDS, SECTORS) bool map of the cells with samples (band 0 = −Z end)."""
        return self._filled.reshape(cov.BANDS, cov.SECTORS)

    @property
    def done(self) -> bool:
        return (self.count >= self.min_samples and self.percent >= self.target and self.verdict is not None
                and self.verdict.level == "good")

    def status_lines(self) -> list[str]:
        rows = ["".join("█" if c else "·" for c in band) for band in self.cells()[::-1]]
        lines = [f"coverage {self.percent:3.0f} % (target {self.target:.0f} %), {self.count} samples"]
        lines += [f"  {'+Z' if i == 0 else '-Z' if i == len(rows) - 1 else '  '} {row}" for i, row in
                  enumerate(rows)]
        advice = cov.advice(self.halves) if self.halves else None
        lines.append(advice or ("rotate slowly about every axis" if self.percent < self.target else
                                "coverage reached"))
        if self.verdict is not None:
            lines.append(f"fit: {self.verdict.level}: {self.verdict.summary()}")
        lines.append("Ctrl-C to stop and fit with what there is")
        return lines


class GyroGuide:
    """Waits for ``duration`` s of stillness, collecting every sample; "motion detected" restarts it."""

    def __init__(self, duration: float = 5.0):
        self.duration = duration
        self.window = _Window(duration + 1.0)
        self._batches = []
        self.still = 0.0

    def feed(self, batch) -> None:
        if len(batch) == 0:
            return
        self._batches.append(batch)
        self.window.add(batch.time, batch.acc, batch.gyr)
        self.still = self.window.still_for()

    @property
    def done(self) -> bool:
        return self.still >= self.duration

    def status_lines(self) -> list[str]:
        if self.still <= 0:
            return ["motion detected: put the device down and keep it still"]
        share = min(1.0, self.still / self.duration)
        bar = "█" * int(20 * share) + "░" * (20 - int(20 * share))
        return [f"keep still {bar} {self.still:.1f}/{self.duration:.1f} s"]

    def recording(self):
        return _joined(self._batches)

    def result(self):
        from imutool.calibration import gyro
        return gyro.calibrate(self.recording(), min_duration=min(self.duration, gyro.MIN_DURATION))


class ImuGuide(AccelGuide):
    """Guides ≥ ``target`` distinct still poses (all six faces among them) with rotations between them,
    keeping every sample: the accelerometer and gyroscope are fitted on the whole recording."""

    def __init__(self, hold: float = 1.5, target: int = 20):
        super().__init__("multi-pose", hold, target)
        self._batches = []

    def feed(self, batch) -> None:
        if len(batch):
            self._batches.append(batch)
        before = len(self.poses)
        super().feed(batch)
        if len(self.poses) > before and not self.done:
            self.message = f"captured pose {len(self.poses)}: rotate to a new face or tilt, then hold still"

    def recording(self):
        return _joined(self._batches)


def _joined(batches):
    """One Recording (IMU samples only) of the batches fed so far."""
    from imutool.recording import Recording
    if not batches:
        return Recording(np.empty(0), np.empty((0, 3)), np.empty((0, 3)))
    return Recording(np.concatenate([b.time for b in batches]), np.vstack([b.acc for b in batches]),
                     np.vstack([b.gyr for b in batches]))
