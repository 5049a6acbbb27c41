"""Search benchmark: the fast path over the regions the engine searches, against the
default cascade and against exhaustive exact scoring.

``--suite regions`` (default; writes bench/results/search_regions.json).  Queries are made
as the demo makes them (off-grid truth on a street of a synthetic city, the query rendered
from the city's *reality* with dynamic objects void, 250 px wide working images), on the
street, foliage and alley cities (seeds 0 and 1).  Panoramas come from a dict-backed
provider (:class:`DictPanoramas`): a warm-up run of each schedule renders every panorama it
asks for (each level at its own resolution, as a PanoramaDB's pyramid stores them) and
keeps it in memory; the timed runs then only read memory, as from a warm DB (a miss would
be an error).  Timed: ``fast_search`` + ``refine_search`` (the below-grid refinement, which
ray-casts), what :func:`semvps.localize.localize` runs between the candidates and the
answer; medians of repeats per query (the two schedules interleaved), then the median over
queries.  Sections:

* ``paper-imu`` (40 m at 1 m, ±30° at 1°, pitch/roll from the IMU): the demo's prior;
  ``schedule_for_region`` gives the default cascade here (checked).  Goal <= 0.3 s.
* ``disc-100m-compass-free`` (100 m at 1 m, ±180° at 1°, the ``auto`` grid): priors
  uniformly within 90 m of the truth, yaw uniform.  ``schedule_for_region(100, 1, 180, 1)``
  vs the baseline :data:`DEFAULT_SCHEDULE` on the same inputs (ratio printed).  Goal <= 3 s.
* peak memory of one 100 m search + refinement (tracemalloc; and the process's max RSS,
  which includes every panorama held in memory).  Goal <= 2 GB.
* equivalence on ``--n-queries`` (30) 100 m queries: the fast answer (the grid pose before
  refinement) against an exhaustive exact search (:func:`semvps.search.exact.exact_search`,
  the reference) over the same grid *restricted* to the positions within
  ``--exhaustive-radius-m`` (1.5 m) of the fast answer, of the truth and (where run) of
  the baseline's answer, with every yaw of the full circle: the full space (~8 M
  candidates, ~25 000 0.25° panoramas per query) is not affordable.  "Equal": the same
  candidate, or the same exact likelihood.  This checks that nothing near the truth or
  near the answer beats the answer; a better look-alike elsewhere in the disc that both
  searches miss would go unseen.
* one 150 m compass-free query (the cap of the ``auto`` region): time, memory, per-level
  counts (``--n-150``).

``--suite paper``: the earlier benchmark (writes bench/results/search.json or
search_db_style.json): the fast path on one paper-imu query, the exhaustive exact search
timed on a sample of positions and extrapolated, and paper-full.

The paper suite: the fast path vs exhaustive exact scoring on the paper's search space.

On a synthetic street city, a query made as the demo makes it (off-grid truth, rendered
from the city's reality with dynamic objects void, phone-like prior) is localized over the
paper-imu space (40 m disc at 1 m, ±30° yaw at 1°, pitch/roll from the IMU prior) with
:func:`semvps.search.fast.fast_search`:

* panorama rendering is timed apart: a first call renders (and caches) every panorama the
  fast path asks for; the timed calls then read them from memory, like a warm panorama
  DB.  Reported: wall time (median of repeats) and its per-stage split, peak memory
  (tracemalloc peak of the timed call, and the process's max RSS);
* the exhaustive exact search (:func:`semvps.search.exact.exact_search`, the reference) is
  timed on a random sample of positions with all their rotations (>= 500 candidates) and
  extrapolated to the whole space: per-candidate scoring time x candidates + its lookup
  tables, which it builds once per rotation (the output says so);
* the ratio of the two, and the same fast search over paper-full (±3° pitch and roll at 1°:
  49 query binnings at the fine levels).

Run: ``.venv/bin/python bench/search.py --suite paper [--repeat 5] [--sample-positions 12]
[--provider rendered|db-style]`` (writes bench/results/search.json, or search_db_style.json:
the fast levels block-mode downsampled from 0.25° panoramas as semvps.db stores
them).  OpenBLAS is limited to one thread per batch (see
:func:`semvps.search.backends.limit_blas_threads`); the fast search uses its own threads
for the big first level only (on this project's 2-vCPU machine they gain little).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
import tracemalloc
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

# (StoredPanoramas and PyramidPanoramas below are also imported by bench/fast_equivalence.py)


class StoredPanoramas:
    """A PanoramaProvider over panoramas already in memory (``{height: (P, H, 2H)}`` for the
    positions ``positions_m``), falling back to ``fallback`` for other heights/positions.

    Timing the search against it measures the search, not the rendering (report that apart).
    """

    def __init__(self, positions_m: np.ndarray, store: dict[int, np.ndarray], fallback=None):
        self.store = {int(h): np.asarray(v) for h, v in store.items()}
        self.index = {self._key(p): i for i, p in enumerate(np.asarray(positions_m, float))}
        self.fallback = fallback

    @staticmethod
    def _key(p) -> tuple:
        return (round(float(p[0]), 4), round(float(p[1]), 4), round(float(p[2]), 4))

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        pos = np.asarray(positions_m, float).reshape(-1, 3)
        arr = self.store.get(int(height_px))
        if arr is not None:
            try:
                return arr[[self.index[self._key(p)] for p in pos]]
            except KeyError:
                pass
        if self.fallback is None:
            raise KeyError(f"no stored panoramas at height {height_px} for these positions")
        return self.fallback.panoramas(pos, height_px)


class PyramidPanoramas:
    """Coarse heights block-mode downsampled from ``base_height`` panoramas of ``base`` (a
    PanoramaProvider), as the PanoramaDB builds its pyramid (``semvps.db.layout.downsample_labels``);
    other heights pass through.  Results are cached per position and height."""

    def __init__(self, base, base_height: int):
        from semvps.db.layout import downsample_labels

        self.base, self.base_height, self._down = base, int(base_height), downsample_labels
        self._cache: dict[tuple, np.ndarray] = {}

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        h = int(height_px)
        pos = np.asarray(positions_m, float).reshape(-1, 3)
        if h >= self.base_height or self.base_height % h:
            return self.base.panoramas(pos, h)
        keys = [StoredPanoramas._key(p) + (h,) for p in pos]
        miss = [i for i, k in enumerate(keys) if k not in self._cache]
        if miss:
            down = self._down(self.base.panoramas(pos[miss], self.base_height), self.base_height // h)
            for i, d in zip(miss, down):
                self._cache[keys[i]] = d
        return np.stack([self._cache[k] for k in keys])


def _timed_fast(fast_search, args, kw, repeat: int):
    ts, res = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        res = fast_search(*args, **kw)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), ts, res


class DictPanoramas:
    """A PanoramaProvider over a dict ``{(x, y, z, height): panorama}`` in memory, as a warm
    PanoramaDB holds its levels.  Until :meth:`freeze`, a panorama it lacks is ray-cast by
    ``caster`` at the asked-for height and kept; after it, a miss raises (timed runs read
    memory only)."""

    def __init__(self, caster):
        self.caster = caster
        self.store: dict[tuple, np.ndarray] = {}
        self.frozen = False
        self.rendered = 0
        self.render_s = 0.0

    def freeze(self, frozen: bool = True) -> None:
        self.frozen = frozen

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        pos = np.asarray(positions_m, float).reshape(-1, 3)
        h = int(height_px)
        keys = [StoredPanoramas._key(p) + (h,) for p in pos]
        miss = [i for i, k in enumerate(keys) if k not in self.store]
        if miss:
            if self.frozen:
                raise KeyError(f"{len(miss)} panoramas at height {h} not pre-rendered")
            t = time.perf_counter()
            for i in miss:
                self.store[keys[i]] = self.caster.panorama(pos[i], h).labels
            self.rendered += len(miss)
            self.render_s += time.perf_counter() - t
        if not keys:
            return np.zeros((0, h, 2 * h), np.uint8)
        return np.stack([self.store[k] for k in keys])


def _region_query(i: int, cities: dict, radius_m: float, yaw_range_deg: float, seed: int, k_full):
    """The i-th query of a region: scenario and city seed in turn, truth and query as the demo
    makes them, the prior uniformly within 0.9 x radius of the truth (inside the city) and,
    compass-free, with a uniform yaw; else within 0.9 x the yaw range."""
    from semvps import demo
    from semvps.citymodel import synthetic
    from semvps.frames import Pose, wrap_deg
    from semvps.query import to_working_resolution
    from semvps.render import RayCaster
    from semvps.search.candidates import SearchPreset

    scenario = ("street", "foliage", "alley")[i % 3]
    key = (scenario, (i // 3) % 2)
    if key not in cities:
        city = synthetic.make_city(*key)
        cities[key] = (city, RayCaster(city.model), RayCaster(demo.dynamic_as_void(city.reality)))
    city, model_rc, reality_rc = cities[key]
    rng = np.random.default_rng([seed, int(radius_m), i])
    preset = SearchPreset("auto", radius_m, 1.0, yaw_range_deg, 1.0)  # the grid api.auto_preset makes
    case = demo.draw_case(city, reality_rc, model_rc, preset, rng, k_full, scenario)
    q, k = to_working_resolution(case.query_full, k_full, 250)
    t = case.truth
    lo, hi = city.model.bounds_m()[:, :2]
    for _ in range(1000):
        ang, d = rng.uniform(0, 2 * np.pi), np.sqrt(rng.uniform()) * 0.9 * radius_m
        xy = np.array(t.position_m[:2]) + d * np.array([np.sin(ang), np.cos(ang)])
        if np.all(xy > lo) and np.all(xy < hi):
            break
    dyaw = rng.uniform(-180, 180) if yaw_range_deg >= 180 else rng.uniform(-0.9, 0.9) * yaw_range_deg
    prior = Pose((float(xy[0]), float(xy[1]), t.position_m[2]), float(wrap_deg(t.yaw_deg + dyaw)), case.prior.pitch_deg,
                 case.prior.roll_deg)
    return dict(i=i, scenario=scenario, city_seed=key[1], truth=t, prior=prior, prior_error_m=float(d), q=q, k=k,
                preset=preset, model_rc=model_rc, n=city.model.class_set.n)


def _search_and_refine(case, cands, prov, schedule, top_k: int):
    """fast_search + refine_search as semvps.localize.localize runs them; (grid result, pose, lik, seconds)."""
    from semvps.search.fast import fast_search
    from semvps.search.refine import refine_search

    t = time.perf_counter()
    res = fast_search(case["q"], case["k"], cands, prov, n_classes=case["n"], pano_res_deg=0.25, top_k=top_k,
                      schedule=schedule, caster=case["model_rc"])
    t_fast = time.perf_counter() - t
    rr = refine_search(case["model_rc"], case["q"], case["k"], res, n_classes=case["n"])
    pose, lik = (rr.pose, rr.likelihood) if rr.likelihood >= res.best_likelihood else (res.best_pose, res.best_likelihood)
    return res, pose, float(lik), time.perf_counter() - t, t_fast


def _errors(pose, truth) -> tuple[float, float]:
    from semvps.frames import wrap_deg

    return (float(np.hypot(pose.position_m[0] - truth.position_m[0], pose.position_m[1] - truth.position_m[1])),
            abs(float(wrap_deg(pose.yaw_deg - truth.yaw_deg))))


def _level_counts(res) -> list[dict]:
    return [{k: lv[k] for k in ("level_res_deg", "positions", "jobs", "candidates_scored") if k in lv}
            for lv in res.stats.get("levels", [])] + [{"exact": res.stats.get("exact")}]


def _restricted_exhaustive(case, cands, prov, centres_xy, radius_m: float):
    """exact_search over the grid positions within radius_m of any of centres_xy, every rotation."""
    from semvps.search.exact import exact_search

    xy = cands.positions_m[:, :2]
    near = np.zeros(len(xy), bool)
    for c in centres_xy:
        near |= np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) <= radius_m + 1e-9
    pos = np.flatnonzero(near)
    sub = replace(cands, positions_m=cands.positions_m[pos], grid_ij=cands.grid_ij[pos])
    ex = exact_search(case["model_rc"], case["q"], case["k"], sub, n_classes=case["n"], panoramas=prov, pano_res_deg=0.25)
    return int(pos[ex.best_position_index]), int(ex.best_rotation_index), float(ex.best_likelihood), int(sub.n_candidates)


def regions_suite(a) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import write_json

    from semvps.camera import Intrinsics
    from semvps.search.candidates import PRESETS, make_candidates
    from semvps.search.fast import DEFAULT_SCHEDULE, schedule_for_region

    k_full = Intrinsics.from_fov(120.0, 1000, 750)
    top_k = a.top_k or 16
    cities: dict = {}
    load0 = os.getloadavg()
    t_suite = time.perf_counter()
    out: dict = {"suite": "regions", "cpu_count": os.cpu_count(), "loadavg_start": load0, "repeat": a.repeat,
                 "provider": "dict in memory, pre-rendered by a warm-up run of each schedule (each level at its own resolution)",
                 "timed": "fast_search + refine_search (refinement ray-casts)", "top_k": top_k}
    if load0[0] > 1.5 * (os.cpu_count() or 1):
        print(f"NOTE: the machine is loaded (load average {load0[0]:.1f} on {os.cpu_count()} cores): timings are inflated")

    def timed_pair(case, cands, prov, schedules: dict) -> dict:
        """Warm-up (renders), then a.repeat interleaved timed runs per schedule; medians."""
        prov.freeze(False)
        first = {name: _search_and_refine(case, cands, prov, sch, top_k) for name, sch in schedules.items()}
        prov.freeze(True)
        ts = {name: [] for name in schedules}
        tf = {name: [] for name in schedules}
        last = {}
        for _ in range(a.repeat):
            for name, sch in schedules.items():
                r = _search_and_refine(case, cands, prov, sch, top_k)
                ts[name].append(r[3])
                tf[name].append(r[4])
                last[name] = r
        row = {}
        for name in schedules:
            res, pose, lik, _, _ = last[name]
            e_m, e_yaw = _errors(pose, case["truth"])
            row[name] = {"wall_s_median": statistics.median(ts[name]), "wall_s_runs": ts[name],
                         "fast_s_median": statistics.median(tf[name]),
                         "grid_id": int(res.best_position_index * cands.n_rotations + res.best_rotation_index),
                         "grid_likelihood": float(res.best_likelihood), "likelihood": lik, "error_m": e_m, "error_yaw_deg": e_yaw,
                         "levels": _level_counts(res), "stage_s": {k: v for k, v in res.timing_s.items()},
                         "same_as_warmup": bool(first[name][0].best_position_index == res.best_position_index
                                                and first[name][0].best_rotation_index == res.best_rotation_index)}
        return row

    # -- paper-imu ---------------------------------------------------------------------------
    from semvps import demo
    from semvps.query import to_working_resolution

    imu = PRESETS["paper-imu"]
    assert schedule_for_region(imu.radius_m, imu.spacing_m, imu.yaw_range_deg, imu.yaw_step_deg) is DEFAULT_SCHEDULE
    paper_rows = []
    for i in range(a.n_timed):
        base = _region_query(i, cities, imu.radius_m, imu.yaw_range_deg, a.seed, k_full)
        city, model_rc, reality_rc = cities[(base["scenario"], base["city_seed"])]
        case_ = demo.draw_case(city, reality_rc, model_rc, imu, np.random.default_rng([a.seed, 40, i]), k_full, base["scenario"])
        q, k = to_working_resolution(case_.query_full, k_full, 250)
        case = {**base, "truth": case_.truth, "prior": case_.prior, "q": q, "k": k}
        t = time.perf_counter()
        cands = make_candidates(model_rc, case_.prior, imu)
        t_c = time.perf_counter() - t
        prov = DictPanoramas(model_rc)
        row = timed_pair(case, cands, prov, {"schedule_for_region": DEFAULT_SCHEDULE})
        r = row["schedule_for_region"]
        paper_rows.append({"i": i, "scenario": case["scenario"], "positions": len(cands.positions_m),
                           "candidates": int(cands.n_candidates), "candidates_s": t_c, **r})
        print(f"paper-imu {i} {case['scenario']:8s}: {len(cands.positions_m)} positions, fast+refine median "
              f"{r['wall_s_median'] * 1e3:.0f} ms (fast {r['fast_s_median'] * 1e3:.0f} ms), make_candidates {t_c * 1e3:.0f} ms, "
              f"error {r['error_m']:.2f} m {r['error_yaw_deg']:.2f}°", flush=True)
    med_paper = statistics.median(r["wall_s_median"] for r in paper_rows) if paper_rows else float("nan")
    print(f"paper-imu: median over {len(paper_rows)} queries of the per-query median: {med_paper * 1e3:.0f} ms "
          f"(fast_search + refine_search; schedule_for_region = DEFAULT_SCHEDULE, ratio 1.00 by construction)")
    out["paper_imu"] = {"queries": paper_rows, "wall_s_median": med_paper}

    # -- 100 m compass-free: timing vs the baseline, memory, equivalence ---------------------
    R = 100.0
    sch = schedule_for_region(R, 1.0, 180.0, 1.0)
    out["schedule_100m"] = repr(sch)
    rows, eq_rows = [], []
    mem = None
    for i in range(a.n_queries):
        case = _region_query(i, cities, R, 180.0, a.seed, k_full)
        t = time.perf_counter()
        cands = make_candidates(case["model_rc"], case["prior"], case["preset"])
        t_c = time.perf_counter() - t
        prov = DictPanoramas(case["model_rc"])
        timed = i < a.n_timed
        if timed:
            row = timed_pair(case, cands, prov, {"new": sch, "baseline": DEFAULT_SCHEDULE})
            new, bl = row["new"], row["baseline"]
            ratio = bl["wall_s_median"] / new["wall_s_median"]
            rows.append({"i": i, "scenario": case["scenario"], "positions": len(cands.positions_m), "candidates": int(cands.n_candidates),
                         "prior_error_m": case["prior_error_m"], "candidates_s": t_c, **row, "ratio_baseline_over_new": ratio})
            print(f"100 m {i:2d} {case['scenario']:8s}: {len(cands.positions_m)} positions x {cands.n_rotations} rotations; new "
                  f"{new['wall_s_median']:.2f} s (fast {new['fast_s_median']:.2f}), baseline {bl['wall_s_median']:.2f} s "
                  f"(fast {bl['fast_s_median']:.2f}): ratio {ratio:.1f}x; error new {new['error_m']:.1f} m {new['error_yaw_deg']:.1f}°, "
                  f"baseline {bl['error_m']:.1f} m {bl['error_yaw_deg']:.1f}°; make_candidates {t_c:.2f} s", flush=True)
            res_new_id, res_new_lik = new["grid_id"], new["grid_likelihood"]
            bl_id = bl["grid_id"]
            if mem is None or len(cands.positions_m) > mem["positions"]:  # the largest query: peak memory
                prov.freeze(True)
                tracemalloc.start()
                _search_and_refine(case, cands, prov, sch, top_k)
                peak = tracemalloc.get_traced_memory()[1]
                tracemalloc.stop()
                tracemalloc.start()
                _search_and_refine(case, cands, prov, DEFAULT_SCHEDULE, top_k)
                peak_bl = tracemalloc.get_traced_memory()[1]
                tracemalloc.stop()
                mem = {"positions": len(cands.positions_m), "candidates": int(cands.n_candidates), "peak_traced_mib": peak / 2**20,
                       "baseline_peak_traced_mib": peak_bl / 2**20}
        else:
            res, _, _, _, _ = _search_and_refine(case, cands, prov, sch, top_k)
            res_new_id = int(res.best_position_index * cands.n_rotations + res.best_rotation_index)
            res_new_lik, bl_id = float(res.best_likelihood), None
        # restricted exhaustive exact search
        NR = cands.n_rotations
        prov.freeze(False)
        centres = [cands.positions_m[res_new_id // NR, :2], case["truth"].position_m[:2]]
        if bl_id is not None:
            centres.append(cands.positions_m[bl_id // NR, :2])
        t = time.perf_counter()
        ep, er, el, n_ex = _restricted_exhaustive(case, cands, prov, centres, a.exhaustive_radius_m)
        t_ex = time.perf_counter() - t
        ex_id = ep * NR + er
        equal = ex_id == res_new_id or abs(el - res_new_lik) <= 1e-12
        eq = {"i": i, "scenario": case["scenario"], "exhaustive_candidates": n_ex, "exhaustive_s": t_ex, "fast_id": res_new_id,
              "fast_likelihood": res_new_lik, "exhaustive_id": int(ex_id), "exhaustive_likelihood": el, "equal": bool(equal),
              "fast_error_m": _errors(cands.pose(res_new_id // NR, res_new_id % NR), case["truth"])[0]}
        if bl_id is not None:
            eq["baseline_equal"] = bool(ex_id == bl_id or abs(el - row["baseline"]["grid_likelihood"]) <= 1e-12)
        eq_rows.append(eq)
        print(f"  equivalence {i:2d} {case['scenario']:8s}: fast {'==' if equal else '!='} exhaustive over {n_ex} candidates "
              f"(fast lik {res_new_lik:.4f}, exhaustive {el:.4f}; fast grid answer {eq['fast_error_m']:.1f} m from the truth)"
              + ("" if bl_id is None else f"; baseline {'==' if eq['baseline_equal'] else '!='}"), flush=True)
        del prov
    med_new = statistics.median(r["new"]["wall_s_median"] for r in rows) if rows else float("nan")
    med_bl = statistics.median(r["baseline"]["wall_s_median"] for r in rows) if rows else float("nan")
    med_ratio = statistics.median(r["ratio_baseline_over_new"] for r in rows) if rows else float("nan")
    n_eq = sum(e["equal"] for e in eq_rows)
    bl_eq = [e["baseline_equal"] for e in eq_rows if "baseline_equal" in e]
    print(f"100 m ±180°: median {med_new:.2f} s new vs {med_bl:.2f} s baseline (DEFAULT_SCHEDULE), median ratio "
          f"{med_ratio:.1f}x over {len(rows)} queries (fast_search + refine_search)")
    print(f"equivalence: fast == restricted exhaustive in {n_eq}/{len(eq_rows)} queries ({100.0 * n_eq / max(1, len(eq_rows)):.0f} %); "
          f"baseline {sum(bl_eq)}/{len(bl_eq)} on the timed ones")
    if mem:
        print(f"peak memory (tracemalloc) of one 100 m search + refinement, {mem['candidates']} candidates: "
              f"{mem['peak_traced_mib']:.0f} MiB (baseline {mem['baseline_peak_traced_mib']:.0f} MiB)")
    out["disc_100m_compass_free"] = {"queries": rows, "wall_s_median": med_new, "baseline_wall_s_median": med_bl,
                                     "ratio_baseline_over_new_median": med_ratio, "memory": mem}
    out["equivalence"] = {"queries": eq_rows, "equal": n_eq, "n": len(eq_rows), "share": n_eq / max(1, len(eq_rows)),
                          "baseline_equal": sum(bl_eq), "baseline_n": len(bl_eq), "restricted_to_m": a.exhaustive_radius_m,
                          "restricted_to": "grid positions within the radius of the fast answer, the truth and the "
                                           "baseline's answer (timed queries), all rotations"}

    # -- 150 m compass-free (the cap) --------------------------------------------------------
    rows150 = []
    sch150 = schedule_for_region(150.0, 1.0, 180.0, 1.0)
    for i in range(a.n_150):
        case = _region_query(i, cities, 150.0, 180.0, a.seed, k_full)
        cands = make_candidates(case["model_rc"], case["prior"], case["preset"])
        prov = DictPanoramas(case["model_rc"])
        row = timed_pair(case, cands, prov, {"new": sch150})["new"]
        tracemalloc.start()
        _search_and_refine(case, cands, prov, sch150, top_k)
        row["peak_traced_mib"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        rows150.append({"i": i, "scenario": case["scenario"], "positions": len(cands.positions_m),
                        "candidates": int(cands.n_candidates), **row})
        print(f"150 m {i} {case['scenario']}: {len(cands.positions_m)} positions, {cands.n_candidates} candidates: "
              f"{row['wall_s_median']:.2f} s, peak {row['peak_traced_mib']:.0f} MiB, levels {row['levels']}", flush=True)
    out["disc_150m_compass_free"] = {"queries": rows150, "schedule": repr(sch150)}

    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    peak_gb = max([mem["peak_traced_mib"] if mem else 0.0] + [r["peak_traced_mib"] for r in rows150]) / 1024.0
    out["process_max_rss_mib"] = rss_mib
    out["goals"] = {"paper_imu_le_0.3s": med_paper <= 0.3, "disc_100m_180_le_3s": med_new <= 3.0,
                    "peak_memory_le_2GB": peak_gb <= 2.0, "equivalence_ge_95pct": n_eq >= 0.95 * len(eq_rows)}
    out["loadavg_end"] = os.getloadavg()
    out["suite_s"] = time.perf_counter() - t_suite
    print(f"process max RSS {rss_mib:.0f} MiB (includes the cities and every panorama held); suite {out['suite_s']:.0f} s; "
          f"load average {load0[0]:.1f} -> {out['loadavg_end'][0]:.1f}")
    print("goals:", out["goals"])
    for c in cities.values():
        c[1].close()
        c[2].close()
    p = write_json("search_regions", out)
    print(f"wrote {p}")
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", choices=("regions", "paper"), default="regions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=None, help="timed repeats per query (regions: 3, paper: 5)")
    ap.add_argument("--top-k", type=int, default=None)
    g = ap.add_argument_group("regions suite")
    g.add_argument("--n-queries", type=int, default=30, help="100 m queries checked against the exhaustive search")
    g.add_argument("--n-timed", type=int, default=6, help="of them, timed against the baseline (and paper-imu queries)")
    g.add_argument("--n-150", type=int, default=1, help="150 m compass-free queries timed")
    g.add_argument("--exhaustive-radius-m", type=float, default=1.5)
    g = ap.add_argument_group("paper suite")
    g.add_argument("--scenario", default="street")
    g.add_argument("--sample-positions", type=int, default=12, help="positions (x all rotations) timed exactly")
    g.add_argument("--no-full", action="store_true", help="skip paper-full")
    g.add_argument("--provider", choices=("rendered", "db-style"), default="rendered",
                   help="rendered: every level ray-cast at its own resolution (RenderedPanoramas); db-style: the fast "
                        "levels block-mode downsampled from 0.25° panoramas as semvps.db stores them")
    a = ap.parse_args(argv)
    if a.repeat is None:
        a.repeat = 3 if a.suite == "regions" else 5
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    return regions_suite(a) if a.suite == "regions" else paper_suite(a)


def paper_suite(a) -> dict:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import write_json

    from semvps import demo
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.frames import wrap_deg
    from semvps.query import to_working_resolution
    from semvps.render import RayCaster
    from semvps.search.candidates import PRESETS, make_candidates
    from semvps.search.exact import exact_search, pano_shape
    from semvps.search.fast import DEFAULT_SCHEDULE, fast_search
    from semvps.search.panoramas import RenderedPanoramas

    city = synthetic.make_city(a.scenario, a.seed)
    k_full = Intrinsics.from_fov(120.0, 1000, 750)
    out: dict = {"scene": {"preset": a.scenario, "seed": a.seed, "triangles": int(city.model.n_faces)}}
    with RayCaster(city.model) as model_rc, RayCaster(demo.dynamic_as_void(city.reality)) as reality_rc:
        imu = PRESETS["paper-imu"]
        case = demo.draw_case(city, reality_rc, model_rc, imu, np.random.default_rng(a.seed), k_full, a.scenario)
        q, k = to_working_resolution(case.query_full, k_full, 250)
        cands = make_candidates(model_rc, case.prior, imu)
        n = city.model.class_set.n
        P, NR = len(cands.positions_m), cands.n_rotations
        print(f"paper-imu: {P} positions x {NR} rotations = {cands.n_candidates} candidates, query {k.width}x{k.height}")
        rendered = RenderedPanoramas(model_rc, cache_size=1 << 20)
        prov = rendered if a.provider == "rendered" else PyramidPanoramas(rendered, pano_shape(0.25)[0])
        kw = dict(n_classes=n, pano_res_deg=0.25)
        if a.top_k:
            kw["top_k"] = a.top_k
        # first call: renders what the fast path needs (timed as rendering)
        t = time.perf_counter()
        first = fast_search(q, k, cands, prov, **kw)
        t_first = time.perf_counter() - t
        render_s = first.timing_s["panoramas_s"]
        print(f"first call {t_first:.2f} s, of which rendering {render_s:.2f} s ({rendered.rendered} panoramas, provider {a.provider})")
        med, ts, res = _timed_fast(fast_search, (q, k, cands, prov), kw, a.repeat)
        tracemalloc.start()
        fast_search(q, k, cands, prov, **kw)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        best = res.best_pose
        err_m = float(np.hypot(best.position_m[0] - case.truth.position_m[0], best.position_m[1] - case.truth.position_m[1]))
        err_yaw = abs(float(wrap_deg(best.yaw_deg - case.truth.yaw_deg)))
        stages = {kk: v for kk, v in res.timing_s.items()}
        print(f"fast path: median {med * 1e3:.0f} ms over {a.repeat} runs {[round(x * 1e3) for x in ts]} ms; stages "
              + ", ".join(f"{kk} {v * 1e3:.0f} ms" for kk, v in stages.items()))
        print(f"fast path peak memory: {peak / 2**20:.0f} MiB traced (process max RSS {rss_mb:.0f} MiB, includes the panorama cache)")
        print(f"pose error vs truth: {err_m:.2f} m, {err_yaw:.2f} deg (best likelihood {res.best_likelihood:.3f})")
        out["paper_imu"] = {
            "positions": P, "rotations": NR, "candidates": int(cands.n_candidates),
            "fast_wall_s_median": med, "fast_wall_s_runs": ts, "fast_stage_s": stages,
            "provider": a.provider, "rendering_s": render_s, "panoramas_rendered": int(rendered.rendered),
            "peak_traced_mib": peak / 2**20, "process_max_rss_mib": rss_mb,
            "stats": {kk: v for kk, v in res.stats.items() if kk not in ("level_values", "reranked_ids")},
            "error_m": err_m, "error_yaw_deg": err_yaw, "schedule": asdict(DEFAULT_SCHEDULE),
        }

        # exhaustive exact on a random sample of positions, extrapolated
        rng = np.random.default_rng(a.seed + 1)
        sample = np.sort(rng.choice(P, size=min(P, a.sample_positions), replace=False))
        sub = replace(cands, positions_m=cands.positions_m[sample], grid_ij=cands.grid_ij[sample])
        H = pano_shape(0.25)[0]
        t = time.perf_counter()
        prov.panoramas(sub.positions_m, H)
        t_render_sample = time.perf_counter() - t
        ex = exact_search(model_rc, q, k, sub, n_classes=n, panoramas=prov, pano_res_deg=0.25)
        n_sample = sub.n_candidates
        per_cand = (ex.timing_s["score_s"] + ex.timing_s["render_s"]) / n_sample
        exhaustive_s = per_cand * cands.n_candidates + ex.timing_s["lut_s"]
        print(f"exhaustive exact: measured on {n_sample} candidates ({len(sample)} random positions x {NR} rotations): "
              f"{per_cand * 1e3:.3f} ms/candidate + {ex.timing_s['lut_s']:.2f} s lookup tables -> EXTRAPOLATED to "
              f"{cands.n_candidates} candidates: {exhaustive_s:.0f} s (rendering the sample's panoramas: "
              f"{t_render_sample:.1f} s, not counted)")
        ratio = exhaustive_s / med
        print(f"ratio exhaustive (extrapolated) / fast: {ratio:.0f}x")
        out["exhaustive_exact"] = {
            "measured_candidates": int(n_sample), "measured_positions": int(len(sample)), "ms_per_candidate": per_cand * 1e3,
            "lut_s": ex.timing_s["lut_s"], "extrapolated_total_s": exhaustive_s, "extrapolated": True,
        }
        out["ratio_exhaustive_over_fast"] = ratio
        goals = {"fast_wall_le_1s": med <= 1.0, "ratio_ge_1000": ratio >= 1000, "peak_memory_le_2GB": peak <= 2 * 2**30}
        out["goals"] = goals
        print("goals:", goals)

        if not a.no_full:
            full = PRESETS["paper-full"]
            fc = make_candidates(model_rc, case.prior, full)
            t = time.perf_counter()
            first = fast_search(q, k, fc, prov, **kw)
            t_first = time.perf_counter() - t
            medf, tsf, rf = _timed_fast(fast_search, (q, k, fc, prov), kw, max(1, a.repeat // 2))
            print(f"paper-full: {fc.n_candidates} candidates ({fc.n_rotations} rotations): fast path median {medf:.2f} s "
                  f"(first call {t_first:.1f} s incl. rendering {first.timing_s['panoramas_s']:.1f} s); stages "
                  + ", ".join(f"{kk} {v * 1e3:.0f} ms" for kk, v in rf.timing_s.items()))
            out["paper_full"] = {"candidates": int(fc.n_candidates), "rotations": int(fc.n_rotations), "fast_wall_s_median": medf,
                                 "fast_wall_s_runs": tsf, "fast_stage_s": rf.timing_s,
                                 "exhaustive_extrapolated_s": per_cand * fc.n_candidates,
                                 "ratio_exhaustive_over_fast": per_cand * fc.n_candidates / medf}
    p = write_json("search" if a.provider == "rendered" else "search_db_style", out)
    print(f"wrote {p}")
    return out


if __name__ == "__main__":
    main()
