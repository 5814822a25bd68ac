"""Live guides fed with a synthetic recording in 0.1 s batches (as a device stream delivers them)."""

import numpy as np
from scipy.spatial.transform import Rotation

from imutool.calibration.live import AccelGuide, GyroGuide, MagGuide
from imutool.recording import Recording
from test_calibration_accel import FACES, max_tilt_error, pose_recording, truth
from test_calibration_mag import raw_readings


def batches(rec, seconds=0.1):
    edges = np.arange(rec.time[0], rec.time[-1] + seconds, seconds)
    for t0, t1 in zip(edges[:-1], edges[1:]):
        yield rec.slice(t0, t1)
        yield rec.slice(t1, t1)    # an empty batch, as a quiet port gives


def test_accel_guide_captures_each_face_once_and_fits():
    order = ["+Z", "-X", "+Z", "+Y", "-Z", "+X", "-Y"]           # +Z twice: the second is rejected
    cal_true = truth()
    rec = pose_recording([FACES[f] for f in order], cal_true, hold=2.5)
    guide = AccelGuide(hold=1.5)
    messages = []
    for batch in batches(rec):
        guide.feed(batch)
        messages.append(guide.status_lines()[-1])
        if guide.done:
            break
    assert guide.done and len(guide.poses) == 6
    assert [p.face for p in guide.poses] == ["+Z", "-X", "+Y", "-Z", "+X", "-Y"]
    assert "+Z is already done: turn to another face" in messages
    assert "motion detected" in messages
    assert max_tilt_error(guide.result().calibration, cal_true) < 0.2


def test_gyro_guide_waits_for_stillness():
    bias = np.array([0.01, -0.02, 0.005])
    rec = pose_recording([FACES["+X"], FACES["+Z"]], truth(), hold=6.0, move=2.0, gyro_bias=bias)
    guide = GyroGuide(duration=4.0)
    seen_motion = False
    for batch in batches(rec.slice(5.0, None)):    # starts 1 s before the motion
        guide.feed(batch)
        seen_motion |= guide.status_lines()[0].startswith("motion detected")
        if guide.done:
            break
    assert guide.done and seen_motion
    assert guide.recording().time[-1] > 12.0      # it waited for the second still period
    assert np.allclose(guide.result().calibration.offset, bias, atol=1e-3)


def test_mag_guide_fills_coverage():
    n = 2000
    rotations = Rotation.random(n, random_state=11)
    rec = Recording(np.arange(n) / 50.0, np.zeros((n, 3)), np.zeros((n, 3)), raw_readings(rotations),
                    np.arange(n) / 50.0)
    guide = MagGuide(target=80.0)
    first = None
    for batch in batches(rec):
        guide.feed(batch)
        if first is None and guide.count >= 20:
            first = guide.percent
        if guide.done:
            break
    assert guide.done and first < 60 and guide.percent >= 80 and guide.verdict.level == "good"
    assert guide.cells().shape == (6, 12)
    assert guide.status_lines()[0].startswith("coverage")
    assert guide.samples()[0].shape == (guide.count, 3)
