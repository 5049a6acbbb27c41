"""The service's work, free of the web framework: one :class:`semvps.api.Localizer` (scene,
ray caster, geo frame, optional panorama DB, loaded once), request -> query + :class:`Prior`,
:meth:`Localizer.localize`, and the GeoPose response.

Everything here is synchronous and runs in the service's worker threads. Input problems
raise :class:`ServiceError` with the HTTP status they deserve (413 / 415 / 422 / 503);
anything else escaping from here is a bug (the app turns it into a typed 500 and logs it).

Presets are :data:`semvps.api.CONFIGS` names: ``auto`` (the default: the search region from
the prior's stated accuracy, :mod:`semvps.search.region`), ``tiny`` and ``small`` are
allowed unless the operator allows others. Accuracy 0 or absent means "not stated"; no
orientation at all means a compass-free search over the full circle.
"""

from __future__ import annotations

import base64
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..api import CONFIGS, Config, Localizer, Prior, get_config, load_scene
from ..camera import Intrinsics
from ..classes import VOID
from ..frames import Pose
from ..localize import LocalizeError
from ..query import Query, QueryError
from ..search.region import MAX_ACCURACY_M, RegionError
from . import answers
from .cameras import CAMERA_MODELS
from .errors import Cancelled, ServiceError, unprocessable as _unprocessable
from . import geopose as gp
from .answers import HEIGHT_DATUM, ResultStore
from .blas import pin_blas_threads
from . import imaging as im
from .request import IMAGE_FORMATS, MAX_DOWNSCALE, Prepared, RequestParser

#: Configurations a client may ask for unless the operator allows more (paper-full is minutes).
DEFAULT_ALLOWED_PRESETS = ("auto", "tiny", "small")
DEFAULT_PRESET = "auto"
#: Pixel limit of an uploaded image (checked from its header, before decoding).
DEFAULT_SERVICE_MAX_PIXELS = 16_000_000
#: Server-wide memory budget for decoding and matching (all requests in the workers together).
DEFAULT_SERVER_BUDGET_BYTES = 768 << 20


def request_budget_bytes(working_width_px: int | None) -> int:
    """Per-request memory budget derived from the working size: what decoding an RGBA image
    ``MAX_DOWNSCALE`` times the working width on both sides costs, plus its search at the
    working size (250 px -> 4000 x 4000 x 4 B + ... ~ 64 MB). Never below 32 MB."""
    ww = int(working_width_px or 1000)
    side = MAX_DOWNSCALE * ww
    return max(32 << 20, int(side * side * 4 + ww * ww * im.WORKING_BYTES_PER_PX))


#: glibc malloc arenas the service allows (unless MALLOC_ARENA_MAX is set): by default every thread
#: that allocates (workers, ray-casting and scoring threads) may get an arena of its own (up to 8 x
#: cores), each keeping its high-water mark of the large per-request arrays; measured on the
#: synthetic street with a DB: RSS +250 MB over the first 20 session frames with the default, flat with 2.
MALLOC_ARENAS = 2


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas at ``n`` (``mallopt(M_ARENA_MAX)``) unless the environment sets
    MALLOC_ARENA_MAX; False where that is not possible (not glibc)."""
    import ctypes
    import os

    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    try:
        return bool(ctypes.CDLL(None).mallopt(-8, int(n)))  # M_ARENA_MAX = -8 (malloc.h)
    except (OSError, AttributeError):
        return False


class MemoryBudget:
    """A server-wide byte budget: requests reserve their estimate before decoding and give it
    back when done; a reservation that does not fit is refused (503), never queued."""

    def __init__(self, total_bytes: int):
        self.total = int(total_bytes)
        self.used = 0
        self._lock = threading.Lock()

    def reserve(self, n: int) -> bool:
        with self._lock:
            if self.used + n > self.total:
                return False
            self.used += n
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.used = max(0, self.used - n)


@dataclass
class ServedVersion:
    """One version of what the engine serves: a :class:`Localizer` (scene, ray caster, geo frame,
    DB) and where its DB is.  The engine swaps the whole version at once (:meth:`Engine.swap`);
    a request holds the version it started on (``users``) until it is released."""

    localizer: Localizer
    db_path: str | Path | None
    version: int = 0
    info: dict = field(default_factory=dict)  # what /v1/info says of it (model hash, DB build, positions re-rendered)
    users: int = 0  # requests running on it (under the engine's version lock)


class Engine(RequestParser):
    """One scene (its Localizer, optional segmenter and panorama DB), loaded once."""

    def __init__(
        self,
        scene,
        *,
        crs: str | None = None,
        terrain: str | Path | None = None,
        db: str | Path | None = None,
        db_cache_dir: str | Path | None = None,
        segmenter=None,
        pano_res_deg: float = 0.25,
        working_width_px: int = 250,
        max_pixels: int = DEFAULT_SERVICE_MAX_PIXELS,
        allowed_presets=DEFAULT_ALLOWED_PRESETS,
        default_preset: str | None = None,
        results_capacity: int = 32,
        request_budget: int | None = None,
        server_budget: int | None = None,
        warm_up: bool = True,
    ):
        if not pano_res_deg > 0:
            raise ValueError(f"pano_res_deg must be > 0, got {pano_res_deg}")
        if max_pixels < 1:
            raise ValueError(f"max_pixels must be >= 1, got {max_pixels}")
        self.scene_spec = scene
        self.crs = crs
        self.terrain = terrain  # a GeoTIFF DTM as the model's ground (``serve --terrain``)
        self._db_path = db  # the DB configured at start-up; ``db_path`` is the served version's
        self.db_cache_dir = db_cache_dir  # a disk copy of the DB's objects (``serve --cache-dir``)
        self.segmenter_spec = segmenter
        self.pano_res_deg = float(pano_res_deg)
        self.working_width_px = int(working_width_px) if working_width_px else None
        self.max_pixels = int(max_pixels)
        self.configs: dict[str, Config] = {}
        for name in allowed_presets:
            try:
                base = get_config(name)
            except LocalizeError as e:
                raise ValueError(str(e)) from None
            self.configs[name] = base.with_(pano_res_deg=self.pano_res_deg, working_width_px=self.working_width_px)
        if not self.configs:
            raise ValueError("allowed_presets must name at least one configuration")
        dp = default_preset or (DEFAULT_PRESET if DEFAULT_PRESET in self.configs else next(iter(self.configs)))
        if dp not in self.configs:
            raise ValueError(f"default preset {dp!r} is not among the allowed presets {sorted(self.configs)}")
        self.default_preset = dp
        self.request_budget = int(request_budget or request_budget_bytes(self.working_width_px))
        self.budget = MemoryBudget(int(server_budget or max(DEFAULT_SERVER_BUDGET_BYTES, self.request_budget)))
        if self.request_budget > self.budget.total:
            raise ValueError(f"the per-request memory budget ({self.request_budget} B) exceeds the server-wide one "
                             f"({self.budget.total} B)")
        self.results = ResultStore(results_capacity)
        self.warm_up = bool(warm_up)
        self.warm_up_report: dict = {}
        self._served: ServedVersion | None = None  # swapped whole, under _version_lock
        self._retired: list[ServedVersion] = []  # swapped out, possibly still used by requests in flight
        self._version_lock = threading.Lock()
        self.segmenter = None
        self.notes: list[str] = []
        self._map_cache: dict | None = None

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Load the scene, build the BVH, open and check the DB, load the segmenter (once, at start-up)."""
        limit_malloc_arenas()
        pin_blas_threads()  # every worker the same BLAS thread count, so the same bits (.blas)
        spec = self.scene_spec
        if isinstance(spec, (str, Path)):
            scene = load_scene(str(spec), self.crs, terrain=self.terrain)
        elif spec is None:
            raise ValueError("the service needs a scene: a model file/folder or synthetic:PRESET[:SEED] (with --db too)")
        else:
            scene = spec
        db = self.db_path
        if db is not None and self.db_cache_dir is not None:
            from ..db import open_db

            db = open_db(db, cache_dir=self.db_cache_dir)
        loc = Localizer(scene, db=db, strict_db=True)
        meta = getattr(loc.db, "meta", None) or {}
        self._served = ServedVersion(loc, self._db_path, 0, {
            "version": 0, "model_sha256": (meta.get("scene") or {}).get("sha256"), "db_build_id": meta.get("build_id"),
            "positions_rerendered": None})
        if self.segmenter_spec is not None:
            if isinstance(self.segmenter_spec, (str, Path)):
                from ..segment.onnx import OnnxSegmenter

                self.segmenter = OnnxSegmenter(self.segmenter_spec, class_set=self.scene.class_set)
            else:
                self.segmenter = self.segmenter_spec
        lo, hi = self.scene.bounds_m()
        self.bounds_xy = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        self.coverage, self.coverage_bbox = self._coverage()
        self._warm()

    def _warm(self) -> None:
        """Load what the first request would otherwise wait for: the DB's positions and KD-tree;
        with a DB and ``warm_up``, one localization of a query rendered from the model at the
        stored position nearest the DB's centre (default configuration, a 10 m / 15° prior)
        fills the per-query caches, then the DB's panorama cache is filled with the levels that
        search read, nearest the centre first (:meth:`semvps.db.PanoramaDB.prefetch`).  The
        first requests do not pay for it, and the cache's bounded memory is taken at start-up
        instead of growing with the traffic."""
        if self.db is None:
            return
        t0 = time.perf_counter()
        # a tiled DB: the positions of the tile at the city's centre, not the whole city's
        pos = self.db.warm_up_positions() if hasattr(self.db, "warm_up_positions") else self.db.positions_local
        c = pos[:, :2].mean(axis=0) if len(pos) else 0.5 * (np.array(self.bounds_xy[:2]) + np.array(self.bounds_xy[2:]))
        self.db.within(c, 1.0)
        if not self.warm_up or not len(pos):
            return
        try:
            i = int(np.argmin(np.hypot(*(pos[:, :2] - c).T)))
            k = Intrinsics.from_fov(70.0, self.working_width_px or 250, (self.working_width_px or 250) * 3 // 4)
            truth = Pose(tuple(float(v) for v in pos[i]), 0.0)
            labels = self.caster.perspective(truth, k).labels
            prior = Prior(position_model=tuple(self.scene.to_model(np.asarray(pos[i]) + np.array([1.0, -1.0, 0.0]))),
                          yaw_deg=2.0, accuracy_m=10.0, yaw_accuracy_deg=15.0)  # 2°: inside every preset's yaw range
            res = self.localizer.localize((labels, k), prior, self.config_for(None))
            levels = self.db.cached_levels()
            cached = self.db.prefetch(c, levels)
            self.warm_up_report = {"seconds": round(time.perf_counter() - t0, 3), "levels": levels, "cache_bytes": int(cached),
                                   "self_localization_error_m": round(float(np.hypot(*(np.asarray(res.pose.position_m[:2])
                                                                                       - pos[i, :2]))), 3)}
        except (LocalizeError, ValueError) as e:  # a warm-up is an optimisation: the service still starts
            self.warm_up_report = {"skipped": str(e)}
            self.notes.append(f"cache warm-up skipped: {e}")

    def close(self) -> None:
        with self._version_lock:
            versions = ([self._served] if self._served is not None else []) + self._retired
            self._retired = []
        for v in versions:
            v.localizer.close()

    # -- the served version (swapped whole by the learning's DB update, :mod:`.learning`) ---------
    @property
    def served(self) -> ServedVersion | None:
        return self._served

    @property
    def localizer(self) -> Localizer | None:
        v = self._served
        return None if v is None else v.localizer

    @property
    def scene(self):
        v = self._served
        return None if v is None else v.localizer.scene

    @property
    def caster(self):
        v = self._served
        return None if v is None else v.localizer.caster

    @property
    def geo(self):
        v = self._served
        return None if v is None else v.localizer.geo

    @property
    def db(self):
        v = self._served
        return None if v is None else v.localizer.db

    @property
    def db_path(self):
        v = self._served
        return self._db_path if v is None else v.db_path

    def _acquire(self) -> ServedVersion | None:
        with self._version_lock:
            v = self._served
            if v is not None:
                v.users += 1
            return v

    def swap(self, new: ServedVersion) -> ServedVersion:
        """Serve ``new`` from the next request on (one reference swap under the version lock);
        the old version is retired: requests in flight finish on it.  Returns the old version."""
        with self._version_lock:
            old, self._served = self._served, new
            if old is not None:
                self._retired.append(old)
        return old

    def idle_retired(self) -> list[ServedVersion]:
        """The retired versions no request uses any more, handed over (the caller closes them)."""
        with self._version_lock:
            idle = [v for v in self._retired if v.users == 0]
            self._retired = [v for v in self._retired if v.users > 0]
        return idle

    @property
    def scene_name(self) -> str:
        return self.scene.name if self.scene is not None else str(self.scene_spec)

    @property
    def scorers(self) -> list[str]:
        return ["fast", "exact"]

    # -- coverage / info / map -------------------------------------------------------------------
    def _coverage(self):
        if self.geo is None:
            return None, None
        x0, y0, x1, y1 = self.bounds_xy
        n = 8
        t = np.linspace(0.0, 1.0, n, endpoint=False)
        ring = np.concatenate([
            np.column_stack([x0 + (x1 - x0) * t, np.full(n, y0)]),
            np.column_stack([np.full(n, x1), y0 + (y1 - y0) * t]),
            np.column_stack([x1 - (x1 - x0) * t, np.full(n, y1)]),
            np.column_stack([np.full(n, x0), y1 - (y1 - y0) * t]),
        ])
        pts = [self.geo.latlon_from_local(np.array([x, y, 0.0]))[:2] for x, y in ring]
        coords = [[round(lon, 8), round(lat, 8)] for lat, lon in pts]
        coords.append(coords[0])
        lons = [c[0] for c in coords]
        lats = [c[1] for c in coords]
        return {"type": "Polygon", "coordinates": [coords]}, [min(lons), min(lats), max(lons), max(lats)]

    def preset_info(self) -> list[dict]:
        from ..search import region as rg
        from ..search.candidates import get_preset

        out = []
        for name, cfg in self.configs.items():
            if cfg.region == "auto":
                out.append({"name": name, "region": "auto", "radius_m": None, "spacing_m": cfg.spacing_m,
                            "yaw_range_deg": None, "yaw_step_deg": cfg.yaw_step_deg, "pitch_range_deg": 0.0,
                            "roll_range_deg": 0.0, "altitude": "ground", "escalate": cfg.escalate,
                            "description": f"disc of 2.01 x the stated 68 % accuracy, clamped to [{rg.MIN_RADIUS_M:g}, "
                                           f"{rg.MAX_RADIUS_M:g}] m ({rg.PAPER_RADIUS_M:g} m when not stated); yaw ±3 x the "
                                           f"stated yaw accuracy (±{rg.PAPER_YAW_RANGE_DEG:g}° when not stated, ±180° without "
                                           f"orientation); cameras {cfg.camera_height_m:g} m above the ground, or at the "
                                           "reading's altitude when it states an altitudeAccuracy"})
            else:
                p = get_preset(cfg.region)
                out.append({"name": name, "region": str(p.name), "radius_m": p.radius_m, "spacing_m": p.spacing_m,
                            "yaw_range_deg": p.yaw_range_deg, "yaw_step_deg": p.yaw_step_deg,
                            "pitch_range_deg": p.pitch_range_deg, "roll_range_deg": p.roll_range_deg,
                            "altitude": p.altitude, "escalate": cfg.escalate,
                            "description": f"fixed: {p.radius_m:g} m disc at {p.spacing_m:g} m, ±{p.yaw_range_deg:g}° "
                                           f"at {p.yaw_step_deg:g}° (±180° without orientation)"})
        return out

    def info(self, limits: dict, auth_required: bool) -> dict:
        import semvps

        sc = self.scene
        cs = sc.class_set
        lo, hi = sc.bounds_m()
        return {
            "service": "semvps",
            "version": semvps.__version__,
            "api_version": "1",
            "scene": {
                "name": sc.name, "n_faces": int(sc.n_faces), "origin_model": [float(v) for v in sc.origin_m],
                "bounds_local": [[float(v) for v in lo], [float(v) for v in hi]],
                "bounds_model": [[float(v) for v in sc.to_model(lo)], [float(v) for v in sc.to_model(hi)]],
                "panorama_db": Path(self.db_path).name if self.db_path is not None else None,  # no server path
                "version": dict(self._served.info) if self._served is not None else None,  # the learnt DB's version (--learn-db)
                "db_cache": self.db.cache_stats() if hasattr(self.db, "cache_stats") else None,
                "notes": list(self.notes),
                "warm_up": dict(self.warm_up_report),
            },
            "crs": sc.crs,
            "coverage": self.coverage,
            "coverage_bbox": self.coverage_bbox,
            "class_set": cs.name,
            "classes": [{"id": i, "name": n, "color": list(c)} for i, (n, c) in enumerate(zip(cs.names, cs.colors_rgb))],
            "void": VOID,
            "palettes": ["auto", "ids", "materials", "paper", "coarse", "fine", "cityscapes", "ade20k"],
            "presets": self.preset_info(),
            "default_preset": str(self.default_preset),
            "scorers": self.scorers,
            "image_formats": list(IMAGE_FORMATS),
            "camera_models": list(CAMERA_MODELS),
            "segmenter": self.segmenter is not None,
            "limits": {**limits, "max_pixels": self.max_pixels, "pano_res_deg": self.pano_res_deg,
                       "working_width_px": self.working_width_px,
                       "request_memory_budget_bytes": self.request_budget,
                       "server_memory_budget_bytes": self.budget.total,
                       "memory_budget_rule": (f"per request: decoding an RGBA image {MAX_DOWNSCALE} x the working width "
                                              "square plus its search at the working size; an image whose estimate "
                                              "(body, decoded pixels, working-size search) exceeds it is refused with "
                                              "413 before decoding; requests in the workers share the server-wide "
                                              "budget (503 memory_busy when it is spent)")},
            "quaternion_frame": gp.QUATERNION_FRAME,
            "height_datum": HEIGHT_DATUM,
            "auth": {"header": "X-API-Key", "required": bool(auth_required)},
        }

    def map_data(self, max_triangles: int = 200_000) -> dict:
        if self._map_cache is not None:
            return self._map_cache
        from ..viz import footprint_triangles

        tri = footprint_triangles(self.scene)
        truncated = len(tri) > max_triangles
        if truncated:
            tri = tri[:max_triangles]
        flat = np.round(tri.reshape(len(tri), 6), 2).tolist()
        x0, y0, x1, y1 = self.bounds_xy
        out = {
            "frame": "local ENU metres: model CRS minus origin_model (x east, y north; grid north)",
            "crs": self.scene.crs,
            "origin_model": [float(v) for v in self.scene.origin_m],
            "bounds_local": [[x0, y0], [x1, y1]],
            "triangles": flat,
            "n_triangles": len(flat),
            "truncated": bool(truncated),
            "lonlat_from_local": None,
            "local_from_lonlat": None,
            "affine_max_error_m": None,
        }
        if self.geo is not None:
            gx, gy = np.meshgrid(np.linspace(x0, x1, 5), np.linspace(y0, y1, 5))
            xy = np.column_stack([gx.ravel(), gy.ravel()])
            ll = np.array([self.geo.latlon_from_local(np.array([x, y, 0.0]))[:2] for x, y in xy])  # lat, lon
            A = np.column_stack([xy, np.ones(len(xy))])
            lon_c, *_ = np.linalg.lstsq(A, ll[:, 1], rcond=None)
            lat_c, *_ = np.linalg.lstsq(A, ll[:, 0], rcond=None)
            B = np.column_stack([ll[:, 1], ll[:, 0], np.ones(len(ll))])
            x_c, *_ = np.linalg.lstsq(B, xy[:, 0], rcond=None)
            y_c, *_ = np.linalg.lstsq(B, xy[:, 1], rcond=None)
            back = np.column_stack([B @ x_c, B @ y_c])
            out["lonlat_from_local"] = [lon_c.tolist(), lat_c.tolist()]
            out["local_from_lonlat"] = [x_c.tolist(), y_c.tolist()]
            out["affine_max_error_m"] = float(np.abs(back - xy).max())
        self._map_cache = out
        return out

    # -- request -> inputs ----------------------------------------------------------------------
    def config_for(self, name: str | None, scorer: str | None = None, working_width_px: int | None = None) -> Config:
        name = name or self.default_preset
        cfg = self.configs.get(name)
        if cfg is None:
            why = "is not allowed on this server" if name in CONFIGS else "is unknown"
            raise _unprocessable(f"preset {name!r} {why} (allowed: {', '.join(self.configs)})", "preset_not_allowed")
        if scorer is not None:
            if scorer not in self.scorers:
                raise _unprocessable(f"scorer {scorer!r} is not available (available: {', '.join(self.scorers)})",
                                     "scorer_unavailable")
            cfg = cfg.with_(scorer=scorer)
        if working_width_px:
            cfg = cfg.with_(working_width_px=int(working_width_px))
        return cfg

    def release(self, prep: Prepared | None) -> None:
        if prep is not None and prep.mem_bytes:
            self.budget.release(prep.mem_bytes)
            prep.mem_bytes = 0
        if prep is not None and prep.served is not None:
            with self._version_lock:
                prep.served.users -= 1
            prep.served = None

    # -- localize -------------------------------------------------------------------------------
    def localize(self, prep: Prepared, cancel: threading.Event | None = None, deadline: float | None = None):
        """:meth:`semvps.api.Localizer.localize` on the prepared inputs (the one engine)."""

        def progress(done: int, total: int) -> None:
            if (cancel is not None and cancel.is_set()) or (deadline is not None and time.monotonic() > deadline):
                raise Cancelled()

        progress(0, 0)
        try:
            query = Query(prep.labels, prep.intrinsics, producible_classes=prep.producible_classes,
                          camera_guessed=prep.camera_guessed)
            loc = prep.served.localizer if prep.served is not None else self.localizer  # the version it started on
            return loc.localize(query, prep.prior, prep.config, progress=progress)
        except (LocalizeError, QueryError, RegionError) as e:
            raise _unprocessable(str(e), "cannot_localize") from None

    def response(self, prep: Prepared, res, timing: dict[str, float]) -> dict:
        """The GeoPose response (a dict shaped as schemas.GeoPoseResponse): :func:`.answers.response`."""
        return answers.response(self, prep, res, timing)

    def visualize(self, prep: Prepared, res, response: dict, owner: str | None = None) -> str:
        """Keep the images and the likelihood grid of a result for GET /v1/results/{id}: :func:`.answers.visualize`;
        ``owner`` (the client that asked) is the only one who reads it back."""
        rid = answers.visualize(self, prep, res, response)
        d = self.results.get(rid)
        if d is not None:
            d["owner"] = owner
        return rid

    def _result(self, rid: str, owner: str | None) -> dict | None:
        d = self.results.get(rid)
        if d is None or d.get("owner") != owner:  # another client's result is as unknown as a missing one
            return None
        return d

    def result_json(self, rid: str, owner: str | None = None) -> dict | None:
        d = self._result(rid, owner)
        if d is None:
            return None
        images = {k: "data:image/png;base64," + base64.b64encode(v).decode("ascii") for k, v in d["png"].items()}
        return {"id": d["id"], "response": d["response"], "images": images, "heatmap": d["heatmap"], "candidates": d["candidates"]}

    def result_png(self, rid: str, name: str, owner: str | None = None) -> bytes | None:
        d = self._result(rid, owner)
        if d is None:
            return None
        return d["png"].get(name)


__all__ = ["Engine", "ServedVersion", "ServiceError", "Cancelled", "Prepared", "MemoryBudget", "request_budget_bytes", "MAX_ACCURACY_M"]
