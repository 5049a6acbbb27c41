"""Batch localization on Dask (issue 22, item 4): throughput of ``semvps localize-batch`` with
2 LocalCluster workers against 1, on the same 20 frames, in the same run.

    nice .venv/bin/python bench/batch.py [--frames 20] [--workers 2] [--working-width-px 250]

The site: a 200 m synthetic city (``street``, seed 0) saved as OBJ (EPSG:2326), the frames'
label PNGs rendered from it at known poses along its streets (320x240, 60° horizontal), each
prior 2.5 m and 6° off with stated accuracies 4 m / 5°; the configuration is ``semvps
localize``'s default (``auto``, working width 250).  Each run is :func:`semvps.batch.run_batch`
on a fresh LocalCluster (worker processes, one Dask thread each, the engine on the worker's share
of the cores, and a third run of one worker on that share alone: the per-core scale-out): ``setup_s`` is until every worker
had the scene open (cluster start included), the throughput is the frames over the rest of the
wall time (``steady``) and over all of it (``end_to_end``).  The two runs' answers must be the
same (timings aside).  The machine's load average at the start and the end is in the JSON
(bench/results/batch.json, with versions and machine): a shared machine's other work shows
there, and a ratio measured under load is the load's as much as ours.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from PIL import Image

import semvps
from _common import write_json
from semvps.batch import BatchSpec, run_batch
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.citymodel.export import save_obj
from semvps.frames import Pose
from semvps.render import RayCaster
from semvps.search.candidates import ground_below

CAM = Intrinsics(277.0, 277.0, 160.0, 120.0, 320, 240)  # 60° horizontal
CAM_SPEC = "fx=277,fy=277,cx=160,cy=120,width=320,height=240"
CRS = "EPSG:2326"


def make_site(folder: Path, n: int) -> tuple[Path, Path]:
    """(model OBJ, FRAMES.csv) of ``n`` frames along the city's streets."""
    folder.mkdir(parents=True, exist_ok=True)
    city = synthetic.make_city("street", 0, size_m=200)
    obj = save_obj(city.model, folder / "city.obj")
    scene = semvps.load_scene(str(obj), CRS)
    rng = np.random.default_rng(0)
    streets = city.street_axes
    rows = ["image,t_s,E,N,accuracy_m,yaw_deg,yaw_accuracy_deg"]
    with RayCaster(scene) as rc:
        for i in range(n):
            s = streets[i % len(streets)]
            along = float(rng.uniform(s.start_m + 15, s.end_m - 15))
            side = float(rng.uniform(-0.3, 0.3)) * s.width_m
            xy = np.array([along, s.center_m + side]) if s.axis == 0 else np.array([s.center_m + side, along])
            yaw = float(rng.uniform(-180, 180))
            z = float(ground_below(rc, xy[None])[0][0]) + 1.5
            pose = Pose((float(xy[0]), float(xy[1]), z), yaw, 0.0, 0.0)
            Image.fromarray(rc.perspective(pose, CAM).labels).save(folder / f"f{i:03d}.png")
            e, nn, _ = scene.to_model(np.array(pose.position_m))
            rows.append(f"f{i:03d}.png,{i},{e + 2.0:.3f},{nn - 1.5:.3f},4,{yaw + 6.0:.3f},5")
    csv = folder / "FRAMES.csv"
    csv.write_text("\n".join(rows) + "\n")
    return obj, csv


def answers(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        d = json.loads(line)
        out[d["row"]] = {k: v for k, v in d.items() if k != "timing_s"}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--working-width-px", type=int, default=250)
    ap.add_argument("--folder", type=Path, default=Path("out/bench_batch"))
    a = ap.parse_args()
    load0 = os.getloadavg()
    obj, csv = make_site(a.folder, a.frames)
    spec = BatchSpec(model=str(obj), camera=CAM_SPEC, config=semvps.CONFIGS["auto"].with_(working_width_px=a.working_width_px),
                     crs=CRS, palette="ids")
    runs = {}
    # (workers, engine threads a worker): one worker on every core, the workers on their share,
    # and one worker on one thread (the per-core scale-out's baseline)
    share = max(1, (os.cpu_count() or 1) // a.workers)
    for key, n_w, th in (("1w", 1, None), (f"{a.workers}w", a.workers, None), ("1w1t", 1, share)):
        out = a.folder / f"results_{key}.jsonl"
        s = run_batch(spec, csv, out, scheduler="local", n_workers=n_w, overwrite=True, engine_threads=th)
        n = s.localized + s.failed
        runs[key] = {"workers": n_w, "engine_threads": th or max(1, (os.cpu_count() or 1) // n_w), "frames": n,
                     "failed": s.failed, "wall_s": s.wall_s, "setup_s": s.setup_s,
                     "steady_frames_per_s": n / (s.wall_s - s.setup_s), "end_to_end_frames_per_s": n / s.wall_s}
        r = runs[key]
        print(f"{n_w} worker(s) x {r['engine_threads']} engine thread(s): {n} frames ({s.failed} failed) in {s.wall_s:.1f} s "
              f"(setup {s.setup_s:.1f} s): {r['steady_frames_per_s']:.3f} frames/s steady, "
              f"{r['end_to_end_frames_per_s']:.3f} end to end", flush=True)
    one, many, one_t = runs["1w"], runs[f"{a.workers}w"], runs["1w1t"]
    same = all(answers(a.folder / "results_1w.jsonl") == answers(a.folder / f"results_{k}.jsonl") for k in runs)
    ratio = many["steady_frames_per_s"] / one["steady_frames_per_s"]
    ratio_e2e = many["end_to_end_frames_per_s"] / one["end_to_end_frames_per_s"]
    ratio_core = many["steady_frames_per_s"] / one_t["steady_frames_per_s"]
    load1 = os.getloadavg()
    print(f"throughput {a.workers} workers / 1 (each on its share of the cores): {ratio:.2f}x steady, {ratio_e2e:.2f}x end "
          f"to end (goal >= 1.7x); {a.workers} workers / 1 worker on {share} thread(s): {ratio_core:.2f}x steady; "
          f"answers identical: {same}; load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end "
          f"({os.cpu_count()} CPUs)")
    p = write_json("batch", {"frames": a.frames, "workers": a.workers, "working_width_px": a.working_width_px, "runs": list(runs.values()),
                             "ratio_steady": ratio, "ratio_end_to_end": ratio_e2e, "ratio_per_core_steady": ratio_core,
                             "answers_identical": same,
                             "loadavg_start": list(load0), "loadavg_end": list(load1), "camera": CAM_SPEC})
    print(f"wrote {p}")


if __name__ == "__main__":
    main()
