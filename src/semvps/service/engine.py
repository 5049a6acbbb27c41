"""The service's work, free of the web framework: a loaded scene, request -> query + prior,
:func:`semvps.localize.localize`, and the GeoPose response.

Everything here is synchronous and runs in the service's worker threads. Input problems
raise :class:`ServiceError` with the HTTP status they deserve (413 / 415 / 422); anything
else escaping from here is a bug (the app turns it into a typed 500 and logs it).
"""

from __future__ import annotations

import base64
import binascii
import inspect
import io
import math
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Intrinsics
from ..classes import VOID
from ..frames import Pose, wrap_deg
from ..geo import GeoError
from ..query import QueryError
from . import geopose as gp

#: Presets a client may ask for unless the operator allows more (latency: paper-full is minutes).
DEFAULT_ALLOWED_PRESETS = ("tiny", "small")
DEFAULT_PRESET = "small"
#: Pixel limit of an uploaded image (checked from its header, before decoding).
DEFAULT_SERVICE_MAX_PIXELS = 16_000_000
IMAGE_FORMATS = ("PNG", "JPG", "GRAY8")
CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "UNKNOWN_CAMERA")
HEIGHT_DATUM = "the model's vertical datum (heights pass through unchanged; usually orthometric, not the WGS84 ellipsoid)"
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_MIN_SIDE_PX = 8
_MAX_ASPECT = 5.0
_FOV_RANGE_DEG = (1.0, 175.0)


class ServiceError(Exception):
    """An input problem with its HTTP status and a machine-readable code."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(message)
        self.status = int(status)
        self.code = code
        self.message = message


class Cancelled(Exception):
    """Raised from the search's progress callback when the request timed out or the server stops."""


def _unprocessable(msg: str, code: str = "invalid_input") -> ServiceError:
    return ServiceError(422, code, msg)


@dataclass
class Prepared:
    """A request turned into localize()'s inputs."""

    request_id: str
    labels: np.ndarray
    intrinsics: Intrinsics
    prior: Pose
    prior_latlon: tuple[float, float] | None
    prior_source: str
    preset: object
    scorer: str | None
    working_width_px: int | None
    visualize: bool
    warnings: list[str] = field(default_factory=list)
    decode_s: float = 0.0


class ResultStore:
    """The last ``capacity`` visualised results (for GET /v1/results/{id}), thread-safe."""

    def __init__(self, capacity: int = 32):
        self.capacity = max(0, int(capacity))
        self._d: OrderedDict[str, dict] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, rid: str, data: dict) -> None:
        if self.capacity == 0:
            return
        with self._lock:
            self._d[rid] = data
            self._d.move_to_end(rid)
            while len(self._d) > self.capacity:
                self._d.popitem(last=False)

    def get(self, rid: str) -> dict | None:
        with self._lock:
            return self._d.get(rid)


def _png_bytes(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 33 or data[:8] != _PNG_SIG or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _sniff(data: bytes) -> str | None:
    if data[:8] == _PNG_SIG:
        return "PNG"
    if data[:3] == b"\xff\xd8\xff":
        return "JPG"
    return None


class Engine:
    """One scene (and its ray caster, optional segmenter and panorama DB), loaded once."""

    def __init__(
        self,
        scene,
        *,
        crs: str | None = None,
        db: str | Path | None = None,
        segmenter=None,
        pano_res_deg: float = 0.25,
        working_width_px: int = 250,
        max_pixels: int = DEFAULT_SERVICE_MAX_PIXELS,
        allowed_presets=DEFAULT_ALLOWED_PRESETS,
        default_preset: str | None = None,
        results_capacity: int = 32,
    ):
        from ..search.candidates import get_preset

        if not pano_res_deg > 0:
            raise ValueError(f"pano_res_deg must be > 0, got {pano_res_deg}")
        if max_pixels < 1:
            raise ValueError(f"max_pixels must be >= 1, got {max_pixels}")
        self.scene_spec = scene
        self.crs = crs
        self.db_path = db
        self.segmenter_spec = segmenter
        self.pano_res_deg = float(pano_res_deg)
        self.working_width_px = int(working_width_px) if working_width_px else None
        self.max_pixels = int(max_pixels)
        self.presets = {name: get_preset(name) for name in allowed_presets}
        if not self.presets:
            raise ValueError("allowed_presets must name at least one search preset")
        dp = default_preset or (DEFAULT_PRESET if DEFAULT_PRESET in self.presets else next(iter(self.presets)))
        if dp not in self.presets:
            raise ValueError(f"default preset {dp!r} is not among the allowed presets {sorted(self.presets)}")
        self.default_preset = dp
        self.results = ResultStore(results_capacity)
        self.scene = None
        self.caster = None
        self.geo = None
        self.db = None
        self.segmenter = None
        self.notes: list[str] = []
        self._map_cache: dict | None = None
        self._localize_params: set[str] = set()

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Load the scene, build the BVH, open the DB / segmenter (once, at start-up)."""
        from ..demo import scene_geo
        from ..localize import localize
        from ..render import RayCaster

        spec = self.scene_spec
        if isinstance(spec, (str, Path)):
            from ..cli import load_scene

            self.scene = load_scene(str(spec), self.crs)
        elif spec is None:
            raise ValueError("the service needs a scene: a model file/folder or synthetic:PRESET[:SEED] (with --db too)")
        else:
            self.scene = spec
        self.caster = RayCaster(self.scene)
        # commit the BVH before worker threads share it
        self.caster.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]))
        self.geo = scene_geo(self.scene)
        self._localize_params = set(inspect.signature(localize).parameters)
        if self.db_path is not None:
            from ..database import PanoramaDB

            self.db = PanoramaDB.open(self.db_path)
            self.db.check_scene(self.scene, strict=True)  # rendered from this very model
            if not ({"panoramas", "db"} & self._localize_params):
                self.notes.append("localize() takes no panorama provider in this build: the DB is checked but panoramas are rendered")
        if self.segmenter_spec is not None:
            if isinstance(self.segmenter_spec, (str, Path)):
                from ..segment.onnx import OnnxSegmenter

                self.segmenter = OnnxSegmenter(self.segmenter_spec, class_set=self.scene.class_set)
            else:
                self.segmenter = self.segmenter_spec
        lo, hi = self.scene.bounds_m()
        self.bounds_xy = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        self.coverage, self.coverage_bbox = self._coverage()

    def close(self) -> None:
        if self.caster is not None:
            self.caster.close()
        if self.db is not None:
            self.db.close()

    @property
    def scene_name(self) -> str:
        return self.scene.name if self.scene is not None else str(self.scene_spec)

    @property
    def scorers(self) -> list[str]:
        return ["exact", "fast"] if "scorer" in self._localize_params else ["exact"]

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
                "panorama_db": str(self.db_path) if self.db_path is not None else None,
                "notes": list(self.notes),
            },
            "crs": sc.crs,
            "coverage": self.coverage,
            "coverage_bbox": self.coverage_bbox,
            "class_set": cs.name,
            "classes": [{"id": i, "name": n, "color": list(c)} for i, (n, c) in enumerate(zip(cs.names, cs.colors_rgb))],
            "void": VOID,
            "palettes": ["auto", "ids", "materials", "cityscapes", "ade20k"],
            "presets": [
                {"name": str(p.name), "radius_m": p.radius_m, "spacing_m": p.spacing_m, "yaw_range_deg": p.yaw_range_deg,
                 "yaw_step_deg": p.yaw_step_deg, "pitch_range_deg": p.pitch_range_deg, "roll_range_deg": p.roll_range_deg,
                 "altitude": p.altitude}
                for p in self.presets.values()
            ],
            "default_preset": str(self.default_preset),
            "scorers": self.scorers,
            "image_formats": list(IMAGE_FORMATS),
            "camera_models": list(CAMERA_MODELS),
            "segmenter": self.segmenter is not None,
            "limits": {**limits, "max_pixels": self.max_pixels, "pano_res_deg": self.pano_res_deg,
                       "working_width_px": self.working_width_px},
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
                  ("accelerometerReadings", r.accelerometerReadings, {"accelerometer", "imu"}),
                  ("headingReadings", r.headingReadings, {"heading", "magnetometer", "compass", "orientation", "imu"}))
        for name, readings, ok in groups:
            for i, rd in enumerate(readings):
                sid = rd.sensorId
                if sid is None:
                    continue
                if sid not in kinds:
                    raise _unprocessable(f"sensorReadings.{name}[{i}].sensorId {sid!r} is not among sensors "
                                         f"({', '.join(repr(k) for k in kinds)})", "unknown_sensor")
                if kinds[sid] not in ok:
                    raise _unprocessable(f"sensorReadings.{name}[{i}].sensorId {sid!r} is a {kinds[sid]!r} sensor, "
                                         f"expected one of {sorted(ok)}", "sensor_type_mismatch")

    def _preset(self, name: str | None):
        name = name or self.default_preset
        p = self.presets.get(name)
        if p is None:
            from ..search.candidates import PRESETS

            why = "is not allowed on this server" if name in PRESETS else "is unknown"
            raise _unprocessable(f"preset {name!r} {why} (allowed: {', '.join(self.presets)})", "preset_not_allowed")
        return p

    def _scorer(self, name: str | None) -> str | None:
        if name is None:
            return None
        if "scorer" not in self._localize_params and name != "exact":
            raise _unprocessable(f"scorer {name!r} is not available in this build (available: {', '.join(self.scorers)})",
                                 "scorer_unavailable")
        return name

    def outside_message(self, lat: float, lon: float) -> str:
        b = self.coverage_bbox
        return (f"prior {lat:.6f}, {lon:.6f} is outside the coverage of scene {self.scene.name!r}: "
                f"lat {b[1]:.6f}..{b[3]:.6f}, lon {b[0]:.6f}..{b[2]:.6f} (GET /v1/info has the coverage polygon)")

    def _prior(self, req, preset, warnings: list[str]):
        """(local position, (lat, lon), the reading) of the geolocation prior; 422 outside the coverage."""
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
        if g.altitude is None and preset.altitude == "prior":
            raise _unprocessable(f"preset {str(preset.name)!r} takes the camera height from the prior: give "
                                 "geolocationReadings[].altitude", "missing_altitude")
        if g.accuracy is not None and g.accuracy > preset.radius_m:
            warnings.append(f"the GNSS accuracy ({g.accuracy:g} m) exceeds the search radius of preset {str(preset.name)!r} "
                            f"({preset.radius_m:g} m): the true position may lie outside the search")
        return p, (g.latitude, g.longitude), g

    def _orientation(self, req, p_local, g) -> tuple[float, float, float, str]:
        """Grid yaw, pitch, roll (deg) of the orientation prior and where it came from."""
        from ..priors import orientation_from_gravity_heading

        r = req.sensorReadings
        conv = self.geo.grid_convergence_deg(p_local)
        heading = None
        if r.headingReadings:
            heading, hsrc = r.headingReadings[-1].heading, "headingReadings"
        elif g.heading is not None:
            heading, hsrc = g.heading, "geolocationReadings.heading"
        gravity = r.gravityReadings[-1] if r.gravityReadings else (r.accelerometerReadings[-1] if r.accelerometerReadings else None)
        if r.orientationReadings:
            o = r.orientationReadings[-1]
            yaw_true, pitch, roll, src = o.yaw, o.pitch, o.roll, "orientationReadings"
        elif gravity is not None and heading is not None:
            try:
                o = orientation_from_gravity_heading((gravity.x, gravity.y, gravity.z), heading)
            except QueryError as e:
                raise _unprocessable(f"gravity + heading prior: {e}") from None
            yaw_true, pitch, roll = o.yaw_deg, o.pitch_deg, o.roll_deg
            src = ("gravityReadings" if r.gravityReadings else "accelerometerReadings") + " + " + hsrc
        elif req.priorPoses:
            q = req.priorPoses[-1].geopose.quaternion
            try:
                yaw, pitch, roll = gp.grid_angles_from_quaternion((q.x, q.y, q.z, q.w), conv)
            except ValueError as e:
                raise _unprocessable(f"priorPoses[-1].geopose.quaternion: {e}") from None
            return float(wrap_deg(yaw)), pitch, roll, "priorPoses"
        elif heading is not None:
            yaw_true, pitch, roll, src = heading, 0.0, 0.0, hsrc
        else:
            raise _unprocessable("no orientation prior: give sensorReadings.orientationReadings[0] {yaw, pitch, roll}, "
                                 "gravityReadings + headingReadings, geolocationReadings[].heading or priorPoses",
                                 "missing_orientation")
        if not -90 <= pitch <= 90:
            raise _unprocessable(f"pitch prior {pitch} is outside [-90, 90]")
        return float(wrap_deg(yaw_true + conv)), float(pitch), float(roll), src

    def _camera(self, cam, w: int, h: int, warnings: list[str]):
        """Intrinsics at the image size and lens distortion (or None) from the OSCP params."""
        from ..query import BrownConrady, camera_from_spec

        size = cam.size
        if size is not None:
            sw, sh = int(size[0]), int(size[1])
            if (sw, sh) != (w, h):
                raise _unprocessable(f"cameraReadings[0].size says {sw}x{sh} but the image is {w}x{h}", "size_mismatch")
        pr = cam.params
        dist = None
        model = (pr.model or "").upper() if pr is not None else ""
        vals = list(pr.modelParams or []) if pr is not None else []
        try:
            if pr is not None and pr.fov_deg is not None and not vals:
                k = Intrinsics.from_fov(pr.fov_deg, w, h)
            elif not vals or model in ("", "UNKNOWN_CAMERA"):
                if vals:
                    raise _unprocessable("cameraReadings[0].params.modelParams given without a camera model "
                                         f"({', '.join(CAMERA_MODELS)})", "unsupported_camera")
                k = Intrinsics.from_fov(120.0, w, h)
                warnings.append(f"no camera intrinsics given: assuming the paper's 120° diagonal field of view at {w}x{h}")
            else:
                need = {"PINHOLE": 4, "SIMPLE_PINHOLE": 3, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}
                if model not in need:
                    raise _unprocessable(f"camera model {model!r} is not supported ({', '.join(CAMERA_MODELS)})",
                                         "unsupported_camera")
                if len(vals) != need[model]:
                    raise _unprocessable(f"camera model {model} takes {need[model]} modelParams, got {len(vals)}",
                                         "invalid_camera")
                if model in ("PINHOLE", "OPENCV"):
                    fx, fy, cx, cy = vals[:4]
                    rest = vals[4:]
                else:
                    fx = fy = vals[0]
                    cx, cy = vals[1:3]
                    rest = vals[3:]
                k = camera_from_spec(Intrinsics(fx, fy, cx, cy, w, h), w, h)
                if rest:
                    d = BrownConrady.parse(rest if model == "OPENCV" else (rest + [0.0])[:2])
                    dist = None if d.is_zero else d
        except (QueryError, ValueError) as e:
            raise _unprocessable(f"camera: {e}", "invalid_camera") from None
        fov = k.diagonal_fov_deg
        if not (_FOV_RANGE_DEG[0] <= fov <= _FOV_RANGE_DEG[1]):
            raise _unprocessable(f"camera: diagonal field of view {fov:.2f}° is outside {_FOV_RANGE_DEG[0]}..{_FOV_RANGE_DEG[1]}°",
                                 "invalid_camera")
        if not (-w <= k.cx <= 2 * w and -h <= k.cy <= 2 * h):
            raise _unprocessable(f"camera: principal point ({k.cx:g}, {k.cy:g}) is far outside the {w}x{h} image", "invalid_camera")
        return k, dist

    def _decode_image(self, cam, data: bytes):
        """Check format and size before decoding: 415 / 413; returns (format, width, height)."""
        fmt = cam.imageFormat.strip().upper()
        fmt = {"JPEG": "JPG"}.get(fmt, fmt)
        if fmt not in IMAGE_FORMATS:
            raise ServiceError(415, "unsupported_image", f"imageFormat {cam.imageFormat!r} is not supported ({', '.join(IMAGE_FORMATS)})")
        o = cam.imageOrientation
        if o is not None and (o.mirrored or float(o.rotation) % 360 != 0):
            raise _unprocessable("imageOrientation: send the image upright (rotation 0, not mirrored)", "unsupported_orientation")
        if not data:
            raise _unprocessable("cameraReadings[0].imageBytes is empty", "empty_image")
        if fmt == "GRAY8":
            if cam.size is None:
                raise _unprocessable("imageFormat GRAY8 (raw class ids) needs cameraReadings[0].size [width, height]", "missing_size")
            w, h = int(cam.size[0]), int(cam.size[1])
            if w < 1 or h < 1:
                raise _unprocessable(f"size {w}x{h} must be at least 1x1", "invalid_size")
            if w * h > self.max_pixels:
                raise ServiceError(413, "image_too_large", f"image is {w}x{h} = {w * h / 1e6:.1f} MP, over the limit of "
                                   f"{self.max_pixels / 1e6:.1f} MP")
            if len(data) != w * h:
                raise _unprocessable(f"GRAY8 image of {w}x{h} needs {w * h} bytes, got {len(data)}", "size_mismatch")
            return fmt, w, h
        sniffed = _sniff(data)
        if sniffed is None:
            raise ServiceError(415, "unsupported_image", f"imageBytes are not a {fmt} image (nor PNG or JPEG)")
        if sniffed != fmt:
            raise ServiceError(415, "unsupported_image", f"imageFormat says {fmt} but imageBytes hold a {sniffed} image")
        if sniffed == "PNG":
            size = _png_size(data)
            if size is None:
                raise _unprocessable("imageBytes: PNG without a valid IHDR header (truncated or corrupt)", "corrupt_image")
            w, h = size
        else:
            from PIL import Image, UnidentifiedImageError

            try:
                with Image.open(io.BytesIO(data)) as im:
                    w, h = im.size
            except Image.DecompressionBombError:
                raise ServiceError(413, "image_too_large", f"image is over the limit of {self.max_pixels / 1e6:.1f} MP") from None
            except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
                raise _unprocessable(f"imageBytes: cannot read the JPEG header: {e}", "corrupt_image") from None
        if w * h > self.max_pixels:
            raise ServiceError(413, "image_too_large", f"image is {w}x{h} = {w * h / 1e6:.1f} MP, over the limit of "
                               f"{self.max_pixels / 1e6:.1f} MP (refused before decoding)")
        if w < 1 or h < 1:
            raise _unprocessable(f"image is {w}x{h}", "corrupt_image")
        return fmt, w, h

    def prepare(self, req, image_bytes: bytes | None = None) -> Prepared:
        """Validate a GeoPoseRequest and decode its image: localize()'s inputs, or ServiceError."""
        from ..query import labels_from_array, load_query, undistort_labels

        t0 = time.perf_counter()
        rid = req.id or uuid.uuid4().hex
        warnings: list[str] = []
        self._check_sensor_ids(req)
        preset = self._preset(req.preset)
        scorer = self._scorer(req.scorer)
        cams = req.sensorReadings.cameraReadings
        if len(cams) != 1:
            raise _unprocessable(f"give exactly one camera reading (sensorReadings.cameraReadings), got {len(cams)}",
                                 "camera_readings")
        cam = cams[0]
        p_local, latlon, g = self._prior(req, preset, warnings)
        yaw, pitch, roll, osrc = self._orientation(req, p_local, g)
        prior = Pose((float(p_local[0]), float(p_local[1]), float(p_local[2])), yaw, pitch, roll)
        if image_bytes is None:
            try:
                data = base64.b64decode(cam.imageBytes, validate=True)
            except (binascii.Error, ValueError):
                raise _unprocessable("cameraReadings[0].imageBytes is not valid base64", "invalid_base64") from None
        else:
            data = image_bytes
        fmt, w, h = self._decode_image(cam, data)
        if min(w, h) < _MIN_SIDE_PX or max(w / h, h / w) > _MAX_ASPECT:
            raise _unprocessable(f"image is {w}x{h}: needs at least {_MIN_SIDE_PX} px a side and an aspect ratio within 1:{_MAX_ASPECT:g}",
                                 "unsupported_size")
        k, dist = self._camera(cam, w, h, warnings)
        cs = self.scene.class_set
        try:
            if req.image_kind == "photo":
                if self.segmenter is None:
                    raise _unprocessable("image_kind 'photo' needs a server started with --segmenter MODEL.onnx", "no_segmenter")
                from ..segment.onnx import read_photo

                bio = io.BytesIO(data)
                bio.name = "cameraReadings[0].imageBytes"
                rgb = read_photo(bio, self.max_pixels)
                labels = self.segmenter.segment(rgb, rectify_with=(k, pitch, roll))
                if dist is not None:
                    labels = undistort_labels(labels, k, dist)
            elif fmt == "GRAY8":
                labels = labels_from_array(np.frombuffer(data, np.uint8).reshape(h, w), cs).astype(np.uint8)
                if dist is not None:
                    labels = undistort_labels(labels, k, dist)
            else:
                bio = io.BytesIO(data)
                bio.name = "cameraReadings[0].imageBytes"
                q = load_query(bio, palette=req.palette, unknown=req.unknown, camera_spec=k, exif=False,
                               distortion=dist, class_set=cs, max_pixels=self.max_pixels)
                labels, k = q.labels, q.intrinsics
                warnings.extend(q.warnings)
        except (QueryError, ValueError) as e:
            raise _unprocessable(str(e), "invalid_image") from None
        labels = np.ascontiguousarray(labels, dtype=np.uint8)
        return Prepared(
            request_id=rid, labels=labels, intrinsics=k, prior=prior, prior_latlon=latlon, prior_source=osrc,
            preset=preset, scorer=scorer, working_width_px=req.working_width_px or self.working_width_px,
            visualize=bool(req.visualize), warnings=warnings, decode_s=time.perf_counter() - t0,
        )

    # -- localize -------------------------------------------------------------------------------
    def localize(self, prep: Prepared, cancel: threading.Event | None = None, deadline: float | None = None):
        from ..localize import LocalizeError, localize

        def progress(done: int, total: int) -> None:
            if (cancel is not None and cancel.is_set()) or (deadline is not None and time.monotonic() > deadline):
                raise Cancelled()

        kw = dict(geo=self.geo, working_width_px=prep.working_width_px, pano_res_deg=self.pano_res_deg, progress=progress)
        if prep.scorer is not None and "scorer" in self._localize_params:
            kw["scorer"] = prep.scorer
        if self.db is not None:
            from ..database import candidates_from_db

            kw["panoramas"] = self.db
            kw["candidates"] = candidates_from_db(self.db, prep.prior, prep.preset)
        progress(0, 0)
        try:
            return localize(self.caster, prep.labels, prep.intrinsics, prep.prior, prep.preset, **kw)
        except (LocalizeError, QueryError) as e:
            raise _unprocessable(str(e), "cannot_localize") from None

    def response(self, prep: Prepared, res, timing: dict[str, float]) -> dict:
        """The GeoPose response (a dict shaped as schemas.GeoPoseResponse)."""
        pose = res.pose
        conv = self.geo.grid_convergence_deg(pose.position_m) if self.geo is not None else None
        q, q_gl = gp.geopose_quaternions(pose.world_from_camera, conv or 0.0)
        lat, lon, h = res.latlon_h if res.latlon_h else (None, None, float(res.position_model_m[2]))
        acc = gp.likelihood_spread(res.search)
        if getattr(res, "uncertainty", None) is not None:  # the posterior's (semvps.uncertainty), calibrated
            acc.update(horizontal_m=res.uncertainty.horizontal_accuracy_m, yaw_deg=res.uncertainty.yaw_accuracy_deg,
                       method="posterior (likelihood^beta x GNSS prior), semvps.uncertainty")
        geopose = None
        if lat is not None and res.status != "failed":
            geopose = {"position": {"lat": lat, "lon": lon, "h": h},
                       "quaternion": dict(zip("xyzw", q))}
        t = {k: float(v) for k, v in res.timing_s.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        t["localize_s"] = t.pop("total_s", 0.0)
        t.update(timing)
        t["decode_s"] = prep.decode_s
        s = res.scores
        pr = prep.prior
        return {
            "id": prep.request_id,
            "timestamp": int(time.time() * 1000),
            "type": "geopose",
            "geopose": geopose,
            "accuracy": {"position": acc["horizontal_m"], "orientation": acc["yaw_deg"], **acc},
            "status": res.status,
            "reason": res.reason,
            "scores": {k: float(s[k]) for k in ("dice", "jaccard", "bf", "likelihood")},
            "disagreement": float(res.disagreement),
            "candidates_evaluated": int(res.candidates_evaluated),
            "positions_evaluated": int(len(res.search.candidates.positions_m)),
            "preset": str(prep.preset.name),
            "scorer": prep.scorer or "exact",
            "working_size_px": [int(v) for v in res.working_size_px],
            "timing_s": t,
            "pose": {
                "lat": lat, "lon": lon, "h": h,
                "yaw_deg": float(pose.yaw_deg), "pitch_deg": float(pose.pitch_deg), "roll_deg": float(pose.roll_deg),
                "yaw_true_deg": float(wrap_deg(pose.yaw_deg - conv)) if conv is not None else None,
                "grid_convergence_deg": conv,
                "position_model": [float(v) for v in res.position_model_m],
                "position_local": [float(v) for v in pose.position_m],
                "crs": res.crs,
                "height_datum": HEIGHT_DATUM,
                "quaternion_frame": gp.QUATERNION_FRAME,
                "quaternion_opengl": dict(zip("xyzw", q_gl)),
            },
            "prior": {
                "lat": prep.prior_latlon[0] if prep.prior_latlon else None,
                "lon": prep.prior_latlon[1] if prep.prior_latlon else None,
                "position_local": [float(v) for v in pr.position_m],
                "yaw_deg": float(pr.yaw_deg), "pitch_deg": float(pr.pitch_deg), "roll_deg": float(pr.roll_deg),
                "source": prep.prior_source,
            },
            "warnings": list(prep.warnings),
            "result_id": None,
            "result_url": None,
        }

    def visualize(self, prep: Prepared, res, response: dict) -> str:
        """Keep the images and the likelihood grid of a result for GET /v1/results/{id}."""
        from ..query import resample_labels_nearest
        from ..viz import disagreement_rgb

        cs = self.scene.class_set
        q = getattr(res, "query_labels", None)
        cand = getattr(res, "best_labels", None)
        if q is None or cand is None:
            kk = getattr(res, "intrinsics", None)
            if kk is None:
                k = prep.intrinsics
                kk = k.scaled(res.working_size_px[0] / k.width)
            q = resample_labels_nearest(prep.labels, kk.width, kk.height)
            cand = self.caster.perspective(res.pose, kk).labels
        c = res.search.candidates
        vals = res.search.position_likelihood()
        rid = uuid.uuid4().hex
        pngs = {"query": _png_bytes(cs.colorize(q)), "candidate": _png_bytes(cs.colorize(cand)),
                "disagreement": _png_bytes(disagreement_rgb(q, cand))}
        data = {
            "id": rid,
            "response": response,
            "png": pngs,
            "heatmap": {"grid_ij": np.asarray(c.grid_ij).astype(int).tolist(), "spacing_m": float(c.spacing_m),
                        "values": [float(v) for v in vals], "best_index": int(res.search.best_position_index),
                        "label": "likelihood (eq. 20), best over rotations"},
            "candidates": {"positions_local": np.round(np.asarray(c.positions_m)[:, :2], 3).tolist(),
                           "values": [float(v) for v in vals], "radius_m": float(prep.preset.radius_m)},
        }
        self.results.put(rid, data)
        return rid

    def result_json(self, rid: str) -> dict | None:
        d = self.results.get(rid)
        if d is None:
            return None
        images = {k: "data:image/png;base64," + base64.b64encode(v).decode("ascii") for k, v in d["png"].items()}
        return {"id": d["id"], "response": d["response"], "images": images, "heatmap": d["heatmap"], "candidates": d["candidates"]}

    def result_png(self, rid: str, name: str) -> bytes | None:
        d = self.results.get(rid)
        if d is None:
            return None
        return d["png"].get(name)
