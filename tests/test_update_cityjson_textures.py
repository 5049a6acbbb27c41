"""CityJSON output of sub-surface changes (issue 23, item 2): a partly changed surface gets a
label texture (PNG, ``vertices-texture`` UVs, a ``semvps-labels`` texture theme) and the rest
of the document stays as it was; read back (semvps' CityJSON reader, cast rays) the changed
part has the new class and the rest the old; an ordinary photo texture stays a photo."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from PIL import Image

import semvps
from semvps.citymodel.labels import load_rules
from semvps.classes import GLASS, STONE
from semvps.render import RayCaster
from semvps.update.decide import Change
from semvps.update.split import split_faces, wall_faces
from semvps.update.textures import class_areas_m2
from semvps.update.write import THEME, write_cityjson

from test_update_textures import _in_cells

SCALE = 0.001
TRANSLATE = [836000.0, 818000.0, 0.0]
LX, LY, LZ = 8.0, 6.0, 5.0  # the building: x in [0, 8], y in [0, 6], z in [0, 5] (m, from TRANSLATE)
SOUTH, EAST, NORTH, WEST = 2, 3, 4, 5  # surface indices in the shell

#: the CityJSON 2.0 schema's texture object and a Solid's texture values (appearance.schema.json,
#: geomprimitives.schema.json of cityjson/specs): an independent check of the layout
TEXTURE_SCHEMA = {"type": "object", "properties": {"type": {"enum": ["PNG", "JPG"]}, "image": {"type": "string"},
                                                    "wrapMode": {"enum": ["none", "wrap", "mirror", "clamp", "border"]},
                                                    "textureType": {"enum": ["unknown", "specific", "typical"]}},
                  "required": ["type", "image"], "additionalProperties": False}
SOLID_TEXTURE_VALUES_SCHEMA = {"type": "array", "items": {"type": "array", "items": {"type": "array", "items": {
    "type": "array", "items": {"type": ["integer", "null"]}}}}}


def _building() -> dict:
    """One Building, an LoD2 Solid (ground, roof, four walls with ids), semantics, a material
    theme and an ordinary photo texture (theme ``photos``) on the east wall."""
    pts = [(0, 0, 0), (LX, 0, 0), (LX, LY, 0), (0, LY, 0), (0, 0, LZ), (LX, 0, LZ), (LX, LY, LZ), (0, LY, LZ)]
    shell = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    sem = [{"type": "GroundSurface"}, {"type": "RoofSurface"}] + [{"type": "WallSurface", "identifier": f"wall-{n}"}
                                                                  for n in ("south", "east", "north", "west")]
    tex = [[[None]] for _ in shell]
    tex[EAST] = [[0, 0, 1, 2, 3]]
    return {"type": "CityJSON", "version": "2.0", "transform": {"scale": [SCALE] * 3, "translate": TRANSLATE},
            "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/2326"},
            "CityObjects": {"bldg-1": {"type": "Building", "attributes": {"yearOfConstruction": 1962}, "geometry": [{
                "type": "Solid", "lod": "2.2", "boundaries": [shell],
                "semantics": {"surfaces": sem, "values": [[0, 1, 2, 3, 4, 5]]},
                "material": {"colours": {"values": [[0, 0, 0, 0, 0, 0]]}},
                "texture": {"photos": {"values": [tex]}}}]}},
            "appearance": {"materials": [{"name": "beige", "diffuseColor": [0.9, 0.85, 0.7]}],
                           "textures": [{"type": "PNG", "image": "photo_east.png"}],
                           "vertices-texture": [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]},
            "vertices": [[round(x / SCALE), round(y / SCALE), round(z / SCALE)] for x, y, z in pts]}


@pytest.fixture
def model(tmp_path):
    """(source path, input document, its scene): the photo is the glass colour of the palette,
    so that read as labels it would make the east wall glass."""
    src = tmp_path / "in" / "bldg.city.json"
    src.parent.mkdir()
    doc = _building()
    src.write_text(json.dumps(doc))
    Image.new("RGB", (16, 16), tuple(int(c) for c in load_rules().class_set.colors_rgb[GLASS])).save(src.parent / "photo_east.png")
    return src, doc, semvps.load_scene(src)


def _changes(cs, faces, old, new="glass") -> list[Change]:
    return [Change(int(f), 0, old, new, 0.9, 0.1, [0, 1], [], {new: 2.0}, 100, 0.0) for f in faces]


def _wall_faces(scene, axis: int, value_m: float) -> np.ndarray:
    """The scene's faces on the wall plane ``model[axis] = TRANSLATE[axis] + value_m``."""
    tri = scene.to_model(scene.triangles_m())
    return np.flatnonzero((np.abs(tri[:, :, axis] - TRANSLATE[axis] - value_m) < 1e-6).all(1) & (scene.face_object >= 0))


def _check_structure(doc: dict, folder) -> None:
    """Every texture and UV index in range, texture values nested as the boundaries (one entry
    per ring: [texture, one UV per ring vertex] or [null]), material values in range, images present."""
    jsonschema = pytest.importorskip("jsonschema")
    app = doc["appearance"]
    texs, vts, mats = app.get("textures", []), app.get("vertices-texture", []), app.get("materials", [])
    for t in texs:
        jsonschema.validate(t, TEXTURE_SCHEMA)
        assert (folder / t["image"]).is_file()
    assert all(len(uv) == 2 and all(isinstance(x, float | int) for x in uv) for uv in vts)
    for o in doc["CityObjects"].values():
        for g in o.get("geometry", []):
            assert g["type"] == "Solid"
            shells = g["boundaries"]
            for theme in g.get("texture", {}).values():
                jsonschema.validate(theme["values"], SOLID_TEXTURE_VALUES_SCHEMA)
                assert len(theme["values"]) == len(shells)
                for tsh, sh in zip(theme["values"], shells):
                    assert len(tsh) == len(sh)
                    for tsurf, surf in zip(tsh, sh):
                        assert len(tsurf) == len(surf)
                        for tr, ring in zip(tsurf, surf):
                            if tr == [None]:
                                continue
                            assert len(tr) == len(ring) + 1 and 0 <= tr[0] < len(texs)
                            assert all(type(i) is int and 0 <= i < len(vts) for i in tr[1:])
            for theme in g.get("material", {}).values():
                assert [len(v) for v in theme["values"]] == [len(sh) for sh in shells]
                assert all(v is None or 0 <= v < len(mats) for sh in theme["values"] for v in sh)
            sem = g["semantics"]
            assert all(0 <= v < len(sem["surfaces"]) for sh in sem["values"] for v in sh)


def _labels_on_wall(scene, y_m: float, x_m: np.ndarray, z_m: np.ndarray) -> np.ndarray:
    """The class semvps sees at (x, z) on the wall y = ``y_m`` (model offsets from TRANSLATE), by
    casting rays from 1 m outside it (the -y side) straight at it."""
    p = np.stack([x_m, np.full_like(x_m, y_m - 1.0), z_m], 1) + TRANSLATE
    with RayCaster(scene) as rc:
        return rc.cast_labels(scene.to_local(p), np.tile([0.0, 1.0, 0.0], (len(p), 1)))


def test_a_partly_changed_wall_gets_a_label_texture_and_the_rest_stays(model, tmp_path):
    src, doc, scene = model
    assert scene.face_texture is None  # the photo is no label texture: the east wall reads stone
    east = _wall_faces(scene, 0, LX)
    assert len(east) == 2 and set(scene.face_class[east].tolist()) == {STONE}
    cells, parent = split_faces(scene, 1.5, wall_faces(scene))
    south = _wall_faces(scene, 1, 0.0)
    c = scene.to_model(cells.triangles_m()).mean(1) - TRANSLATE
    patch = np.flatnonzero(np.isin(parent, south) & (c[:, 0] < 3.1) & (c[:, 2] < 2.2))
    assert 0 < len(patch) < 0.3 * np.isin(parent, south).sum()
    out = tmp_path / "out" / "bldg.city.json"
    ch = _changes(cells.class_set, patch, "stone")
    info = write_cityjson(src, scene, ch, out, cells=cells, parent=parent, texel_m=0.1)
    assert info["surfaces_changed"] == 0 and info["faces_not_written"] == []  # under half: no relabel
    (t,) = info["surfaces_textured"]
    assert (t["object"], t["geometry"], t["surface"], t["texture"]) == ("bldg-1", 0, SOUTH, 1)
    assert t["image"] == "bldg.city.stone_tex_0.labels.png" and t["classes"] == ["stone", "glass"]
    assert t["changed_area_m2"] == pytest.approx(cells.face_areas_m2()[patch].sum(), rel=0.05)
    assert all(x.surface == {"object": "bldg-1", "geometry": 0, "surface": SOUTH} for x in ch)
    new = json.loads(out.read_text())
    _check_structure(new, out.parent)
    # everything but the appearance of the south wall is the input's, byte for byte
    g0, g1 = doc["CityObjects"]["bldg-1"]["geometry"][0], new["CityObjects"]["bldg-1"]["geometry"][0]
    for k in ("vertices", "transform", "metadata", "version", "type"):
        assert json.dumps(new[k]) == json.dumps(doc[k])
    assert list(new["CityObjects"]) == ["bldg-1"] and new["CityObjects"]["bldg-1"]["attributes"] == {"yearOfConstruction": 1962}
    assert json.dumps(g1["boundaries"]) == json.dumps(g0["boundaries"]) and g1["lod"] == g0["lod"]
    assert json.dumps(g1["semantics"]) == json.dumps(g0["semantics"])
    assert g1["material"]["colours"] == g0["material"]["colours"] and g1["texture"]["photos"] == g0["texture"]["photos"]
    assert list(g1["texture"]) == [THEME, "photos"]
    app0, app1 = doc["appearance"], new["appearance"]
    assert app1["materials"] == app0["materials"] and len(app1["textures"]) == 2
    # the photo's entry as it was, its path relative to the output's folder (written elsewhere)
    assert app1["textures"][0] == {**app0["textures"][0], "image": "../in/photo_east.png"}
    assert (out.parent / app1["textures"][0]["image"]).resolve() == (src.parent / "photo_east.png").resolve()
    assert app1["vertices-texture"][:4] == app0["vertices-texture"]
    assert app1["textures"][1] == {"type": "PNG", "image": t["image"], "wrapMode": "none", "textureType": "specific"}
    mine = g1["texture"][THEME]["values"][0]
    assert mine[EAST] == g0["texture"]["photos"]["values"][0][EAST]  # the photo, as it was
    assert all(mine[s] == [[None]] for s in (0, 1, NORTH, WEST))
    (ring,) = mine[SOUTH]
    assert ring[0] == 1 and len(ring) == 5
    # the UVs are the wall's planar map: u along x, v up, inside the image
    uv = np.array([app1["vertices-texture"][i] for i in ring[1:]])
    xz = np.array([[0, 0], [LX, 0], [LX, LZ], [0, LZ]], float)
    assert np.all((uv > 0) & (uv < 1))
    A = np.linalg.lstsq(np.c_[xz, np.ones(4)], uv, rcond=None)[0]
    assert np.allclose(np.c_[xz, np.ones(4)] @ A, uv, atol=1e-6) and A[1, 0] == pytest.approx(0) and A[0, 1] == pytest.approx(0)
    h, w = t["shape_px"]
    assert A[0, 0] * w * 0.1 == pytest.approx(1.0) and A[1, 1] * h * 0.1 == pytest.approx(1.0)
    # read back: the changed cells glass, the rest of the wall stone; the photo wall still stone
    back = semvps.load_scene(out)
    assert back.n_faces == scene.n_faces and len(back.label_textures) == 1
    assert set(back.face_class[_wall_faces(back, 0, LX)].tolist()) == {STONE}
    X, Z = np.meshgrid(np.linspace(0.05, LX - 0.05, 80), np.linspace(0.05, LZ - 0.05, 50))
    lab = _labels_on_wall(back, 0.0, X.ravel(), Z.ravel())
    depth = _in_cells(np.stack([X.ravel(), Z.ravel()], 1), (scene.to_model(cells.triangles_m()[patch]) - TRANSLATE)[:, :, [0, 2]])
    inside, outside = depth > 0.15, depth < -0.15  # a texel and a half from the cells' edges
    assert inside.sum() > 100 and outside.sum() > 2000
    assert (lab[inside] == GLASS).all() and (lab[outside] == STONE).all()
    assert class_areas_m2(back)["glass"] == pytest.approx(cells.face_areas_m2()[patch].sum(), rel=0.05)
    assert not list(out.parent.glob(".*.tmp"))


def test_a_wholly_changed_wall_is_relabelled_as_before(model, tmp_path):
    """Both triangles of the north wall changed: its material and semantics, no texture (the
    document is the input's plus exactly that); the whole wall reads glass."""
    src, doc, scene = model
    north = _wall_faces(scene, 1, LY)
    out = tmp_path / "whole.json"
    info = write_cityjson(src, scene, _changes(scene.class_set, north, "stone"), out)
    assert info == {"surfaces_changed": 1, "faces_not_written": []}
    expect = copy.deepcopy(doc)
    g = expect["CityObjects"]["bldg-1"]["geometry"][0]
    g["material"] = {THEME: {"values": [[0, 0, 0, 0, 1, 0]]}, "colours": g["material"]["colours"]}
    g["semantics"]["surfaces"].append({"type": "WallSurface", "identifier": "wall-north", "semvps_class": "glass",
                                       "semvps_previous_class": "stone"})
    g["semantics"]["values"] = [[0, 1, 2, 3, 6, 5]]
    rgb = np.asarray(scene.class_set.colors_rgb[GLASS]) / 255.0
    expect["appearance"]["materials"].append({"name": "glass", "diffuseColor": [round(float(v), 4) for v in rgb]})
    expect["appearance"]["textures"][0]["image"] = "in/photo_east.png"  # written one folder up
    assert json.loads(out.read_text()) == expect
    assert not list(tmp_path.glob("*.png"))
    back = semvps.load_scene(out)
    assert set(back.face_class[_wall_faces(back, 1, LY)].tolist()) == {GLASS} and back.face_texture is None


def test_half_a_wall_changed_by_face_is_relabelled_and_textured(model, tmp_path):
    """Face changes (no cells): one of the west wall's two triangles.  At least half changed: the
    wall is relabelled as before, and its texture keeps the other triangle stone."""
    src, doc, scene = model
    west = _wall_faces(scene, 0, 0.0)
    assert len(west) == 2
    out = tmp_path / "face.json"
    info = write_cityjson(src, scene, _changes(scene.class_set, west[:1], "stone"), out)
    assert info["surfaces_changed"] == 1 and [t["surface"] for t in info["surfaces_textured"]] == [WEST]
    new = json.loads(out.read_text())
    _check_structure(new, tmp_path)
    g = new["CityObjects"]["bldg-1"]["geometry"][0]
    assert g["semantics"]["surfaces"][g["semantics"]["values"][0][WEST]]["semvps_class"] == "glass"
    back = semvps.load_scene(out)
    tri = back.to_model(back.triangles_m())
    bw = _wall_faces(back, 0, 0.0)
    key = lambda t: sorted(map(tuple, np.round(t, 4).tolist()))  # noqa: E731
    changed = [f for f in bw if key(tri[f]) == key(scene.to_model(scene.triangles_m()[west[0]]))]
    assert len(changed) == 1
    cen = {f: (tri[f].mean(0) - TRANSLATE) for f in bw}
    # rays along +x from 1 m outside the west wall at each triangle's centroid
    for f in bw:
        p = back.to_local(np.array([[-1.0, cen[f][1], cen[f][2]]]) + TRANSLATE)
        with RayCaster(back) as rc:
            (lab,) = rc.cast_labels(p, np.array([[1.0, 0.0, 0.0]]))
        assert lab == (GLASS if f == changed[0] else STONE)


def test_update_model_cells_written_as_cityjson(tmp_path):
    """The cell path end to end: the box world's south wall re-clad in part, decided per cell,
    written as CityJSON (the input's surfaces, one label texture), the glass area read back."""
    from test_update import K as BOX_K
    from test_update import StubLocalizer, _box_cityjson, frames_at, views_of
    from test_update_accumulate import FAST

    from semvps.citymodel.scene import Scene
    from semvps.update import update_model

    src = tmp_path / "box.json"
    src.write_text(json.dumps(_box_cityjson()))
    model = semvps.load_scene(src)
    fine, fpar = split_faces(model, 0.5, wall_faces(model))
    c = fine.to_model(fine.triangles_m()).mean(1)
    south = _wall_faces(model, 1, 818000.0 - 10.0 - TRANSLATE[1])
    real = fine.face_class.copy()
    real[np.isin(fpar, south) & (c[:, 0] - 836000.0 < -2.5) & (c[:, 2] < 7.5)] = GLASS
    reality = Scene(fine.vertices_m, fine.faces, real, fine.origin_m, fine.crs, fine.class_set, fine.face_object)
    res = update_model(StubLocalizer(model), frames_at(model, reality, views_of("south")), BOX_K, cell_edge_m=1.5,
                       texel_m=0.2, params=FAST)
    assert res.changes
    info = write_cityjson(src, model, res.changes, tmp_path / "u.json", cells=res.cells, parent=res.parent, texel_m=0.2)
    assert info["surfaces_changed"] == 0 and [t["surface"] for t in info["surfaces_textured"]] == [2]
    back = semvps.load_scene(tmp_path / "u.json")
    area = res.cells.face_areas_m2()[[ch.face for ch in res.changes]].sum()
    assert class_areas_m2(back)["glass"] == pytest.approx(area, rel=0.03)
    with pytest.raises(ValueError, match="cells and parent"):
        write_cityjson(src, model, res.changes, tmp_path / "v.json", cells=res.cells)
    with pytest.raises(ValueError, match="texel_m"):
        write_cityjson(src, model, res.changes, tmp_path / "v.json", cells=res.cells, parent=res.parent, texel_m=0)


def test_a_wholly_changed_wall_drops_its_input_label_texture(tmp_path):
    """The east wall's photo has a labelled twin (metal): semvps reads it metal, as an OBJ
    ``map_Kd`` with a twin.  Changed whole to glass, the wall gets a null texture in
    ``semvps-labels`` (the twin would otherwise win over the new material) and reads glass;
    the photo stays in its own theme."""
    from semvps.classes import METAL

    src = tmp_path / "b.json"
    doc = _building()
    doc["appearance"]["textures"][0]["image"] = "facade_east.jpg"
    src.write_text(json.dumps(doc))
    Image.new("RGB", (8, 8), (120, 100, 90)).save(tmp_path / "facade_east.jpg")
    Image.new("RGB", (8, 8), tuple(int(c) for c in load_rules().class_set.colors_rgb[METAL])).save(tmp_path / "facade_east.labels.png")
    scene = semvps.load_scene(src)
    east = _wall_faces(scene, 0, LX)
    assert set(scene.face_class[east].tolist()) == {METAL} and (scene.face_texture[east] >= 0).all()
    out = tmp_path / "u.json"
    info = write_cityjson(src, scene, _changes(scene.class_set, east, "metal"), out)
    assert info == {"surfaces_changed": 1, "faces_not_written": []}
    new = json.loads(out.read_text())
    _check_structure(new, tmp_path)
    g = new["CityObjects"]["bldg-1"]["geometry"][0]
    assert list(g["texture"]) == [THEME, "photos"]
    assert g["texture"]["photos"] == doc["CityObjects"]["bldg-1"]["geometry"][0]["texture"]["photos"]
    assert g["texture"][THEME]["values"] == [[[[None]]] * 6]
    back = semvps.load_scene(out)
    assert set(back.face_class[_wall_faces(back, 0, LX)].tolist()) == {GLASS} and back.face_texture is None
