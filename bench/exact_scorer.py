"""Baselines later speed-ups are measured against.

* exact scorer: ms per candidate (eq. 9-18 on a rendered candidate vs a query) at 250x188
  and 1000x750, both for the fast ``QueryScorer`` and the one-call ``dice/jaccard/boundary_f1``
  functions (ratio printed);
* renderer: panoramas/s at 720x360 and 1440x720 on the default synthetic city, and
  candidates/s of the paper's per-pose path (perspective from a stored panorama).

Run: ``.venv/bin/python bench/exact_scorer.py`` (writes bench/results/exact_scorer.json).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import median_time, write_json  # noqa: E402

from semvps.camera import Intrinsics  # noqa: E402
from semvps.citymodel import synthetic  # noqa: E402
from semvps.frames import Pose  # noqa: E402
from semvps.metrics import QueryScorer, boundary_f1, dice, jaccard  # noqa: E402
from semvps.projection import perspective_lut  # noqa: E402
from semvps.render import RayCaster  # noqa: E402


def main() -> None:
    city = synthetic.make_city("street", 0)
    rng = np.random.default_rng(0)
    out: dict = {"scene": {"preset": "street", "seed": 0, "triangles": int(city.model.n_faces)}}
    with RayCaster(city.model) as rc:
        xy = city.sample_street_position(rng, margin_m=2.0)
        pos = (float(xy[0]), float(xy[1]), 1.5)
        scorer_rows = {}
        for w, h in ((250, 188), (1000, 750)):
            k = Intrinsics.from_fov(120, w, h)
            q = rc.perspective(Pose(pos, 10.0), k).labels
            cands = np.stack([rc.perspective(Pose(pos, 10.0 + d), k).labels for d in range(16)])
            s = QueryScorer(q, 6)
            t_fast, _ = median_time(lambda: s.score_many(cands), repeat=5)
            t_ref, _ = median_time(lambda: [(dice(q, c, 6), jaccard(q, c, 6), boundary_f1(q, c, 6)) for c in cands[:4]], repeat=3)
            fast_ms, ref_ms = 1e3 * t_fast / len(cands), 1e3 * t_ref / 4
            scorer_rows[f"{w}x{h}"] = {"query_scorer_ms_per_candidate": fast_ms, "functions_ms_per_candidate": ref_ms,
                                       "ratio_functions_over_scorer": ref_ms / fast_ms}
            print(f"exact scorer {w}x{h}: QueryScorer {fast_ms:.2f} ms/candidate, "
                  f"dice+jaccard+bf functions {ref_ms:.2f} ms -> {ref_ms / fast_ms:.1f}x")
        out["exact_scorer"] = scorer_rows
        render_rows = {}
        for w, h in ((720, 360), (1440, 720)):
            t, _ = median_time(lambda: rc.panorama(pos, h, w), repeat=5)
            render_rows[f"{w}x{h}"] = {"panoramas_per_s": 1.0 / t, "ms_per_panorama": 1e3 * t, "mrays_per_s": w * h / t / 1e6}
            print(f"renderer {w}x{h}: {1 / t:.1f} panoramas/s ({1e3 * t:.1f} ms, {w * h / t / 1e6:.1f} Mrays/s)")
        out["renderer"] = render_rows
        # the paper's per-candidate image from a stored panorama (gnomonic LUT gather) vs a direct ray cast
        k = Intrinsics.from_fov(120, 250, 188)
        pano = rc.panorama(pos, 720).labels
        lut = perspective_lut(k, Pose(pos, 33.0).world_from_camera, 720, 1440)
        t_gather, _ = median_time(lambda: lut.sample(pano), repeat=20)
        t_direct, _ = median_time(lambda: rc.perspective(Pose(pos, 33.0), k), repeat=10)
        out["candidate_image_250x188"] = {"lut_gather_ms": 1e3 * t_gather, "direct_raycast_ms": 1e3 * t_direct,
                                          "ratio_direct_over_gather": t_direct / t_gather}
        print(f"candidate image 250x188: LUT gather {1e3 * t_gather:.2f} ms, "
              f"direct ray cast {1e3 * t_direct:.2f} ms -> {t_direct / t_gather:.1f}x")
    p = write_json("exact_scorer", out)
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
