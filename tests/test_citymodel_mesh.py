"""OBJ+MTL, glTF and PLY through trimesh: classes from material and node names."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from semvps.classes import FOLIAGE, GLASS, MATERIALS, METAL, OTHERS, STONE
from semvps.citymodel.load import ModelError, load_model

MTL = """# materials named after the classes
newmtl stone
Kd 0.0 0.0 1.0
newmtl glass
Kd 0.0 1.0 0.0
newmtl metal
Kd 1.0 0.65 0.0
newmtl foliage
Kd 1.0 1.0 0.0
newmtl Facade_Tex
Kd 1 1 1
map_Kd tex/facade.jpg
"""

# five unit squares side by side at x = 0..5 (z up), one per material
OBJ = """mtllib city.mtl
o block
v 0 0 0
v 1 0 0
v 1 0 1
v 0 0 1
v 2 0 0
v 2 0 1
v 3 0 0
v 3 0 1
v 4 0 0
v 4 0 1
v 5 0 0
v 5 0 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
g wall
usemtl stone
f 1 2 3 4
g window
usemtl glass
f 2 5 6 3
g rail
usemtl metal
f 5 7 8 6
g hedge
usemtl foliage
f 7 9 10 8
g textured
usemtl Facade_Tex
f 9/1 11/2 12/3 10/4
"""


def _write_obj(folder, twin=True):
    (folder / "tex").mkdir()
    Image.new("RGB", (8, 8), (200, 200, 200)).save(folder / "tex" / "facade.jpg")
    if twin:
        lab = np.zeros((8, 8, 3), np.uint8)
        lab[:] = MATERIALS.colors_rgb[GLASS]
        Image.fromarray(lab).save(folder / "tex" / "facade.labels.png")
    (folder / "city.mtl").write_text(MTL)
    p = folder / "city.obj"
    p.write_text(OBJ)
    return p


def test_obj_material_names_are_classes(tmp_path):
    p = _write_obj(tmp_path, twin=False)
    m = load_model(p, crs="EPSG:2326")
    s = m.scene
    model = s.face_object >= 0
    c = (s.triangles_m()[model].mean(axis=1) + s.origin_m)[:, 0]
    expect = np.array([STONE, GLASS, METAL, FOLIAGE, STONE])[np.floor(c).astype(int)]  # Facade_Tex -> "facade" rule
    assert np.array_equal(s.face_class[model], expect)
    assert m.report.triangles == 10 and m.report.ground_added
    ground = s.face_class[~model]
    assert len(ground) >= 2 and (ground == OTHERS).all()  # the added ground (a TIN through the base points)


def test_obj_label_texture_twin(tmp_path):
    p = _write_obj(tmp_path, twin=True)
    m = load_model(p, crs="local")
    s, r = m.scene, m.report
    assert r.surfaces_per_rule["label-texture"] == 2  # the two triangles of the textured square
    tex = s.face_texture >= 0
    assert tex.sum() == 2 and set(s.face_class[tex].tolist()) == {GLASS}
    assert s.crs is None and r.bbox_wgs84 is None


def test_gltf_node_names_and_y_up(tmp_path):
    sc = trimesh.Scene()
    box = trimesh.creation.box(extents=(2, 4, 6))  # glTF y-up: 4 m tall
    sc.add_geometry(box, node_name="Steel_Frame", geom_name="Steel_Frame")
    tree = trimesh.creation.icosphere(radius=1.0)
    sc.add_geometry(tree, node_name="Tree_01", geom_name="Tree_01", transform=trimesh.transformations.translation_matrix([10, 0, 0]))
    p = tmp_path / "m.glb"
    sc.export(p)
    m = load_model(p, crs="local")
    s = m.scene
    names = m.report.object_ids
    for oid, cls in (("Steel_Frame", METAL), ("Tree_01", FOLIAGE)):
        f = s.face_object == names.index(oid)
        assert f.any() and set(s.face_class[f].tolist()) == {cls}
    f = s.face_object == names.index("Steel_Frame")
    z = s.triangles_m()[f][..., 2]
    assert np.ptp(z) == pytest.approx(4.0)  # glTF y (4 m) became model z


def test_ply_untyped_box_is_typed_from_normals(tmp_path):
    """A mesh without materials or semantics: its 12 triangles are walls (8), roof (2) and ground (2) by their normals."""
    p = tmp_path / "part.ply"
    trimesh.creation.box().export(p)
    m = load_model(p, crs="EPSG:2326")
    assert m.report.unlabelled_surfaces == 0
    assert m.report.surfaces_per_rule == {"inferred:WallSurface": 8, "inferred:RoofSurface": 2, "inferred:GroundSurface": 2}


def test_ply_box_without_normal_typing_is_default(tmp_path):
    p = tmp_path / "part.ply"
    trimesh.creation.box().export(p)
    m = load_model(p, crs="EPSG:2326", rules={"geometry": {"mesh_surfaces_from_normal": False}})
    assert m.report.unlabelled_surfaces == 12 and m.report.surfaces_per_rule == {"default": 12}


def test_mesh_without_crs_needs_one(tmp_path):
    p = _write_obj(tmp_path)
    with pytest.raises(ModelError, match="city.obj.*no CRS.*crs="):
        load_model(p)


def test_broken_obj_is_a_model_error(tmp_path):
    p = tmp_path / "bad.glb"
    p.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(ModelError, match="bad.glb"):
        load_model(p, crs="local")
