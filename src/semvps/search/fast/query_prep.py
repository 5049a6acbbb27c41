"""The query side of the fast scorer: input checks, boundary/within-threshold class bits,
camera rotations and the rays' panorama cells (everything no candidate changes).

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from ...camera import Intrinsics
from ...classes import VOID
from ...frames import azimuth_elevation_from_dirs, world_from_camera_rotation
from ...metrics import _edge_boundary, _max_sq_below, default_bf_threshold_px

#: Largest class count the fast scorer handles (class bits in one uint64).
MAX_CLASSES = 64


def _check_inputs(query, intrinsics: Intrinsics, n_classes: int) -> np.ndarray:
    q = np.asarray(query)
    if q.ndim != 2 or q.dtype.kind not in "iu":
        raise ValueError(f"query must be a 2-D integer label image, got shape {q.shape} dtype {q.dtype}")
    if q.shape != intrinsics.size:
        raise ValueError(f"query is {q.shape[1]}x{q.shape[0]} but the camera is {intrinsics.width}x{intrinsics.height}")
    if isinstance(n_classes, bool) or not isinstance(n_classes, (int, np.integer)) or not 1 <= int(n_classes) <= MAX_CLASSES:
        raise ValueError(f"the fast scorer handles 1..{MAX_CLASSES} classes, got n_classes={n_classes!r}")
    if q.size and (int(q.min()) < 0 or int(q.max()) > 255):
        raise ValueError("query has labels outside 0..255")
    q = q.astype(np.uint8)
    bad = np.setdiff1d(np.unique(q), np.r_[np.arange(int(n_classes)), VOID])
    if bad.size:
        raise ValueError(f"query has labels {bad.tolist()} outside 0..{int(n_classes) - 1} and VOID ({VOID})")
    return q


def _within_bits(q: np.ndarray, n: int, m_max: int) -> np.ndarray:
    """(H*W,) class bits: bit k set where a pixel lies at distance < threshold (d² <= m_max)
    of the query's class-k boundary (the exact scorer's rule: 4-neighbour class change, void
    excluded, Euclidean pixel distance)."""
    import cv2

    h, w = q.shape
    dtype = _bit_dtype(n)
    out = np.zeros(h * w, dtype)
    if m_max < 0:
        return out
    bnd = _edge_boundary(q)
    r = math.isqrt(m_max)
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    kernel = (dy * dy + dx * dx <= m_max).astype(np.uint8)
    for k in np.unique(q[bnd]).tolist():
        b = (bnd & (q == k)).astype(np.uint8)
        d = cv2.dilate(b, kernel) if r > 0 else b
        out[d.ravel().astype(bool)] |= dtype(1) << dtype(k)
    return out


def _bit_dtype(n: int):
    return np.uint8 if n <= 8 else np.uint16 if n <= 16 else np.uint32 if n <= 32 else np.uint64


@functools.lru_cache(maxsize=16)
def camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """``intrinsics.rays_in_camera()`` (H, W, 3), computed once per camera (read-only): every
    search and refinement of a working-size query shares it."""
    r = intrinsics.rays_in_camera()
    r.setflags(write=False)
    return r


def _rounded_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The rotation exactly as :func:`semvps.projection.perspective_lut` keys and rebuilds it."""
    return np.round(world_from_camera_rotation(yaw_deg, pitch_deg, roll_deg), 9) + 0.0


class _PreparedQuery:
    """Everything about the query that no candidate changes: counts, boundary, D_q bits, rays."""

    def __init__(self, query: np.ndarray, intrinsics: Intrinsics, n_classes: int, threshold_px: float | None):
        q = np.ascontiguousarray(query)
        h, w = q.shape
        self.q = q
        self.shape = (h, w)
        self.n = n = n_classes
        self.intrinsics = intrinsics
        self.valid = q != VOID
        self.valid_flat = self.valid.ravel()
        self.nq = np.bincount(q[self.valid].astype(np.intp), minlength=n)[:n].astype(np.float64)
        bnd = _edge_boundary(q)
        self.b_idx = np.flatnonzero(bnd)
        self.b_cls = q.ravel()[self.b_idx].astype(np.intp)
        self.bq = np.bincount(self.b_cls, minlength=n)[:n].astype(np.float64)
        self.threshold_px = default_bf_threshold_px(h, w) if threshold_px is None else float(threshold_px)
        self.m_max = _max_sq_below(self.threshold_px, (h - 1) ** 2 + (w - 1) ** 2)
        self.within = _within_bits(q, n, self.m_max)
        self.f_px = 0.5 * (intrinsics.fx + intrinsics.fy)
        self._rays = None
        self._rays32 = None
        self._rot: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._idx: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def indices(self, rot, H: int) -> tuple[np.ndarray, np.ndarray]:
        """Cached :func:`_level_indices` of a rotation returned by :meth:`rotation`."""
        key = (id(rot[1]), H)
        hit = self._idx.get(key)
        if hit is None:
            hit = self._idx[key] = _level_indices(rot[1], rot[2], H, 2 * H)
        return hit

    def rotation(self, yaw_deg: float, pitch_deg: float, roll_deg: float, precise: bool = True):
        """(R, az, el) of every pixel ray for a camera rotation.

        ``precise``: float64, the same expressions as the exact lookup (PerspectiveLUT), for
        the exact re-ranking and :func:`scan_yaws`; otherwise float32 (the fast levels: an
        angle off by ~1e-5° moves a ray to the neighbouring cell only at a cell border).
        """
        key = (round(float(yaw_deg), 9), round(float(pitch_deg), 9), round(float(roll_deg), 9), bool(precise))
        hit = self._rot.get(key)
        if hit is None:
            R = _rounded_rotation(*key[:3])
            if precise:
                if self._rays is None:
                    self._rays = camera_rays(self.intrinsics)
                az, el = azimuth_elevation_from_dirs(self._rays @ R.T)  # as equirect_coords_from_dirs
                hit = (R, az.ravel(), el.ravel())
            else:
                if self._rays32 is None:
                    self._rays32 = camera_rays(self.intrinsics).reshape(-1, 3).astype(np.float32)
                d = self._rays32 @ R.T.astype(np.float32)
                az = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
                el = np.degrees(np.arcsin(np.clip(d[:, 2], -1.0, 1.0)))
                hit = (R, az, el)
            self._rot[key] = hit
        return hit


def _level_indices(az: np.ndarray, el: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest panorama cell of each ray: PerspectiveLUT's row_index / col_index."""
    rows = (90.0 - el) * H / 180.0 - 0.5
    x = (az + 180.0) * W / 360.0  # in [0, W] for az in [-180, 180]: np.mod(x, W) only maps W to 0
    cols = np.where(x >= W, x - W, x) - 0.5
    ri = np.clip(np.floor(rows + 0.5), 0, H - 1).astype(np.int64)
    ci = np.floor(cols + 0.5).astype(np.int64)
    ci[ci >= W] -= W
    return ri, ci


def shifted_flat_index(az: np.ndarray, el: np.ndarray, H: int, W: int, shift_cols: int) -> np.ndarray:
    """Flat panorama index of each ray after a yaw of ``shift_cols`` whole columns (exact lookup)."""
    ri, ci = _level_indices(az, el, H, W)
    return ri * W + np.mod(ci + int(shift_cols), W)
