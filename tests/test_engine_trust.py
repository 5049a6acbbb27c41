"""What the engine says about inputs the match cannot judge (issue 24's engine items): a region
partly outside the panorama DB, a prior far from every building, a guessed camera, and the
count of candidates actually scored.  On the shipped Rotterdam LoD2 subset, in seconds."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from conftest import data_path

import semvps
from semvps.camera import Intrinsics
from semvps.frames import Pose
from semvps.search.candidates import PRESETS

ROTTERDAM = data_path("citymodels", "rotterdam_subset.city.json")
STREET_E, STREET_N = 90962.0, 435648.0  # a free street position of the subset (`semvps inspect --streets`)
K = Intrinsics.from_fov(90.0, 160, 120)


@pytest.fixture(scope="module")
def scene():
    return semvps.load_scene(str(ROTTERDAM), "EPSG:7415", class_set="coarse")


@pytest.fixture(scope="module")
def loc(scene):
    with semvps.Localizer(scene) as loc:
        yield loc


def _truth(scene) -> Pose:
    o = np.asarray(scene.origin_m, float)
    return Pose((STREET_E - o[0], STREET_N - o[1], 1.5), 30.0, 0.0, 0.0)


def _region(radius_m: float = 3.0):
    return semvps.Config(name="t", region=PRESETS["tiny"].with_(radius_m=radius_m, yaw_range_deg=4.0), escalate=False)


def _prior(scene, xy_local, yaw=30.0):
    o = np.asarray(scene.origin_m, float)
    return semvps.Prior(position_model=(float(xy_local[0] + o[0]), float(xy_local[1] + o[1])), yaw_deg=yaw)


def test_a_region_reaching_beyond_the_db_is_rendered_there(tmp_path, scene, loc):
    from semvps.db import Area, build_database

    t = _truth(scene)
    x, y = t.position_m[:2]
    # a 3 m box of DB positions around the truth +2 m east; the region (3 m) reaches 2 m beyond it
    build_database(scene, Area.box(x + 0.5, y - 1.5, x + 3.5, y + 1.5), out=tmp_path / "d.zarr", spacing_m=1.0,
                   pano_res_deg=1.0, levels_deg=())
    query = loc.caster.perspective(t, K).labels
    with semvps.Localizer(scene, db=tmp_path / "d.zarr") as with_db:
        res = with_db.localize((query, K), _prior(scene, (x + 1.0, y)), _region())
    cov = res.to_json()["search"]["db_coverage"]
    assert cov["db_positions"] > 0 and cov["rendered_positions"] > 0, cov
    # the truth (a rendered node, outside the DB's box) is found: without the rendered part the
    # nearest DB position is 1 m away
    assert np.hypot(*(np.asarray(res.pose.position_m[:2]) - [x, y])) < 0.3


def test_a_prior_far_from_every_building_fails_with_the_reason(scene, loc):
    lo, hi = scene.bounds_m()
    xy = (lo[0] + 20.0, lo[1] + 20.0)  # on the ground added around the model, ~1 km from its buildings
    q = np.zeros(K.size, np.uint8)
    q[: K.height // 2] = scene.class_set.id("sky")
    q[K.height // 2:] = scene.class_set.id("ground")
    res = loc.localize((q, K), _prior(scene, xy), _region(2.0))
    assert res.status == "failed"
    assert "the prior is farther than 50 m from every building" in res.reason
    assert res.to_json()["status"] == "failed"


def test_a_guessed_camera_is_at_best_low_confidence(tmp_path, scene, loc):
    t = _truth(scene)
    labels = loc.caster.perspective(t, Intrinsics.from_fov(120.0, 160, 120)).labels
    png = tmp_path / "q.png"
    Image.fromarray(labels).save(png)
    guessed = semvps.load_query(png, palette="ids", class_set="coarse")  # no camera, no EXIF: 120° assumed
    given = semvps.load_query(png, palette="ids", class_set="coarse", camera="fov_deg=120")
    prior = _prior(scene, t.position_m[:2])
    a = loc.localize(given, prior, _region(2.0))
    b = loc.localize(guessed, prior, _region(2.0))
    assert a.status == "ok", a.reason  # the same image with its camera stated is trusted
    assert b.status == "low_confidence" and "camera guessed" in b.reason
    assert any(w.startswith("camera guessed") for w in b.warnings)
    assert b.pose == a.pose  # the guess changes the trust, not the answer


def test_candidates_scored_counts_what_was_scored(scene, loc):
    t = _truth(scene)
    q = loc.caster.perspective(t, K).labels
    fast = loc.localize((q, K), _prior(scene, t.position_m[:2]), _region(3.0))
    exact = loc.localize((q, K), _prior(scene, t.position_m[:2]), _region(3.0).with_(scorer="exact"))
    doc = fast.to_json()
    levels = doc["search"]["levels"]
    assert doc["candidates_scored"] == sum(lv["candidates_scored"] for lv in levels if "candidates_scored" in lv) + \
        fast.search.stats["exact"]
    assert 0 < doc["candidates_scored"] <= 3 * doc["candidates_evaluated"]
    assert exact.to_json()["candidates_scored"] == exact.candidates_evaluated


def test_the_service_flags_a_request_without_camera_intrinsics():
    """The same label image without camera parameters: the 120° guess is said, and not ``ok``."""
    from test_service_common import SCENE, geopose_request, query_case

    from semvps.service import schemas as S
    from semvps.service.engine import Engine

    labels, k, _, latlon, heading = query_case()
    eng = Engine(SCENE, warm_up=False)
    eng.start()
    try:
        with_cam = S.GeoPoseRequest.model_validate(geopose_request(labels, k, latlon, heading))
        body = geopose_request(labels, k, latlon, heading)
        del body["sensorReadings"]["cameraReadings"][0]["params"]
        without = S.GeoPoseRequest.model_validate(body)
        pa, pb = eng.prepare(with_cam), eng.prepare(without)
        try:
            assert not pa.camera_guessed and pb.camera_guessed
            ra, rb = eng.localize(pa), eng.localize(pb)
        finally:
            eng.release(pa)
            eng.release(pb)
        assert ra.status == "ok", ra.reason  # the 120° camera the query was rendered with, stated: trusted
        assert rb.status == "low_confidence" and "camera guessed" in rb.reason
    finally:
        eng.close()
