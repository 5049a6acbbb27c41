"""The pick benchmark: the engine's search + refine stages on the paper-imu space, the
``auto`` pick (log-posterior ranking, the distinct basins refined, the winner polished in
pitch and roll) against the paper's pick (likelihood ranking, the winner alone refined in
x, y, yaw: ``CONFIGS["paper-likelihood"]``), on the same queries and warm panoramas.

Queries as ``bench/search.py --suite regions`` makes its paper-imu ones (street, foliage and
alley cities, seeds 0 and 1; off-grid truth; the query from the city's reality); the prior
states the demo's honest accuracies.  Panoramas come from memory (a warm-up run renders
them), so the timing is the search and the refinement (which ray-casts), not the
rendering.  Medians of ``--repeat`` interleaved runs per query, then the median over
queries, and the ratio auto / paper; and the refinement's share of the time (the basins'
pattern searches, ray casting).  Writes bench/results/pick.json.

Run: ``.venv/bin/python bench/pick.py [--queries 6] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, write_json  # noqa: E402
from search import DictPanoramas, _errors, _region_query  # noqa: E402


def _run(case, cands, prov, rule: str, density, beta: float):
    from semvps.likelihood import PAPER_TABLE_I
    from semvps.pipeline.basins import refine_and_pick
    from semvps.pipeline.search import run_search

    t = time.perf_counter()
    rank = (density.log_position(cands.positions_m), density.log_yaw(cands.rotations()[:, 0]), beta) if rule == "posterior" else None
    st = run_search(case["model_rc"], case["q"], case["k"], cands, params=PAPER_TABLE_I, panoramas=prov, rank_prior=rank)
    t_search = time.perf_counter() - t
    pk = refine_and_pick(case["model_rc"], st, rule=rule, n_basins=4 if rule == "posterior" else 1, density=density,
                         beta=beta, refine=True)
    return pk.best.pose, time.perf_counter() - t, t_search, len(pk.basins), pk.refine_s


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)

    from semvps import demo
    from semvps.camera import Intrinsics
    from semvps.pipeline.config import DEFAULT_CONFIG
    from semvps.pipeline.prior_density import prior_density
    from semvps.query import to_working_resolution
    from semvps.search.candidates import PRESETS, make_candidates

    k_full = Intrinsics.from_fov(120.0, 1000, 750)
    imu = PRESETS["paper-imu"]
    cities: dict = {}
    load0 = os.getloadavg()
    rows = []
    beta = float(DEFAULT_CONFIG.pick_temperature)
    for i in range(a.queries):
        base = _region_query(i, cities, imu.radius_m, imu.yaw_range_deg, a.seed, k_full)
        city, model_rc, reality_rc = cities[(base["scenario"], base["city_seed"])]
        case_ = demo.draw_case(city, reality_rc, model_rc, imu, np.random.default_rng([a.seed, 40, i]), k_full, base["scenario"])
        q, k = to_working_resolution(case_.query_full, k_full, 250)
        case = {**base, "truth": case_.truth, "q": q, "k": k}
        cands = make_candidates(model_rc, case_.prior, imu)
        density = prior_density(case_.prior, demo.stated_accuracy_m(base["scenario"]), demo.stated_yaw_accuracy_deg(),
                                has_compass=True)
        prov = DictPanoramas(model_rc)
        for rule in ("likelihood", "posterior"):  # warm-up: renders every panorama either asks for
            _run(case, cands, prov, rule, density, beta)
        prov.freeze(True)
        ts = {"likelihood": [], "posterior": []}
        ss = {"likelihood": [], "posterior": []}
        rs = {"likelihood": [], "posterior": []}
        last = {}
        for _ in range(a.repeat):
            for rule in ts:
                pose, t, t_s, nb, t_r = _run(case, cands, prov, rule, density, beta)
                ts[rule].append(t)
                ss[rule].append(t_s)
                rs[rule].append(t_r)
                last[rule] = (pose, nb)
        row = {"i": i, "scenario": base["scenario"], "positions": int(len(cands.positions_m))}
        for rule in ts:
            e_m, e_yaw = _errors(last[rule][0], case["truth"])
            row[rule] = {"wall_s_median": statistics.median(ts[rule]), "search_s_median": statistics.median(ss[rule]),
                         "refine_s_median": statistics.median(rs[rule]), "runs_s": ts[rule], "error_m": e_m,
                         "error_yaw_deg": e_yaw, "basins": last[rule][1]}
        rows.append(row)
        print(f"paper-imu {i} {base['scenario']:8s}: paper pick {row['likelihood']['wall_s_median'] * 1e3:.0f} ms "
              f"({row['likelihood']['error_m']:.2f} m), auto pick {row['posterior']['wall_s_median'] * 1e3:.0f} ms "
              f"({row['posterior']['error_m']:.2f} m, {row['posterior']['basins']} basins, refinement "
              f"{row['posterior']['refine_s_median'] * 1e3:.0f} ms)", flush=True)
    med = {rule: statistics.median(r[rule]["wall_s_median"] for r in rows) for rule in ("likelihood", "posterior")}
    ratio = med["posterior"] / med["likelihood"]
    # the refinement's share of each query's median time, then the median over queries
    share = {rule: statistics.median(r[rule]["refine_s_median"] / r[rule]["wall_s_median"] for r in rows)
             for rule in ("likelihood", "posterior")}
    print(f"median over {len(rows)} queries: paper pick {med['likelihood'] * 1e3:.0f} ms, auto pick {med['posterior'] * 1e3:.0f} ms, "
          f"ratio {ratio:.2f} (search + refine, warm panoramas; load average {load0[0]:.1f} on {os.cpu_count()} cores); "
          f"refinement's share: paper pick {share['likelihood']:.0%}, auto pick {share['posterior']:.0%}")
    out = {"machine": machine_info(), "loadavg_start": load0, "queries": rows, "median_s": med, "ratio_auto_over_paper": ratio,
           "refine_share_median": share, "pick_temperature": beta}
    write_json("pick", out)  # bench/results/pick.json
    return out


if __name__ == "__main__":
    main()
