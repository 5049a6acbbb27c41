"""Bad input: only ModelError comes out, or a counted warning naming file and object."""

from __future__ import annotations

import copy
import json
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from semvps.citymodel.load import ModelError, load_model

from conftest import data_path
from test_citymodel_vrml import WRL


def _doc():
    """A small valid CityJSON with semantics, a material theme, a texture and a template."""
    return {
        "type": "CityJSON", "version": "2.0",
        "transform": {"scale": [0.01, 0.01, 0.01], "translate": [92000.0, 437000.0, 0.0]},
        "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/7415"},
        "CityObjects": {
            "b1": {"type": "Building", "children": ["b1-0"]},
            "b1-0": {"type": "BuildingPart", "parents": ["b1"], "geometry": [{
                "type": "Solid", "lod": "2.2",
                "boundaries": [[[[0, 3, 2, 1]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]], [[4, 5, 6, 7]]]],
                "semantics": {"surfaces": [{"type": "GroundSurface"}, {"type": "WallSurface"}, {"type": "RoofSurface"}],
                              "values": [[0, 1, 1, 1, 1, 2]]},
                "material": {"visual": {"values": [[0, 1, 1, 1, 1, 0]]}},
                "texture": {"visual": {"values": [[[[None]], [[0, 0, 1, 2, 3]], [[None]], [[None]], [[None]], [[None]]]]}},
            }]},
            "tree": {"type": "SolitaryVegetationObject", "geometry": [
                {"type": "GeometryInstance", "template": 0, "boundaries": [8],
                 "transformationMatrix": [2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 1]}]},
        },
        "vertices": [[0, 0, 0], [1000, 0, 0], [1000, 1000, 0], [0, 1000, 0], [0, 0, 800], [1000, 0, 800], [1000, 1000, 800],
                     [0, 1000, 800], [3000, 3000, 0]],
        "appearance": {"materials": [{"name": "roof_tiles"}, {"name": "Metal_Panel"}],
                       "textures": [{"type": "PNG", "image": "missing_facade.png"}],
                       "vertices-texture": [[0, 0], [1, 0], [1, 1], [0, 1]]},
        "geometry-templates": {"templates": [{"type": "MultiSurface", "lod": "2", "boundaries": [[[0, 1, 2]], [[0, 2, 3]]]}],
                               "vertices-templates": [[0, 0, 0], [1, 0, 0], [0, 1, 3], [-1, 0, 0]]},
    }


def _write(tmp_path, doc, name="m.city.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc) if not isinstance(doc, (str, bytes)) else doc) if not isinstance(doc, bytes) else p.write_bytes(doc)
    return p


def test_valid_base_doc(tmp_path):
    m = load_model(_write(tmp_path, _doc()))
    r = m.report
    assert r.objects == 2 and r.object_types == {"Building": 1, "SolitaryVegetationObject": 1}
    assert r.warning_counts == {"missing-texture": 1}


@pytest.mark.parametrize("text,match", [
    ('{"type": "CityJSON", "version": "2.0", "CityObj', "not valid JSON"),
    ("", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"type": "FeatureCollection"}', "type: expected 'CityJSON'"),
    ('{"type": "CityJSON", "version": "2.0", "vertices": []}', "CityObjects: missing"),
    ('{"type": "CityJSON", "version": "2.0", "CityObjects": {}, "vertices": [], "transform": {"scale": [1]}}', "transform"),
])
def test_malformed_json(tmp_path, text, match):
    with pytest.raises(ModelError, match=f"m.city.json.*{match}"):
        load_model(_write(tmp_path, text), crs="EPSG:7415")


def test_non_utf8(tmp_path):
    with pytest.raises(ModelError, match="m.city.json"):
        load_model(_write(tmp_path, b"\xff\xfe\x00garbage"), crs="EPSG:7415")


def test_unknown_crs(tmp_path):
    d = _doc()
    d["metadata"]["referenceSystem"] = "urn:ogc:def:crs:EPSG::999999"
    with pytest.raises(ModelError, match=r"m.city.json.*metadata.referenceSystem.*999999"):
        load_model(_write(tmp_path, d))
    with pytest.raises(ModelError, match="crs argument.*nonsense"):
        load_model(_write(tmp_path, _doc()), crs="nonsense")


def test_nan_vertices_and_bad_indices_are_counted(tmp_path):
    d = _doc()
    d["vertices"][5] = [float("nan"), 0, 800]  # json.dumps writes NaN, which Python's json reads back
    d["CityObjects"]["b1-0"]["geometry"][0]["boundaries"][0][3] = [[2, 3, 7, 99]]  # index out of range
    r = load_model(_write(tmp_path, d)).report
    assert r.warning_counts["bad-vertex"] == 3  # three faces use vertex 5
    assert r.warning_counts["index-out-of-range"] == 1
    assert r.invalid_polygons == 4
    assert any("m.city.json" in w and "'b1'" in w and "outside" in w for w in r.warnings)
    assert r.objects == 2  # the rest still loads


def test_malformed_object_is_skipped_with_warning(tmp_path):
    d = _doc()
    d["CityObjects"]["b1-0"]["geometry"][0]["boundaries"] = [[[[0, "x", 2]]]]
    r = load_model(_write(tmp_path, d)).report
    assert r.warning_counts["malformed"] == 1
    assert any("'b1-0'" in w and "malformed" in w for w in r.warnings)
    assert r.object_types == {"SolitaryVegetationObject": 1}


def test_missing_texture_counted(tmp_path):
    r = load_model(_write(tmp_path, _doc())).report
    assert r.missing_textures == [str(tmp_path / "missing_facade.png")]
    assert any("m.city.json" in w and "'b1-0'" in w and "missing_facade.png" in w for w in r.warnings)


def test_malformed_xml(tmp_path):
    p = tmp_path / "m.gml"
    src = data_path("citymodels", "sig3d_building_lod2.gml")
    text = src.read_text()
    p.write_text(text[: len(text) // 2])
    with pytest.raises(ModelError, match="m.gml.*not well-formed XML"):
        load_model(p)
    p.write_text("<root><a></root>")
    with pytest.raises(ModelError, match="m.gml"):
        load_model(p)
    p.write_text('<?xml version="1.0"?><FeatureCollection/>')
    with pytest.raises(ModelError, match="m.gml.*not a CityGML CityModel"):
        load_model(p)
    p.write_text("")
    with pytest.raises(ModelError, match="m.gml"):
        load_model(p)


def test_citygml_damage_inside_is_counted(tmp_path):
    src = data_path("citymodels", "sig3d_building_lod2.gml")
    text = src.read_text()
    bad = text.replace("458875.0 5438355.0 112.0 458885.0 5438355.0 112.0", "458875.0 5438355.0 112.0 458885.0 NaN 112.0", 1)
    bad = bad.replace("458885.0 5438350.0 115.0 458875.0", "458885.0 5438350.0 11x5.0 458875.0", 1)
    assert bad.count("NaN") == 1 and bad.count("11x5") == 1
    p = tmp_path / "m.gml"
    p.write_text(bad)
    r = load_model(p).report
    assert r.invalid_polygons == 2 and r.warning_counts["bad-vertex"] == 2
    assert any("m.gml" in w and "GML_" in w and "skipped" in w for w in r.warnings)
    assert r.triangles > 0


def test_no_crs_in_gml(tmp_path):
    src = data_path("citymodels", "sig3d_building_lod2.gml")
    p = tmp_path / "m.gml"
    p.write_text(src.read_text().replace('srsName="urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::5783"', ""))
    with pytest.raises(ModelError, match="m.gml.*no CRS"):
        load_model(p)
    assert load_model(p, crs="EPSG:25832").report.crs == "EPSG:25832"


def test_bad_arguments(tmp_path):
    with pytest.raises(ModelError, match="no such file"):
        load_model(tmp_path / "nope.json")
    with pytest.raises(ModelError, match="bbox_m"):
        load_model(_write(tmp_path, _doc()), bbox_m=(1, 2, 3))
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(ModelError, match="x.txt.*unknown model format"):
        load_model(tmp_path / "x.txt")
    with pytest.raises(ModelError, match="no usable surfaces inside bbox_m"):
        load_model(_write(tmp_path, _doc()), bbox_m=(0, 0, 1, 1))


# -- random damage -------------------------------------------------------------------------

def _delete_random_key(obj, rng: random.Random):
    """Delete one key somewhere in a nested dict/list structure (in place)."""
    dicts = []

    def walk(o):
        if isinstance(o, dict):
            if o:
                dicts.append(o)
            for v in o.values():
                walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)

    walk(obj)
    if dicts:
        d = rng.choice(dicts)
        del d[rng.choice(list(d))]


def _damage(data: bytes, kind: str, rng: random.Random) -> bytes:
    if kind == "truncate":
        return data[: rng.randrange(len(data))]
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        if kind == "flip":
            b[i] ^= 1 << rng.randrange(8)
        else:  # replace with a JSON/VRML-significant character
            b[i] = ord(rng.choice('{}[]",:-0.9eE#\n'))
    return bytes(b)


_SETTINGS = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                     suppress_health_check=[HealthCheck.function_scoped_fixture])


@_SETTINGS
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["truncate", "flip", "chars", "delete-key", "delete-keys"]))
def test_cityjson_random_damage(tmp_path_factory, seed, kind):
    rng = random.Random(seed)
    tmp = tmp_path_factory.mktemp("cj")
    if kind.startswith("delete"):
        d = copy.deepcopy(_doc())
        for _ in range(1 if kind == "delete-key" else rng.randint(2, 6)):
            _delete_random_key(d, rng)
        data = json.dumps(d).encode()
    else:
        data = _damage(json.dumps(_doc()).encode(), kind, rng)
    p = tmp / "m.city.json"
    p.write_bytes(data)
    for crs in (None, "EPSG:7415"):
        try:
            m = load_model(p, crs=crs)
        except ModelError as e:
            assert "m.city.json" in str(e) or "crs" in str(e) or "bbox" in str(e)
        else:
            assert np.all(np.isfinite(m.scene.vertices_m))
            json.dumps(m.report.to_dict())


@_SETTINGS
@given(seed=st.integers(0, 2**32 - 1), kind=st.sampled_from(["truncate", "flip", "chars"]))
def test_vrml_random_damage(tmp_path_factory, seed, kind):
    rng = random.Random(seed)
    tmp = tmp_path_factory.mktemp("wrl")
    p = tmp / "m.wrl"
    p.write_bytes(_damage(WRL.encode(), kind, rng))
    try:
        m = load_model(p, crs="EPSG:2326")
    except ModelError as e:
        assert "m.wrl" in str(e)
    else:
        assert np.all(np.isfinite(m.scene.vertices_m))
        json.dumps(m.report.to_dict())
