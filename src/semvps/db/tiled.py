"""The reader of a tiled panorama DB (:mod:`.catalog`): :class:`TiledPanoramaDB` and :func:`open_db`.

:class:`TiledPanoramaDB` reads a catalog and stands in for a :class:`~semvps.db.PanoramaDB`
(the engine, the service, batch, coverage and ``check_db_matches_scene`` use it as one):
it opens a tile (its metadata only) the first time a query touches it and keeps at most
``max_open_tiles`` open (LRU); which tiles a query touches comes from the catalog, so a
tile outside every query is never opened. :func:`open_db` opens either kind.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..classes import ClassSet
from . import layout as L
from . import store as S
from .catalog import CATALOG_FORMAT, CATALOG_KEY, Catalog, child, is_catalog, read_catalog, tile_id
from .layout import DatabaseError
from .reader import DEFAULT_CACHE_BYTES, MATCH_TOL_M, PanoramaDB, StoredLevels

#: tiles a reader keeps open at once, by default
DEFAULT_MAX_OPEN_TILES = 8
#: decoded chunks kept in memory by a tiled reader in all (split evenly over the open tiles)
DEFAULT_TILED_CACHE_BYTES = 4 * DEFAULT_CACHE_BYTES
#: a query opens a tile when one of its grid nodes lies within the radius plus this
_ROUTE_TOL_M = 1e-6


# -- the reader -------------------------------------------------------------------------------


class _TiledColumn:
    """A per-position array of a tiled DB (``positions_local``, ``grid_ij``, ...) indexed by
    global position index: ``col[idx]`` reads the owning tiles only. ``np.asarray(col)``
    reads every tile (the whole city's column): avoid it on a city."""

    def __init__(self, db: "TiledPanoramaDB", key: str, width: int, dtype):
        self._db, self._key, self.dtype = db, key, np.dtype(dtype)
        self.shape = (db.n_positions, width)
        self.ndim = 2

    def __len__(self) -> int:
        return self.shape[0]

    def _rows(self, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), self.shape[1]), self.dtype)
        for t, sel, local in self._db._by_tile(idx):
            out[sel] = getattr(self._db._tile(t), self._key)[local]
        return out

    def __getitem__(self, key):
        rest = ()
        if isinstance(key, tuple):
            key, rest = key[0], key[1:]
        if isinstance(key, (int, np.integer)):
            i = int(key) + (self.shape[0] if int(key) < 0 else 0)
            rows = self._rows(np.asarray([i], np.int64))[0]
            return rows[rest] if rest else rows
        if isinstance(key, slice):
            idx = np.arange(self.shape[0], dtype=np.int64)[key]
        else:
            idx = np.asarray(key)
            if idx.dtype == bool:
                idx = np.flatnonzero(idx)
            idx = idx.astype(np.int64).reshape(-1)
        rows = self._rows(idx)
        return rows[(slice(None),) + rest] if rest else rows

    def __array__(self, dtype=None, copy=None):
        a = self._rows(np.arange(self.shape[0], dtype=np.int64))
        return a if dtype is None else a.astype(dtype)

    def __repr__(self) -> str:
        return f"<{self._key} of {self._db!r}: {self.shape[0]} x {self.shape[1]}, read per tile>"


class TiledPanoramaDB(StoredLevels):
    """A read-only tiled panorama DB (a catalog and its tiles), a drop-in for :class:`PanoramaDB`.

    Global position indices run over the tiles in catalog order ((iy, ix)); ``within``
    returns them in the grid's raster order (north slowest, east fastest: the order of the
    same DB built untiled), so a search's candidates come out in the same order as from the
    untiled DB. A query opens the tiles it touches (a metadata read each) and at most
    ``max_open_tiles`` stay open (least recently used closed first); ``cache_bytes`` of
    decoded chunks are kept in all (``cache_bytes // max_open_tiles`` per open tile).
    ``tiles_opened`` lists every tile opening, in order. Thread-safe.
    """

    def __init__(self, root, catalog: Catalog, *, max_open_tiles: int = DEFAULT_MAX_OPEN_TILES,
                 cache_bytes: int = DEFAULT_TILED_CACHE_BYTES, cache_dir: str | Path | None = None,
                 cache_dir_bytes: int = S.DEFAULT_CACHE_DIR_BYTES):
        if not (isinstance(max_open_tiles, (int, np.integer)) and max_open_tiles >= 1):
            raise DatabaseError(f"max_open_tiles must be an integer >= 1, got {max_open_tiles!r}")
        self.location = S.location(root)
        self.path = self.location.local_path if self.location.is_local else self.location.url
        self.catalog = catalog
        self.tiles = tuple(t for t in catalog.tiles if t.n_positions > 0)
        self.tile_grid = catalog.tile_grid
        g = catalog.grid
        self.max_open_tiles = int(max_open_tiles)
        self.cache_bytes = int(cache_bytes)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.cache_dir_bytes = int(cache_dir_bytes)
        self.class_set: ClassSet = L.class_set_from_json(g["class_set"])
        self.crs: str | None = g.get("crs")
        self.origin_m = np.asarray(g["origin_m"], dtype=float)
        self.spacing_m = float(g["spacing_m"])
        self.height_m = float(g["height_m"])
        self.levels: list[dict] = list(g["levels"])
        self.has_depth = bool((g.get("depth") or {}).get("stored"))
        self.chunk_positions = int(g.get("chunk_positions", 1))
        counts = np.array([t.n_positions for t in self.tiles], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.n_positions = int(self.offsets[-1])
        ranges = [self.tile_grid.node_range(t.ix, t.iy) for t in self.tiles]
        self._node_ranges = np.asarray(ranges, np.int64).reshape(-1, 4)
        self._index = {(t.ix, t.iy): n for n, t in enumerate(self.tiles)}
        self.meta = self._meta()
        self._lock = threading.RLock()
        self._open: OrderedDict[int, PanoramaDB] = OrderedDict()
        self.tiles_opened: list[str] = []
        self._closed_store = S.StoreStats()
        self._closed_mem = {"hits": 0, "misses": 0}

    def _meta(self) -> dict:
        """What callers read of a PanoramaDB's metadata (the grid, its area, the model), for the whole city."""
        c = self.catalog
        g = c.grid
        shas = {t.model_sha256 for t in self.tiles}
        return {"format": CATALOG_FORMAT, "format_version": c.doc.get("format_version"), "status": c.doc.get("status"),
                "tile_m": c.doc["tile_m"], "n_tiles": len(self.tiles), "n_positions": self.n_positions,
                "grid": {k: g[k] for k in ("spacing_m", "height_m", "wall_clearance_m", "backface_test", "area") if k in g},
                "class_set": g["class_set"], "crs": g.get("crs"), "origin_m": g["origin_m"], "levels": g["levels"],
                "panorama": g.get("panorama"), "depth": g.get("depth"),
                "scene": dict(c.doc.get("scene") or {}, sha256=shas.pop() if len(shas) == 1 else None),
                "model_files": c.doc.get("model_files"), "created_utc": c.doc.get("created_utc"),
                "semvps_version": c.doc.get("semvps_version")}

    # -- opening ------------------------------------------------------------------------------
    @classmethod
    def open(cls, root, *, require_complete: bool = True, max_open_tiles: int = DEFAULT_MAX_OPEN_TILES,
             cache_bytes: int = DEFAULT_TILED_CACHE_BYTES, cache_dir: str | Path | None = None,
             cache_dir_bytes: int = S.DEFAULT_CACHE_DIR_BYTES) -> "TiledPanoramaDB":
        """Open a catalog root (a path or URL): reads ``catalog.json`` only."""
        loc = S.location(root)
        cat = read_catalog(loc)
        if cat is None:
            raise DatabaseError(f"{loc} has no {CATALOG_KEY}: not a tiled panorama DB (or its build has not finished: "
                                "run the build again)")
        if require_complete and not cat.complete:
            left = [t.id for t in cat.tiles if not t.complete]
            raise DatabaseError(f"tiled panorama DB {loc} is not complete ({len(left)} tiles unfinished, first "
                                f"{left[:3]}): run the build again to finish it")
        return cls(loc, cat, max_open_tiles=max_open_tiles, cache_bytes=cache_bytes, cache_dir=cache_dir,
                   cache_dir_bytes=cache_dir_bytes)

    def tile_location(self, t: int) -> S.Location:
        return child(self.location, self.tiles[t].path)

    def _tile(self, t: int) -> PanoramaDB:
        """Tile ``t``'s reader, opened (metadata only) when not open; the least recently used beyond the bound closed."""
        with self._lock:
            db = self._open.get(t)
            if db is not None:
                self._open.move_to_end(t)
                return db
            e = self.tiles[t]
            db = PanoramaDB.open(self.tile_location(t), cache_bytes=max(1, self.cache_bytes // self.max_open_tiles),
                                 cache_dir=self.cache_dir, cache_dir_bytes=self.cache_dir_bytes)
            if db.n_positions != e.n_positions or (e.build_id and db.meta.get("build_id") != e.build_id):
                raise DatabaseError(f"tile {e.id} of {self.location}: the DB at {self.tile_location(t)} is not the one the "
                                    f"catalog lists ({db.n_positions} positions, build {db.meta.get('build_id')}; catalog: "
                                    f"{e.n_positions}, build {e.build_id}): rebuild the catalog (semvps build ... --tile-m)")
            self._open[t] = db
            self.tiles_opened.append(e.id)
            while len(self._open) > self.max_open_tiles:
                _, old = self._open.popitem(last=False)
                self._retire(old)
            return db

    def _retire(self, db: PanoramaDB) -> None:
        st = db.store_stats.to_json()
        self._closed_store.add(**st)
        cs = db.cache_stats()["memory"]
        self._closed_mem["hits"] += cs["hits"]
        self._closed_mem["misses"] += cs["misses"]
        db.close()

    @property
    def open_tiles(self) -> list[str]:
        """The ids of the tiles open now, least recently used first."""
        with self._lock:
            return [self.tiles[t].id for t in self._open]

    def close(self) -> None:
        """Close every open tile (the DB can still be used: tiles open again on demand)."""
        with self._lock:
            while self._open:
                _, db = self._open.popitem(last=False)
                self._retire(db)

    def __repr__(self) -> str:
        return (f"TiledPanoramaDB({str(self.path)!r}, {len(self.tiles)} tiles of {self.tile_grid.tile_m:g} m, "
                f"{self.n_positions} positions at {self.spacing_m:g} m)")

    # -- routing ------------------------------------------------------------------------------
    def _by_tile(self, idx: np.ndarray):
        """(tile, selection into idx, local indices) for each tile global indices ``idx`` fall in."""
        idx = np.asarray(idx, np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n_positions):
            bad = idx[(idx < 0) | (idx >= self.n_positions)]
            raise DatabaseError(f"position index out of range 0..{self.n_positions - 1}: {bad[:5].tolist()}")
        tile = np.searchsorted(self.offsets, idx, side="right") - 1
        for t in np.unique(tile).tolist():
            sel = np.flatnonzero(tile == t)
            yield t, sel, idx[sel] - self.offsets[t]

    def tiles_touching(self, center_xy, radius_m: float) -> list[int]:
        """The tiles (indices into ``tiles``) with a grid node within ``radius_m`` of ``center_xy``."""
        if not len(self.tiles):
            return []
        c = np.asarray(center_xy, dtype=float).reshape(-1)[:2]
        s = self.spacing_m
        r = self._node_ranges
        # the tile's node nearest the centre, axis by axis (the lattice is separable)
        ni = np.clip(np.round(c[0] / s), r[:, 0], r[:, 2])
        nj = np.clip(np.round(c[1] / s), r[:, 1], r[:, 3])
        d2 = (ni.astype(float) * s - c[0]) ** 2 + (nj.astype(float) * s - c[1]) ** 2
        return np.flatnonzero(d2 <= (float(radius_m) + _ROUTE_TOL_M) ** 2).tolist()

    def tile_ids_touching(self, center_xy, radius_m: float) -> list[str]:
        return [self.tiles[t].id for t in self.tiles_touching(center_xy, radius_m)]

    # -- per-position columns -----------------------------------------------------------------
    @property
    def positions_local(self) -> _TiledColumn:
        return _TiledColumn(self, "positions_local", 3, np.float64)

    @property
    def positions_model(self) -> _TiledColumn:
        return _TiledColumn(self, "positions_model", 3, np.float64)

    @property
    def positions_latlon(self) -> _TiledColumn:
        return _TiledColumn(self, "positions_latlon", 3, np.float64)

    @property
    def grid_ij(self) -> _TiledColumn:
        return _TiledColumn(self, "grid_ij", 2, np.int64)

    # -- spatial queries ----------------------------------------------------------------------
    def within(self, center_xy, radius_m: float) -> np.ndarray:
        """Global indices of the positions whose (x, y) lie within ``radius_m`` of ``center_xy``
        (local frame), in the grid's raster order; opens only the tiles the disc touches."""
        c = np.asarray(center_xy, dtype=float).reshape(-1)[:2]
        if not (np.all(np.isfinite(c)) and np.isfinite(radius_m) and radius_m >= 0):
            raise DatabaseError(f"within: centre {center_xy!r} and radius {radius_m!r} must be finite (radius >= 0)")
        idx, ij = [np.zeros(0, np.int64)], [np.zeros((0, 2), np.int64)]
        for t in self.tiles_touching(c, radius_m):
            db = self._tile(t)
            loc = db.within(c, radius_m)
            idx.append(loc + self.offsets[t])
            ij.append(np.asarray(db.grid_ij[loc], np.int64).reshape(-1, 2))
        g, gij = np.concatenate(idx), np.concatenate(ij)
        return g[np.lexsort((gij[:, 0], gij[:, 1]))]

    def index_of(self, positions_m, tol_m: float = MATCH_TOL_M) -> np.ndarray:
        """Global index of each stored position within ``tol_m`` of the given (N, 3) local positions."""
        p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        out = np.zeros(len(p), np.int64)
        if not len(p):
            return out
        tiles = self.tile_grid.tile_of_nodes(np.round(p[:, :2] / self.spacing_m))
        keys, inv = np.unique(tiles, axis=0, return_inverse=True)
        for k, (ix, iy) in enumerate(keys.tolist()):
            sel = np.flatnonzero(inv.reshape(-1) == k)
            t = self._index.get((ix, iy))
            if t is None:
                b = p[sel[0]]
                raise DatabaseError(f"position ({b[0]:.3f}, {b[1]:.3f}, {b[2]:.3f}) (local m) is not in the DB {self.path}: "
                                    f"no tile holds positions there (tile {tile_id(ix, iy)})")
            out[sel] = self._tile(t).index_of(p[sel], tol_m) + self.offsets[t]
        return out

    # -- pixels -------------------------------------------------------------------------------
    def _gather(self, idx, fn, shape, dtype) -> np.ndarray:
        idx = np.asarray(idx, np.int64).reshape(-1)
        out = np.empty((len(idx),) + tuple(shape), dtype)
        for t, sel, local in self._by_tile(idx):
            out[sel] = fn(self._tile(t), local)
        return out

    def read(self, indices, level: int = 0) -> np.ndarray:
        """(n, H, W) uint8 label panoramas of the global positions ``indices`` at ``level``."""
        self._level(level)
        return self._gather(indices, lambda db, i: db.read(i, level), self.level_shape(level), np.uint8)

    def read_depth(self, indices) -> np.ndarray:
        """(n, H0, W0) float32 range (m, inf = sky) at level 0; needs a DB built with depth."""
        if not self.has_depth:
            raise DatabaseError(f"panorama DB {self.path} was built without depth (build with depth=True / --depth)")
        return self._gather(indices, lambda db, i: db.read_depth(i), self.level_shape(0), np.float32)

    # -- caches -------------------------------------------------------------------------------
    @property
    def store_stats(self) -> S.StoreStats:
        """What the tiles read from their stores (open tiles and those closed since), summed."""
        with self._lock:
            total = S.StoreStats()
            total.add(**self._closed_store.to_json())
            for db in self._open.values():
                total.add(**db.store_stats.to_json())
            return total

    def cache_stats(self) -> dict:
        """The tiles' caches and store reads, summed (``/v1/info``'s ``db_cache``), and the tiles open."""
        with self._lock:
            mem = {"bytes": 0, "capacity_bytes": self.cache_bytes, "chunks": 0, **self._closed_mem}
            for db in self._open.values():
                m = db.cache_stats()["memory"]
                for k in ("bytes", "chunks", "hits", "misses"):
                    mem[k] += m[k]
            tiles = {"n_tiles": len(self.tiles), "open": len(self._open), "max_open": self.max_open_tiles,
                     "opened": len(self.tiles_opened)}
        return {"location": str(self.location), "memory": mem, "store": self.store_stats.to_json(), "tiles": tiles,
                "cache_dir": None if self.cache_dir is None else str(self.cache_dir),
                "cache_dir_capacity_bytes": None if self.cache_dir is None else self.cache_dir_bytes}

    def cached_levels(self) -> list[int]:
        """The label levels that have blocks in the open tiles' caches now."""
        with self._lock:
            dbs = list(self._open.values())
        return sorted({lv for db in dbs for lv in db.cached_levels()})

    def _nearest_tiles(self, center_xy) -> list[int]:
        c = np.asarray(center_xy, dtype=float).reshape(-1)[:2]
        s, r = self.spacing_m, self._node_ranges
        ni = np.clip(np.round(c[0] / s), r[:, 0], r[:, 2])
        nj = np.clip(np.round(c[1] / s), r[:, 1], r[:, 3])
        d2 = (ni * s - c[0]) ** 2 + (nj * s - c[1]) ** 2
        return np.argsort(d2, kind="stable").tolist()

    def prefetch(self, center_xy, levels, max_bytes: int | None = None) -> int:
        """Fill the caches of the tiles nearest ``center_xy`` (at most ``max_open_tiles`` of them)
        with the blocks of ``levels`` nearest it, until they hold ``max_bytes`` (default: the
        cache's size) in all. Returns the bytes cached."""
        cap = min(int(self.cache_bytes if max_bytes is None else max_bytes), self.cache_bytes)
        done = 0
        for t in self._nearest_tiles(center_xy)[:self.max_open_tiles]:
            if done >= cap:
                break
            done += self._tile(t).prefetch(center_xy, levels, cap - done)
        return done

    def warm_up_positions(self) -> np.ndarray:
        """The positions of the tile nearest the city's centroid (the service's warm-up reads
        these instead of the whole city's)."""
        if not self.tiles:
            return np.zeros((0, 3))
        w = np.array([t.n_positions for t in self.tiles], float)
        cen = np.array([t.centroid_xy_m if t.centroid_xy_m is not None else
                        (0.5 * (t.extent_m[0] + t.extent_m[2]), 0.5 * (t.extent_m[1] + t.extent_m[3])) for t in self.tiles])
        c = (cen * w[:, None]).sum(axis=0) / w.sum()
        return np.asarray(self._tile(self._nearest_tiles(c)[0]).positions_local)

    # -- compatibility ------------------------------------------------------------------------
    def check_scene(self, scene, strict: bool = False) -> None:
        """Raise naming the mismatch unless ``scene`` has the catalog's class set, CRS and origin
        (and, with ``strict``, the very content every tile was rendered from)."""
        problems = self._frame_problems(scene)
        if strict and not problems:
            sha = L.scene_sha256(scene)
            other = [t.id for t in self.tiles if t.model_sha256 != sha]
            if other:
                problems.append(f"model content: {len(other)} of {len(self.tiles)} tiles (first {other[:3]}) were rendered "
                                f"from another model than scene sha256 {sha[:12]}… (the model changed)")
        if problems:
            raise DatabaseError(f"panorama DB {self.path} does not match scene {scene.name!r}: " + "; ".join(problems))


def open_db(path_or_url, *, require_complete: bool = True, cache_bytes: int | None = None,
            cache_dir: str | Path | None = None, cache_dir_bytes: int = S.DEFAULT_CACHE_DIR_BYTES,
            max_open_tiles: int = DEFAULT_MAX_OPEN_TILES):
    """Open a panorama DB: a :class:`TiledPanoramaDB` for a catalog root (it holds
    ``catalog.json``), else a :class:`PanoramaDB` (``max_open_tiles`` is for catalogs only).
    ``cache_bytes`` defaults to each reader's own default."""
    loc = S.location(path_or_url)
    if is_catalog(loc):
        return TiledPanoramaDB.open(loc, require_complete=require_complete, max_open_tiles=max_open_tiles,
                                    cache_bytes=DEFAULT_TILED_CACHE_BYTES if cache_bytes is None else cache_bytes,
                                    cache_dir=cache_dir, cache_dir_bytes=cache_dir_bytes)
    return PanoramaDB.open(loc, require_complete=require_complete,
                           cache_bytes=DEFAULT_CACHE_BYTES if cache_bytes is None else cache_bytes,
                           cache_dir=cache_dir, cache_dir_bytes=cache_dir_bytes)
