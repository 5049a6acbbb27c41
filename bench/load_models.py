"""Benchmark: load a generated CityJSON of simple LoD2 buildings.

    python bench/load_models.py [--buildings 10000] [--out bench/results/load_models.json]

Generates (in a temporary folder) a CityJSON 2.0 file of N gabled LoD2 buildings (Solid,
7 semantic surfaces each: ground, 4 walls -- two of them pentagons -- and 2 roof planes) on
a grid in EPSG:7415, loads it with ``semvps.citymodel.load.load_model``, and prints
triangles per second (best of ``--repeat`` timed runs) and the peak memory of one more run
under tracemalloc (Python and numpy allocations) plus the process's peak RSS. Writes the
numbers with Python / numpy / platform versions to the JSON file.

The bare-mesh case (``--bare-mesh-triangles 20000``; 0 skips it) writes the buildings of such
a file, about that many triangles, as one OBJ without groups and with every face's own
vertices (as many LoD2 downloads are), and loads it twice, best of ``--repeat`` each: with
the ground as today's models get it (split into buildings by connectivity, TIN through the
wall bottoms: ``citymodel.ground``) and, as the baseline in the same run, with
``add_ground = "never"`` (the load without that work; before the split, such a mesh got a
flat quad, which costs nothing). It prints the ratio; the issue's goal is <= 2x.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np


def make_cityjson(n: int, path: Path, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    verts: list[list[int]] = []
    objects = {}
    mm = 1000  # transform scale 0.001: vertices in mm
    for i in range(n):
        gx, gy = divmod(i, side)
        x0, y0 = gx * 30.0, gy * 25.0
        w, d = rng.uniform(8, 18), rng.uniform(8, 14)
        h, ridge = rng.uniform(5, 20), rng.uniform(2, 5)
        b = len(verts)
        pts = [
            (x0, y0, 0), (x0 + w, y0, 0), (x0 + w, y0 + d, 0), (x0, y0 + d, 0),  # 0-3 ground
            (x0, y0, h), (x0 + w, y0, h), (x0 + w, y0 + d, h), (x0, y0 + d, h),  # 4-7 eaves
            (x0, y0 + d / 2, h + ridge), (x0 + w, y0 + d / 2, h + ridge),  # 8-9 ridge
        ]
        verts.extend([[round(p[0] * mm), round(p[1] * mm), round(p[2] * mm)] for p in pts])
        q = lambda *k, b=b: [[b + j for j in k]]  # noqa: E731
        shell = [
            q(0, 3, 2, 1),  # ground (down)
            q(0, 1, 5, 4),  # south wall
            q(1, 2, 6, 9, 5),  # east gable
            q(2, 3, 7, 6),  # north wall
            q(3, 0, 4, 8, 7),  # west gable
            q(4, 5, 9, 8),  # south roof
            q(7, 8, 9, 6),  # north roof
        ]
        objects[f"B{i}"] = {
            "type": "Building",
            "attributes": {"measuredHeight": round(h + ridge, 2)},
            "geometry": [{
                "type": "Solid", "lod": "2.2", "boundaries": [shell],
                "semantics": {"surfaces": [{"type": "GroundSurface"}, {"type": "WallSurface"}, {"type": "RoofSurface"}],
                              "values": [[0, 1, 1, 1, 1, 2, 2]]},
            }],
        }
    doc = {
        "type": "CityJSON", "version": "2.0",
        "transform": {"scale": [0.001, 0.001, 0.001], "translate": [85000.0, 445000.0, 0.0]},
        "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/7415"},
        "CityObjects": objects, "vertices": verts,
    }
    path.write_text(json.dumps(doc, separators=(",", ":")))
    return {"buildings": n, "vertices": len(verts), "surfaces": 7 * n, "bytes": path.stat().st_size}


def bare_mesh_case(n_triangles: int, tmp: Path, repeat: int) -> dict:
    """Load a ~``n_triangles`` bare mesh (one OBJ, no groups, unshared vertices) with and without the added ground."""
    from semvps.citymodel.load import load_model

    src = tmp / "bare_src.city.json"
    make_cityjson(max(3, int(round(n_triangles / 16))), src, seed=1)  # 16 triangles a gabled building
    sc = load_model(src, rules={"geometry": {"add_ground": "never"}}).scene
    v = sc.to_model(sc.vertices_m)[sc.faces].reshape(-1, 3)
    obj = tmp / "bare.obj"
    obj.write_text("\n".join([f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in v]
                             + [f"f {3 * i + 1} {3 * i + 2} {3 * i + 3}" for i in range(sc.n_faces)]) + "\n")

    def best(rules):
        ts, r = [], None
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            r = load_model(obj, crs="EPSG:7415", rules=rules)
            ts.append(time.perf_counter() - t0)
        return min(ts), r

    best(None)  # warm-up (imports, the ray caster's first build)
    t_base, _ = best({"geometry": {"add_ground": "never"}})
    t_new, r = best(None)
    return {"triangles": sc.n_faces, "bytes": obj.stat().st_size, "baseline_no_ground_s": round(t_base, 4),
            "with_split_and_tin_s": round(t_new, 4), "ratio": round(t_new / t_base, 3), "ground": r.report.ground}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--buildings", type=int, default=10000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--bare-mesh-triangles", type=int, default=20000, help="the bare-mesh case's size (0: skip it)")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "load_models.json")
    a = ap.parse_args(argv)

    from semvps.citymodel.load import load_model

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.city.json"
        t0 = time.perf_counter()
        info = make_cityjson(a.buildings, path)
        gen_s = time.perf_counter() - t0
        times = []
        res = None
        for _ in range(max(1, a.repeat)):
            t0 = time.perf_counter()
            res = load_model(path)
            times.append(time.perf_counter() - t0)
        tracemalloc.start()
        load_model(path)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        bare = bare_mesh_case(a.bare_mesh_triangles, Path(tmp), a.repeat) if a.bare_mesh_triangles > 0 else None
    best = min(times)
    rep = res.report
    model_tris = rep.triangles
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {
        "benchmark": "load_model on a generated CityJSON 2.0 of gabled LoD2 buildings",
        "input": info,
        "generate_s": round(gen_s, 3),
        "load_s": [round(t, 4) for t in times],
        "load_best_s": round(best, 4),
        "triangles": model_tris,
        "triangles_per_s": round(model_tris / best),
        "surfaces_per_s": round(info["surfaces"] / best),
        "mb_per_s": round(info["bytes"] / 1e6 / best, 2),
        "peak_traced_mb": round(peak / 1e6, 1),
        "peak_rss_mb": round(rss_kb / 1024, 1),
        "objects": rep.objects,
        "area_per_class_m2": rep.area_per_class_m2,
        "bare_mesh": bare,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{info['buildings']} buildings, {info['bytes'] / 1e6:.1f} MB: {model_tris} triangles in {best:.3f} s "
          f"= {out['triangles_per_s']:,} triangles/s ({out['mb_per_s']} MB/s); peak traced {out['peak_traced_mb']} MB, "
          f"peak RSS {out['peak_rss_mb']} MB -> {a.out}")
    if bare:
        print(f"bare mesh, {bare['triangles']} triangles, unshared vertices: {bare['with_split_and_tin_s']:.3f} s with the split and "
              f"the TIN ({bare['ground']['description']}) vs {bare['baseline_no_ground_s']:.3f} s without a ground: "
              f"ratio {bare['ratio']:.2f} (goal <= 2)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
