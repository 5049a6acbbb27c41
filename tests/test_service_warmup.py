"""Start-up warm-up with a panorama DB: one self-localization, then the DB cache filled with
the levels that search read, nearest the DB's centre first, never past the cache's size."""

from __future__ import annotations

import numpy as np
import pytest

from test_service_common import FAST, SCENE, LiveServer, city, geopose_request, query_case

zarr = pytest.importorskip("zarr")


@pytest.fixture(scope="module")
def small_db(tmp_path_factory):
    from semvps.db import Area, build_database

    _, _, truth, *_ = query_case()
    out = tmp_path_factory.mktemp("warm") / "city.zarr"
    build_database(city().model, Area.disc(truth.position_m[:2], 6.0), out=out, spacing_m=1.0, pano_res_deg=1.0, levels_deg=(2.0, 4.0),
                   n_workers=1)
    return out


def test_prefetch_fills_nearest_first_and_never_evicts(small_db):
    from semvps.db import PanoramaDB

    with PanoramaDB.open(small_db) as db:
        assert db.cached_levels() == []
        per_pano = int(np.prod(db.level_shape(1)))
        cap = 9 * db.chunk_positions * per_pano  # room for 9 chunks of level 1
        c = db.positions_local[:, :2].mean(axis=0)
        got = db.prefetch(c, [1], max_bytes=cap)
        assert 0 < got <= cap and db.cached_levels() == [1]
        cached = {k[1] for k in db._cache}
        d = np.hypot(*(db.positions_local[:, :2] - c).T)
        chunk_d = {}
        for i, ch in enumerate((np.arange(db.n_positions) // db.chunk_positions).tolist()):
            chunk_d[ch] = min(chunk_d.get(ch, np.inf), d[i])
        ranked = sorted(chunk_d, key=lambda c: (chunk_d[c], c))
        assert cached == set(ranked[:len(cached)])  # the nearest chunks, none evicted
        assert len(cached) == min(9, len(ranked))
        with pytest.raises(Exception, match="level"):
            db.prefetch(c, [7])


@pytest.mark.parametrize("preset", [
    "small",
    "tiny",  # the warm-up prior's yaw was 8° off, outside tiny's ±4°: the answer landed 1.8 m off
])
def test_server_warms_up_with_its_db(small_db, preset):
    """The warm-up localizes a query rendered at a DB position (yaw 0) from a prior 1.41 m and 2° off.  The truth
    is a DB position and so a candidate: the answer is the truth (0.0 m measured), and 0.5 m fails both the prior
    (1.41 m) and the nearest other candidate (1 m away on the DB's 1 m grid)."""
    with LiveServer(SCENE, db=str(small_db), **(FAST | {"default_preset": preset})) as s, s.client() as c:
        w = c.get("/v1/info").json()["scene"]["warm_up"]
        assert w["levels"] and w["cache_bytes"] > 0, w
        assert w["self_localization_error_m"] < 0.5, w
        r = c.post("/v1/localize", json=geopose_request())
        assert r.status_code == 200, r.text
    if preset != "small":
        return
    with LiveServer(SCENE, db=str(small_db), warm_up=False, **FAST) as s, s.client() as c:
        assert c.get("/v1/info").json()["scene"]["warm_up"] == {}
