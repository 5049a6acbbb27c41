"""Temperature scaling of the status's basin weights (semvps.evaluate.basin_calibration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from semvps.evaluate.basin_calibration import BasinSample, fit_temperature, mean_nll, samples_from_records
from semvps.evaluate.run import record_density


def _drawn(t_true: float, n: int, seed: int) -> list[BasinSample]:
    """Answers of 4 basins whose right one is drawn from softmax(t_true log L + log prior): the
    process the fit assumes, so its maximum-likelihood temperature must come back."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        lnl = np.log(rng.uniform(0.85, 0.96, 4))  # refined basins of clean queries: within ~10 % of each other
        lp = rng.normal(0.0, 1.0, 4)
        w = t_true * lnl + lp
        p = np.exp(w - w.max())
        right = np.zeros(4, bool)
        right[rng.choice(4, p=p / p.sum())] = True
        out.append(BasinSample(lnl, lp, right))
    return out


@pytest.mark.parametrize("t_true", [24.0, 120.0])
def test_the_fit_recovers_the_temperature_that_drew_the_right_basins(t_true):
    samples = _drawn(t_true, 3000, seed=int(t_true))
    best, table = fit_temperature(samples)
    assert best == pytest.approx(t_true, rel=0.2)
    assert table[best] < mean_nll(samples, t_true / 4) and table[best] < mean_nll(samples, t_true * 4)


def test_nll_of_two_equal_basins_is_log_2_at_any_temperature():
    s = BasinSample(np.log([0.9, 0.9]), np.zeros(2), np.array([True, False]))
    for t in (3.0, 24.0, 960.0):
        assert mean_nll([s], t) == pytest.approx(math.log(2.0))
    both = BasinSample(np.log([0.9, 0.5]), np.zeros(2), np.array([True, True]))  # every basin right: certain
    assert mean_nll([both], 24.0) == pytest.approx(0.0, abs=1e-12)


def _record(basins_xy, likelihoods, truth_xy):
    return {"scenario": "alley", "index": 3, "truth": {"position_local_m": [*truth_xy, 1.5]},
            "prior": {"position_local_m": [0.0, 0.0, 1.5], "yaw_deg": 10.0, "pitch_deg": 0.0, "roll_deg": 0.0},
            "prior_accuracy_m": 20.0, "prior_yaw_accuracy_deg": 25.0,
            "methods": {"combined": {"failed": False, "basins": [
                {"position_local_m": [x, y, 1.5], "yaw_deg": 12.0, "likelihood": lk} for (x, y), lk in zip(basins_xy, likelihoods)]}}}


def test_samples_read_the_records_basins_truth_and_the_judges_prior():
    rec = _record([(0.0, 0.0), (30.0, 0.0), (3.0, 3.9)], [0.95, 0.93, 0.90], truth_xy=(-0.5, -0.5))
    far = _record([(40.0, 0.0), (-40.0, 0.0)], [0.95, 0.93], truth_xy=(0.0, 0.0))
    samples, missed = samples_from_records([rec, far, {"methods": {"combined": {"failed": True}}}], prior_floor=0.1)
    assert missed == 1 and len(samples) == 1  # no basin of `far` within 5 m of its truth; a failed answer has none
    s = samples[0]
    assert s.right.tolist() == [True, False, False]  # (3, 3.9) is 4.9 m from the origin but 5.6 m from the truth
    np.testing.assert_allclose(s.log_likelihood, np.log([0.95, 0.93, 0.90]))
    dens = record_density(rec, 0.1)
    assert s.log_prior[1] == pytest.approx(dens.log_pose(np.array([30.0, 0.0, 1.5]), 12.0))
    assert s.log_prior[0] > s.log_prior[1]  # nearer the stated position


def test_fit_without_samples_says_so():
    with pytest.raises(ValueError, match="no answer with a refined basin near the truth"):
        fit_temperature([])
