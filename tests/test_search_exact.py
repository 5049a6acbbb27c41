import numpy as np
import pytest

from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.frames import Pose
from semvps.api import Config, Localizer
from semvps.localize import LocalizeError
from semvps.render import RayCaster
from semvps.search.candidates import SearchPreset, make_candidates


def localize(rc, query, k, prior, preset, *, scorer="fast", refine=True):
    """One search of exactly ``preset`` around ``prior`` through the public engine (no escalation)."""
    loc = Localizer(rc.scene, caster=rc)  # not closed: the caster is the fixture's
    cfg = Config(name="t", region=preset, scorer=scorer, refine=refine, escalate=False)
    return loc.localize((query, k), prior, cfg, search_region=(prior, preset))


@pytest.fixture(scope="module")
def street():
    city = synthetic.make_city("street", 2)
    with RayCaster(city.model) as rc:
        yield city, rc


@pytest.mark.parametrize("scorer", ["exact", "fast"])
def test_query_from_model_at_grid_pose_is_found_exactly(street, scorer):
    """A query rendered from the model itself at a candidate pose: the exact search returns that pose."""
    city, rc = street
    rng = np.random.default_rng(5)
    k = Intrinsics.from_fov(120, 1000, 750)
    preset = SearchPreset("t", radius_m=3.0, spacing_m=1.0, yaw_range_deg=6.0, yaw_step_deg=2.0)
    for _ in range(2):
        xy = city.sample_street_position(rng, margin_m=4.0)
        prior = Pose((float(xy[0]), float(xy[1]), 1.5), float(rng.uniform(-180, 180)), 0.0, 0.0)
        cands = make_candidates(rc, prior, preset)
        # the truth is a grid candidate: position index 3, yaw offset +4°
        truth = cands.pose(3, 5)
        work = k.scaled(0.25)
        query = rc.perspective(truth, k).labels
        res = localize(rc, query, k, prior, preset, scorer=scorer, refine=False)
        assert res.pose.position_m == pytest.approx(truth.position_m)
        assert res.pose.yaw_deg == pytest.approx(truth.yaw_deg)
        # the query is rendered at 1000x750 and matched at 250x188 (nearest downsampling), so not exactly 1
        assert res.scores["dice"] > 0.95 and res.status != "failed"
        assert res.candidates_evaluated == cands.n_candidates
        assert work.width == res.working_size_px[0]


def test_localize_rejects_bad_input(street):
    city, rc = street
    k = Intrinsics.from_fov(120, 200, 150)
    prior = Pose((0.0, 0.0, 1.5))
    preset = SearchPreset("t", 2.0, 1.0, 2.0, 2.0)
    with pytest.raises(LocalizeError, match="query is 100x150 px but the camera is 200x150"):
        localize(rc, np.ones((150, 100), np.uint8), k, prior, preset)
    with pytest.raises(ValueError, match=r"\[7\] not in class set"):
        localize(rc, np.full((150, 200), 7, np.uint8), k, prior, preset)
    with pytest.raises(LocalizeError, match="outside the scene"):
        localize(rc, np.ones((150, 200), np.uint8), k, Pose((1e5, 0.0, 1.5)), preset)


def test_refinement_moves_an_off_grid_truth_closer(street):
    city, rc = street
    rng = np.random.default_rng(8)
    k = Intrinsics.from_fov(120, 1000, 750)
    preset = SearchPreset("t", radius_m=3.0, spacing_m=1.0, yaw_range_deg=6.0, yaw_step_deg=2.0)
    xy = city.sample_street_position(rng, margin_m=4.0)
    prior = Pose((float(xy[0]), float(xy[1]), 1.5), 20.0)
    truth = Pose((float(xy[0]) + 0.45, float(xy[1]) - 0.4, 1.5), 21.0)
    query = rc.perspective(truth, k).labels
    grid = localize(rc, query, k, prior, preset, refine=False)
    fine = localize(rc, query, k, prior, preset, refine=True)
    from semvps.localize import horizontal_error_m, yaw_error_deg

    assert horizontal_error_m(fine.pose, truth) < horizontal_error_m(grid.pose, truth)
    assert yaw_error_deg(fine.pose, truth) <= yaw_error_deg(grid.pose, truth) + 1e-9
    assert fine.scores["likelihood"] >= grid.scores["likelihood"]
