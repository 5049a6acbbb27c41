"""CityGML reader on files written by the tests (1.0 and 2.0 namespaces)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from semvps.classes import FOLIAGE, GLASS, MATERIALS, METAL, STONE
from semvps.citymodel.load import load_model

NS = {
    "1.0": ('xmlns="http://www.opengis.net/citygml/1.0" xmlns:core="http://www.opengis.net/citygml/1.0" '
            'xmlns:bldg="http://www.opengis.net/citygml/building/1.0" xmlns:app="http://www.opengis.net/citygml/appearance/1.0" '
            'xmlns:veg="http://www.opengis.net/citygml/vegetation/1.0"'),
    "2.0": ('xmlns="http://www.opengis.net/citygml/2.0" xmlns:core="http://www.opengis.net/citygml/2.0" '
            'xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:app="http://www.opengis.net/citygml/appearance/2.0" '
            'xmlns:veg="http://www.opengis.net/citygml/vegetation/2.0"'),
}
X, Y = 3500000.0, 5400000.0


def ring(pts, rid=None, closed=True, use_pos=False):
    pts = list(pts) + ([pts[0]] if closed else [])
    rid_attr = f' gml:id="{rid}"' if rid else ""
    if use_pos:
        body = "".join(f"<gml:pos>{p[0]} {p[1]} {p[2]}</gml:pos>" for p in pts)
    else:
        body = "<gml:posList srsDimension=\"3\">" + " ".join(f"{c}" for p in pts for c in p) + "</gml:posList>"
    return f"<gml:LinearRing{rid_attr}>{body}</gml:LinearRing>"


def poly(pid, outer, holes=(), use_pos=False):
    s = f'<gml:Polygon gml:id="{pid}"><gml:exterior>{ring(outer, pid + "_0", use_pos=use_pos)}</gml:exterior>'
    for k, h in enumerate(holes):
        s += f"<gml:interior>{ring(h, f'{pid}_{k + 1}', use_pos=use_pos)}</gml:interior>"
    return s + "</gml:Polygon>"


def ms(lod, *polys):
    return f"<bldg:lod{lod}MultiSurface><gml:MultiSurface>" + "".join(f"<gml:surfaceMember>{p}</gml:surfaceMember>" for p in polys) + \
        f"</gml:MultiSurface></bldg:lod{lod}MultiSurface>"


def wall_with_window():
    """South wall 10 x 6 m at y = Y with a 2 x 2 m window (hole) filled by a Window opening."""
    o = [(X, Y, 0), (X + 10, Y, 0), (X + 10, Y, 6), (X, Y, 6)]
    h = [(X + 4, Y, 2), (X + 4, Y, 4), (X + 6, Y, 4), (X + 6, Y, 2)]
    win = [(X + 4, Y, 2), (X + 6, Y, 2), (X + 6, Y, 4), (X + 4, Y, 4)]
    return o, h, win


def model(version="2.0", appearance="", extra_members="", srs_on_envelope=True):
    o, h, win = wall_with_window()
    env = ('<gml:boundedBy><gml:Envelope srsName="urn:ogc:def:crs,crs:EPSG::31467,crs:EPSG::5783" srsDimension="3">'
           f'<gml:lowerCorner>{X} {Y} 0</gml:lowerCorner><gml:upperCorner>{X + 10} {Y + 10} 8</gml:upperCorner>'
           '</gml:Envelope></gml:boundedBy>'
           if srs_on_envelope else "")
    roof = [(X, Y, 6), (X + 10, Y, 6), (X + 10, Y + 10, 6), (X, Y + 10, 6)]
    srs = '' if srs_on_envelope else ' srsName="EPSG:31467"'
    wall_ms = (f'<bldg:lod2MultiSurface><gml:MultiSurface gml:id="wallms"{srs}><gml:surfaceMember>{poly("wall", o, [h])}'
               '</gml:surfaceMember></gml:MultiSurface></bldg:lod2MultiSurface>')
    closure = ms(2, poly("closure", [(X, Y + 10, 0), (X + 10, Y + 10, 0), (X + 10, Y + 10, 6), (X, Y + 10, 6)]))
    room = ms(4, poly("room", [(X + 1, Y + 1, 1), (X + 2, Y + 1, 1), (X + 2, Y + 2, 1)]))
    building = f"""
  <core:cityObjectMember>
    <bldg:Building gml:id="B1">
      <bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>
        <gml:surfaceMember xlink:href="#wall"/><gml:surfaceMember xlink:href="#roof"/>
      </gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod2Solid>
      <bldg:boundedBy><bldg:WallSurface gml:id="W1">
        {wall_ms}
        <bldg:opening><bldg:Window gml:id="Win1">{ms(2, poly("win", win, use_pos=True))}</bldg:Window></bldg:opening>
      </bldg:WallSurface></bldg:boundedBy>
      <bldg:boundedBy><bldg:RoofSurface gml:id="R1">{ms(2, poly("roof", roof))}</bldg:RoofSurface></bldg:boundedBy>
      <bldg:boundedBy><bldg:ClosureSurface gml:id="C1">{closure}</bldg:ClosureSurface></bldg:boundedBy>
      <bldg:interiorRoom><bldg:Room>{room}</bldg:Room></bldg:interiorRoom>
    </bldg:Building>
  </core:cityObjectMember>"""
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<core:CityModel {NS[version]} xmlns:gml="http://www.opengis.net/gml" xmlns:xlink="http://www.w3.org/1999/xlink">
  {env}
  {building}
  {extra_members}
  {appearance}
</core:CityModel>
"""


@pytest.mark.parametrize("version", ["1.0", "2.0"])
def test_building_with_window(tmp_path, version):
    p = tmp_path / "b.gml"
    p.write_text(model(version))
    m = load_model(p)
    r = m.report
    assert r.formats == [f"CityGML {version}"]
    assert r.crs == "EPSG:31467"
    assert r.semantic_surfaces == {"WallSurface": 1, "Window": 1, "RoofSurface": 1, "ClosureSurface": 1}
    assert r.skipped_surfaces == 1  # the closure surface
    assert r.area_per_class_m2["glass"] == pytest.approx(4.0)
    assert r.area_per_class_m2["stone"] == pytest.approx(60 - 4)
    assert r.area_per_class_m2["others"] == pytest.approx(100.0)  # roof (+ no ground: the ground quad is not counted)
    assert r.objects == 1 and r.lods == {"2": 1}
    # the solid's xlinks do not duplicate, the interior room is skipped
    assert r.polygons == 4
    assert r.ground_added


def test_srs_from_geometry(tmp_path):
    p = tmp_path / "b.gml"
    p.write_text(model(srs_on_envelope=False))
    r = load_model(p).report
    assert r.crs == "EPSG:31467" and r.crs_declared == ["EPSG:31467"]


def test_x3d_material_and_texture_twin(tmp_path):
    (tmp_path / "img").mkdir()
    Image.new("RGB", (10, 6), (120, 120, 120)).save(tmp_path / "img" / "facade.jpg")
    lab = np.zeros((6, 10, 3), np.uint8)
    lab[:, :] = MATERIALS.colors_rgb[STONE]
    lab[:3, :] = MATERIALS.colors_rgb[METAL]  # upper half metal (v > 0.5)
    Image.fromarray(lab).save(tmp_path / "img" / "facade.labels.png")
    o, h, _ = wall_with_window()
    # UVs u = x / 10, v = z / 6 (v up), rings closed like the geometry
    uv = lambda pts: " ".join(f"{(p[0] - X) / 10} {p[2] / 6}" for p in list(pts) + [pts[0]])  # noqa: E731
    app = f"""
  <app:appearanceMember><app:Appearance><app:theme>rgbTexture</app:theme>
    <app:surfaceDataMember><app:ParameterizedTexture>
      <app:imageURI>img/facade.jpg</app:imageURI>
      <app:target uri="#wall"><app:TexCoordList>
        <app:textureCoordinates ring="#wall_0">{uv(o)}</app:textureCoordinates>
        <app:textureCoordinates ring="#wall_1">{uv(h)}</app:textureCoordinates>
      </app:TexCoordList></app:target>
    </app:ParameterizedTexture></app:surfaceDataMember>
    <app:surfaceDataMember><app:X3DMaterial><gml:name>copper sheet</gml:name><app:diffuseColor>0.7 0.4 0.2</app:diffuseColor>
      <app:target>#roof</app:target></app:X3DMaterial></app:surfaceDataMember>
  </app:Appearance></app:appearanceMember>"""
    p = tmp_path / "b.gml"
    p.write_text(model("1.0", appearance=app))
    m = load_model(p)
    s, r = m.scene, m.report
    assert r.surfaces_per_rule["label-texture"] == 1
    tex = s.face_texture >= 0
    c = s.triangles_m()[tex].mean(axis=1) + s.origin_m
    uvc = s.face_uv[tex].mean(axis=1)
    assert np.allclose(uvc[:, 0], (c[:, 0] - X) / 10) and np.allclose(uvc[:, 1], c[:, 2] / 6)
    # the face class is the twin at the UV centroid: metal above 3 m, stone below
    assert np.array_equal(s.face_class[tex], np.where(c[:, 2] > 3, METAL, STONE))
    # the roof's material is named "copper sheet" -> metal by name
    assert r.surfaces_per_rule["names[1]->metal"] == 1


def test_implicit_vegetation_forward_template(tmp_path):
    trees = f"""
  <core:cityObjectMember><veg:SolitaryVegetationObject gml:id="T1">
    <veg:lod2ImplicitRepresentation><core:ImplicitGeometry>
      <core:transformationMatrix>2 0 0 0 0 2 0 0 0 0 2 0 0 0 0 1</core:transformationMatrix>
      <core:relativeGMLGeometry xlink:href="#crown"/>
      <core:referencePoint><gml:Point><gml:pos>{X + 20} {Y} 0</gml:pos></gml:Point></core:referencePoint>
    </core:ImplicitGeometry></veg:lod2ImplicitRepresentation>
  </veg:SolitaryVegetationObject></core:cityObjectMember>
  <core:cityObjectMember><veg:SolitaryVegetationObject gml:id="T2">
    <veg:lod2ImplicitRepresentation><core:ImplicitGeometry>
      <core:transformationMatrix>1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1</core:transformationMatrix>
      <core:relativeGMLGeometry><gml:MultiSurface gml:id="crown"><gml:surfaceMember>
        {poly("leaf", [(0, 0, 0), (1, 0, 0), (0, 0, 3)])}</gml:surfaceMember></gml:MultiSurface></core:relativeGMLGeometry>
      <core:referencePoint><gml:Point><gml:pos>{X + 30} {Y} 0</gml:pos></gml:Point></core:referencePoint>
    </core:ImplicitGeometry></veg:lod2ImplicitRepresentation>
  </veg:SolitaryVegetationObject></core:cityObjectMember>"""
    p = tmp_path / "b.gml"
    p.write_text(model(extra_members=trees))
    m = load_model(p)
    s, r = m.scene, m.report
    assert r.object_types == {"Building": 1, "SolitaryVegetationObject": 2}
    for oid, ref, k in (("T1", X + 20, 2), ("T2", X + 30, 1)):
        f = s.face_object == r.object_ids.index(oid)
        t = (s.triangles_m()[f] + s.origin_m).reshape(-1, 3)
        assert np.allclose(t.min(0), [ref, Y, 0]) and np.allclose(t.max(0), [ref + k, Y, 3 * k])
        assert set(s.face_class[f].tolist()) == {FOLIAGE}


def test_lod_selection_citygml(tmp_path):
    o, h, win = wall_with_window()
    w1 = ms(1, poly("w1", [(X, Y + 50, 0), (X + 5, Y + 50, 0), (X + 5, Y + 50, 5)]))
    w3 = ms(3, poly("w3", [(X, Y + 50, 0), (X + 5, Y + 50, 0), (X + 5, Y + 50, 9)]))
    extra = f"""
  <core:cityObjectMember><bldg:Building gml:id="B2">
    <bldg:boundedBy><bldg:WallSurface>{w1}</bldg:WallSurface></bldg:boundedBy>
    <bldg:boundedBy><bldg:WallSurface>{w3}</bldg:WallSurface></bldg:boundedBy>
  </bldg:Building></core:cityObjectMember>"""
    p = tmp_path / "b.gml"
    p.write_text(model(extra_members=extra))
    r = load_model(p).report
    assert r.lods == {"2": 1, "3": 1} and r.bbox_model[5] == pytest.approx(9.0)
    r1 = load_model(p, lod=1).report
    assert r1.objects == 1 and r1.bbox_model[5] == pytest.approx(5.0)
    assert r1.warning_counts["lod-missing"] == 1
    assert GLASS == 2
