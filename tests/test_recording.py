import numpy as np
import pytest

from imutool import Recording, ImutoolError


def make(n=10, **kwargs):
    t = np.arange(n) * 0.01
    return Recording(time=t, acc=np.zeros((n, 3)), gyr=np.zeros((n, 3)), **kwargs)


def test_arrays_become_contiguous_float64():
    rec = Recording(time=[0, 1, 2], acc=np.ones((3, 3), dtype=np.float32)[:, :], gyr=np.zeros((3, 3), int))
    assert rec.acc.dtype == np.float64 and rec.acc.flags.c_contiguous
    assert rec.gyr.dtype == np.float64


@pytest.mark.parametrize("bad, message", [
    (dict(time=[0, 2, 1]), "time goes backwards at sample 2"),
    (dict(time=[0, np.nan, 1]), "non-finite timestamp at sample 1"),
    (dict(acc=np.zeros((3, 2))), "Recording.acc: expected shape (N, 3)"),
    (dict(gyr=np.zeros((4, 3))), "Recording.gyr: 4 samples but time has 3"),
    (dict(acc=[[0, 0, 0], [0, np.inf, 0], [0, 0, 0]]), "infinite value at sample 1"),
])
def test_validation_names_the_problem(bad, message):
    args = dict(time=[0, 1, 2], acc=np.zeros((3, 3)), gyr=np.zeros((3, 3)))
    args.update(bad)
    with pytest.raises(ImutoolError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Recording(**args)


def test_nan_marks_a_missing_sensor():
    rec = Recording(time=[0, 1], acc=[[0, 0, 9.8], [0, 0, 9.8]], gyr=[[np.nan] * 3, [0, 0, 0]])
    assert np.isnan(rec.gyr[0]).all()


def test_mag_needs_its_time():
    with pytest.raises(ImutoolError, match="together"):
        make(mag=np.zeros((2, 3)))
    with pytest.raises(ImutoolError, match="mag_time"):
        make(mag=np.zeros((2, 3)), mag_time=[0.05, 0.01])


def test_slice_by_time_cuts_imu_and_mag_alike():
    rec = make(100, mag=np.arange(75).reshape(25, 3), mag_time=np.arange(25) * 0.04)
    part = rec.slice(0.2, 0.5)
    assert part.time[0] == pytest.approx(0.2) and part.time[-1] == pytest.approx(0.49)
    assert len(part) == 30
    assert np.all((part.mag_time >= 0.2) & (part.mag_time < 0.5))
    assert len(part.mag_time) == 8  # 0.20, 0.24, ... 0.48


def test_rates_and_duration():
    rec = make(101, mag=np.zeros((26, 3)), mag_time=np.arange(26) * 0.04)
    assert rec.rate == pytest.approx(100.0)
    assert rec.mag_rate == pytest.approx(25.0)
    assert rec.duration == pytest.approx(1.0)


def test_mag_held_is_a_zero_order_hold_that_invents_nothing():
    mag = np.array([[1.0, 0, 0], [2.0, 0, 0]])
    rec = make(10, mag=mag, mag_time=[0.025, 0.05])
    held = rec.mag_held()[:, 0]
    # IMU at 0.00 .. 0.09: nothing before 0.025, the first sample until 0.05, then the second
    assert np.isnan(held[:3]).all()
    assert list(held[3:5]) == [1.0, 1.0]
    assert (held[5:] == 2.0).all()


def test_shared_timestamps_hold_each_rows_own_sample():
    mag = np.arange(30.0).reshape(10, 3)
    rec = make(10, mag=mag, mag_time=np.arange(10) * 0.01)
    assert rec.mag_shares_time
    assert rec.mag_index().tolist() == list(range(10))
    held = rec.mag_held()
    assert np.array_equal(held, mag) and held is not rec.mag
    other = make(10, mag=mag[:5], mag_time=np.arange(5) * 0.02)
    assert not other.mag_shares_time and other.mag_index().tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
