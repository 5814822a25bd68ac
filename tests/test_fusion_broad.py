"""Real data: the published BROAD numbers reproduced on the 16 shared trials (README of the dataset)."""

import numpy as np
import pytest

from conftest import broad_trials, requires_broad
from imutool import metrics, rotations
from imutool.fusion import fuse, madgwick, triad

pytestmark = requires_broad


@pytest.fixture(scope="module")
def trials():
    from imutool.broad import load_trial
    return [load_trial(path) for path in broad_trials()]


def mean_total(trials, estimate) -> float:
    return float(np.mean([metrics.rmse_deg(estimate(rec), truth.quat, move)["total"]
                          for rec, truth, move in trials]))


def test_published_madgwick_result_is_reproduced(trials):
    """x-io Madgwick, β = 0.12, in NWU, started from the TRIAD orientation of the first sample, rotated
    NWU→ENU by +90° about z: mean total RMSE 5.195°."""
    def published(rec):
        q0 = rotations.change_frame(triad(rec.acc[0], rec.mag[0])[0], "ned", "nwu")
        nwu = madgwick(rec.gyr, rec.acc, rec.mag, dt=1 / 285.714, beta=0.12, variant="xio", q0=q0, frame="nwu")
        return rotations.multiply([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], nwu)

    assert mean_total(trials, published) == pytest.approx(5.195, abs=0.01)
    via_fuse = mean_total(trials, lambda rec: fuse(rec, "madgwick", frame="enu", beta=0.12, variant="xio").quat)
    assert via_fuse == pytest.approx(5.195, abs=0.01)


def test_paper_variant_differs_from_the_published_code(trials):
    paper = mean_total(trials, lambda rec: fuse(rec, "madgwick", frame="enu", beta=0.12).quat)
    assert abs(paper - 5.195) > 0.03


def test_vqf_reproduces_its_published_number(trials):
    total = mean_total(trials, lambda rec: fuse(rec, "vqf", frame="enu").quat)
    assert total == pytest.approx(2.397, abs=0.005)


def test_mekf_smoother_beats_its_own_forward_pass(trials):
    """Physics: the two-filter smoother sees every sample for every row, so on these trials its mean error is
    below that of the same filter run forward only (the truth decides, not a stored number)."""
    forward = mean_total(trials, lambda rec: fuse(rec, "mekf", frame="enu").quat)
    smoothed = mean_total(trials, lambda rec: fuse(rec, "mekf", frame="enu", smooth=True).quat)
    assert smoothed < forward


def test_published_mahony_result_is_close(trials):
    """Mahony Kp = 0.74, Ki = 0.0012: 8.988° published on these trials; we get 8.981° (start-up detail of
    the published run unknown), so the check is to 0.02°."""
    total = mean_total(trials, lambda rec: fuse(rec, "mahony", frame="enu", kp=0.74, ki=0.0012).quat)
    assert total == pytest.approx(8.988, abs=0.02)
