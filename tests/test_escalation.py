"""Escalation, through the public path only (``semvps.Localizer.localize`` and the JSON of its
search report): when the best pose lies on the rim of the region (position or yaw) or the match
is not trusted, the search runs once more over the next ring (README: 1.6x the radius and at
least 10 m more, at most 150 m) and the full yaw circle, and keeps the better answer.

The query is rendered from the model at a known pose, so the right answer is known; the prior
is placed so that exactly one trigger fires.  Ties keep the first answer: the second search
covers the first region on the same grid, so when the truth lies in the first region it finds
the same best candidate with the same score, and only a strictly better score may replace it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from test_region import _free_offset, _prior  # the same prior helpers as the region tests

import semvps
from semvps.camera import Intrinsics
from semvps.frames import Pose
from semvps.search import region as rg
from semvps.search.candidates import SearchPreset, ground_below

K = Intrinsics.from_fov(120.0, 320, 240)
#: The default configuration on 0.5° candidate panoramas (4x fewer rays than 0.25°) and a 160 px working
#: width: a search of a 20 m disc in seconds; the query is rendered from the model, so the match stays exact.
AUTO = semvps.CONFIGS["auto"].with_(pano_res_deg=0.5, working_width_px=160)


@pytest.fixture(scope="module")
def street():
    from semvps.citymodel import synthetic

    city = synthetic.make_city("street", 0)
    loc = semvps.Localizer(city.model)
    rng = np.random.default_rng(5)
    xy = np.asarray(city.sample_street_position(rng, margin_m=2.0), float)
    zg, _ = ground_below(loc.caster, xy[None])
    truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), float(rng.uniform(-180, 180)), 0.0, 0.0)
    q = loc.caster.perspective(truth, K).labels
    yield loc, truth, q
    loc.close()


def _corrupt(q: np.ndarray, share: float, seed: int = 0) -> np.ndarray:
    """``share`` of the labelled pixels set to another class (a segmenter that is wrong that often)."""
    rng = np.random.default_rng(seed)
    out = q.copy()
    flat = out.ravel()
    v = np.flatnonzero(flat != 255)
    pick = rng.choice(v, int(share * len(v)), replace=False)
    flat[pick] = (flat[pick] + rng.integers(1, 6, len(pick))) % 6
    return out


def _err_m(res, truth) -> float:
    return math.hypot(*(np.asarray(res.pose.position_m[:2]) - truth.position_m[:2]))


def _check_keep_the_better(res, rep: dict) -> None:
    """Every escalation record: taken exactly when the second score is strictly better, and the
    final region / answer are the taken search's."""
    for e in rep["escalations"]:
        key = e.get("compared_by", "likelihood")
        before, after = e[f"{key}_before"], e[f"{key}_after"]
        assert e["taken"] == (after is not None and after > before), e
        assert e["radius_m"] <= rg.MAX_RADIUS_M and e["yaw_range_deg"] == 180.0
    taken = [e for e in rep["escalations"] if e["taken"]]
    if taken:
        assert rep["final_radius_m"] == taken[-1]["radius_m"] and rep["final_yaw_range_deg"] == 180.0
    else:
        assert rep["final_radius_m"] == rep["region"]["radius_m"]


def test_a_trusted_answer_inside_the_region_is_not_escalated(street):
    loc, truth, q = street
    res = loc.localize((q, K), _prior(loc, truth.position_m[:2], truth.yaw_deg + 2.0, accuracy_m=3.0, yaw_accuracy_deg=4.0), AUTO)
    rep = res.search_report.to_json()
    assert res.status == "ok", res.reason
    assert rep["escalations"] == [] and rep["final_radius_m"] == 10.0 and rep["final_yaw_range_deg"] == 12.0
    assert _err_m(res, truth) < 0.5


def test_yaw_rim_escalates_and_a_tie_keeps_the_first_answer(street):
    """The truth's yaw is 12° from the prior's, the edge of a ±12° range (3 x 4°): escalated to the next
    ring (10 m -> 20 m: 10 m more, not 1.6x) and the full circle, which finds the same pose with the same
    score, so the first answer (and its region) stands."""
    loc, truth, q = street
    res = loc.localize((q, K), _prior(loc, truth.position_m[:2], truth.yaw_deg - 12.0, accuracy_m=3.0, yaw_accuracy_deg=4.0),
                       AUTO.with_(refine=False))
    rep = res.search_report.to_json()
    assert len(rep["escalations"]) == 1, rep["escalations"]
    e = rep["escalations"][0]
    assert "yaw" in e["reason"] and "rim" not in e["reason"], e
    assert e["radius_m"] == pytest.approx(20.0) and e["yaw_range_deg"] == 180.0
    assert e["taken"] is False, e
    assert rep["final_radius_m"] == 10.0 and rep["final_yaw_range_deg"] == 12.0
    assert _err_m(res, truth) < 0.5 and abs((res.pose.yaw_deg - truth.yaw_deg + 180) % 360 - 180) < 1.0
    _check_keep_the_better(res, rep)


def _beyond_the_first_disc(loc, truth, q, cfg):
    xy = _free_offset(loc, truth, 14.0)
    return loc.localize((q, K), _prior(loc, xy, truth.yaw_deg + 5.0, accuracy_m=5.0, yaw_accuracy_deg=5.0), cfg)


def test_position_rim_escalates_and_the_better_second_search_is_kept(street):
    """Stated 5 m: the first disc is 10.05 m (the floor), the truth 14 m away; the paper's pick (the likelihood's
    argmax) lands on the rim, which escalates to max(1.6 x 10.05, 10.05 + 10) = 20.05 m, where the truth is found
    and taken."""
    loc, truth, q = street
    res = _beyond_the_first_disc(loc, truth, q, AUTO.with_(pick="likelihood", basins=1))
    rep = res.search_report.to_json()
    assert rep["region"]["radius_m"] == pytest.approx(20.05, abs=0.01) and rep["region"]["yaw_range_deg"] == 180.0
    assert len(rep["escalations"]) == 1, rep["escalations"]
    e = rep["escalations"][0]
    assert "rim" in e["reason"], e
    assert e["radius_m"] == pytest.approx(20.05, abs=0.01) and e["taken"] is True, e
    assert rep["final_radius_m"] == pytest.approx(20.05, abs=0.01) and rep["final_yaw_range_deg"] == 180.0
    assert _err_m(res, truth) < 1.0  # the grid is 1 m: the truth, not its rim neighbour 4 m short of it
    _check_keep_the_better(res, rep)


def test_a_truth_beyond_the_first_disc_is_found_or_not_trusted(street):
    """The default configuration must not answer 'ok' far from a truth that lies outside its first disc: it either
    escalates and finds it, or says it is not to be trusted.  (It did answer 'ok' 8.5 m off, a 68 % radius of
    2.2 m: the posterior's pick was pulled 5.5 m towards the prior, off the rim, while the likelihood's own best
    lay on it; the likelihood's best on the rim now escalates too.)"""
    loc, truth, q = street
    res = _beyond_the_first_disc(loc, truth, q, AUTO)
    err = _err_m(res, truth)
    assert err < 1.0 or res.status != "ok", (err, res.status, res.uncertainty.horizontal_accuracy_m)


def test_low_confidence_escalates_and_the_disagreement_threshold_is_0_25(street):
    """34 % of the labels wrong gives a disagreement of ~0.29 at the (correct) answer: above the 0.25
    threshold, below 0.35, so moving the threshold anywhere in (0.29, 0.35] fails here.  The second search
    finds the same answer: not taken."""
    loc, truth, q = street
    res = loc.localize((_corrupt(q, 0.34), K),
                       _prior(loc, truth.position_m[:2], truth.yaw_deg, accuracy_m=3.0, yaw_accuracy_deg=4.0), AUTO)
    assert 0.26 < res.disagreement < 0.34, res.disagreement
    assert res.status == "low_confidence" and "disagrees" in res.reason, res.reason
    rep = res.search_report.to_json()
    assert len(rep["escalations"]) == 1 and "disagrees" in rep["escalations"][0]["reason"], rep["escalations"]
    assert _err_m(res, truth) < 0.5
    _check_keep_the_better(res, rep)


def test_escalation_is_capped_at_150_m_and_stops_there(street):
    """A 100 m region escalates to 150 m, not 1.6 x 100 = 160 m; a 150 m full-circle region (the largest)
    is not searched again, however untrusted its answer (a coarse 10 m grid, 37 % of the labels wrong)."""
    loc, truth, q = street
    qc = _corrupt(q, 0.37)
    for radius, yaw_range, escalations in ((100.0, 30.0, [150.0]), (150.0, 180.0, [])):
        cfg = semvps.Config(name="wide", region=SearchPreset("wide", radius, 10.0, yaw_range, 10.0), escalate=True,
                            working_width_px=64, refine=False, pano_res_deg=1.0)
        res = loc.localize((qc, K), _prior(loc, truth.position_m[:2], truth.yaw_deg), cfg)
        assert res.status == "low_confidence", res.reason  # the trigger fires in both
        rep = res.search_report.to_json()
        assert [e["radius_m"] for e in rep["escalations"]] == escalations, rep["escalations"]
        assert rep["final_radius_m"] <= rg.MAX_RADIUS_M
        _check_keep_the_better(res, rep)
