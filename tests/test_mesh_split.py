"""A bare mesh (one OBJ, no groups) split into buildings, and its ground against the same
model with its objects."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from semvps.citymodel.ground import base_points, building_components
from semvps.citymodel.load import load_model
from semvps.render import RayCaster
from semvps.search.candidates import ground_below

DATA = Path(__file__).parent / "data" / "citymodels"


def write_bare_obj(path: Path, verts_model: np.ndarray, faces: np.ndarray, unshared: bool = False) -> Path:
    """Triangles as one OBJ without groups or materials (``unshared``: every face its own vertices)."""
    if unshared:
        v = verts_model[faces].reshape(-1, 3)
        f = np.arange(len(v)).reshape(-1, 3)
    else:
        v, f = verts_model, faces
    lines = [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")
    return path


def street_ground_difference(ref_scene, scene, n=4000, seed=0) -> np.ndarray:
    """|ground of ``scene`` - ground of ``ref_scene``| at random street points of the reference's
    extent (points whose first surface seen from above is the reference's ground)."""
    rng = np.random.default_rng(seed)
    lo, hi = ref_scene.bounds_m()
    b = ref_scene.face_object >= 0
    blo, bhi = ref_scene.vertices_m[np.unique(ref_scene.faces[b])].min(0), ref_scene.vertices_m[np.unique(ref_scene.faces[b])].max(0)
    xy = blo[:2] + rng.random((n, 2)) * (bhi[:2] - blo[:2])
    with RayCaster(ref_scene) as rc:
        h = rc.cast(np.column_stack([xy, np.full(len(xy), hi[2] + 10)]), np.broadcast_to([0, 0, -1.0], (len(xy), 3)))
        street = (h.prim >= 0) & (ref_scene.face_object[np.clip(h.prim, 0, None)] < 0)
        z1, ok1 = ground_below(rc, xy)
    loc = scene.to_local(ref_scene.to_model(np.column_stack([xy, np.zeros(len(xy))])))[:, :2]
    with RayCaster(scene) as rc:
        z2, ok2 = ground_below(rc, loc)
    z2 = z2 + scene.origin_m[2] - ref_scene.origin_m[2]
    keep = street & ok1 & ok2
    assert keep.sum() > 0.3 * n
    return np.abs(z2 - z1)[keep]


def test_zurich_as_one_mesh_has_the_ground_of_its_buildings(tmp_path, zurich_path=DATA / "zurich_subset_lod2.city.json"):
    ref = load_model(zurich_path)
    assert ref.report.ground["method"] == "tin" and ref.report.ground["bases"] == 49
    sc = ref.scene
    b = sc.face_object >= 0
    for unshared in (False, True):
        obj = write_bare_obj(tmp_path / f"zurich_{unshared}.obj", sc.to_model(sc.vertices_m), sc.faces[b], unshared)
        m = load_model(obj, crs="EPSG:2056")
        g = m.report.ground
        assert m.report.objects == 1 and g["method"] == "tin"
        # the buildings the mesh falls into (parts that touch are one): between the parts
        # of the 49 buildings that touch and all 210 parts
        assert 49 <= g["buildings"] <= 210 and g["bases"] >= 40
        assert abs(g["relief_m"] - ref.report.ground["relief_m"]) < 5.0
        d = street_ground_difference(sc, m.scene)
        assert np.median(d) <= 0.5 and np.percentile(d, 95) <= 1.5, (np.median(d), np.percentile(d, 95))


def _box(x0, y0, z0, sx, sy, sz):
    c = np.array([[x0, y0, z0], [x0 + sx, y0, z0], [x0 + sx, y0 + sy, z0], [x0, y0 + sy, z0]], float)
    v = np.concatenate([c, c + [0, 0, sz]])
    q = [(0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7), (4, 5, 6, 7), (0, 3, 2, 1)]
    f = np.array([t for a, b, c_, d in q for t in ((a, b, c_), (a, c_, d))])
    return v, f


def _mesh(boxes):
    vs, fs, n = [], [], 0
    for v, f in boxes:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def test_unshared_vertices_weld_into_buildings():
    # two boxes side by side with common corners (one building), one apart, and a box on the
    # first one's roof touching it at no vertex (a part of its own: no base, see below)
    V, F = _mesh([_box(0, 0, 0, 10, 10, 10), _box(10, 0, 0, 8, 10, 6), _box(40, 0, 2, 10, 10, 8), _box(2, 2, 10, 3, 3, 2)])
    n, comp = building_components(V, F)
    assert n == 3 and len(np.unique(comp[:24])) == 1
    Vu = V[F].reshape(-1, 3) + np.random.default_rng(0).uniform(-0.003, 0.003, (len(F) * 3, 3))  # unshared, 3 mm noise
    Fu = np.arange(len(Vu)).reshape(-1, 3)
    nu, compu = building_components(Vu, Fu)
    assert nu == 3 and np.array_equal(compu, comp)  # the same buildings
    # a gap wider than the welding tolerance keeps faces apart
    nf, _ = building_components(Vu + np.repeat(np.arange(len(Fu))[:, None] * [0.0, 0.0, 0.05], 3, axis=0), Fu)
    assert nf == len(Fu)


def test_base_points_are_wall_bottoms_with_nothing_below():
    V, F = _mesh([_box(0, 0, 0, 10, 10, 10), _box(40, 0, 2, 10, 10, 8), _box(2, 2, 10, 3, 3, 2)])
    bp = base_points(V, F)
    z = np.unique(np.round(bp[:, 2], 3))
    assert set(z.tolist()) == {0.0, 2.0}  # the roof box's bottom (z 10) sits on the first box: no base
    assert len(bp) == 8


def test_sloping_site_bare_mesh_ground_follows_every_wall(tmp_path):
    # boxes on a 8 % slope whose bottoms follow the terrain (a mapping office's LoD2 on a hill)
    rng = np.random.default_rng(3)
    boxes = []
    for i in range(5):
        for j in range(5):
            x0, y0 = i * 30.0, j * 30.0
            v, f = _box(x0, y0, 0.0, rng.uniform(10, 18), rng.uniform(10, 18), rng.uniform(8, 30))
            v[:4, 2] = 0.08 * v[:4, 0]  # bottom corners on the plane z = 0.08 x, a flat roof above
            v[4:, 2] += 0.08 * (x0 + 20.0)
            boxes.append((v + [2684000.0, 1246000.0, 400.0], f))
    V, F = _mesh(boxes)
    m = load_model(write_bare_obj(tmp_path / "hill.obj", V, F, unshared=True), crs="EPSG:2056")
    assert m.report.ground["buildings"] == 25 and m.report.ground["bases"] == 25
    xy = rng.uniform([5, 5], [125, 125], (500, 2)) + [2684000.0, 1246000.0]
    sc = m.scene
    with RayCaster(sc) as rc:
        z, ok = ground_below(rc, sc.to_local(np.column_stack([xy, np.zeros(len(xy))]))[:, :2])
    err = np.abs(z + sc.origin_m[2] - (400.0 + 0.08 * (xy[:, 0] - 2684000.0)))
    assert ok.all() and err.max() < 0.01
