"""Triangulation of polygons with holes, degenerate and non-planar polygons, origin, ground."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semvps.citymodel.load import load_model, resolve_crs, triangulate_polygon, ModelError


def _tri_area(P, T):
    t = P[T]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _point_in_any(p, P, T):
    """Is point p (on the polygon's plane) inside any triangle? (barycentric, 3D)"""
    for tri in P[T]:
        a, b, c = tri
        v0, v1, v2 = c - a, b - a, p - a
        d00, d01, d02, d11, d12 = v0 @ v0, v0 @ v1, v0 @ v2, v1 @ v1, v1 @ v2
        den = d00 * d11 - d01 * d01
        u = (d11 * d02 - d01 * d12) / den
        v = (d00 * d12 - d01 * d02) / den
        if u >= 0 and v >= 0 and u + v <= 1:
            return True
    return False


@pytest.mark.parametrize("tilt", [0.0, 0.7, np.pi / 2])
def test_polygon_with_hole_area_and_hole_left_open(tilt):
    outer = np.array([[0, 0, 0], [10, 0, 0], [10, 6, 0], [0, 6, 0]], float)
    hole = np.array([[2, 2, 0], [2, 4, 0], [5, 4, 0], [5, 2, 0]], float)  # 3 x 2 window
    R = _rot([1, 0.3, 0.2], tilt)
    off = np.array([836000.0, 818500.0, 40.0])  # HK1980-size coordinates
    o, h = outer @ R.T + off, hole @ R.T + off
    P, T, info = triangulate_polygon([o, h])
    assert not info["degenerate"] and not info["nonplanar"]
    assert _tri_area(P, T).sum() == pytest.approx(60 - 6, rel=1e-9)
    assert not _point_in_any(np.array([3.5, 3, 0]) @ R.T + off, P, T)  # hole centre
    assert _point_in_any(np.array([8, 3, 0]) @ R.T + off, P, T)  # wall point
    # orientation follows the outer ring (counter-clockwise seen from +normal)
    n = np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]])
    assert np.all(n @ (R @ [0, 0, 1]) > 0)


def test_concave_polygon_with_two_holes_and_closing_point():
    # an L-shaped wall, ring closed GML-style (first point repeated)
    outer = np.array([[0, 0], [8, 0], [8, 3], [3, 3], [3, 8], [0, 8], [0, 0]], float)
    holes = [np.array([[1, 1], [1, 2], [2, 2], [2, 1]], float), np.array([[1, 5], [1, 7], [2, 7], [2, 5]], float)]
    to3 = lambda a: np.c_[a[:, 0], np.zeros(len(a)), a[:, 1]]  # noqa: E731  (vertical, in x-z)
    P, T, info = triangulate_polygon([to3(outer)] + [to3(h) for h in holes])
    assert _tri_area(P, T).sum() == pytest.approx(8 * 3 + 3 * 5 - 1 - 2)
    assert not _point_in_any(np.array([1.5, 0, 1.5]), P, T) and not _point_in_any(np.array([1.5, 0, 6]), P, T)
    assert not _point_in_any(np.array([5, 0, 5]), P, T)  # the L's notch


def test_degenerate_and_nonplanar():
    _, T, info = triangulate_polygon([[[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]])  # collinear
    assert info["degenerate"] and len(T) == 0
    _, T, info = triangulate_polygon([[[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0]]])  # 2 distinct points
    assert info["degenerate"] and len(T) == 0
    _, T, info = triangulate_polygon([[[0, 0, 0], [4, 0, 0], [4, 4, 1.0], [0, 4, 0]]])  # one corner 1 m up
    assert info["nonplanar"] and not info["degenerate"] and len(T) == 2


def _cityjson(polys, crs="EPSG:7415", **extra):
    verts, bounds = [], []
    for poly in polys:
        surf = []
        for ring in poly:
            surf.append(list(range(len(verts), len(verts) + len(ring))))
            verts.extend(ring)
        bounds.append(surf)
    doc = {"type": "CityJSON", "version": "2.0", "transform": {"scale": [1, 1, 1], "translate": [0, 0, 0]},
           "metadata": {"referenceSystem": crs},
           "CityObjects": {"b": {"type": "Building", "geometry": [{"type": "MultiSurface", "lod": "2", "boundaries": bounds}]}},
           "vertices": verts}
    doc.update(extra)
    return doc


def test_report_counts_degenerate_and_nonplanar(tmp_path):
    x, y = 92000, 437000
    polys = [
        [[[x, y, 0], [x + 10, y, 0], [x + 10, y, 5], [x, y, 5]]],  # wall
        [[[x, y, 0], [x, y, 0], [x + 1, y, 0], [x + 1, y, 0]]],  # degenerate
        [[[x, y + 5, 0], [x + 4, y + 5, 0], [x + 4, y + 9, 2], [x, y + 9, 0]]],  # non-planar
        [[[x, y, 0], [x + 1, y, 0]]],  # 2 vertices
    ]
    p = tmp_path / "m.city.json"
    p.write_text(json.dumps(_cityjson(polys, "urn:ogc:def:crs:EPSG::7415")))
    r = load_model(p).report
    assert r.degenerate_polygons == 2 and r.nonplanar_polygons == 1
    assert any("m.city.json" in w and "'b'" in w and "degenerate" in w for w in r.warnings)
    assert any("non-planar" in w for w in r.warnings)


def test_origin_and_ground(tmp_path):
    x, y = 92345.6, 437891.2
    polys = [[[[x, y, 3], [x + 10, y, 3], [x + 10, y, 8], [x, y, 8]]], [[[x, y + 20, 1], [x + 5, y + 20, 1], [x + 5, y + 20, 4]]]]
    p = tmp_path / "m.city.json"
    p.write_text(json.dumps(_cityjson(polys)))
    m = load_model(p)
    s, r = m.scene, m.report
    assert list(s.origin_m) == [92300.0, 437900.0, 0.0]  # floor(centre / 100 m) * 100 m; centre (92350.6, 437901.2)
    assert r.ground_added
    g = s.face_object == -1
    assert g.sum() == 2 and set(s.face_class[g].tolist()) == {5}  # others
    gz = s.triangles_m()[g][..., 2]
    assert np.allclose(gz, 1.0)  # at the lowest vertex
    gx = s.triangles_m()[g][..., 0] + s.origin_m[0]
    assert gx.min() < x - 500 and gx.max() > x + 500
    assert r.triangles == s.n_faces - 2  # the report counts the model only


def test_resolve_crs_forms():
    assert resolve_crs("urn:ogc:def:crs:EPSG::7415", "t") == "EPSG:28992"
    assert resolve_crs("https://www.opengis.net/def/crs/EPSG/0/2056", "t") == "EPSG:2056"
    assert resolve_crs("urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::5783", "t") == "EPSG:25832"
    assert resolve_crs("urn:ogc:def:crs,crs:EPSG:31467", "t") == "EPSG:31467"
    assert resolve_crs("urn:adv:crs:ETRS89_UTM32*DE_DHHN2016_NH", "t") == "EPSG:25832"
    assert resolve_crs("EPSG:2326", "t") == "EPSG:2326"
    assert resolve_crs("http://www.opengis.net/def/crs/EPSG/0/5709 http://www.opengis.net/def/crs/EPSG/0/28992", "t") == "EPSG:28992"
    with pytest.raises(ModelError, match="where.*EPSG:999999"):
        resolve_crs("EPSG:999999", "where")
    with pytest.raises(ModelError, match="geographic"):
        resolve_crs("EPSG:4326", "where")
    with pytest.raises(ModelError, match="unknown CRS"):
        resolve_crs("not a crs", "where")
