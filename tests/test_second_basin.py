"""The refined basins as a second mode (issue 20): between close walls the grid's values sit far
below the sharp peaks they sample, so a refined look-alike elsewhere can hold a fifth of the
mass while the grid's second mode holds a few per cent (alley, seed 0, #16: an answer 41 m off
was ``ok``).  Analytic shares of two basins; the status and the escalation rule that read it;
the canyon cascade's mode selection on a hand-made level."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from semvps.frames import Pose
from semvps.pipeline import plan as P
from semvps.pipeline.judge import basins_second
from semvps.pipeline.prior_density import prior_density
from semvps.search.fast.cascade import _mode_bests
from semvps.search.fast.schedule import FINE_GRID_MODES, schedule_for_region
from semvps.search.region import Region
from semvps.search.candidates import get_preset
from semvps import uncertainty as unc


def test_second_basin_share_is_the_two_basins_normalised_weight():
    xy = [[0.0, 0.0], [1.0, 0.0], [30.0, 40.0]]
    # equal weights: half each; the basin 1 m away is the answer's own (within the ok radius, 5 m)
    sb = unc.second_basin(xy, [0.0, 5.0, 0.0], [0.0, 0.0], 0)
    assert sb["index"] == 2 and sb["share"] == pytest.approx(0.5)
    assert sb["distance_m"] == pytest.approx(50.0) and sb["offset_m"] == pytest.approx([30.0, 40.0])
    # four times less mass: 1 / (1 + 4) = 20 %
    sb = unc.second_basin(xy, [math.log(4.0), 0.0, 0.0], [0.0, 0.0], 0)
    assert sb["share"] == pytest.approx(0.2)
    # a far basin far below the answer: a tiny share, no overflow
    assert unc.second_basin(xy, [2000.0, 0.0, 0.0], [0.0, 0.0], 0)["share"] == pytest.approx(0.0, abs=1e-300)
    # every other basin within the separation: none
    assert unc.second_basin([[0.0, 0.0], [3.0, 3.0]], [0.0, 0.0], [0.0, 0.0], 0) is None
    assert unc.second_basin([[0.0, 0.0], [3.0, 3.0]], [0.0, 0.0], [0.0, 0.0], 0, separation_m=3.0)["share"] == pytest.approx(0.5)


def test_basins_second_weights_by_the_tempered_likelihood_and_the_prior():
    pose = Pose((0.0, 0.0, 1.5), 0.0, 0.0, 0.0)
    flat = prior_density(pose, None, None, has_compass=False, floor=0.1)
    basins = [{"position_local_m": [0.0, 0.0, 1.5], "yaw_deg": 0.0, "likelihood": 0.7},
              {"position_local_m": [20.0, 0.0, 1.5], "yaw_deg": 0.0, "likelihood": 0.7 * 4.0 ** (-1.0 / 24.0)}]
    # without a prior the share is the likelihood ratio at the temperature: L2^24 / (L1^24 + L2^24) = 1/5
    assert basins_second(basins, 0, flat, 24.0)["share"] == pytest.approx(0.2)
    # a GNSS prior at the answer (68 % radius 10 m) takes mass from the basin 20 m off
    g = prior_density(pose, 10.0, None, has_compass=False, floor=0.1)
    assert basins_second(basins, 0, g, 24.0)["share"] < 0.05
    assert basins_second(basins[:1], 0, flat, 24.0) is None


def test_a_second_refined_basin_is_low_confidence_but_does_not_escalate():
    kw = dict(has_candidates=True, valid_pixels=100, disagreement=0.1, second_mode_share=0.01,
              horizontal_accuracy_m=1.0)
    assert unc.status_rule(**kw, second_basin={"share": 0.19, "distance_m": 41.0})[0] == "ok"
    status, reason = unc.status_rule(**kw, second_basin={"share": 0.21, "distance_m": 41.0})
    assert status == "low_confidence" and unc.SECOND_BASIN_REASON in reason and "41 m" in reason
    prior = Pose((0.0, 0.0, 1.5), 0.0, 0.0, 0.0)
    plan = P.Plan(prior, Region(40.0, 30.0, "stated accuracy"), get_preset("small").with_(radius_m=40.0), True, None)
    inside = Pose((3.0, 0.0, 1.5), 2.0, 0.0, 0.0)
    # both basins lie inside the region: a bigger one cannot tell them apart
    assert P.escalation_reason(inside, status, reason, plan) == ""
    # the grid's own second mode still escalates, and so does a reason beside the basin's
    _, both = unc.status_rule(**{**kw, "second_mode_share": 0.3}, second_basin={"share": 0.21, "distance_m": 41.0})
    assert "multi-modal" in P.escalation_reason(inside, "low_confidence", both, plan)
    assert unc.SECOND_BASIN_REASON not in P.escalation_reason(inside, "low_confidence", both, plan)


def test_the_canyon_cascade_carries_distinct_modes_and_the_1_m_cascade_does_not():
    fine = schedule_for_region(40.0, 0.25, 30.0, 1.0)
    last = fine.levels[-1]
    assert last.res_deg == 1.0 and last.modes == FINE_GRID_MODES and last.modes_radius_steps == 4
    assert fine.rerank_modes == FINE_GRID_MODES // 2 and fine.rerank_modes_radius_steps == 4
    coarse = schedule_for_region(40.0, 1.0, 30.0, 1.0)
    assert coarse.levels[-1].modes == 0 and coarse.rerank_modes == 0


def test_mode_bests_takes_the_best_of_each_mode_not_the_best_of_one():
    # a line of 40 nodes 0.25 m apart, one yaw, one tilt: a broad strong mode at nodes 0-9 and a
    # weaker, sharp one at node 30; the 3 best all lie in the first
    n_pos = 40
    ij = np.stack([np.arange(n_pos), np.zeros(n_pos, int)], 1)
    val = np.full(n_pos, -50.0)
    val[:10] = -np.abs(np.arange(10) - 4.0)  # peak at node 4
    val[30] = -1.5
    lp, lr = np.arange(n_pos), np.zeros(n_pos, np.int64)
    S_ = SimpleNamespace(TP=1, offsets=np.array([0.0]), c=SimpleNamespace(n_rotations=1))
    got = _mode_bests(lp, lr, val, ij, S_, 3, radius_steps=4)
    assert list(got) == [4, 30, 9]  # flat ids = position * n_rotations + rotation; then the first's far shoulder
    assert set(np.argsort(-val, kind="stable")[:3]) == {3, 4, 5}
    # the modes are at least radius_steps apart
    pos = np.sort(got)
    assert np.all(np.diff(pos) > 4)


def test_the_readme_states_the_canyon_grid_s_basins_and_modes():
    from pathlib import Path

    from semvps import DEFAULT_CONFIG
    from semvps.pipeline.basins import FINE_GRID_BASINS_FACTOR, FINE_GRID_MAX_GAIN

    text = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())
    assert FINE_GRID_BASINS_FACTOR == 2 and "twice `Config.basins` are refined" in text
    beta = DEFAULT_CONFIG.pick_temperature
    assert f"those within {beta:g} x ln {FINE_GRID_MAX_GAIN:g} of the best" in text
    assert f"the best of {FINE_GRID_MODES} distinct modes 1 m apart" in text
    assert f"the best of {FINE_GRID_MODES // 2} of them are re-scored exactly" in text
    assert "no other refined basin more than `ok_max_accuracy_m` away with more than 20 %" in text
