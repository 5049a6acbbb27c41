"""The DB follows the model (issue 23): after a label update only the positions that see a changed
face are re-rendered, and the DB then equals a build from scratch on the new model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import semvps.db.follow as follow
from semvps.citymodel.export import save_obj
from semvps.citymodel.scene import Scene
from semvps.citymodel.synthetic import make_city
from semvps.classes import GLASS, METAL, STONE
from semvps.db import Area, DatabaseError, PanoramaDB, build_database, db_info, verify_database
from semvps.db.follow import affected_positions, face_changes, faces_matching, update_database
from semvps.render import RayCaster
from semvps.update.decide import Change
from semvps.update.write import annotate_triangles, updated_scene

KW = dict(pano_res_deg=2.0, levels_deg=(4.0,), spacing_m=2.0, depth=True)
CENTER = (-45.0, -96.0)  # a street of make_city("street", 0)
RADIUS_M = 9.0


@pytest.fixture(scope="module")
def old():
    return make_city("street", 0).model


def _relabel(scene: Scene, faces, cls=GLASS) -> Scene:
    c = scene.face_class.copy()
    c[faces] = cls
    return Scene(scene.vertices_m, scene.faces, c, scene.origin_m, scene.crs, scene.class_set, scene.face_object,
                 name=scene.name + "-updated")


@pytest.fixture(scope="module")
def changed(old):
    """Six low stone faces of a facade near the street's east end (seen from part of the area only)."""
    c = old.triangles_m().mean(1)
    sel = (old.face_class == STONE) & (np.abs(c[:, 0] + 15) < 8) & (np.abs(c[:, 1] + 96) < 20) & (c[:, 2] < 6)
    faces = np.flatnonzero(sel)[:6]
    assert len(faces) >= 4
    return faces


def _arrays(path: Path) -> dict[str, np.ndarray]:
    import zarr

    g = zarr.open_group(store=str(path), mode="r")
    keys = ("labels/0", "labels/1", "depth/0", "checksums", "positions_local", "grid_ij")
    return {k: np.asarray(g[k][:]) for k in keys if k in g}


def _differing_positions(a: Path, b: Path) -> int:
    x, y = _arrays(a)["labels/0"], _arrays(b)["labels/0"]
    return int((x != y).reshape(len(x), -1).any(1).sum())


@pytest.fixture(scope="module")
def built(tmp_path_factory, old, changed):
    """(old DB, DB from scratch on the new model, the new model)."""
    d = tmp_path_factory.mktemp("follow")
    new = _relabel(old, changed)
    area = Area.disc(CENTER, RADIUS_M)
    build_database(old, area, out=d / "old.zarr", **KW)
    build_database(new, area, out=d / "scratch.zarr", **KW)
    return d / "old.zarr", d / "scratch.zarr", new


def test_update_equals_a_build_from_scratch_and_renders_only_what_sees_a_change(tmp_path, old, built, changed):
    old_db, scratch, new = built
    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    truth = _differing_positions(old_db, scratch)  # positions whose panorama the change alters (independent of the search)
    n = len(_arrays(old_db)["grid_ij"])
    assert 0 < truth < n
    rep = update_database(db, new, old_scene=old)
    assert rep.status == "complete" and not rep.noop and rep.faces_changed == len(changed)
    assert rep.n_affected == truth and rep.n_rerendered == truth  # exactly the positions that change, no more
    assert rep.rays_cast < 0.5 * n * 90 * 180  # the cones' rays, not whole panoramas
    a, b = _arrays(db), _arrays(scratch)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k  # bit-identical, checksums included
    assert verify_database(db).ok
    with PanoramaDB.open(db) as p:
        p.check_scene(new, strict=True)  # what Localizer(scene, db=...) checks
        with pytest.raises(DatabaseError, match="model changed"):
            p.check_scene(old, strict=True)
    info = db_info(db)
    assert info["scene"]["sha256"] == rep.new_scene_sha256 and info["build_id"] != db_info(old_db)["build_id"]
    again = update_database(db, new, old_scene=old)
    assert again.noop and again.n_rerendered == 0


def test_an_interrupted_update_resumes_to_the_same_db(tmp_path, old, built, monkeypatch):
    old_db, scratch, new = built
    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    real = follow.patch_units

    def die_half_way(caster, arrs, spec, positions, todo, centres, radii, n_workers, on_done):
        real(caster, arrs, spec, positions, todo[: len(todo) // 2], centres, radii, n_workers, on_done)
        raise KeyboardInterrupt

    monkeypatch.setattr(follow, "patch_units", die_half_way)
    with pytest.raises(KeyboardInterrupt):
        update_database(db, new, old_scene=old)
    monkeypatch.setattr(follow, "patch_units", real)
    assert db_info(db)["status"] == "updating"
    v = verify_database(db)
    assert not v.ok and "status is 'updating'" in v.problems[0]
    with pytest.raises(DatabaseError, match="not complete"):
        PanoramaDB.open(db)
    other = _relabel(old, [0], METAL)
    with pytest.raises(DatabaseError, match="being updated to another model"):
        update_database(db, other, old_scene=old)
    rep = update_database(db, new)  # the old model is not needed to resume
    assert rep.resumed and 0 < rep.n_already_done < rep.n_affected
    a, b = _arrays(db), _arrays(scratch)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
    assert verify_database(db).ok


def test_face_changes_matches_triangles_in_any_order_and_refuses_geometry_changes(old, changed):
    new = _relabel(old, changed)
    perm = np.random.default_rng(1).permutation(new.n_faces)
    shuffled = Scene(new.vertices_m, new.faces[perm][:, [1, 2, 0]], new.face_class[perm], new.origin_m, new.crs, new.class_set)
    d = face_changes(old, shuffled)
    assert sorted(perm[d.changed].tolist()) == sorted(changed.tolist()) and d.classes == {"stone->glass": len(changed)}
    assert len(face_changes(old, old).changed) == 0
    moved = old.vertices_m.copy()
    moved[old.faces[changed[0], 0]] += [0.0, 0.0, 0.01]
    with pytest.raises(DatabaseError, match="geometry changed"):
        face_changes(old, Scene(moved, old.faces, old.face_class, old.origin_m, old.crs, old.class_set))
    tris = old.to_model(old.triangles_m()[changed])
    assert sorted(faces_matching(shuffled, tris[:, ::-1]).tolist()) == sorted(np.flatnonzero(np.isin(perm, changed)).tolist())
    with pytest.raises(DatabaseError, match="not faces of the new model"):
        faces_matching(old, tris + 1.0)


def _glass_quad_scene() -> Scene:
    """A 2 x 2 m glass quad (faces 0, 1) on the y = 10 plane, a 6 x 4 m stone wall at y = 5, ground."""
    quad = [[-1, 10, 0], [1, 10, 0], [1, 10, 2], [-1, 10, 2]]
    wall = [[-3, 5, 0], [3, 5, 0], [3, 5, 4], [-3, 5, 4]]
    ground = [[-50, -50, 0], [50, -50, 0], [50, 50, 0], [-50, 50, 0]]
    v = np.array(quad + wall + ground, float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10], [8, 10, 11]])
    return Scene(v, f, np.array([GLASS, GLASS, STONE, STONE, STONE, STONE]))


def test_affected_positions_on_an_analytic_scene():
    """A 2 x 2 m glass quad on the y = 10 wall plane, an opaque wall between it and one camera."""
    sc = _glass_quad_scene()
    cams = np.array([[0.0, 0.0, 1.5],  # behind the wall: cannot see the quad
                     [8.0, 8.0, 1.5],  # beside the wall: sees it obliquely
                     [0.0, 20.0, 1.5],  # behind the quad's plane: sees its back
                     [30.0, -30.0, 1.5]])  # far, the wall does not hide it
    with RayCaster(sc) as rc:
        hit, rays = affected_positions(rc, cams, np.array([0, 1]), 90, 180)
        assert hit.tolist() == [False, True, True, True]
        assert 0 < rays < 4 * 90 * 180 // 4
        full = np.array([(np.isin(rc.cast(p, rc_dirs(90, 180)).prim, [0, 1])).any() for p in cams])
        assert hit.tolist() == full.tolist()  # the cones find what casting every pixel finds


def test_the_search_gives_up_when_most_positions_see_a_change():
    """Cameras in the open around a 2 x 2 m glass quad: from 120 positions all but those behind a
    wall see it; the search stops after a sample and returns every position, with fewer rays."""
    sc = _glass_quad_scene()
    rng = np.random.default_rng(3)
    open_cams = np.column_stack([rng.uniform(-30, 30, 120), rng.uniform(15, 40, 120), np.full(120, 1.5)])
    hidden = np.column_stack([rng.uniform(-1, 1, 120), rng.uniform(2, 4, 120), np.full(120, 1.5)])  # behind the wall
    with RayCaster(sc) as rc:
        exact, rays = affected_positions(rc, open_cams, np.array([0, 1]), 45, 90)
        assert exact.mean() > follow.GIVE_UP_SHARE
        hit, rays_up = affected_positions(rc, open_cams, np.array([0, 1]), 45, 90, give_up_share=follow.GIVE_UP_SHARE)
        assert hit.all() and rays_up < 0.8 * rays
        # few affected: the search runs to the end and finds the same positions
        few, _ = affected_positions(rc, hidden, np.array([0, 1]), 45, 90, give_up_share=follow.GIVE_UP_SHARE)
        ref, _ = affected_positions(rc, hidden, np.array([0, 1]), 45, 90)
        assert few.tolist() == ref.tolist() and not few.all()


def rc_dirs(h, w):
    from semvps.projection import equirect_dirs

    return equirect_dirs(h, w).reshape(-1, 3)


def test_cli_db_update_from_update_model_changes(tmp_path, old, changed):
    """semvps build on an OBJ, a model written back (faces regrouped by class) with its CHANGES.json,
    semvps db update --changes, db verify: the DB equals a build on the written model."""
    from semvps.cli import app

    runner = CliRunner()
    src, upd = tmp_path / "city.obj", tmp_path / "updated.obj"
    save_obj(old, src)
    crs = old.crs
    from semvps.api import load_scene

    base = load_scene(str(src), crs, class_set="materials")
    faces = faces_matching(base, old.to_model(old.triangles_m()[changed]))
    ch = [Change(int(f), 0, "stone", "glass", 1.0, 0.0, [0, 1], [], {}, 0, 0.0) for f in faces]
    annotate_triangles(base, ch)
    save_obj(updated_scene(base, ch), upd)
    (tmp_path / "CHANGES.json").write_text(json.dumps({"changes": [c.to_json() for c in ch]}))
    bbox = ",".join(str(v) for v in (old.origin_m[0] - 50, old.origin_m[1] - 102, old.origin_m[0] - 40, old.origin_m[1] - 90))
    common = ["--crs", crs, "--bbox", bbox, "--spacing-m", "2", "--pano-res-deg", "2", "--levels-deg", "4", "--class-set", "materials"]
    r = runner.invoke(app, ["build", str(src), "--out", str(tmp_path / "db.zarr"), *common])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["db", "update", str(tmp_path / "db.zarr"), "--model", str(upd), "--changes",
                            str(tmp_path / "CHANGES.json"), "--crs", crs, "--json", str(tmp_path / "rep.json")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["faces_changed"] == len(faces) and 0 < rep["n_rerendered"] < rep["n_positions"]
    r = runner.invoke(app, ["db", "verify", str(tmp_path / "db.zarr")])
    assert r.exit_code == 0 and "OK" in r.output, r.output
    r = runner.invoke(app, ["build", str(upd), "--out", str(tmp_path / "scratch.zarr"), *common])
    assert r.exit_code == 0, r.output
    a, b = _arrays(tmp_path / "db.zarr"), _arrays(tmp_path / "scratch.zarr")
    for k in ("labels/0", "labels/1", "checksums"):
        assert np.array_equal(a[k], b[k]), k
    # without CHANGES.json the recorded model file is the old model: nothing left to do now
    r = runner.invoke(app, ["db", "update", str(tmp_path / "db.zarr"), "--model", str(upd), "--crs", crs])
    assert r.exit_code == 0 and "nothing to do" in r.output, r.output
    r = runner.invoke(app, ["db", "update", str(tmp_path / "db.zarr"), "--model", str(upd), "--changes", str(upd), "--crs", crs])
    assert r.exit_code == 2 and "--changes" in r.output


def test_a_model_with_faces_split_into_cells_is_followed_too(tmp_path, old, built, changed):
    """update-model --cell-edge-m writes the changed faces as cells: the DB follows that refinement
    (the grid planned again is the same) and equals a build from scratch on the refined model."""
    from semvps.update.split import refined_scene, split_faces

    old_db, _, _ = built
    which = np.zeros(old.n_faces, bool)
    which[changed] = True
    cells, parent = split_faces(old, 1.5, which)
    sub = np.flatnonzero(np.isin(parent, changed))
    ch = [Change(int(f), 0, "stone", "glass", 1.0, 0.0, [0, 1], [], {}, 0, 0.0) for f in sub[: len(sub) // 2]]
    new, _ = refined_scene(old, cells, parent, ch)
    assert new.n_faces > old.n_faces
    d = face_changes(old, new)
    assert d.refined and d.removed.tolist() == sorted({int(parent[c.face]) for c in ch})  # the faces with a changed cell
    db = tmp_path / "db.zarr"
    shutil.copytree(old_db, db)
    rep = update_database(db, new, old_scene=old)
    build_database(new, Area.disc(CENTER, RADIUS_M), out=tmp_path / "scratch.zarr", **KW)
    assert 0 < rep.n_affected < rep.n_positions
    a, b = _arrays(db), _arrays(tmp_path / "scratch.zarr")
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), k
    assert verify_database(db).ok
    shutil.copytree(old_db, tmp_path / "db2.zarr")
    with pytest.raises(DatabaseError, match="give the old model"):
        update_database(tmp_path / "db2.zarr", new, changed_faces=[0])
    moved = Scene(new.vertices_m + [0.0, 0.0, 0.0], new.faces, new.face_class, new.origin_m, new.crs, new.class_set)
    moved.vertices_m[new.faces[-1, 0]] += [0.5, 0.0, 0.0]
    with pytest.raises(DatabaseError, match="geometry changed"):
        face_changes(old, moved)
