"""Synthetic cities: checked against brute-force geometry, not against the generator's own helpers."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.path import Path

from semvps.citymodel import synthetic as syn
from semvps.citymodel.synthetic import PRESETS, CityParams, Preset, make_city
from semvps.classes import FOLIAGE, GLASS, MATERIALS, METAL, OTHERS, STONE
from semvps.geo import SYNTHETIC_CRS, SYNTHETIC_ORIGIN_M


@pytest.fixture(scope="module")
def cities():
    return {p: make_city(p, 0) for p in Preset}


# ---- independent brute-force geometry ------------------------------------------------


def shoelace(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * (np.sum(x * np.roll(y, -1)) - np.sum(np.roll(x, -1) * y))


def seg_dist(pts, a, b):
    """Distance of points (N, 2) to the segment a-b."""
    d = b - a
    t = np.clip(((pts - a) @ d) / (d @ d), 0, 1)
    return np.linalg.norm(pts - (a + t[:, None] * d), axis=1)


def min_edge_dist(city, pts):
    out = np.full(len(pts), np.inf)
    for b in city.buildings:
        fp = b.footprint_m
        for k in range(len(fp)):
            out = np.minimum(out, seg_dist(pts, fp[k], fp[(k + 1) % len(fp)]))
    return out


def inside_any(city, pts):
    out = np.zeros(len(pts), bool)
    for b in city.buildings:
        out |= Path(b.footprint_m).contains_points(pts)
    return out


def face_normals(tris):
    return np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])


def tri_areas(tris):
    return 0.5 * np.linalg.norm(face_normals(tris), axis=1)


# ---- tests ---------------------------------------------------------------------------


def test_deterministic_and_seed_dependent():
    a, b = make_city("alley", 5), make_city(Preset.ALLEY, 5)
    for sa, sb in ((a.model, b.model), (a.reality, b.reality)):
        for name in ("vertices_m", "faces", "face_class", "face_object"):
            x, y = getattr(sa, name), getattr(sb, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert [w.changed for w in a.walls] == [w.changed for w in b.walls]
    c = make_city("alley", 6)
    assert c.model.vertices_m.shape != a.model.vertices_m.shape or not np.array_equal(c.model.vertices_m, a.model.vertices_m)
    # presets with the same seed are not the same city
    assert make_city("street", 5).model.n_faces != make_city("foliage", 5).model.n_faces


def test_triangle_counts_and_extent(cities):
    for p, c in cities.items():
        assert 10_000 <= c.reality.n_faces <= 80_000, (p, c.reality.n_faces)
        assert 5_000 <= c.model.n_faces <= c.reality.n_faces, (p, c.model.n_faces)
        size = c.extent_m[1] - c.extent_m[0]
        assert np.all((size >= 200) & (size <= 300)), (p, size)
        assert np.allclose(c.extent_m.mean(axis=0), 0.0, atol=1e-9)
        for b in c.buildings:
            assert np.all(b.footprint_m >= c.extent_m[0] - 1e-9) and np.all(b.footprint_m <= c.extent_m[1] + 1e-9)
    small = make_city("street", 0, size_m=120)
    assert np.allclose(small.extent_m, [[-60, -60], [60, 60]])
    assert small.model.n_faces < cities[Preset.STREET].model.n_faces


def test_scene_frame_and_ground(cities):
    for c in cities.values():
        for s in (c.model, c.reality):
            assert s.crs == SYNTHETIC_CRS and np.allclose(s.origin_m, SYNTHETIC_ORIGIN_M) and s.class_set == MATERIALS
            assert s.face_class.max() < MATERIALS.n and not np.any(s.face_class == 0)  # nothing is sky
        m = c.model
        g = m.face_object == syn.GROUND_ID
        assert np.all(m.face_class[g] == OTHERS)
        gt = m.triangles_m()[g]
        assert np.all(gt[..., 2] == 0.0)
        assert tri_areas(gt).sum() >= np.prod(c.extent_m[1] - c.extent_m[0] + 2 * 250.0)
        lo, hi = gt[..., :2].reshape(-1, 2).min(0), gt[..., :2].reshape(-1, 2).max(0)
        assert np.all(lo <= c.extent_m[0] - 250) and np.all(hi >= c.extent_m[1] + 250)
        assert np.all(np.abs(face_normals(gt))[:, :2] < 1e-9) and np.all(face_normals(gt)[:, 2] > 0)  # faces up
        # buildings are 0..N-1 = index, nothing else in the model
        assert [b.object_id for b in c.buildings] == list(range(len(c.buildings)))
        assert set(np.unique(m.face_object)) == set(range(len(c.buildings))) | {syn.GROUND_ID}
        assert syn.TREE_ID_MIN == 500_000 and syn.TREE_ID_MAX == 999_999 and syn.DYNAMIC_ID_MIN == 1_000_000


def test_walls_vertical_on_footprint_edges(cities):
    for p, c in cities.items():
        m = c.model
        tris = m.triangles_m()
        n = face_normals(tris)
        fw = c.model_face_wall
        for b in c.buildings:
            assert shoelace(b.footprint_m) > 0, "footprints are CCW"
            assert 10.0 - 1e-9 <= b.top_m <= 150.0 + 1e-9
        for w in c.walls:
            b = c.buildings[w.building]
            a, e = b.footprint_m[w.edge], b.footprint_m[(w.edge + 1) % len(b.footprint_m)]
            assert np.allclose(w.p0_m, a) and np.allclose(w.p1_m, e)
            assert (w.z0_m, w.z1_m) == (b.base_m, b.top_m)
            fi = np.flatnonzero(fw == w.index)
            assert len(fi) >= 2 and len(fi) % 2 == 0
            assert np.all(m.face_object[fi] == b.object_id)
            nn = n[fi] / np.linalg.norm(n[fi], axis=1, keepdims=True)
            assert np.all(np.abs(nn[:, 2]) < 1e-9), "wall faces are vertical"
            outward = np.array([e[1] - a[1], a[0] - e[0]]) / np.hypot(*(e - a))
            assert np.allclose(nn[:, :2], outward, atol=1e-9), "wall faces face out"
            v = tris[fi].reshape(-1, 3)
            assert seg_dist(v[:, :2], a, e).max() < 1e-6, "wall vertices lie on the footprint edge"
            assert v[:, 2].min() >= b.base_m - 1e-9 and v[:, 2].max() <= b.top_m + 1e-9
            assert set(np.unique(m.face_class[fi])) <= {STONE, GLASS, METAL, OTHERS}
        # every other building face is a horizontal roof at the top
        roof = (fw < 0) & (m.face_object >= 0)
        tops = np.array([b.top_m for b in c.buildings])[m.face_object[roof]]
        assert np.allclose(tris[roof][..., 2], tops[:, None])
        assert np.all(n[roof][:, 2] > 0)
        assert set(np.unique(m.face_class[roof])) <= {STONE, OTHERS}


def test_facade_panels_tile_each_wall(cities):
    rng = np.random.default_rng(0)
    for p, c in cities.items():
        m = c.model
        tris = m.triangles_m()
        areas = tri_areas(tris)
        for w in c.walls:
            fi = np.flatnonzero(c.model_face_wall == w.index)
            expect = w.length_m * (w.z1_m - w.z0_m)
            assert abs(areas[fi].sum() - expect) <= 1e-6 * expect, (p, w.index)
            # random points of the wall rectangle are covered by exactly one triangle
            a = np.asarray(w.p0_m)
            d = (np.asarray(w.p1_m) - a) / w.length_m
            uv = np.stack([(tris[fi][..., :2] - a) @ d, tris[fi][..., 2]], axis=-1)  # (T, 3, 2) wall coords
            q = np.c_[rng.uniform(0, w.length_m, 40), rng.uniform(w.z0_m, w.z1_m, 40)]
            p0, p1, p2 = uv[:, 0][None], uv[:, 1][None], uv[:, 2][None]
            qq = q[:, None]

            def cr(o, s, t):
                return (s[..., 0] - o[..., 0]) * (t[..., 1] - o[..., 1]) - (s[..., 1] - o[..., 1]) * (t[..., 0] - o[..., 0])

            c0, c1, c2 = cr(p0, p1, qq), cr(p1, p2, qq), cr(p2, p0, qq)
            inside = ((c0 >= 0) & (c1 >= 0) & (c2 >= 0)) | ((c0 <= 0) & (c1 <= 0) & (c2 <= 0))
            assert np.all(inside.sum(axis=1) == 1), (p, w.index)


def test_inside_building_matches_brute_force(cities):
    rng = np.random.default_rng(1)
    for p, c in cities.items():
        m = c.model
        tris = m.triangles_m()
        roof = (c.model_face_wall < 0) & (m.face_object >= 0)
        rt = tris[roof][..., :2]
        # points inside each footprint triangle (from the roofs) are inside
        r1, r2 = rng.random((2, len(rt), 1))
        s = np.sqrt(r1)
        pts = (1 - s) * rt[:, 0] + s * (1 - r2) * rt[:, 1] + s * r2 * rt[:, 2]
        pts = pts[min_edge_dist(c, pts) > 1e-6]
        assert c.inside_building(pts).all()
        assert inside_any(c, pts).all()
        # the roof triangles cover each footprint exactly
        for b in c.buildings:
            sel = roof & (m.face_object == b.object_id)
            assert abs(tri_areas(tris[sel]).sum() - shoelace(b.footprint_m)) < 1e-6 * shoelace(b.footprint_m)
        # random points anywhere agree with matplotlib's point-in-polygon
        q = rng.uniform(c.extent_m[0] - 5, c.extent_m[1] + 5, (20_000, 2))
        q = q[min_edge_dist(c, q) > 1e-6]
        assert np.array_equal(c.inside_building(q), inside_any(c, q))
        assert 0.1 < c.inside_building(q).mean() < 0.9
        # points on streets are outside
        for st in c.street_axes:
            r = st.rect_m
            sp = rng.uniform(r[0] + 1e-3, r[1] - 1e-3, (200, 2))
            assert not c.inside_building(sp).any() and not inside_any(c, sp).any()
            assert min_edge_dist(c, sp).min() > 1e-4


def test_sample_street_position(cities):
    for p, c in cities.items():
        for margin in (1.0, 2.0):
            rng = np.random.default_rng(7)
            pts = np.array([c.sample_street_position(rng, margin_m=margin) for _ in range(60)])
            assert pts.shape == (60, 2)
            assert not inside_any(c, pts).any()
            assert min_edge_dist(c, pts).min() >= margin - 1e-9
            for d in c.dynamic_objects:  # never inside a pedestrian or a vehicle
                assert np.all(np.hypot(*(pts - np.asarray(d.center_m)).T) > d.radius_m)
            assert np.all((pts >= c.extent_m[0]) & (pts <= c.extent_m[1]))
            if c.trees:
                tc = np.array([t.xy_m for t in c.trees])
                tr = np.array([t.crown_radius_m for t in c.trees])
                under = (np.linalg.norm(pts[:, None] - tc[None], axis=2) < tr[None]).any(axis=1)
                assert under.mean() < 0.2, (p, under.mean())
        again = np.array([c.sample_street_position(np.random.default_rng(7), margin_m=2.0)])
        first = c.sample_street_position(np.random.default_rng(7), margin_m=2.0)
        assert np.array_equal(again[0], first)
    with pytest.raises(ValueError):
        cities[Preset.ALLEY].sample_street_position(np.random.default_rng(0), margin_m=20.0)


def test_reality_extends_model(cities):
    for p, c in cities.items():
        m, r = c.model, c.reality
        nv, nf = len(m.vertices_m), m.n_faces
        assert r.vertices_m[:nv].tobytes() == m.vertices_m.tobytes()
        assert r.faces[:nf].tobytes() == m.faces.tobytes()
        assert np.array_equal(r.face_object[:nf], m.face_object)
        diff = r.face_class[:nf] != m.face_class
        fw = c.model_face_wall
        assert np.all(fw[diff] >= 0), "only facade classes change"
        changed_by_diff = set(np.unique(fw[diff]).tolist())
        changed_flag = {w.index for w in c.walls if w.changed}
        assert changed_by_diff == changed_flag
        # changed facades: share of the exposed ones in 10-20 %, each changed over >= 25 % of its area
        exposed = [w for w in c.walls if w.exposed]
        share = len(changed_flag) / len(exposed)
        assert 0.10 <= share <= 0.20, (p, share)
        assert changed_flag <= {w.index for w in exposed}
        areas = m.face_areas_m2()
        for wi in changed_flag:
            fi = fw == wi
            assert areas[fi & diff].sum() >= 0.25 * areas[fi].sum() - 1e-9
        # exposure, brute force: a wall is hidden when a building at least as tall stands right outside it
        for w in c.walls:
            a, e = np.asarray(w.p0_m), np.asarray(w.p1_m)
            probe = 0.5 * (a + e) + 0.3 * np.array([e[1] - a[1], a[0] - e[0]]) / w.length_m
            hidden = any(j != w.building and o.base_m <= w.z0_m and o.top_m >= w.z1_m
                         and Path(o.footprint_m).contains_point(probe) for j, o in enumerate(c.buildings))
            assert w.exposed == (not hidden)
        # the added objects: trees and dynamic objects only, in their id ranges and classes
        eo, ec = r.face_object[nf:], r.face_class[nf:]
        tree = (eo >= syn.TREE_ID_MIN) & (eo <= syn.TREE_ID_MAX)
        dyn = eo >= syn.DYNAMIC_ID_MIN
        assert np.all(tree | dyn)
        assert np.all(ec[tree] == FOLIAGE) and np.all(ec[dyn] == OTHERS)
        ids, counts = np.unique(eo[tree], return_counts=True)
        assert len(ids) == len(c.trees) and np.all((counts >= 8) & (counts <= 40))
        assert len(np.unique(eo[dyn])) == len(c.dynamic_objects)
        # nothing added stands inside a building
        ev = r.vertices_m[np.unique(r.faces[nf:])]
        assert not inside_any(c, ev[:, :2]).any()
        assert ev[:, 2].min() >= 0.0


def test_dynamic_object_sizes(cities):
    c = cities[Preset.STREET]
    r = c.reality
    kinds = {d.object_id: d.kind for d in c.dynamic_objects}
    assert set(kinds.values()) == {"pedestrian", "vehicle"}
    tris = r.triangles_m()
    for oid, kind in kinds.items():
        v = tris[r.face_object == oid].reshape(-1, 3)
        h = v[:, 2].max() - v[:, 2].min()
        span = max(np.ptp(v[:, 0]), np.ptp(v[:, 1]))
        if kind == "pedestrian":
            assert 1.5 <= h <= 1.9 and span <= 0.9
        else:
            assert 1.3 <= h <= 1.7 and 4.0 <= span <= 5.0


def test_presets_differ_as_specified(cities):
    st, fo, al = cities[Preset.STREET], cities[Preset.FOLIAGE], cities[Preset.ALLEY]
    assert all(4.0 <= s.width_m < 10.0 for s in al.street_axes)
    assert all(20.0 <= s.width_m <= 30.0 for s in st.street_axes)

    def n_trees(c):
        o = c.reality.face_object
        return len(np.unique(o[(o >= syn.TREE_ID_MIN) & (o <= syn.TREE_ID_MAX)]))

    assert n_trees(fo) > n_trees(st) > n_trees(al)
    assert n_trees(fo) > 100

    def tops(c):  # per physical building (a tower and its podium are one)
        g = {}
        for b in c.buildings:
            g[b.group_id] = max(g.get(b.group_id, 0.0), b.top_m)
        return np.array(list(g.values()))

    assert tops(st).mean() > tops(fo).mean()
    assert tops(st).max() > 80.0
    assert np.all((tops(fo) >= 15.0 - 1e-9) & (tops(fo) <= 40.0 + 1e-9))
    # street: varied footprints (L-shapes, podium + tower) and materials that differ building to building
    assert any(len(b.footprint_m) == 6 for b in st.buildings)
    assert any(b.base_m > 0 for b in st.buildings)
    assert len({b.style for b in st.buildings}) >= 4

    def facade_area(c):
        wall = c.model_face_wall >= 0
        a = c.model.face_areas_m2()
        return {k: a[wall & (c.model.face_class == k)].sum() / a[wall].sum() for k in (STONE, GLASS, METAL, OTHERS)}

    fa, fs = facade_area(al), facade_area(st)
    assert fa[STONE] > max(fa[GLASS], fa[METAL])  # alleys: mostly stone with window bands
    assert fa[METAL] < 0.15
    assert fs[GLASS] > fs[STONE] and fs[METAL] > 0.1  # street: glass curtain walls and metal panels
    # alley buildings are alike: few styles dominate and heights vary little
    styles = [b.style for b in al.buildings]
    assert max(styles.count(s) for s in set(styles)) / len(styles) > 0.6
    assert tops(al).std() / tops(al).mean() < tops(st).std() / tops(st).mean()


def test_params_and_bad_inputs():
    for p in Preset:
        prm = PRESETS[p]
        assert isinstance(prm, CityParams) and 0.10 <= prm.change_rate <= 0.20
        assert 10.0 <= prm.height_m[0] and prm.height_m[1] <= 150.0
    with pytest.raises(ValueError):
        make_city("downtown")
    with pytest.raises(ValueError):
        make_city("street", seed=-1)
    with pytest.raises(ValueError):
        make_city("street", size_m=30.0)
    small = make_city("foliage", 3, size_m=150.0)
    assert np.allclose(small.extent_m, [[-75, -75], [75, 75]])
    assert len(small.buildings) > 0
