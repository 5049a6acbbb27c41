"""Class compatibility between model and query (semvps.classcompat), the class sets as data
(semvps.classes) and their palette mappings (semvps.segment.mappings)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from semvps.classcompat import (ClassCompatibilityError, model_class_area_m2, remap_scene, resolve_classes,
                                resolve_for_scene)
from semvps.classes import (CLASS_SETS, COARSE, FINE, FOLIAGE, GLASS, MATERIALS, METAL, OTHERS, SKY, STONE, VOID,
                            class_set_lut, convert_labels, get_class_set)
from semvps.citymodel.scene import Scene
from semvps.segment.mappings import preset

from conftest import box_scene

LOD2 = {"stone": 900.0, "others": 5000.0}  # walls and ground only: no glass, metal, trees
FULL = {"stone": 10.0, "glass": 10.0, "metal": 10.0, "foliage": 10.0, "others": 10.0}


def _query(*rows):
    return np.array(rows, np.uint8)


def _names(ids, cs=MATERIALS):
    return [cs.names[i] if i != VOID else "void" for i in np.asarray(ids).ravel().tolist()]


def test_model_without_glass_and_foliage():
    q = _query([SKY, SKY, GLASS, METAL], [STONE, FOLIAGE, OTHERS, VOID])
    r = resolve_classes(LOD2, q, MATERIALS)
    assert r.classes_used == ("sky", "stone", "others")
    assert _names(r.apply(q)) == ["sky", "sky", "stone", "stone", "stone", "void", "others", "void"]
    assert r.warnings == (
        "the model has no glass: query glass is matched as stone (the model's facade class)",
        "the model has no metal: query metal is matched as stone (the model's facade class)",
        "the model has no foliage: query foliage is void (not matched)",
    )
    assert r.query_merged == {"glass": "stone", "metal": "stone", "foliage": "void"}
    assert not r.identity
    assert r.mapping.shape == (256,) and r.mapping.dtype == np.uint8 and r.mapping[VOID] == VOID
    # the model side: it has only stone and others, both matched as themselves
    assert r.model_mapping[STONE] == STONE and r.model_mapping[OTHERS] == OTHERS


def test_facade_merges_into_the_dominant_facade_class_by_area():
    area = {"stone": 50.0, "glass": 400.0, "others": 1000.0}
    q = _query([STONE, GLASS, METAL])
    r = resolve_classes(area, q, MATERIALS)
    assert _names(r.apply(q)) == ["stone", "glass", "glass"]  # metal -> glass, the model's largest facade class
    assert r.warnings == ("the model has no metal: query metal is matched as glass (the model's facade class)",)


def test_warnings_only_for_classes_in_the_query():
    r = resolve_classes(LOD2, _query([SKY, STONE, OTHERS]), MATERIALS)
    assert r.warnings == () and r.query_merged == {"glass": "stone", "metal": "stone", "foliage": "void"}
    assert r.mapping[GLASS] == STONE and r.mapping[FOLIAGE] == VOID  # the LUT covers every class


def test_query_source_without_glass_renders_model_glass_as_stone():
    """Cityscapes has no glass class: the model's glass is rendered as stone."""
    cs_out = preset("cityscapes", MATERIALS).output_classes(MATERIALS)
    assert GLASS not in cs_out and {SKY, STONE, METAL, FOLIAGE, OTHERS} <= cs_out
    q = _query([SKY, STONE, FOLIAGE, OTHERS])
    r = resolve_classes({"stone": 100.0, "glass": 300.0, "foliage": 50.0, "others": 900.0}, q, MATERIALS, query_classes=cs_out)
    assert r.model_mapping[GLASS] == STONE and r.model_mapping[STONE] == STONE and r.model_mapping[FOLIAGE] == FOLIAGE
    assert "glass" not in r.classes_used and "foliage" in r.classes_used
    assert r.model_merged["glass"] == "stone"
    assert "the query has no glass: model glass is rendered as stone (the query's facade class)" in r.warnings
    img = np.array([[GLASS, STONE, VOID, SKY]], np.uint8)
    assert _names(r.apply_model(img)) == ["stone", "stone", "void", "sky"]


def test_query_source_without_foliage_renders_model_foliage_void():
    q = _query([SKY, STONE, OTHERS])
    r = resolve_classes(FULL, q, MATERIALS, query_classes=["sky", "stone", "glass", "metal", "others"])
    assert r.model_mapping[FOLIAGE] == VOID
    assert r.warnings == ("the query has no foliage: model foliage is rendered as void (not matched)",)


def test_no_class_in_common_but_sky_is_an_error_naming_both_class_sets():
    with pytest.raises(ClassCompatibilityError,
                       match=r"model \(class set 'materials'.*others.*query \(class set 'materials'.*foliage"
                             r".*no class in common except sky"):
        resolve_classes({"others": 100.0}, _query([SKY, FOLIAGE]), MATERIALS)
    with pytest.raises(ValueError):  # a ValueError subclass
        resolve_classes({"foliage": 100.0}, _query([SKY, OTHERS]), MATERIALS, query_classes=["sky", "others"])
    with pytest.raises(ClassCompatibilityError, match="class set 'coarse'"):
        resolve_classes({"glass": 10.0}, _query([0, 2]), MATERIALS, query_class_set=COARSE)  # coarse vegetation


def test_fully_labelled_model_is_untouched():
    rng = np.random.default_rng(0)
    q = rng.integers(0, 6, (60, 80)).astype(np.uint8)
    q[:5] = VOID
    r = resolve_classes(FULL, q, MATERIALS)
    assert r.identity and r.warnings == () and r.query_merged == {} and r.model_merged == {}
    assert r.classes_used == MATERIALS.names
    assert np.array_equal(r.apply(q), q)
    assert r.to_json()["classes_used"] == list(MATERIALS.names)


def test_tiny_areas_count_as_absent():
    r = resolve_classes({"stone": 100.0, "glass": 0.2, "others": 100.0}, _query([GLASS, STONE]), MATERIALS)
    assert r.mapping[GLASS] == STONE
    r = resolve_classes({"stone": 100.0, "glass": 0.2, "others": 100.0}, _query([GLASS, STONE]), MATERIALS, min_area_m2=0.1)
    assert r.mapping[GLASS] == GLASS


def test_fine_set_merges_facade_materials():
    area = {"concrete": 500.0, "brick": 200.0, "others": 1000.0}
    q = np.array([[FINE.id(n) for n in ("sky", "stone", "wood", "glass", "brick", "foliage")]], np.uint8)
    r = resolve_classes(area, q, FINE)
    assert _names(r.apply(q), FINE) == ["sky", "concrete", "concrete", "concrete", "brick", "void"]


def test_query_in_another_class_set_is_converted():
    q = np.array([[COARSE.id(n) for n in ("sky", "building", "vegetation", "ground")]], np.uint8)
    r = resolve_classes(LOD2, q, MATERIALS, query_class_set=COARSE)
    assert _names(r.apply(q)) == ["sky", "stone", "void", "others"]
    assert r.warnings == ("the model has no foliage: query vegetation is void (not matched)",)


def test_bad_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="not in class set"):
        resolve_classes({"brick": 1.0}, _query([0]), MATERIALS)
    with pytest.raises(ValueError, match="uint8"):
        resolve_classes(LOD2, np.zeros((2, 2), np.int32), MATERIALS)
    with pytest.raises(ValueError, match="values \\[7\\]"):
        resolve_classes(LOD2, _query([7]), MATERIALS)
    with pytest.raises(ValueError, match="finite"):
        resolve_classes(np.array([0, -1.0, 0, 0, 0, 0]), _query([1]), MATERIALS)


def test_resolution_is_cheap():
    q = np.random.default_rng(1).integers(0, 6, (750, 1000)).astype(np.uint8)
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        resolve_classes(LOD2, q, MATERIALS, query_classes=range(6))
        best = min(best, time.perf_counter() - t)
    assert best < 5e-3  # <= 5 ms per query (1000 x 750 px)


# -- the model's labelled area ------------------------------------------------------------

def test_model_class_area_of_the_box_scene():
    s = box_scene()  # 10 x 8 x 6 m room: floor others, ceiling metal, N glass, S stone, E foliage, W sky
    a = model_class_area_m2(s)
    assert a.shape == (6,)
    assert a[OTHERS] == pytest.approx(80.0) and a[METAL] == pytest.approx(80.0)
    assert a[GLASS] == pytest.approx(60.0) and a[STONE] == pytest.approx(60.0)
    assert a[FOLIAGE] == pytest.approx(48.0) and a[SKY] == pytest.approx(48.0)
    assert a.sum() == pytest.approx(sum(s.area_per_class_m2().values()))


def test_model_class_area_counts_label_textures_and_caches():
    s = box_scene()
    tex = np.full((4, 4), VOID, np.uint8)
    tex[:2] = GLASS  # half glass, half void (void texels keep the face's class)
    south = np.zeros(s.n_faces, np.int32) - 1
    south[6:8] = 0  # the south wall (stone, 60 m²)
    s2 = Scene(s.vertices_m, s.faces, s.face_class, face_uv=np.zeros((s.n_faces, 3, 2)), face_texture=south,
               label_textures=[tex])
    a = model_class_area_m2(s2)
    assert a[GLASS] == pytest.approx(60.0 + 30.0) and a[STONE] == pytest.approx(30.0)
    assert np.array_equal(model_class_area_m2(s2), a)  # cached
    s2.face_class = np.where(s2.face_class == STONE, OTHERS, s2.face_class).astype(np.uint8)  # replaced: recomputed
    b = model_class_area_m2(s2)
    assert b[STONE] == 0 and b[OTHERS] == pytest.approx(80.0 + 30.0)
    assert a[GLASS] == b[GLASS]


def test_resolve_for_scene_and_remap_scene():
    s = box_scene()
    q = _query([SKY, STONE, OTHERS])
    r = resolve_for_scene(s, q, query_classes=["sky", "stone", "others"])
    assert r.model_mapping[GLASS] == STONE and r.model_mapping[FOLIAGE] == VOID
    s2 = remap_scene(s, r.model_mapping)
    assert np.shares_memory(s2.vertices_m, s.vertices_m)  # geometry shared, not copied
    a = model_class_area_m2(s2)
    assert a[GLASS] == a[METAL] == 0 and a[STONE] == pytest.approx(60.0 + 60.0 + 80.0) and a[FOLIAGE] == 0


# -- class sets as data --------------------------------------------------------------------

def test_class_sets_by_name():
    assert set(CLASS_SETS) >= {"materials", "coarse", "fine", "skyline"}
    assert get_class_set("coarse") is COARSE and get_class_set(FINE) is FINE
    with pytest.raises(KeyError, match="known: materials"):
        get_class_set("nope")
    # the paper's set is unchanged
    assert MATERIALS.names == ("sky", "stone", "glass", "metal", "foliage", "others")
    assert MATERIALS.colors_rgb[STONE] == (0, 0, 255) and MATERIALS.roles[STONE] == "facade"
    assert FINE.names == ("sky", "concrete", "stone", "glass", "metal", "wood", "brick", "foliage", "others")
    for cs in (COARSE, FINE):  # colours unique within a set, the paper's classes keep the paper's colours
        assert len(set(cs.colors_rgb)) == cs.n
        for n, c in zip(cs.names, cs.colors_rgb):
            if n in MATERIALS.names:
                assert c == MATERIALS.colors_rgb[MATERIALS.id(n)]


def test_class_set_conversions():
    assert _names(class_set_lut(COARSE, MATERIALS)[:4]) == ["sky", "stone", "foliage", "others"]
    assert _names(class_set_lut(MATERIALS, COARSE)[:6], COARSE) == ["sky", "building", "building", "building", "vegetation", "ground"]
    assert _names(class_set_lut(FINE, MATERIALS)[:9]) == ["sky", "stone", "stone", "glass", "metal", "others", "stone", "foliage", "others"]
    assert _names(class_set_lut(FINE, COARSE)[:9], COARSE) == ["sky"] + ["building"] * 6 + ["vegetation", "ground"]
    lab = np.array([[0, 1, 255]], np.uint8)
    assert convert_labels(lab, MATERIALS, MATERIALS).tolist() == lab.tolist()
    # materials -> fine -> materials is the identity
    assert np.array_equal(class_set_lut(FINE, MATERIALS)[class_set_lut(MATERIALS, FINE)][:6], np.arange(6))


def test_palette_mappings_per_class_set():
    m = preset("cityscapes", COARSE)
    lut = m.class_lut(COARSE)
    names = m.labels.names
    assert _names([lut[names.index(n)] for n in ("road", "building", "vegetation", "sky", "pole", "car")], COARSE) == \
        ["ground", "building", "vegetation", "sky", "void", "void"]
    a = preset("ade20k", COARSE)
    al = a.class_lut(COARSE)
    an = a.labels.names
    assert _names([al[an.index(n)] for n in ("windowpane", "tree", "road", "bed")], COARSE) == ["building", "vegetation", "ground", "void"]
    # the fine set uses the paper-set tables; the paper set's presets are unchanged
    f = preset("cityscapes", FINE).class_lut(FINE)
    assert FINE.names[f[names.index("building")]] == "stone"
    p = preset("cityscapes").class_lut(MATERIALS)
    assert _names([p[names.index(n)] for n in ("building", "pole", "road", "vegetation")]) == ["stone", "metal", "others", "foliage"]
    assert preset("ade20k").default == "others" and preset("ade20k", COARSE).default == "void"
