"""The online stages of semvps.pipeline: the prior's density (analytic), the basins and the
posterior pick (a search result made by hand with a known answer), and the defaults the
README states."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

import semvps
from semvps.frames import Pose
from semvps.pipeline.basins import find_basins, pick, Basin
from semvps.pipeline.prior_density import PriorDensity, prior_density
from semvps.search.candidates import CandidateSet
from semvps.search.exact import SearchResult
from semvps.uncertainty import R68_PER_SIGMA

README = Path(__file__).resolve().parents[1] / "README.md"


def _integrate_plane(d: PriorDensity, half_m: float, step_m: float) -> float:
    g = np.arange(-half_m, half_m + step_m / 2, step_m)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    lp = d.log_position(np.column_stack([xx.ravel(), yy.ravel()]))
    return float(np.exp(lp).sum() * step_m * step_m)


def test_gnss_density_is_a_normalised_heavy_tailed_gaussian_with_the_stated_68_radius():
    a = 12.0  # stated 68 % radius
    d = prior_density(Pose((0.0, 0.0, 1.5), 0.0), a, None, has_compass=False, floor=0.1)
    assert d.sigma_m == pytest.approx(a / R68_PER_SIGMA)
    # a density: integrates to 1 over the plane (the broad part reaches 3 sigma x 6)
    assert _integrate_plane(d, 6 * 3 * d.sigma_m, 0.5) == pytest.approx(1.0, abs=2e-3)
    # the narrow part alone holds 68 % within the stated radius: mass inside A is 0.9*0.68 + 0.1*(1-exp(-A²/(2 (3s)²)))
    s = d.sigma_m
    want = 0.9 * 0.68 + 0.1 * (1 - math.exp(-a * a / (2 * (3 * s) ** 2)))
    g = np.arange(-a, a + 0.05, 0.1)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    inside = xx**2 + yy**2 <= a * a
    pts = np.column_stack([xx[inside], yy[inside]])
    assert float(np.exp(d.log_position(pts)).sum() * 0.01) == pytest.approx(want, abs=5e-3)
    # heavy tail: 5 sigma out, the floor dominates (a pure Gaussian would be ~e^-12.5 of the peak)
    lp = d.log_position(np.array([[0.0, 0.0], [5 * s, 0.0]]))
    assert lp[0] - lp[1] < 6.0
    # no stated accuracy: flat
    flat = prior_density(Pose((0.0, 0.0, 1.5), 0.0), None, None, has_compass=False)
    assert np.all(flat.log_position(np.random.default_rng(0).normal(0, 100, (50, 2))) == 0.0)


def test_compass_density_is_a_normalised_von_mises_with_a_uniform_floor():
    d = prior_density(Pose((0.0, 0.0, 1.5), 40.0), 5.0, 20.0, has_compass=True, floor=0.1)
    y = np.arange(-180.0, 180.0, 0.05)
    dens = np.exp(d.log_yaw(y))
    assert float(dens.sum() * math.radians(0.05)) == pytest.approx(1.0, abs=1e-4)
    assert int(np.argmax(dens)) == int(np.argmin(np.abs(y - 40.0)))
    # opposite the compass: the floor, 0.1 / 2 pi, not ~0
    assert float(np.exp(d.log_yaw(np.array([-140.0]))[0])) == pytest.approx(0.1 / (2 * math.pi), rel=1e-3)
    # symmetric about the prior yaw, wrapping across ±180
    assert d.log_yaw(np.array([170.0]))[0] == pytest.approx(d.log_yaw(np.array([-90.0]))[0])
    # no compass, or no stated accuracy: flat
    assert np.all(prior_density(Pose((0, 0, 1.5), 40.0), 5.0, 20.0, has_compass=False).log_yaw(y) == 0.0)
    assert np.all(prior_density(Pose((0, 0, 1.5), 40.0), 5.0, None, has_compass=True).log_yaw(y) == 0.0)


def _two_place_search(l_far: float, l_near: float) -> SearchResult:
    """A 1-D street of 61 positions (x = -30..30 m, 1 m), 3 yaws; the likelihood peaks at x = +25
    (``l_far``) and at x = +3 (``l_near``), 0.05 elsewhere; the prior is at x = 0."""
    x = np.arange(-30, 31, dtype=float)
    pos = np.column_stack([x, np.zeros_like(x), np.full_like(x, 1.5)])
    ij = np.column_stack([x.astype(int), np.zeros(len(x), int)])
    c = CandidateSet(positions_m=pos, grid_ij=ij, yaw_deg=np.array([-1.0, 0.0, 1.0]), pitch_deg=np.array([0.0]),
                     roll_deg=np.array([0.0]), spacing_m=1.0, n_dropped=0)
    lik = np.full((len(x), 3), 0.05)
    lik[55, 1] = l_far
    lik[33, 1] = l_near
    scores = np.repeat(lik[..., None], 3, axis=2)
    b = np.unravel_index(int(np.argmax(lik)), lik.shape)
    return SearchResult(c, scores, lik, int(b[0]), int(b[1]))


def test_posterior_pick_prefers_the_basin_the_prior_supports_and_the_paper_pick_does_not():
    res = _two_place_search(0.90, 0.85)
    dens = prior_density(Pose((0.0, 0.0, 1.5), 0.0), 8.0, 10.0, has_compass=True)
    starts = find_basins(res, 4, density=dens, beta=16.0)
    assert (33, 1) == starts[0]  # near the prior first
    # the far look-alike (16 ln(0.90/0.85) = 0.91 better in likelihood, ~6 worse in prior) is the
    # search's own answer, the likelihood's argmax: always refined too, and last
    assert starts[-1] == (55, 1) and len(starts) == 2
    near_only = _two_place_search(0.90, 0.85)
    near_only.likelihood[55, 1], near_only.likelihood[54, 1] = 0.89, 0.90  # another far mode is the argmax
    near_only.best_position_index = 54
    st = find_basins(near_only, 4, density=dens, beta=16.0)
    assert st[0] == (33, 1) and (55, 1) not in st  # a far mode out of reach of the posterior is not refined
    paper = find_basins(res, 1, density=None)
    assert paper == [(55, 1)]  # the likelihood's argmax


def test_a_clearly_better_match_beats_a_nearer_one():
    """The prior must not override a clear match close by: 0.95 at 3 m against 0.70 at the prior."""
    x_near, x_far = 0.0, 3.0
    dens = prior_density(Pose((0.0, 0.0, 1.5), 0.0), 8.0, None, has_compass=False)

    def basin(x, lik):
        p = Pose((x, 0.0, 1.5), 0.0)
        beta = semvps.DEFAULT_CONFIG.pick_temperature
        return Basin(p, p, np.zeros(3), lik, beta * math.log(lik) + dens.log_pose(p.position_m, 0.0), True)

    b_far, b_near = basin(x_far, 0.95), basin(x_near, 0.70)
    assert pick([b_near, b_far], "posterior").best is b_far
    assert pick([b_near, b_far], "likelihood").best is b_far
    # ... while 0.88 vs 0.85 at 25 m from the prior loses to the prior
    b_look = basin(25.0, 0.88)
    b_true = basin(2.0, 0.85)
    assert pick([b_look, b_true], "posterior").best is b_true
    assert pick([b_look, b_true], "likelihood").best is b_look


def test_configs_and_the_readme_agree_on_the_pick_and_the_ok_rule():
    cfg = semvps.DEFAULT_CONFIG
    assert cfg.pick == "posterior" and semvps.CONFIGS["paper-likelihood"].pick == "likelihood"
    assert semvps.CONFIGS["paper-likelihood"].basins == 1
    text = README.read_text()
    sec = re.search(r"^## How the answer is picked, and when it is `ok`\n(.*?)(?=^## )", text, re.S | re.M).group(1)
    assert f"`Config.pick_temperature` = {cfg.pick_temperature:g}" in sec
    assert f"`Config.basins` = {cfg.basins}" in sec
    from semvps.pipeline import basins as B

    beta = f"{cfg.pick_temperature:g}"
    assert f"non-maximum suppression: {B.BASIN_SEPARATION_M:g} m" in sec and f"{beta} x ln {B.MAX_POLISH_GAIN:g} of the best" in sec
    assert f"{beta} x ln {B.MAX_REFINE_GAIN:g}" in sec and f"{beta} x ln {B.FINE_GRID_MAX_GAIN:g}" in sec
    assert f"`Config.canyon_share` = {cfg.canyon_share * 100:g} %" in sec
    assert f"`Config.canyon_wall_m`\n  = {cfg.canyon_wall_m:g} m" in sec or f"`Config.canyon_wall_m` = {cfg.canyon_wall_m:g} m" in sec
    assert f"`Config.canyon_spacing_m` = {cfg.canyon_spacing_m:g} m" in sec
    assert f"{cfg.prior_floor * 100:g} % share" in sec
    assert f"`Config.ok_max_accuracy_m` = **{cfg.ok_max_accuracy_m:g} m**" in sec
    from semvps import uncertainty as unc

    assert f"more than {unc.MULTIMODAL_SHARE * 100:g} % of the mass" in sec and f"{unc.MODE_SEPARATION_STEPS} grid steps" in sec
    assert f"at most {unc.DISAGREEMENT_THRESHOLD * 100:g} % of the pixels" in sec
    assert unc.OK_MAX_ACCURACY_M == cfg.ok_max_accuracy_m
    assert f"at temperature {unc.DEFAULT_TEMPERATURE:g}" in sec
    with pytest.raises(semvps.LocalizeError, match="pick must be one of"):
        semvps.Config(pick="argmax")


def test_densities_are_centred_on_the_prior_with_the_stated_widths():
    """Off the origin (a prior at E 10, N -20): the peak is at the prior, one sigma costs 1/2 nat in
    position (the narrow part) and, for a 5° compass, 1/2 nat one sigma off in yaw (von Mises with
    kappa = 1 / sigma², ~Gaussian at this width); the joint is the sum; the floor is the one asked for."""
    d = prior_density(Pose((10.0, -20.0, 1.5), 40.0), 6.0, 5.0, has_compass=True, floor=0.01)
    assert d.floor == 0.01 and d.xy_m == (10.0, -20.0) and d.yaw_deg == 40.0
    s = d.sigma_m
    pts = np.array([[10.0, -20.0], [10.0 + s, -20.0], [10.0, -20.0 - s], [-10.0, 20.0]])
    lp = d.log_position(pts)
    assert int(np.argmax(lp)) == 0 and lp[1] == pytest.approx(lp[2])
    assert lp[0] - lp[1] == pytest.approx(0.5, abs=0.02)  # the 1 % floor, 3x wider, barely counts here
    ly = d.log_yaw(np.array([40.0, 45.0, 35.0]))
    assert ly[0] - ly[1] == pytest.approx(0.5, abs=0.01) and ly[1] == pytest.approx(ly[2])
    assert d.log_pose((10.0 + s, -20.0, 1.5), 45.0) == pytest.approx(lp[1] + ly[1])
    assert d.to_json() == {"sigma_m": s, "yaw_sigma_deg": 5.0, "floor": 0.01, "broad": 3.0}
    assert prior_density(Pose((1.0, 2.0, 0.0), 0.0), 6.0, 5.0, has_compass=True).floor == 0.1  # the default floor
