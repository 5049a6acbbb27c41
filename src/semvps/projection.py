"""Panorama projections: equirectangular <-> perspective (gnomonic) and cube <-> equirectangular.

Paper §3.2-3.4: the labelled model is rendered as six 90° cube faces per position, the
cube is turned into an equirectangular panorama through a precomputed lookup table, and
perspective images of any rotation are cut out of the panorama (gnomonic projection).

Conventions (project-wide, see :mod:`semvps.frames` and :mod:`semvps.camera`):

* Equirectangular panorama, an (H, W[, C]) array: row ``i`` has its centre at elevation
  ``90 - (i + 0.5) * 180 / H`` degrees, column ``j`` at azimuth
  ``-180 + (j + 0.5) * 360 / W`` degrees (azimuth clockwise from north).  The centre of
  the image looks north, azimuth grows to the right, the top row is the zenith side.
  This is py360convert's equirectangular convention too (its ``u`` = our azimuth, its
  ``v`` = our elevation).
* Sample coordinates held by the lookup tables are *fractional array indices*: the
  centre of pixel (row i, column j) sits at (i, j); so ``index = image coordinate - 0.5``
  relative to :class:`semvps.camera.Intrinsics`, whose pixel centres are at ``+0.5``.
* Cube faces, an array (6, N, N[, C]) in :data:`CUBE_FACES` order, each face an ordinary
  perspective image of a 90°x90° camera (:func:`cube_face_intrinsics`) with rotation
  :func:`cube_face_rotation` (yaw 0/90/180/-90 at pitch 0, then pitch +90 and -90 at
  yaw 0).  So the up face has north at its bottom edge and the down face north at its top
  edge, east to the right in both; this is the natural "dice" net orientation.

Interpolation: ``"nearest"`` returns only values that occur in the input (use it for
label images); ``"bilinear"`` weighs four taps.  In the panorama, taps wrap around in
azimuth, and a tap beyond the top (bottom) row is taken across the pole: the same row
on the far side, half a turn of azimuth away (exact for even widths).  On the cube, taps
that fall off a face are taken from the neighbouring face whose pixel is nearest the
tap's direction, so bilinear cube -> equirect has no clamping seams.  Integer inputs keep
their dtype under bilinear sampling (rounded and clipped); float inputs keep theirs.

Lookup tables are cached in bounded LRU caches keyed by (camera, rotation rounded to
``ROTATION_KEY_DECIMALS`` decimals, panorama shape) and (face size, panorama shape); the
tables are read-only.
"""

from __future__ import annotations

import functools

import numpy as np

from .camera import Intrinsics
from .frames import azimuth_elevation_from_dirs, dirs_from_azimuth_elevation, world_from_camera_rotation

CUBE_FACES: tuple[str, ...] = ("front", "right", "back", "left", "up", "down")
"""Cube face order used by every (6, N, N[, C]) cube array."""

_CUBE_FACE_YAW_PITCH: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "right": (90.0, 0.0),
    "back": (180.0, 0.0),
    "left": (-90.0, 0.0),
    "up": (0.0, 90.0),
    "down": (0.0, -90.0),
}

INTERPOLATIONS: tuple[str, ...] = ("nearest", "bilinear")
ROTATION_KEY_DECIMALS = 9
PERSPECTIVE_LUT_CACHE_SIZE = 16
CUBE_LUT_CACHE_SIZE = 8


# --------------------------------------------------------------------------- equirect


def _check_pano_shape(height: int, width: int) -> tuple[int, int]:
    h, w = int(height), int(width)
    if h < 1 or w < 1 or h != height or w != width:
        raise ValueError(f"panorama size must be positive integers, got {height}x{width}")
    return h, w


def equirect_angles(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre angles of an (height, width) panorama: ``(az_deg (W,), el_deg (H,))``."""
    h, w = _check_pano_shape(height, width)
    az = -180.0 + (np.arange(w) + 0.5) * 360.0 / w
    el = 90.0 - (np.arange(h) + 0.5) * 180.0 / h
    return az, el


def equirect_dirs(height: int, width: int) -> np.ndarray:
    """Unit ENU directions (H, W, 3) through the panorama's pixel centres."""
    az, el = equirect_angles(height, width)
    az_grid, el_grid = np.meshgrid(az, el)
    return dirs_from_azimuth_elevation(az_grid, el_grid)


def equirect_coords_from_dirs(dirs_world: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """ENU directions (..., 3) -> fractional panorama indices ``(rows, cols)``.

    ``rows`` lies in [-0.5, H - 0.5], ``cols`` in [-0.5, W - 0.5) (azimuth wrapped).
    """
    h, w = _check_pano_shape(height, width)
    az, el = azimuth_elevation_from_dirs(dirs_world)
    rows = (90.0 - el) * h / 180.0 - 0.5
    cols = np.mod((az + 180.0) * w / 360.0, w) - 0.5
    return rows, cols


def dirs_from_equirect_coords(rows: np.ndarray, cols: np.ndarray, height: int, width: int) -> np.ndarray:
    """Fractional panorama indices -> unit ENU directions (..., 3); inverse of the above."""
    h, w = _check_pano_shape(height, width)
    el = 90.0 - (np.asarray(rows, dtype=float) + 0.5) * 180.0 / h
    az = -180.0 + (np.asarray(cols, dtype=float) + 0.5) * 360.0 / w
    el, az = np.broadcast_arrays(el, az)
    return dirs_from_azimuth_elevation(az, el)


def _equirect_taps(rows: np.ndarray, cols: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Four bilinear taps (flat indices) and weights for fractional panorama indices."""
    r0 = np.floor(rows)
    c0 = np.floor(cols)
    fr = rows - r0
    fc = cols - c0
    r0 = r0.astype(np.int64)
    c0 = c0.astype(np.int64)
    taps = []
    weights = []
    for dr, wr in ((0, 1.0 - fr), (1, fr)):
        r = r0 + dr
        # Beyond the top/bottom row: same row on the far side of the pole.
        over_top = r < 0
        over_bottom = r > height - 1
        across = over_top | over_bottom
        r = np.where(over_top, -1 - r, r)
        r = np.where(over_bottom, 2 * height - 1 - r, r)
        r = np.clip(r, 0, height - 1)
        shift = np.where(across, width // 2, 0)
        for dc, wc in ((0, 1.0 - fc), (1, fc)):
            c = np.mod(c0 + dc + shift, width)
            taps.append(r * width + c)
            weights.append(wr * wc)
    return _pack_taps(taps, weights, height * width)


def _pack_taps(taps: list[np.ndarray], weights: list[np.ndarray], n_src: int) -> tuple[np.ndarray, np.ndarray]:
    idx_dtype = np.int32 if n_src < 2**31 else np.int64
    t = np.stack(taps, axis=-1).astype(idx_dtype)
    wt = np.stack(weights, axis=-1).astype(np.float32)
    t.setflags(write=False)
    wt.setflags(write=False)
    return t, wt


# --------------------------------------------------------------------------- sampling


def _check_interpolation(interpolation: str) -> str:
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
    return interpolation


def _gather_nearest(src_flat: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``src_flat`` (n, *C); ``index`` (...,) -> (..., *C)."""
    return src_flat[index]


def _gather_bilinear(src_flat: np.ndarray, taps: np.ndarray, weights: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Weighted sum of four taps; integer dtypes are rounded and clipped back."""
    extra = src_flat.ndim - 1
    small = (np.bool_, np.uint8, np.int8, np.uint16, np.int16, np.float16, np.float32)
    acc_dtype = np.float32 if src_flat.dtype.type in small else np.float64
    out = np.zeros(taps.shape[:-1] + src_flat.shape[1:], dtype=acc_dtype)
    for k in range(taps.shape[-1]):
        wk = weights[..., k].astype(acc_dtype, copy=False).reshape(weights.shape[:-1] + (1,) * extra)
        out += wk * src_flat[taps[..., k]].astype(acc_dtype, copy=False)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        return np.clip(np.rint(out), info.min, info.max).astype(dtype)
    if np.issubdtype(dtype, np.bool_):
        return out >= 0.5
    return out.astype(dtype, copy=False)


# --------------------------------------------------------------------------- perspective


class PerspectiveLUT:
    """Where every pixel of a perspective camera samples an equirectangular panorama.

    Attributes (all read-only arrays of the camera's (height, width)):

    * ``rows``, ``cols``: float32 fractional panorama indices (pixel centre (i, j) at (i, j)).
    * ``row_index``, ``col_index``: nearest panorama pixel.
    * ``flat_index``: ``row_index * pano_width + col_index``.
    * ``bilinear_taps``, ``bilinear_weights`` (height, width, 4): computed on first use.
    """

    def __init__(self, intrinsics: Intrinsics, world_from_camera: np.ndarray, pano_height: int, pano_width: int):
        h, w = _check_pano_shape(pano_height, pano_width)
        R = np.asarray(world_from_camera, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"world_from_camera must be a finite 3x3 rotation, got shape {R.shape}")
        self.intrinsics = intrinsics
        self.world_from_camera = R.copy()
        self.world_from_camera.setflags(write=False)
        self.pano_shape = (h, w)
        dirs = intrinsics.rays_in_camera() @ R.T
        rows, cols = equirect_coords_from_dirs(dirs, h, w)
        self._rows64, self._cols64 = rows, cols
        self.rows = rows.astype(np.float32)
        self.cols = cols.astype(np.float32)
        idx_dtype = np.int32 if h * w < 2**31 else np.int64
        self.row_index = np.clip(np.floor(rows + 0.5), 0, h - 1).astype(idx_dtype)
        self.col_index = np.mod(np.floor(cols + 0.5), w).astype(idx_dtype)
        self.flat_index = self.row_index.astype(np.int64) * w + self.col_index
        self.flat_index = self.flat_index.astype(idx_dtype)
        for a in (self.rows, self.cols, self.row_index, self.col_index, self.flat_index):
            a.setflags(write=False)
        self._taps: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the perspective image."""
        return self.intrinsics.size

    def _bilinear(self) -> tuple[np.ndarray, np.ndarray]:
        if self._taps is None:
            self._taps = _equirect_taps(self._rows64, self._cols64, *self.pano_shape)
            self._rows64 = self._cols64 = None  # no longer needed
        return self._taps

    @property
    def bilinear_taps(self) -> np.ndarray:
        return self._bilinear()[0]

    @property
    def bilinear_weights(self) -> np.ndarray:
        return self._bilinear()[1]

    def sample(self, pano: np.ndarray, interpolation: str = "nearest") -> np.ndarray:
        """Cut this camera's image out of ``pano`` (H, W[, C]) -> (height, width[, C])."""
        pano = np.asarray(pano)
        if pano.shape[:2] != self.pano_shape:
            raise ValueError(f"panorama shape {pano.shape[:2]} does not match this LUT's {self.pano_shape}")
        flat = pano.reshape((-1,) + pano.shape[2:])
        if _check_interpolation(interpolation) == "nearest":
            return _gather_nearest(flat, self.flat_index)
        taps, weights = self._bilinear()
        return _gather_bilinear(flat, taps, weights, pano.dtype)


def _rotation_key(world_from_camera: np.ndarray) -> tuple[float, ...]:
    R = np.asarray(world_from_camera, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"world_from_camera must be a finite 3x3 rotation, got {R!r}")
    # + 0.0 turns -0.0 into 0.0 (they hash alike anyway; this keeps keys tidy).
    return tuple(float(v) + 0.0 for v in np.round(R, ROTATION_KEY_DECIMALS).ravel())


@functools.lru_cache(maxsize=PERSPECTIVE_LUT_CACHE_SIZE)
def _perspective_lut_cached(intrinsics: Intrinsics, rot_key: tuple[float, ...], pano_height: int, pano_width: int) -> PerspectiveLUT:
    return PerspectiveLUT(intrinsics, np.array(rot_key).reshape(3, 3), pano_height, pano_width)


def perspective_lut(intrinsics: Intrinsics, world_from_camera: np.ndarray, pano_height: int, pano_width: int) -> PerspectiveLUT:
    """Cached :class:`PerspectiveLUT` for a camera, a rotation and a panorama shape."""
    h, w = _check_pano_shape(pano_height, pano_width)
    return _perspective_lut_cached(intrinsics, _rotation_key(world_from_camera), h, w)


def equirect_to_perspective(
    pano: np.ndarray,
    intrinsics: Intrinsics,
    world_from_camera: np.ndarray,
    interpolation: str = "nearest",
) -> np.ndarray:
    """Gnomonic projection (paper §3.4): the image a pinhole camera at the panorama's centre sees.

    ``world_from_camera`` is the camera's rotation (e.g. :attr:`semvps.frames.Pose.world_from_camera`).
    Use ``interpolation="nearest"`` for label panoramas.
    """
    pano = np.asarray(pano)
    if pano.ndim not in (2, 3):
        raise ValueError(f"panorama must be (H, W) or (H, W, C), got shape {pano.shape}")
    _check_interpolation(interpolation)
    return perspective_lut(intrinsics, world_from_camera, pano.shape[0], pano.shape[1]).sample(pano, interpolation)


# --------------------------------------------------------------------------- cube


def cube_face_rotation(face: str) -> np.ndarray:
    """world_from_camera rotation of a cube face's camera (see :data:`CUBE_FACES`)."""
    if face not in _CUBE_FACE_YAW_PITCH:
        raise ValueError(f"cube face must be one of {CUBE_FACES}, got {face!r}")
    yaw, pitch = _CUBE_FACE_YAW_PITCH[face]
    return world_from_camera_rotation(yaw, pitch, 0.0)


def cube_face_intrinsics(size_px: int) -> Intrinsics:
    """The 90°x90° square camera of a cube face of ``size_px`` pixels."""
    n = int(size_px)
    if n < 1 or n != size_px:
        raise ValueError(f"cube face size must be a positive integer, got {size_px}")
    return Intrinsics.from_fov(90.0, n, n, kind="horizontal")


def _cube_rotations() -> np.ndarray:
    """(6, 3, 3) world_from_camera of the faces, exact axis-aligned (rounding away 1e-17s)."""
    return np.stack([np.round(cube_face_rotation(f), 12) + 0.0 for f in CUBE_FACES])


def cube_coords_from_dirs(dirs_world: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ENU directions (..., 3) -> (face index, fractional row, fractional col) on the cube.

    The face is the one whose optical axis has the largest dot product with the direction
    (i.e. the largest |component| with the right sign); rows/cols are fractional indices
    (pixel centre (i, j) at (i, j)) within [-0.5, N - 0.5].
    """
    K = cube_face_intrinsics(size_px)
    Rs = _cube_rotations()
    d = np.asarray(dirs_world, dtype=float)
    forward = Rs[:, :, 2]  # (6, 3)
    face = np.argmax(d @ forward.T, axis=-1)
    cam = np.einsum("...ji,...j->...i", Rs[face], d)  # R^T d
    u, v, _ = K.project(cam)
    n = K.width
    return face, np.clip(v - 0.5, -0.5, n - 0.5), np.clip(u - 0.5, -0.5, n - 0.5)


def dirs_from_cube_coords(face: np.ndarray, rows: np.ndarray, cols: np.ndarray, size_px: int) -> np.ndarray:
    """(face index, fractional row, fractional col) -> unit ENU directions (..., 3)."""
    K = cube_face_intrinsics(size_px)
    Rs = _cube_rotations()
    rays = K.rays_in_camera(np.asarray(cols, dtype=float) + 0.5, np.asarray(rows, dtype=float) + 0.5)
    return np.einsum("...ij,...j->...i", Rs[np.asarray(face)], rays)


class CubeLUT:
    """Where every pixel of an equirectangular panorama samples a cube (paper §3.3).

    Attributes (read-only, panorama shape (H, W)):

    * ``face``: face index into :data:`CUBE_FACES`.
    * ``rows``, ``cols``: float32 fractional indices within that face.
    * ``flat_index``: nearest cube pixel as ``(face * N + row) * N + col``.
    * ``bilinear_taps``, ``bilinear_weights`` (H, W, 4): computed on first use; taps off
      the face are taken from the neighbouring face.
    """

    def __init__(self, size_px: int, pano_height: int, pano_width: int):
        h, w = _check_pano_shape(pano_height, pano_width)
        self.size_px = n = cube_face_intrinsics(size_px).width
        self.pano_shape = (h, w)
        face, rows, cols = cube_coords_from_dirs(equirect_dirs(h, w), n)
        self._coords64 = (face, rows, cols)
        self.face = face.astype(np.int8)
        self.rows = rows.astype(np.float32)
        self.cols = cols.astype(np.float32)
        ri = np.clip(np.floor(rows + 0.5), 0, n - 1).astype(np.int64)
        ci = np.clip(np.floor(cols + 0.5), 0, n - 1).astype(np.int64)
        self.flat_index = ((face * n + ri) * n + ci).astype(np.int32 if 6 * n * n < 2**31 else np.int64)
        for a in (self.face, self.rows, self.cols, self.flat_index):
            a.setflags(write=False)
        self._taps: tuple[np.ndarray, np.ndarray] | None = None

    def _bilinear(self) -> tuple[np.ndarray, np.ndarray]:
        if self._taps is None:
            face, rows, cols = self._coords64
            n = self.size_px
            r0 = np.floor(rows)
            c0 = np.floor(cols)
            fr, fc = rows - r0, cols - c0
            taps, weights = [], []
            for dr, wr in ((0, 1.0 - fr), (1, fr)):
                for dc, wc in ((0, 1.0 - fc), (1, fc)):
                    r, c = r0 + dr, c0 + dc
                    f = face.copy()
                    off = (r < 0) | (r > n - 1) | (c < 0) | (c > n - 1)
                    if np.any(off):
                        # Extend the face plane to the tap's centre, find that direction's
                        # face and take its nearest pixel there.
                        d = dirs_from_cube_coords(face[off], r[off], c[off], n)
                        f2, r2, c2 = cube_coords_from_dirs(d, n)
                        f[off] = f2
                        r = r.copy()
                        c = c.copy()
                        r[off] = np.floor(r2 + 0.5)
                        c[off] = np.floor(c2 + 0.5)
                    r = np.clip(r, 0, n - 1).astype(np.int64)
                    c = np.clip(c, 0, n - 1).astype(np.int64)
                    taps.append((f.astype(np.int64) * n + r) * n + c)
                    weights.append(wr * wc)
            self._taps = _pack_taps(taps, weights, 6 * n * n)
            self._coords64 = None
        return self._taps

    @property
    def bilinear_taps(self) -> np.ndarray:
        return self._bilinear()[0]

    @property
    def bilinear_weights(self) -> np.ndarray:
        return self._bilinear()[1]

    def sample(self, faces: np.ndarray, interpolation: str = "nearest") -> np.ndarray:
        """Panorama (H, W[, C]) from cube faces (6, N, N[, C])."""
        faces = np.asarray(faces)
        n = self.size_px
        if faces.shape[:3] != (6, n, n):
            raise ValueError(f"cube faces must be (6, {n}, {n}[, C]), got shape {faces.shape}")
        flat = faces.reshape((-1,) + faces.shape[3:])
        if _check_interpolation(interpolation) == "nearest":
            return _gather_nearest(flat, self.flat_index)
        taps, weights = self._bilinear()
        return _gather_bilinear(flat, taps, weights, faces.dtype)


@functools.lru_cache(maxsize=CUBE_LUT_CACHE_SIZE)
def _cube_lut_cached(size_px: int, pano_height: int, pano_width: int) -> CubeLUT:
    return CubeLUT(size_px, pano_height, pano_width)


def cube_lut(size_px: int, pano_height: int, pano_width: int) -> CubeLUT:
    """Cached :class:`CubeLUT` (the paper's precomputed cube -> equirect lookup table)."""
    h, w = _check_pano_shape(pano_height, pano_width)
    return _cube_lut_cached(cube_face_intrinsics(size_px).width, h, w)


def cube_to_equirect(faces: np.ndarray, height: int, width: int, interpolation: str = "nearest") -> np.ndarray:
    """Cube faces (6, N, N[, C]) in :data:`CUBE_FACES` order -> (height, width[, C]) panorama (paper §3.3)."""
    faces = np.asarray(faces)
    if faces.ndim not in (3, 4) or faces.shape[0] != 6 or faces.shape[1] != faces.shape[2]:
        raise ValueError(f"cube faces must be (6, N, N) or (6, N, N, C), got shape {faces.shape}")
    _check_interpolation(interpolation)
    return cube_lut(faces.shape[1], height, width).sample(faces, interpolation)


def equirect_to_cube(pano: np.ndarray, size_px: int, interpolation: str = "nearest") -> np.ndarray:
    """Panorama (H, W[, C]) -> cube faces (6, N, N[, C]) in :data:`CUBE_FACES` order."""
    pano = np.asarray(pano)
    if pano.ndim not in (2, 3):
        raise ValueError(f"panorama must be (H, W) or (H, W, C), got shape {pano.shape}")
    K = cube_face_intrinsics(size_px)
    return np.stack([equirect_to_perspective(pano, K, R, interpolation) for R in _cube_rotations()])


def clear_lut_caches() -> None:
    """Drop every cached lookup table."""
    _perspective_lut_cached.cache_clear()
    _cube_lut_cached.cache_clear()
