"""Two status rules that read the ``ok`` promise's radius and the region (issue 20).

* A searched region that holds too little of the stated prior cannot promise the truth is in it
  (the paper's fixed 40 m / ±30° labelled answers 42-61 m off ``ok``): the share it holds is a
  non-central chi-square times a von Mises mass, checked here against closed forms and against
  draws from the prior itself.
* The grid's second mode counts for the status only beyond ``ok_max_accuracy_m`` (a nearer one
  keeps the promise whichever is the truth), while the search still escalates on it."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from semvps.frames import Pose
from semvps.pipeline import plan as P
from semvps.pipeline.config import Config, Prior
from semvps.pipeline.prior_density import prior_density
from semvps.search.candidates import get_preset
from semvps.search.region import Region
from semvps import uncertainty as unc


def test_a_disc_of_the_stated_radius_holds_68_percent_and_the_auto_disc_99():
    a = 12.0
    s = unc.sigma_from_accuracy(a)
    assert unc.region_prior_mass([3.0, 4.0], s, [3.0, 4.0], a) == pytest.approx(0.68, abs=1e-6)
    assert unc.region_prior_mass([0.0, 0.0], s, [0.0, 0.0], 2.01 * a) == pytest.approx(0.99, abs=2e-3)
    # nothing stated: nothing to hold
    assert unc.region_prior_mass([0.0, 0.0], None, [0.0, 0.0], 1.0) == 1.0


def test_an_off_centre_disc_and_a_yaw_range_hold_what_draws_from_the_prior_say():
    rng = np.random.default_rng(7)
    s, ys = 15.0, 25.0
    xy = rng.normal(0.0, s, size=(400_000, 2))
    inside = np.hypot(xy[:, 0] - 10.0, xy[:, 1] + 5.0) <= 40.0
    kappa = 1.0 / math.radians(ys) ** 2
    yaw = np.degrees(rng.vonmises(0.0, kappa, size=len(xy)))
    in_yaw = np.abs((yaw - 20.0 + 180.0) % 360.0 - 180.0) <= 30.0
    got = unc.region_prior_mass([0.0, 0.0], s, [10.0, -5.0], 40.0, prior_yaw_deg=0.0, yaw_sigma_deg=ys,
                                centre_yaw_deg=20.0, yaw_range_deg=30.0)
    assert got == pytest.approx(float((inside & in_yaw).mean()), abs=3e-3)
    # the full circle of yaw holds all of the compass
    full = unc.region_prior_mass([0.0, 0.0], s, [10.0, -5.0], 40.0, prior_yaw_deg=0.0, yaw_sigma_deg=ys, yaw_range_deg=180.0)
    assert full == pytest.approx(float(inside.mean()), abs=3e-3)


def test_the_paper_region_with_a_foliage_prior_is_low_confidence_and_auto_is_not():
    prior = Prior(position_model=(0.0, 0.0, 1.5), yaw_deg=90.0, accuracy_m=30.0, yaw_accuracy_deg=25.0)
    pose = Pose((0.0, 0.0, 1.5), 90.0, 0.0, 0.0)
    density = prior_density(pose, 30.0, 25.0, has_compass=True)
    paper = P.make_plan(prior, pose, Config(region="paper-imu"))
    m = P.region_prior_mass(paper, density)
    s, ys = unc.sigma_from_accuracy(30.0), 25.0
    want = (1.0 - math.exp(-0.5 * (40.0 / s) ** 2))
    from scipy.stats import vonmises

    want *= vonmises.cdf(math.radians(30.0), 1.0 / math.radians(ys) ** 2) - vonmises.cdf(-math.radians(30.0), 1.0 / math.radians(ys) ** 2)
    assert paper.region.radius_m == 40.0 and paper.region.yaw_range_deg == 30.0
    assert m == pytest.approx(want, rel=1e-9) and m < 0.7
    # within reach of the ok promise (5 m, 15°): the disc of 45 m and ±45°, as the judge asks
    kappa = 1.0 / math.radians(ys) ** 2
    reach = (1.0 - math.exp(-0.5 * (45.0 / s) ** 2)) * (vonmises.cdf(math.radians(45.0), kappa) - vonmises.cdf(-math.radians(45.0), kappa))
    m = P.region_prior_mass(paper, density, 5.0, 15.0)
    assert m == pytest.approx(reach, rel=1e-9) and 0.8 < m < 0.9
    auto = P.make_plan(prior, pose, Config())
    assert P.region_prior_mass(auto, density) >= 0.98 and P.region_prior_mass(auto, density, 5.0, 15.0) > 0.99
    kw = dict(has_candidates=True, valid_pixels=100, disagreement=0.1, second_mode_share=0.0, horizontal_accuracy_m=1.0)
    status, reason = unc.status_rule(**kw, region_prior_mass=m)
    assert status == "low_confidence" and unc.REGION_REASON in reason and f"{m:.0%}" in reason
    assert unc.status_rule(**kw, region_prior_mass=P.region_prior_mass(auto, density))[0] == "ok"
    assert unc.status_rule(**kw, region_prior_mass=0.95)[0] == "ok"
    assert unc.status_rule(**kw, region_prior_mass=0.949)[0] == "low_confidence"
    # a caller's own region (a track's predicted one, centred on its prediction): not weighed against this prior
    given = P.make_plan(prior, pose, Config(), search_region=(pose, get_preset("tiny")))
    assert given.given and P.region_prior_mass(given, density, 5.0, 15.0) is None and not paper.given
    # a bigger region of the same kind cannot help what the app fixed: the reason does not escalate
    inside = Pose((3.0, 0.0, 1.5), 92.0, 0.0, 0.0)
    assert P.escalation_reason(inside, status, reason, paper, second_mode_share=0.0) == ""


def _two_peaks(share2: float, offset_m: float, n: int = 10):
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    lik = np.full(len(ij), 1e-300)
    lik[np.flatnonzero((ij == [0, 0]).all(axis=1))[0]] = 1.0 - share2
    lik[np.flatnonzero((ij == [int(offset_m), 0]).all(axis=1))[0]] = share2
    return unc.posterior(lik[:, None], ij * 1.0, [0.0], temperature=1.0, grid_ij=ij, spacing_m=1.0)


@pytest.mark.parametrize("offset_m,status", [(4, "ok"), (5, "ok"), (6, "low_confidence"), (9, "low_confidence")])
def test_the_grid_second_mode_counts_beyond_the_ok_radius_only(offset_m, status):
    """30 % of the mass 4-5 m away: whichever is the truth, the answer is within 5 m of it."""
    u = unc.estimate_uncertainty(_two_peaks(0.3, offset_m), [0.0, 0.0], disagreement=0.0)
    assert u.second_mode_share == pytest.approx(0.3)
    assert u.status == status, u.reason
    assert ("multi-modal" in u.reason) == (status != "ok")


def test_the_search_still_escalates_on_a_near_second_mode():
    prior = Pose((0.0, 0.0, 1.5), 0.0, 0.0, 0.0)
    plan = P.Plan(prior, Region(40.0, 30.0, "stated accuracy"), get_preset("small").with_(radius_m=40.0), True, None)
    inside = Pose((3.0, 0.0, 1.5), 2.0, 0.0, 0.0)
    why = P.escalation_reason(inside, "ok", "", plan, second_mode_share=0.3)
    assert why == "multi-modal posterior: a second mode holds 30% of the mass (> 20%)"
    assert P.escalation_reason(inside, "ok", "", plan, second_mode_share=0.19) == ""
    # the status's own multi-modal reason is not said twice
    _, reason = unc.status_rule(has_candidates=True, valid_pixels=1, disagreement=0.0, second_mode_share=0.3,
                                horizontal_accuracy_m=1.0, second_mode_distance_m=8.0)
    assert P.escalation_reason(inside, "low_confidence", reason, plan, second_mode_share=0.3).count("multi-modal") == 1


def test_the_readme_states_the_region_rule():
    text = " ".join(Path(__file__).resolve().parents[1].joinpath("README.md").read_text().split())
    m = re.search(r"at least (\d+) % of the stated prior \(its GNSS Gaussian times its compass von Mises", text)
    assert m and float(m.group(1)) / 100 == unc.OK_MIN_REGION_PRIOR_MASS
    assert re.search(r"second mode counts only farther than `ok_max_accuracy_m`", text)
    assert "its disc widened by `ok_max_accuracy_m` and its yaw range by `ok_max_yaw_accuracy_deg`" in text
