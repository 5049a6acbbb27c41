"""Partial facade changes (issue 23): large faces split into cells, a change decided per cell,
small regions dropped, the written model keeps every untouched face."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from semvps.camera import Intrinsics
from semvps.citymodel.scene import Scene
from semvps.classes import GLASS, OTHERS, STONE
from semvps.frames import Pose
from semvps.render import RayCaster
from semvps.update import EvidenceAccumulator, EvidenceParams
from semvps.update.decide import Change, DecisionRule
from semvps.update.split import decide_regions, keep_regions, refined_scene, split_faces, wall_faces

K = Intrinsics.from_fov(90.0, 320, 240)


def _wall_scene(w=8.0, h=6.0):
    """Ground (others) + one stone wall on the plane y = 10 (x in [-w/2, w/2], z in [0, h]) as one quad."""
    v = np.array([[-w / 2, 10, 0], [w / 2, 10, 0], [w / 2, 10, h], [-w / 2, 10, h],
                  [-40, -40, 0], [40, -40, 0], [40, 40, 0], [-40, 40, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return Scene(v, f, np.array([STONE, STONE, OTHERS, OTHERS]), face_object=np.array([0, 0, -1, -1]))


def test_split_faces_tiles_each_face_exactly():
    sc = _wall_scene()
    cells, parent = split_faces(sc, 1.5)
    e = np.linalg.norm(cells.triangles_m()[:, [1, 2, 0]] - cells.triangles_m(), axis=2).max(1)
    assert e.max() <= 1.5 + 1e-9
    a, ac = sc.face_areas_m2(), cells.face_areas_m2()
    assert np.allclose(np.bincount(parent, ac, minlength=sc.n_faces), a)  # the cells cover their face, no more
    assert np.array_equal(cells.face_class, sc.face_class[parent]) and np.array_equal(cells.face_object, sc.face_object[parent])
    n = np.cross(*(cells.triangles_m()[:, [1, 2]] - cells.triangles_m()[:, [0]]).transpose(1, 0, 2))
    pn = np.cross(*(sc.triangles_m()[:, [1, 2]] - sc.triangles_m()[:, [0]]).transpose(1, 0, 2))
    assert (np.einsum("ij,ij->i", n, pn[parent]) > 0).all()  # same orientation
    with pytest.raises(ValueError, match="max_edge_m"):
        split_faces(sc, 0)


def _change(face, cls="glass"):
    return Change(face, 0, "stone", cls, 0.9, 0.1, [0, 1], [], {}, 10, 0.0)


def test_keep_regions_drops_small_islands_and_refined_scene_keeps_untouched_faces():
    sc = _wall_scene()
    cells, parent = split_faces(sc, 1.5)
    area = cells.face_areas_m2()
    wall = np.flatnonzero(parent < 2)
    c = cells.triangles_m().mean(1)
    block = wall[(c[wall, 0] < -1.0) & (c[wall, 2] < 3.0)]  # one connected block of the wall (~9 m²)
    lone = wall[np.argmax(c[wall, 0] + c[wall, 2])]  # one cell in the far corner
    kept = keep_regions(cells, [_change(int(f)) for f in block] + [_change(int(lone))], 1.0)
    assert {ch.face for ch in kept} == set(block.tolist()) and area[block].sum() >= 1.0 > area[lone]
    assert len({ch.surface_group for ch in kept}) == 1
    assert keep_regions(cells, [_change(int(lone))], 0.0)[0].face == lone
    out, idx = refined_scene(sc, cells, parent, kept)
    assert np.isclose(out.face_areas_m2().sum(), sc.face_areas_m2().sum())  # the same surfaces
    ground = sc.triangles_m()[2:]
    assert any(np.allclose(t, ground[0]) for t in out.triangles_m())  # the untouched ground kept as it was
    assert (out.face_class[idx] == GLASS).all()
    assert np.isclose(out.face_areas_m2()[out.face_class == GLASS].sum(), area[block].sum())


def test_a_partial_change_of_one_quad_is_found_per_cell_and_not_per_face():
    """Reality: the left 3 m x 3 m of the 8 x 6 m stone quad is glass. Views from the street
    (three positions): per face nothing changes (most of the quad is still stone); per cell
    the glass block changes and no stone cell does."""
    model = _wall_scene()
    fine, fpar = split_faces(model, 0.5)
    c = fine.triangles_m().mean(1)
    patch = (fpar < 2) & (c[:, 0] < -1.0) & (c[:, 2] < 3.0)
    real = fine.face_class.copy()
    real[patch] = GLASS
    reality = Scene(fine.vertices_m, fine.faces, real, face_object=fine.face_object)
    poses = [Pose((x, -2.0, 1.5), 0.0, 15.0, 0.0) for x in (-3.0, 0.0, 3.0)]
    with RayCaster(reality) as rr:
        labs = [rr.perspective(p, K).labels for p in poses]
    cells, parent = split_faces(model, 1.5, wall_faces(model))
    res = lambda p: SimpleNamespace(pose=p, status="ok", reason="", uncertainty=SimpleNamespace(horizontal_accuracy_m=0.5))  # noqa: E731
    params = EvidenceParams(align=False)
    found = {}
    for name, scene, rule in (("face", model, DecisionRule(pool_surfaces=False)), ("cell", cells, DecisionRule(pool_surfaces=False))):
        with RayCaster(scene) as rc:
            acc = EvidenceAccumulator(rc, params, rule, keep_views=True)
            for i, (p, lab) in enumerate(zip(poses, labs)):
                acc.add(lab, K, res(p), index=i)
            found[name] = acc.changes() if name == "face" else decide_regions(acc.evidence, rule, 1.0)
    assert found["face"] == []
    kept = found["cell"]
    assert kept and all(ch.new_class == "glass" for ch in kept) and len({ch.surface_group for ch in kept}) == 1
    cc = cells.triangles_m().mean(1)
    f = np.array([ch.face for ch in kept])
    assert (cc[f, 0] < -1.0 + 0.5).all() and (cc[f, 2] < 3.0 + 0.5).all()  # never outside the re-clad block (cell size)
    a = cells.face_areas_m2()
    truth_area = 9.0
    assert a[f].sum() >= 0.8 * truth_area  # 8.25 of the 9 m²


def test_update_model_with_cells_repaints_a_run_across_quads_and_writes_it(tmp_path):
    """The box world of test_update: the south wall (5 x 5 m quads) re-clad in glass over x < -2.5 m,
    z < 7.5 m (one and a half quads wide, one and a half high). Per face the pooled rule repaints
    nothing; with cells update_model repaints that run and no stone elsewhere; the OBJ reloads."""
    from test_update import K as BOX_K
    from test_update import StubLocalizer, box_world, frames_at, views_of

    import semvps
    from semvps.update import update_model, write_obj

    model, _, W = box_world(None)
    fine, fpar = split_faces(model, 0.5, wall_faces(model))
    c = fine.triangles_m().mean(1)
    south = np.isin(fpar, np.flatnonzero(W == "south"))
    patch = south & (c[:, 0] < -2.5) & (c[:, 2] < 7.5)
    real = fine.face_class.copy()
    real[patch] = GLASS
    reality = Scene(fine.vertices_m, fine.faces, real, fine.origin_m, fine.crs, fine.class_set, fine.face_object)
    frames = frames_at(model, reality, views_of("south"))
    per_face = update_model(StubLocalizer(model), frames, BOX_K)
    assert per_face.changes == []  # most of the wall is still stone: the surface keeps its label
    res = update_model(StubLocalizer(model), frames, BOX_K, cell_edge_m=1.5)
    assert res.changes and {ch.new_class for ch in res.changes} == {"glass"}
    cc = res.cells.triangles_m().mean(1)
    f = np.array([ch.face for ch in res.changes])
    assert (cc[f, 0] < -2.5 + 1.0).all() and (cc[f, 2] < 7.5 + 1.0).all()  # nothing outside the run (a cell's size)
    assert np.isin(res.parent[f], np.flatnonzero(W == "south")).all()
    area = res.cells.face_areas_m2()[f].sum()
    assert area >= 0.7 * 7.5 * 7.5
    js = res.to_json()["summary"]
    assert js["cells_changed"] == len(f) and js["faces_with_changed_cells"] >= 3 and js["area_changed_m2"] == pytest.approx(area, abs=1e-3)
    assert all(len(ch["triangle_model_m"]) == 3 for ch in res.to_json()["changes"])
    out = write_obj(res.scene, tmp_path / "updated.obj")
    back = semvps.load_scene(str(out), model.crs)
    from semvps.update.textures import class_areas_m2

    ga = class_areas_m2(back)  # the faces are the input's: the partly changed ones carry label textures
    assert back.n_faces == model.n_faces and ga["glass"] == pytest.approx(area, rel=0.02)
    assert ga["stone"] == pytest.approx(model.face_areas_m2()[model.face_class == STONE].sum() - area, rel=0.02)


def test_a_small_reclad_keeps_its_votes_and_sky_and_model_edges_keep_their_margin():
    """The boundary margin (evidence.py): at 10 m with K's focal length of 200 px ``e_px = 1.5 + 200 (0.3 / 10
    + rad(0.3°)) = 8.5 px``.  A 0.75 m glass patch on the uniform stone quad is 15 px wide, so no pixel lies
    ``e_px`` from its outline: with the full margin at the query's stone/glass edges (``surface_edge_margin=1``)
    it casts no weighted glass vote; with half of it (the default) its interior votes.  A view without the patch
    has only sky, ground (a model class and object edge) and wall edges: both settings weigh it the same."""
    from semvps.update.evidence import Evidence, view_evidence

    model = _wall_scene(w=3.0, h=4.0)  # the patch 1.1 m (22 px) from the wall's sides, 1.6 m from its top
    fine, _ = split_faces(model, 0.1, wall_faces(model))  # the wall only (not the 80 m ground)
    c = fine.triangles_m().mean(1)
    patch = (np.abs(c[:, 1] - 10) < 1e-6) & (np.abs(c[:, 0]) < 0.36) & (np.abs(c[:, 2] - 2.0) < 0.36)
    area_m2 = fine.face_areas_m2()[patch].sum()
    assert 0.5 < area_m2 < 0.6  # ~0.75 m a side
    real = fine.face_class.copy()
    real[patch] = GLASS
    pose = Pose((0.0, 0.0, 2.0), 0.0, 0.0, 0.0)  # facing the wall (y = 10), the patch at the image centre
    with RayCaster(Scene(fine.vertices_m, fine.faces, real, face_object=fine.face_object)) as rr, RayCaster(model) as mc:
        with_patch = rr.perspective(pose, K).labels
        without = mc.perspective(pose, K).labels
        assert K.fx == pytest.approx(200.0)
        assert (with_patch == GLASS).sum() == pytest.approx(area_m2 * (K.fx / 10) ** 2, rel=0.1)  # 20 px a metre at 10 m

        def votes(labels, share):
            ev = Evidence(mc, EvidenceParams(align=False, surface_edge_margin=share))
            v = view_evidence(ev, labels, K, pose, 1.0)
            return v.counts.sum(0)

        assert votes(with_patch, 1.0)[GLASS] == 0.0
        assert votes(with_patch, 0.5)[GLASS] > 1.0  # its interior pixels vote (weights up to ~0.5: 6.5 px of 4.3-8.5)
        assert np.array_equal(votes(without, 0.5), votes(without, 1.0))
    with pytest.raises(ValueError, match="surface_edge_margin"):
        EvidenceParams(surface_edge_margin=1.5)
