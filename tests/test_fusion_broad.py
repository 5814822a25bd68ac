"""Real data: the published BROAD numbers reproduced on the 16 shared trials (README of the dataset)."""

import numpy as np
import pytest

from conftest import broad_trials, requires_broad
from imutool import metrics, rotations
from imutool.fusion import fuse, madgwick, registry, triad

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


def test_default_algorithm_is_the_most_accurate_on_broad(trials):
    """Every registered causal algorithm with its default parameters; the default must have the lowest
    mean total error, and meet the 2.40° target."""
    totals = {name: mean_total(trials, lambda rec, name=name: fuse(rec, name, frame="enu").quat)
              for name in registry.algorithms()}
    best = min(totals, key=totals.get)
    assert registry.default() == best, totals
    assert mean_total(trials, lambda rec: fuse(rec, frame="enu").quat) == totals[best] <= 2.40
    assert list(registry.BY_ACCURACY) == sorted(registry.BY_ACCURACY, key=lambda n: totals.get(n, np.inf))


def test_published_mahony_result_is_close(trials):
    """Mahony Kp = 0.74, Ki = 0.0012: 8.988° published on these trials; we get 8.981° (start-up detail of
    the published run unknown), so the check is to 0.02°."""
    total = mean_total(trials, lambda rec: fuse(rec, "mahony", frame="enu", kp=0.74, ki=0.0012).quat)
    assert total == pytest.approx(8.988, abs=0.02)
