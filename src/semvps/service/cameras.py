"""A request's camera: intrinsics at the image size and lens distortion from the OSCP camera
parameters (COLMAP models), each field checked against what a phone lens can be (422
naming the field otherwise)."""

from __future__ import annotations

import math

import numpy as np

from ..camera import Intrinsics
from ..query import QueryError
from .errors import ServiceError, unprocessable as _unprocessable

__all__ = ["CAMERA_MODELS", "DISTORTION_RANGES", "camera_from_request"]

CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "UNKNOWN_CAMERA")
_FOV_RANGE_DEG = (1.0, 175.0)
#: Physical ranges of lens parameters (OpenCV / COLMAP order); beyond them no phone lens lies.
DISTORTION_RANGES = {"k1": 2.0, "k2": 5.0, "p1": 0.1, "p2": 0.1}
_PIXEL_ASPECT = (1 / 3, 3.0)


def camera_from_request(cam, w: int, h: int, warnings: list[str]):
    """Intrinsics at the image size and lens distortion (or None) from the OSCP params."""
    from ..query import BrownConrady, camera_from_spec

    size = cam.size
    if size is not None and not (size[0] == 0 and size[1] == 0):
        sw, sh = int(size[0]), int(size[1])
        if (sw, sh) != (w, h):
            raise _unprocessable(f"cameraReadings[0].size says {sw}x{sh} but the image is {w}x{h}", "size_mismatch")
    pr = cam.params
    dist = None
    model = (pr.model or "").upper() if pr is not None else ""
    vals = list(pr.modelParams or []) if pr is not None else []
    field_ = "cameraReadings[0].params.modelParams"
    try:
        if pr is not None and pr.fov_deg is not None and not vals:
            k = Intrinsics.from_fov(pr.fov_deg, w, h)
        elif not vals or model in ("", "UNKNOWN_CAMERA", "UNKNOWN"):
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
                names = ["k1", "k2", "p1", "p2"]
            else:
                fx = fy = vals[0]
                cx, cy = vals[1:3]
                rest = vals[3:]
                names = ["k1", "k2"]
            for i, f in ((0, fx), (1, fy)):
                if not f > 0:
                    raise _unprocessable(f"{field_}[{i}] (focal length) = {f:g} px must be > 0", "invalid_camera")
            if not _PIXEL_ASPECT[0] <= fy / fx <= _PIXEL_ASPECT[1]:
                raise _unprocessable(f"{field_}[1] (fy) = {fy:g} px against fx = {fx:g} px: a pixel aspect of "
                                     f"{fy / fx:.3g} is outside the physical {_PIXEL_ASPECT[0]:.2f}..{_PIXEL_ASPECT[1]:g}",
                                     "invalid_camera")
            for j, (nm, v) in enumerate(zip(names, rest)):
                lim = DISTORTION_RANGES[nm]
                if not -lim <= v <= lim:
                    raise _unprocessable(f"{field_}[{len(vals) - len(rest) + j}] ({nm}) = {v:g} is outside the "
                                         f"physical range [-{lim:g}, {lim:g}] of a phone lens", "invalid_camera")
            k = camera_from_spec(Intrinsics(fx, fy, cx, cy, w, h), w, h)
            if rest:
                d = BrownConrady.parse(rest if model == "OPENCV" else (rest + [0.0])[:2])
                dist = None if d.is_zero else d
                if dist is not None:
                    _check_monotonic(dist, k, field_)
    except (QueryError, ValueError) as e:
        if isinstance(e, ServiceError):
            raise
        raise _unprocessable(f"camera: {e}", "invalid_camera") from None
    fov = k.diagonal_fov_deg
    if not (_FOV_RANGE_DEG[0] <= fov <= _FOV_RANGE_DEG[1]):
        raise _unprocessable(f"camera: diagonal field of view {fov:.2f}° is outside {_FOV_RANGE_DEG[0]}..{_FOV_RANGE_DEG[1]}°",
                             "invalid_camera")
    if not (-w <= k.cx <= 2 * w and -h <= k.cy <= 2 * h):
        raise _unprocessable(f"camera: principal point ({k.cx:g}, {k.cy:g}) is far outside the {w}x{h} image", "invalid_camera")
    return k, dist


def _check_monotonic(dist, k: Intrinsics, field_: str) -> None:
    """Radial distortion must map the image's radius one-to-one (d r_d / d r > 0 out to the corners)."""
    x = max(k.cx, k.width - k.cx) / k.fx
    y = max(k.cy, k.height - k.cy) / k.fy
    r = np.linspace(0.0, math.hypot(x, y), 256)
    r2 = r * r
    d = 1 + 3 * dist.k1 * r2 + 5 * dist.k2 * r2 * r2 + 7 * dist.k3 * r2 * r2 * r2
    if np.any(d <= 0):
        rr = float(r[np.argmax(d <= 0)])
        raise _unprocessable(f"{field_} (k1 = {dist.k1:g}, k2 = {dist.k2:g}): the radial distortion folds back at "
                             f"{rr:.2f} focal lengths from the centre, inside the image: no physical lens", "invalid_camera")
