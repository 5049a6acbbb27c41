"""Model-update benchmark (issue 15 item 4): change detection from localized queries.

On the synthetic street city (seed 0), whose *reality* re-clads a known share of facades
(truth: the model faces whose class differs in ``city.reality``):

1. ``--n-queries`` phone-like queries walk along one street (the east-west street nearest the
   centre): truth positions on the street every few metres, the phone 1.5 m above the
   ground, heading at the facades on either side (±30-100° off the walking direction) or
   along the street, pitch N(5°, 3°), roll N(0, 1°); labels rendered from the reality with
   pedestrians and vehicles void (ideal segmentation; trees stay foliage); priors with the
   paper's errors (GNSS Rayleigh, mean 8 m; |yaw| mean 20°; tilt 1°), stated accuracy
   8.6 m / 25°.  They go through :func:`semvps.update.update_model` (localization with
   ``--config``).
2. Changed surfaces among the seen ones (faces that received a weighted vote): precision
   (and with the right new class), recall; by count and by area.
3. Held-out views (``--n-heldout``, other poses on the same street): share of facade pixels
   (reality hits a building face of the model) whose class the model gets wrong, before and
   after, split into changed and unchanged faces (false repaints).
4. New queries (``--n-new``, other poses on the same street, same prior model) localized on
   the original and on the updated model: horizontal and yaw errors.

Run: ``.venv/bin/python bench/update_model.py [--n-queries 40] [--n-heldout 20] [--n-new 15]
[--config auto] [--seed 0]``; writes bench/results/update_model.json (and --plots DIR).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

import semvps  # noqa: E402
from semvps.camera import Intrinsics  # noqa: E402
from semvps.citymodel import synthetic  # noqa: E402
from semvps.demo import dynamic_as_void  # noqa: E402
from semvps.frames import Pose, wrap_deg  # noqa: E402
from semvps.render import RayCaster  # noqa: E402
from semvps.update import Frame, update_model  # noqa: E402

GNSS_MEAN_M = 8.0
YAW_MEAN_ABS_DEG = 20.0
TILT_STD_DEG = 1.0


def street_poses(city, rng: np.random.Generator, n: int, street) -> list[Pose]:
    """``n`` truth poses along ``street`` (axis 0), clear of facades, trees and traffic."""
    ax = street.axis  # 0: along x (east-west), 1: along y
    lo, hi = street.rect_m[0], street.rect_m[1]
    along = np.linspace(lo[ax] + 25.0, hi[ax] - 25.0, n) + rng.uniform(-2, 2, n)
    out = []
    for s in along:
        for _ in range(200):
            c = rng.uniform(lo[1 - ax] + 1.5, hi[1 - ax] - 1.5)
            xy = (s, c) if ax == 0 else (c, s)
            p = np.array([xy])
            if not (city.inside_building(p)[0] or city.facade_distance_m(p)[0] < 1.5 or city.near_dynamic(p, 1.0)[0]
                    or city.under_tree(p)[0]):
                break
            s += rng.uniform(-1, 1)
        r = rng.random()
        off = rng.uniform(30, 100) * (1 if r < 0.45 else -1) if r < 0.9 else rng.uniform(-20, 20)
        heading = (90.0 if ax == 0 else 0.0) + (180.0 if rng.random() < 0.5 else 0.0)  # walking either way
        out.append(Pose((float(xy[0]), float(xy[1]), 1.5), float(wrap_deg(heading + off)), float(rng.normal(5, 3)),
                        float(rng.normal(0, 1))))
    return out


def facing_changes(city, street) -> tuple[int, int]:
    """(exposed walls facing ``street``, of which changed in reality)."""
    n = ch = 0
    for w in city.walls:
        if not w.exposed:
            continue
        p0, p1 = np.array(w.p0_m), np.array(w.p1_m)
        d = p1 - p0
        out = np.array([d[1], -d[0]]) / np.hypot(*d)
        if any(street.contains(0.5 * (p0 + p1) + out * off)[0] for off in (1.0, 3.0, 6.0)):
            n += 1
            ch += int(w.changed)
    return n, ch


def prior_of(scene, truth: Pose, rng: np.random.Generator) -> dict:
    sigma = GNSS_MEAN_M / math.sqrt(math.pi / 2)
    err = rng.normal(0, sigma, 2)
    yerr = rng.normal(0, YAW_MEAN_ABS_DEG / math.sqrt(2 / math.pi))
    pos = scene.to_model(np.array([truth.position_m[0] + err[0], truth.position_m[1] + err[1], truth.position_m[2]]))
    return dict(position_model=tuple(float(v) for v in pos), yaw_deg=float(wrap_deg(truth.yaw_deg + yerr)),
                pitch_deg=float(np.clip(truth.pitch_deg + rng.normal(0, TILT_STD_DEG), -89, 89)),
                roll_deg=float(truth.roll_deg + rng.normal(0, TILT_STD_DEG)), accuracy_m=8.6, yaw_accuracy_deg=25.0)


def facade_errors(real_caster, model_n, face_obj, real_cls, poses, k, classes_before, classes_after, changed):
    """Pixel counts at held-out views: facade pixels, wrong before/after, split by changed faces."""
    c = dict(facade=0, wrong_before=0, wrong_after=0, unchanged_px=0, unchanged_wrong_after=0, changed_px=0,
             changed_wrong_after=0)
    for p in poses:
        dirs = k.rays_in_camera() @ p.world_from_camera.T
        h = real_caster.cast(np.asarray(p.position_m), dirs.reshape(-1, 3))
        f = h.prim[(h.prim >= 0) & (h.prim < model_n)]
        f = f[synthetic.is_building_id(face_obj[f])]
        c["facade"] += len(f)
        c["wrong_before"] += int(np.sum(classes_before[f] != real_cls[f]))
        c["wrong_after"] += int(np.sum(classes_after[f] != real_cls[f]))
        ch = changed[f]
        c["changed_px"] += int(ch.sum())
        c["changed_wrong_after"] += int(np.sum(classes_after[f][ch] != real_cls[f][ch]))
        c["unchanged_px"] += int((~ch).sum())
        c["unchanged_wrong_after"] += int(np.sum(classes_after[f][~ch] != real_cls[f][~ch]))
    return c


def localize_errors(loc, queries, config) -> list[dict]:
    out = []
    for lab, k, truth, prior in queries:
        r = loc.localize((lab, k), semvps.Prior(**prior), config)
        out.append({"error_m": float(math.hypot(r.pose.position_m[0] - truth.position_m[0], r.pose.position_m[1] - truth.position_m[1])),
                    "yaw_error_deg": float(abs(wrap_deg(r.pose.yaw_deg - truth.yaw_deg))), "status": r.status})
    return out


def summary(errs: list[dict]) -> dict:
    if not errs:
        return {"n": 0}
    e = np.array([x["error_m"] for x in errs])
    y = np.array([x["yaw_error_deg"] for x in errs])
    return {"n": len(e), "median_m": float(np.median(e)), "mean_m": float(e.mean()), "p90_m": float(np.percentile(e, 90)),
            "within_1m": float(np.mean(e <= 1)), "within_3m": float(np.mean(e <= 3)), "median_yaw_deg": float(np.median(y)),
            "ok": int(sum(x["status"] == "ok" for x in errs))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-queries", type=int, default=40)
    ap.add_argument("--n-heldout", type=int, default=20)
    ap.add_argument("--n-new", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--city-seed", type=int, default=0)
    ap.add_argument("--config", default="auto")
    ap.add_argument("--street", default="auto", help="auto (most changed facades) or AXIS:CENTER_M, e.g. 0:-42")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--fov-deg", type=float, default=120.0)
    ap.add_argument("--plots", type=Path, default=None)
    ap.add_argument("--out", default="update_model")
    ap.add_argument("--dump", type=Path, default=None, help="pickle the queries and localizations here (for re-running the evidence stage)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    city = synthetic.make_city("street", a.city_seed)
    model, reality = city.model, city.reality
    F = model.n_faces
    truth_cls = reality.face_class[:F]
    changed = truth_cls != model.face_class
    k = Intrinsics.from_fov(a.fov_deg, a.width, a.width * 3 // 4)
    if a.street == "auto":  # the street whose facades changed most (most to detect)
        street = max(city.street_axes, key=lambda s: facing_changes(city, s)[1])
    else:
        ax_, c_ = a.street.split(":")
        street = min([s for s in city.street_axes if s.axis == int(ax_)], key=lambda s: abs(s.center_m - float(c_)))
    rng = np.random.default_rng(a.seed)
    real = RayCaster(dynamic_as_void(reality))
    loc = semvps.Localizer(model)

    def queries(n, r):
        qs = []
        for p in street_poses(city, r, n, street):
            qs.append((real.perspective(p, k).labels, k, p, prior_of(model, p, r)))
        return qs

    train = queries(a.n_queries, rng)
    heldout = street_poses(city, np.random.default_rng(a.seed + 1000), a.n_heldout, street)
    new = queries(a.n_new, np.random.default_rng(a.seed + 2000))
    frames = [Frame(i, None, float(i), labels=lab, **pr) for i, (lab, kk, truth, pr) in enumerate(train)]
    t1 = time.perf_counter()
    res = update_model(loc, frames, k, config=a.config)
    t2 = time.perf_counter()
    if a.dump:
        import pickle

        a.dump.write_bytes(pickle.dumps({"train": train, "frames": res.frames, "heldout": heldout, "city_seed": a.city_seed}))
    pred = np.zeros(F, bool)
    new_cls = model.face_class.copy()
    for c in res.changes:
        pred[c.face] = True
        new_cls[c.face] = model.class_set.id(c.new_class)
    seen = np.zeros(F, bool)
    seen[res.evidence.seen_faces()] = True
    _, nv = res.evidence.totals()
    area = model.face_areas_m2()
    tp = pred & changed
    tp_cls = tp & (new_cls == truth_cls)
    sc = seen & changed
    sc2 = (nv >= 2) & changed

    def ratio(a_, b_):
        return float(a_) / float(b_) if b_ else float("nan")

    det = {
        "faces": int(F), "faces_changed_in_reality": int(changed.sum()), "faces_seen": int(seen.sum()),
        "changed_seen": int(sc.sum()), "changed_seen_2_views": int(sc2.sum()), "predicted": int(pred.sum()),
        "true_positives": int(tp.sum()), "true_positives_right_class": int(tp_cls.sum()),
        "precision": ratio(tp.sum(), pred.sum()), "precision_right_class": ratio(tp_cls.sum(), pred.sum()),
        "recall_seen": ratio((tp & seen).sum(), sc.sum()), "recall_seen_2_views": ratio((tp & sc2).sum(), sc2.sum()),
        "precision_area": ratio(area[tp].sum(), area[pred].sum()), "recall_seen_area": ratio(area[tp & seen].sum(), area[sc].sum()),
        "false_positives_by_pair": {},
    }
    for f in np.flatnonzero(pred & ~changed):
        key = f"{model.class_set.names[model.face_class[f]]}->{model.class_set.names[new_cls[f]]}"
        det["false_positives_by_pair"][key] = det["false_positives_by_pair"].get(key, 0) + 1
    hc = facade_errors(real, F, model.face_object, truth_cls, heldout, k, model.face_class, new_cls, changed)
    held = {**hc, "wrong_share_before": ratio(hc["wrong_before"], hc["facade"]),
            "wrong_share_after": ratio(hc["wrong_after"], hc["facade"]),
            "after_over_before": ratio(hc["wrong_after"], hc["wrong_before"]),
            "unchanged_wrong_share_after": ratio(hc["unchanged_wrong_after"], hc["unchanged_px"])}
    t3 = time.perf_counter()
    loc_new = semvps.Localizer(res.scene)
    e_orig = localize_errors(loc, new, a.config)
    e_upd = localize_errors(loc_new, new, a.config)
    t4 = time.perf_counter()
    used = [f for f in res.frames if f["used"]]
    train_err = []
    for f in res.frames:
        if "localization" in f:
            t = train[f["index"]][2]
            p = f["localization"]["position_local_m"]
            train_err.append(math.hypot(p[0] - t.position_m[0], p[1] - t.position_m[1]))
    out = {
        "scenario": "street", "city_seed": a.city_seed, "seed": a.seed, "config": a.config,
        "camera": {"fov_deg_diagonal": a.fov_deg, "width": k.width, "height": k.height},
        "street": {"axis": ["east-west", "north-south"][street.axis], "center_m": street.center_m, "width_m": street.width_m,
                   "facing_walls_exposed_changed": list(facing_changes(city, street))},
        "queries": a.n_queries, "frames_used": len(used),
        "frame_skips": [f["reason"] for f in res.frames if not f["used"]],
        "train_localization_error_m": {"median": float(np.median(train_err)),
                                       "p90": float(np.percentile(train_err, 90))} if train_err else None,
        "detection": det, "heldout": held,
        "new_queries": {"original": summary(e_orig), "updated": summary(e_upd),
                        "per_query": [{"original_m": o["error_m"], "updated_m": u["error_m"]} for o, u in zip(e_orig, e_upd)]},
        "decision_rule": res.rule.to_json(), "evidence_params": res.params.to_json(),
        "timing_s": {"setup": t1 - t0, "update_model": t2 - t1, "heldout": t3 - t2, "new_queries_both_models": t4 - t3,
                     **{f"update_{k_}": v for k_, v in res.timing_s.items()}},
    }
    if a.plots:
        from semvps.update.plots import plot_changes

        plot_changes(a.plots / "changes_plan.png", res, truth_changed=changed)
    p = write_json(a.out, out)
    print(f"frames used {len(used)}/{a.n_queries}; train loc. error median {out['train_localization_error_m']}")
    print(f"detection: {det['predicted']} predicted, precision {det['precision']:.3f} (right class {det['precision_right_class']:.3f}), "
          f"recall(seen) {det['recall_seen']:.3f}, recall(seen by 2+) {det['recall_seen_2_views']:.3f}; "
          f"area: P {det['precision_area']:.3f} R {det['recall_seen_area']:.3f}; changed seen {det['changed_seen']} "
          f"FP {det['false_positives_by_pair']}")
    print(f"held-out facade pixels wrong: before {held['wrong_share_before']:.4f} after {held['wrong_share_after']:.4f} "
          f"(ratio {held['after_over_before']:.3f}); unchanged faces wrong after {held['unchanged_wrong_share_after']:.5f}")
    print(f"new queries: original {summary(e_orig)}\n             updated  {summary(e_upd)}")
    print(f"timing {out['timing_s']}; wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
