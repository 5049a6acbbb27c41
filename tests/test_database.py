"""Panorama DB: grid planning, build, resume after a kill, Dask, verify, read API, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from semvps.citymodel.export import save_obj
from semvps.citymodel.scene import Scene
from semvps.citymodel.synthetic import make_city
from semvps.classes import SKYLINE, VOID
from semvps.db import (
    Area,
    DatabaseError,
    PanoramaDB,
    build_database,
    candidates_from_db,
    db_info,
    downsample_labels,
    plan_grid,
    verify_database,
)
from semvps.frames import Pose
from semvps.geo import GeoFrame, model_to_lonlat
from semvps.render import RayCaster
from semvps.search.candidates import SearchPreset, make_candidates

# small everywhere: 1° panoramas (180 x 360) render in ~10 ms
RES = 1.0
LEVELS = (2.0, 4.0)
CENTER = (-45.0, -96.0)  # a street of make_city("street", 0), on the 1 m grid


@pytest.fixture(scope="module")
def city():
    return make_city("street", 0)


@pytest.fixture(scope="module")
def caster(city):
    with RayCaster(city.model) as rc:
        yield rc


@pytest.fixture(scope="module")
def small_db(tmp_path_factory, caster):
    """A complete DB with depth over a 2.2 m disc (13-15 positions)."""
    out = tmp_path_factory.mktemp("db") / "small.zarr"
    rep = build_database(caster, Area.disc(CENTER, 2.2), out=out, pano_res_deg=RES, levels_deg=LEVELS, depth=True)
    return out, rep


def _arrays(path: Path) -> dict[str, np.ndarray]:
    import zarr

    g = zarr.open_group(store=str(path), mode="r")
    out = {}
    for k in ("labels/0", "labels/1", "labels/2", "depth/0", "checksums", "positions_local", "positions_model",
              "positions_latlon", "grid_ij"):
        try:
            out[k] = np.asarray(g[k][:])
        except KeyError:
            pass
    return out


def _assert_same_arrays(a: Path, b: Path) -> None:
    x, y = _arrays(a), _arrays(b)
    assert x.keys() == y.keys()
    for k in x:
        assert x[k].shape == y[k].shape, k
        assert np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f"), k


# -- downsampling rule ----------------------------------------------------------------------------


def test_downsample_is_block_mode_ties_low_void_abstains():
    a = np.array([
        [1, 1, 2, 2, VOID, VOID],
        [1, 3, 2, 1, VOID, VOID],
        [0, 0, 4, 4, VOID, 5],
        [5, 5, 4, 4, VOID, VOID],
    ], np.uint8)
    d = downsample_labels(a, 2)
    # blocks: {1,1,1,3} -> 1; {2,2,2,1} -> 2; all void -> void; {0,0,5,5} tie -> 0; {4 x4} -> 4; {void x3, 5} -> 5
    assert d.tolist() == [[1, 2, VOID], [0, 4, 5]]
    assert downsample_labels(a[None], 2).shape == (1, 2, 3)
    with pytest.raises(ValueError, match="factor 4 must divide"):
        downsample_labels(a, 4)


# -- grid ----------------------------------------------------------------------------------------


def test_excluded_nodes_are_the_buildings_and_their_clearance(city, caster):
    b = city.buildings[0]
    lo, hi = b.footprint_m.min(0) - 6.0, b.footprint_m.max(0) + 6.0
    plan = plan_grid(caster, Area.box(lo[0], lo[1], hi[0], hi[1]), spacing_m=1.0, height_m=1.5)
    xy = plan.nodes_ij * 1.0
    inside = city.inside_building(xy)
    dist = city.facade_distance_m(xy)
    kept = plan.keep
    assert inside.sum() > 20 and (~inside).sum() > 20
    # independent truth, away from the 0.5 m clearance band
    far = dist > 0.6
    assert far.sum() > 100
    assert np.array_equal(~kept[far], inside[far])
    # inside is always excluded, and so is the outside within the clearance
    assert not kept[inside].any()
    assert not kept[~inside & (dist < 0.45)].any()
    # the camera stands 1.5 m above the ground plane (z = 0), on the grid
    assert np.allclose(plan.positions_local[:, 2], 1.5, atol=1e-4)
    assert np.array_equal(plan.positions_local[:, :2], plan.grid_ij * 1.0)
    assert sum(plan.excluded.values()) == (~kept).sum()


def _roofless_box_scene() -> Scene:
    """A ground quad and the four outward-facing walls of a 10 x 10 x 8 m building with no roof."""
    verts, faces = [], []

    def quad(a, b, c, d):
        i = len(verts)
        verts.extend([a, b, c, d])
        faces.extend([(i, i + 1, i + 2), (i, i + 2, i + 3)])

    quad((-50, -50, 0), (50, -50, 0), (50, 50, 0), (-50, 50, 0))
    x0, y0, x1, y1, h = 0, 0, 10, 10, 8
    quad((x0, y0, 0), (x1, y0, 0), (x1, y0, h), (x0, y0, h))
    quad((x1, y0, 0), (x1, y1, 0), (x1, y1, h), (x1, y0, h))
    quad((x1, y1, 0), (x0, y1, 0), (x0, y1, h), (x1, y1, h))
    quad((x0, y1, 0), (x0, y0, 0), (x0, y0, h), (x0, y1, h))
    cls = np.array([5, 5] + [1] * 8, np.uint8)
    return Scene(np.array(verts, float), np.array(faces), cls, name="roofless")


def test_open_building_excluded_by_back_faces():
    with RayCaster(_roofless_box_scene()) as rc:
        area = Area.box(-4, -4, 14, 14)
        plan = plan_grid(rc, area, spacing_m=1.0)
        naive = plan_grid(rc, area, spacing_m=1.0, backface_test=False)
    xy = plan.nodes_ij.astype(float)
    inside = (xy > 0.6).all(1) & (xy < 9.4).all(1)
    outside = ((xy < -0.6) | (xy > 10.6)).any(1)
    assert not plan.keep[inside].any() and plan.keep[outside].all()
    assert plan.excluded["enclosed"] == inside.sum()
    assert naive.keep[inside].all()  # free space alone sees the open sky above


# -- build and read ------------------------------------------------------------------------------


def test_db_panoramas_equal_direct_renders(small_db, caster):
    out, rep = small_db
    assert rep.status == "complete" and rep.n_rendered == rep.n_positions >= 10
    assert rep.bytes_on_disk > 0 and rep.bytes_per_position == pytest.approx(rep.bytes_on_disk / rep.n_positions)
    db = PanoramaDB.open(out)
    assert len(db) == rep.n_positions
    assert db.level_shape(0) == (180, 360) and db.level_shape(1) == (90, 180) and db.level_shape(2) == (45, 90)
    pos = db.positions_local
    assert (np.hypot(pos[:, 0] - CENTER[0], pos[:, 1] - CENTER[1]) <= 2.2 + 1e-9).all()
    full = db.read(np.arange(len(db)), 0)
    for i, p in enumerate(pos):
        r = caster.panorama(p, 180, with_range=True)
        assert np.array_equal(full[i], r.labels), i
        assert np.array_equal(db.read_depth([i])[0], r.range_m.astype(np.float16).astype(np.float32)), i
    assert np.isinf(db.read_depth([0])[0]).any()  # sky
    for lvl, f in ((1, 2), (2, 4)):
        coarse = db.read(np.arange(len(db)), lvl)
        assert coarse.shape == (len(db), 180 // f, 360 // f)
        assert np.array_equal(coarse, downsample_labels(full, f))
    # the PanoramaProvider protocol returns the stored arrays, in the order asked
    order = [3, 0, 3]
    assert np.array_equal(db.panoramas(pos[order], 180), full[order])
    assert np.array_equal(db.panoramas(pos[order] + 4e-4, 90), db.read(order, 1))
    assert db.panoramas(np.zeros((0, 3)), 45).shape == (0, 45, 90)
    # metadata
    assert db.class_set.name == "materials" and db.crs == "EPSG:2326"
    assert np.allclose(db.origin_m, caster.scene.origin_m)
    lon, lat = model_to_lonlat(db.positions_model[:, 0], db.positions_model[:, 1], db.crs)
    assert np.allclose(db.positions_latlon[:, 0], lat) and np.allclose(db.positions_latlon[:, 1], lon)
    assert verify_database(out).ok


def test_read_api_queries_and_errors(small_db):
    out, _ = small_db
    db = PanoramaDB.open(out, cache_bytes=1 << 20)
    pos = db.positions_local
    idx = db.within(CENTER, 1.0)
    want = np.flatnonzero(np.hypot(pos[:, 0] - CENTER[0], pos[:, 1] - CENTER[1]) <= 1.0 + 1e-9)
    assert np.array_equal(idx, want) and len(idx) == 5
    a = db.read(idx, 0)
    assert np.array_equal(db.read(idx, 0), a)  # second time from the cache
    with pytest.raises(DatabaseError, match=r"no level of 100 px.*180 px \(1°, level 0\), 90 px.*45 px"):
        db.panoramas(pos[:1], 100)
    with pytest.raises(DatabaseError, match=r"position \(-45\.000, -96\.000, 9\.000\).*not in the DB.*nearest stored position"):
        db.panoramas(np.array([[-45.0, -96.0, 9.0]]), 180)
    with pytest.raises(DatabaseError, match="level 7 not in the DB"):
        db.read([0], 7)
    with pytest.raises(DatabaseError, match="out of range"):
        db.read([len(db)], 0)
    info = db_info(out)
    assert info["n_positions"] == len(db) and info["n_units_complete"] == info["n_units"]
    assert [lv["shape"] for lv in info["levels"]] == [[len(db), 180, 360], [len(db), 90, 180], [len(db), 45, 90]]
    json.dumps(info)


def test_candidates_from_db_match_make_candidates(small_db, caster):
    out, _ = small_db
    db = PanoramaDB.open(out)
    prior = Pose((CENTER[0], CENTER[1], 1.5), 10.0, 0.0, 0.0)
    preset = SearchPreset("t", radius_m=1.5, spacing_m=1.0, yaw_range_deg=4.0, yaw_step_deg=2.0)
    c = candidates_from_db(db, prior, preset)
    ref = make_candidates(caster, prior, preset)

    def key(ij, p):
        return sorted(zip(map(tuple, ij.tolist()), map(tuple, np.round(p, 6).tolist())))

    assert key(c.grid_ij, c.positions_m) == key(ref.grid_ij, ref.positions_m)
    assert np.array_equal(c.yaw_deg, ref.yaw_deg) and c.n_dropped == ref.n_dropped
    with pytest.raises(DatabaseError, match="not a whole multiple"):
        candidates_from_db(db, prior, preset.with_(spacing_m=1.5))
    with pytest.raises(DatabaseError, match="2.0 m above ground but the DB .* 1.5 m"):
        candidates_from_db(db, prior, preset.with_(height_above_ground_m=2.0))


def test_check_scene_names_the_mismatch(small_db, city):
    db = PanoramaDB.open(small_db[0])
    db.check_scene(city.model, strict=True)
    m = city.model
    moved = Scene(m.vertices_m, m.faces, m.face_class, origin_m=m.origin_m + [100, 0, 0], crs=m.crs, name="moved")
    with pytest.raises(DatabaseError, match=r"origin: DB \[836000.0, 818500.0, 0.0\], scene \[836100.0"):
        db.check_scene(moved)
    other = Scene(m.vertices_m, m.faces, np.minimum(m.face_class, 1), origin_m=m.origin_m, crs="EPSG:32650",
                  class_set=SKYLINE, name="other")
    with pytest.raises(DatabaseError, match="class set: DB 'materials'.*CRS: DB 'EPSG:2326', scene 'EPSG:32650'"):
        db.check_scene(other)
    with pytest.raises(DatabaseError, match="model content"):
        db.check_scene(Scene(m.vertices_m + 0.01, m.faces, m.face_class, m.origin_m, m.crs), strict=True)


# -- build lifecycle -----------------------------------------------------------------------------


def test_noop_overwrite_and_parameter_mismatch(tmp_path, caster):
    out = tmp_path / "db.zarr"
    area = Area.disc(CENTER, 1.0)
    kw = dict(out=out, pano_res_deg=2.0, levels_deg=(4.0,))
    r1 = build_database(caster, area, **kw)
    seen = []
    r2 = build_database(caster, area, progress=lambda d, t: seen.append((d, t)), **kw)
    assert r2.noop and r2.n_rendered == 0 and seen == [(r1.n_positions, r1.n_positions)]
    with pytest.raises(DatabaseError, match=r"different settings.*spacing_m: 1.0 in the DB, 0.5 now.*overwrite"):
        build_database(caster, area, spacing_m=0.5, **kw)
    city2 = make_city("street", 1)
    with pytest.raises(DatabaseError, match="model: scene content sha256"):
        build_database(city2.model, area, **kw)
    r3 = build_database(caster, area, spacing_m=0.5, overwrite=True, **kw)
    assert not r3.noop and r3.n_positions > r1.n_positions
    assert PanoramaDB.open(out).spacing_m == 0.5
    assert not any(p.name.startswith(".db.zarr.discard") for p in tmp_path.iterdir())


def test_bad_input_gives_clear_errors(tmp_path, caster, city):
    kw = dict(pano_res_deg=2.0, levels_deg=())
    with pytest.raises(DatabaseError, match="outside the model"):
        build_database(caster, Area.disc((5000.0, 5000.0), 10.0), out=tmp_path / "a.zarr", **kw)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(DatabaseError, match="spacing_m must be > 0"):
            build_database(caster, Area.disc(CENTER, 2.0), out=tmp_path / "b.zarr", spacing_m=bad, **kw)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(DatabaseError, match="cannot write the DB at"):
        build_database(caster, Area.disc(CENTER, 2.0), out=blocker / "db.zarr", **kw)
    with pytest.raises(DatabaseError, match="is not a folder"):
        build_database(caster, Area.disc(CENTER, 2.0), out=blocker, **kw)
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        with pytest.raises(DatabaseError, match="cannot write the DB at"):
            build_database(caster, Area.disc(CENTER, 2.0), out=ro / "db.zarr", **kw)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(DatabaseError, match="not a semvps panorama DB: refusing"):
        build_database(caster, Area.disc(CENTER, 2.0), out=other, overwrite=True, **kw)
    assert (other / "notes.txt").exists()
    with pytest.raises(DatabaseError, match="180° must be a whole number"):
        build_database(caster, Area.disc(CENTER, 2.0), out=tmp_path / "c.zarr", pano_res_deg=0.7)
    with pytest.raises(DatabaseError, match="not a whole multiple"):
        build_database(caster, Area.disc(CENTER, 2.0), out=tmp_path / "c.zarr", pano_res_deg=1.0, levels_deg=(1.5,))
    with pytest.raises(DatabaseError, match="no grid node"):
        build_database(caster, Area.disc((CENTER[0] + 0.5, CENTER[1] + 0.5), 0.2), out=tmp_path / "d.zarr", **kw)
    with pytest.raises(DatabaseError, match="inside buildings"):
        build_database(caster, _inside_a_building(city), out=tmp_path / "e.zarr", **kw)
    with pytest.raises(DatabaseError, match="not found"):
        PanoramaDB.open(tmp_path / "nope.zarr")


def _inside_a_building(city) -> Area:
    fp = next(b.footprint_m for b in city.buildings if len(b.footprint_m) == 4)  # a rectangle
    cx, cy = (fp.min(0) + fp.max(0)) / 2
    return Area.box(cx - 1.5, cy - 1.5, cx + 1.5, cy + 1.5)


def test_geojson_polygon_area(tmp_path, city, caster):
    frame = GeoFrame(city.model.crs, tuple(city.model.origin_m))
    # vertices at half metres: no grid node lies on an edge
    ring_local = np.array([[-47.5, -98.5], [-41.5, -98.5], [-41.5, -93.5], [-47.5, -93.5], [-47.5, -98.5]])
    hole_local = np.array([[-45.5, -96.5], [-44.5, -96.5], [-44.5, -95.5], [-45.5, -95.5]])

    def lonlat(r):
        lon, lat = model_to_lonlat(r[:, 0] + frame.origin_m[0], r[:, 1] + frame.origin_m[1], frame.crs)
        return np.column_stack([lon, lat]).tolist()

    gj = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},
          "geometry": {"type": "Polygon", "coordinates": [lonlat(ring_local), lonlat(hole_local)]}}]}
    f = tmp_path / "area.geojson"
    f.write_text(json.dumps(gj))
    area = Area.coerce(f, frame)
    plan = plan_grid(caster, area)
    ij = plan.nodes_ij
    assert ij[:, 0].min() == -47 and ij[:, 0].max() == -42 and ij[:, 1].min() == -98 and ij[:, 1].max() == -94
    assert (-45, -96) not in set(map(tuple, ij.tolist()))  # in the hole
    assert len(ij) == 6 * 5 - 1
    local = Area.polygon(ring_local)
    assert local.contains(np.array([[-44.0, -96.0]])).all() and not local.contains(np.array([[-40.0, -96.0]])).any()
    with pytest.raises(DatabaseError, match="needs a scene with a CRS"):
        Area.from_geojson(gj, None)
    with pytest.raises(DatabaseError, match="unsupported GeoJSON type"):
        Area.from_geojson({"type": "Circle"}, frame)


# -- resume, Dask, verify ------------------------------------------------------------------------

_KILL_SCRIPT = """
import sys, time
from semvps.citymodel.synthetic import make_city
from semvps.db import Area, build_database
c = make_city("street", 0)
build_database(c.model, Area.disc(({cx}, {cy}), {r}), out=sys.argv[1], pano_res_deg={res}, levels_deg={levels},
               depth=True, chunk_positions=2, progress=lambda d, t: time.sleep(0.15))
"""


def _n_files(d: Path) -> int:
    return sum(len(f) for _, _, f in os.walk(d)) if d.exists() else 0


def test_resume_after_sigkill_matches_uninterrupted(tmp_path, caster):
    r = 3.2
    killed = tmp_path / "killed.zarr"
    script = _KILL_SCRIPT.format(cx=CENTER[0], cy=CENTER[1], r=r, res=RES, levels=LEVELS)
    import semvps

    src = str(Path(semvps.__file__).resolve().parents[1])  # importable even without an installed package
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH")) if p))
    proc = subprocess.Popen([sys.executable, "-c", script, str(killed)], env=env)
    try:
        deadline = time.monotonic() + 60
        while _n_files(killed / "checksums" / "c") < 3:
            assert proc.poll() is None, "the build finished (or failed) before it could be killed"
            assert time.monotonic() < deadline, "the build made no progress"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    info = db_info(killed)
    assert info["status"] == "building" and 3 <= info["n_units_complete"] < info["n_units"]
    v = verify_database(killed)
    assert not v.ok and len(v.problems) == 2, v.problems  # unfinished chunks are not also reported as missing files
    assert "status is 'building'" in v.problems[0] and "chunks not completed" in v.problems[1]
    with pytest.raises(DatabaseError, match="not complete"):
        PanoramaDB.open(killed)
    rep = build_database(caster, Area.disc(CENTER, r), out=killed, pano_res_deg=RES, levels_deg=LEVELS, depth=True, chunk_positions=2)
    assert rep.resumed and 0 < rep.n_rendered < rep.n_positions and rep.n_already_done >= 6
    ref = tmp_path / "ref.zarr"
    build_database(caster, Area.disc(CENTER, r), out=ref, pano_res_deg=RES, levels_deg=LEVELS, depth=True, chunk_positions=2)
    _assert_same_arrays(killed, ref)
    assert verify_database(killed).ok
    assert not [f for _, _, fs in os.walk(killed) for f in fs if f.endswith(".partial")]


def test_dask_local_cluster_equals_local_build(tmp_path, caster, city):
    pytest.importorskip("dask.distributed")
    area = Area.disc(CENTER, 1.5)
    kw = dict(pano_res_deg=2.0, levels_deg=(4.0,), depth=True)
    build_database(caster, area, out=tmp_path / "local.zarr", **kw)
    seen = []
    rep = build_database(city.model, area, out=tmp_path / "dask.zarr", scheduler="local", n_workers=2,
                         progress=lambda d, t: seen.append(d), **kw)
    assert rep.scheduler.startswith("dask LocalCluster") and seen[-1] == rep.n_positions
    _assert_same_arrays(tmp_path / "local.zarr", tmp_path / "dask.zarr")
    assert verify_database(tmp_path / "dask.zarr").ok


def test_verify_catches_deleted_chunk_corruption_and_changed_model(tmp_path, city):
    obj = save_obj(city.model, tmp_path / "model.obj")
    files = [obj, obj.with_suffix(".mtl")]
    out = tmp_path / "db.zarr"
    build_database(city.model, Area.disc(CENTER, 1.5), out=out, pano_res_deg=2.0, levels_deg=(4.0,), model_files=files)
    assert verify_database(out).ok and verify_database(out, model_files=files).ok
    meta = db_info(out)
    assert [m["name"] for m in meta["model_files"]] == ["model.obj", "model.mtl"]
    # a deleted chunk file
    chunk = out / "labels" / "1" / "c" / "2" / "0" / "0"
    assert chunk.is_file()
    chunk.unlink()
    v = verify_database(out)
    assert not v.ok and any("labels/1" in p and "missing" in p and "positions 2-2" in p for p in v.problems), v.problems
    # corrupt bytes in another
    f = out / "labels" / "0" / "c" / "3" / "0" / "0"
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    f.write_bytes(bytes(raw))
    v = verify_database(out)
    assert any(p.startswith("labels/0") and "position" in p for p in v.problems), v.problems
    # a damaged checksum chunk
    f = out / "checksums" / "c" / "4" / "0"
    f.write_bytes(b"garbage")
    v = verify_database(out)
    assert any("checksums: 1 chunk(s) unreadable" in p for p in v.problems), v.problems
    # a changed model file
    with open(obj, "a") as fh:
        fh.write("# edited\n")
    v = verify_database(out, model_files=files)
    assert any("model.obj changed since the build" in p for p in v.problems), v.problems
    assert not any("model.mtl" in p for p in v.problems)
    assert any("model.obj changed" in p for p in verify_database(out).problems)  # the recorded paths
    # a rebuild without overwrite notices the model file changed
    with pytest.raises(DatabaseError, match="model file model.obj: sha256"):
        build_database(city.model, Area.disc(CENTER, 1.5), out=out, pano_res_deg=2.0, levels_deg=(4.0,), model_files=files)


def test_killed_while_initialising_starts_over(tmp_path, caster):
    import zarr

    out = tmp_path / "db.zarr"
    kw = dict(out=out, pano_res_deg=2.0, levels_deg=(4.0,))
    ref = build_database(caster, Area.disc(CENTER, 1.0), **kw)
    g = zarr.open_group(store=str(out), mode="r+")
    meta = dict(g.attrs["semvps"])
    g.attrs.put({"semvps": {k: meta[k] for k in ("format", "format_version", "build_id", "fingerprint")} | {"status": "initializing"}})
    assert db_info(out)["status"] == "initializing" and not verify_database(out).ok
    rep = build_database(caster, Area.disc(CENTER, 1.0), **kw)
    assert not rep.resumed and rep.n_rendered == ref.n_positions
    assert verify_database(out).ok


def test_searches_read_the_db_as_their_panorama_provider(small_db, caster):
    """exact_search from the DB scores exactly as from ray casting; fast_search runs on the DB's levels."""
    from semvps.camera import Intrinsics
    from semvps.search.exact import exact_search
    from semvps.search.fast import fast_search

    db = PanoramaDB.open(small_db[0])
    prior = Pose((CENTER[0], CENTER[1], 1.5), 30.0, 0.0, 0.0)
    preset = SearchPreset("t", radius_m=1.0, spacing_m=1.0, yaw_range_deg=4.0, yaw_step_deg=2.0)
    cands = candidates_from_db(db, prior, preset)
    k = Intrinsics.from_fov(90.0, 64, 48)
    query = caster.perspective(Pose((CENTER[0] + 1.0, CENTER[1], 1.5), 32.0, 0.0, 0.0), k).labels
    n = db.class_set.n
    a = exact_search(caster, query, k, cands, n_classes=n, pano_res_deg=RES, panoramas=db)
    b = exact_search(caster, query, k, cands, n_classes=n, pano_res_deg=RES)
    assert np.array_equal(a.scores, b.scores)
    f = fast_search(query, k, cands, db, n_classes=n, pano_res_deg=RES, pitch_deg=0.0, roll_deg=0.0, top_k=4)
    # the query is rendered at a candidate (1 m east of the prior, 32° against the prior's 30°): both searches
    # must return exactly it, not the prior (1 m / 2° off) nor another of the 5 positions x 5 yaws
    truth = np.array([CENTER[0] + 1.0, CENTER[1]])
    for r in (a, f):
        assert np.allclose(r.best_pose.position_m[:2], truth, atol=1e-6), r.best_pose
        assert abs(r.best_pose.yaw_deg - 32.0) < 1e-6, r.best_pose
