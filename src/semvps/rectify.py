"""Image rectification / de-rectification (paper §3.7, eq. 6-8).

Rectification turns the image of a camera with pitch and roll (known roughly from the IMU)
into the image a *level* camera (pitch 0, roll 0, same yaw, same position) would take:
horizon correction (roll) and keystone correction (pitch) in one homography

    H = K_out · R · K⁻¹,   R = world_from_camera(y, 0, 0)ᵀ · world_from_camera(y, p, r),

which maps the tilted camera's pixels to the level camera's (R takes tilted-camera
coordinates to level-camera coordinates; it does not depend on the yaw y). Pixels are in
the project's convention (pixel centres at +0.5, :mod:`semvps.camera`). The warps are done
ray by ray (cv2.remap), so rays behind the other camera never fold back into the image:
pixels with no source are VOID (255) in label images, 0 in photos.

De-rectification is the inverse warp: after segmenting the rectified photo, the labels go
back to the photo's own pixels, where they are matched with the renders (paper eq. 8).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .camera import Intrinsics
from .classes import MATERIALS, VOID
from .frames import world_from_camera_rotation
from .query import QueryError


def _check_angles(pitch_deg: float, roll_deg: float) -> tuple[float, float]:
    try:
        p, r = float(pitch_deg), float(roll_deg)
    except (TypeError, ValueError):
        raise QueryError(f"pitch/roll must be numbers, got pitch={pitch_deg!r}, roll={roll_deg!r}") from None
    if not (math.isfinite(p) and math.isfinite(r)):
        raise QueryError(f"pitch/roll must be finite, got pitch={p}, roll={r}")
    if not -90.0 <= p <= 90.0:
        raise QueryError(f"pitch_deg must be in [-90, 90], got {p}")
    if not -180.0 <= r <= 180.0:
        raise QueryError(f"roll_deg must be in [-180, 180], got {r}")
    return p, r


def level_from_camera(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R (3x3): coordinates in the tilted camera's frame -> the level camera's frame."""
    p, r = _check_angles(pitch_deg, roll_deg)
    return world_from_camera_rotation(0.0, 0.0, 0.0).T @ world_from_camera_rotation(0.0, p, r)


def rectification_homography(intrinsics: Intrinsics, pitch_deg: float, roll_deg: float,
                             out_intrinsics: Intrinsics | None = None) -> np.ndarray:
    """H = K_out · R · K⁻¹: tilted-camera pixel (u, v, 1) -> rectified pixel (homogeneous)."""
    ko = out_intrinsics or intrinsics
    return ko.K @ level_from_camera(pitch_deg, roll_deg) @ np.linalg.inv(intrinsics.K)


def rectified_intrinsics(intrinsics: Intrinsics, pitch_deg: float, roll_deg: float,
                         max_scale: float = 2.0, max_elevation_deg: float = 80.0) -> Intrinsics:
    """A level camera with the same focal lengths whose image holds the whole tilted image.

    Same ``fx``/``fy``; size and principal point chosen so that the tilted image's border
    (up to ``max_elevation_deg`` from the level camera's axis plane) fits, at most
    ``max_scale`` times the input's width and height (kept around where the tilted image's
    centre lands). A level camera with a shifted principal point is still level: its
    horizon is the row ``cy``.
    """
    R = level_from_camera(pitch_deg, roll_deg)
    w, h = intrinsics.width, intrinsics.height
    n = 64
    t = (np.arange(n) + 0.5) / n
    us = np.concatenate([t * w, np.full(n, w), t[::-1] * w, np.zeros(n)])
    vs = np.concatenate([np.zeros(n), t * h, np.full(n, h), t[::-1] * h])
    rays = intrinsics.rays_in_camera(us, vs) @ R.T
    lim = math.cos(math.radians(max_elevation_deg))
    ok = rays[:, 2] > lim
    u, v, _ = intrinsics.project(rays[ok])
    c = R @ np.array([0.0, 0.0, 1.0])
    if c[2] <= 1e-9:
        raise QueryError(f"camera with pitch {pitch_deg}° roll {roll_deg}° looks away from any level view")
    uc, vc, _ = intrinsics.project(c)
    half_w, half_h = max_scale * w / 2.0, max_scale * h / 2.0
    if u.size == 0:
        return intrinsics
    umin, umax = max(float(np.min(u)), uc - half_w), min(float(np.max(u)), uc + half_w)
    vmin, vmax = max(float(np.min(v)), vc - half_h), min(float(np.max(v)), vc + half_h)
    umin, vmin = math.floor(umin + 1e-6), math.floor(vmin + 1e-6)
    width, height = max(1, math.ceil(umax - 1e-6) - umin), max(1, math.ceil(vmax - 1e-6) - vmin)
    return Intrinsics(intrinsics.fx, intrinsics.fy, intrinsics.cx - umin, intrinsics.cy - vmin, width, height)


def _warp(src: np.ndarray, k_src: Intrinsics, k_dst: Intrinsics, dst_from_src: np.ndarray,
          interpolation: str | None, fill) -> tuple[np.ndarray, np.ndarray]:
    """Warp ``src`` (camera k_src) to the camera k_dst rotated by ``dst_from_src``; returns
    the image and the mask of destination pixels that have a source."""
    import cv2

    img = np.asarray(src)
    if img.shape[:2] != (k_src.height, k_src.width):
        raise QueryError(f"camera is {k_src.width}x{k_src.height} but the image is {img.shape[1]}x{img.shape[0]}")
    if interpolation is None:
        interpolation = "nearest" if img.ndim == 2 else "linear"
    flags = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR}
    if interpolation not in flags:
        raise QueryError(f"interpolation must be 'nearest' or 'linear', got {interpolation!r}")
    if fill is None:
        fill = VOID if img.ndim == 2 else 0
    H, W = k_dst.height, k_dst.width
    mx = np.empty((H, W), np.float32)
    my = np.empty((H, W), np.float32)
    inside = np.empty((H, W), bool)
    far = -10.0 * max(k_src.width, k_src.height)
    x = (np.arange(W) + 0.5 - k_dst.cx) / k_dst.fx
    step = max(1, (1 << 20) // max(W, 1))  # about a million pixels per block
    for r0 in range(0, H, step):
        y = (np.arange(r0, min(H, r0 + step)) + 0.5 - k_dst.cy) / k_dst.fy
        d = np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((1, 1))), axis=-1)
        rays = d @ dst_from_src  # R^T applied to each (unnormalised) ray
        z = rays[..., 2]
        front = z > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k_src.fx * rays[..., 0] / z + k_src.cx
            v = k_src.fy * rays[..., 1] / z + k_src.cy
        rows = slice(r0, r0 + y.size)
        inside[rows] = front & (u >= 0) & (u < k_src.width) & (v >= 0) & (v < k_src.height)
        mx[rows] = np.clip(np.where(front & np.isfinite(u), u - 0.5, far), far, -far)
        my[rows] = np.clip(np.where(front & np.isfinite(v), v - 0.5, far), far, -far)
    # replicate, not the fill, at the border: linear interpolation must not blend the fill into
    # edge pixels (outside pixels are set to the fill below)
    out = cv2.remap(img, mx, my, flags[interpolation], borderMode=cv2.BORDER_REPLICATE)
    out[~inside] = fill
    return out, inside


def rectify(image: np.ndarray, intrinsics: Intrinsics, pitch_deg: float, roll_deg: float,
            interpolation: str | None = None, out_intrinsics: Intrinsics | None = None,
            fill=None) -> tuple[np.ndarray, np.ndarray]:
    """Rectify an image taken with ``pitch_deg``/``roll_deg`` to a level camera (eq. 6).

    ``interpolation``: ``"nearest"`` (default for 2-D label images) or ``"linear"``
    (default for photos, (H, W, C)). ``out_intrinsics``: the level camera (default: the same
    ``intrinsics``; see :func:`rectified_intrinsics` for one that keeps the whole image).
    Returns the rectified image and H (tilted pixel -> rectified pixel, :func:`rectification_homography`).
    """
    ko = out_intrinsics or intrinsics
    R = level_from_camera(pitch_deg, roll_deg)
    out, _ = _warp(image, intrinsics, ko, R, interpolation, fill)
    return out, rectification_homography(intrinsics, pitch_deg, roll_deg, ko)


def rectify_with_mask(image, intrinsics, pitch_deg, roll_deg, interpolation=None, out_intrinsics=None, fill=None):
    """:func:`rectify` plus the mask of rectified pixels that come from inside the image."""
    ko = out_intrinsics or intrinsics
    return _warp(image, intrinsics, ko, level_from_camera(pitch_deg, roll_deg), interpolation, fill)


def derectify(labels: np.ndarray, intrinsics: Intrinsics, pitch_deg: float, roll_deg: float,
              rect_intrinsics: Intrinsics | None = None, interpolation: str | None = None, fill=None) -> np.ndarray:
    """The inverse of :func:`rectify` (eq. 8): an image in the level camera
    ``rect_intrinsics`` (default ``intrinsics``) back to the tilted camera's pixels.
    Label images use nearest neighbour; pixels with no source become VOID."""
    kr = rect_intrinsics or intrinsics
    R = level_from_camera(pitch_deg, roll_deg)
    out, _ = _warp(labels, kr, intrinsics, R.T, interpolation, fill)
    return out


# --- the paper's Fig. 4, synthetic -------------------------------------------------------


def _street_labels(k: Intrinsics, pitch_deg: float, roll_deg: float, eye_m: float = 1.6) -> np.ndarray:
    """Material labels a camera at (0, 0, eye) looking north with pitch/roll sees in a
    street canyon: facades at x = ±8 m (40 m high, windows on a 4 m x 3.5 m grid, metal
    roof band), ground (others), sky."""
    rays = k.rays_in_camera() @ world_from_camera_rotation(0.0, pitch_deg, roll_deg).T
    dx, dy, dz = rays[..., 0], rays[..., 1], rays[..., 2]
    out = np.full(dx.shape, 0, np.uint8)  # sky
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.where(np.abs(dx) > 1e-9, 8.0 / np.abs(dx), np.inf)
        t_ground = np.where(dz < -1e-9, -eye_m / dz, np.inf)
    z_wall = eye_m + t_wall * dz
    y_wall = t_wall * dy
    wall = (t_wall < t_ground) & (z_wall >= 0) & (z_wall <= 40.0) & np.isfinite(t_wall)
    ground = (t_ground <= t_wall) & np.isfinite(t_ground)
    win = ((np.mod(y_wall, 4.0) > 1.0) & (np.mod(y_wall, 4.0) < 3.0) &
           (np.mod(z_wall, 3.5) > 1.0) & (np.mod(z_wall, 3.5) < 2.8) & (z_wall > 3.0) & (z_wall < 37.0))
    out[wall] = 1  # stone
    out[wall & win] = 2  # glass
    out[wall & (z_wall > 37.0)] = 3  # metal roof band
    out[ground] = 5  # others
    return out


def rectify_example(out_png: str | Path, pitch_deg: float = 45.0, roll_deg: float = 0.0,
                    width: int = 400, height: int = 300) -> Path:
    """Write a Fig. 4-like PNG: a synthetic street photographed with ``pitch_deg`` (left)
    and its rectification (right, level camera with the same focal length on a canvas that
    holds the image: facade edges become vertical, the horizon a row). Returns the path."""
    from PIL import Image

    k = Intrinsics.from_fov(120.0, width, height)
    labels = _street_labels(k, pitch_deg, roll_deg)
    ko = rectified_intrinsics(k, pitch_deg, roll_deg)
    rect, _ = rectify(labels, k, pitch_deg, roll_deg, out_intrinsics=ko)
    left, right = MATERIALS.colorize(labels), MATERIALS.colorize(rect)
    right[rect == VOID] = (128, 128, 128)
    hr = max(left.shape[0], right.shape[0])
    gap = 12
    canvas = np.full((hr, left.shape[1] + gap + right.shape[1], 3), 255, np.uint8)
    canvas[: left.shape[0], : left.shape[1]] = left
    canvas[: right.shape[0], left.shape[1] + gap:] = right
    row = int(round(ko.cy - 0.5))
    if 0 <= row < right.shape[0]:
        canvas[row, left.shape[1] + gap:] = (255, 0, 0)  # the level camera's horizon
    p = Path(out_png)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp.png")
    Image.fromarray(canvas).save(tmp)
    tmp.replace(p)
    return p
