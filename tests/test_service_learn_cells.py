"""The service learns a partial facade change on cells (``semvps serve --learn --learn-cell-edge-m``):
a one-mesh model (a small street city made like a plain OBJ with materials: one object per material,
facades as the city's large quads) whose "reality" re-clads a 4 m x 3 m shop front of one ground
floor in glass; views rendered from the reality at known poses are localized by the service.  The truth:
the reality's own rendering (the written label texture covers the patch, the rest of that facade
keeps its class), ``update_model(cell_edge_m=)`` on the same views at the service's poses (the same
CHANGES.json changes), and with ``--learn-db`` a DB build from scratch on the written model."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest

from test_service_common import FAST, LiveServer, geopose_request

EDGE_M = 1.5
CITY_M = 110.0  # the street city's side: ~4000 faces, ~450 000 wall cells
PATCH_HALF_M, PATCH_Z_M = 2.0, (0.5, 3.5)  # the re-clad shop front: 4 m along the ground floor, 3 m high
W_PX, H_PX = 320, 240
OFFSETS_M = ((0.0, 0.0), (1.5, 0.0), (-1.5, 0.0), (0.0, 1.5), (0.0, -1.5), (1.1, 1.1))
HELD_OUT_M = ((0.7, -0.8), (-1.0, 0.9), (2.5, 2.0))  # the truth's own views (not sent)
DB_KW = dict(spacing_m=1.0, pano_res_deg=1.0, levels_deg=(2.0, 4.0))
DB_RADIUS_M = 3.5


def _wall_in_view(scene, city, rng):
    """(street position 1.5 m above the ground, the ground-floor face at the patch's centre, a point of
    the facade 6-12 m away seen nearly head-on, the ground's height, the facade's horizontal direction
    and normal towards the street) where the patch's rectangle is all ground floor."""
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    ground_floor = scene.class_set.id("others")  # the synthetic city's ground floors (shop fronts)
    with RayCaster(scene) as rc:
        for _ in range(400):
            xy = np.asarray(city.sample_street_position(rng, margin_m=3.0), dtype=float)
            zg, ok = ground_below(rc, xy[None])
            if not ok[0]:
                continue
            p = np.array([xy[0], xy[1], float(zg[0]) + 1.5])
            az = np.radians(np.arange(0, 360, 3.0))
            d = np.column_stack([np.sin(az), np.cos(az), np.zeros_like(az)])
            h = rc.cast(p, d)
            good = (h.prim >= 0) & (h.t > 6.0) & (h.t < 12.0)
            for k in np.flatnonzero(good)[np.argsort(h.t[good])]:
                f = int(h.prim[k])
                tri = scene.triangles_m()[f]
                n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
                n /= np.linalg.norm(n)
                if abs(n[2]) > 0.05 or abs(float(n @ d[k])) < 0.8:  # a wall seen nearly head-on
                    continue
                n = n if float(n @ d[k]) < 0 else -n  # towards the street
                x0, u = p + h.t[k] * d[k], np.array([-n[1], n[0], 0.0])
                # the patch's rectangle all of the face's class on its plane (a facade's bands are other faces)
                g = np.linspace(-1.0, 1.0, 9)
                pts = np.array([x0 + a * PATCH_HALF_M * u for a in g])[:, None, :] + 0.0
                pts = np.concatenate([pts + np.array([0.0, 0.0, z - x0[2]]) for z in
                                      float(zg[0]) + np.linspace(*PATCH_Z_M, 9)], axis=1).reshape(-1, 3)
                hh = rc.cast(pts + 0.3 * n, np.tile(-n, (len(pts), 1)))
                if (hh.prim < 0).any() or np.abs(hh.t - 0.3).max() > 0.02:
                    continue
                f = int(hh.prim[len(pts) // 2])  # the face at the patch's centre
                if int(scene.face_class[f]) != ground_floor or (scene.face_class[hh.prim] != ground_floor).any():
                    continue
                yield p, f, x0, float(zg[0]), u, n


def _looking_at(p, target, offsets):
    from semvps.frames import Pose

    poses = []
    for i, (dx, dy) in enumerate(offsets):
        q = np.array([p[0] + dx, p[1] + dy, p[2]])
        v = target - q
        yaw = float(np.degrees(np.arctan2(v[0], v[1])))
        pitch = float(np.degrees(np.arctan2(v[2], np.hypot(v[0], v[1]))))
        poses.append(Pose(tuple(q), yaw + 3.0 * (i % 3 - 1), pitch, 0.0))
    return poses


def _reality(scene, city):
    """(position, poses, reality, the patch's fine cells and area, the facade's fine cells, the facade's
    model faces): the first wall whose coplanar same-class faces hold the whole patch."""
    from semvps.citymodel.scene import Scene
    from semvps.update.split import split_faces

    cs = scene.class_set
    tri = scene.triangles_m()
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    for p, f, x0, zg, u, n in _wall_in_view(scene, city, np.random.default_rng(4)):
        plane = (np.abs(nrm @ n) > 0.9999) & (np.abs((tri[:, 0] - x0) @ n) < 0.02) & (scene.face_class == scene.face_class[f])
        fine, fpar = split_faces(scene, 0.3, plane)
        c = fine.triangles_m().mean(1)
        on = plane[fpar]
        s = (c - x0) @ u
        patch = on & (np.abs(s) <= PATCH_HALF_M) & (c[:, 2] >= zg + PATCH_Z_M[0]) & (c[:, 2] <= zg + PATCH_Z_M[1])
        area = float(fine.face_areas_m2()[patch].sum())
        if area < 0.97 * 2 * PATCH_HALF_M * (PATCH_Z_M[1] - PATCH_Z_M[0]):
            continue  # the wall ends inside the patch
        cls = fine.face_class.copy()
        cls[patch] = cs.id("glass")
        reality = Scene(fine.vertices_m, fine.faces, cls, fine.origin_m, fine.crs, cs, fine.face_object, name="reality")
        target = np.array([x0[0], x0[1], zg + 0.5 * sum(PATCH_Z_M)])
        return SimpleNamespace(position=p, poses=_looking_at(p, target, OFFSETS_M), held_out=_looking_at(p, target, HELD_OUT_M),
                               reality=reality, patch=patch, patch_area_m2=area, facade=on, x0=x0, u=u, zg=zg)
    raise AssertionError("no facade holding the patch found")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from semvps.api import load_scene, scene_geo
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.citymodel.export import save_obj
    from semvps.citymodel.scene import Scene
    from semvps.render import RayCaster

    d = tmp_path_factory.mktemp("learn_cells")
    city = synthetic.make_city("street", 2, size_m=CITY_M)
    m0 = city.model
    one = Scene(m0.vertices_m, m0.faces, m0.face_class, m0.origin_m, m0.crs, m0.class_set,
                np.where(synthetic.is_building_id(m0.face_object), m0.face_class.astype(np.int32), -1), name="one-mesh")
    save_obj(one, d / "city.obj")
    base = load_scene(str(d / "city.obj"), m0.crs)
    w = _reality(base, city)
    k = Intrinsics.from_fov(90.0, W_PX, H_PX)
    geo = scene_geo(base)
    with RayCaster(w.reality) as rc:
        labels = [rc.perspective(p, k).labels for p in w.poses]
    bodies = []
    for i, (p, lab) in enumerate(zip(w.poses, labels)):  # GNSS ~0.5 m off, heading 1° off (true north), the IMU's tilt
        lat, lon, _ = geo.latlon_from_local(np.array([p.position_m[0] + 0.4, p.position_m[1] - 0.3, 0.0]))
        heading = p.yaw_deg - geo.grid_convergence_deg(np.array(p.position_m)) + 1.0
        b = geopose_request(lab, k, (lat, lon), heading, preset="tiny", id=f"cell-{i}")
        b["sensorReadings"]["orientationReadings"][0].update(pitch=p.pitch_deg, roll=p.roll_deg)
        bodies.append(b)
    from semvps.db import Area, build_database

    area = Area.disc(w.position[:2], DB_RADIUS_M)
    build_database(base, area, out=d / "city.zarr", n_workers=2, **DB_KW)
    return SimpleNamespace(dir=d, crs=m0.crs, obj=d / "city.obj", db=d / "city.zarr", area=area, base=base, k=k, labels=labels,
                           bodies=bodies, **vars(w))


def _wait(c, path: str, done, timeout_s: float = 120.0) -> dict:
    t0 = time.monotonic()
    while True:
        r = c.get(path)
        assert r.status_code == 200, r.text
        j = r.json()
        if done(j):
            return j
        assert time.monotonic() - t0 < timeout_s, j
        time.sleep(0.1)


def _facade_pixels(world, scene, poses):
    """(written class, reality class, signed distance to the patch's rectangle on the wall: < 0 inside)
    of the facade's pixels seen from ``poses``."""
    from semvps.render import RayCaster

    k = world.k
    out = []
    with RayCaster(world.reality) as real, RayCaster(scene) as rc:
        for p in poses:
            o = np.asarray(p.position_m, float)
            dirs = (k.rays_in_camera() @ p.world_from_camera.T).reshape(-1, 3)
            h = real.cast(o, dirs)
            on = (h.prim >= 0) & world.facade[np.maximum(h.prim, 0)]
            x = o + h.t[on, None] * dirs[on]
            s = np.abs((x - world.x0) @ world.u) - PATCH_HALF_M
            z0, z1 = world.zg + np.array(PATCH_Z_M)
            dz = np.maximum(z0 - x[:, 2], x[:, 2] - z1)
            outside = np.hypot(np.maximum(s, 0), np.maximum(dz, 0))
            inside = np.maximum(s, dz)  # <= 0 inside: minus the depth
            out.append((rc.labels_from_hits(rc.cast(o, dirs[on])), real.labels_from_hits(h)[on],
                        np.where(outside > 0, outside, inside)))
    return [np.concatenate(a) for a in zip(*out)]


def test_learns_a_partial_reclad_on_cells_as_update_model_does_and_the_db_follows(world, tmp_path):
    import semvps
    from semvps.frames import Pose
    from semvps.update import Frame, update_model
    from semvps.update.run import LocalizedFrame
    from semvps.update.textures import class_areas_m2

    import zarr

    from semvps.db import PanoramaDB, build_database
    from semvps.db.follow import changed_triangles, faces_matching
    from semvps.render import RayCaster

    out = tmp_path / "learnt"
    t0 = time.perf_counter()
    with LiveServer(str(world.obj), crs=world.crs, db=str(world.db), learn_out=out, learn_db=True, learn_cell_edge_m=EDGE_M,
                    learn_write_interval_s=0.0, working_width_px=W_PX, **FAST) as s, s.client() as c:
        info = c.get("/v1/info").json()["learning"]
        assert info["cell_edge_m"] == EDGE_M and info["texel_m"] == 0.1 and info["output_format"] == "obj"
        scene = s.app.state.engine.localizer.scene  # the start-up model the evidence is relative to
        for b in world.bodies:
            r = c.post("/v1/localize", json=b)
            assert r.status_code == 200, r.text
        ev = _wait(c, "/v1/model/evidence", lambda e: e["views_received"] >= len(world.bodies) and e["views_queued"] == 0)
        t_learn = time.perf_counter() - t0
        w = c.post("/v1/model/updates")
        assert w.status_code == 202, w.text  # written; the served DB's update to it queued (--learn-db)
        w = w.json()
        st = _wait(c, "/v1/model/updates/latest", lambda j: j["state"] in ("serving", "failed"))
        assert st["state"] == "serving", st
        again = c.post("/v1/model/updates")
        assert again.status_code == 200 and again.json()["written"] is False, again.text
        served = s.app.state.engine.db
        n = len(served)
        new_levels = {lv: served.read(np.arange(n), lv) for lv in (0, 1, 2)}
        positions = np.array(served.positions_local)
        assert c.get("/v1/info").json()["scene"]["version"]["version"] == 1
    t_total = time.perf_counter() - t0
    assert ev["views_used"] == len(world.bodies) and ev["cells"]["cells"] > 10 * ev["faces"], ev
    assert ev["changes_by_class"] == {"others->glass": ev["faces_changed"]} and ev["faces_changed"] > 0, ev
    assert ev["cells"]["views_kept"] == len(world.bodies) and ev["cells"]["kept_views_bytes"] > 0
    assert ev["cells"]["running_sums_bytes"] <= 4 * ev["cells"]["cells"] + 1024  # views per cell, no O(cells x classes) sums
    rep = json.loads((out / w["changes"]).read_text())
    assert w["label_textures"] and all((out / n).is_file() for n in w["label_textures"])
    assert set(rep["outputs"]) >= {"model", "mtl", "label_textures", "report"}
    # the written model: the input's faces, the shop front a label texture of the area re-clad
    back = semvps.load_scene(str(out / w["model"]), world.crs)
    assert back.n_faces == world.base.n_faces and back.label_textures
    a0, a1 = class_areas_m2(world.base), class_areas_m2(back)
    gained = a1["glass"] - a0.get("glass", 0.0)
    print(f"learn cells: {ev['cells']['cells']} cells, {ev['faces_changed']} changed, glass written {gained:.2f} m² "
          f"(re-clad {world.patch_area_m2:.2f} m²); learning {t_learn:.1f} s, in all {t_total:.1f} s")
    assert gained == pytest.approx(world.patch_area_m2, rel=0.10)
    assert a0["others"] - a1["others"] == pytest.approx(gained, abs=0.05)  # it came out of the ground floor, nowhere else
    # the truth's own views: the patch is glass in the written model, the rest of that facade kept its class
    # (the cells are EDGE_M wide: within one cell of the patch's edges either class is right)
    got, truth, d = _facade_pixels(world, back, world.held_out)
    glass = back.class_set.id("glass")
    deep, far, near = d < -0.5 * EDGE_M, d > EDGE_M, np.abs(d) <= EDGE_M
    inside, outside = float(np.mean(got[deep] == glass)), float(np.mean(got[far] == truth[far]))
    print(f"held-out views: {deep.sum()} pixels deep in the patch, {inside:.4f} written glass; {far.sum()} facade pixels "
          f"beyond a cell of it, {outside:.4f} kept; within a cell of its edges {np.mean(got[near] == truth[near]):.3f} right")
    assert deep.sum() > 500 and far.sum() > 5000 and (truth[deep] == glass).all() and (truth[far] != glass).all()
    assert inside >= 0.98 and outside >= 0.995
    # the same CHANGES as update_model(cell_edge_m=) on the same views at the service's poses
    ids = {b["id"]: i for i, b in enumerate(world.bodies)}
    frames, done = [], []
    for r in rep["views"]:
        i, loc = ids[r["image"]], r["localization"]
        res = SimpleNamespace(pose=Pose(tuple(loc["position_local_m"]), loc["yaw_deg"], loc["pitch_deg"], loc["roll_deg"]),
                              status=loc["status"], reason=loc["reason"],
                              uncertainty=SimpleNamespace(horizontal_accuracy_m=loc["horizontal_accuracy_m"]))
        frames.append(Frame(r["index"], None, float(r["index"]), labels=world.labels[i]))
        done.append(LocalizedFrame(world.labels[i], world.k, res))
    ref = update_model(SimpleNamespace(scene=scene), frames, world.k, cell_edge_m=EDGE_M,
                       localize_frames=lambda fr, cfg, cs: iter(done))
    want = json.loads(json.dumps(ref.to_json()))
    assert len(rep["changes"]) == len(want["changes"]) == w["summary"]["faces_changed"]
    assert rep["changes"] == want["changes"]  # cells, model faces, triangles, shares, votes, views
    for k in ("cells", "cells_changed", "faces_with_changed_cells", "area_changed_m2", "faces_reassigned", "label_textures",
              "area_written_m2", "cell_edge_m"):
        assert rep["summary"][k] == want["summary"][k], k
    assert rep["summary"]["faces_seen"] == want["summary"]["faces_seen"]
    # each change names the written model's face carrying it (by its corners: db update --changes finds it)
    carriers = faces_matching(back, changed_triangles(rep))
    assert len(carriers) == len({ch["model_face"] for ch in rep["changes"]}) and (back.face_texture[carriers] >= 0).all()
    # per face (the service's default) the same views change nothing: most of the ground floor is still others
    with RayCaster(scene) as rc:
        per_face = update_model(rc, frames, world.k, localize_frames=lambda fr, cfg, cs: iter(done))
    assert per_face.changes == [] and per_face.n_used == len(frames)
    # --learn-db: the written model's faces are the input's, its label textures the change; the DB's new
    # version equals a build from scratch on the written model, and it re-rendered only what sees the shop front
    tex_faces = int((back.face_texture >= 0).sum())
    assert w["summary"]["cells"]["faces_with_changed_cells"] <= st["faces_changed"] <= tex_faces, (st, tex_faces)
    scratch = tmp_path / "scratch.zarr"
    build_database(back, world.area, out=scratch, n_workers=2, **DB_KW)
    with PanoramaDB.open(scratch) as sdb:
        assert np.array_equal(sdb.positions_local, positions)
        for lv, a in new_levels.items():
            assert np.array_equal(a, sdb.read(np.arange(n), lv)), lv  # bit-identical, every position
    old0 = np.asarray(zarr.open_group(store=str(world.db), mode="r")["labels/0"][:])
    changed = (new_levels[0] != old0).reshape(n, -1).any(1)
    print(f"learn-db: {st['positions_rerendered']} of {n} positions re-rendered, {int(changed.sum())} changed, "
          f"{st['faces_changed']} faces changed (label textures on {tex_faces})")
    assert 0 < changed.sum() <= st["positions_affected"] <= st["positions_rerendered"] <= n


def test_learn_cell_flags_are_checked(tmp_path, capsys):
    from typer.testing import CliRunner

    from semvps.cli import app
    from semvps.service.__main__ import main
    from semvps.service.learning import Learner

    base = ["serve", "--model", "synthetic:street:2"]
    cases = [(["--learn-cell-edge-m", "1.5"], "--learn-cell-edge-m needs --learn"),
             (["--learn", "--learn-out", str(tmp_path), "--learn-texel-m", "0.1"], "only with --learn-cell-edge-m"),
             (["--learn", "--learn-out", str(tmp_path), "--learn-cell-edge-m", "0"], "must be > 0"),
             (["--learn", "--learn-out", str(tmp_path), "--learn-cell-edge-m", "1.5", "--learn-texel-m", "-1"], "must be > 0")]
    for args, msg in cases:
        r = CliRunner().invoke(app, base + args)
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
    for args, msg in cases[:2]:
        with pytest.raises(SystemExit) as e:
            main(base[1:] + args)
        assert e.value.code == 2 and msg in capsys.readouterr().err
    with pytest.raises(ValueError, match="needs --learn"):
        Learner(None, cell_edge_m=1.5)
    with pytest.raises(ValueError, match="--learn-texel-m must be > 0"):
        Learner(tmp_path, cell_edge_m=1.5, texel_m=0.0)
    assert Learner(tmp_path, cell_edge_m=1.5).info()["cell_edge_m"] == 1.5 and Learner(tmp_path).info()["cell_edge_m"] is None
    # versions beyond --learn-keep go with their label textures
    out = tmp_path / "versions"
    lr = Learner(out, keep=1, cell_edge_m=1.5)
    stems = ["updated-20250101T000000.000001Z", "updated-20250101T000001.000001Z"]
    for stem in stems:
        for suffix in (".obj", ".mtl", ".CHANGES.json", ".glass_tex_0.labels.png", ".metal_tex_1.labels.png"):
            (out / (stem + suffix)).write_text("x")
    removed = lr._prune()
    assert sorted(removed) == sorted(stems[0] + x for x in (".obj", ".mtl", ".CHANGES.json", ".glass_tex_0.labels.png",
                                                             ".metal_tex_1.labels.png"))
    assert sorted(q.name for q in out.iterdir()) == sorted(stems[1] + x for x in (".obj", ".mtl", ".CHANGES.json",
                                                                                   ".glass_tex_0.labels.png",
                                                                                   ".metal_tex_1.labels.png"))


def test_kept_views_are_the_last_max_views_and_a_region_needs_min_keys_clients():
    """The cell accumulator keeps the newest ``max_views`` views (their keys with them) and no per-cell
    sums; a region changes only when its agreeing views come from ``min_keys`` clients."""
    from test_update_partial import K as WALL_K
    from test_update_partial import _wall_scene

    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.update.cells import cell_accumulator, cell_split, regions_with_keys
    from semvps.update.decide import Change

    sc = _wall_scene()
    sp = cell_split(sc, EDGE_M)
    poses = [Pose((x, -2.0, 1.5), 0.0, 15.0, 0.0) for x in (-3.0, 0.0, 3.0)]
    ok = SimpleNamespace(status="ok", reason="", uncertainty=SimpleNamespace(horizontal_accuracy_m=0.5))
    with RayCaster(sp.cells) as rc:
        labs = [rc.perspective(p, WALL_K).labels for p in poses]
        acc = cell_accumulator(rc, max_views=2)
        for i, (p, lab) in enumerate(zip(poses, labs)):
            acc.add(lab, WALL_K, SimpleNamespace(pose=p, **vars(ok)), key=f"client-{i}")
    ev, keys, summary = acc.kept()
    assert [v.index for v in ev.views] == [1, 2] and keys == {1: "client-1", 2: "client-2"} and acc.views_forgotten == 1
    assert summary["views_used"] == 3 and summary["faces_seen"] > 0 and acc.changes() == []
    mem = acc.memory_bytes()
    assert mem["running_sums"] == 4 * sp.n_cells and mem["kept_views"] > 0  # views per cell only
    ch = lambda face, group, views: Change(face, 0, "stone", "glass", 0.9, 0.1, views, [], {}, 10, 0.0, group)  # noqa: E731
    changes = [ch(0, 0, [1, 2]), ch(1, 0, [1, 2]), ch(2, 1, [1, 3]), ch(3, 1, [1, 3])]
    view_keys = {1: "a", 2: "b", 3: "a"}
    assert regions_with_keys(changes, view_keys, 2) == changes[:2]  # region 1: one client's views only
    assert regions_with_keys(changes, view_keys, 1) == changes
