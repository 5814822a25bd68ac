"""Real data (BROAD, Laidig et al. 2021): stillness against the dataset's own movement mask, gyro bias
from its rest periods, and the magnetometer fit on trials that rotate (accepted) or only translate (refused)."""

import numpy as np
import pytest

from conftest import BROAD_DIR, requires_broad
from imutool.calibration import gyro, mag, stillness
from imutool.errors import ImutoolError

pytestmark = requires_broad


def trial(name):
    from imutool.broad import load_trial
    return load_trial(BROAD_DIR / f"{name}.hdf5")


@pytest.mark.parametrize("name", ["05_undisturbed_slow_rotation_with_breaks_B",
                                  "14_undisturbed_slow_translation_with_breaks_B"])
def test_stillness_agrees_with_the_movement_mask(name):
    rec, _, movement = trial(name)
    still = stillness.still_mask(rec.time, rec.acc, rec.gyr)
    rest = ~movement
    assert (still & rest).sum() / still.sum() >= 0.99      # what we call still, BROAD calls rest
    assert (still & rest).sum() / rest.sum() >= 0.9        # and we find most of its rest


def test_gyro_bias_from_real_rest_periods():
    rec, _, movement = trial("05_undisturbed_slow_rotation_with_breaks_B")
    fit = gyro.calibrate(rec)
    segment = slice(fit.segment.start, fit.segment.stop)
    assert not movement[segment].any()
    # the bias is the same in another rest period of the same trial (within 3 noise/√n)
    others = [s for s in stillness.still_segments(rec.time, rec.acc, rec.gyr, min_duration=2.0)
              if s.start != fit.segment.start]
    assert others
    other = max(others, key=lambda s: s.duration)
    tolerance = 3 * np.hypot(other.gyr_std / np.sqrt(other.samples), fit.calibration.quality["bias_std"]) + 2e-4
    assert np.all(np.abs(other.gyr_mean - fit.calibration.offset) <= tolerance)


def test_magnetometer_on_a_rotating_trial():
    rec, _, _ = trial("02_undisturbed_slow_rotation_B")
    fit = mag.calibrate_mag(rec.mag)
    assert fit.verdict.level == "good" and fit.model == "full"
    assert 25 <= fit.calibration.field_strength <= 65
    assert fit.quality["residual_rms_percent"] < 3


def test_magnetometer_refuses_a_trial_without_rotation():
    rec, _, _ = trial("10_undisturbed_slow_translation_A")
    with pytest.raises(ImutoolError, match="hardly turned"):
        mag.calibrate_mag(rec.mag)
