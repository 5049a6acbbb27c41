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
import binascii
import io
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..api import CONFIGS, Config, Localizer, Prior, get_config, load_scene
from ..camera import Intrinsics
from ..classes import VOID
from ..frames import Pose, wrap_deg
from ..geo import GeoError
from ..localize import LocalizeError
from ..query import Query, QueryError
from ..search.region import MAX_ACCURACY_M, RegionError
from . import answers
from .cameras import CAMERA_MODELS, camera_from_request
from .errors import Cancelled, ServiceError, unprocessable as _unprocessable
from . import geopose as gp
from .answers import HEIGHT_DATUM, ResultStore
from . import imaging as im
from .sensors import MAGNETOMETER_YAW_ACCURACY_DEG, SensorError, tilt_compensated_heading_deg

#: Configurations a client may ask for unless the operator allows more (paper-full is minutes).
DEFAULT_ALLOWED_PRESETS = ("auto", "tiny", "small")
DEFAULT_PRESET = "auto"
#: Pixel limit of an uploaded image (checked from its header, before decoding).
DEFAULT_SERVICE_MAX_PIXELS = 16_000_000
#: The largest image worth decoding is this many times the working width on its long side:
#: the per-request memory budget is what such an image costs (see :func:`request_budget_bytes`).
MAX_DOWNSCALE = 16
#: Server-wide memory budget for decoding and matching (all requests in the workers together).
DEFAULT_SERVER_BUDGET_BYTES = 768 << 20
IMAGE_FORMATS = ("PNG", "JPG", "GRAY8", "RGBA32")
_MIN_SIDE_PX = 8
_MAX_ASPECT = 5.0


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
class Prepared:
    """A request turned into Localizer.localize()'s inputs."""

    request_id: str
    labels: np.ndarray
    intrinsics: Intrinsics
    prior: Prior
    prior_pose: Pose  # the prior in the local frame (yaw 0 when compass-free)
    prior_latlon: tuple[float, float] | None
    prior_source: str
    config: Config
    visualize: bool
    warnings: list[str] = field(default_factory=list)
    decode_s: float = 0.0
    mem_bytes: int = 0
    producible_classes: tuple[int, ...] | None = None  # the classes the label image's palette can produce
    motion: object | None = None  # the priorPoses' motion.PriorChoice (None without timed priorPoses)
    camera_guessed: bool = False  # no intrinsics in the request: the paper's 120° assumed (at best low_confidence)
    served: "ServedVersion | None" = None  # the version this request runs on (held until :meth:`Engine.release`)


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


def _accuracy(v: float | None) -> float | None:
    """A stated accuracy: 0 or absent (None) = not stated (OSCP clients send 0.0 for "unknown")."""
    return None if v is None or v == 0 else float(v)


class Engine:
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
    def _check_sensor_ids(self, req) -> None:
        if not req.sensors:
            return
        kinds = {s.id: s.type.lower() for s in req.sensors}
        r = req.sensorReadings
        groups = (("cameraReadings", r.cameraReadings, {"camera"}),
                  ("geolocationReadings", r.geolocationReadings, {"geolocation", "gps", "gnss"}),
                  ("orientationReadings", r.orientationReadings, {"orientation", "rotation", "imu"}),
                  ("gravityReadings", r.gravityReadings, {"gravity", "accelerometer", "imu"}),
                  ("accelerometerReadings", r.accelerometerReadings, {"accelerometer", "gravity", "imu"}),
                  ("magnetometerReadings", r.magnetometerReadings, {"magnetometer", "compass", "imu"}),
                  ("headingReadings", r.headingReadings, {"heading", "magnetometer", "compass", "orientation", "imu"}))
        for name, readings, ok in groups:
            for i, rd in enumerate(readings):
                sid = rd.sensorId
                if sid is None or sid == "":
                    continue
                if sid not in kinds:
                    raise _unprocessable(f"sensorReadings.{name}[{i}].sensorId {sid!r} is not among sensors "
                                         f"({', '.join(repr(k) for k in kinds)})", "unknown_sensor")
                if kinds[sid] not in ok:
                    raise _unprocessable(f"sensorReadings.{name}[{i}].sensorId {sid!r} is a {kinds[sid]!r} sensor, "
                                         f"expected one of {sorted(ok)}", "sensor_type_mismatch")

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

    def outside_message(self, lat: float, lon: float) -> str:
        b = self.coverage_bbox
        return (f"prior {lat:.6f}, {lon:.6f} is outside the coverage of scene {self.scene.name!r}: "
                f"lat {b[1]:.6f}..{b[3]:.6f}, lon {b[0]:.6f}..{b[2]:.6f} (GET /v1/info has the coverage polygon)")

    def _prior_position(self, req, cfg: Config, warnings: list[str]):
        """(local position, the reading, accuracy_m, motion choice) of the position prior: the GNSS
        reading, or the timed ``priorPoses``' prediction (:mod:`.motion`); 422 outside the coverage."""
        r = req.sensorReadings
        if not r.geolocationReadings:
            raise _unprocessable("no geolocation prior: give sensorReadings.geolocationReadings[0] with latitude and "
                                 "longitude (the search runs around it)", "missing_prior")
        g = r.geolocationReadings[-1]
        if self.geo is None:
            raise _unprocessable(f"scene {self.scene.name!r} has no CRS, so a latitude/longitude prior cannot be placed "
                                 "(start the server with --crs)", "no_crs")
        try:
            p = self.geo.local_from_latlon(g.latitude, g.longitude, g.altitude)
        except GeoError as e:
            raise _unprocessable(f"geolocation prior: {e}") from None
        if not np.all(np.isfinite(p)):
            raise _unprocessable(self.outside_message(g.latitude, g.longitude), "outside_coverage")
        x0, y0, x1, y1 = self.bounds_xy
        if not (x0 <= p[0] <= x1 and y0 <= p[1] <= y1):
            raise _unprocessable(self.outside_message(g.latitude, g.longitude), "outside_coverage")
        acc = _accuracy(g.accuracy)
        preset = None
        if cfg.region != "auto":
            from ..search.candidates import get_preset

            preset = get_preset(cfg.region)
            if g.altitude is None and preset.altitude == "prior":
                raise _unprocessable(f"preset {cfg.name!r} takes the camera height from the prior: give "
                                     "geolocationReadings[].altitude", "missing_altitude")
            if acc is not None and acc > preset.radius_m:
                warnings.append(f"the GNSS accuracy ({acc:g} m) exceeds the search radius of preset {cfg.name!r} "
                                f"({preset.radius_m:g} m): the true position may lie outside the search")
        from . import motion

        try:
            choice = motion.motion_prior(req, p[:2], acc, None if preset is None else preset.radius_m, self.bounds_xy,
                                         self.geo.local_from_latlon, warnings, time.time())
        except motion.MotionError as e:
            raise _unprocessable(str(e), "invalid_prior_poses") from None
        if choice is not None and choice.source == "priorPoses":
            p = np.array([choice.xy_m[0], choice.xy_m[1], p[2]])
            acc = choice.accuracy_m
        return p, g, acc, choice

    def _orientation(self, req, p_local, g, warnings: list[str]):
        """(grid yaw or None, pitch, roll, yaw accuracy or None, source) of the orientation prior.

        First that applies: ``orientationReadings``; gravity (``gravityReadings`` or
        ``accelerometerReadings``) + ``headingReadings``; accelerometer + ``magnetometerReadings``
        (tilt-compensated heading, :mod:`semvps.service.sensors`); ``priorPoses``' quaternion;
        a heading alone (``headingReadings``, or ``geolocationReadings[].heading`` while moving,
        ``speed`` > 0); gravity alone (pitch and roll, compass-free); nothing (level camera,
        compass-free: the full circle is searched).
        """
        from ..priors import orientation_from_gravity_heading

        r = req.sensorReadings
        conv = self.geo.grid_convergence_deg(p_local)
        heading = hacc = None
        if r.headingReadings:
            hr = r.headingReadings[-1]
            heading, hacc, hsrc = hr.heading, _accuracy(hr.headingAccuracy), "headingReadings"
        elif g.heading is not None and g.speed is not None and g.speed > 0:  # W3C: heading is meaningless at rest
            heading, hacc, hsrc = g.heading, 45.0, "geolocationReadings.heading (direction of travel)"
            warnings.append("the yaw prior is the direction of travel (geolocationReadings.heading), searched ±135°")
        gravity = r.gravityReadings[-1] if r.gravityReadings else (r.accelerometerReadings[-1] if r.accelerometerReadings else None)
        gsrc = "gravityReadings" if r.gravityReadings else "accelerometerReadings"
        yaw_acc = None
        try:
            if r.orientationReadings:
                o = r.orientationReadings[-1]
                yaw_true, pitch, roll, src = o.yaw, o.pitch, o.roll, "orientationReadings"
                yaw_acc = _accuracy(o.yawAccuracy)
            elif gravity is not None and heading is not None:
                o = orientation_from_gravity_heading((gravity.x, gravity.y, gravity.z), heading)
                yaw_true, pitch, roll, yaw_acc = o.yaw_deg, o.pitch_deg, o.roll_deg, hacc
                src = gsrc + " + " + hsrc
            elif gravity is not None and r.magnetometerReadings:
                m = r.magnetometerReadings[-1]
                h = tilt_compensated_heading_deg((gravity.x, gravity.y, gravity.z), (m.x, m.y, m.z))
                o = orientation_from_gravity_heading((gravity.x, gravity.y, gravity.z), h)
                yaw_true, pitch, roll, yaw_acc = o.yaw_deg, o.pitch_deg, o.roll_deg, MAGNETOMETER_YAW_ACCURACY_DEG
                src = gsrc + " + magnetometerReadings (tilt-compensated magnetic heading)"
            elif req.priorPoses:
                pp = req.priorPoses[-1]
                q = pp.geopose.quaternion
                try:
                    yaw, pitch, roll = gp.grid_angles_from_quaternion((q.x, q.y, q.z, q.w), conv)
                except ValueError as e:
                    raise _unprocessable(f"priorPoses[-1].geopose.quaternion: {e}") from None
                acc = _accuracy(pp.accuracy.orientation) if pp.accuracy is not None else None
                return float(wrap_deg(yaw)), float(pitch), float(roll), acc, "priorPoses"
            elif heading is not None:
                yaw_true, pitch, roll, yaw_acc, src = heading, 0.0, 0.0, hacc, hsrc
            elif gravity is not None:
                o = orientation_from_gravity_heading((gravity.x, gravity.y, gravity.z), 0.0)
                warnings.append(f"no heading: pitch and roll from {gsrc}, the yaw is searched over the full circle")
                return None, float(o.pitch_deg), float(o.roll_deg), None, gsrc + " (compass-free)"
            else:
                warnings.append("no orientation given: a level camera is assumed and the yaw is searched over the "
                                "full circle (compass-free)")
                return None, 0.0, 0.0, None, "none (compass-free)"
        except (SensorError, QueryError) as e:
            raise _unprocessable(f"orientation from sensor readings: {e}", "invalid_sensor") from None
        if not -90 <= pitch <= 90:
            raise _unprocessable(f"pitch prior {pitch} is outside [-90, 90]")
        return float(wrap_deg(yaw_true + conv)), float(pitch), float(roll), yaw_acc, src

    def _image_header(self, cam, data: bytes, warnings: list[str]):
        """Check format and size before decoding: 415 / 413; returns (format, width, height, bytes a pixel).

        The bytes decide: a PNG or JPEG is read as what it is whatever ``imageFormat`` says
        (with a warning when they disagree); GRAY8 (class ids) and RGBA32 (colours) are raw
        pixels of ``size``."""
        declared = cam.imageFormat.strip().upper()
        declared = {"JPEG": "JPG"}.get(declared, declared)
        o = cam.imageOrientation
        if o is not None and (o.mirrored or float(o.rotation) % 360 != 0):
            raise _unprocessable("imageOrientation: send the image upright (rotation 0, not mirrored)", "unsupported_orientation")
        if not data:
            raise _unprocessable("cameraReadings[0].imageBytes is empty", "empty_image")
        sniffed = im.sniff(data)
        if sniffed is None:
            if declared not in ("GRAY8", "RGBA32"):
                what = f"a {declared} image" if declared in IMAGE_FORMATS else f"in a supported format ({', '.join(IMAGE_FORMATS)})"
                raise ServiceError(415, "unsupported_image", f"imageBytes are not {what}: neither PNG nor JPEG "
                                   f"(imageFormat {cam.imageFormat!r}; raw pixels need GRAY8 or RGBA32 with size)")
            bpp = 1 if declared == "GRAY8" else 4
            if cam.size is None:
                raise _unprocessable(f"imageFormat {declared} (raw pixels) needs cameraReadings[0].size [width, height]", "missing_size")
            w, h = int(cam.size[0]), int(cam.size[1])
            if w < 1 or h < 1:
                raise _unprocessable(f"size {w}x{h} must be at least 1x1", "invalid_size")
            if w * h > self.max_pixels:
                raise ServiceError(413, "image_too_large", f"image is {w}x{h} = {w * h / 1e6:.1f} MP, over the limit of "
                                   f"{self.max_pixels / 1e6:.1f} MP")
            if len(data) != w * h * bpp:
                raise _unprocessable(f"{declared} image of {w}x{h} needs {w * h * bpp} bytes, got {len(data)}", "size_mismatch")
            return declared, w, h, float(bpp)
        if declared != sniffed:
            warnings.append(f"imageFormat says {cam.imageFormat!r} but imageBytes hold a {sniffed} image: read as {sniffed}")
        bands = None
        if sniffed == "PNG":
            hdr = im.png_header(data)
            if hdr is None:
                raise _unprocessable("imageBytes: PNG without a valid IHDR header (truncated or corrupt)", "corrupt_image")
            w, h = hdr[:2]
        else:
            from PIL import Image, UnidentifiedImageError

            try:
                with Image.open(io.BytesIO(data)) as pim:
                    w, h = pim.size
                    bands = len(pim.getbands())
            except Image.DecompressionBombError:
                raise ServiceError(413, "image_too_large", f"image is over the limit of {self.max_pixels / 1e6:.1f} MP") from None
            except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
                raise _unprocessable(f"imageBytes: cannot read the JPEG header: {e}", "corrupt_image") from None
        if w * h > self.max_pixels:
            raise ServiceError(413, "image_too_large", f"image is {w}x{h} = {w * h / 1e6:.1f} MP, over the limit of "
                               f"{self.max_pixels / 1e6:.1f} MP (refused before decoding)")
        if w < 1 or h < 1:
            raise _unprocessable(f"image is {w}x{h}", "corrupt_image")
        return sniffed, w, h, im.decoded_bytes_per_px(data, sniffed, bands)

    def prepare(self, req, image_bytes: bytes | None = None) -> Prepared:
        """Validate a GeoPoseRequest and decode its image: Localizer.localize()'s inputs, or
        ServiceError. Reserves its memory estimate from the server budget (give it back with
        :meth:`release`)."""
        t0 = time.perf_counter()
        rid = req.id or uuid.uuid4().hex
        warnings: list[str] = []
        self._check_sensor_ids(req)
        cfg = self.config_for(req.preset, req.scorer, req.working_width_px)
        if getattr(req, "depth", False):
            cfg = cfg.with_(depth=True)
        cams = req.sensorReadings.cameraReadings
        if len(cams) != 1:
            raise _unprocessable(f"give exactly one camera reading (sensorReadings.cameraReadings), got {len(cams)}",
                                 "camera_readings")
        cam = cams[0]
        p_local, g, acc, motion = self._prior_position(req, cfg, warnings)
        yaw, pitch, roll, yaw_acc, osrc = self._orientation(req, p_local, g, warnings)
        latlon = (g.latitude, g.longitude) + ((g.altitude,) if g.altitude is not None else ())
        if motion is not None and motion.source == "priorPoses":  # the prediction centres the search
            lat, lon, h = self.geo.latlon_from_local(p_local)
            latlon = (lat, lon) + ((h,) if g.altitude is not None else ())
        try:
            # the reading's altitudeAccuracy (68 %, m; 0 or absent = unknown) puts the cameras at its altitude
            vacc = _accuracy(g.altitudeAccuracy) if g.altitude is not None else None
            prior = Prior(latlon=latlon, yaw_deg=yaw, pitch_deg=pitch, roll_deg=float(wrap_deg(roll)), accuracy_m=acc,
                          yaw_accuracy_deg=yaw_acc, altitude_accuracy_m=vacc)
        except (LocalizeError, RegionError) as e:
            raise _unprocessable(f"prior: {e}", "invalid_prior") from None
        prior_pose = Pose((float(p_local[0]), float(p_local[1]), float(p_local[2])), float(yaw or 0.0), pitch, float(wrap_deg(roll)))
        if image_bytes is None:
            try:
                data = base64.b64decode(cam.imageBytes, validate=True)
            except (binascii.Error, ValueError):
                raise _unprocessable("cameraReadings[0].imageBytes is not valid base64", "invalid_base64") from None
        else:
            data = image_bytes
        fmt, w, h, bpp = self._image_header(cam, data, warnings)
        if min(w, h) < _MIN_SIDE_PX or max(w / h, h / w) > _MAX_ASPECT:
            raise _unprocessable(f"image is {w}x{h}: needs at least {_MIN_SIDE_PX} px a side and an aspect ratio within 1:{_MAX_ASPECT:g}",
                                 "unsupported_size")
        n_warn = len(warnings)
        k, dist = camera_from_request(cam, w, h, warnings)
        camera_guessed = any(x.startswith("no camera intrinsics given") for x in warnings[n_warn:])
        photo = req.image_kind == "photo"
        if photo and self.segmenter is None:
            raise _unprocessable("image_kind 'photo' needs a server started with --segmenter MODEL.onnx", "no_segmenter")
        working = im.working_size(w, h, cfg.working_width_px)
        need = im.estimate_request_bytes(w, h, bpp, working, full_path=dist is not None or photo, body_bytes=len(data))
        if need > self.request_budget:
            raise ServiceError(413, "over_memory_budget",
                               f"decoding this {w}x{h} image ({bpp:g} B/px{', undistorted at full size' if dist is not None else ''}) "
                               f"would need ~{need / 2**20:.0f} MiB, over the per-request budget of "
                               f"{self.request_budget / 2**20:.0f} MiB (GET /v1/info); send it at most "
                               f"{MAX_DOWNSCALE} x the working width ({cfg.working_width_px} px) wide (refused before decoding)")
        if not self.budget.reserve(need):
            raise ServiceError(503, "memory_busy", f"the server's memory budget ({self.budget.total / 2**20:.0f} MiB) is "
                               "taken by requests in progress: retry later")
        try:
            labels, k, producible = self._decode(req, fmt, data, w, h, k, dist, cfg, warnings, (pitch, float(wrap_deg(roll))))
        except BaseException:
            self.budget.release(need)
            raise
        return Prepared(
            request_id=rid, labels=np.ascontiguousarray(labels, dtype=np.uint8), intrinsics=k, prior=prior,
            prior_pose=prior_pose, prior_latlon=latlon[:2], prior_source=osrc, config=cfg,
            visualize=bool(req.visualize), warnings=warnings, decode_s=time.perf_counter() - t0, mem_bytes=need,
            producible_classes=producible, motion=motion, camera_guessed=camera_guessed, served=self._acquire(),
        )

    def release(self, prep: Prepared | None) -> None:
        if prep is not None and prep.mem_bytes:
            self.budget.release(prep.mem_bytes)
            prep.mem_bytes = 0
        if prep is not None and prep.served is not None:
            with self._version_lock:
                prep.served.users -= 1
            prep.served = None

    def _decode(self, req, fmt, data, w, h, k, dist, cfg, warnings, tilt=(0.0, 0.0)):
        from ..query import labels_from_array, load_query, to_working_resolution, undistort_labels

        cs = self.scene.class_set
        try:
            if req.image_kind == "photo":
                from ..segment.onnx import read_photo

                bio = io.BytesIO(data)
                bio.name = "cameraReadings[0].imageBytes"
                rgb = read_photo(bio, self.max_pixels)
                labels = self.segmenter.segment(rgb, rectify_with=(k, tilt[0], tilt[1]))
                if dist is not None:
                    labels = undistort_labels(labels, k, dist)
                return labels, k, None
            if fmt == "GRAY8":
                labels = labels_from_array(np.frombuffer(data, np.uint8).reshape(h, w), cs).astype(np.uint8)
                if dist is not None:
                    labels = undistort_labels(labels, k, dist)
                return labels, k, None
            if fmt == "RGBA32":  # raw RGBA pixels in the palette: re-wrapped as a PNG for the palette reader
                from PIL import Image

                buf = io.BytesIO()
                Image.frombytes("RGBA", (w, h), data).save(buf, format="PNG")
                data = buf.getvalue()
            if dist is None and cfg.working_width_px and cfg.working_width_px < w:
                from PIL import Image

                try:
                    red = im.reduce_to_working_png(data, cfg.working_width_px)
                except Image.DecompressionBombError:
                    raise ServiceError(413, "image_too_large", f"image is over the limit of {self.max_pixels / 1e6:.1f} MP") from None
                except (OSError, SyntaxError, ValueError, EOFError) as e:
                    raise _unprocessable(f"label image cameraReadings[0].imageBytes is truncated or corrupt: {e}",
                                         "invalid_image") from None
                if red is not None:
                    small, _, _ = red
                    kw = k.scaled(cfg.working_width_px / w)
                    bio = io.BytesIO(small)
                    bio.name = "cameraReadings[0].imageBytes"
                    q = load_query(bio, palette=req.palette, unknown=req.unknown, camera_spec=kw, exif=False,
                                   class_set=cs, max_pixels=self.max_pixels)
                    warnings.extend(q.warnings)
                    if fmt == "JPG":
                        warnings.append("cameraReadings[0].imageBytes is JPEG: lossy compression changes label colours; "
                                        "send label images as PNG")
                    return q.labels, q.intrinsics, q.producible_classes
            bio = io.BytesIO(data)
            bio.name = "cameraReadings[0].imageBytes"
            q = load_query(bio, palette=req.palette, unknown=req.unknown, camera_spec=k, exif=False,
                           distortion=dist, class_set=cs, max_pixels=self.max_pixels)
            warnings.extend(q.warnings)
            labels, k = q.labels, q.intrinsics
            if cfg.working_width_px and cfg.working_width_px < k.width:
                labels, k = to_working_resolution(labels, k, cfg.working_width_px)
            return labels, k, q.producible_classes
        except (QueryError, ValueError) as e:
            if isinstance(e, ServiceError):
                raise
            raise _unprocessable(str(e), "invalid_image") from None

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
