"""Benchmark: the panorama DB build (offline stage) and reads.

Measures, in one run on the synthetic ``street`` city (seed 0) around a street crossing:

* raw ray-cast throughput: ``RayCaster.panorama`` of a sample of the DB's positions at
  0.25° (the baseline, measured before and after the build: another process may share
  the CPU, the mean of the two brackets the build);
* build throughput (positions/s) at 0.25° with levels 1°, 2° and 4°, the overhead ratio
  raw / build (downsampling, checksums, compression, writes, bookkeeping);
* bytes per position at 0.25° and 0.5° (labels, all levels, no depth);
* read throughput (panoramas/s, cold cache) of level 0 and of the 2° level.

The paper's case is a 40 m disc at 1 m (~5000 grid nodes). By default this builds a
15 m disc and extrapolates the 40 m disc's build time and size from the measured rates
(``--radius-m 40`` builds the full disc). Results: bench/results/build_db.json.

    python bench/build_db.py [--radius-m 15] [--repeat 3]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import median_time, write_json  # noqa: E402

from semvps.citymodel.synthetic import make_city  # noqa: E402
from semvps.db import Area, PanoramaDB, build_database, plan_grid  # noqa: E402
from semvps.render import RayCaster  # noqa: E402

CENTER = (-40.0, -50.0)  # crossing of two ~25-29 m wide streets in make_city("street", 0)
PAPER_RADIUS_M = 40.0


def _raw_rate(caster: RayCaster, sample: np.ndarray, height_px: int, repeat: int, threads: int = 1) -> float:
    """Panoramas/s of plain ``RayCaster.panorama`` calls (each already casts on all cores); with
    ``threads`` > 1, that many calls at once (as the build's worker threads do)."""
    if threads == 1:
        t, _ = median_time(lambda: [caster.panorama(p, height_px) for p in sample], repeat=repeat, warmup=1)
    else:
        with ThreadPoolExecutor(threads) as ex:
            t, _ = median_time(lambda: list(ex.map(lambda p: caster.panorama(p, height_px), sample)), repeat=repeat, warmup=1)
    return len(sample) / t


def _read_rate(db: PanoramaDB, level: int, batch: int, repeat: int, disc_m: float | None = None) -> float:
    """Cold-cache panoramas/s: random batches of ``batch`` positions, or (``disc_m``) the
    positions within that radius of the centre, as a search asks for them."""
    if disc_m is None:
        order = np.random.default_rng(0).permutation(len(db))
        batches = [order[k:k + batch] for k in range(0, len(order), batch)]
    else:
        order = db.within(CENTER, disc_m)
        batches = [order]

    def run():
        db.close()  # drop the cache: cold reads
        for b in batches:
            db.read(b, level)

    t, _ = median_time(run, repeat=repeat, warmup=1)
    return len(order) / t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--radius-m", type=float, default=15.0, help="disc to build (40 = the paper's case, slow here)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sample", type=int, default=24, help="positions in the raw ray-cast baseline")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="keep the DBs in this folder")
    a = ap.parse_args()

    city = make_city("street", 0)
    caster = RayCaster(city.model)
    work = a.keep or Path(tempfile.mkdtemp(prefix="semvps-bench-db-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        area = Area.disc(CENTER, a.radius_m)
        t0 = time.perf_counter()
        plan = plan_grid(caster, area)
        t_plan = time.perf_counter() - t0
        plan40 = plan if a.radius_m == PAPER_RADIUS_M else plan_grid(caster, Area.disc(CENTER, PAPER_RADIUS_M))
        n, n40 = len(plan.positions_local), len(plan40.positions_local)
        rng = np.random.default_rng(1)
        sample = plan.positions_local[rng.choice(n, size=min(a.sample, n), replace=False)]
        print(f"disc {a.radius_m:g} m at 1 m: {len(plan.nodes_ij)} grid nodes, {n} positions (planned in {t_plan:.2f} s); "
              f"the {PAPER_RADIUS_M:g} m disc has {len(plan40.nodes_ij)} nodes, {n40} positions", flush=True)

        raw_before = _raw_rate(caster, sample, 720, a.repeat)
        raw2_before = _raw_rate(caster, sample, 720, a.repeat, threads=a.workers)
        print(f"raw ray casting at 0.25° (720x1440): {raw_before:.2f} panoramas/s one call at a time, "
              f"{raw2_before:.2f} with {a.workers} calls at once", flush=True)
        builds = {}
        for res in (0.25, 0.5):
            out = work / f"db_{res:g}.zarr"
            shutil.rmtree(out, ignore_errors=True)
            rep = build_database(caster, area, out=out, pano_res_deg=res, levels_deg=(1.0, 2.0, 4.0), n_workers=a.workers)
            builds[res] = rep
            print(f"build {res:g}°: {rep.n_positions} positions in {rep.seconds:.1f} s = {rep.positions_per_s:.2f} positions/s, "
                  f"{rep.bytes_per_position / 1e3:.1f} kB/position", flush=True)
            if res == 0.25:
                raw_after = _raw_rate(caster, sample, 720, a.repeat)
                raw2_after = _raw_rate(caster, sample, 720, a.repeat, threads=a.workers)
                print(f"raw ray casting at 0.25° again: {raw_after:.2f} / {raw2_after:.2f} panoramas/s", flush=True)
        raw = 0.5 * (raw_before + raw_after)
        raw2 = 0.5 * (raw2_before + raw2_after)
        b25 = builds[0.25]
        overhead = raw / b25.positions_per_s
        overhead2 = raw2 / b25.positions_per_s

        db = PanoramaDB.open(work / "db_0.25.zarr", cache_bytes=256 << 20)
        read0 = _read_rate(db, 0, 32, a.repeat)
        read2 = _read_rate(db, 2, 32, a.repeat)
        disc = min(5.0, a.radius_m)
        read0d = _read_rate(db, 0, 0, a.repeat, disc_m=disc)
        read2d = _read_rate(db, 2, 0, a.repeat, disc_m=disc)
        print(f"read, cold cache, random batches of 32: level 0 (0.25°) {read0:.0f} panoramas/s, level 2 (2°) {read2:.0f} panoramas/s; "
              f"a {disc:g} m disc at once: {read0d:.0f} / {read2d:.0f} panoramas/s", flush=True)

        extrap = a.radius_m != PAPER_RADIUS_M
        t40 = n40 / b25.positions_per_s
        result = {
            "city": "synthetic street, seed 0", "center_local_m": list(CENTER), "radius_m": a.radius_m, "spacing_m": 1.0,
            "n_grid_nodes": int(len(plan.nodes_ij)), "n_positions": n, "workers": a.workers,
            "raw_raycast_panoramas_per_s_0.25deg": {"before_build": raw_before, "after_build": raw_after, "mean": raw},
            "raw_raycast_panoramas_per_s_0.25deg_concurrent": {"calls_at_once": a.workers, "before_build": raw2_before,
                                                                "after_build": raw2_after, "mean": raw2},
            "build_positions_per_s_0.25deg": b25.positions_per_s,
            "build_seconds_0.25deg": b25.seconds,
            "overhead_ratio_raw_over_build": overhead,
            "overhead_ratio_concurrent_raw_over_build": overhead2,
            "build_positions_per_s_0.5deg": builds[0.5].positions_per_s,
            "bytes_per_position": {"0.25deg_with_1_2_4deg_levels": b25.bytes_per_position,
                                   "0.5deg_with_1_2_4deg_levels": builds[0.5].bytes_per_position},
            "read_panoramas_per_s_cold": {"random_batches_of_32": {"level0_0.25deg": read0, "level2_2deg": read2},
                                          f"disc_{disc:g}m": {"n": int(len(db.within(CENTER, disc))),
                                                              "level0_0.25deg": read0d, "level2_2deg": read2d}},
            "paper_case_40m_disc": {
                "n_grid_nodes": int(len(plan40.nodes_ij)), "n_positions": n40, "extrapolated": extrap,
                "build_seconds_0.25deg": t40,
                "bytes_0.25deg": n40 * b25.bytes_per_position, "bytes_0.5deg": n40 * builds[0.5].bytes_per_position,
                "note": ("extrapolated from the measured per-position rate and size of the smaller disc"
                         if extrap else "measured"),
            },
        }
        p = write_json("build_db", result)
        word = "extrapolated" if extrap else "measured"
        print(f"overhead ratio raw ray casting / build = {overhead:.2f} (one call at a time), "
              f"{overhead2:.2f} ({a.workers} calls at once, the same concurrency as the build)")
        print(f"40 m disc ({n40} positions, {word}): build {t40 / 60:.1f} min at 0.25°, "
              f"{n40 * b25.bytes_per_position / 1e6:.0f} MB at 0.25°, {n40 * builds[0.5].bytes_per_position / 1e6:.0f} MB at 0.5°")
        print(f"wrote {p}")
    finally:
        caster.close()
        if a.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
