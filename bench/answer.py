"""The whole answer with a DB against its search: ``semvps.Localizer.localize`` (the path of
``semvps localize --db``) on queries at a street crossing of the synthetic ``street`` city
(seed 0), with a panorama DB built over the crossing (1 m, 0.25° with 1°/2°/4° levels, as
``semvps build-db`` makes it).  Issue 20's goal: ``timing_s.total_s`` at most 3x the search
alone (the candidates and the cascade, ``candidates_s + search_wall_s``, which read the DB).

Queries as the demo makes them (off-grid truth within 5 m of the crossing, the query rendered
from the city's reality with dynamic objects void, 250 px working images) with a prior that
states ``--accuracy-m`` (default 4 m: the ``auto`` region's 10 m floor) and the demo's compass
(~25°), its errors drawn from those statements.  Each query runs ``--repeat`` times after one
warm-up (the DB's chunks decoded and cached); per query the medians, then the median over
queries of the ratio total / search and of each stage's share.  The DB is built once into
``--db`` and reused while it is complete.  Writes bench/results/answer.json.

Run: ``.venv/bin/python bench/answer.py [--queries 6] [--repeat 2]``
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_json  # noqa: E402

CENTER = (-40.0, -50.0)  # the crossing of two ~25-29 m wide streets of make_city("street", 0)
TRUTH_RADIUS_M = 5.0
STAGES = ("candidates_s", "search_wall_s", "refine_s", "precision_s")


def _cases(city, model_rc, reality_rc, n: int, seed: int, accuracy_m: float, yaw_accuracy_deg: float):
    """``n`` (truth, prior pose, query, intrinsics) near the crossing, as ``semvps.demo.draw_case`` draws them."""
    from semvps.camera import Intrinsics
    from semvps.citymodel.phone import CAMERA_HEIGHT_M, IMU_TILT_STD_DEG
    from semvps.frames import Pose, wrap_deg
    from semvps.query import to_working_resolution
    from semvps.search.candidates import ground_below
    from semvps.uncertainty import sigma_from_accuracy

    rng = np.random.default_rng([seed, 17])
    k_full = Intrinsics.from_fov(120.0, 1000, 750)
    out = []
    while len(out) < n:
        xy = np.asarray(city.sample_street_position(rng, margin_m=1.5), float)
        if math.hypot(xy[0] - CENTER[0], xy[1] - CENTER[1]) > TRUTH_RADIUS_M:
            continue
        zg, _ = ground_below(model_rc, xy[None])
        truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + CAMERA_HEIGHT_M), float(wrap_deg(rng.uniform(-180, 180))),
                     float(rng.normal(0, 2.0)), float(rng.normal(0, 1.0)))
        q, k = to_working_resolution(reality_rc.perspective(truth, k_full).labels, k_full, 250)
        err = rng.normal(0, sigma_from_accuracy(accuracy_m), 2)
        prior = Pose((truth.position_m[0] + err[0], truth.position_m[1] + err[1], truth.position_m[2]),
                     float(wrap_deg(truth.yaw_deg + rng.normal(0, yaw_accuracy_deg))),
                     truth.pitch_deg + float(rng.normal(0, IMU_TILT_STD_DEG)), truth.roll_deg + float(rng.normal(0, IMU_TILT_STD_DEG)))
        out.append((truth, prior, q, k))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--accuracy-m", type=float, default=4.0)
    ap.add_argument("--db", default=str(Path(tempfile.gettempdir()) / "semvps-bench-answer-db"))
    a = ap.parse_args(argv)

    import semvps
    from semvps.citymodel import synthetic
    from semvps.citymodel.phone import dynamic_as_void, stated_yaw_accuracy_deg
    from semvps.db import Area, PanoramaDB, build_database
    from semvps.render import RayCaster
    from semvps.search.region import region_from_accuracy
    from semvps.uncertainty import sigma_from_accuracy

    city = synthetic.make_city("street", 0)
    model_rc, reality_rc = RayCaster(city.model), RayCaster(dynamic_as_void(city.reality))
    yaw_acc = stated_yaw_accuracy_deg()
    region = region_from_accuracy(a.accuracy_m, yaw_acc, compass_free=False)
    # the truths' spread, 3 sigma of the GNSS error, the auto region, a step of margin
    db_radius = TRUTH_RADIUS_M + 3.0 * sigma_from_accuracy(a.accuracy_m) + region.radius_m + 1.0
    t = time.perf_counter()
    rep = build_database(model_rc, Area.disc(CENTER, db_radius), out=a.db)  # a no-op when complete
    build_s = time.perf_counter() - t
    print(f"DB {a.db}: {rep.n_positions} positions over a {db_radius:.1f} m disc "
          f"({'reused' if rep.noop else f'built in {build_s:.0f} s'})", flush=True)
    load0 = os.getloadavg()
    rows = []
    with semvps.Localizer(city.model, db=PanoramaDB.open(a.db), caster=model_rc) as loc:
        for i, (truth, prior_pose, q, k) in enumerate(_cases(city, model_rc, reality_rc, a.queries, a.seed, a.accuracy_m, yaw_acc)):
            prior = semvps.Prior(position_model=tuple(city.model.to_model(np.asarray(prior_pose.position_m))),
                                 yaw_deg=prior_pose.yaw_deg, pitch_deg=prior_pose.pitch_deg, roll_deg=prior_pose.roll_deg,
                                 accuracy_m=a.accuracy_m, yaw_accuracy_deg=yaw_acc)
            res = loc.localize((q, k), prior)  # warm-up: the DB's chunks decoded and cached
            runs = []
            for _ in range(a.repeat):
                res = loc.localize((q, k), prior)
                runs.append({s: float(res.timing_s.get(s, 0.0)) for s in (*STAGES, "total_s")})
            med = {s: statistics.median(r[s] for r in runs) for s in (*STAGES, "total_s")}
            search = med["candidates_s"] + med["search_wall_s"]
            err = float(np.hypot(*(np.asarray(res.pose.position_m[:2]) - np.asarray(truth.position_m[:2]))))
            rows.append({"i": i, "runs": runs, "median_s": med, "search_s": search, "ratio_total_over_search": med["total_s"] / search,
                         "escalations": len(res.search_report.escalations) if res.search_report is not None else 0,
                         "error_m": err, "status": res.status, "db_coverage": res.db_coverage})
            print(f"query {i}: total {med['total_s']:.2f} s, search {search:.2f} s (ratio {med['total_s'] / search:.1f}), refine "
                  f"{med['refine_s']:.2f} s, precision {med['precision_s']:.2f} s; {rows[-1]['escalations']} escalations; "
                  f"{err:.2f} m off, {res.status}", flush=True)
    ratio = statistics.median(r["ratio_total_over_search"] for r in rows)
    shares = {s: statistics.median(r["median_s"][s] / r["median_s"]["total_s"] for r in rows) for s in STAGES}
    tot = statistics.median(r["median_s"]["total_s"] for r in rows)
    print(f"median over {len(rows)} queries: total {tot:.2f} s, total / search {ratio:.1f} (goal <= 3); shares of the total: "
          + ", ".join(f"{s[:-2]} {v:.0%}" for s, v in shares.items())
          + f" (load average {load0[0]:.1f} on {os.cpu_count()} cores)")
    out = {"machine": machine_info(), "loadavg_start": load0, "db": {"path": a.db, "positions": rep.n_positions,
           "radius_m": db_radius}, "accuracy_m": a.accuracy_m, "queries": rows, "median_total_s": tot,
           "median_ratio_total_over_search": ratio, "median_share": shares}
    write_json("answer", out)  # bench/results/answer.json
    return out


if __name__ == "__main__":
    main()
