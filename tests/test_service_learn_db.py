"""The served DB follows the learnt model (``semvps serve --learn --learn-db``): a facade is re-clad,
the service sees it in its traffic, writes the updated model, builds the DB's next version beside
the served one and swaps it in while a client keeps localizing.  The truth: a build from scratch
on the written model (bit-identical panoramas), every request answered, the model hash changed."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from test_service_common import FAST, LiveServer, geopose_request

zarr = pytest.importorskip("zarr")

DB_KW = dict(spacing_m=1.0, pano_res_deg=1.0, levels_deg=(2.0, 4.0))  # the tiny preset's spacing
DB_RADIUS_M = 3.5
OFFSETS_M = ((0.0, 0.0), (1.5, 0.0), (-1.5, 0.0), (0.0, 1.5), (0.0, -1.5), (1.1, 1.1))


def _facade_views(scene, city, rng_seed: int = 3):
    """A street position, the wall it faces (the nearest wall hit of a horizontal ray fan, 4 to 14 m
    away), a copy of ``scene`` with that object's faces of the wall's class re-clad as glass, and
    poses around the position looking at it."""
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    cs = scene.class_set
    facade = set(cs.ids_with_role("facade")) - {cs.id("glass")}
    rng = np.random.default_rng(rng_seed)
    with RayCaster(scene) as rc:
        for _ in range(200):
            xy = np.asarray(city.sample_street_position(rng, margin_m=3.0), dtype=float)
            zg, ok = ground_below(rc, xy[None])
            if not ok[0]:
                continue
            p = np.array([xy[0], xy[1], float(zg[0]) + 1.5])
            az = np.radians(np.arange(0, 360, 2.0))
            d = np.column_stack([np.sin(az), np.cos(az), np.zeros_like(az)])
            h = rc.cast(p, d)
            hit = (h.prim >= 0) & (h.t < 14.0) & (h.t > 4.0)
            if hit.sum() < 20:
                continue
            k = int(np.argmin(np.where(hit, h.t, np.inf)))
            f = int(h.prim[k])
            if int(scene.face_class[f]) not in facade:
                continue
            sel = (scene.face_object == scene.face_object[f]) & (scene.face_class == scene.face_class[f])
            yaw = float(np.degrees(az[k]))
            break
        else:
            raise AssertionError("no street position facing a wall found")
    new_cls = cs.id("glass")
    cls = scene.face_class.copy()
    cls[sel] = new_cls
    from semvps.citymodel.scene import Scene

    reclad = Scene(scene.vertices_m, scene.faces, cls, scene.origin_m, scene.crs, cs, scene.face_object, name="reclad")
    poses = [Pose((p[0] + dx, p[1] + dy, p[2]), yaw + 4.0 * (i % 3 - 1), 0.0, 0.0) for i, (dx, dy) in enumerate(OFFSETS_M)]
    return p, reclad, poses, np.flatnonzero(sel)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The street city (seed 2) as an OBJ (what the service serves), a small DB around a street
    position, and labels of a re-clad facade rendered from the changed copy at known poses."""
    from semvps.api import load_scene, scene_geo
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.citymodel.export import save_obj
    from semvps.db import Area, build_database
    from semvps.render import RayCaster

    d = tmp_path_factory.mktemp("learn_db")
    city = synthetic.make_city("street", 2)
    crs = city.model.crs
    save_obj(city.model, d / "city.obj")
    base = load_scene(str(d / "city.obj"), crs)
    centre, reclad, poses, faces = _facade_views(base, city)
    area = Area.disc(centre[:2], DB_RADIUS_M)
    build_database(base, area, out=d / "city.zarr", n_workers=2, **DB_KW)
    k = Intrinsics.from_fov(90.0, 200, 150)
    geo = scene_geo(base)
    queries = []
    with RayCaster(reclad) as rc:
        for pose in poses:
            lab = rc.perspective(pose, k).labels
            lat, lon, _ = geo.latlon_from_local(np.array([pose.position_m[0] + 0.4, pose.position_m[1] - 0.3, 0.0]))
            heading = pose.yaw_deg - geo.grid_convergence_deg(np.array(pose.position_m)) + 1.0
            queries.append(geopose_request(lab, k, (lat, lon), heading, preset="tiny", id=f"reclad-{len(queries)}"))
    return SimpleNamespace(dir=d, crs=crs, model=d / "city.obj", db=d / "city.zarr", area=area, queries=queries, faces=faces)


def _wait(c, path: str, done, timeout_s: float = 180.0) -> dict:
    t0 = time.monotonic()
    while True:
        r = c.get(path)
        assert r.status_code == 200, r.text
        j = r.json()
        if done(j):
            return j
        assert time.monotonic() - t0 < timeout_s, j
        time.sleep(0.1)


def test_learnt_db_version_equals_a_rebuild_and_is_swapped_in_while_serving(world, tmp_path):
    import zarr

    from semvps.api import load_scene
    from semvps.db import PanoramaDB, build_database, db_info, verify_database

    out = tmp_path / "learnt"
    before = db_info(world.db)
    with LiveServer(str(world.model), crs=world.crs, db=str(world.db), learn_out=out, learn_db=True, learn_keep=1,
                    learn_write_interval_s=0.0, **FAST) as s, s.client() as c:
        info0 = c.get("/v1/info").json()
        v0 = info0["scene"]["version"]
        assert v0["version"] == 0 and v0["model_sha256"] == before["scene"]["sha256"]
        assert info0["learning"]["learn_db"] and "GET /v1/model/updates/latest" in info0["learning"]["routes"]
        assert c.get("/v1/model/updates/latest").status_code == 404  # nothing written yet
        for q in world.queries:
            r = c.post("/v1/localize", json=q)
            assert r.status_code == 200, r.text
        ev = _wait(c, "/v1/model/evidence", lambda e: e["views_received"] >= len(world.queries) and e["views_queued"] == 0)
        assert ev["views_used"] >= 3 and ev["faces_changed"] > 0, ev

        # a client hammering /v1/localize through the update and the swap
        stop, codes, stamps = threading.Event(), [], []

        def hammer():
            with s.client() as hc:
                i = 0
                while not stop.is_set():
                    r = hc.post("/v1/localize", json=world.queries[i % len(world.queries)])
                    codes.append(r.status_code)
                    stamps.append(time.monotonic())
                    i += 1

        th = threading.Thread(target=hammer, daemon=True)
        th.start()
        time.sleep(0.3)
        t_post = time.monotonic()
        w = c.post("/v1/model/updates")
        assert w.status_code == 202, w.text  # written; the DB's update queued
        w = w.json()
        assert w["written"] and w["db_update"]["state"] == "queued" and w["db_update"]["model"] == w["model"]
        assert c.post("/v1/model/updates").status_code in (200, 409)  # same changes (200) or the update still runs (409)
        st = _wait(c, "/v1/model/updates/latest", lambda j: j["state"] in ("serving", "failed"))
        t_done = time.monotonic()
        n_at_swap = len(codes)
        while len(codes) < n_at_swap + 3:  # requests answered by the new version
            time.sleep(0.05)
        stop.set()
        th.join(60)
        assert st["state"] == "serving", st
        info1 = c.get("/v1/info").json()
        eng = s.app.state.engine
        served = eng.db
        n = len(served)
        new_levels = {lv: served.read(np.arange(n), lv) for lv in (0, 1, 2)}
        new_name = info1["scene"]["panorama_db"]
        # versions beyond --learn-keep (1) are deleted, but only once no request uses them: a request
        # prepared on version 1 (held, as a worker holds it) while version 2 is swapped in
        from semvps.service import schemas as S

        held = eng.prepare(S.GeoPoseRequest.model_validate(world.queries[0]))
        assert held.served.version == 1
        s.app.state.learner.follower.submit(out / w["model"], [out / w["model"]])  # the same model again: version 2
        st2 = _wait(c, "/v1/model/updates/latest", lambda j: j["state"] in ("serving", "failed"))
        assert st2["state"] == "serving" and st2["positions_rerendered"] == 0, st2  # nothing changed: nothing re-rendered
        assert c.get("/v1/info").json()["scene"]["version"]["version"] == 2
        assert eng.localize(held).status in ("ok", "low_confidence", "failed")  # still answers on version 1
        time.sleep(1.0)  # the janitor ran a few times
        v1_dir = world.db.parent / new_name
        assert v1_dir.is_dir()  # in use: kept
        eng.release(held)
        t0 = time.monotonic()
        while v1_dir.exists():
            assert time.monotonic() - t0 < 10.0, "version 1 was not deleted once unused"
            time.sleep(0.1)
        assert (world.db.parent / st2["db"]).is_dir() and world.db.is_dir()  # the served one and the operator's stay
        assert c.get("/v1/info").json()["learning"]["db_versions"] == [st2["db"]]
    during = sum(t_post <= t <= t_done for t in stamps)
    print(f"learn-db: {st['positions_rerendered']} of {st['positions']} positions re-rendered, update {st['seconds']:.2f} s "
          f"(render {st['seconds_render']:.2f} s, verify {st['seconds_verify']:.2f} s); {len(codes)} requests, {during} during it")
    # every request answered, some of them while the DB was being updated and swapped
    assert codes and all(code == 200 for code in codes), sorted(set(codes))
    assert during >= 2, (len(stamps), t_done - t_post)
    # the answer's model hash changed: the POST's status, /v1/info's served version
    v1 = info1["scene"]["version"]
    assert st["model_sha256"] != st["previous_model_sha256"] == before["scene"]["sha256"]
    assert v1["version"] == 1 and v1["model_sha256"] == st["model_sha256"] and v1["model"] == w["model"]
    assert new_name == st["db"] == "city.learn-0001.zarr" and st2["db"] == "city.learn-0002.zarr"
    assert 0 < st["positions_affected"] <= st["positions_rerendered"] <= st["positions"] == n and st["faces_changed"] > 0
    # the new version beside the served one: complete, verified, the written model's hash; the original untouched
    new_db = world.db.parent / st2["db"]  # version 2: version 1's panoramas (the same model)
    assert verify_database(new_db).ok
    assert db_info(world.db)["build_id"] == before["build_id"] and verify_database(world.db).ok
    assert db_info(new_db)["scene"]["sha256"] == st["model_sha256"]
    # the truth: a build from scratch on the written model, as `semvps build` loads it
    written = load_scene(str(out / w["model"]), world.crs)
    scratch = tmp_path / "scratch.zarr"
    build_database(written, world.area, out=scratch, n_workers=2, **DB_KW)
    g_old = zarr.open_group(store=str(world.db), mode="r")
    old0 = np.asarray(g_old["labels/0"][:])
    with PanoramaDB.open(scratch) as sdb:
        assert np.array_equal(sdb.positions_local, PanoramaDB.open(new_db).positions_local)
        for lv, a in new_levels.items():
            assert np.array_equal(a, sdb.read(np.arange(n), lv)), lv  # bit-identical, every position
    changed = (new_levels[0] != old0).reshape(n, -1).any(1)
    assert changed.sum() == st["positions_affected"]  # exactly the positions whose panoramas see the re-clad facade


def test_learn_db_flags_are_checked(tmp_path, world):
    from typer.testing import CliRunner

    from semvps.cli import app
    from semvps.service.__main__ import main
    from semvps.service.app import create_app

    with pytest.raises(ValueError, match="--learn-db needs --db"):
        create_app(str(world.model), crs=world.crs, learn_out=tmp_path / "o", learn_db=True, **FAST)
    with pytest.raises(ValueError, match="is a URL"):
        create_app(str(world.model), crs=world.crs, db="s3://bucket/city.zarr", learn_out=tmp_path / "o", learn_db=True, **FAST)
    with pytest.raises(ValueError, match="--learn-db needs --learn"):
        create_app(str(world.model), crs=world.crs, db=str(world.db), learn_db=True, **FAST)
    r = CliRunner().invoke(app, ["serve", "--model", str(world.model), "--db", str(world.db), "--learn-db"])
    assert r.exit_code == 2 and "--learn-db needs --learn" in r.output, r.output
    with pytest.raises(SystemExit) as e:
        main(["--model", str(world.model), "--learn", "--learn-out", str(tmp_path / "o"), "--learn-db"])
    assert e.value.code == 2
