"""Search benchmark: the fast path vs exhaustive exact scoring on the paper's search space.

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

Run: ``.venv/bin/python bench/search.py [--repeat 5] [--sample-positions 12]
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


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="street")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sample-positions", type=int, default=12, help="positions (x all rotations) timed exactly")
    ap.add_argument("--top-k", type=int, default=None)
    ap.add_argument("--no-full", action="store_true", help="skip paper-full")
    ap.add_argument("--provider", choices=("rendered", "db-style"), default="rendered",
                    help="rendered: every level ray-cast at its own resolution (RenderedPanoramas); db-style: the fast "
                         "levels block-mode downsampled from 0.25° panoramas as semvps.db stores them")
    a = ap.parse_args(argv)

    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import write_json

    from semvps import demo
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.frames import Pose, wrap_deg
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
              f"{cands.n_candidates} candidates: {exhaustive_s:.0f} s (rendering the sample's panoramas: {t_render_sample:.1f} s, not counted)")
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
