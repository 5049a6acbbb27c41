"""A city as tiles: ``build_tiled`` / ``semvps build --tile-m`` writes one DB per tile and a
catalog; the tiles' positions are the untiled build's (exact floats), a search near a tile
border reads both tiles and gives the untiled DB's pose bit for bit, the reader opens only
the tiles a query touches and keeps at most N open, an interrupted build resumes to the fresh
one, ``db info`` lists the tiles and a service started on the catalog answers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import moto_s3_bucket
from semvps.citymodel.synthetic import make_city
from semvps.db import Area, DatabaseError, PanoramaDB, TiledPanoramaDB, build_database, build_tiled, open_db, verify_tiled
from semvps.db.catalog import CATALOG_KEY, read_catalog
from semvps.render import RayCaster

KW = dict(pano_res_deg=1.0, levels_deg=(2.0, 4.0))
TILE_M = 4.0
AREA = Area.box(-48.0, -98.0, -40.0, -91.0)  # a street of make_city("street", 0): 9 x 8 grid nodes, 9 tiles of 4 m
BORDER_PRIOR_XY = (-44.6, -94.5)  # 0.4 m east of the border x = -44 between tiles x-12 and x-11, mid-tile in y


@pytest.fixture(scope="module")
def city():
    return make_city("street", 0)


@pytest.fixture(scope="module")
def caster(city):
    with RayCaster(city.model) as rc:
        yield rc


@pytest.fixture(scope="module")
def built(tmp_path_factory, caster):
    d = tmp_path_factory.mktemp("tiles")
    untiled = build_database(caster, AREA, out=d / "city.zarr", **KW)
    tiled = build_tiled(caster, AREA, out=d / "city-tiles", tile_m=TILE_M, **KW)
    return d / "city.zarr", d / "city-tiles", untiled, tiled


def _by_position(db, idx=None) -> dict:
    """{position tuple: level-1 panorama bytes} of a DB (``idx``: those positions only)."""
    idx = np.arange(len(db)) if idx is None else np.asarray(idx)
    pos = np.asarray(db.positions_local[idx])
    pan = db.read(idx, 1)
    return {tuple(p): pan[k].tobytes() for k, p in enumerate(pos.tolist())}


def _tile_arrays(path: Path) -> dict:
    import zarr

    g = zarr.open_group(store=str(path), mode="r")
    return {k: np.asarray(g[k][:]) for k in ("labels/0", "labels/1", "labels/2", "positions_local", "grid_ij", "checksums")}


def test_tiled_positions_are_the_untiled_positions(built):
    u_path, t_path, u_rep, t_rep = built
    u, t = PanoramaDB.open(u_path), TiledPanoramaDB.open(t_path)
    assert t_rep.n_tiles == 9 and t_rep.n_positions == u_rep.n_positions == len(t) > 50
    assert t_rep.n_grid_nodes == u_rep.n_grid_nodes and t_rep.excluded == u_rep.excluded
    pu = [tuple(p) for p in u.positions_local.tolist()]
    pt = [tuple(p) for p in np.asarray(t.positions_local).tolist()]
    assert len(set(pt)) == len(pt) and set(pt) == set(pu)  # every position once, the very same floats
    assert _by_position(t) == _by_position(u)  # and the same panoramas
    cat = read_catalog(t_path)
    for e in cat.tiles:  # each tile an ordinary DB whose positions lie in its half-open square
        tile = PanoramaDB.open(t_path / e.path)
        x0, y0, x1, y1 = e.extent_m
        p = tile.positions_local
        assert e.complete and tile.n_positions == e.n_positions and tile.meta["build_id"] == e.build_id
        assert np.all((p[:, 0] >= x0) & (p[:, 0] < x1) & (p[:, 1] >= y0) & (p[:, 1] < y1)), e.id
        assert (x1 - x0, y1 - y0) == (TILE_M, TILE_M) and x0 % TILE_M == 0 and y0 % TILE_M == 0
    rep = verify_tiled(t_path)
    assert rep.ok and rep.n_positions_checked == u_rep.n_positions, rep.problems


def _expected_tiles(db: TiledPanoramaDB, xy, radius_m: float) -> set[str]:
    """Independently: the tiles of the catalog holding a grid node within the radius (nodes enumerated)."""
    s = db.spacing_m
    k = int(round(TILE_M / s))
    n = int(np.ceil(radius_m / s)) + 2
    ci, cj = int(round(xy[0] / s)), int(round(xy[1] / s))
    have = {t.id for t in db.tiles}
    out = set()
    for i in range(ci - n, ci + n + 1):
        for j in range(cj - n, cj + n + 1):
            if np.hypot(i * s - xy[0], j * s - xy[1]) <= radius_m + 1e-6:
                tid = f"x{i // k}_y{j // k}"
                if tid in have:
                    out.add(tid)
    return out


def test_border_search_reads_both_tiles_and_gives_the_untiled_pose(built, caster):
    import semvps
    from semvps.camera import Intrinsics
    from semvps.frames import Pose
    from semvps.search.candidates import ground_below

    u_path, t_path, *_ = built
    cfg = semvps.CONFIGS["tiny"].with_(pano_res_deg=1.0)
    tiled = TiledPanoramaDB.open(t_path)
    la = semvps.Localizer(caster.scene, db=PanoramaDB.open(u_path), caster=caster)
    lb = semvps.Localizer(caster.scene, db=tiled, caster=caster)
    k = Intrinsics.from_fov(120.0, 200, 150)
    zg, _ = ground_below(caster, np.array([[-44.2, -94.3]]))
    truth = Pose((-44.2, -94.3, float(zg[0]) + 1.5), 70.0, 0.0, 0.0)
    labels = caster.perspective(truth, k).labels
    prior = Pose((BORDER_PRIOR_XY[0], BORDER_PRIOR_XY[1], float(zg[0]) + 1.5), 72.0, 0.0, 0.0)
    assert tiled.tiles_opened == []  # opening the catalog and checking the scene read no tile
    ra, rb = la.localize((labels, k), prior, cfg), lb.localize((labels, k), prior, cfg)
    assert ra.pose.position_m == rb.pose.position_m and ra.pose.yaw_deg == rb.pose.yaw_deg
    assert (ra.pose.pitch_deg, ra.pose.roll_deg, ra.status) == (rb.pose.pitch_deg, rb.pose.roll_deg, rb.status)
    assert ra.scores == rb.scores and ra.candidates_evaluated == rb.candidates_evaluated
    assert rb.db_coverage["rendered_positions"] == 0  # all read from the tiles
    want = _expected_tiles(tiled, BORDER_PRIOR_XY, 2.0)  # tiny: a 2 m disc
    assert want == {"x-12_y-24", "x-11_y-24"}  # both sides of the border x = -44
    assert set(tiled.tiles_opened) == want and len(tiled.tiles_opened) == len(want)  # those, each once, none other
    assert np.hypot(*(np.asarray(rb.pose.position_m[:2]) - truth.position_m[:2])) < 1.0


def test_open_tiles_stay_bounded_while_queries_walk_the_city(built):
    u_path, t_path, *_ = built
    u = PanoramaDB.open(u_path)
    t = TiledPanoramaDB.open(t_path, max_open_tiles=2)
    for x in np.arange(-48.0, -39.0, 1.5):
        for y in np.arange(-98.0, -90.0, 1.5):
            c = (x + 0.3, y - 0.2)
            it, iu = t.within(c, 1.6), u.within(c, 1.6)
            assert len(t.open_tiles) <= 2
            assert set(t.tile_ids_touching(c, 1.6)) == _expected_tiles(t, c, 1.6)
            assert _by_position(t, it) == _by_position(u, iu)  # the same positions and panoramas
            assert np.array_equal(np.asarray(t.positions_local[it]), u.positions_local[iu])  # in the same (raster) order
    assert set(t.tiles_opened) == {e.id for e in t.tiles} and len(t.tiles_opened) > 9  # all visited, some reopened
    # one query over every tile at once: still at most 2 open
    big = t.within((-44.0, -94.5), 10.0)
    assert len(big) == len(u) and len(t.open_tiles) <= 2
    st = t.cache_stats()
    assert st["tiles"]["open"] <= 2 and st["tiles"]["n_tiles"] == 9 and st["memory"]["misses"] > 0
    assert st["store"]["objects_read"] > 0
    with pytest.raises(DatabaseError, match="not in the DB"):
        t.index_of([[-20.0, -94.0, 1.5]])  # no tile there


def test_an_interrupted_tiled_build_resumes_to_the_fresh_one(built, caster, tmp_path):
    import zarr

    _, fresh, _, fresh_rep = built
    cut = tmp_path / "cut"
    shutil.copytree(fresh, cut)
    cat = read_catalog(fresh)
    a, b = cat.tiles[0], cat.tiles[4]
    (cut / CATALOG_KEY).unlink()  # killed before the catalog
    shutil.rmtree(cut / b.path)  # ... before tile b
    g = zarr.open_group(store=str(cut / a.path), mode="r+")  # ... and inside tile a: not complete, its last chunk unwritten
    meta = dict(g.attrs["semvps"], status="building")
    g.attrs.put({"semvps": meta})
    last = a.n_positions - 1
    (cut / a.path / "checksums" / "c" / str(last) / "0").unlink()
    with pytest.raises(DatabaseError, match="has no catalog.json"):
        TiledPanoramaDB.open(cut)
    rep = build_tiled(caster, AREA, out=cut, tile_m=TILE_M, **KW)
    assert rep.resumed and not rep.noop and rep.n_rendered == 1 + b.n_positions and rep.n_tiles_rendered == 2
    again = read_catalog(cut)
    assert [(e.id, e.extent_m, e.n_positions, e.model_sha256, e.complete) for e in again.tiles] == \
           [(e.id, e.extent_m, e.n_positions, e.model_sha256, e.complete) for e in cat.tiles]
    for e in cat.tiles:
        x, y = _tile_arrays(fresh / e.path), _tile_arrays(cut / e.path)
        for key in x:
            assert np.array_equal(x[key], y[key]), (e.id, key)
    assert verify_tiled(cut).ok
    # complete: running it again is a no-op that leaves the catalog as it is; other settings are refused
    before = (cut / CATALOG_KEY).read_bytes()
    assert build_tiled(caster, AREA, out=cut, tile_m=TILE_M, **KW).noop and (cut / CATALOG_KEY).read_bytes() == before
    with pytest.raises(DatabaseError, match="tile_m: 4.0 in the DB, 8.0 now"):
        build_tiled(caster, AREA, out=cut, tile_m=8.0, **KW)
    with pytest.raises(DatabaseError, match="whole multiple of the grid spacing"):
        build_tiled(caster, AREA, out=tmp_path / "x", tile_m=2.5, **KW)


def test_cli_build_info_and_verify_a_tiled_db(built, tmp_path):
    from semvps.cli import app

    _, t_path, *_ = built
    runner = CliRunner()
    r = runner.invoke(app, ["db", "info", str(t_path)])
    assert r.exit_code == 0, r.output
    cat = read_catalog(t_path)
    for e in cat.tiles:
        assert e.id in r.output
    assert "9 of 4 m" in r.output and "complete" in r.output
    r = runner.invoke(app, ["db", "info", str(t_path), "--json"])
    info = json.loads(r.output)
    assert [t["id"] for t in info["tiles"]] == [e.id for e in cat.tiles] and info["n_positions"] == cat.n_positions
    assert all(t["complete"] and len(t["extent_m"]) == 4 for t in info["tiles"])
    r = runner.invoke(app, ["db", "verify", str(t_path)])
    assert r.exit_code == 0 and "OK" in r.output, r.output
    # a damaged tile: verify names it
    bad = tmp_path / "bad"
    shutil.copytree(t_path, bad)
    e = cat.tiles[2]
    (bad / e.path / "labels" / "1" / "c" / "0" / "0" / "0").unlink()
    r = runner.invoke(app, ["db", "verify", str(bad)])
    assert r.exit_code == 1 and f"tile {e.id}" in r.output, r.output
    # `semvps build --tile-m` on a small box of the model CRS (origin 836000, 818500)
    out = tmp_path / "cli-tiles"
    r = runner.invoke(app, ["build", "synthetic:street", "--out", str(out), "--bbox", "835954,818402,835957,818405",
                            "--tile-m", "4", "--pano-res-deg", "1", "--levels-deg", "2,4", "--class-set", "materials"])
    assert r.exit_code == 0, r.output
    assert "4 tiles of 4 m" in " ".join(r.output.split()) and (out / CATALOG_KEY).is_file()
    db = open_db(out)
    assert isinstance(db, TiledPanoramaDB) and len(db) == read_catalog(out).n_positions == 16
    assert isinstance(open_db(built[0]), PanoramaDB)


def test_a_service_on_the_catalog_answers(built, caster):
    pytest.importorskip("fastapi")
    pytest.importorskip("httpx")
    import semvps
    from semvps.api import scene_geo
    from semvps.camera import Intrinsics
    from semvps.frames import Pose
    from semvps.search.candidates import ground_below

    from test_service_common import FAST, LiveServer, geopose_request

    u_path, t_path, *_ = built
    geo = scene_geo(caster.scene)
    zg, _ = ground_below(caster, np.array([[-44.3, -94.2]]))
    truth = Pose((-44.3, -94.2, float(zg[0]) + 1.5), 60.0, 0.0, 0.0)
    k = Intrinsics.from_fov(120.0, 200, 150)
    labels = caster.perspective(truth, k).labels
    conv = geo.grid_convergence_deg(np.array([BORDER_PRIOR_XY[0], BORDER_PRIOR_XY[1], 0.0]))
    lat, lon, _ = geo.latlon_from_local(np.array([BORDER_PRIOR_XY[0], BORDER_PRIOR_XY[1], 0.0]))
    body = geopose_request(labels, k, (lat, lon), 61.0 - conv)
    with LiveServer("synthetic:street:0", db=str(t_path), **FAST) as srv, srv.client() as c:
        r = c.post("/v1/localize", json=body)
        info = c.get("/v1/info").json()["scene"]
    assert r.status_code == 200, r.text
    got = r.json()["semvps"]
    tiles = info["db_cache"]["tiles"]
    assert tiles["n_tiles"] == 9 and 1 <= tiles["open"] <= tiles["max_open"]
    assert "skipped" not in info["warm_up"], info["warm_up"]
    # the untiled DB's answer to the same request, prior built as the service builds it
    p = geo.local_from_latlon(lat, lon, None)
    yaw = 61.0 - conv + geo.grid_convergence_deg(p)
    prior = semvps.Prior(latlon=(lat, lon), yaw_deg=float((yaw + 180) % 360 - 180), accuracy_m=1.5)
    cfg = semvps.CONFIGS["tiny"].with_(working_width_px=250, pano_res_deg=FAST["pano_res_deg"])
    with semvps.Localizer(caster.scene, db=PanoramaDB.open(u_path), caster=caster) as loc:
        ref = loc.localize((labels, k), prior, cfg)
    np.testing.assert_allclose(got["pose"]["position_model"], ref.position_model_m, atol=1e-9)
    assert got["pose"]["yaw_deg"] == pytest.approx(ref.pose.yaw_deg, abs=1e-9) and got["status"] == ref.status
    assert np.hypot(*(np.asarray(got["pose"]["position_local"][:2]) - truth.position_m[:2])) < 1.0


@pytest.fixture
def s3_bucket():
    """A moto S3 server on 127.0.0.1 and a bucket of this test's own."""
    yield from moto_s3_bucket("tiles")


def test_a_tiled_db_on_s3_reads_as_on_disk(s3_bucket, caster, tmp_path):
    area = Area.box(-46.0, -96.0, -43.0, -94.0)  # 4 x 3 nodes over the border x = -44: 2 tiles
    url = f"{s3_bucket}/city-tiles"
    local = build_tiled(caster, area, out=tmp_path / "t", tile_m=TILE_M, **KW)
    remote = build_tiled(caster, area, out=url, tile_m=TILE_M, **KW)
    assert remote.n_tiles == local.n_tiles == 2 and remote.n_positions == local.n_positions
    a, b = open_db(tmp_path / "t"), open_db(url)
    assert isinstance(b, TiledPanoramaDB) and str(b.location) == url
    ia, ib = a.within(BORDER_PRIOR_XY, 2.0), b.within(BORDER_PRIOR_XY, 2.0)
    assert set(b.tiles_opened) == {"x-12_y-24", "x-11_y-24"}
    assert np.array_equal(np.asarray(a.positions_local[ia]), np.asarray(b.positions_local[ib]))
    assert np.array_equal(a.read(ia, 0), b.read(ib, 0)) and b.cache_stats()["store"]["objects_read"] > 0
    assert verify_tiled(url).ok
    assert build_tiled(caster, area, out=url, tile_m=TILE_M, **KW).noop
