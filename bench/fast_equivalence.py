"""Equivalence study: fast search (+ exact re-ranking) vs exhaustive exact scoring, same grid.

Queries are made as the demo makes them (:func:`semvps.demo.draw_case`): an off-grid truth
on a street of a synthetic city, the query rendered from the city's *reality* (trees,
re-clad facades; pedestrians and vehicles void) and a phone-like prior, in all three
scenarios (street, foliage, alley) on several city seeds.  The search space is small so
the exhaustive exact search is affordable (default: radius 6 m, 1 m spacing, ±20° yaw at
2°, pitch/roll from the prior; 250 px wide working images; 0.25° panoramas).

Per query it records: whether the fast search returns the exhaustive argmax, how far its
pick is (grid steps, degrees), how much exact likelihood it loses, whether the exhaustive
argmax reached the fine level and the re-ranked set (the coarse-to-fine recall), timings,
and the pose error against the truth of the grid pose and of the refined pose
(:func:`semvps.search.refine.refine_search`), for the refinement gain.

Run: ``.venv/bin/python bench/fast_equivalence.py [--n-queries 54] [--cache DIR]``
(writes bench/results/fast_equivalence.json).  ``--cache`` keeps each query's exhaustive
result and panoramas so the fast side can be re-run cheaply (e.g. with another schedule).

``--paper-imu N`` instead measures the coarse-to-fine recall on the paper's own space
(40 m / 1 m, ±30° / 1°, up to ~4800 positions), where exhaustive exact scoring is not
affordable (~100 s of scoring and ~15 min of 0.25° rendering per query).  Its reference is
a PROXY: every candidate scored by the 1° fast level (``coarse_to_fine=False``; in the
small study that level ranked the exhaustive argmax within its top 6 every time) and its
best 64 re-scored exactly.  Writes bench/results/fast_recall_paper_imu.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # see semvps.search.backends.limit_blas_threads

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402
from search import PyramidPanoramas, StoredPanoramas  # noqa: E402

from semvps import demo  # noqa: E402
from semvps.camera import Intrinsics  # noqa: E402
from semvps.citymodel import synthetic  # noqa: E402
from semvps.frames import Pose, wrap_deg  # noqa: E402
from semvps.query import to_working_resolution  # noqa: E402
from semvps.render import RayCaster  # noqa: E402
from semvps.search.candidates import CandidateSet, SearchPreset, make_candidates  # noqa: E402
from semvps.search.exact import exact_search, pano_shape  # noqa: E402
from semvps.search.fast import DEFAULT_SCHEDULE, FastSchedule, fast_search  # noqa: E402
from semvps.search.panoramas import RenderedPanoramas  # noqa: E402
from semvps.search.refine import refine_search  # noqa: E402

SCENARIOS = ("street", "foliage", "alley")


def _pose_arr(p: Pose) -> np.ndarray:
    return np.array([*p.position_m, p.yaw_deg, p.pitch_deg, p.roll_deg])


def _arr_pose(a) -> Pose:
    return Pose(tuple(float(v) for v in a[:3]), float(a[3]), float(a[4]), float(a[5]))


def _errors(p: Pose, truth: Pose) -> tuple[float, float]:
    return (float(np.hypot(p.position_m[0] - truth.position_m[0], p.position_m[1] - truth.position_m[1])),
            abs(float(wrap_deg(p.yaw_deg - truth.yaw_deg))))


def exhaustive_case(i: int, cities: dict, preset: SearchPreset, pano_res_deg: float, cache: Path | None, n_cities: int):
    """The i-th query and its exhaustive exact search (loaded from the cache when there)."""
    scenario = SCENARIOS[i % 3]
    city_seed = (i // 3) % n_cities
    key = (scenario, city_seed)
    if key not in cities:
        city = synthetic.make_city(scenario, city_seed)
        cities[key] = (city, RayCaster(city.model), RayCaster(demo.dynamic_as_void(city.reality)))
    city, model_rc, reality_rc = cities[key]
    f = cache / f"q{i:03d}.npz" if cache else None
    H = pano_shape(pano_res_deg)[0]
    if f is not None and f.exists():
        z = np.load(f)
        c = CandidateSet(z["positions"], z["grid_ij"], z["yaw"], z["pitch"], z["roll"], float(z["spacing"]), int(z["n_dropped"]))
        k = Intrinsics(*[float(v) for v in z["k"][:4]], int(z["k"][4]), int(z["k"][5]))
        panos = {H: z["panos"]}
        return dict(scenario=scenario, city_seed=city_seed, q=z["q"], k=k, c=c, truth=_arr_pose(z["truth"]), prior=_arr_pose(z["prior"]),
                    ex_scores=z["ex_scores"], ex_lik=z["ex_lik"], ex_best=tuple(int(v) for v in z["ex_best"]), exact_s=float(z["exact_s"]),
                    model_rc=model_rc, panos=panos)
    rng = np.random.default_rng(10_000 + i)
    k_full = Intrinsics.from_fov(120.0, 1000, 750)
    case = demo.draw_case(city, reality_rc, model_rc, preset, rng, k_full, scenario)
    q, k = to_working_resolution(case.query_full, k_full, 250)
    c = make_candidates(model_rc, case.prior, preset)
    prov = RenderedPanoramas(model_rc, cache_size=1 << 20)
    prov.panoramas(c.positions_m, H)
    t = time.perf_counter()
    ex = exact_search(model_rc, q, k, c, n_classes=city.model.class_set.n, panoramas=prov, pano_res_deg=pano_res_deg)
    exact_s = time.perf_counter() - t
    panos = {H: prov.panoramas(c.positions_m, H)}
    out = dict(scenario=scenario, city_seed=city_seed, q=q, k=k, c=c, truth=case.truth, prior=case.prior, ex_scores=ex.scores,
               ex_lik=ex.likelihood, ex_best=(ex.best_position_index, ex.best_rotation_index), exact_s=exact_s, model_rc=model_rc,
               panos=panos)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, q=q, k=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height]), positions=c.positions_m, grid_ij=c.grid_ij,
                            yaw=c.yaw_deg, pitch=c.pitch_deg, roll=c.roll_deg, spacing=c.spacing_m, n_dropped=c.n_dropped,
                            truth=_pose_arr(case.truth), prior=_pose_arr(case.prior), ex_scores=ex.scores, ex_lik=ex.likelihood,
                            ex_best=np.array(out["ex_best"]), exact_s=exact_s, panos=panos[H])
        tmp.replace(f)
    return out


def compare(case: dict, schedule: FastSchedule, top_k: int | None, pano_res_deg: float, refine: bool, db_style: bool = False) -> dict:
    c, q, k = case["c"], case["q"], case["k"]
    prov = StoredPanoramas(c.positions_m, case["panos"], fallback=RenderedPanoramas(case["model_rc"], cache_size=1 << 20))
    if db_style:  # coarse levels block-mode downsampled from the stored panoramas, as the PanoramaDB does
        prov = PyramidPanoramas(prov, pano_shape(pano_res_deg)[0])
    n = case["model_rc"].scene.class_set.n
    kw = dict(n_classes=n, schedule=schedule, pano_res_deg=pano_res_deg, **({"top_k": top_k} if top_k else {}))
    fast_search(q, k, c, prov, **kw)  # renders the fast levels once
    t = time.perf_counter()
    fr = fast_search(q, k, c, prov, **kw)
    wall = time.perf_counter() - t
    ep, er = case["ex_best"]
    fp, frr = fr.best_position_index, fr.best_rotation_index
    rots = c.rotations()
    dpos = int(np.abs(c.grid_ij[fp] - c.grid_ij[ep]).max())
    dyaw = abs(float(wrap_deg(rots[frr, 0] - rots[er, 0])))
    ex_lik = case["ex_lik"]
    # Dice/Jaccard of the re-ranked candidates must equal the exhaustive ones (same images)
    st = fr.stage
    agree = float(np.abs(fr.scores[st == 3] - case["ex_scores"][st == 3]).max())
    row = {
        "scenario": case["scenario"], "city_seed": case["city_seed"],
        "positions": int(len(c.positions_m)), "candidates": int(c.n_candidates),
        "same": bool((fp, frr) == (ep, er)), "grid_steps_off": dpos, "yaw_off_deg": dyaw,
        "exact_lik_best": float(ex_lik[ep, er]), "exact_lik_of_fast_pick": float(ex_lik[fp, frr]),
        "argmax_reached_fine": bool(st[ep, er] >= 2), "argmax_reranked": bool(st[ep, er] == 3),
        "max_abs_diff_reranked_vs_exhaustive": agree,
        "fast_wall_s": wall, "fast_search_s": fr.timing_s["search_s"], "exhaustive_exact_s": case["exact_s"],
    }
    # fast-scorer fidelity on the candidates it scored at the fine level
    fine = st == 2
    if fine.sum() > 2:
        for m, name in enumerate(("dice", "jaccard", "bf")):
            row[f"fine_corr_{name}"] = float(np.corrcoef(fr.scores[fine][:, m], case["ex_scores"][fine][:, m])[0, 1])
    truth = case["truth"]
    row["grid_error_m"], row["grid_error_yaw_deg"] = _errors(fr.best_pose, truth)
    if refine:
        rr = refine_search(case["model_rc"], q, k, fr, n_classes=n)
        row["refined_error_m"], row["refined_error_yaw_deg"] = _errors(rr.pose, truth)
        row["refine_s"], row["refine_evals"] = rr.time_s, rr.n_evaluations
        row["refine_lik_gain"] = rr.likelihood - rr.start_likelihood
        rt = refine_search(case["model_rc"], q, k, fr, n_classes=n, tilt=True)
        row["refined_tilt_error_m"], row["refined_tilt_error_yaw_deg"] = _errors(rt.pose, truth)
        row["refined_tilt_error_pitch_deg"] = abs(rt.pose.pitch_deg - truth.pitch_deg)
        row["grid_error_pitch_deg"] = abs(fr.best_pose.pitch_deg - truth.pitch_deg)
        row["refine_tilt_s"] = rt.time_s
    return row


def summarize(rows: list[dict]) -> dict:
    n = len(rows)
    s = {
        "n_queries": n,
        "same_candidate_pct": 100.0 * sum(r["same"] for r in rows) / n,
        "max_grid_steps_off": max(r["grid_steps_off"] for r in rows),
        "max_yaw_off_deg": max(r["yaw_off_deg"] for r in rows),
        "max_exact_likelihood_loss": max(r["exact_lik_best"] - r["exact_lik_of_fast_pick"] for r in rows),
        "recall_fine_pct": 100.0 * sum(r["argmax_reached_fine"] for r in rows) / n,
        "recall_reranked_pct": 100.0 * sum(r["argmax_reranked"] for r in rows) / n,
        "max_abs_diff_reranked_vs_exhaustive": max(r["max_abs_diff_reranked_vs_exhaustive"] for r in rows),
        "median_fast_wall_s": float(np.median([r["fast_wall_s"] for r in rows])),
        "median_exhaustive_exact_s": float(np.median([r["exhaustive_exact_s"] for r in rows])),
        "mean_grid_error_m": float(np.mean([r["grid_error_m"] for r in rows])),
        "mean_grid_error_yaw_deg": float(np.mean([r["grid_error_yaw_deg"] for r in rows])),
    }
    for name in ("dice", "jaccard", "bf"):
        v = [r[f"fine_corr_{name}"] for r in rows if f"fine_corr_{name}" in r]
        if v:
            s[f"median_fine_corr_{name}"] = float(np.median(v))
    if rows and "refined_error_m" in rows[0]:
        for key in ("refined_error_m", "refined_error_yaw_deg", "refined_tilt_error_m", "refined_tilt_error_yaw_deg",
                    "grid_error_pitch_deg", "refined_tilt_error_pitch_deg"):
            s[f"mean_{key}"] = float(np.mean([r[key] for r in rows]))
        for key in ("grid_error_m", "refined_error_m", "refined_tilt_error_m"):
            s[f"median_{key}"] = float(np.median([r[key] for r in rows]))
        s["median_refine_s"] = float(np.median([r["refine_s"] for r in rows]))
        s["median_refine_tilt_s"] = float(np.median([r["refine_tilt_s"] for r in rows]))
    by = {}
    for sc in SCENARIOS:
        rs = [r for r in rows if r["scenario"] == sc]
        if rs:
            by[sc] = {"n": len(rs), "same_pct": 100.0 * sum(r["same"] for r in rs) / len(rs)}
    s["by_scenario"] = by
    return s


def paper_imu_recall(n: int, cache: Path | None, db_style: bool) -> dict:
    """Fast search vs the proxy reference on the paper-imu space (see the module docs)."""
    from semvps.search.candidates import PRESETS

    pr = PRESETS["paper-imu"]
    k_full = Intrinsics.from_fov(120.0, 1000, 750)
    cities: dict = {}
    rows = []
    for i in range(n):
        sc, seed = SCENARIOS[i % 3], i // 3
        if (sc, seed) not in cities:
            city = synthetic.make_city(sc, seed)
            cities[(sc, seed)] = (city, RayCaster(city.model), RayCaster(demo.dynamic_as_void(city.reality)))
        city, mrc, rrc = cities[(sc, seed)]
        case = demo.draw_case(city, rrc, mrc, pr, np.random.default_rng(500 + i), k_full, sc)
        q, k = to_working_resolution(case.query_full, k_full, 250)
        c = make_candidates(mrc, case.prior, pr)
        f = cache / f"r{i:02d}.npz" if cache else None
        t_render = 0.0
        if f is not None and f.exists():
            z = np.load(f)
            store, ref = {int(h): z[f"h{h}"] for h in (45, 90, 180)}, tuple(int(v) for v in z["ref"])
        else:
            t = time.perf_counter()
            store = {h: np.stack([mrc.panorama(p, h).labels for p in c.positions_m]) for h in (45, 90, 180)}
            t_render = time.perf_counter() - t
            ref = None
        prov = StoredPanoramas(c.positions_m, store, fallback=RenderedPanoramas(mrc, cache_size=1 << 20))
        if ref is None:
            r = fast_search(q, k, c, prov, n_classes=6, coarse_to_fine=False, schedule=FastSchedule(single_res_deg=1.0), top_k=64)
            ref = (r.best_position_index, r.best_rotation_index)
            if f is not None:
                f.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(f, ref=np.array(ref), **{f"h{h}": v for h, v in store.items()})
        if db_style:
            prov = PyramidPanoramas(prov, 180)  # 4° and 2° block-mode downsampled from the 1° renders
        fast_search(q, k, c, prov, n_classes=6)
        t = time.perf_counter()
        fr = fast_search(q, k, c, prov, n_classes=6)
        wall = time.perf_counter() - t
        NR = c.n_rotations
        # the reference's exact likelihood, for the loss (re-score it exactly)
        from semvps.search.fast import _exact_rerank, _PreparedQuery, _Search, get_backend  # noqa: PLC0415
        from semvps.likelihood import PAPER_TABLE_I  # noqa: PLC0415

        S_ = _Search(_PreparedQuery(q, k, 6, None), c, prov, get_backend(), 1)
        ref_lik = float(_exact_rerank(S_, np.array([ref[0] * NR + ref[1]]), NR, 720, 1440, None, PAPER_TABLE_I)[1][0])
        rots = c.rotations()
        row = {"scenario": sc, "city_seed": seed, "positions": int(len(c.positions_m)), "candidates": int(c.n_candidates),
               "same": bool((fr.best_position_index, fr.best_rotation_index) == ref),
               "grid_steps_off": int(np.abs(c.grid_ij[fr.best_position_index] - c.grid_ij[ref[0]]).max()),
               "yaw_off_deg": abs(float(wrap_deg(rots[fr.best_rotation_index, 0] - rots[ref[1], 0]))),
               "reference_exact_lik": ref_lik, "fast_exact_lik": fr.best_likelihood,
               "reference_reranked": bool(fr.stage[ref] == 3), "fast_wall_s": wall, "render_s": t_render}
        row["grid_error_m"], row["grid_error_yaw_deg"] = _errors(fr.best_pose, case.truth)
        rows.append(row)
        print(f"paper-imu q{i:02d} {sc:7s} {row['positions']} positions: same={row['same']!s:5} off={row['grid_steps_off']} steps/"
              f"{row['yaw_off_deg']:.0f}° exact lik fast {row['fast_exact_lik']:.4f} vs reference {ref_lik:.4f}; "
              f"fast {wall * 1e3:.0f} ms", flush=True)
    for _, a_, b_ in cities.values():
        a_.close()
        b_.close()
    s = {"n_queries": len(rows), "same_as_reference_pct": 100.0 * sum(r["same"] for r in rows) / len(rows),
         "reference_reranked_pct": 100.0 * sum(r["reference_reranked"] for r in rows) / len(rows),
         "max_exact_likelihood_loss": max(r["reference_exact_lik"] - r["fast_exact_lik"] for r in rows),
         "fast_better_than_reference": sum(r["fast_exact_lik"] > r["reference_exact_lik"] + 1e-12 for r in rows),
         "median_fast_wall_s": float(np.median([r["fast_wall_s"] for r in rows])),
         "reference": "PROXY: all candidates at the 1-degree fast level, its best 64 re-scored exactly"}
    return {"summary": s, "queries": rows}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n-queries", type=int, default=54)
    ap.add_argument("--n-cities", type=int, default=3, help="city seeds per scenario")
    ap.add_argument("--radius-m", type=float, default=6.0)
    ap.add_argument("--yaw-range-deg", type=float, default=20.0)
    ap.add_argument("--yaw-step-deg", type=float, default=2.0)
    ap.add_argument("--pano-res-deg", type=float, default=0.25)
    ap.add_argument("--top-k", type=int, default=None, help="default: fast_search's")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--no-refine", action="store_true")
    ap.add_argument("--db-style", action="store_true",
                    help="fast levels block-mode downsampled from the 0.25° panoramas (as semvps.db stores them) "
                         "instead of rendered at their own resolution")
    ap.add_argument("--name", default="fast_equivalence")
    ap.add_argument("--paper-imu", type=int, default=0, metavar="N",
                    help="instead: recall on N queries of the paper-imu space against a proxy reference (see the docs)")
    a = ap.parse_args(argv)
    if a.paper_imu:
        res = paper_imu_recall(a.paper_imu, a.cache, a.db_style)
        print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res["summary"].items()})
        name = "fast_recall_paper_imu" + ("_db_style" if a.db_style else "")
        print(f"wrote {write_json(name, {'config': {**vars(a), 'cache': str(a.cache), 'schedule': asdict(DEFAULT_SCHEDULE)}, **res})}")
        return res["summary"]
    preset = SearchPreset("equivalence", a.radius_m, 1.0, a.yaw_range_deg, a.yaw_step_deg, altitude="prior")
    cities: dict = {}
    rows = []
    for i in range(a.n_queries):
        case = exhaustive_case(i, cities, preset, a.pano_res_deg, a.cache, a.n_cities)
        row = compare(case, DEFAULT_SCHEDULE, a.top_k, a.pano_res_deg, not a.no_refine, a.db_style)
        rows.append(row)
        print(f"q{i:02d} {row['scenario']:7s} same={row['same']!s:5} off={row['grid_steps_off']} steps/{row['yaw_off_deg']:.0f}° "
              f"fine={row['argmax_reached_fine']!s:5} reranked={row['argmax_reranked']!s:5} fast={row['fast_wall_s'] * 1e3:.0f} ms "
              f"exact={row['exhaustive_exact_s']:.1f} s err {row['grid_error_m']:.2f} m/{row['grid_error_yaw_deg']:.2f}°"
              + (f" -> {row['refined_error_m']:.2f} m/{row['refined_error_yaw_deg']:.2f}° (with tilt {row['refined_tilt_error_m']:.2f} m/"
                 f"{row['refined_tilt_error_yaw_deg']:.2f}°)" if "refined_error_m" in row else ""), flush=True)
    s = summarize(rows)
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in s.items()})
    p = write_json(a.name, {"config": {**vars(a), "cache": str(a.cache), "preset": preset.__dict__, "schedule": asdict(DEFAULT_SCHEDULE)},
                            "summary": s, "queries": rows})
    print(f"wrote {p}")
    for _, rc, rr in cities.values():
        rc.close()
        rr.close()
    return s


if __name__ == "__main__":
    main()
