"""Building, describing and verifying a tiled panorama DB (the layout is in :mod:`.catalog`).

:func:`build_tiled` renders one ordinary panorama DB per tile with
:func:`~semvps.db.build.build_database` (each tile's area is the build area within the
tile's nodes: :meth:`Area.clipped <semvps.db.area.Area.clipped>`), then writes the catalog,
last. Killed at any point and run again with the same arguments it skips the complete
tiles, resumes the one it was in and writes the catalog; with other arguments it stops
naming the differences unless ``overwrite``. A tile whose nodes are all inside buildings or
off the model holds no DB; the catalog lists it under ``empty_tiles``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from ..citymodel.scene import Scene
from ..geo import GeoFrame
from ..render import RayCaster
from . import layout as L
from . import store as S
from .area import Area
from .build import _check_spacing_height, _fingerprint_diff, _scene_and_caster, build_database, plan_grid
from .catalog import (
    CATALOG_FORMAT,
    CATALOG_KEY,
    CATALOG_VERSION,
    TILES_PREFIX,
    Catalog,
    TileEntry,
    TileGrid,
    child,
    read_catalog,
    tile_id,
    tile_path,
    write_catalog,
)
from .layout import DatabaseError

#: ``tile_progress(done_tiles, total_tiles, tile_id)`` after each tile
TileProgress = Callable[[int, int, str], None]


@dataclass
class TiledBuildReport:
    path: str
    status: str
    tile_m: float
    n_tiles: int  # tiles holding positions
    n_empty_tiles: int
    n_tiles_rendered: int  # tiles that rendered something this run
    n_positions: int
    n_grid_nodes: int
    excluded: dict
    n_rendered: int  # positions rendered this run
    n_already_done: int
    seconds: float
    bytes_on_disk: int
    bytes_per_position: float
    scheduler: str
    resumed: bool
    noop: bool
    tiles: list = field(default_factory=list)  # per tile: id, n_positions, n_rendered, noop
    warnings: list = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def _tiles_of_area(area: Area, grid: TileGrid) -> list[tuple[int, int, int]]:
    """(ix, iy, grid nodes in the area) of every tile with a grid node in ``area``, (iy, ix) order."""
    s, k = grid.spacing_m, grid.nodes_per_tile
    b = area.bounds()
    i0, i1 = int(np.ceil(b[0] / s - 1e-9)), int(np.floor(b[2] / s + 1e-9))
    j0, j1 = int(np.ceil(b[1] / s - 1e-9)), int(np.floor(b[3] / s + 1e-9))
    if i1 < i0 or j1 < j0:
        return []
    out = []
    for iy in range(j0 // k, j1 // k + 1):
        jj = np.arange(max(j0, iy * k), min(j1, iy * k + k - 1) + 1, dtype=np.int64)
        for ix in range(i0 // k, i1 // k + 1):
            ii = np.arange(max(i0, ix * k), min(i1, ix * k + k - 1) + 1, dtype=np.int64)
            gj, gi = np.meshgrid(jj, ii, indexing="ij")
            n = int(area.contains(np.column_stack([gi.ravel(), gj.ravel()]).astype(np.float64) * s).sum())
            if n:
                out.append((ix, iy, n))
    return out


def _prepare_root(root: S.Location, overwrite: bool) -> Catalog | None:
    """The existing catalog (None if none); refuses a folder that is not a tiled DB; with
    ``overwrite`` discards what is there (the catalog first)."""
    if root.is_local and root.local_path.exists() and not root.local_path.is_dir():
        raise DatabaseError(f"--out {root} exists and is not a folder (a tiled DB is a folder of tiles and {CATALOG_KEY})")
    single = S.read_root_attrs(root) is not None
    cat = None if single else read_catalog(root)
    if S.exists(root) and not S.is_empty(root):
        tiles_there = S.exists(child(root, TILES_PREFIX))
        if not overwrite:
            if single:
                raise DatabaseError(f"{root} is a single (untiled) panorama DB: choose another --out for a tiled build, "
                                    "or --overwrite to replace it")
            if cat is None and not tiles_there:
                raise DatabaseError(f"{root} exists and is not a tiled panorama DB (no {CATALOG_KEY}, no {TILES_PREFIX}/): "
                                    "refusing to write into it; choose another --out")
        elif single or cat is not None or tiles_there:
            if not root.is_local and cat is not None:  # never a catalog naming tiles half deleted
                S.filesystem(root).rm_file(root.key_path(CATALOG_KEY))
            S.discard(root)
            cat = None
        else:
            raise DatabaseError(f"{root} exists and is not a semvps panorama DB: refusing to write into it "
                                "(even with overwrite); choose another --out")
    S.make_writable(root)
    return cat


def _tile_entry(loc: S.Location, ix: int, iy: int, grid: TileGrid) -> tuple[TileEntry, dict]:
    from .reader import PanoramaDB

    db = PanoramaDB.open(loc)
    pos = db.positions_local
    meta = db.meta
    e = TileEntry(tile_id(ix, iy), ix, iy, tile_path(ix, iy), grid.extent(ix, iy), db.n_positions, meta["scene"]["sha256"],
                  meta.get("status") == L.STATUS_COMPLETE, meta.get("build_id"), int(meta.get("bytes_on_disk") or 0),
                  tuple(float(v) for v in pos[:, :2].mean(axis=0)) if len(pos) else None)
    return e, meta


def build_tiled(
    scene_or_caster: Scene | RayCaster,
    area,
    *,
    out,
    tile_m: float,
    spacing_m: float = 1.0,
    height_m: float = 1.5,
    pano_res_deg: float = 0.25,
    levels_deg=(1.0, 2.0, 4.0),
    depth: bool = False,
    overwrite: bool = False,
    scheduler: str | None = None,
    n_workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
    tile_progress: TileProgress | None = None,
    model_files=None,
    wall_clearance_m: float = 0.5,
    backface_test: bool = True,
    chunk_positions: int = 1,
    labels_zstd_level: int = L.LABELS_ZSTD_LEVEL,
) -> TiledBuildReport:
    """Render ``area`` as tiles of ``tile_m`` (a whole multiple of ``spacing_m``) under ``out``:
    one panorama DB per tile (``out/tiles/x{ix}_y{iy}.zarr``), then ``out/catalog.json``.

    The other arguments are :func:`~semvps.db.build.build_database`'s (``progress`` reports
    the positions of the tile being rendered; ``tile_progress`` the tiles). With
    ``scheduler="local"`` one Dask LocalCluster renders every tile."""
    from .. import __version__

    t0 = time.perf_counter()
    scene, caster, own = _scene_and_caster(scene_or_caster)
    cluster = None
    try:
        s, h, c = _check_spacing_height(spacing_m, height_m, wall_clearance_m)
        grid = TileGrid.make(tile_m, s)
        frame = GeoFrame(scene.crs, tuple(float(v) for v in scene.origin_m)) if scene.crs else None
        area = Area.coerce(area, frame)
        if out is None:
            raise DatabaseError("out: give the tiled DB's folder (e.g. city-tiles)")
        root = S.location(out)
        models = L.model_file_records(model_files)  # hashed once, for every tile
        sha = L.scene_sha256(scene)
        fp = {"tile_m": grid.tile_m, "scene_sha256": sha, "area": area.to_json(), "spacing_m": s, "height_m": h,
              "wall_clearance_m": c, "backface_test": bool(backface_test), "pano_res_deg": float(pano_res_deg),
              "levels_deg": sorted(float(v) for v in (levels_deg or ())), "depth": bool(depth),
              "chunk_positions": int(chunk_positions), "labels_zstd_level": int(labels_zstd_level),
              "class_set": L.class_set_json(scene.class_set), "crs": scene.crs,
              "origin_m": [float(v) for v in scene.origin_m]}
        old = _prepare_root(root, overwrite)
        if old is not None:
            diffs = _fingerprint_diff(old.doc.get("fingerprint", {}), fp)
            if diffs:
                raise DatabaseError(f"the tiled DB at {root} was built with different settings or model: " + "; ".join(diffs)
                                    + ". Pass overwrite=True (--overwrite) to rebuild it, or choose another --out")
        todo = _tiles_of_area(area, grid)
        if not todo:
            raise DatabaseError(f"the area ({area.describe()}) contains no grid node at spacing {s} m")
        where = f"threads ({n_workers})"
        if scheduler is not None and isinstance(scheduler, str) and scheduler.strip() == "local":
            try:
                import logging

                from dask.distributed import LocalCluster
            except ImportError as e:
                raise DatabaseError("a Dask build needs dask.distributed: pip install 'dask[distributed]'") from e
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.WARNING)
            scheduler = cluster.scheduler_address
            where = f"dask LocalCluster ({n_workers} workers)"
        elif scheduler is not None:
            where = f"dask {scheduler}"
        kw = dict(spacing_m=s, height_m=h, pano_res_deg=pano_res_deg, levels_deg=levels_deg, depth=depth, scheduler=scheduler,
                  n_workers=n_workers, progress=progress, model_files=models, wall_clearance_m=c,
                  backface_test=backface_test, chunk_positions=chunk_positions, labels_zstd_level=labels_zstd_level)
        entries: list[TileEntry] = []
        empty: list[dict] = []
        per_tile: list[dict] = []
        first_meta = None
        n_nodes, excluded = 0, {}
        n_rendered = n_already = n_tiles_rendered = 0
        resumed, all_noop = False, True
        warnings: list[str] = []
        if tile_progress:
            tile_progress(0, len(todo), "")
        for k, (ix, iy, n_in) in enumerate(todo):
            tid = tile_id(ix, iy)
            loc = child(root, tile_path(ix, iy))
            tile_area = Area.clipped(area, *grid.node_box(ix, iy))
            if S.read_root_attrs(loc) is None:
                try:  # a tile with no free position holds no DB (planning is cheap beside rendering)
                    plan_grid(caster, tile_area, s, h, c, backface_test)
                except DatabaseError as e:
                    empty.append({"id": tid, "ix": ix, "iy": iy, "extent_m": list(grid.extent(ix, iy)), "n_grid_nodes": n_in,
                                  "reason": str(e)})
                    n_nodes += n_in
                    if tile_progress:
                        tile_progress(k + 1, len(todo), tid)
                    continue
            try:
                rep = build_database(caster, tile_area, out=loc, **kw)
            except DatabaseError as e:
                raise DatabaseError(f"tile {tid} ({loc}): {e}") from None
            e, meta = _tile_entry(loc, ix, iy, grid)
            entries.append(e)
            first_meta = first_meta or meta
            per_tile.append({"id": tid, "n_positions": rep.n_positions, "n_rendered": rep.n_rendered, "noop": rep.noop})
            n_nodes += rep.n_grid_nodes
            for r, v in rep.excluded.items():
                excluded[r] = excluded.get(r, 0) + int(v)
            n_rendered += rep.n_rendered
            n_already += rep.n_already_done
            n_tiles_rendered += int(rep.n_rendered > 0)
            resumed |= rep.resumed
            all_noop &= rep.noop
            warnings += [f"tile {tid}: {w}" for w in rep.warnings]
            if tile_progress:
                tile_progress(k + 1, len(todo), tid)
        if not entries:
            raise DatabaseError(f"no tile of the area ({area.describe()}) has a free camera position: "
                                + (empty[0]["reason"] if empty else "no grid node"))
        g = {"origin_m": [float(v) for v in scene.origin_m], "crs": scene.crs, "class_set": L.class_set_json(scene.class_set),
             "spacing_m": s, "height_m": h, "wall_clearance_m": c, "backface_test": bool(backface_test), "area": area.to_json(),
             "alignment": "nodes at (i, j) * spacing_m in the local frame", "levels": first_meta["levels"],
             "panorama": first_meta["panorama"], "depth": first_meta["depth"], "chunk_positions": int(chunk_positions)}
        doc = {"format": CATALOG_FORMAT, "format_version": CATALOG_VERSION, "status": L.STATUS_COMPLETE,
               "created_utc": L.utc_now(), "semvps_version": __version__, "tile_m": grid.tile_m,
               "tile_grid": {"nodes_per_tile": grid.nodes_per_tile, "origin_xy_m": [0.0, 0.0],
                             "rule": "tile (ix, iy) holds the grid nodes (i, j) with i // nodes_per_tile = ix and "
                                     "j // nodes_per_tile = iy; its extent_m is [ix, ix + 1) x [iy, iy + 1) times tile_m "
                                     "(local frame)"},
               "grid": g, "fingerprint": fp, "scene": {"name": scene.name, "sha256": sha, "n_faces": int(scene.n_faces)},
               "model_files": models, "n_grid_nodes": n_nodes, "excluded": excluded, "empty_tiles": empty}
        cat = Catalog(doc, tuple(entries))
        noop = bool(all_noop and old is not None and _same_tiles(old, cat))
        if not noop:
            write_catalog(root, cat)  # last: every tile is complete before the catalog names it
        nbytes = sum(e.bytes_on_disk for e in entries)
        n_pos = cat.n_positions
        return TiledBuildReport(str(root), L.STATUS_COMPLETE, grid.tile_m, len(entries), len(empty), n_tiles_rendered, n_pos,
                                n_nodes, excluded, n_rendered, n_already, time.perf_counter() - t0, nbytes,
                                nbytes / max(1, n_pos), where, resumed or (old is None and n_already > 0), noop, per_tile,
                                warnings)
    finally:
        if cluster is not None:
            cluster.close()
        if own:
            caster.close()


def _same_tiles(a: Catalog, b: Catalog) -> bool:
    return [t.to_json() for t in a.tiles] == [t.to_json() for t in b.tiles] and a.doc.get("empty_tiles") == b.doc.get("empty_tiles")


# -- info and verify ------------------------------------------------------------------------------


def tiled_info(root) -> dict:
    """What a tiled DB holds: the catalog's grid and, per tile, id, extent, positions, completion."""
    loc = S.location(root)
    cat = read_catalog(loc)
    if cat is None:
        raise DatabaseError(f"{loc} has no {CATALOG_KEY}: not a tiled panorama DB")
    g = cat.grid
    return {"path": str(loc), "kind": "tiled", "status": cat.doc.get("status"), "tile_m": cat.doc["tile_m"],
            "n_tiles": len(cat.tiles), "n_empty_tiles": len(cat.doc.get("empty_tiles") or []),
            "n_positions": cat.n_positions, "n_grid_nodes": cat.doc.get("n_grid_nodes"), "excluded": cat.doc.get("excluded"),
            "grid": {k: g[k] for k in ("spacing_m", "height_m", "wall_clearance_m", "backface_test", "area") if k in g},
            "class_set": g["class_set"]["name"], "class_names": g["class_set"]["names"], "crs": g.get("crs"),
            "origin_m": g["origin_m"], "levels": g["levels"], "depth": bool((g.get("depth") or {}).get("stored")),
            "bytes_on_disk": sum(t.bytes_on_disk for t in cat.tiles), "scene": cat.doc.get("scene"),
            "model_files": cat.doc.get("model_files"), "created_utc": cat.doc.get("created_utc"),
            "semvps_version": cat.doc.get("semvps_version"),
            "tiles": [t.to_json() for t in cat.tiles], "empty_tiles": cat.doc.get("empty_tiles") or []}


def verify_tiled(root, model_files=None, *, n_threads: int = 2):
    """Verify every tile (:func:`~semvps.db.verify.verify_database`) and that each is the DB
    the catalog lists; the problems name their tile."""
    from .verify import VerifyReport, verify_database

    t0 = time.perf_counter()
    loc = S.location(root)
    cat = read_catalog(loc)
    if cat is None:
        raise DatabaseError(f"{loc} has no {CATALOG_KEY}: not a tiled panorama DB")
    rep = VerifyReport(str(loc), False)
    for t in cat.tiles:
        tl = child(loc, t.path)
        try:
            r = verify_database(tl, model_files=model_files, n_threads=n_threads)
        except DatabaseError as e:
            rep.problems.append(f"tile {t.id}: {e}")
            continue
        rep.problems += [f"tile {t.id}: {p}" for p in r.problems]
        rep.warnings += [f"tile {t.id}: {w}" for w in r.warnings if f"tile {t.id}: {w}" not in rep.warnings]
        rep.n_positions += r.n_positions
        rep.n_units += r.n_units
        rep.n_units_complete += r.n_units_complete
        rep.n_positions_checked += r.n_positions_checked
        meta = S.read_root_attrs(tl) or {}
        if r.n_positions != t.n_positions or (t.build_id and meta.get("build_id") != t.build_id):
            rep.problems.append(f"tile {t.id}: the DB at {tl} is not the one the catalog lists ({r.n_positions} positions, "
                                f"build {meta.get('build_id')}; catalog {t.n_positions}, build {t.build_id})")
        if not t.complete:
            rep.problems.append(f"tile {t.id}: the catalog marks it incomplete")
    rep.ok = not rep.problems
    rep.seconds = time.perf_counter() - t0
    return rep

