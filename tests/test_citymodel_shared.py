"""The real city models in tests/data/citymodels (see tests/data/SOURCES.md) load, land in
their real cities and give the counts SOURCES.md states."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semvps.classes import GLASS, METAL, STONE, FOLIAGE
from semvps.citymodel.load import ModelError, load_model

from conftest import DATA_DIR, data_path

DATA = DATA_DIR / "citymodels"


def data(name: str) -> Path:
    return data_path("citymodels", name)


# file, crs to pass (None: the file has one), (lat, lon) of its city, tolerance in degrees
CASES = [
    ("rotterdam_subset.city.json", "EPSG:7415", (51.92, 4.48), 0.1),
    ("denhaag_subset.city.json", "EPSG:7415", (52.08, 4.30), 0.1),
    ("materials_small.city.json", "EPSG:7415", (52.0, 4.3), 0.3),  # Dutch BAG object, RD coordinates
    ("zurich_subset_lod2.city.json", None, (47.38, 8.54), 0.1),
    ("sig3d_building_lod3.gml", None, (51.0, 10.0), 4.0),  # Germany
    ("sig3d_building_lod2.gml", None, (51.0, 10.0), 4.0),
    ("georesearch_lod3/geoRES_testdata.xml", None, (51.0, 10.0), 4.0),
]


@pytest.fixture(scope="module")
def loaded():
    cache = {}

    def get(name, crs):
        if name not in cache:
            cache[name] = load_model(data(name), crs=crs)
        return cache[name]

    return get


def test_every_shared_model_is_covered():
    files = {str(p.relative_to(data("."))) for p in DATA.rglob("*") if p.suffix in (".json", ".gml", ".xml")}
    assert files == {c[0] for c in CASES}


@pytest.mark.parametrize("name,crs,city,tol", CASES, ids=[c[0] for c in CASES])
def test_loads_in_its_city(loaded, name, crs, city, tol):
    m = loaded(name, crs)
    r = m.report
    assert r.triangles > 0 and r.objects > 0
    lat, lon = r.centre_wgs84
    assert abs(lat - city[0]) < tol and abs(lon - city[1]) < tol, (name, lat, lon)
    s = m.scene
    # every face has a class of the set (or void), geometry is local and float32-exact
    assert np.all((s.face_class < s.class_set.n) | (s.face_class == 255))
    assert np.all(s.origin_m[:2] % 100 == 0)
    v = s.vertices_m[: len(s.vertices_m) - 4] if r.ground_added else s.vertices_m
    assert np.all(np.abs(v[:, :2]).max(0) <= np.ptp(v[:, :2], axis=0) + 100)  # origin near the model
    assert np.abs(v.astype(np.float32) - v).max() < 1e-3  # float32 copies stay exact to < 1 mm
    lo, hi = np.array(r.bbox_model[:3]), np.array(r.bbox_model[3:])
    assert np.allclose(v.min(0) + s.origin_m, lo) and np.allclose(v.max(0) + s.origin_m, hi)
    d = r.to_dict()
    json.dumps(d)  # plain types


def test_crs_is_required_when_the_file_has_none():
    with pytest.raises(ModelError, match="rotterdam_subset.city.json.*CRS"):
        load_model(data("rotterdam_subset.city.json"))


def test_crs_from_file(loaded):
    assert loaded("zurich_subset_lod2.city.json", None).report.crs == "EPSG:2056"
    assert loaded("sig3d_building_lod3.gml", None).report.crs == "EPSG:25832"  # compound URN, horizontal part
    assert loaded("georesearch_lod3/geoRES_testdata.xml", None).report.crs == "EPSG:31467"
    assert loaded("rotterdam_subset.city.json", "EPSG:7415").report.crs == "EPSG:28992"  # RD New + NAP -> RD New


def test_zurich_counts(loaded):
    r = loaded("zurich_subset_lod2.city.json", None).report
    assert r.objects == 49 and r.object_types == {"Building": 49}
    assert r.semantic_surfaces["WallSurface"] == 1340
    assert r.semantic_surfaces["RoofSurface"] == 644


def _polygon_area(pts: np.ndarray) -> float:
    q = pts - pts[0]
    return 0.5 * float(np.linalg.norm(np.cross(q, np.roll(q, -1, axis=0)).sum(0)))


def test_zurich_triangles_cover_the_polygons(loaded):
    """Total triangle area = total polygon area computed straight from the JSON."""
    m = loaded("zurich_subset_lod2.city.json", None)
    doc = json.loads(data("zurich_subset_lod2.city.json").read_text())
    V = np.array(doc["vertices"], float) * doc["transform"]["scale"]
    total = 0.0
    for o in doc["CityObjects"].values():
        for g in o.get("geometry", []):
            for surf in g["boundaries"]:
                total += _polygon_area(V[surf[0]]) - sum(_polygon_area(V[h]) for h in surf[1:])
    s = m.scene
    a = s.face_areas_m2()[s.face_object >= 0].sum()
    assert a == pytest.approx(total, rel=1e-6)


def test_rotterdam(loaded):
    r = loaded("rotterdam_subset.city.json", "EPSG:7415").report
    assert r.objects == 16
    assert set(r.semantic_surfaces) == {"WallSurface", "RoofSurface", "GroundSurface"}
    # the textures are not shipped: each is a counted warning naming the file
    assert r.missing_textures and r.warning_counts["missing-texture"] == len(r.missing_textures)
    assert any("rotterdam_subset.city.json" in w and "not found" in w for w in r.warnings)
    assert r.degenerate_polygons == 12  # wall "quads" with 2 distinct points in the data
    assert r.ground_added


def test_denhaag_materials(loaded):
    r = loaded("denhaag_subset.city.json", "EPSG:7415").report
    assert r.objects == 4
    assert r.area_per_class_m2["stone"] > 0 and r.area_per_class_m2["others"] > 0


def test_material_name_maps_to_class(loaded):
    m = loaded("materials_small.city.json", "EPSG:7415")
    # the only material is named "wall": every surface of the object carries it
    assert set(m.scene.face_class[m.scene.face_object >= 0].tolist()) == {STONE}
    assert sum(v for k, v in m.report.surfaces_per_rule.items() if k.startswith("names")) == 6


def test_sig3d_lod3_windows_are_glass(loaded):
    m = loaded("sig3d_building_lod3.gml", None)
    r = m.report
    assert r.object_types.get("Building") == 1
    assert r.semantic_surfaces["Window"] == 2 and r.semantic_surfaces["Door"] == 1
    assert r.area_per_class_m2["glass"] == pytest.approx(3.0)  # two 1.5 m x 1 m windows
    assert not r.ground_added  # the file has a TIN relief
    lod2 = loaded("sig3d_building_lod2.gml", None).report
    assert lod2.area_per_class_m2["glass"] == 0 and "Window" not in lod2.semantic_surfaces


def test_sig3d_wall_holes(loaded):
    """The south wall has two window holes: its triangles must not cover the windows."""
    s = loaded("sig3d_building_lod3.gml", None).scene
    t = s.triangles_m() + s.origin_m
    c = t.mean(axis=1)
    wall = (np.abs(c[:, 1] - 5438350.0) < 1e-6) & (s.face_class == STONE)
    window_centre = np.array([458877.75, 5438350.0, 113.7])
    tri = t[wall]
    # point-in-triangle in the wall plane (x, z)
    p = window_centre[[0, 2]]
    a, b, cc = tri[:, 0][:, [0, 2]], tri[:, 1][:, [0, 2]], tri[:, 2][:, [0, 2]]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    d1, d2, d3 = cross(b - a, p - a), cross(cc - b, p - b), cross(a - cc, p - cc)
    inside = ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
    assert wall.sum() > 0 and not inside.any()


def test_georesearch_counts_and_classes(loaded):
    m = loaded("georesearch_lod3/geoRES_testdata.xml", None)
    r = m.report
    assert r.object_types["Building"] == 5
    sem = r.semantic_surfaces
    assert (sem["Window"], sem["Door"], sem["WallSurface"], sem["RoofSurface"]) == (75, 6, 39, 42)
    # the windows' untextured panes are glass
    s = m.scene
    assert r.surfaces_per_rule["semantic:Window"] > 0
    assert r.area_per_class_m2["glass"] > 10
    # texture names -> metal (Metal_*), stone (Brick_*, Concrete_*, Cladding_Stucco_*), glass
    # (Translucent_Glass_Block), foliage (trees, grass, busch)
    for cls in (METAL, STONE, GLASS, FOLIAGE):
        assert (s.face_class == cls).any()
    rules_hit = {k.split("->")[1] for k in r.surfaces_per_rule if k.startswith("names")}
    assert {"metal", "stone", "glass", "foliage"} <= rules_hit
    # two texture files are referenced but not shipped
    assert {Path(p).name for p in r.missing_textures} == {"Blinds_Cloth_Horizontal.jpg", "holz_quer.jpg"}
    assert not r.ground_added  # relief, land use and road present


def test_georesearch_texture_name_rules():
    """The rules alone, on the geoRES texture file names."""
    from semvps.citymodel.labels import Surface, load_rules

    rules = load_rules()
    names = rules.class_set.names
    expect = {
        "Metal_Aluminum_Anodized.jpg": "metal", "Metal_Rusted.jpg": "metal", "Metal_Seamed.jpg": "metal",
        "Brick_Antique.jpg": "stone", "Concrete_Block_8x8_Gray.jpg": "stone", "Cladding_Stucco_White.jpg": "stone",
        "Translucent_Glass_Block_Dark.jpg": "glass", "ThinTree.png": "foliage", "meinBaum.png": "foliage",
        "busch.png": "foliage", "gras_02.png": "foliage", "Vegetation_Grass_Artificial.jpg": "foliage",
        "Wood_Floor.jpg": "others", "Asphalt_Stamped_Brick.jpg": "others", "Roofing_Shingles_GAF_Estates.jpg": "others",
    }
    for tex, cls in expect.items():
        c, key = rules.classify(Surface(texture=tex, semantic="WallSurface"))
        assert names[c] == cls, (tex, key)


def test_zurich_panorama_from_a_street_point_is_plausible():
    """A panorama 12 m from a Zurich building (a sloping site: the added ground follows the
    buildings' bases): sky above, the building near the horizon, ground below."""
    from semvps.citymodel.load import load_model
    from semvps.render import RayCaster
    from semvps.search.candidates import free_space, ground_below

    s = load_model(data("zurich_subset_lod2.city.json")).scene
    obj = s.face_object
    o = int(np.bincount(obj[obj >= 0]).argmax())  # the building with most triangles
    v = s.vertices_m[np.unique(s.faces[obj == o])]
    c = v.mean(axis=0)
    half = 0.5 * (v.max(axis=0) - v.min(axis=0))
    with RayCaster(s) as rc:
        for d in (np.array([1.0, 0.0]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.0, -1.0])):
            xy = c[:2] + d * (np.abs(d) @ half[:2] + 12.0)
            zg, ok = ground_below(rc, xy[None])
            p = np.array([xy[0], xy[1], zg[0] + 1.6])
            if ok[0] and free_space(rc, p[None])[0]:
                break
        # the ground under the street is near the building's base, not at the model's lowest point
        assert abs(zg[0] - v[:, 2].min()) < 5.0
        pano = rc.panorama(p, 90, 180).labels
    top, bottom = pano[:30], pano[60:]
    assert (top == 0).mean() > 0.8  # sky above 30° elevation, mostly
    assert (bottom == 5).mean() > 0.6  # ground ("others") below -30°
    assert (pano == 1).mean() > 0.02  # the stone walls of the building are seen
    # the building sits in the direction it is in
    az = np.degrees(np.arctan2(*(c[:2] - p[:2])))
    col = int((az + 180) / 2.0) % 180
    cols = [(col + k) % 180 for k in range(-3, 4)]
    assert (pano[40:50][:, cols] == 1).mean() > 0.5
