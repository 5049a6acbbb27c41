"""Benchmark: localizing on a sloping city from its bare-mesh export (issue 21's goals).

    python bench/slope_bare_mesh.py [--queries 6] [--seed 0] [--preset street-slope]
                                    [--out bench/results/slope_bare_mesh.json]

Generates ``synthetic:PRESET:SEED`` (a city on a 5-10 % grade), writes its model as one
bare OBJ (``save_bare_obj``: no groups, no materials, no ground, as LoD2 downloads are) and
loads it as a user would (``load_scene``: split into buildings, TIN through the wall bases).
Queries are rendered from the city's reality at street positions, the camera 1.5 m above the
true ground, 90° wide; the prior is a phone's (GNSS about 3 m off, stated accuracy 5 m, compass 5°
off, stated 10°). Each query is localized with the ``auto`` configuration in the ``coarse``
class set (what ``--class-set auto`` picks for an LoD2 model; a bare mesh carries no
materials) on the model with its objects and on the bare mesh, once with a prior without
altitude (the cameras at the ground + 1.5 m) and once with the true altitude stated to 0.5 m
(``Prior(position_model=(E, N, U), altitude_accuracy_m=0.5)``, the U 0.3 m off). Prints per
query and the means: horizontal error, camera-height error (answer minus truth), and the
goals: bare-mesh mean error within 10 % of the objects' one, heights within 0.3 m.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run(preset: str = "street-slope", seed: int = 0, n_queries: int = 6, size_m: float | None = None,
        width_px: int = 320, config: str = "auto", progress=print) -> dict:
    import semvps
    from semvps.api import load_scene, scene_in_class_set
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.citymodel.export import save_bare_obj
    from semvps.frames import Pose, wrap_deg
    from semvps.query import Query
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    city = synthetic.make_city(preset, seed, size_m=size_m)
    with tempfile.TemporaryDirectory() as tmp:
        obj = save_bare_obj(city.model, Path(tmp) / "bare.obj")
        t0 = time.perf_counter()
        bare = load_scene(obj, city.model.crs, class_set="coarse")
        load_s = time.perf_counter() - t0
    # the city in the coarse class set, as load_scene("synthetic:...", class_set="coarse") gives it
    objects = scene_in_class_set(city.model, "coarse", building_faces=synthetic.is_building_id(city.model.face_object))
    reality = scene_in_class_set(city.reality, "coarse", building_faces=synthetic.is_building_id(city.reality.face_object))
    h_px = int(round(width_px * 0.75))
    f_px = width_px / 2 / np.tan(np.radians(90.0) / 2)  # a 90° horizontal field of view
    cam = Intrinsics(f_px, f_px, width_px / 2, h_px / 2, width_px, h_px)
    rng = np.random.default_rng(seed)
    rows = []
    with RayCaster(reality) as rr, RayCaster(city.model) as rm, semvps.Localizer(objects) as lo, semvps.Localizer(bare) as lb:
        for i in range(n_queries):
            xy = np.asarray(city.sample_street_position(rng, margin_m=2.0), float)
            zg, _ = ground_below(rm, xy[None])
            truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), float(rng.uniform(-180, 180)),
                         float(rng.normal(0, 1.0)), float(rng.normal(0, 0.5)))
            q = Query(rr.perspective(truth, cam).labels, cam)
            err = rng.normal(0, 3.0 / np.sqrt(np.pi / 2), 2)
            yaw = float(wrap_deg(truth.yaw_deg + rng.normal(0, 5.0)))
            e, n, u = objects.to_model(np.array([xy[0] + err[0], xy[1] + err[1], truth.position_m[2]]))
            priors = {"no altitude": semvps.Prior(position_model=(e, n), yaw_deg=yaw, pitch_deg=truth.pitch_deg,
                                                  roll_deg=truth.roll_deg, accuracy_m=5.0, yaw_accuracy_deg=10.0),
                      "altitude 0.5 m": semvps.Prior(position_model=(e, n, u + 0.3), yaw_deg=yaw, pitch_deg=truth.pitch_deg,
                                                     roll_deg=truth.roll_deg, accuracy_m=5.0, yaw_accuracy_deg=10.0,
                                                     altitude_accuracy_m=0.5)}
            tz = float(objects.to_model(np.asarray(truth.position_m))[2])
            for pname, prior in priors.items():
                for mname, loc in (("objects", lo), ("bare mesh", lb)):
                    t1 = time.perf_counter()
                    res = loc.localize(q, prior, config)
                    p = loc.scene.to_model(np.asarray(res.pose.position_m))
                    tm = objects.to_model(np.asarray(truth.position_m))
                    row = {"query": i, "prior": pname, "model": mname, "error_m": float(np.hypot(*(p[:2] - tm[:2]))),
                           "height_error_m": float(p[2] - tz), "status": res.status, "warnings": list(res.warnings),
                           "s": round(time.perf_counter() - t1, 2)}
                    rows.append(row)
                    progress(f"query {i} {pname:>14} {mname:>9}: {row['error_m']:.2f} m, height {row['height_error_m']:+.2f} m, "
                             f"{row['status']} ({row['s']:.1f} s)")
    summary = {}
    for pname in ("no altitude", "altitude 0.5 m"):
        s = {}
        for mname in ("objects", "bare mesh"):
            r = [x for x in rows if x["prior"] == pname and x["model"] == mname]
            s[mname] = {"mean_error_m": float(np.mean([x["error_m"] for x in r])),
                        "median_error_m": float(np.median([x["error_m"] for x in r])),
                        "max_abs_height_error_m": float(np.max(np.abs([x["height_error_m"] for x in r])))}
        s["bare_over_objects"] = s["bare mesh"]["mean_error_m"] / max(s["objects"]["mean_error_m"], 1e-9)
        s["goal_mean_within_10pct"] = bool(s["bare mesh"]["mean_error_m"] <= 1.1 * s["objects"]["mean_error_m"])
        s["goal_heights_within_0_3m"] = bool(s["bare mesh"]["max_abs_height_error_m"] <= 0.3 + 1e-6)
        summary[pname] = s
    return {"preset": preset, "seed": seed, "queries": n_queries, "config": config, "class_set": "coarse",
            "bare_mesh_load_s": round(load_s, 3), "grade": [float(g) for g in city.grade], "rows": rows, "summary": summary}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="street-slope")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--width-px", type=int, default=320)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "slope_bare_mesh.json")
    a = ap.parse_args(argv)
    r = run(a.preset, a.seed, a.queries, width_px=a.width_px, progress=lambda m: print(m, flush=True))
    r.update(python=sys.version.split()[0], numpy=np.__version__, platform=platform.platform())
    from semvps.io import atomic_write_json

    a.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(a.out, r)
    for pname, s in r["summary"].items():
        print(f"{pname}: mean error objects {s['objects']['mean_error_m']:.2f} m, bare mesh {s['bare mesh']['mean_error_m']:.2f} m "
              f"(ratio {s['bare_over_objects']:.2f}, goal <= 1.10: {'met' if s['goal_mean_within_10pct'] else 'missed'}); "
              f"bare-mesh heights within {s['bare mesh']['max_abs_height_error_m']:.2f} m of the truth "
              f"(goal 0.3 m: {'met' if s['goal_heights_within_0_3m'] else 'missed'})")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
