"""Untyped meshes (no materials, no semantics) load as buildings with surface types from their
normals: walls stone, roofs and ground others under the shipped rules; a mesh's own terrain is
kept as its ground; the report says how each surface was typed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from semvps.citymodel.load import load_model
from semvps.citymodel.surfaces import find_mesh_terrain, types_from_normals
from semvps.citymodel.synthetic import make_city
from semvps.classes import COARSE, FINE, OTHERS, STONE

from conftest import bare_obj, data_path


def _obj(path: Path, verts, faces) -> Path:
    """A bare OBJ: vertices and faces only (no mtllib, usemtl, groups or names)."""
    lines = [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in verts] + ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def _box(x0, y0, z0, x1, y1, z1, base=0):
    """8 vertices and 6 outward quads of an axis-aligned box (walls S, E, N, W; roof; bottom)."""
    v = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0), (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    q = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7), (0, 3, 2, 1)]
    return v, [tuple(base + i for i in f) for f in q]


def _box_on_ground(tmp_path, ground=True) -> Path:
    """A 10 x 8 x 6 m box standing on a 40 x 40 m ground quad (optional), as one bare mesh."""
    v, f = _box(0, 0, 0, 10, 8, 6)
    if ground:
        g = [(-15, -16, 0), (25, -16, 0), (25, 24, 0), (-15, 24, 0)]
        f = f + [(8, 9, 10, 11)]
        v = v + g
    return _obj(tmp_path / ("box_on_ground.obj" if ground else "box.obj"), v, f)


def _normals_z(scene) -> np.ndarray:
    t = scene.triangles_m()
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return n[:, 2] / np.linalg.norm(n, axis=1)


def test_box_on_ground_walls_stone_roof_and_ground_others(tmp_path):
    m = load_model(_box_on_ground(tmp_path), crs="local")
    s, r = m.scene, m.report
    nz = _normals_z(s)
    walls = np.abs(nz) < 0.5
    assert walls.sum() == 8 and (s.face_class[walls] == STONE).all()  # 4 walls, 2 triangles each
    assert (s.face_class[~walls] == OTHERS).all()  # roof, bottom, ground
    # analytic areas: walls 2 * (10 + 8) * 6 = 216 m²; roof 80 + bottom 80 + ground 1600
    assert r.area_per_class_m2["stone"] == pytest.approx(216.0)
    assert r.area_per_class_m2["others"] == pytest.approx(80.0 + 80.0 + 1600.0)
    # the mesh's own ground is kept as its terrain: no ground added
    assert not r.ground_added and s.n_faces == 14
    assert r.surface_types == {"normal-inferred": {"WallSurface": 8, "RoofSurface": 2, "GroundSurface": 2, "TINRelief": 2}}
    assert r.surfaces_per_rule == {"inferred:WallSurface": 8, "inferred:RoofSurface": 2, "inferred:GroundSurface": 2,
                                   "inferred:TINRelief": 2}
    assert r.unlabelled_surfaces == 0
    assert r.surface_types_line() == "normal-inferred: WallSurface 8, GroundSurface 2, RoofSurface 2, TINRelief 2"
    assert r.to_dict()["surface_types"] == r.surface_types


def test_box_without_ground_gets_the_added_ground(tmp_path):
    m = load_model(_box_on_ground(tmp_path, ground=False), crs="local")
    s, r = m.scene, m.report
    assert r.ground_added
    model = s.face_object >= 0
    nz = _normals_z(s)
    assert (s.face_class[model & (np.abs(nz) < 0.5)] == STONE).all()
    assert (s.face_class[~model] == OTHERS).all()
    assert "TINRelief" not in r.surface_types["normal-inferred"]


def test_a_flat_roof_spanning_the_model_is_not_terrain(tmp_path):
    """A single building: its roof spans the extent, but it is not at the lowest level."""
    v, f = _box(0, 0, 0, 1, 1, 1)  # 1 m cube: the roof is 1 m above the lowest point
    m = load_model(_obj(tmp_path / "cube.obj", v, f), crs="local")
    assert m.report.ground_added and "TINRelief" not in m.report.surface_types["normal-inferred"]


def test_name_and_material_rules_still_win(tmp_path):
    """A mesh whose material says glass keeps glass; the untyped rest is typed from normals."""
    v, f = _box(0, 0, 0, 10, 10, 10)
    (tmp_path / "m.mtl").write_text("newmtl Glass_Curtain\nKd 0 1 0\n")
    lines = ["mtllib m.mtl"] + [f"v {x} {y} {z}" for x, y, z in v]
    lines += ["usemtl Glass_Curtain"] + ["f " + " ".join(str(i + 1) for i in q) for q in f]
    p = tmp_path / "m.obj"
    p.write_text("\n".join(lines) + "\n")
    r = load_model(p, crs="local").report
    assert r.area_per_class_m2["glass"] == pytest.approx(600.0)
    assert r.surface_types["material"] == {"WallSurface": 8, "RoofSurface": 2, "GroundSurface": 2}


def test_inference_can_be_switched_off(tmp_path):
    r = load_model(_box_on_ground(tmp_path), crs="local", rules={"geometry": {"mesh_surfaces_from_normal": False}}).report
    assert r.surfaces_per_rule == {"default": 14} and r.ground_added
    assert r.surface_types == {"default": {"untyped": 14}}


def test_vrml_shape_without_material_is_typed(tmp_path):
    # VRML is Y-up: a 10 m wide, 6 m tall, 8 m deep box; no Material, no names that match a rule
    wrl = """#VRML V2.0 utf8
Shape { geometry IndexedFaceSet { coord Coordinate { point [ 0 0 0, 10 0 0, 10 0 -8, 0 0 -8, 0 6 0, 10 6 0, 10 6 -8, 0 6 -8 ] }
  coordIndex [ 0 1 5 4 -1, 1 2 6 5 -1, 2 3 7 6 -1, 3 0 4 7 -1, 4 5 6 7 -1, 0 3 2 1 -1 ] } }
"""
    p = tmp_path / "box.wrl"
    p.write_text(wrl)
    r = load_model(p, crs="local").report
    assert r.area_per_class_m2["stone"] == pytest.approx(216.0)
    assert r.surface_types["normal-inferred"]["WallSurface"] == 4  # VRML quads stay polygons


@pytest.mark.parametrize("cs, wall, flat", [(COARSE, "building", {"building", "ground"}), (FINE, "stone", {"others"})])
def test_other_class_sets(tmp_path, cs, wall, flat):
    m = load_model(_box_on_ground(tmp_path), crs="local", class_set=cs.name)
    s = m.scene
    assert s.class_set == cs
    nz = _normals_z(s)
    assert set(s.face_class[np.abs(nz) < 0.5].tolist()) == {cs.id(wall)}
    assert {cs.names[c] for c in s.face_class[np.abs(nz) >= 0.5].tolist()} == flat
    if cs is COARSE:  # roof and bottom are building, the terrain is ground
        assert m.report.area_per_class_m2["ground"] == pytest.approx(1600.0)
        assert m.report.area_per_class_m2["building"] == pytest.approx(216.0 + 160.0)


def _bare_obj_of(scene, path: Path, model_only: bool = True) -> Path:
    keep = scene.face_object >= 0 if model_only else np.ones(scene.n_faces, bool)
    F = scene.faces[keep]
    used = np.unique(F)
    remap = np.full(len(scene.vertices_m), -1)
    remap[used] = np.arange(len(used))
    return _obj(path, scene.to_model(scene.vertices_m[used]), remap[F])


def test_synthetic_city_obj_without_mtl(tmp_path):
    """A synthetic street city written by ``export.save_obj`` with its materials stripped
    (no mtllib / usemtl / group names): every wall stone, roofs and ground others, the
    city's ground kept as its terrain."""
    city = make_city("street", 0)
    p, bare = bare_obj(city.model, tmp_path)
    m = load_model(bare, crs="local")
    r = m.report
    assert not r.ground_added
    assert r.area_per_class_m2["glass"] == 0 and r.area_per_class_m2["metal"] == 0
    # the original model's vertical faces (walls, whatever their material) are the stone area
    src = city.model
    nz0 = _normals_z(src)
    a0 = src.face_areas_m2()
    assert r.area_per_class_m2["stone"] == pytest.approx(a0[np.abs(nz0) < 0.5].sum(), rel=1e-6)
    assert r.area_per_class_m2["others"] == pytest.approx(a0[np.abs(nz0) >= 0.5].sum(), rel=1e-6)
    assert r.surface_types["normal-inferred"]["TINRelief"] == 2  # the ground plane's two triangles
    # with materials (the MTL) the same file keeps its classes
    withmtl = load_model(p, crs="local").report.area_per_class_m2
    assert withmtl["glass"] == pytest.approx(src.area_per_class_m2()["glass"], rel=1e-6)


def test_zurich_lod2_walls_stone_from_semantics_and_from_normals(tmp_path):
    """The shared Zurich LoD2 model: walls stone by their semantics; the same geometry as a bare
    OBJ (no semantics): walls stone by their normals, within a few % of the area."""
    z = load_model(data_path("citymodels", "zurich_subset_lod2.city.json"))
    rz = z.report
    assert rz.surface_types["semantic"]["WallSurface"] == 1340
    assert rz.area_per_class_m2["stone"] > 0.6 * (rz.area_per_class_m2["stone"] + rz.area_per_class_m2["others"])
    s = z.scene
    walls_by_semantics = rz.area_per_class_m2["stone"]
    bare = _bare_obj_of(s, tmp_path / "zurich.obj")
    o = load_model(bare, crs="EPSG:2056")
    ro = o.report
    assert ro.ground_added  # Zurich LoD2 has no terrain: the TIN is added as for the CityJSON
    assert set(ro.surface_types) == {"normal-inferred"}
    assert ro.area_per_class_m2["stone"] == pytest.approx(walls_by_semantics, rel=0.03)
    assert ro.area_per_class_m2["glass"] == ro.area_per_class_m2["metal"] == 0


def test_types_from_normals_and_terrain_finder_directly():
    n = np.array([[0, 0, 1.0], [1, 0, 0], [0, 0, -1.0], [0.0, 0.6, 0.8]])
    assert types_from_normals(n, 0.5).tolist() == [1, 2, 3, 1]
    # two up-facing quads: a ground at z=0 spanning 0..100, a roof at z=20 spanning 40..60
    pts = np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0],
                    [40, 40, 20], [60, 40, 20], [60, 60, 20], [40, 60, 20]], float)
    vstart, vcount = np.array([0, 4]), np.array([4, 4])
    terr, covers = find_mesh_terrain(pts, vstart, vcount, np.array([[0, 0, 1.0], [0, 0, 1.0]]), np.array([True, True]))
    assert terr.tolist() == [True, False] and covers
    terr, covers = find_mesh_terrain(pts, vstart, vcount, np.array([[0, 0, 1.0], [0, 0, 1.0]]), np.array([False, True]))
    assert terr.tolist() == [False, False] and not covers
