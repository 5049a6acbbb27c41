"""A GeoPoseRequest -> :meth:`semvps.api.Localizer.localize`'s inputs (:class:`Prepared`): the
sensor ids, the position prior (GNSS or the timed ``priorPoses``' prediction), the orientation
(quaternion, gravity + magnetometer, heading), the image header (format, size, memory) and the
decoded labels.  :class:`RequestParser` is the part of :class:`semvps.service.engine.Engine`
that reads requests; every input problem is a :class:`ServiceError` naming the field.
"""

from __future__ import annotations

import base64
import binascii
import io
import time
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..api import Config, Prior
from ..camera import Intrinsics
from ..frames import Pose, wrap_deg
from ..geo import GeoError
from ..localize import LocalizeError
from ..query import QueryError
from ..search.region import RegionError
from . import geopose as gp
from . import imaging as im
from .cameras import camera_from_request
from .errors import ServiceError, unprocessable as _unprocessable
from .sensors import MAGNETOMETER_YAW_ACCURACY_DEG, SensorError, tilt_compensated_heading_deg

if TYPE_CHECKING:
    from .engine import ServedVersion

__all__ = ["IMAGE_FORMATS", "MAX_DOWNSCALE", "Prepared", "RequestParser"]

#: The largest image worth decoding is this many times the working width on its long side:
#: the per-request memory budget is what such an image costs (see :func:`semvps.service.engine.request_budget_bytes`).
MAX_DOWNSCALE = 16
IMAGE_FORMATS = ("PNG", "JPG", "GRAY8", "RGBA32")
_MIN_SIDE_PX = 8
_MAX_ASPECT = 5.0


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


def _accuracy(v: float | None) -> float | None:
    """A stated accuracy: 0 or absent (None) = not stated (OSCP clients send 0.0 for "unknown")."""
    return None if v is None or v == 0 else float(v)


class RequestParser:
    """Request -> :class:`Prepared` (a mixin of the engine: it reads the served scene, geo frame,
    configurations, limits and memory budget)."""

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
