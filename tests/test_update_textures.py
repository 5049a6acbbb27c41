"""Sub-face changes written as label textures on the input's own faces (issue 23, items 1-2):
the texels against the changed cells' geometry, the read-back render against the split
scene, the geometry and order of the written OBJ, trimesh and PIL reading it."""

from __future__ import annotations

import re

import numpy as np
import pytest
from PIL import Image

import semvps
from semvps.camera import Intrinsics
from semvps.citymodel.scene import Scene
from semvps.classes import GLASS, METAL, OTHERS, STONE
from semvps.frames import Pose
from semvps.render import RayCaster
from semvps.update.decide import Change
from semvps.update.split import refined_scene, split_faces, wall_faces
from semvps.update.textures import class_areas_m2, textured_scene
from semvps.update.write import write_obj

K = Intrinsics.from_fov(90.0, 320, 240)
W_M, H_M = 7.3, 5.1  # not a multiple of the texel: its centres fall anywhere on the cells


def _wall(uv: np.ndarray | None = None, texture: np.ndarray | None = None) -> Scene:
    """Ground (others) + one stone wall quad on y = 10 (x in [-W/2, W/2], z in [0, H]) facing -y;
    ``uv`` (4, 2) per wall corner with ``texture`` as the wall's label texture."""
    v = np.array([[-W_M / 2, 10, 0], [W_M / 2, 10, 0], [W_M / 2, 10, H_M], [-W_M / 2, 10, H_M],
                  [-40, -40, 0], [40, -40, 0], [40, 40, 0], [-40, 40, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    kw = {}
    if uv is not None:
        fuv = np.zeros((4, 3, 2))
        fuv[:2] = np.asarray(uv)[f[:2]]
        kw = dict(face_uv=fuv, face_texture=np.array([0, 0, -1, -1]), label_textures=[texture])
    return Scene(v, f, np.array([STONE, STONE, OTHERS, OTHERS]), face_object=np.array([3, 3, -1, -1]), name="wall", **kw)


def _changes(cells: Scene, faces, cls="glass"):
    return [Change(int(f), 3, cells.class_set.names[cells.face_class[f]], cls, 0.9, 0.1, [0, 1], [], {}, 10, 0.0)
            for f in faces]


def _patch(cells, parent, x1=-0.9, z1=2.6):
    c = cells.triangles_m().mean(1)
    return np.flatnonzero((parent < 2) & (c[:, 0] < x1) & (c[:, 2] < z1))


def _in_cells(p_xz: np.ndarray, tri_xz: np.ndarray) -> np.ndarray:
    """(N,) the signed depth (m) of each point inside the nearest of the triangles (< 0: outside all)."""
    best = np.full(len(p_xz), -np.inf)
    for t in tri_xz:
        s = np.sign((t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0]))
        d = np.full(len(p_xz), np.inf)
        for k in range(3):
            a, b = t[k], t[(k + 1) % 3]
            e = b - a
            d = np.minimum(d, s * (e[0] * (p_xz[:, 1] - a[1]) - e[1] * (p_xz[:, 0] - a[0])) / np.hypot(*e))
        best = np.maximum(best, d)
    return best


def _obj_lines(path):
    text = path.read_text().splitlines()
    v = np.array([[float(x) for x in ln.split()[1:4]] for ln in text if ln.startswith("v ")])
    vt = np.array([[float(x) for x in ln.split()[1:3]] for ln in text if ln.startswith("vt ")])
    f = [[tuple(int(i) if i else 0 for i in c.split("/")) for c in ln.split()[1:]] for ln in text if ln.startswith("f ")]
    return text, v, vt, f


def test_a_patch_of_cells_becomes_one_png_whose_texels_are_the_cells(tmp_path):
    sc = _wall()
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    patch = _patch(cells, parent)
    tu = textured_scene(sc, cells, parent, _changes(cells, patch))
    assert len(tu.surfaces) == 1 and tu.surfaces[0].faces == [0, 1] and tu.surfaces[0].kind == "planar"
    assert len(tu.reassigned) == 0 and tu.dropped == [] and len(tu.changes) == len(patch)
    out = write_obj(tu.scene, tmp_path / "u.obj")
    pngs = sorted(tmp_path.glob("*.png"))
    assert [p.name for p in pngs] == ["u.stone_tex_0.labels.png"]
    with Image.open(pngs[0]) as im:  # an ordinary RGB image in the class palette
        assert im.mode == "RGB"
        lab, unknown = sc.class_set.from_rgb(np.asarray(im))
    assert not unknown and set(np.unique(lab).tolist()) == {STONE, GLASS}
    h, w = lab.shape
    # the texel centres in metres on the wall, through the written UVs of the wall's corners (affine)
    _, v, vt, f = _obj_lines(out)
    corners = {c[0] - 1: vt[c[1] - 1] for face in f[:2] for c in face}
    x0, x1 = corners[0][0], corners[1][0]
    z0, z1 = corners[0][1], corners[3][1]
    uc, vc = (np.arange(w) + 0.5) / w, 1.0 - (np.arange(h) + 0.5) / h
    X, Z = np.meshgrid(-W_M / 2 + (uc - x0) / (x1 - x0) * W_M, (vc - z0) / (z1 - z0) * H_M)
    te = W_M / ((x1 - x0) * w)
    assert te == pytest.approx(0.1, rel=1e-6) and H_M / ((z1 - z0) * h) == pytest.approx(0.1, rel=1e-6)
    depth = _in_cells(np.stack([X.ravel(), Z.ravel()], 1), cells.triangles_m()[patch][:, :, [0, 2]]).reshape(h, w)
    glass = lab == GLASS
    assert glass[depth > 1e-6].all() and not glass[depth < -1e-6].any()  # exactly the cells' texels (ties aside)
    # the changed texels' extent: the cells' own, within one texel per edge
    cx, cz = cells.triangles_m()[patch][:, :, 0], cells.triangles_m()[patch][:, :, 2]
    assert abs(X[glass].min() - cx.min()) <= te and abs(X[glass].max() - cx.max()) <= te
    assert abs(Z[glass].min() - cz.min()) <= te and abs(Z[glass].max() - cz.max()) <= te
    area = cells.face_areas_m2()[patch].sum()
    assert glass.sum() * te * te == pytest.approx(area, rel=0.05)
    assert tu.surfaces[0].changed_area_m2 == pytest.approx(glass.sum() * te * te)
    assert class_areas_m2(tu.scene)["glass"] == pytest.approx(area, rel=0.05)
    mtl = (tmp_path / "u.mtl").read_text()
    assert re.search(r"newmtl stone_tex_0\nKd 1 1 1\nmap_Kd u\.stone_tex_0\.labels\.png", mtl) and "nearest" in mtl
    assert not list(tmp_path.glob(".*.tmp"))


def test_the_written_geometry_is_the_inputs(tmp_path):
    sc = _wall()
    sc = Scene(sc.vertices_m + [0.5, 0.25, 0], sc.faces, sc.face_class, np.array([836000.0, 818000.0, 0.0]), "EPSG:2326",
               face_object=sc.face_object, name="wall")
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    tu = textured_scene(sc, cells, parent, _changes(cells, _patch(cells, parent, x1=0.0)))
    assert np.array_equal(tu.scene.vertices_m, sc.vertices_m) and np.array_equal(tu.scene.faces, sc.faces)
    out = write_obj(tu.scene, tmp_path / "u.obj")
    text, v, vt, f = _obj_lines(out)
    assert np.allclose(v, sc.to_model(sc.vertices_m), atol=1e-6, rtol=0)  # every vertex, in order, model CRS
    assert np.array_equal(np.array([[c[0] for c in face] for face in f]) - 1, sc.faces)  # every face, in order
    groups = [ln for ln in text if ln.startswith("g ")]
    assert groups == ["g object_3", "g none"]  # the objects, in order
    back = semvps.load_scene(str(out), "EPSG:2326")
    tb, ts = back.to_model(back.triangles_m()), sc.to_model(sc.triangles_m())
    key = lambda t: sorted(map(tuple, np.round(t.reshape(-1, 9), 4).tolist()))  # noqa: E731
    assert key(tb[:4] if back.n_faces > 4 else tb) == key(ts)  # the same triangles read back (trimesh groups them)


def test_the_written_obj_renders_the_split_scenes_labels():
    """Read back (our OBJ reader, the PNG as label texture) and rendered: the changed labels on
    the changed cells' area to the texel, the old labels elsewhere (>= 99 % of the wall's pixels)."""
    import tempfile
    from pathlib import Path

    sc = _wall()
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    c = cells.triangles_m().mean(1)
    patch = _patch(cells, parent)
    band = np.flatnonzero((parent < 2) & (c[:, 0] > 1.2) & (c[:, 2] > 3.0))  # a second region, another class
    poses = [Pose((x, y, 1.6), yaw, 10.0, 0.0) for x, y, yaw in ((-2.0, 2.0, 0.0), (1.5, 4.0, 8.0), (0.0, -3.0, -5.0))]
    # the default texel (0.1 m) on one patch; a finer one on two regions (more diagonal cell edges per m²)
    for ch, texel_m, classes in ((_changes(cells, patch), 0.1, {GLASS}),
                                 (_changes(cells, patch) + _changes(cells, band, "metal"), 0.05, {GLASS, METAL})):
        ref, _ = refined_scene(sc, cells, parent, ch)
        tu = textured_scene(sc, cells, parent, ch, texel_m=texel_m)
        with tempfile.TemporaryDirectory() as d:
            back = semvps.load_scene(str(write_obj(tu.scene, Path(d) / "u.obj")), "local")
        assert len(back.label_textures) == 1
        agree = n = 0
        with RayCaster(ref) as rr, RayCaster(back) as rb, RayCaster(tu.scene) as rt:
            for p in poses:
                a = rr.perspective(p, K).labels
                q = Pose(tuple(np.asarray(p.position_m) - back.origin_m), p.yaw_deg, p.pitch_deg, p.roll_deg)
                b = rb.perspective(q, K).labels
                wall = np.isin(a, [STONE, GLASS, METAL])
                assert classes <= set(np.unique(a[wall]).tolist())
                agree += int((a[wall] == b[wall]).sum())
                n += int(wall.sum())
                assert np.array_equal(rt.perspective(p, K).labels, b)  # the file renders as the in-memory result
        assert agree / n >= 0.99


def test_trimesh_reads_the_texture_as_an_ordinary_one(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    sc = _wall()
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    out = write_obj(textured_scene(sc, cells, parent, _changes(cells, _patch(cells, parent))).scene, tmp_path / "u.obj")
    scene = trimesh.load(str(out), process=False)
    g = scene.geometry["stone_tex_0"]
    img = g.visual.material.image
    assert img is not None and len(g.faces) == 2 and g.visual.uv.shape == (6, 2)
    with Image.open(tmp_path / "u.stone_tex_0.labels.png") as im:
        assert np.array_equal(np.asarray(img.convert("RGB")), np.asarray(im.convert("RGB")))
    mesh = trimesh.load(str(out), force="mesh")
    assert mesh.visual.material.image is not None and len(mesh.faces) == 4


def test_a_face_wholly_changed_is_reassigned_without_a_texture(tmp_path):
    sc = _wall()
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    tu = textured_scene(sc, cells, parent, _changes(cells, np.flatnonzero(parent == 1)))
    assert tu.scene.face_uv is None and tu.surfaces == [] and tu.reassigned.tolist() == [1]
    assert tu.scene.face_class.tolist() == [STONE, GLASS, OTHERS, OTHERS]
    write_obj(tu.scene, tmp_path / "u.obj")
    text = (tmp_path / "u.obj").read_text()
    assert not list(tmp_path.glob("*.png")) and "map_Kd" not in (tmp_path / "u.mtl").read_text() and "vt " not in text
    assert re.search(r"usemtl stone\nf 1 2 3\nusemtl glass\nf 1 3 4\n", text)
    # all cells changed but to two classes: a texture, not a re-assignment
    half = np.flatnonzero(parent == 1)
    mixed = _changes(cells, half[: len(half) // 2]) + _changes(cells, half[len(half) // 2:], "metal")
    tu2 = textured_scene(sc, cells, parent, mixed, min_change_m2=0.0)
    assert tu2.reassigned.tolist() == [] and len(tu2.surfaces) == 1 and tu2.surfaces[0].faces == [1]


def test_min_change_applies_to_the_change_as_written():
    sc = _wall()
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    patch = _patch(cells, parent)
    area = cells.face_areas_m2()[patch].sum()
    kept = textured_scene(sc, cells, parent, _changes(cells, patch), min_change_m2=0.9 * area)
    assert len(kept.changes) == len(patch) and kept.written_area_m2.sum() == pytest.approx(area, rel=0.05)
    gone = textured_scene(sc, cells, parent, _changes(cells, patch), min_change_m2=1.1 * area)
    assert gone.changes == [] and len(gone.dropped) == len(patch) and gone.surfaces == [] and gone.scene.face_uv is None
    assert np.array_equal(gone.scene.face_class, sc.face_class)
    with pytest.raises(ValueError, match="texel_m"):
        textured_scene(sc, cells, parent, [], texel_m=0)


def _input_texture():
    """A 40 x 30 label texture: metal on its left quarter, stone elsewhere."""
    tex = np.full((30, 40), STONE, np.uint8)
    tex[:, :10] = METAL
    return tex


def test_an_input_label_texture_is_copied_with_its_uvs_kept():
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    sc = _wall(uv, _input_texture())
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    patch = _patch(cells, parent, x1=10.0, z1=1.6)  # the bottom band, across the metal and the stone
    tu = textured_scene(sc, cells, parent, _changes(cells, patch))
    (s,) = tu.surfaces
    assert s.kind == "copy" and s.source_texture == 0 and s.shape_px == (30, 40)
    assert np.array_equal(tu.scene.face_uv[:2], sc.face_uv[:2]) and tu.scene.face_texture[:2].tolist() == [s.texture] * 2
    new, old = tu.scene.label_textures[s.texture], sc.label_textures[0]
    assert np.array_equal(old, _input_texture())  # the input's texture untouched
    X, Z = np.meshgrid(-W_M / 2 + (np.arange(40) + 0.5) / 40 * W_M, (1.0 - (np.arange(30) + 0.5) / 30) * H_M)
    depth = _in_cells(np.stack([X.ravel(), Z.ravel()], 1), cells.triangles_m()[patch][:, :, [0, 2]]).reshape(30, 40)
    assert (new[depth > 1e-6] == GLASS).all() and np.array_equal(new[depth < -1e-6], old[depth < -1e-6])
    assert (new[new != old] == GLASS).all() and (new != old).sum() > 100
    a = class_areas_m2(tu.scene)
    assert a["glass"] == pytest.approx(cells.face_areas_m2()[patch].sum(), rel=0.05)
    assert a["metal"] == pytest.approx(0.25 * W_M * H_M - 0.25 * a["glass"], rel=0.05)


def test_a_repeating_input_texture_is_written_on_a_plane_of_its_own():
    """UVs that repeat the texture twice: a copy would repaint both repeats; the surface gets a
    planar texture with the input's labels baked in and renders as the split scene."""
    uv = np.array([[0, 0], [2, 0], [2, 1], [0, 1]], float)
    sc = _wall(uv, _input_texture())
    cells, parent = split_faces(sc, 1.5, wall_faces(sc))
    ch = _changes(cells, _patch(cells, parent))
    tu = textured_scene(sc, cells, parent, ch)
    (s,) = tu.surfaces
    assert s.kind == "planar" and s.source_texture == 0
    ref, _ = refined_scene(sc, cells, parent, ch)
    with RayCaster(ref) as rr, RayCaster(tu.scene) as rt:
        p = Pose((0.0, 1.0, 2.0), 0.0, 10.0, 0.0)
        a, b = rr.perspective(p, K).labels, rt.perspective(p, K).labels
    wall = np.isin(a, [STONE, GLASS, METAL])
    assert {STONE, GLASS, METAL} <= set(np.unique(a[wall]).tolist())
    assert (a[wall] == b[wall]).mean() >= 0.98


def test_update_model_writes_the_cells_changes_on_the_inputs_faces(tmp_path):
    """The box world's south wall re-clad in part: update_model with cells writes the input's faces
    (the changes' triangle_model_m are faces of the written model, as ``db update --changes`` needs),
    partly changed faces textured, and the OBJ reads back with the glass area of the changed cells."""
    from test_update import K as BOX_K
    from test_update import StubLocalizer, box_world, frames_at, views_of

    from semvps.db.follow import faces_matching
    from semvps.update import update_model

    model, _, W = box_world(None)
    fine, fpar = split_faces(model, 0.5, wall_faces(model))
    c = fine.triangles_m().mean(1)
    real = fine.face_class.copy()
    real[np.isin(fpar, np.flatnonzero(W == "south")) & (c[:, 0] < -2.5) & (c[:, 2] < 7.5)] = GLASS
    reality = Scene(fine.vertices_m, fine.faces, real, fine.origin_m, fine.crs, fine.class_set, fine.face_object)
    res = update_model(StubLocalizer(model), frames_at(model, reality, views_of("south")), BOX_K, cell_edge_m=1.5, texel_m=0.2)
    assert res.changes and np.array_equal(res.scene.faces, model.faces) and np.array_equal(res.scene.vertices_m, model.vertices_m)
    js = res.to_json()
    tex = js["summary"]["label_textures"]
    assert tex and all(t["kind"] == "planar" and t["texel_m"] == pytest.approx(0.2) for t in tex)
    out = write_obj(res.scene, tmp_path / "u.obj")
    back = semvps.load_scene(str(out), model.crs)
    hit = faces_matching(back, [ch["triangle_model_m"] for ch in js["changes"]])
    assert set(back.face_texture[hit].tolist()) - {-1} and len(hit) == len({int(res.parent[ch.face]) for ch in res.changes})
    area = res.cells.face_areas_m2()[[ch.face for ch in res.changes]].sum()
    assert class_areas_m2(back)["glass"] == pytest.approx(area, rel=0.03)


def test_cli_texel_m_must_be_positive(tmp_path):
    import typer
    from typer.testing import CliRunner

    from semvps.update.cli import update_model_command

    app = typer.Typer()
    app.command("update-model")(update_model_command)
    app.command("noop")(lambda: None)
    (tmp_path / "f.csv").write_text("image,t_s,E,N\n")
    r = CliRunner().invoke(app, ["update-model", "--model", "synthetic:street:0", "--frames", str(tmp_path / "f.csv"),
                                 "--camera", "fov_deg=90", "--out", str(tmp_path / "u.obj"), "--cell-edge-m", "1.5",
                                 "--texel-m", "0"])
    assert r.exit_code == 2 and "--texel-m 0.0: must be > 0" in r.output and not (tmp_path / "u.obj").exists()
