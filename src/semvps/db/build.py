"""The offline stage: plan a grid of camera positions over an area and render it into a Zarr store.

* :func:`plan_grid`: grid nodes at multiples of ``spacing_m`` in the scene's local frame
  (so different builds over one scene align), kept where the camera can stand: there is
  model geometry below (camera at the lowest surface below + ``height_m``,
  :func:`~semvps.search.candidates.ground_below`), the point is in free space (no roof or
  overhang above, no wall within ``wall_clearance_m``:
  :func:`~semvps.search.candidates.free_space`) and, with ``backface_test``, it is not
  enclosed by a building (most horizontal rays hitting the back of outward-facing walls:
  catches buildings without a roof, or with holes in it).
* :func:`build_database`: renders every kept position's label panorama (and optionally
  range) and writes it with its coarse levels; parallel over both cores (threads: Embree
  releases the GIL) or over a Dask cluster, resumable after a kill at any point, no-op
  when the DB is already complete. The layout is in :mod:`.layout`.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from ..citymodel.scene import Scene
from ..geo import GeoFrame, model_to_lonlat
from ..render import RayCaster
from ..search.candidates import free_space, ground_below
from . import layout as L
from . import store as S
from .area import Area
from .layout import DatabaseError

Progress = Callable[[int, int], None]

REASON_KEPT, REASON_NO_GROUND, REASON_NOT_FREE, REASON_ENCLOSED = 0, 1, 2, 3
_REASON_NAMES = {REASON_NO_GROUND: "no_ground", REASON_NOT_FREE: "not_free_space", REASON_ENCLOSED: "enclosed"}


# -- grid ---------------------------------------------------------------------------------------


@dataclass
class GridPlan:
    """Grid nodes of an area and which of them become DB positions.

    ``nodes_ij`` (M, 2) every grid node inside the area (raster order), ``reason`` (M,)
    0 = kept, 1 = no geometry below, 2 = not free space (roof / overhang above, wall
    within the clearance), 3 = enclosed (back faces all around); ``positions_local`` (N, 3)
    and ``grid_ij`` (N, 2) the kept ones.
    """

    area: Area
    spacing_m: float
    height_m: float
    wall_clearance_m: float
    backface_test: bool
    nodes_ij: np.ndarray
    reason: np.ndarray
    positions_local: np.ndarray
    grid_ij: np.ndarray

    @property
    def keep(self) -> np.ndarray:
        return self.reason == REASON_KEPT

    @property
    def excluded(self) -> dict[str, int]:
        return {name: int((self.reason == r).sum()) for r, name in _REASON_NAMES.items()}


def _face_normals(scene: Scene) -> np.ndarray:
    t = scene.triangles_m()
    return np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]).astype(np.float32)


def enclosed_by_backfaces(caster: RayCaster, points_m: np.ndarray, normals: np.ndarray | None = None,
                          n_dirs: int = 16, min_fraction: float = 0.5) -> np.ndarray:
    """True where at least ``min_fraction`` of ``n_dirs`` horizontal rays hit the back of a face
    (a point inside a building whose faces point outwards, roofed or not)."""
    pts = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if not len(pts):
        return np.zeros(0, bool)
    nrm = _face_normals(caster.scene) if normals is None else normals
    a = np.linspace(0, 2 * np.pi, n_dirs, endpoint=False)
    dirs = np.column_stack([np.sin(a), np.cos(a), np.zeros_like(a)])
    o = np.repeat(pts, n_dirs, axis=0)
    d = np.tile(dirs, (len(pts), 1))
    h = caster.cast(o, d)
    hit = h.prim >= 0
    back = np.zeros(len(o), bool)
    back[hit] = np.einsum("ij,ij->i", nrm[h.prim[hit]], d[hit].astype(np.float32)) > 0
    return back.reshape(len(pts), n_dirs).mean(axis=1) >= min_fraction


def _check_spacing_height(spacing_m, height_m, wall_clearance_m) -> tuple[float, float, float]:
    try:
        s, h, c = float(spacing_m), float(height_m), float(wall_clearance_m)
    except (TypeError, ValueError):
        raise DatabaseError(f"spacing_m, height_m and wall_clearance_m must be numbers, "
                            f"got {spacing_m!r}, {height_m!r}, {wall_clearance_m!r}") from None
    if not (np.isfinite(s) and s > 0):
        raise DatabaseError(f"spacing_m must be > 0, got {spacing_m}")
    if not np.isfinite(h):
        raise DatabaseError(f"height_m must be finite, got {height_m}")
    if not (np.isfinite(c) and c >= 0):
        raise DatabaseError(f"wall_clearance_m must be >= 0, got {wall_clearance_m}")
    return s, h, c


def plan_grid(caster: RayCaster, area: Area, spacing_m: float = 1.0, height_m: float = 1.5,
              wall_clearance_m: float = 0.5, backface_test: bool = True, block_nodes: int = 1 << 18) -> GridPlan:
    """Grid nodes (i, j) * spacing_m inside ``area`` (local frame) and the camera positions among them."""
    s, h, c = _check_spacing_height(spacing_m, height_m, wall_clearance_m)
    area = Area.coerce(area)
    scene = caster.scene
    b = area.bounds()
    sb = scene.bounds_m()
    if b[2] < sb[0, 0] or b[0] > sb[1, 0] or b[3] < sb[0, 1] or b[1] > sb[1, 1]:
        raise DatabaseError(f"the area ({area.describe()}) lies outside the model, whose extent is local "
                            f"x [{sb[0, 0]:.1f}, {sb[1, 0]:.1f}], y [{sb[0, 1]:.1f}, {sb[1, 1]:.1f}] m")
    i0, i1 = int(np.ceil(b[0] / s - 1e-9)), int(np.floor(b[2] / s + 1e-9))
    j0, j1 = int(np.ceil(b[1] / s - 1e-9)), int(np.floor(b[3] / s + 1e-9))
    ni, nj = max(0, i1 - i0 + 1), max(0, j1 - j0 + 1)
    if ni * nj > 2_000_000_000:
        raise DatabaseError(f"the area spans {ni} x {nj} grid nodes at {s} m: too many; split it or use a larger spacing_m")
    normals = _face_normals(scene) if backface_test else None
    rows_per_block = max(1, block_nodes // max(1, ni))
    all_ij, all_reason, all_z = [], [], []
    ii = np.arange(i0, i1 + 1, dtype=np.int64)
    for jb in range(j0, j1 + 1, rows_per_block):
        jj = np.arange(jb, min(j1, jb + rows_per_block - 1) + 1, dtype=np.int64)
        gj, gi = np.meshgrid(jj, ii, indexing="ij")  # raster: j slowest
        ij = np.column_stack([gi.ravel(), gj.ravel()])
        xy = ij.astype(np.float64) * s
        inside = area.contains(xy)
        ij, xy = ij[inside], xy[inside]
        if not len(ij):
            continue
        reason = np.full(len(ij), REASON_NO_GROUND, np.uint8)
        zg, has = ground_below(caster, xy)
        z = zg + h
        if has.any():
            pts = np.column_stack([xy[has], z[has]])
            free = free_space(caster, pts, c)
            r = np.where(free, REASON_KEPT, REASON_NOT_FREE).astype(np.uint8)
            if backface_test and free.any():
                enc = enclosed_by_backfaces(caster, pts[free], normals)
                rf = r[free]
                rf[enc] = REASON_ENCLOSED
                r[free] = rf
            reason[has] = r
        all_ij.append(ij)
        all_reason.append(reason)
        all_z.append(z)
    if not all_ij:
        raise DatabaseError(f"the area ({area.describe()}) contains no grid node at spacing {s} m")
    nodes = np.concatenate(all_ij)
    reason = np.concatenate(all_reason)
    z = np.concatenate(all_z)
    if (reason == REASON_NO_GROUND).all():
        raise DatabaseError(f"no grid node of the area ({area.describe()}) has model geometry below it: "
                            f"the area lies outside the model (extent local x [{sb[0, 0]:.1f}, {sb[1, 0]:.1f}], "
                            f"y [{sb[0, 1]:.1f}, {sb[1, 1]:.1f}] m)")
    keep = reason == REASON_KEPT
    if not keep.any():
        raise DatabaseError(f"all {len(nodes)} grid nodes of the area ({area.describe()}) are inside buildings, under "
                            f"roofs or within {c} m of a wall: no positions to render")
    gij = nodes[keep]
    pos = np.column_stack([gij.astype(np.float64) * s, z[keep]])
    return GridPlan(area, s, h, c, bool(backface_test), nodes, reason, pos, gij)


# -- build ----------------------------------------------------------------------------------------


@dataclass
class DBBuildReport:
    path: str
    status: str
    n_positions: int
    n_grid_nodes: int
    excluded: dict
    n_rendered: int  # this run
    n_already_done: int  # complete before this run (resume) or all of them (no-op)
    seconds: float
    positions_per_s: float  # rendered this run / seconds spent rendering
    bytes_on_disk: int
    bytes_per_position: float
    levels: list
    scheduler: str
    resumed: bool
    noop: bool
    warnings: list = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class _Spec:
    """What a worker needs to render and write a unit (picklable)."""

    n_positions: int
    chunk: int
    levels: tuple  # ((key, factor), ...) level 0 first
    height_px: int
    width_px: int
    depth: bool
    columns: tuple  # checksum columns

    @property
    def n_units(self) -> int:
        return -(-self.n_positions // self.chunk)

    @staticmethod
    def from_meta(meta: dict) -> "_Spec":
        lv = tuple((f"labels/{d['level']}", int(d["factor"])) for d in meta["levels"])
        return _Spec(int(meta["n_positions"]), int(meta["chunk_positions"]), lv, int(meta["panorama"]["height_px"]),
                     int(meta["panorama"]["width_px"]), bool(meta["depth"]["stored"]), tuple(meta["checksums"]["columns"]))


def _open_arrays(where, spec: _Spec, mode: str = "r+") -> dict:
    import zarr

    store = S.open_store(S.location(where), read_only=False)
    keys = [k for k, _ in spec.levels] + (["depth/0"] if spec.depth else []) + ["checksums"]
    return {k: zarr.open_array(store=store, path=k, mode=mode) for k in keys}


def _positions(where) -> np.ndarray:
    import zarr

    store = S.open_store(S.location(where), read_only=False)
    return np.asarray(zarr.open_array(store=store, path="positions_local", mode="r")[:])


def _render_unit(caster: RayCaster, arrs: dict, spec: _Spec, positions: np.ndarray, u: int) -> int:
    s, e = u * spec.chunk, min(spec.n_positions, (u + 1) * spec.chunk)
    n = e - s
    labs = np.empty((n, spec.height_px, spec.width_px), np.uint8)
    dep = np.empty((n, spec.height_px, spec.width_px), np.float16) if spec.depth else None
    for k in range(n):
        r = caster.panorama(positions[s + k], spec.height_px, spec.width_px, with_range=spec.depth)
        labs[k] = r.labels
        if dep is not None:
            dep[k] = r.range_m.astype(np.float16)
    write_unit(arrs, spec, s, e, labs, dep)
    return n


def write_unit(arrs: dict, spec: _Spec, s: int, e: int, labs: np.ndarray, dep: np.ndarray | None) -> None:
    """Positions ``s:e`` of a unit: its level-0 labels ``labs`` and every coarse level made from them,
    its depth, and last the checksums (the completion marker: written only after every data chunk)."""
    crcs = {}
    for (key, _), a in zip(spec.levels, L.downsample_pyramid(labs, [f for _, f in spec.levels])):
        arrs[key][s:e] = a
        crcs[key] = L.crc32_rows(a)
    if dep is not None:
        arrs["depth/0"][s:e] = dep
        crcs["depth/0"] = L.crc32_rows(dep)
    arrs["checksums"][s:e] = np.column_stack([crcs[c] for c in spec.columns])


def read_checksums(checksums_array, spec: _Spec) -> tuple[np.ndarray, list[int]]:
    """The checksum table, and the units whose checksum chunk cannot be read (left at the fill value)."""
    try:
        return np.asarray(checksums_array[:]), []
    except Exception:  # a damaged chunk: read unit by unit
        cs = np.full((spec.n_positions, len(spec.columns)), L.CHECKSUM_FILL, np.int64)
        bad = []
        for u in range(spec.n_units):
            s, e = u * spec.chunk, min(spec.n_positions, (u + 1) * spec.chunk)
            try:
                cs[s:e] = np.asarray(checksums_array[s:e])
            except Exception:
                bad.append(u)
        return cs, bad


def incomplete_units(checksums_array, spec: _Spec) -> np.ndarray:
    """Units whose checksum rows are not all written (an unreadable checksum chunk counts as not written)."""
    cs, _ = read_checksums(checksums_array, spec)
    done_rows = (cs != L.CHECKSUM_FILL).all(axis=1)
    pad = spec.n_units * spec.chunk - spec.n_positions
    done_rows = np.concatenate([done_rows, np.ones(pad, bool)]).reshape(spec.n_units, spec.chunk)
    return np.flatnonzero(~done_rows.all(axis=1))


def _unit_size(spec: _Spec, u: int) -> int:
    return min(spec.n_positions, (u + 1) * spec.chunk) - u * spec.chunk


def _run_local(caster, arrs, spec, positions, todo, n_workers, on_done) -> None:
    it = iter(todo.tolist())
    window = max(1, 2 * n_workers)
    with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="semvps-db") as ex:
        inflight = set()
        for _ in range(window):
            u = next(it, None)
            if u is None:
                break
            inflight.add(ex.submit(_render_unit, caster, arrs, spec, positions, u))
        try:
            while inflight:
                fin, inflight = wait(inflight, return_when=FIRST_COMPLETED)
                for f in fin:
                    on_done(f.result())
                    u = next(it, None)
                    if u is not None:
                        inflight.add(ex.submit(_render_unit, caster, arrs, spec, positions, u))
        except BaseException:
            for f in inflight:
                f.cancel()
            raise


# Dask workers keep one RayCaster per scene and the opened store per build.
_WORKER_LOCK = threading.Lock()
_WORKER_CASTERS: dict = {}
_WORKER_STORES: dict = {}


def _dask_render_units(path: str, build_id: str, scene: Scene, scene_sha: str, units: list[int]) -> int:
    with _WORKER_LOCK:
        st = _WORKER_STORES.get((path, build_id))
        if st is None:
            meta = S.read_root_attrs(S.location(path))
            if meta is None or meta.get("build_id") != build_id:
                raise DatabaseError(f"the DB at {path} is not the one being built (build id changed); is the path shared by all workers?")
            spec = _Spec.from_meta(meta)
            st = (spec, _open_arrays(path, spec), _positions(path))
            _WORKER_STORES.clear()
            _WORKER_STORES[(path, build_id)] = st
        caster = _WORKER_CASTERS.get(scene_sha)
        if caster is None:
            for c in _WORKER_CASTERS.values():
                c.close()
            _WORKER_CASTERS.clear()
            caster = _WORKER_CASTERS[scene_sha] = RayCaster(scene)
    spec, arrs, pos = st
    return sum(_render_unit(caster, arrs, spec, pos, u) for u in units)


def _run_dask(scene, scene_sha, path, build_id, spec, todo, scheduler, n_workers, on_done) -> str:
    from ..cluster import dask_client

    with dask_client(scheduler, n_workers, what="a Dask build", error=DatabaseError) as (client, where):
        from dask.distributed import as_completed

        n_w = max(1, len(client.scheduler_info().get("workers", {})) or n_workers)
        batch = int(max(1, min(32, len(todo) // (8 * n_w))))
        scene_f = client.scatter(scene, broadcast=True)
        units = todo.tolist()
        futs = [client.submit(_dask_render_units, path, build_id, scene_f, scene_sha, units[k:k + batch], pure=False)
                for k in range(0, len(units), batch)]
        try:
            for f in as_completed(futs):
                on_done(f.result())
        except BaseException:
            client.cancel(futs)
            raise
    return where


def _scene_and_caster(scene_or_caster) -> tuple[Scene, RayCaster, bool]:
    if isinstance(scene_or_caster, RayCaster):
        return scene_or_caster.scene, scene_or_caster, False
    if isinstance(scene_or_caster, Scene):
        return scene_or_caster, RayCaster(scene_or_caster), True
    raise DatabaseError(f"build_database needs a Scene or a RayCaster, got {type(scene_or_caster).__name__}")


def _prepare_out(out: S.Location, overwrite: bool) -> dict | None:
    """Existing metadata (None for a new DB); the folder (prefix) is writable afterwards."""
    if out.is_local and out.local_path.exists() and not out.local_path.is_dir():
        raise DatabaseError(f"--out {out} exists and is not a folder (a DB is a .zarr folder)")
    meta = None
    if S.exists(out):
        meta = S.read_root_attrs(out)
        if meta is None and not S.is_empty(out):
            raise DatabaseError(f"{out} exists and is not a semvps panorama DB: "
                                "refusing to write into it (even with overwrite); choose another --out")
        if meta is not None and overwrite:
            S.discard(out)
            meta = None
    S.make_writable(out)
    return meta


def _fingerprint_diff(old: dict, new: dict) -> list[str]:
    old = json.loads(json.dumps(old))
    new = json.loads(json.dumps(new))
    diffs = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if a != b:
            if k == "scene_sha256":
                diffs.append(f"model: scene content sha256 {str(a)[:12]}… in the DB, {str(b)[:12]}… now (a different model)")
            elif k == "area":
                diffs.append(f"area: {Area.from_json(a).describe() if a else a} in the DB, {Area.from_json(b).describe() if b else b} now")
            else:
                diffs.append(f"{k}: {a} in the DB, {b} now")
    return diffs


def _init_store(out: S.Location, plan: GridPlan, fp: dict, meta: dict, spec: _Spec, levels: list, labels_level: int) -> None:
    import zarr

    g = zarr.open_group(store=S.open_store(out, read_only=False), mode="w")
    g.attrs.put({L.ATTRS_KEY: {"format": L.FORMAT, "format_version": L.FORMAT_VERSION, "status": L.STATUS_INITIALIZING,
                               "build_id": meta["build_id"], "fingerprint": fp}})
    n, c = spec.n_positions, spec.chunk
    cfg = {"write_empty_chunks": True}
    lab = g.create_group("labels")
    for d in levels:
        lab.create_array(str(d["level"]), shape=(n, d["height_px"], d["width_px"]), chunks=(c, d["height_px"], d["width_px"]),
                         dtype="uint8", fill_value=255, compressors=L.labels_codecs(labels_level), config=cfg,
                         dimension_names=("position", "row", "col"),
                         attributes={"res_deg": d["res_deg"], "factor": d["factor"], "rule": d["rule"]})
    if spec.depth:
        dg = g.create_group("depth")
        dg.create_array("0", shape=(n, spec.height_px, spec.width_px), chunks=(c, spec.height_px, spec.width_px),
                        dtype="float16", fill_value=float("nan"), compressors=L.depth_codecs(), config=cfg,
                        dimension_names=("position", "row", "col"), attributes={"units": "m", "sky": "inf"})
    rows = min(n, 1 << 16)
    pos = plan.positions_local
    model = pos + np.asarray(meta["origin_m"])
    if meta["crs"]:
        lon, lat = model_to_lonlat(model[:, 0], model[:, 1], meta["crs"])
        latlon = np.column_stack([lat, lon, model[:, 2]])
    else:
        latlon = np.full((n, 3), np.nan)
    for name, data, cols in (("positions_local", pos, ("x_east_m", "y_north_m", "z_up_m")),
                             ("positions_model", model, ("easting_m", "northing_m", "height_m")),
                             ("positions_latlon", latlon, ("lat_deg", "lon_deg", "h_m")),
                             ("grid_ij", plan.grid_ij.astype(np.int64), ("i_east", "j_north"))):
        a = g.create_array(name, shape=data.shape, chunks=(rows, data.shape[1]), dtype=data.dtype,
                           attributes={"columns": list(cols)}, dimension_names=("position", "column"))
        a[:] = data
    g.create_array("checksums", shape=(n, len(spec.columns)), chunks=(c, len(spec.columns)), dtype="int64",
                   fill_value=L.CHECKSUM_FILL, config=cfg, dimension_names=("position", "array"),
                   attributes={"columns": list(spec.columns), "algorithm": L.CHECKSUM_ALGORITHM})
    g.attrs.put({L.ATTRS_KEY: meta})


def build_database(
    scene_or_caster: Scene | RayCaster,
    area,
    *,
    out,
    spacing_m: float = 1.0,
    height_m: float = 1.5,
    pano_res_deg: float = 0.25,
    levels_deg=(1.0, 2.0, 4.0),
    depth: bool = False,
    overwrite: bool = False,
    scheduler: str | None = None,
    n_workers: int = 2,
    progress: Progress | None = None,
    model_files=None,
    wall_clearance_m: float = 0.5,
    backface_test: bool = True,
    chunk_positions: int = 1,
    labels_zstd_level: int = L.LABELS_ZSTD_LEVEL,
) -> DBBuildReport:
    """Render the label panoramas of every free grid position over ``area`` into a Zarr store at ``out``.

    area:       :class:`Area` (local frame), a GeoJSON file/dict (WGS84 polygons) or (K, 2) local vertices.
    levels_deg: coarser levels, block-mode downsampled from level 0; the default 1°, 2°, 4°
                are the heights (180, 90, 45 px) that ``fast_search``'s default schedule asks for.
    scheduler:  None: a thread pool of ``n_workers`` here; "local": a Dask LocalCluster of
                ``n_workers`` single-thread processes; else a Dask scheduler address
                ("tcp://host:8786"; workers must see ``out`` at the same path).
    progress:   ``progress(done_positions, total_positions)`` after each finished chunk.
    model_files: the files the scene was loaded from; their SHA-256 go into the metadata
                (``verify_database`` checks them later); or their records (``layout.model_file_records``).

    Killed at any point and run again with the same arguments, it finishes only what is
    missing; on a complete DB it does nothing; with different arguments or model it stops
    with an error naming the differences unless ``overwrite`` (start over).
    """
    from .. import __version__

    t_start = time.perf_counter()
    scene, caster, own = _scene_and_caster(scene_or_caster)
    try:
        s, h, c = _check_spacing_height(spacing_m, height_m, wall_clearance_m)
        if not (isinstance(n_workers, (int, np.integer)) and n_workers >= 1):
            raise DatabaseError(f"n_workers must be an integer >= 1, got {n_workers!r}")
        if not (isinstance(chunk_positions, (int, np.integer)) and 1 <= chunk_positions <= 64):
            raise DatabaseError(f"chunk_positions must be an integer in 1..64, got {chunk_positions!r}")
        if not (isinstance(labels_zstd_level, (int, np.integer)) and 1 <= labels_zstd_level <= 22):
            raise DatabaseError(f"labels_zstd_level must be in 1..22, got {labels_zstd_level!r}")
        if scheduler is not None and not (isinstance(scheduler, str) and scheduler.strip()):
            raise DatabaseError(f"scheduler must be None, 'local' or a Dask scheduler address, got {scheduler!r}")
        levels = L.pyramid(pano_res_deg, levels_deg)
        frame = GeoFrame(scene.crs, tuple(float(v) for v in scene.origin_m)) if scene.crs else None
        area = Area.coerce(area, frame)
        if out is None:
            raise DatabaseError("out: give the DB folder (e.g. city.zarr)")
        out = S.location(out)
        # records already made (a tiled build hashes the model files once for all its tiles), or the files
        models = (list(model_files) if model_files and all(isinstance(m, dict) for m in model_files)
                  else L.model_file_records(model_files))
        sha = L.scene_sha256(scene)
        fp = {
            "scene_sha256": sha, "class_set": L.class_set_json(scene.class_set), "crs": scene.crs,
            "origin_m": [float(v) for v in scene.origin_m], "area": area.to_json(), "spacing_m": s, "height_m": h,
            "wall_clearance_m": c, "backface_test": bool(backface_test), "pano_res_deg": float(pano_res_deg),
            "levels_deg": [d["res_deg"] for d in levels[1:]], "depth": bool(depth), "chunk_positions": int(chunk_positions),
            "compression": L.compression_json(int(labels_zstd_level)),
        }
        meta = _prepare_out(out, overwrite)
        warnings: list[str] = []
        resumed = False
        if meta is not None:
            diffs = _fingerprint_diff(meta.get("fingerprint", {}), fp)
            old_models = {m["name"]: m["sha256"] for m in meta.get("model_files") or []}
            for m in models:
                if m["name"] in old_models and old_models[m["name"]] != m["sha256"]:
                    diffs.append(f"model file {m['name']}: sha256 {old_models[m['name']][:12]}… in the DB, {m['sha256'][:12]}… now")
            if diffs:
                raise DatabaseError(f"the DB at {out} was built with different settings or model: " + "; ".join(diffs)
                                    + ". Pass overwrite=True (--overwrite) to rebuild it, or choose another --out")
            if meta.get("status") == L.STATUS_COMPLETE:
                nbytes = S.total_bytes(out)
                n = int(meta["n_positions"])
                if progress:
                    progress(n, n)
                return DBBuildReport(str(out), L.STATUS_COMPLETE, n, int(meta["grid"]["n_grid_nodes"]), meta["grid"]["excluded"],
                                     0, n, time.perf_counter() - t_start, 0.0, nbytes, nbytes / max(1, n), meta["levels"],
                                     "none (already complete)", False, True, [])
            if meta.get("status") != L.STATUS_BUILDING:  # killed while initializing (or discarding): nothing to keep
                S.discard(out)
                S.make_writable(out)
                meta = None
            else:
                resumed = True
                if out.is_local:  # object stores have no partial objects: a PUT is whole or absent
                    L.remove_partials(out.local_path)
        if meta is None:
            plan = plan_grid(caster, area, s, h, c, backface_test)
            n = len(plan.positions_local)
            ex = plan.excluded
            free = n + ex["enclosed"]
            if backface_test and free and ex["enclosed"] > 0.5 * free:
                warnings.append(f"{ex['enclosed']} of {free} free grid nodes look enclosed by back faces: are the model's "
                                "faces oriented inwards? (backface_test=False keeps them)")
            cols = [f"labels/{d['level']}" for d in levels] + (["depth/0"] if depth else [])
            meta = {
                "format": L.FORMAT, "format_version": L.FORMAT_VERSION, "status": L.STATUS_BUILDING,
                "build_id": uuid.uuid4().hex, "created_utc": L.utc_now(), "semvps_version": __version__,
                "fingerprint": fp, "class_set": L.class_set_json(scene.class_set), "crs": scene.crs,
                "origin_m": [float(v) for v in scene.origin_m],
                "grid": {"spacing_m": s, "height_m": h, "height_reference": "lowest surface below the node + height_m",
                         "wall_clearance_m": c, "backface_test": bool(backface_test), "area": area.to_json(),
                         "alignment": "nodes at (i, j) * spacing_m in the local frame", "order": "j (north) slowest, i (east) fastest",
                         "n_grid_nodes": int(len(plan.nodes_ij)), "excluded": ex},
                "panorama": {"projection": "equirectangular", "res_deg": float(pano_res_deg), "height_px": levels[0]["height_px"],
                             "width_px": levels[0]["width_px"],
                             "convention": "row i centre at elevation 90-(i+0.5)*180/H deg, column j at azimuth -180+(j+0.5)*360/W deg "
                                           "clockwise from grid north (semvps.projection)"},
                "levels": levels,
                "downsampling": "block mode over f x f blocks of level 0; ties to the lowest class id; void (255) does not vote",
                "depth": {"stored": bool(depth), "key": "depth/0" if depth else None, "dtype": "float16", "units": "m", "sky": "inf"},
                "n_positions": n, "chunk_positions": int(chunk_positions), "n_units": -(-n // int(chunk_positions)),
                "checksums": {"algorithm": L.CHECKSUM_ALGORITHM, "columns": cols, "fill": L.CHECKSUM_FILL,
                              "of": "each position's raw C-order bytes per array; -1 = its chunk is not complete"},
                "scene": {"name": scene.name, "sha256": sha, "n_faces": int(scene.n_faces)},
                "model_files": models, "compression": fp["compression"],
                "arrays": ["positions_local", "positions_model", "positions_latlon", "grid_ij", "checksums"] + cols,
            }
            spec = _Spec.from_meta(meta)
            _init_store(out, plan, fp, meta, spec, levels, int(labels_zstd_level))
        else:
            spec = _Spec.from_meta(meta)
        import zarr

        positions = _positions(out)
        arrs = _open_arrays(out, spec)
        todo = incomplete_units(arrs["checksums"], spec)
        n_total = spec.n_positions
        already = n_total - int(sum(_unit_size(spec, int(u)) for u in todo))
        state = {"done": already}
        lock = threading.Lock()

        def on_done(k: int) -> None:
            with lock:
                state["done"] += k
                d = state["done"]
            if progress:
                progress(d, n_total)

        if progress:
            progress(already, n_total)
        t_render = time.perf_counter()
        where = f"threads ({n_workers})"
        if len(todo):
            if scheduler is None:
                _run_local(caster, arrs, spec, positions, todo, int(n_workers), on_done)
            else:
                where = _run_dask(scene, sha, out.url, meta["build_id"], spec, todo, scheduler.strip(), int(n_workers), on_done)
        t_render = time.perf_counter() - t_render
        left = incomplete_units(arrs["checksums"], spec)
        if len(left):
            raise DatabaseError(f"the build of {out} ended with {len(left)} of {spec.n_units} chunks unfinished "
                                f"(first: {left[:5].tolist()}); run it again to resume")
        nbytes = S.total_bytes(out)
        meta = dict(meta, status=L.STATUS_COMPLETE, completed_utc=L.utc_now(), bytes_on_disk=nbytes,
                    bytes_per_position=nbytes / max(1, n_total))
        # the completion marker, written last: every chunk and checksum is in the store before it
        zarr.open_group(store=S.open_store(out, read_only=False), mode="r+").attrs.put({L.ATTRS_KEY: meta})
        n_new = n_total - already
        return DBBuildReport(str(out), L.STATUS_COMPLETE, n_total, int(meta["grid"]["n_grid_nodes"]), meta["grid"]["excluded"],
                             n_new, already, time.perf_counter() - t_start, n_new / t_render if t_render > 0 and n_new else 0.0,
                             nbytes, nbytes / max(1, n_total), meta["levels"], where, resumed, False, warnings)
    finally:
        if own:
            caster.close()
