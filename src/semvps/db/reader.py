"""Reading a panorama DB: :class:`PanoramaDB` (a ``PanoramaProvider``) and ``candidates_from_db``."""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..classes import ClassSet
from ..frames import Pose, wrap_deg
from ..geo import GeoFrame
from . import layout as L
from . import store as S
from .layout import DatabaseError

#: Decoded chunks kept in memory by default (bytes).
DEFAULT_CACHE_BYTES = 64 << 20
#: Threads reading separate runs of chunks at once, and the longest run one read takes.
READ_THREADS = 4
RUN_CHUNKS = 8
#: ``panoramas`` matches a requested position to a stored one within this distance.
MATCH_TOL_M = 1e-3


class StoredLevels:
    """What a single DB and a tiled one share: the geo frame and the stored levels
    (``self.levels``, ``self.crs``, ``self.origin_m``, ``self.path``, ``self.class_set``), the
    scene-frame check and the ``PanoramaProvider`` call on top of ``read`` and ``index_of``."""

    @property
    def geo(self) -> GeoFrame | None:
        return GeoFrame(self.crs, tuple(float(v) for v in self.origin_m)) if self.crs else None

    def _level(self, level: int) -> dict:
        if not isinstance(level, (int, np.integer)) or not 0 <= level < len(self.levels):
            raise DatabaseError(f"level {level!r} not in the DB (levels 0..{len(self.levels) - 1}: "
                                + ", ".join(f"{d['level']}={d['res_deg']:g}°" for d in self.levels) + ")")
        return self.levels[int(level)]

    def level_shape(self, level: int = 0) -> tuple[int, int]:
        d = self._level(level)
        return int(d["height_px"]), int(d["width_px"])

    def level_for_height(self, height_px: int) -> int:
        for d in self.levels:
            if int(d["height_px"]) == int(height_px):
                return int(d["level"])
        raise DatabaseError(f"no level of {height_px} px height in the DB {self.path}; stored heights: "
                            + ", ".join(f"{d['height_px']} px ({d['res_deg']:g}°, level {d['level']})" for d in self.levels))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return self.n_positions

    def _frame_problems(self, scene) -> list[str]:
        """How ``scene``'s class set, CRS and origin differ from the DB's (empty: they agree)."""
        problems = []
        if scene.class_set.name != self.class_set.name or tuple(scene.class_set.names) != tuple(self.class_set.names):
            problems.append(f"class set: DB {self.class_set.name!r} {list(self.class_set.names)}, "
                            f"scene {scene.class_set.name!r} {list(scene.class_set.names)}")
        if (scene.crs or None) != (self.crs or None):
            problems.append(f"CRS: DB {self.crs!r}, scene {scene.crs!r}")
        if not np.allclose(np.asarray(scene.origin_m, float), self.origin_m, atol=1e-6, rtol=0):
            problems.append(f"origin: DB {self.origin_m.tolist()}, scene {np.asarray(scene.origin_m).tolist()} (model CRS m)")
        return problems

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        """PanoramaProvider: the stored (N, H, 2H) panoramas of these local positions at height ``height_px``."""
        level = self.level_for_height(height_px)
        p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        if not len(p):
            h, w = self.level_shape(level)
            return np.zeros((0, h, w), np.uint8)
        return self.read(self.index_of(p), level)


class PanoramaDB(StoredLevels):
    """A read-only panorama DB. Open with :meth:`open` (reads the metadata only).

    Positions, grid indices and the KD-trees are loaded on first use; ``read`` fetches
    whole chunks (in parallel through zarr) and keeps the most recent decoded chunks in an
    LRU cache of ``cache_bytes``. Thread-safe.
    """

    def __init__(self, path: str | Path, meta: dict, cache_bytes: int = DEFAULT_CACHE_BYTES, *,
                 cache_dir: str | Path | None = None, cache_dir_bytes: int = S.DEFAULT_CACHE_DIR_BYTES):
        self.location = S.location(path)
        #: a Path for a local DB, the URL (str) for one on an object store
        self.path = self.location.local_path if self.location.is_local else self.location.url
        self.meta = meta
        self.cache_bytes = int(cache_bytes)
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.cache_dir_bytes = int(cache_dir_bytes)
        self.store_stats = S.StoreStats()
        self._zstore = None
        self._mem_hits = 0
        self._mem_misses = 0
        self._lock = threading.RLock()
        self._arrays: dict = {}
        self._lazy: dict = {}
        self._cache: OrderedDict = OrderedDict()
        self._cache_used = 0
        self._pool = None
        self.class_set: ClassSet = L.class_set_from_json(meta["class_set"])
        self.crs: str | None = meta.get("crs")
        self.origin_m = np.asarray(meta["origin_m"], dtype=float)
        self.spacing_m = float(meta["grid"]["spacing_m"])
        self.height_m = float(meta["grid"]["height_m"])
        self.n_positions = int(meta["n_positions"])
        self.chunk_positions = int(meta["chunk_positions"])
        self.levels: list[dict] = list(meta["levels"])
        self.has_depth = bool(meta["depth"]["stored"])

    # -- opening --------------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, *, require_complete: bool = True, cache_bytes: int = DEFAULT_CACHE_BYTES,
             cache_dir: str | Path | None = None, cache_dir_bytes: int = S.DEFAULT_CACHE_DIR_BYTES) -> "PanoramaDB":
        """Open a DB at a path or URL (``s3://``, ``gs://``, ``az://``, ``file://``; :mod:`.store`):
        reads its metadata only. ``cache_bytes`` bounds the decoded chunks kept in memory;
        ``cache_dir`` adds a disk copy (at most ``cache_dir_bytes``) of the objects read."""
        p = S.location(path)
        if p.is_local and not p.local_path.exists():
            raise DatabaseError(f"panorama DB {p} not found")
        meta = S.read_root_attrs(p)
        if meta is None:
            if not p.is_local and not S.exists(p):
                raise DatabaseError(f"panorama DB {p} not found")
            raise DatabaseError(f"{p} is not a semvps panorama DB (no {L.FORMAT} metadata in {p}/zarr.json)")
        if int(meta.get("format_version", 0)) > L.FORMAT_VERSION:
            raise DatabaseError(f"{p}: DB format version {meta.get('format_version')} is newer than this semvps reads ({L.FORMAT_VERSION})")
        if require_complete and meta.get("status") != L.STATUS_COMPLETE:
            raise DatabaseError(f"panorama DB {p} is not complete (status {meta.get('status')!r}): run the build again to finish it")
        if meta.get("status") == L.STATUS_INITIALIZING:
            raise DatabaseError(f"panorama DB {p} was never initialised (killed while starting): run the build again")
        return cls(p, meta, cache_bytes, cache_dir=cache_dir, cache_dir_bytes=cache_dir_bytes)

    def _executor(self):
        with self._lock:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(max_workers=READ_THREADS, thread_name_prefix="semvps-db-read")
            return self._pool

    def close(self) -> None:
        """Drop the cache, the open arrays and the read threads (the DB can still be used: they come back lazily)."""
        with self._lock:
            self._cache.clear()
            self._cache_used = 0
            self._arrays.clear()
            if self._pool is not None:
                self._pool.shutdown(wait=False)
                self._pool = None

    def __repr__(self) -> str:
        lv = ", ".join(f"{d['res_deg']:g}°" for d in self.levels)
        return f"PanoramaDB({str(self.path)!r}, {self.n_positions} positions at {self.spacing_m:g} m, levels {lv})"

    def array(self, key: str):
        with self._lock:
            a = self._arrays.get(key)
            if a is None:
                import zarr

                if self._zstore is None:
                    self._zstore = S.open_store(self.location, read_only=True, stats=self.store_stats, cache_dir=self.cache_dir,
                                                cache_dir_bytes=self.cache_dir_bytes, build_id=self.meta.get("build_id"))
                try:  # zarr_format=3: the array's zarr.json in one GET (unset, zarr probes the v2 keys first)
                    a = zarr.open_array(store=self._zstore, path=key, mode="r", zarr_format=3)
                except (FileNotFoundError, KeyError) as e:
                    raise DatabaseError(f"panorama DB {self.path}: array {key!r} is missing ({e})") from None
                self._arrays[key] = a
            return a

    def _load(self, key: str) -> np.ndarray:
        with self._lock:
            v = self._lazy.get(key)
            if v is None:
                v = np.asarray(self.array(key)[:])
                v.setflags(write=False)
                self._lazy[key] = v
            return v

    # -- metadata views -------------------------------------------------------------------------
    @property
    def positions_local(self) -> np.ndarray:
        return self._load("positions_local")

    @property
    def positions_model(self) -> np.ndarray:
        return self._load("positions_model")

    @property
    def positions_latlon(self) -> np.ndarray:
        return self._load("positions_latlon")

    @property
    def grid_ij(self) -> np.ndarray:
        return self._load("grid_ij")

    # -- spatial queries ------------------------------------------------------------------------
    def _tree(self, dim: int):
        key = f"tree{dim}"
        with self._lock:
            t = self._lazy.get(key)
            if t is None:
                from scipy.spatial import cKDTree

                t = cKDTree(self.positions_local[:, :dim])
                self._lazy[key] = t
            return t

    def within(self, center_xy, radius_m: float) -> np.ndarray:
        """Indices (ascending) of the positions whose (x, y) lie within ``radius_m`` of ``center_xy`` (local frame)."""
        c = np.asarray(center_xy, dtype=float).reshape(-1)[:2]
        if not (np.all(np.isfinite(c)) and np.isfinite(radius_m) and radius_m >= 0):
            raise DatabaseError(f"within: centre {center_xy!r} and radius {radius_m!r} must be finite (radius >= 0)")
        idx = self._tree(2).query_ball_point(c, float(radius_m) + 1e-9)
        return np.asarray(sorted(idx), dtype=np.int64)

    def index_of(self, positions_m, tol_m: float = MATCH_TOL_M) -> np.ndarray:
        """Index of each stored position within ``tol_m`` of the given (N, 3) local positions; error naming a missing one."""
        p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        if not len(p):
            return np.zeros(0, np.int64)
        d, idx = self._tree(3).query(p, k=1)
        bad = np.flatnonzero(~(d <= tol_m))
        if len(bad):
            b = bad[0]
            near = self.positions_local[idx[b]] if np.isfinite(d[b]) else None
            raise DatabaseError(f"position ({p[b, 0]:.3f}, {p[b, 1]:.3f}, {p[b, 2]:.3f}) (local m) is not in the DB {self.path}"
                                + (f"; the nearest stored position is ({near[0]:.3f}, {near[1]:.3f}, {near[2]:.3f}), {d[b]:.3f} m away"
                                   if near is not None else "")
                                + (f" ({len(bad)} of {len(p)} requested positions are missing)" if len(bad) > 1 else ""))
        return idx.astype(np.int64)

    # -- pixels ---------------------------------------------------------------------------------
    def _cache_put(self, key, block: np.ndarray) -> None:
        if block.nbytes > self.cache_bytes:
            return
        self._cache[key] = block
        self._cache_used += block.nbytes
        while self._cache_used > self.cache_bytes and self._cache:
            _, old = self._cache.popitem(last=False)
            self._cache_used -= old.nbytes

    def _read_key(self, key: str, cache_tag, indices) -> np.ndarray:
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        a = self.array(key)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.n_positions):
            raise DatabaseError(f"position index out of range 0..{self.n_positions - 1}: "
                                f"{idx[(idx < 0) | (idx >= self.n_positions)][:5].tolist()}")
        c = self.chunk_positions
        chunks = np.unique(idx // c)
        blocks: dict[int, np.ndarray] = {}
        with self._lock:
            for ch in chunks.tolist():
                b = self._cache.get((cache_tag, ch))
                if b is not None:
                    self._cache.move_to_end((cache_tag, ch))
                    blocks[ch] = b
        need = [ch for ch in chunks.tolist() if ch not in blocks]
        with self._lock:
            self._mem_hits += len(blocks)
            self._mem_misses += len(need)
        if need:
            # contiguous runs of chunks: one zarr read each (zarr fetches a run's chunks concurrently);
            # several runs in a small thread pool (zarr's per-call overhead dominates small reads)
            cut = np.flatnonzero(np.diff(need) != 1) + 1
            runs = [r[k:k + RUN_CHUNKS].tolist() for r in np.split(np.asarray(need), cut) for k in range(0, len(r), RUN_CHUNKS)]

            def fetch(run):
                return run, np.asarray(a[run[0] * c:min(self.n_positions, (run[-1] + 1) * c)])

            results = [fetch(runs[0])] if len(runs) == 1 else list(self._executor().map(fetch, runs))
            with self._lock:
                for run, data in results:
                    for k, ch in enumerate(run):
                        blk = data[k * c:(k + 1) * c].copy() if len(run) > 1 else data
                        blk.setflags(write=False)
                        blocks[ch] = blk
                        self._cache_put((cache_tag, ch), blk)
        out = np.empty((len(idx),) + tuple(a.shape[1:]), dtype=a.dtype)
        for k, i in enumerate(idx.tolist()):
            out[k] = blocks[i // c][i - (i // c) * c]
        return out

    def cache_stats(self) -> dict:
        """What the reader's caches hold and what it read from its store (``/v1/info``'s ``db_cache``)."""
        with self._lock:
            mem = {"bytes": int(self._cache_used), "capacity_bytes": self.cache_bytes, "chunks": len(self._cache),
                   "hits": self._mem_hits, "misses": self._mem_misses}
        return {"location": str(self.location), "memory": mem, "store": self.store_stats.to_json(),
                "cache_dir": None if self.cache_dir is None else str(self.cache_dir),
                "cache_dir_capacity_bytes": None if self.cache_dir is None else self.cache_dir_bytes}

    def cached_levels(self) -> list[int]:
        """The label levels that have blocks in the cache now (what the searches so far read)."""
        with self._lock:
            return sorted({int(k[0][1]) for k in self._cache if k[0][0] == "labels"})

    def prefetch(self, center_xy, levels, max_bytes: int | None = None) -> int:
        """Fill the cache with the blocks of ``levels`` nearest ``center_xy`` (local frame) until
        it holds ``max_bytes`` (default: the cache's size): the service's start-up warm-up, so
        the first requests hit the cache and the cache's memory is taken at start, not during
        traffic.  Returns the bytes cached."""
        levels = [int(lv) for lv in levels]
        for lv in levels:
            self._level(lv)
        cap = min(int(self.cache_bytes if max_bytes is None else max_bytes), self.cache_bytes)
        if not levels or cap <= 0 or not self.n_positions:
            return self._cache_used
        c = np.asarray(center_xy, dtype=float).reshape(-1)[:2]
        order = np.argsort(np.hypot(*(self.positions_local[:, :2] - c).T), kind="stable")
        chunks = list(dict.fromkeys((order // self.chunk_positions).tolist()))  # nearest first, each once
        per_chunk = sum(self.chunk_positions * int(np.prod(self.level_shape(lv))) for lv in levels)  # uint8 bytes
        k = 0
        while k < len(chunks):
            with self._lock:
                room = (cap - self._cache_used) // max(per_chunk, 1)
            if room < 1:  # never overfill: the LRU would evict the nearest blocks first
                break
            idx = np.asarray(chunks[k:k + min(int(room), 64)], dtype=np.int64) * self.chunk_positions
            idx = idx[idx < self.n_positions]
            for lv in levels:
                self.read(idx, lv)
            k += min(int(room), 64)
        return self._cache_used

    def read(self, indices, level: int = 0) -> np.ndarray:
        """(n, H, W) uint8 label panoramas of the positions ``indices`` at ``level``."""
        self._level(level)
        return self._read_key(f"labels/{int(level)}", ("labels", int(level)), indices)

    def read_depth(self, indices) -> np.ndarray:
        """(n, H0, W0) float32 range (m, inf = sky) at level 0; needs a DB built with depth."""
        if not self.has_depth:
            raise DatabaseError(f"panorama DB {self.path} was built without depth (build with depth=True / --depth)")
        return self._read_key("depth/0", ("depth", 0), indices).astype(np.float32)

    # -- compatibility --------------------------------------------------------------------------
    def check_scene(self, scene, strict: bool = False) -> None:
        """Raise naming the mismatch unless ``scene`` has this DB's class set, CRS and origin
        (and, with ``strict``, the very content the DB was rendered from)."""
        problems = self._frame_problems(scene)
        if strict and not problems:
            sha = L.scene_sha256(scene)
            if sha != self.meta["scene"]["sha256"]:
                problems.append(f"model content: DB rendered from sha256 {self.meta['scene']['sha256'][:12]}…, "
                                f"scene is {sha[:12]}… (the model changed)")
        if problems:
            raise DatabaseError(f"panorama DB {self.path} does not match scene {scene.name!r}: " + "; ".join(problems))


def check_db_matches_scene(db: PanoramaDB, scene, strict: bool = False) -> None:
    db.check_scene(scene, strict)


def candidates_from_db(db: PanoramaDB, prior_pose: Pose, preset):
    """Candidates (search/candidates.CandidateSet) from the DB's positions around a prior.

    Positions: the DB's within ``preset.radius_m`` of the prior (x, y); when the preset's
    spacing is k times the DB's, every k-th grid node (counted from the prior's nearest
    node). ``grid_ij`` is relative to the prior's nearest grid node, in preset-spacing
    units. Camera heights are the DB's (ground + ``db.height_m``), whatever the preset's
    ``altitude`` (a DB stores one height per position); with ``altitude="ground"`` the
    preset's height above ground must equal the DB's. ``n_dropped`` counts the grid nodes of
    the disc that have no DB position (buildings, walls, outside the DB's area).
    """
    from ..search.candidates import CandidateSet

    ratio = float(preset.spacing_m) / db.spacing_m
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6:
        raise DatabaseError(f"preset {preset.name!r}: spacing {preset.spacing_m} m "
                            f"is not a whole multiple of the DB's grid spacing {db.spacing_m} m")
    if preset.altitude == "ground" and abs(float(preset.height_above_ground_m) - db.height_m) > 1e-6:
        raise DatabaseError(f"preset {preset.name!r} puts the camera {preset.height_above_ground_m} m above ground but the DB "
                            f"{db.path} was rendered at {db.height_m} m: rebuild the DB or change the preset's height_above_ground_m")
    p = np.asarray(prior_pose.position_m, dtype=float)
    node = np.round(p[:2] / db.spacing_m).astype(np.int64)
    idx = db.within(p[:2], preset.radius_m)
    rel = db.grid_ij[idx] - node[None]
    on = np.all(rel % k == 0, axis=1)
    idx, rel = idx[on], rel[on] // k
    # grid nodes of the aligned disc, for n_dropped
    s = preset.spacing_m
    n = int(np.ceil(preset.radius_m / s)) + 1
    gi, gj = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    nx = (node[0] * db.spacing_m + gi * s) - p[0]
    ny = (node[1] * db.spacing_m + gj * s) - p[1]
    n_nodes = int(((nx**2 + ny**2) <= preset.radius_m**2 + 1e-9).sum())
    dy, dp, dr = preset.offsets()
    return CandidateSet(
        positions_m=np.array(db.positions_local[idx], dtype=float),
        grid_ij=rel.astype(np.int64),
        yaw_deg=wrap_deg(prior_pose.yaw_deg + dy),
        pitch_deg=np.clip(prior_pose.pitch_deg + dp, -90, 90),
        roll_deg=prior_pose.roll_deg + dr,
        spacing_m=float(s),
        n_dropped=max(0, n_nodes - len(idx)),
    )
