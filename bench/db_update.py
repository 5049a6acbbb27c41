"""Benchmark: the DB follows a label update (``semvps db update``) against a full rebuild.

On the synthetic ``street`` city (seed 0) around a street crossing: a DB over a disc
(0.25° panoramas, levels 1°, 2°, 4°, as ``semvps build``'s defaults); a label change of
``--share`` (default 5 %) of the facade area within ``--change-radius-m`` of the centre (whole
wall faces, stone <-> glass: the faces nearest ``--clusters`` random seed faces, as re-clads
come in blocks; ``--clusters 0``: faces at random); then, in the same run, the update
(:func:`semvps.db.follow.update_database`) of a copy of the DB and a full build from scratch
on the changed model.  Reports the positions affected (share), those patched (only their
windows' pixels re-cast: :mod:`semvps.db.patch`) and rendered whole, the rays the search and
the patch cast as shares of a full render, the update's and the rebuild's seconds and their
ratio (``update_over_rebuild``), and whether the updated DB equals the rebuilt one (every
array, bit for bit).  One run each (a rebuild is the expensive baseline); the
machine is in the JSON.  Results: bench/results/db_update.json.

    python bench/db_update.py [--radius-m 12] [--spacing-m 1] [--share 0.05]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

from semvps.citymodel.scene import Scene  # noqa: E402
from semvps.citymodel.synthetic import is_building_id, make_city  # noqa: E402
from semvps.classes import GLASS, STONE  # noqa: E402
from semvps.db import Area, build_database, verify_database  # noqa: E402
from semvps.db.follow import update_database  # noqa: E402

CENTER = (-40.0, -50.0)  # crossing of two ~25-29 m wide streets in make_city("street", 0)


def _arrays(path: Path) -> dict:
    import zarr

    g = zarr.open_group(store=str(path), mode="r")
    return {k: np.asarray(g[k][:]) for k in ("labels/0", "labels/1", "labels/2", "labels/3", "checksums") if k in g}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--radius-m", type=float, default=12.0)
    ap.add_argument("--spacing-m", type=float, default=1.0)
    ap.add_argument("--pano-res-deg", type=float, default=0.25)
    ap.add_argument("--share", type=float, default=0.05, help="share of the facade area within --change-radius-m relabelled")
    ap.add_argument("--change-radius-m", type=float, default=80.0)
    ap.add_argument("--clusters", type=int, default=4, help="the changed faces: those nearest this many seed faces (0: at random)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    old = make_city("street", 0).model
    c = old.triangles_m().mean(1)
    t = old.triangles_m()
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    wall = (np.abs(n[:, 2]) < 0.1 * np.linalg.norm(n, axis=1)) & is_building_id(old.face_object)
    near = wall & (np.hypot(c[:, 0] - CENTER[0], c[:, 1] - CENTER[1]) < a.change_radius_m) & np.isin(old.face_class, [STONE, GLASS])
    area = old.face_areas_m2()
    rng = np.random.default_rng(a.seed)
    cand = np.flatnonzero(near)
    if a.clusters > 0:  # re-clads come in blocks: the faces nearest a few seed faces
        seeds = c[rng.choice(cand, a.clusters, replace=False)]
        order = cand[np.argsort(np.min(np.linalg.norm(c[cand][:, None] - seeds[None], axis=2), axis=1), kind="stable")]
    else:
        order = rng.permutation(cand)
    pick = order[: int(np.searchsorted(np.cumsum(area[order]), a.share * area[near].sum())) + 1]
    cls = old.face_class.copy()
    cls[pick] = np.where(cls[pick] == STONE, GLASS, STONE)
    new = Scene(old.vertices_m, old.faces, cls, old.origin_m, old.crs, old.class_set, old.face_object, name=old.name + "-updated")
    area_obj = Area.disc(CENTER, a.radius_m)
    kw = dict(spacing_m=a.spacing_m, pano_res_deg=a.pano_res_deg, levels_deg=(1.0, 2.0, 4.0))
    tmp = Path(tempfile.mkdtemp(prefix="semvps-bench-dbupdate-"))
    try:
        t0 = time.perf_counter()
        rep0 = build_database(old, area_obj, out=tmp / "old.zarr", **kw)
        t_build_old = time.perf_counter() - t0
        shutil.copytree(tmp / "old.zarr", tmp / "upd.zarr")
        t0 = time.perf_counter()
        up = update_database(tmp / "upd.zarr", new, old_scene=old)
        t_update = time.perf_counter() - t0
        t0 = time.perf_counter()
        build_database(new, area_obj, out=tmp / "scratch.zarr", **kw)
        t_rebuild = time.perf_counter() - t0
        x, y = _arrays(tmp / "upd.zarr"), _arrays(tmp / "scratch.zarr")
        same = all(np.array_equal(x[k], y[k]) for k in x) and x.keys() == y.keys()
        differ = int((_arrays(tmp / "old.zarr")["labels/0"] != y["labels/0"]).reshape(rep0.n_positions, -1).any(1).sum())
        ok = verify_database(tmp / "upd.zarr").ok
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res = {"params": vars(a), "positions": rep0.n_positions, "faces_changed": int(len(pick)),
           "area_changed_m2": float(area[pick].sum()), "facade_area_near_m2": float(area[near].sum()),
           "positions_affected": up.n_affected, "positions_affected_share": up.n_affected / rep0.n_positions,
           "positions_whose_panorama_differs": differ, "rays_cast": up.rays_cast,
           "rays_cast_share_of_a_full_render": up.rays_cast / (rep0.n_positions * (180 / a.pano_res_deg) * (360 / a.pano_res_deg)),
           "positions_patched": up.n_patched, "positions_rendered_whole": up.n_rendered_whole, "pixels_cast": up.pixels_cast,
           "pixels_cast_share": up.pixels_cast_share,
           "seconds": {"build_old": t_build_old, "update": t_update, "update_search": up.seconds_search,
                       "update_render": up.seconds_render, "rebuild": t_rebuild},
           "update_over_rebuild": t_update / t_rebuild, "bit_identical_to_rebuild": bool(same), "verify_ok": bool(ok)}
    p = write_json("db_update", res)
    print(f"{rep0.n_positions} positions; {len(pick)} faces ({area[pick].sum():.0f} m², {a.share:.0%} of the facades near) "
          f"changed; {up.n_affected} positions affected ({up.n_affected / rep0.n_positions:.0%}; {differ} differ), "
          f"{up.n_patched} patched, {up.n_rendered_whole} rendered whole; pixels cast {up.pixels_cast_share:.1%} of a render "
          f"(search {res['rays_cast_share_of_a_full_render']:.1%}); update {t_update:.1f} s (search {up.seconds_search:.1f} s, "
          f"patch {up.seconds_render:.1f} s) vs rebuild {t_rebuild:.1f} s: update_over_rebuild {t_update / t_rebuild:.2f}x; "
          f"bit-identical {same}, verify {ok} -> {p}")


if __name__ == "__main__":
    main()
