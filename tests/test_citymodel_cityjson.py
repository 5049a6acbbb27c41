"""CityJSON features on files written by the tests: geometry types, LoD choice, templates,
appearance (materials per theme, textures with labelled twins), CityJSON Lines, tiles, bbox."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from PIL import Image

from semvps.classes import GLASS, MATERIALS, METAL, OTHERS, STONE
from semvps.citymodel.load import ModelError, load_model

from test_citymodel_errors import _doc

X0, Y0 = 92000.0, 437000.0


def _box(x, y, w, d, h, base=0):
    """8 vertices (mm, relative to the transform) and a Solid shell of 6 quads (ground, 4 walls, roof)."""
    v = [[x, y, 0], [x + w, y, 0], [x + w, y + d, 0], [x, y + d, 0], [x, y, h], [x + w, y, h], [x + w, y + d, h], [x, y + d, h]]
    b = base
    shell = [[[b + 0, b + 3, b + 2, b + 1]], [[b + 0, b + 1, b + 5, b + 4]], [[b + 1, b + 2, b + 6, b + 5]], [[b + 2, b + 3, b + 7, b + 6]],
             [[b + 3, b + 0, b + 4, b + 7]], [[b + 4, b + 5, b + 6, b + 7]]]
    return v, shell


SEM = {"surfaces": [{"type": "GroundSurface"}, {"type": "WallSurface"}, {"type": "RoofSurface"}], "values": [[0, 1, 1, 1, 1, 2]]}


def _city(buildings, version="2.0", **extra):
    verts, objs = [], {}
    for i, (x, y, geoms) in enumerate(buildings):
        gl = []
        for lod, w, d, h in geoms:
            v, shell = _box(x, y, w, d, h, len(verts))
            verts.extend(v)
            gl.append({"type": "Solid", "lod": lod, "boundaries": [shell], "semantics": copy.deepcopy(SEM)})
        objs[f"b{i}"] = {"type": "Building", "geometry": gl}
    doc = {"type": "CityJSON", "version": version, "transform": {"scale": [0.001, 0.001, 0.001], "translate": [X0, Y0, 0.0]},
           "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/7415"}, "CityObjects": objs, "vertices": verts}
    doc.update(extra)
    return doc


def _save(tmp_path, doc, name="m.city.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def _area(lw, d, h):
    return {"roof_ground": 2 * lw * d, "walls": 2 * (lw + d) * h}


def test_lod_choice(tmp_path):
    # one building with LoD 1 (10 m tall) and LoD 2.2 (20 m tall) geometries
    p = _save(tmp_path, _city([(0, 0, [(1, 10000, 10000, 10000), ("2.2", 10000, 10000, 20000)])]))
    hi = load_model(p)
    assert hi.report.bbox_model[5] == pytest.approx(20.0) and hi.report.lods == {"2.2": 1}
    lo = load_model(p, lod=1)
    assert lo.report.bbox_model[5] == pytest.approx(10.0) and lo.report.lods == {"1": 1}
    assert load_model(p, lod=2).report.bbox_model[5] == pytest.approx(20.0)  # 2 matches 2.2
    with pytest.raises(ModelError, match="no usable surfaces"):
        load_model(p, lod=3)


def test_semantic_areas(tmp_path):
    p = _save(tmp_path, _city([(0, 0, [("2", 10000, 8000, 12000)])]))
    r = load_model(p).report
    assert r.area_per_class_m2["stone"] == pytest.approx(2 * (10 + 8) * 12)  # walls
    assert r.area_per_class_m2["others"] == pytest.approx(2 * 10 * 8)  # roof + ground
    assert r.semantic_surfaces == {"GroundSurface": 1, "WallSurface": 1, "RoofSurface": 1}
    assert r.surfaces_per_rule == {"semantic:GroundSurface": 1, "semantic:WallSurface": 4, "semantic:RoofSurface": 1}


def test_cityjson_10_numeric_lod_and_no_semantics(tmp_path):
    d = _city([(0, 0, [(2, 10000, 10000, 10000)])], version="1.0")
    for g in d["CityObjects"]["b0"]["geometry"]:
        del g["semantics"]
    d["metadata"] = {"referenceSystem": "urn:ogc:def:crs:EPSG::7415"}
    r = load_model(_save(tmp_path, d)).report
    # no semantics: wall / roof / ground from the normals
    assert r.surfaces_per_rule == {"inferred:GroundSurface": 1, "inferred:WallSurface": 4, "inferred:RoofSurface": 1}
    assert r.area_per_class_m2["stone"] == pytest.approx(400.0)


def test_multisolid_compositesurface_and_hole(tmp_path):
    v1, s1 = _box(0, 0, 5000, 5000, 5000)
    v2, s2 = _box(20000, 0, 5000, 5000, 5000, 8)
    # a 10 x 10 m wall with a 2 x 2 m window (hole + Window surface), CompositeSurface
    base = 16
    wall = [[0, 40000, 0], [10000, 40000, 0], [10000, 40000, 10000], [0, 40000, 10000],
            [4000, 40000, 4000], [4000, 40000, 6000], [6000, 40000, 6000], [6000, 40000, 4000]]
    d = {"type": "CityJSON", "version": "2.0", "transform": {"scale": [0.001] * 3, "translate": [X0, Y0, 0]},
         "metadata": {"referenceSystem": "EPSG:7415"},
         "CityObjects": {
             "ms": {"type": "Building", "geometry": [{"type": "MultiSolid", "lod": "2", "boundaries": [[s1], [s2]],
                                                      "semantics": {"surfaces": [{"type": "WallSurface"}],
                                                                    "values": [[[0] * 6], [[0] * 6]]}}]},
             "w": {"type": "Building", "geometry": [{"type": "CompositeSurface", "lod": "3",
                                                     "boundaries": [[[base + 0, base + 1, base + 2, base + 3],
                                                                     [base + 4, base + 5, base + 6, base + 7]],
                                                                    [[base + 7, base + 6, base + 5, base + 4]]],
                                                     "semantics": {"surfaces": [{"type": "WallSurface"}, {"type": "Window"}],
                                                                   "values": [0, 1]}}]}},
         "vertices": v1 + v2 + wall}
    m = load_model(_save(tmp_path, d))
    r = m.report
    assert r.area_per_class_m2["glass"] == pytest.approx(4.0)
    assert r.area_per_class_m2["stone"] == pytest.approx(2 * 6 * 25 + 100 - 4)
    assert r.objects == 2


def test_geometry_template(tmp_path):
    d = _doc()
    m = load_model(_save(tmp_path, d))
    s = m.scene
    tree = s.face_object == m.report.object_ids.index("tree")
    t = s.triangles_m()[tree] + s.origin_m
    # template (0,0,0),(1,0,0),(0,1,3),(-1,0,0) scaled by 2 at reference vertex 8 = (92030, 437030, 0)
    assert np.allclose(t.reshape(-1, 3).min(0), [X0 + 30 - 2, Y0 + 30, 0])
    assert np.allclose(t.reshape(-1, 3).max(0), [X0 + 30 + 2, Y0 + 30 + 2, 6])
    assert set(s.face_class[tree].tolist()) == {MATERIALS.id("foliage")}  # object type SolitaryVegetationObject


def test_material_theme_and_names(tmp_path):
    d = _doc()
    # material names: roof_tiles -> stone ('tile'), Metal_Panel -> metal: names win over semantics
    m = load_model(_save(tmp_path, d))
    s = m.scene
    b = s.face_object == m.report.object_ids.index("b1")
    c = s.triangles_m()[b].mean(axis=1)
    vertical = np.abs(np.cross(s.triangles_m()[b][:, 1] - s.triangles_m()[b][:, 0],
                               s.triangles_m()[b][:, 2] - s.triangles_m()[b][:, 0])[:, 2]) < 1e-9
    assert set(s.face_class[b][vertical].tolist()) == {METAL}
    assert set(s.face_class[b][~vertical].tolist()) == {STONE}
    # a second theme chosen through the rules
    d["CityObjects"]["b1-0"]["geometry"][0]["material"]["other"] = {"values": [[1, 0, 0, 0, 0, 1]]}
    m2 = load_model(_save(tmp_path, d), rules={"appearance": {"theme": "other"}})
    b2 = m2.scene.face_object == m2.report.object_ids.index("b1")
    assert set(m2.scene.face_class[b2][vertical].tolist()) == {STONE}
    assert c.shape[0] == b.sum()


def test_texture_twin_labels(tmp_path):
    d = _doc()
    d["appearance"]["textures"] = [{"type": "PNG", "image": "tex/wall.png"}]
    (tmp_path / "tex").mkdir()
    Image.new("RGB", (4, 4), (90, 90, 90)).save(tmp_path / "tex" / "wall.png")
    lab = np.zeros((4, 4, 3), np.uint8)
    lab[:, :2] = MATERIALS.colors_rgb[GLASS]  # left half glass
    lab[:, 2:] = (255, 255, 255)  # right half unlabelled (void): the face keeps its rules class
    Image.fromarray(lab).save(tmp_path / "tex" / "wall.labels.png")
    m = load_model(_save(tmp_path, d))
    s, r = m.scene, m.report
    assert r.label_textures == [str(tmp_path / "tex" / "wall.labels.png")]
    assert r.surfaces_per_rule["label-texture"] == 1
    tex = s.face_texture >= 0
    assert tex.sum() == 2
    # UVs (0,0),(1,0),(1,1),(0,1) on the south wall (0,1,5,4): u runs along +x
    x = (s.triangles_m()[tex].mean(axis=1) + s.origin_m)[:, 0] - X0
    uvc = s.face_uv[tex].mean(axis=1)
    assert np.allclose(uvc[:, 0], x / 10.0, atol=1e-6)
    cls = s.face_class[tex]
    assert cls[uvc[:, 0] < 0.5].tolist() == [GLASS] and cls[uvc[:, 0] > 0.5].tolist() == [METAL]  # void -> Metal_Panel


def test_cityjson_lines(tmp_path):
    header = {"type": "CityJSON", "version": "2.0", "transform": {"scale": [0.001] * 3, "translate": [X0, Y0, 0]},
              "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/7415"}, "CityObjects": {}, "vertices": []}
    lines = [json.dumps(header)]
    for i in range(3):
        v, shell = _box(i * 20000, 0, 10000, 10000, 5000)
        f = {"type": "CityJSONFeature", "id": f"f{i}", "CityObjects": {f"f{i}": {"type": "Building", "geometry": [
            {"type": "Solid", "lod": "2", "boundaries": [shell], "semantics": copy.deepcopy(SEM)}]}}, "vertices": v}
        lines.append(json.dumps(f))
    lines.append("{broken")
    p = tmp_path / "m.city.jsonl"
    p.write_text("\n".join(lines) + "\n")
    r = load_model(p).report
    assert r.objects == 3 and r.triangles == 36
    assert r.warning_counts == {"malformed": 1} and "line 5" in r.warnings[0]


def test_tiles_folder_common_origin_and_bbox(tmp_path):
    tiles = tmp_path / "tiles"
    tiles.mkdir()
    _save(tiles, _city([(0, 0, [("2", 10000, 10000, 10000)])]), "a.city.json")
    _save(tiles, _city([(500000, 300000, [("2", 10000, 10000, 10000)]), (0, 50000, [("2", 10000, 10000, 5000)])]), "b.city.json")
    (tiles / "readme.txt").write_text("not a model")
    m = load_model(tiles)
    s, r = m.scene, m.report
    assert len(r.files) == 2 and r.objects == 3
    assert r.object_ids[:1] == ["a.city.json:b0"]
    assert s.origin_m[0] % 100 == 0
    lo = np.array(r.bbox_model[:3])
    assert np.allclose(lo, [X0, Y0, 0])
    assert r.bbox_model[3] == pytest.approx(X0 + 510)
    # bbox filter in model coordinates: keep only the objects near the origin tile
    f = load_model(tiles, bbox_m=(X0 - 1, Y0 - 1, X0 + 100, Y0 + 100))
    assert f.report.objects == 2 and f.report.bbox_model[3] == pytest.approx(X0 + 10)
    # a tile in another CRS is refused
    d = _city([(0, 0, [("2", 10000, 10000, 10000)])])
    d["metadata"]["referenceSystem"] = "EPSG:2056"
    _save(tiles, d, "c.city.json")
    with pytest.raises(ModelError, match="c.city.json.*EPSG:2056.*differs"):
        load_model(tiles)


def test_closure_surface_skipped_and_void(tmp_path):
    d = _city([(0, 0, [("2", 10000, 10000, 10000)])])
    d["CityObjects"]["b0"]["geometry"][0]["semantics"] = {
        "surfaces": [{"type": "GroundSurface"}, {"type": "ClosureSurface"}, {"type": "RoofSurface"}], "values": [[0, 1, 1, 1, 1, 2]]}
    r = load_model(_save(tmp_path, d)).report
    assert r.skipped_surfaces == 4 and r.area_per_class_m2["stone"] == 0
    r2 = load_model(_save(tmp_path, d), rules={"semantics": {"ClosureSurface": "void"}}).report
    assert r2.skipped_surfaces == 0 and r2.area_per_class_m2["void"] == pytest.approx(400.0)


def test_model_error_is_a_value_error():
    assert issubclass(ModelError, ValueError)
    assert OTHERS == 5
