"""The canyon grid (issue 20): between close walls the likelihood's peak is narrower than the
1 m grid, so an ``auto`` region whose nodes mostly have a wall within ``Config.canyon_wall_m``
is searched at ``Config.canyon_spacing_m``.  Analytic wall distances in a box room; the rule on
the synthetic alley (a canyon) and street (not one); the paper's fixed presets untouched; with
a panorama DB the finer nodes between the DB's positions are rendered, the DB's are read."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import block_scene, box_scene
from semvps.api import Localizer, get_config
from semvps.citymodel import synthetic
from semvps.evaluate.noise import parse_noise
from semvps.evaluate.run import _draw, eval_prior
from semvps.pipeline import plan as P
from semvps.render import RayCaster
from semvps.search.candidates import wall_distance_m


def test_wall_distance_is_the_nearest_wall_along_horizontal_rays():
    sc = box_scene(half_x=5.0, half_y=4.0, height=6.0)  # walls at x = ±5, y = ±4
    with RayCaster(sc) as rc:
        d = wall_distance_m(rc, np.array([[0.0, 0.0, 1.5], [3.0, 0.0, 1.5], [0.0, -3.5, 1.5], [4.0, 3.0, 1.5]]))
    # 16 rays, one every 22.5°: the axis directions are among them, so the distances are exact
    np.testing.assert_allclose(d, [4.0, 2.0, 0.5, 1.0], atol=1e-4)
    with RayCaster(sc) as rc:  # nothing hit: the cap
        assert wall_distance_m(rc, np.array([[100.0, 100.0, 1.5]]), max_m=7.0)[0] == pytest.approx(7.0)


def _plan_and_candidates(city, scenario, index, cfg):
    with Localizer(city.model) as loc:
        q = _draw(city, scenario, index, 0, loc.caster, None, 250, "model", parse_noise("ideal"))
        prior = eval_prior(loc, q)
        plan = P.make_plan(prior, loc.prior_pose(prior), cfg)
        cands = P.plan_candidates(loc.caster, None, plan)
        return plan, cands, P.canyon_plan(loc.caster, plan, cands, cfg), loc.caster


@pytest.fixture(scope="module")
def alley():
    return synthetic.make_city("alley", 0)


def test_an_alley_region_is_searched_on_the_canyon_grid_and_a_street_is_not(alley):
    cfg = get_config("auto")
    plan, cands, fine, _ = _plan_and_candidates(alley, "alley", 0, cfg)
    assert fine is not None and fine.preset.spacing_m == pytest.approx(0.25)
    assert "canyon grid 0.25 m" in fine.grid_reason and fine.region == plan.region
    # the fine grid holds the coarse one's nodes (the same lattice, 16x denser)
    with Localizer(alley.model) as loc:
        fc = P.plan_candidates(loc.caster, None, fine)
    assert len(fc.positions_m) > 8 * len(cands.positions_m)
    d = np.min(np.hypot(*(fc.positions_m[:, None, :2] - cands.positions_m[None, :50, :2]).transpose(2, 0, 1)), axis=0)
    assert d.max() < 1e-6
    # a fine plan is not refined again; the canyon grid off, or a fixed preset: the grid is the user's
    assert P.canyon_plan(None, fine, fc, cfg) is None
    assert P.canyon_plan(None, plan, cands, cfg.with_(canyon_spacing_m=None)) is None
    assert P.canyon_plan(None, plan, cands, cfg.with_(region="small")) is None
    street = synthetic.make_city("street", 0)
    _, _, fine_street, _ = _plan_and_candidates(street, "street", 3, cfg)
    assert fine_street is None


def test_canyon_config_is_checked():
    from semvps.localize import LocalizeError

    with pytest.raises(LocalizeError, match="canyon_spacing_m"):
        get_config("auto").with_(canyon_spacing_m=2.0)
    with pytest.raises(LocalizeError, match="canyon_share"):
        get_config("auto").with_(canyon_share=0.0)


def test_with_a_db_the_canyon_grid_reads_the_db_nodes_and_renders_the_ones_between(alley, tmp_path):
    from semvps.db import Area, PanoramaDB, build_database
    from semvps.db.coverage import db_lattice_pose

    cfg = get_config("auto")
    with Localizer(alley.model) as loc:
        q = _draw(alley, "alley", 0, 0, loc.caster, None, 250, "model", parse_noise("ideal"))
        prior = eval_prior(loc, q)
        pp = loc.prior_pose(prior)
    centre = np.asarray(q.truth.position_m[:2], float)  # a free place in the alley
    build_database(alley.model, Area.disc(centre, 6.0), out=tmp_path / "a.zarr", spacing_m=1.0, pano_res_deg=1.0, levels_deg=(4.0,))
    db = PanoramaDB.open(tmp_path / "a.zarr")
    plan = P.make_plan(prior, pp, cfg.with_(canyon_spacing_m=None))
    fine = P.Plan(plan.prior_pose, plan.region, plan.preset.with_(spacing_m=0.25), plan.escalate, None, "canyon grid 0.25 m")
    with RayCaster(alley.model) as rc:
        c, cov = P.plan_candidates_with_coverage(rc, db, fine)
        plain = P.plan_candidates(rc, None, P.Plan(db_lattice_pose(db, pp), fine.region, fine.preset, False))
    assert cov["db_positions"] > 0 and cov["rendered_positions"] > 0
    assert cov["db_positions"] + cov["rendered_positions"] == len(c.positions_m) == len(plain.positions_m)


def _box_stages():
    """Exact searches of one box-room query on a 1 m and a 0.5 m grid of the same lattice."""
    from semvps.camera import Intrinsics
    from semvps.frames import Pose
    from semvps.pipeline.prior_density import prior_density
    from semvps.pipeline.search import run_search
    from semvps.search.candidates import SearchPreset, make_candidates

    sc = block_scene()  # a 10 m building east of the camera
    k = Intrinsics.from_fov(90.0, 64, 48)
    truth = Pose((-4.2, 4.3, 1.5), 80.0, 0.0, 0.0)
    prior = Pose((-5.0, 5.0, 1.5), 75.0, 0.0, 0.0)
    rc = RayCaster(sc)
    q = rc.perspective(truth, k).labels
    coarse_p = SearchPreset("t", 2.5, 1.0, 20.0, 5.0)
    stages = [run_search(rc, q, k, make_candidates(rc, prior, p), scorer="exact")
              for p in (coarse_p.with_(spacing_m=0.5), coarse_p)]
    return rc, stages, prior_density(prior, 5.0, 20.0, has_compass=True)


def test_basins_of_both_grids_compete_and_the_posterior_holds_the_other_grids_exact_values():
    from semvps.pipeline.basins import refine_and_pick, with_exact_values

    rc, (fine, coarse), density = _box_stages()
    with rc:
        kw = dict(rule="posterior", n_basins=3, density=density, beta=40.0, refine=False)
        alone = [refine_and_pick(rc, st, **kw) for st in (fine, coarse)]
        both = refine_and_pick(rc, fine, also=(coarse,), **kw)
    # the union's pick is the better of the two searches' picks, and its basins are both lists
    assert both.best.log_posterior == pytest.approx(max(a.best.log_posterior for a in alone))
    assert len(both.basins) == len(alone[0].basins) + len(alone[1].basins)
    # the coarse grid's nodes are fine-grid nodes: their exact values agree there (same renders)
    fr = fine.result
    fr.likelihood = np.asarray(fr.likelihood).copy()
    cf, cc = fr.candidates, coarse.result.candidates
    at = [int(np.argmin(np.hypot(*(cf.positions_m[:, :2] - p[:2]).T))) for p in cc.positions_m]
    truth = np.asarray(coarse.result.likelihood)
    np.testing.assert_allclose(fr.likelihood[at], truth, rtol=1e-9)  # same renders: the same exact values
    fr.likelihood[at] *= 0.5  # as a fast level's estimate would differ
    lik = with_exact_values(fr, (coarse.result,))
    np.testing.assert_allclose(lik[at], truth, rtol=1e-12)  # the exact values replace them
    rest = np.ones(len(cf.positions_m), bool)
    rest[at] = False
    assert np.array_equal(lik[rest], fr.likelihood[rest])  # the other nodes keep theirs


def test_the_two_searches_of_a_canyon_report_one_progress():
    """The canyon search's steps are counted after the 1 m search's: done never runs back and the
    last call is complete."""
    from semvps.api import _after, _counting

    calls: list[tuple[int, int]] = []
    first = {"total": 0}
    one = _counting(lambda d, n: calls.append((d, n)), first)
    for d in range(1, 5):
        one(d, 4)
    two = _after(lambda d, n: calls.append((d, n)), first)
    for d in range(1, 6):
        two(d, 5)
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4), (5, 9), (6, 9), (7, 9), (8, 9), (9, 9)]
    assert _counting(None, first) is None and _after(None, first) is None
