"""Sequences benchmark (issue 14): single-frame vs online vs smoothed on synthetic walks.

    .venv/bin/python bench/track.py --cases street,alley,burst,street_drive,alley_drive --seed 0 --json out/bench_track.json

Rules: fixed seeds; per-frame cost is the median over the sequence, single-frame and
sequence measured in the same run on the same machine; versions and machine in the JSON.
No panorama DB (panoramas ray-cast on demand), so the cost is dominated by rendering.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

import semvps
from semvps.citymodel import synthetic
from semvps.demo import dynamic_as_void
from semvps.render import RayCaster
from semvps.evaluate.sequences import SEQUENCE_CASES
from semvps.track.sequences import NARROW_CAMERA, evaluate_sequence, make_sequence

#: the sequence study's cases (semvps.evaluate.sequences.SEQUENCE_CASES): street, alley, burst and the
#: forward-camera vehicle drives street_drive, alley_drive (issue 23)
CASES = {name: (scen, spec) for name, (scen, spec, _) in SEQUENCE_CASES.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--frames", type=int, default=0, help="override the number of frames (0: the case's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="out/bench_track.json")
    a = ap.parse_args()
    results = {"python": sys.version.split()[0], "numpy": np.__version__, "machine": platform.machine(),
               "cpus": os.cpu_count(), "camera": vars(NARROW_CAMERA) if hasattr(NARROW_CAMERA, "__dict__") else str(NARROW_CAMERA),
               "config": "auto", "cases": {}}
    for name in a.cases.split(","):
        scen, spec = CASES[name]
        if a.frames:
            spec = spec.__class__(**{**{k: getattr(spec, k) for k in spec.__dataclass_fields__}, "n_frames": a.frames})
        city = synthetic.make_city(scen, a.seed)
        t0 = time.perf_counter()
        with semvps.Localizer(city.model) as loc, RayCaster(dynamic_as_void(city.reality)) as rc:
            seq = make_sequence(city, loc.caster, rc, spec, seed=a.seed)
            r = evaluate_sequence(loc, seq, semvps.CONFIGS["auto"])
        r["wall_s"] = time.perf_counter() - t0
        results["cases"][name] = r
        print(f"== {name} ({spec.n_frames} frames, {r['wall_s']:.0f} s)")
        for m, v in r["methods"].items():
            cov = "" if v["coverage68"] is None else f" cov68 {v['coverage68']:.2f}"
            print(f"  {m:9s} mean {v['mean_m']:6.2f} median {v['median_m']:6.2f} along-med {v['along_median_m']:5.2f} "
                  f"cross-med {v['cross_median_m']:5.2f} yaw-mean {v['yaw_mean_deg']:5.2f}{cov}")
        ms = r["methods"]
        print(f"  track / single mean: online {ms['online']['mean_m'] / max(ms['single']['mean_m'], 1e-9):.2f}, "
              f"smoothed {ms['smoothed']['mean_m'] / max(ms['single']['mean_m'], 1e-9):.2f}; ok (of them > 5 m): "
              + ", ".join(f"{m} {ms[m]['ok']} ({ms[m]['ok_over_5m']})" for m in ("single", "online", "smoothed")))
        c = r["cost_s"]
        print(f"  cost/frame: single {c['single_median']:.2f} s, sequence {c['sequence_median']:.2f} s (x{c['ratio']:.2f}); "
              f"odometry fit {r['filter']['odometry']} (true yaw offset {r['vio_yaw_offset_true_deg']:.1f})")
        sys.stdout.flush()
    os.makedirs(os.path.dirname(a.json) or ".", exist_ok=True)
    with open(a.json, "w") as f:
        json.dump(results, f, indent=1, default=str)
    print("wrote", a.json)


if __name__ == "__main__":
    main()
