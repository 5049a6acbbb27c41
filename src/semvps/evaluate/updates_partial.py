"""Partial re-clads on a one-mesh model, measured (issue 23): cells vs faces.

A synthetic city (``make_city(scenario, city_seed)``) whose model is made like a plain OBJ with
materials (one object per material, facades as large quads: the city's own ~10 m² wall
triangles); its *reality* re-clads rectangles of the facades facing one street (2-30 m²,
runs across adjacent quads or inside one, ``share`` of that facade area, each to another
facade class), drawn on a 0.6 m cell split of the model (so the truth does not follow the
evidence's 1.5 m cells).  ``n_views`` phone-like views along the street (the update study's
poses) render the reality; each view enters the evidence at its true pose perturbed by
``pose_noise_m`` / ``pose_noise_deg`` (the evidence's alignment then runs as after a
localization; no localization is run: this measures the decision below the face, not the
search), status ``ok``.  The same views are decided per face (the default pooled rule and
``pool_surfaces=False``) and per cell (:mod:`semvps.update.split`).  Measures by area:
precision, recall of the changed area seen by 2+ views, and held-out views' share of wrong
facade pixels before and after, on changed and unchanged area.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

__all__ = ["partial_study"]


def _facing_walls(city, street):
    out = []
    for w in city.walls:
        if not w.exposed:
            continue
        p0, p1 = np.array(w.p0_m), np.array(w.p1_m)
        d = p1 - p0
        n = np.array([d[1], -d[0]]) / np.hypot(*d)
        if any(street.contains(0.5 * (p0 + p1) + n * off)[0] for off in (1.0, 3.0, 6.0)):
            out.append((w, p0, p1, n))
    return out


def _patches(walls, rng, share: float):
    """Rectangles (wall index, s0, s1, z0, z1) of 2-30 m² until ``share`` of the walls' area (up to 30 m high)."""
    areas = np.array([np.hypot(*(p1 - p0)) * min(w.z1_m, 30.0) for w, p0, p1, _ in walls])
    target = share * areas.sum()
    out, got = [], 0.0
    for _ in range(1000):
        if got >= target:
            break
        i = int(rng.choice(len(walls), p=areas / areas.sum()))
        w, p0, p1, _ = walls[i]
        L = np.hypot(*(p1 - p0))
        a = rng.uniform(2.0, 30.0)
        h = rng.uniform(1.0, min(6.0, a / 1.0))
        wdt = min(a / h, L)
        s0 = rng.uniform(0, max(1e-3, L - wdt))
        z0 = rng.uniform(0, max(1e-3, min(w.z1_m, 30.0) - h))
        out.append((i, s0, s0 + wdt, z0, z0 + h))
        got += wdt * h
    return out


def _in_patches(points, walls, patches) -> np.ndarray:
    """(N,) index of the patch containing each point (on its wall plane within 5 cm), -1 none."""
    out = np.full(len(points), -1, np.int64)
    for k, (i, s0, s1, z0, z1) in enumerate(patches):
        w, p0, p1, n = walls[i]
        d = (p1 - p0) / np.hypot(*(p1 - p0))
        rel = points[:, :2] - p0
        s = rel @ d
        off = rel @ n
        m = (np.abs(off) < 0.05) & (s >= s0) & (s <= s1) & (points[:, 2] >= z0) & (points[:, 2] <= z1)
        out[m & (out < 0)] = k
    return out


def _cell_of(caster, points, normals) -> np.ndarray:
    """The face of ``caster``'s scene under each point (a short ray from 5 cm in front, against the normal)."""
    o = points + 0.05 * normals
    h = caster.cast(o, -normals)
    return np.where(h.t < 0.2, h.prim, -1)


def partial_study(scenario: str = "street", city_seed: int = 5, n_views: int = 40, n_heldout: int = 20, share: float = 0.05,
                  seed: int = 0, cell_edge_m: float = 1.0, min_change_m2: float = 1.0, pose_noise_m: float = 0.3,
                  pose_noise_deg: float = 0.5, width_px: int = 640, fov_deg: float = 120.0, params=None,
                  methods: tuple[str, ...] = ("pooled", "faces", "cells")) -> dict:
    from ..camera import Intrinsics
    from ..citymodel import synthetic
    from ..citymodel.scene import Scene
    from ..classes import GLASS, METAL, STONE
    from ..frames import Pose
    from ..render import RayCaster
    from ..update.accumulate import EvidenceAccumulator
    from ..update.cells import cell_params
    from ..update.decide import DecisionRule
    from ..update.split import decide_regions, split_faces
    from .updates import _pick_street, street_poses

    t0 = time.perf_counter()
    city = synthetic.make_city(scenario, int(city_seed))
    m0 = city.model
    # a plain OBJ with materials: one object per material (no buildings), the city's large facade triangles
    model = Scene(m0.vertices_m, m0.faces, m0.face_class, m0.origin_m, m0.crs, m0.class_set,
                  np.where(synthetic.is_building_id(m0.face_object), m0.face_class.astype(np.int32), -1), name="one-mesh")
    bld = synthetic.is_building_id(m0.face_object)
    st = _pick_street(city, "auto")
    walls = _facing_walls(city, st)
    rng = np.random.default_rng(seed)
    patches = _patches(walls, rng, share)
    from ..update.split import wall_faces

    mc_ = model.triangles_m().mean(1)
    near = np.zeros(model.n_faces, bool)
    for i, *_ in patches:  # the reality's 0.6 m cells: only on the walls that carry a patch
        w, p0, p1, n = walls[i]
        d = (p1 - p0) / np.hypot(*(p1 - p0))
        rel = mc_[:, :2] - p0
        s = rel @ d
        near |= (np.abs(rel @ n) < 0.05) & (s >= -1) & (s <= np.hypot(*(p1 - p0)) + 1)
    fine, fpar = split_faces(model, 0.6, near & bld)
    ftri = fine.triangles_m()
    fc = ftri.mean(1)
    fn = np.cross(ftri[:, 1] - ftri[:, 0], ftri[:, 2] - ftri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    pk = _in_patches(fc, walls, patches)
    pk[~bld[fpar]] = -1
    real_cls = fine.face_class.copy()
    facade = np.array([STONE, GLASS, METAL])
    for k in range(len(patches)):
        sel = pk == k
        if not sel.any():
            continue
        cur = np.bincount(real_cls[sel], minlength=256).argmax()
        real_cls[sel] = rng.choice(facade[facade != cur])
    reality = Scene(fine.vertices_m, fine.faces, real_cls, fine.origin_m, fine.crs, fine.class_set, fine.face_object)
    farea = fine.face_areas_m2()
    fchanged = real_cls != fine.face_class
    k = Intrinsics.from_fov(float(fov_deg), int(width_px), int(width_px) * 3 // 4)
    cells, cpar = split_faces(model, cell_edge_m, wall_faces(model))
    out = {"scenario": scenario, "city_seed": city_seed, "views": n_views, "heldout": n_heldout, "patches": len(patches),
           "patch_area_m2": float(farea[fchanged].sum()),
           "facing_facade_area_m2": float(sum(np.hypot(*(p1 - p0)) * w.z1_m for w, p0, p1, _ in walls)),
           "faces": int(model.n_faces), "cells": int(cells.n_faces), "cell_edge_m": cell_edge_m,
           "min_change_m2": min_change_m2, "pose_noise": [pose_noise_m, pose_noise_deg], "methods": {}}
    with RayCaster(reality) as real, RayCaster(model) as mc, RayCaster(cells) as cc:
        views = street_poses(city, rng, n_views, st)
        held = street_poses(city, np.random.default_rng(seed + 1000), n_heldout, st)
        labs = [real.perspective(p, k).labels for p in views]
        # the truth's own 'seen by 2+ views': reality cells hit by the pixels of 2+ views at the evidence's width
        from ..update.evidence import EvidenceParams, resample_labels

        # the evidence images are the product's (semvps.update.cells.cell_params: at least 640 wide for
        # cells; the study once ran the cells at the faces' 320 px and under-counted what the CLI learns)
        base = params or EvidenceParams()
        _, ke = resample_labels(labs[0], k, cell_params(base).width_px)
        n_seen = np.zeros(fine.n_faces, np.int64)
        for p in views:
            h = real.cast(np.asarray(p.position_m), (ke.rays_in_camera() @ p.world_from_camera.T).reshape(-1, 3))
            n_seen[np.unique(h.prim[h.prim >= 0])] += 1
        truth_seen2 = n_seen >= 2
        out["changed_area_seen_2_views_m2"] = float(farea[fchanged & truth_seen2].sum())
        fine_face = _cell_of(mc, fc, fn)  # each fine cell's model face
        fine_cell = _cell_of(cc, fc, fn)  # ... and its evidence cell
        ok = (fine_face >= 0) & (fine_cell >= 0)
        out["fine_cells_unmapped"] = int((~ok).sum())
        runs = {"pooled": ("faces (pooled surfaces)", mc, DecisionRule(), False),
                "faces": ("faces (per face)", mc, DecisionRule(pool_surfaces=False), False),
                "cells": (f"cells {cell_edge_m:g} m", cc, DecisionRule(pool_surfaces=False), True)}
        for name, caster, rule, regions in (runs[m] for m in methods):
            ts = time.perf_counter()
            acc = EvidenceAccumulator(caster, cell_params(base) if regions else base, rule=rule, keep_views=True)
            r2 = np.random.default_rng(seed + 7)
            for i, (p, lab) in enumerate(zip(views, labs)):
                q = Pose((p.position_m[0] + r2.normal(0, pose_noise_m), p.position_m[1] + r2.normal(0, pose_noise_m),
                          p.position_m[2]), p.yaw_deg + r2.normal(0, pose_noise_deg), p.pitch_deg + r2.normal(0, pose_noise_deg),
                          p.roll_deg + r2.normal(0, pose_noise_deg))
                res = SimpleNamespace(pose=q, status="ok", reason="", uncertainty=SimpleNamespace(horizontal_accuracy_m=1.0))
                acc.add(lab, k, res, index=i)
            ch = decide_regions(acc.evidence, rule, min_change_m2) if regions else acc.changes()
            unit = fine_cell if regions else fine_face
            sc = caster.scene
            new_cls = sc.face_class.copy()
            for c in ch:
                new_cls[c.face] = sc.class_set.id(c.new_class)
            _, nv = acc.evidence.totals()
            after = np.where(ok, new_cls[np.maximum(unit, 0)], fine.face_class)
            pred = ok & (after != fine.face_class)
            seen2 = ok & (nv[np.maximum(unit, 0)] >= 2)
            tp = pred & fchanged & (after == real_cls)
            a = lambda m: float(farea[m].sum())  # noqa: E731
            # held-out views: facade pixels of the reality, wrong before / after
            wb = wa = tot = wa_unch = unch = wa_ch = chp = 0
            for p in held:
                h = real.cast(np.asarray(p.position_m), (k.rays_in_camera() @ p.world_from_camera.T).reshape(-1, 3))
                f = h.prim[h.prim >= 0]
                f = f[bld[fpar[f]]]
                tot += len(f)
                wb += int((fine.face_class[f] != real_cls[f]).sum())
                wa += int((after[f] != real_cls[f]).sum())
                c_ = fchanged[f]
                chp += int(c_.sum())
                wa_ch += int((after[f][c_] != real_cls[f][c_]).sum())
                unch += int((~c_).sum())
                wa_unch += int((after[f][~c_] != real_cls[f][~c_]).sum())
            out["methods"][name] = {
                "units_changed": len(ch), "area_predicted_m2": a(pred), "area_true_positive_m2": a(tp),
                "precision_area": a(tp) / a(pred) if a(pred) else None,
                "recall_seen_2_views_area": a(tp & seen2) / a(fchanged & seen2) if a(fchanged & seen2) else None,
                "changed_area_seen_2_views_m2": a(fchanged & seen2),
                "recall_truth_seen_2_views_area": a(tp & truth_seen2) / a(fchanged & truth_seen2) if a(fchanged & truth_seen2) else None,
                "recall_area": a(tp) / a(fchanged),
                "heldout_facade_px": tot, "wrong_before": wb / max(1, tot), "wrong_after": wa / max(1, tot),
                "wrong_after_on_unchanged": wa_unch / max(1, unch), "wrong_after_on_changed": wa_ch / max(1, chp),
                "seconds": time.perf_counter() - ts}
    out["seconds"] = time.perf_counter() - t0
    return out
