"""Fast matching: all yaws of a position at once in panorama space, coarse-to-fine, exact re-ranking.

The exhaustive search (:func:`semvps.search.exact.exact_search`) cuts a perspective image
out of each position's panorama for every rotation and scores it with eq. 9-18.  This
module returns the same answer much faster, in three stages:

1. **Panorama-space scorer** (one "level" = one panorama resolution).  With pitch and roll
   fixed, a yaw change is a column shift of the panorama.  The query is *binned* once per
   (pitch, roll) into panorama cells: each query pixel's ray (the same ray the exact
   scorer's gnomonic lookup table uses) lands in one cell, which gives per-class pixel
   counts ``Q_c`` and the footprint ``W`` (non-void pixels per cell).  For a candidate
   panorama with one-hot maps ``P_c``, the terms of eq. 9-14 at a yaw shift ``s`` are sums
   over rows of circular correlations along azimuth::

       |A_c ∩ B_c|(s) = Σ Q_c[r, j] P_c[r, j + s]      |B_c|(s) = Σ W[r, j] P_c[r, j + s]

   (``|A_c|`` and ``N_total`` are the query's own counts; where a panorama has void cells,
   they become correlations with its validity map too).  Because the candidate image of
   the exact scorer *is* ``pano[row(p), col(p) + s]``, Dice and Jaccard computed this way
   at the exact scorer's panorama resolution are the exact eq. 9-14 values (tested); at a
   coarser level they are the scores of the query against that coarser panorama.

   Boundary F1 (eq. 15-18) is approximated.  Counts per class ``k``:

   * ``bq_k`` (query boundary pixels): exact, from the query image (4-neighbour class
     change, void excluded), as the exact scorer counts it.
   * recall numerator ``mq_k(s) = Σ Bq_k ⋆ D(Pb_k)``: the query's boundary pixels binned
     into cells (exact positions), against the candidate panorama's boundary ``Pb_k``
     (4-neighbour class change *in panorama cells*, void excluded, wrapping in azimuth)
     dilated by a digital disk whose radius is the pixel threshold converted to panorama
     cells near the image centre (``t_px / f_px`` radians).  Approximation: the candidate's
     boundary and the distances are measured in panorama cells, not image pixels; away
     from the image centre a pixel subtends a smaller angle (``cos²`` of the off-axis
     angle), so there the tolerance is effectively larger than the exact one, and at
     elevations away from the horizon the equirectangular cells are narrower in azimuth.
   * ``bc_k(s) = Σ λ ⋆ Pb_k`` and precision numerator ``mc_k(s) = Σ λ·D_q,k ⋆ Pb_k``: the
     candidate's boundary cells inside the query's (non-void) footprint, each weighted by
     ``λ`` = image pixels per panorama cell along a line (``sqrt`` of the pinhole's pixel
     density ``fx·fy / cos³θ`` times the cell's solid angle), so that a boundary of a given
     angular length counts about as many cells as it has boundary pixels in the image.
     ``D_q,k`` is exact: the query's own "within the threshold of its class-k boundary"
     map, computed in image pixels and looked up (backward warp) at each cell centre.
     Approximation: the candidate boundary's length in the image is estimated from its
     length in the panorama with an isotropic scale (the pinhole and the equirectangular
     grid are both anisotropic off-centre).
   * Candidate void: where a panorama is void the exact scorer also restricts the *query*
     boundary to the common valid domain; here ``bq_k`` and the boundary maps ignore that.

   Every term is linear in the candidate maps, so a level evaluates, for a batch of
   positions and a window of column shifts, ``(jobs × rows·cols) @ (rows·cols ×
   maps·shifts)`` matrix products per class against Toeplitz stacks of the query maps
   (built once per query and level): all shifts at once, batched over positions, the query
   side precomputed.  An FFT along azimuth was not used: at the measured pocketfft
   throughput here (1-2 M rows of 96-192 samples per second on 2 cores) the candidate
   side's transforms (per position, class, map and row; they are not shared) alone would
   take longer than the whole matrix-product path for ±30° windows.

   Yaws are arbitrary: each yaw offset from the reference yaw (the middle of the grid) is
   ``n`` whole columns plus a phase ``φ`` in ``[0, cell)``; the query is binned once per
   phase at the reference yaw ``+ φ``, so every yaw is an integer shift of one binning
   (no interpolation).  Each (pitch, roll) pair is its own binning.

2. **Coarse-to-fine** (paper §5.2), :class:`FastSchedule` / :class:`Level`: a cascade of
   levels.  By default: 4° cells over every 2nd grid position (plus positions that sub-grid
   leaves uncovered) and every 4° of yaw; its best 32 (position, yaw) hypotheses (after
   non-maximum suppression within one grid step and 4°) expanded to their 3x3 grid
   neighbourhoods at 2° (yaws within ±4°, every 2°); the best 48 candidates of that
   re-scored at 1° (every yaw within ±2°); the best ``top_k`` = 16 re-scored exactly (the
   reference's rank at the 1° level was at most 6 in all 66 measured queries).  Each level ranks by eq. 20 on its
   approximate scores; the coarse levels keep BF because on the paper's 40 m space Dice and
   Jaccard alone rank distant look-alike places (repetitive alleys) too high.  Measured
   (bench/fast_equivalence.py): on 54 queries of a small space with the exhaustive exact
   search as reference, the exhaustive argmax was re-ranked, and returned, every time; on
   12 paper-imu queries (up to 4770 positions) against a proxy reference, 11 of 12 (the
   miss: an ambiguous query, best exact likelihood 0.23, the fast pick 0.21).  A peak
   narrower than the coarse grid (one position whose neighbours one step away all score
   far lower) can be missed: the price of not scoring every position.

3. **Exact re-ranking**: the ``top_k`` best candidates of the last fast level are scored by
   :class:`semvps.metrics.QueryScorer` on perspective images gathered from the panoramas
   at ``pano_res_deg`` with the gnomonic lookup, exactly as ``exact_search`` does (the
   lookup for a grid yaw is the reference lookup shifted by whole columns: the same indices
   as :func:`semvps.projection.perspective_lut` up to floating-point ties at cell
   borders, tested).  The result is the exact scorer's argmax among them.

The returned :class:`FastSearchResult` is a :class:`~semvps.search.exact.SearchResult`:
``scores``/``likelihood`` cover every candidate so heatmaps work.  They hold the exact
values where re-ranked (``stage`` 3), else the finest fast level's approximation that scored
the candidate (2: a later level, 1: the first level), else the first level's value at the
nearest first-level position, yaw and pitch/roll (0: never scored itself).  Levels scored
without BF (``Level(bf=False)``) leave BF as NaN and store the Dice x Jaccard likelihood.
The best pose is the exact argmax among the re-ranked candidates, *not* the argmax of the
arrays (approximations may exceed it).

Threads: the numpy backend scores batches of positions in ``n_threads`` threads and keeps
the BLAS at one thread meanwhile (:func:`semvps.search.backends.limit_blas_threads`).
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import Intrinsics
from ..classes import VOID
from ..frames import azimuth_elevation_from_dirs, dirs_from_azimuth_elevation, world_from_camera_rotation, wrap_deg
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ..metrics import QueryScorer, _edge_boundary, _max_sq_below, default_bf_threshold_px
from .backends import Backend, get_backend, limit_blas_threads
from .candidates import CandidateSet
from .exact import Progress, SearchResult, pano_shape
from .panoramas import PanoramaProvider, RenderedPanoramas

__all__ = [
    "Level",
    "FastSchedule",
    "DEFAULT_SCHEDULE",
    "FastSearchResult",
    "fast_search",
    "scan_yaws",
    "shifted_flat_index",
]

#: Largest class count the fast scorer handles (class bits in one uint64).
MAX_CLASSES = 64
#: Budget for one batch of expanded candidate maps / one Toeplitz stack (bytes).
_BATCH_BYTES = 48 << 20
#: A level's jobs x window cells below which it runs in one thread (measured on the
#: project's 2-vCPU machine: splitting smaller levels costs more than it gains).
_PARALLEL_CELLS = 400_000
#: Extra panorama cells kept around the query's footprint.
_MARGIN = 2


@dataclass(frozen=True)
class Level:
    """One fast level of the coarse-to-fine cascade.

    The first level scores a sub-grid: every ``position_stride``-th grid position (plus any
    position that sub-grid leaves uncovered).  Every level scores the grid's yaws every
    ``yaw_step_deg`` (0: every grid yaw, counted from the middle one) and pitch/roll every
    ``tilt_step_deg`` (0: all).  A later level takes the ``keep``
    best (position, yaw) hypotheses of the level before it — after greedy non-maximum
    suppression within ``nms_radius_steps`` grid steps and ``nms_yaw_deg`` when
    ``nms_radius_steps >= 0`` — and scores every grid position within ``radius_steps``
    (Chebyshev) of each and every grid yaw within ``yaw_halfwidth_deg`` of its yaw, at the
    pitch/roll values selected by ``tilt_step_deg``.  ``bf=False`` skips the boundary maps
    and ranks by the Dice and Jaccard terms of eq. 20 only.
    """

    res_deg: float
    bf: bool = True
    position_stride: int = 1
    yaw_step_deg: float = 0.0
    tilt_step_deg: float = 0.0
    keep: int = 0
    nms_radius_steps: int = -1
    nms_yaw_deg: float = 0.0
    radius_steps: int = 0
    yaw_halfwidth_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (self.res_deg > 0 and 180.0 / self.res_deg >= 2):
            raise ValueError(f"Level.res_deg must be in (0, 90], got {self.res_deg}")
        if int(self.position_stride) < 1:
            raise ValueError(f"Level.position_stride must be >= 1, got {self.position_stride}")
        for k in ("yaw_step_deg", "tilt_step_deg", "keep", "radius_steps", "yaw_halfwidth_deg", "nms_yaw_deg"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"Level.{k} must be >= 0, got {getattr(self, k)}")


@dataclass(frozen=True)
class FastSchedule:
    """The coarse-to-fine cascade (paper §5.2): ``levels[0]`` scores a sub-grid, each later
    level the neighbourhoods of the previous level's best; ``single_res_deg`` is the one
    level used when ``fast_search(coarse_to_fine=False)`` scores every candidate.

    Default, chosen by measurement on the synthetic cities (bench/fast_equivalence.py and
    the module docs): 4° cells over every 2nd position and every 4° of yaw (central
    pitch/roll); its best 32 (position, yaw) hypotheses, suppressing neighbours within one
    grid step and 4°, expanded to their 3x3 grid neighbourhoods at 2° for the yaws within
    ±4° every 2° (pitch/roll every 2°); the best 48 candidates of that re-scored at 1° for
    every yaw within ±2° and every pitch/roll; then ``top_k`` exactly.
    """

    levels: tuple[Level, ...] = (
        Level(4.0, position_stride=2, yaw_step_deg=4.0, tilt_step_deg=4.0),
        Level(2.0, keep=32, nms_radius_steps=1, nms_yaw_deg=4.0, radius_steps=1, yaw_halfwidth_deg=4.0, yaw_step_deg=2.0,
              tilt_step_deg=2.0),
        Level(1.0, keep=48, yaw_halfwidth_deg=2.0),
    )
    single_res_deg: float = 2.0

    def __post_init__(self) -> None:
        if not self.levels:
            raise ValueError("FastSchedule needs at least one level")
        if not all(isinstance(lv, Level) for lv in self.levels):
            raise ValueError("FastSchedule.levels must be Level instances")
        if any(lv.keep < 1 for lv in self.levels[1:]):
            raise ValueError("every FastSchedule level after the first needs keep >= 1")
        if not (self.single_res_deg > 0 and 180.0 / self.single_res_deg >= 2):
            raise ValueError(f"FastSchedule.single_res_deg must be in (0, 90], got {self.single_res_deg}")


DEFAULT_SCHEDULE = FastSchedule()


@dataclass
class FastSearchResult(SearchResult):
    """:class:`SearchResult` plus where each value came from and per-level statistics.

    ``stage`` (P, NR) int8: 3 exact (re-ranked), 2 a later fast level, 1 the first fast
    level, 0 copied from the nearest first-level position/rotation (never scored itself).
    ``stats``: counts per level (jobs, cells, candidates scored, hypotheses), the re-ranked
    candidate ids (``position * NR + rotation``) and, per level, the ids and fast
    likelihoods it produced (``level_values``, for recall diagnostics).
    """

    stage: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- query side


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
                    self._rays = self.intrinsics.rays_in_camera()
                az, el = azimuth_elevation_from_dirs(self._rays @ R.T)  # as equirect_coords_from_dirs
                hit = (R, az.ravel(), el.ravel())
            else:
                if self._rays32 is None:
                    self._rays32 = self.intrinsics.rays_in_camera().reshape(-1, 3).astype(np.float32)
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


@dataclass(frozen=True)
class _Window:
    """The panorama cells the query can touch: rows r0..r0+R, columns c0..c0+wf (mod W)."""

    H: int
    W: int
    r0: int
    R: int
    c0: int
    wf: int


def _choose_window(indices: list[tuple[np.ndarray, np.ndarray]], H: int, W: int, margin: int = _MARGIN) -> _Window:
    rmin = min(int(r.min()) for r, _ in indices)
    rmax = max(int(r.max()) for r, _ in indices)
    r0, r1 = max(0, rmin - margin), min(H, rmax + margin + 1)
    occ = np.zeros(W, bool)
    for _, c in indices:
        occ[c] = True
    grown = occ.copy()
    for d in range(1, margin + 1):
        grown |= np.roll(occ, d) | np.roll(occ, -d)
    if grown.all():
        return _Window(H, W, r0, r1 - r0, 0, W)
    k = int(np.argmax(grown))  # an occupied column; find the longest free run after it
    free = np.roll(~grown, -k)
    edges = np.flatnonzero(np.diff(np.r_[0, free.astype(np.int8), 0]))
    starts, ends = edges[::2], edges[1::2]
    i = int(np.argmax(ends - starts))
    c0 = int((ends[i] + k) % W)
    return _Window(H, W, r0, r1 - r0, c0, W - int(ends[i] - starts[i]))


def _query_maps(pq: _PreparedQuery, rot, win: _Window):
    """Query maps on the window for one rotation: Q (K,R,wf), Wm (R,wf), Bq (K,R,wf), λF (R,wf), G (K,R,wf)."""
    Rm, az, el = rot
    n, h, w = pq.n, *pq.shape
    H, W, r0, R, c0, wf = win.H, win.W, win.r0, win.R, win.c0, win.wf
    ri, ci = pq.indices(rot, H)
    key = (ri - r0) * wf + np.mod(ci - c0, W)
    cells = R * wf
    v = pq.valid_flat
    Q = np.bincount(pq.q.ravel()[v].astype(np.intp) * cells + key[v], minlength=n * cells)[: n * cells]
    Q = Q.reshape(n, R, wf).astype(np.float32)
    Bq = np.bincount(pq.b_cls * cells + key[pq.b_idx], minlength=n * cells)[: n * cells].reshape(n, R, wf).astype(np.float32)
    # backward warp: each cell centre's direction into the camera
    el_c = 90.0 - (r0 + np.arange(R) + 0.5) * 180.0 / H
    az_c = -180.0 + (np.mod(c0 + np.arange(wf), W) + 0.5) * 360.0 / W
    d = dirs_from_azimuth_elevation(*np.meshgrid(az_c, el_c))  # (R, wf, 3)
    cam = d @ Rm  # R^T d
    z = cam[..., 2]
    front = z > 1e-6
    k = pq.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        u = k.fx * cam[..., 0] / z + k.cx
        vv = k.fy * cam[..., 1] / z + k.cy
    inside = front & (u >= 0) & (u < w) & (vv >= 0) & (vv < h)
    pix = np.where(inside, np.clip(np.floor(vv), 0, h - 1) * w + np.clip(np.floor(u), 0, w - 1), 0).astype(np.intp)
    ok = inside & v[pix]
    # image pixels per cell along a line: sqrt(pixel density (fx fy / cos^3) x cell solid angle)
    cell = math.pi / H
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.sqrt(k.fx * k.fy * cell * cell * np.cos(np.radians(el_c))[:, None] / np.where(front, z, 1.0) ** 3)
    lamF = np.where(ok, lam, 0.0).astype(np.float32)
    bits = np.where(ok, pq.within[pix], 0)
    G = np.stack([lamF * ((bits >> c) & 1).astype(np.float32) for c in range(n)])
    return Q, Q.sum(axis=0), Bq, lamF, G


def _toeplitz(maps: np.ndarray, S: int, step: int = 1) -> np.ndarray:
    """maps (K, X, R, wf) -> (K, R*L, X*S) with [k, (r, i), (x, s)] = maps[k, x, r, i - s*step],
    L = wf + (S - 1) * step: the query maps for S column shifts ``step`` apart."""
    from numpy.lib.stride_tricks import as_strided

    K, X, R, wf = maps.shape
    pad = (S - 1) * step
    L = wf + pad
    z = np.zeros((K, X, R, wf + 2 * pad), np.float32)
    z[..., pad : pad + wf] = maps
    st = z.strides
    # view[k, x, r, i, s] = z[k, x, r, pad + i - s*step] (zero outside the map)
    v = as_strided(z[..., pad:], shape=(K, X, R, L, S), strides=(st[0], st[1], st[2], st[3], -step * st[3]), writeable=False)
    return np.ascontiguousarray(v.transpose(0, 2, 3, 1, 4)).reshape(K, R * L, X * S)


class _Level:
    """The query at one panorama level for a list of rotations (tilt pair × yaw phase),
    as Toeplitz stacks for ``S`` consecutive column shifts."""

    def __init__(self, pq: _PreparedQuery, H: int, rotations: list[tuple[float, float, float]], S: int, be: Backend,
                 step: int = 1, with_bf: bool = True, precise: bool = False):
        self.pq, self.H, self.W, self.S, self.be, self.step = pq, H, 2 * H, S, be, int(step)
        self.with_bf = bool(with_bf)
        rots = [pq.rotation(*r, precise=precise) for r in rotations]
        # cells at least a pixel wide hold a pixel centre wherever their centre is in the image:
        # one cell of margin around the binned footprint is enough there
        px_deg = math.degrees(1.0 / max(pq.intrinsics.fx, pq.intrinsics.fy))
        self.win = win = _choose_window([pq.indices(r, H) for r in rots], H, 2 * H, 1 if 180.0 / H >= px_deg else _MARGIN)
        self.L = win.wf + (S - 1) * self.step
        n = pq.n
        # dilation radius: the pixel threshold as an angle at the image centre, in cells
        r_cells = pq.threshold_px / pq.f_px * H / math.pi
        self.m_cells = -1 if pq.m_max < 0 or not r_cells > 0 else _max_sq_below(r_cells, 4 * H * H)
        #: m_cells == 0: the dilated boundary is the boundary; its query map joins the boundary stack
        self.merged = self.m_cells == 0
        #: columns a candidate band needs beyond the windows (boundary neighbour + dilation)
        self.margin_cols = (math.isqrt(self.m_cells) if self.m_cells > 0 else 0) + 1
        maps = [_query_maps(pq, r, win) for r in rots]
        X = len(maps)
        Q = np.stack([m[0] for m in maps], axis=1)  # (K, X, R, wf)
        Wm = np.stack([m[1] for m in maps])  # (X, R, wf)
        Bq = np.stack([m[2] for m in maps], axis=1)
        lamF = np.stack([m[3] for m in maps])
        G = np.stack([m[4] for m in maps], axis=1)
        self.n_rot = X
        # candidate boundary maps reach the GEMM as bit values 2**k: scale the query side by 2**-k
        scale = (0.5 ** np.arange(n)).astype(np.float32)[:, None, None]
        nb = 3 if self.merged else 2
        per_rot = n * win.R * self.L * S * 4 * (2 + (nb + (0 if self.merged else 1) if self.with_bf else 0))
        rots_per_chunk = max(1, int(_BATCH_BYTES // max(per_rot, 1)))
        self.chunks = []
        R_, wf = win.R, win.wf
        for a in range(0, X, rots_per_chunk):
            b = min(X, a + rots_per_chunk)
            x = b - a
            sl = slice(a, b)
            oh = np.stack([Q[:, sl], np.broadcast_to(Wm[None, sl], Q[:, sl].shape)], axis=2)  # (K, x, 2, R, wf)
            bparts = [np.broadcast_to(lamF[None, sl], G[:, sl].shape), G[:, sl]] + ([Bq[:, sl]] if self.merged else [])
            bd = np.stack(bparts, axis=2)
            st = self.step
            t_oh = _toeplitz(oh.reshape(n, x * 2, R_, wf), S, st)
            t_bd = t_dl = None
            if self.with_bf:
                t_bd = _toeplitz(bd.reshape(n, x * nb, R_, wf), S, st)
                t_bd *= scale
            if self.with_bf and not self.merged:
                t_dl = _toeplitz(Bq[:, sl], S, st)
                t_dl *= scale
            # the validity stack (for panoramas with void) is built on first use
            va = np.concatenate([Q[:, sl].transpose(1, 0, 2, 3), Wm[sl, None]], axis=1)  # (x, K+1, R, wf)
            self.chunks.append([a, b, be.asarray(t_oh), None if t_bd is None else be.asarray(t_bd),
                                None if t_dl is None else be.asarray(t_dl), va])
        self._lock = threading.Lock()

    def score(self, bands: "_Bands", pos: np.ndarray, n_lo: np.ndarray, n_threads: int = 1) -> np.ndarray:
        """Jobs (band position ``pos[j]``, first column shift ``n_lo[j]``) -> (J, X, S, 3) scores."""
        n, S, X, win = self.pq.n, self.S, self.n_rot, self.win
        RL = win.R * self.L
        J = len(pos)
        out = np.zeros((J, X, S, 3))
        jstep = max(1, int(_BATCH_BYTES // (n * RL * 4 * 2)))
        if J * RL < _PARALLEL_CELLS:  # too little work to gain from threads
            n_threads = 1
        n_chunks = max(int(n_threads), -(-J // jstep))
        bounds = np.linspace(0, J, n_chunks + 1).round().astype(int)
        work = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]

        def run(ab):
            j0, j1 = ab
            out[j0:j1] = self._score_chunk(bands, pos[j0:j1], n_lo[j0:j1])

        if n_threads > 1 and len(work) > 1 and self.be.name == "numpy":
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(min(int(n_threads), len(work))) as ex:
                list(ex.map(run, work))
        else:
            for ab in work:
                run(ab)
        return out

    def _score_chunk(self, bands: "_Bands", pos: np.ndarray, n_lo: np.ndarray) -> np.ndarray:
        pq, be, xp = self.pq, self.be, self.be.xp
        n, S, X, win = pq.n, self.S, self.n_rot, self.win
        RL = win.R * self.L
        jj = len(pos)
        out = np.zeros((jj, X, S, 3))
        bf = self.with_bf
        lab, bnd, dil = bands.windows(pos, np.mod(win.c0 + n_lo, win.W), self.L, with_dilated=bf and not self.merged,
                                      with_boundary=bf)
        x_oh = bands.onehot(lab).reshape(n, jj, RL)
        x_bd = bands.bits(bnd).reshape(n, jj, RL) if bf else None
        x_dl = bands.bits(dil).reshape(n, jj, RL) if bf and not self.merged else None
        has_void = bool((lab == VOID).any())
        x_va = (lab != VOID).reshape(1, jj, RL).astype(xp.float32) if has_void else None
        nb = 3 if self.merged else 2
        for chunk in self.chunks:
            a, b, t_oh, t_bd, t_dl, t_va = chunk
            x = b - a
            oh = be.to_numpy(xp.matmul(x_oh, t_oh)).reshape(n, jj, x, 2, S).astype(np.float64)
            inter = np.moveaxis(oh[:, :, :, 0], 0, -1)  # (jj, x, S, K)
            nc = np.moveaxis(oh[:, :, :, 1], 0, -1)
            bc = mc = mq = None
            if bf:
                bd = be.to_numpy(xp.matmul(x_bd, t_bd)).reshape(n, jj, x, nb, S).astype(np.float64)
                if self.merged:
                    dl = bd[:, :, :, 2]
                else:
                    dl = be.to_numpy(xp.matmul(x_dl, t_dl)).reshape(n, jj, x, S).astype(np.float64)
                bc = np.moveaxis(bd[:, :, :, 0], 0, -1)
                mc = np.moveaxis(bd[:, :, :, 1], 0, -1)
                mq = np.moveaxis(dl, 0, -1)
            if x_va is not None:
                with self._lock:
                    if isinstance(chunk[5], np.ndarray) and chunk[5].ndim == 4:
                        chunk[5] = be.asarray(_toeplitz(chunk[5].reshape(1, x * (n + 1), win.R, win.wf), S, self.step))
                    t_va = chunk[5]
                va = be.to_numpy(xp.matmul(x_va, t_va)).reshape(jj, x, n + 1, S).astype(np.float64)
                nq = np.moveaxis(va[:, :, :n], 2, -1)
                ntot = va[:, :, n]
            else:
                nq = pq.nq
                ntot = np.full((jj, x, S), pq.nq.sum())
            out[:, a:b] = _scores_from_counts(inter, nc, nq, ntot, pq.bq, bc, mq, mc)
        return out


def _scores_from_counts(inter, nc, nq, ntot, bq, bc, mq, mc) -> np.ndarray:
    """Eq. 9-18 from (fractional) per-class counts, vectorised over leading axes (..., K) -> (..., 3)."""
    nq = np.broadcast_to(nq, inter.shape)
    bq = np.broadcast_to(bq, inter.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = nq + nc
        sim_d = np.where(denom > 0, 2.0 * inter / denom, 0.0)
        union = denom - inter
        sim_j = np.where(union > 0, inter / union, 0.0)
        wgt = np.where(ntot[..., None] > 0, nc / ntot[..., None], 0.0)
        dice = (sim_d * wgt).sum(-1)
        jac = (sim_j * wgt).sum(-1)
        if bc is None:  # a level without boundary maps: BF not computed
            return np.stack([dice, jac, np.full(dice.shape, np.nan)], axis=-1)
        qp, cp = nq > 0.5, nc > 0.5
        present = qp | cp
        both = qp & cp
        has_bc = bc > 1e-6
        p = np.where(has_bc, mc / bc, 0.0)
        r = np.where(bq > 0, mq / bq, 0.0)
        s = p + r
        f = np.where(s > 0, 2.0 * p * r / s, 0.0)
        f = np.where(both & (bq == 0) & ~has_bc, 1.0, f)
        f = np.where(both, f, 0.0)
        n_present = present.sum(-1)
        bf = np.where(n_present > 0, (f * present).sum(-1) / np.maximum(n_present, 1), 0.0)
    return np.stack([dice, jac, bf], axis=-1)


# ----------------------------------------------------------------------------- candidate side


class _Bands:
    """Candidate panoramas' label, boundary-bit and dilated-boundary-bit maps on a level's rows."""

    def __init__(self, be: Backend, panos: np.ndarray, level: _Level, cols: tuple[int, int] | None = None):
        xp = be.xp
        self.be, self.n = be, level.pq.n
        win = level.win
        H, W, r0, R = win.H, win.W, win.r0, win.R
        if panos.shape[1:] != (H, W):
            raise ValueError(f"panorama provider returned shape {panos.shape[1:]}, expected ({H}, {W})")
        m = level.m_cells
        rd = math.isqrt(m) if m >= 0 else 0
        rb0, rb1 = max(0, r0 - rd - 1), min(H, r0 + R + rd + 1)
        #: columns held: all (wrapping) or (first, width) of a circular range
        self.cols = cols
        if cols is None:
            lab = be.asarray(np.ascontiguousarray(panos[:, rb0:rb1]))
        else:
            idx = np.mod(cols[0] + np.arange(cols[1]), W)
            lab = be.asarray(np.ascontiguousarray(panos[:, rb0:rb1][:, :, idx]))
        off = r0 - rb0
        self.W = W
        self.width = lab.shape[2]
        self.lab = lab[:, off : off + R]
        self.bnd = self.dil = None
        if level.with_bf:
            self._boundaries(lab, level, off, R, rd, rb0, rb1)

    def _boundaries(self, lab, level: _Level, off: int, R: int, rd: int, rb0: int, rb1: int) -> None:
        """Class-bit boundary maps (and their dilation) of the band."""
        xp, be, cols, m = self.be.xp, self.be, self.cols, level.m_cells
        nv = (lab != VOID) if bool((lab == VOID).any()) else None  # rendered panoramas have no void
        if cols is None:
            e = lab != xp.roll(lab, -1, axis=2)  # edge j | j+1 (wraps)
            if nv is not None:
                e &= nv & xp.roll(nv, -1, axis=2)
            b = e | xp.roll(e, 1, axis=2)
        else:  # no wrap: the outer columns are margin only
            e = lab[:, :, 1:] != lab[:, :, :-1]
            if nv is not None:
                e &= nv[:, :, 1:] & nv[:, :, :-1]
            b = xp.zeros(lab.shape, bool)
            b[:, :, 1:] |= e
            b[:, :, :-1] |= e
        ev = lab[:, 1:] != lab[:, :-1]
        if nv is not None:
            ev &= nv[:, 1:] & nv[:, :-1]
        b[:, 1:] |= ev
        b[:, :-1] |= ev
        dt = _bit_dtype(self.n)
        # class bits 1 << label where the cell is a boundary (labels there are < n <= 64)
        bits = xp.left_shift(xp.ones((), dt), xp.where(b, lab, 0).astype(dt)) * b.astype(dt)
        self.bnd = bits[:, off : off + R]
        if m > 0:
            dil = xp.zeros((lab.shape[0], R, lab.shape[2]), dt)
            half = [math.isqrt(m - dy * dy) for dy in range(rd + 1)]
            cur = bits.copy()
            for hw in range(rd + 1):
                if hw:
                    cur |= xp.roll(bits, hw, axis=2) | xp.roll(bits, -hw, axis=2)
                for dy in [d for d in range(rd + 1) if half[d] == hw]:
                    for s in {dy, -dy}:
                        lo, hi = max(0, -(off + s)), min(R, (rb1 - rb0) - (off + s))
                        if lo < hi:
                            dil[:, lo:hi] |= cur[:, off + s + lo : off + s + hi]
            self.dil = dil
        elif m < 0:
            self.dil = xp.zeros_like(self.bnd)

    def windows(self, pos: np.ndarray, start: np.ndarray, L: int, with_dilated: bool = True, with_boundary: bool = True):
        """(J, R, L) windows of the maps: band position ``pos[j]``, columns ``start[j]`` + 0..L-1 (mod W)."""
        xp, W = self.be.xp, self.W
        J = len(pos)
        R = self.lab.shape[1]
        if self.cols is not None:  # window starts relative to the held column range
            start = np.mod(np.asarray(start) - self.cols[0], W)
            if np.any(start + L > self.width):
                raise ValueError("internal: a window leaves the candidate band's columns")
            W = 10**9  # the held range never wraps: take plain slices
        srcs = [self.lab] + ([self.bnd] if with_boundary else []) + ([self.dil if self.dil is not None else self.bnd] if with_dilated else [])
        outs = [xp.empty((J, R, L), a.dtype) for a in srcs]
        for s in np.unique(start).tolist():
            sel = np.flatnonzero(start == s)
            p = self.be.asarray(pos[sel])
            if len(sel) == J:
                sel_x = slice(None)
            else:
                sel_x = self.be.asarray(sel)
            for a, o in zip(srcs, outs):
                if s + L <= W:
                    o[sel_x] = a[:, :, s : s + L][p]
                else:
                    cols = self.be.asarray(np.mod(s + np.arange(L), W))
                    o[sel_x] = xp.take(a[p], cols, axis=2)
        outs = outs + [None] * (3 - len(outs))
        if not with_boundary:
            outs = [outs[0], None, None]
        return outs[0], outs[1], outs[2]

    def onehot(self, lab):
        """(J, R, L) labels -> (K, J*R*L) float32 one-hot."""
        xp = self.be.xp
        flat = lab.reshape(-1)
        out = xp.empty((self.n, flat.shape[0]), xp.float32)
        for k in range(self.n):  # compare and cast in one pass per class
            xp.equal(flat, k, out=out[k], casting="unsafe")
        return out

    def bits(self, bits):
        """(J, R, L) class bits -> (K, J*R*L) float32 holding 2**k where bit k is set."""
        xp = self.be.xp
        flat = bits.reshape(-1)
        out = xp.empty((self.n, flat.shape[0]), xp.float32)
        dt = bits.dtype.type
        for k in range(self.n):
            xp.bitwise_and(flat, dt(1) << dt(k), out=out[k], casting="unsafe")
        return out


# ----------------------------------------------------------------------------- search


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


def _split_offsets(offsets: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Yaw offsets (deg) -> (whole columns n, phases φ in [0, cell), phase index of each)."""
    qv = np.asarray(offsets, float) / cell
    n = np.floor(qv + 1e-7).astype(np.int64)
    ph = np.clip((qv - n) * cell, 0.0, None)
    ph = np.round(ph, 7)
    phases, idx = np.unique(ph, return_inverse=True)
    return n, phases, idx.ravel()


def _subset(n: int, step_deg: float, grid_step_deg: float) -> np.ndarray:
    """Indices ``i`` of an n-grid centred at n // 2 with (i - n//2) a multiple of round(step/grid step)."""
    c = n // 2
    k = 1 if step_deg <= 0 or grid_step_deg <= 0 else max(1, int(round(step_deg / grid_step_deg)))
    i = np.arange(n)
    return i[(i - c) % k == 0]


def _grid_step(values: np.ndarray) -> float:
    v = np.sort(np.asarray(values, float))
    return float(np.median(np.diff(v))) if len(v) > 1 else 0.0


def _coarse_positions(grid_ij: np.ndarray, stride: int) -> np.ndarray:
    """Every stride-th grid position, plus positions left with no such neighbour within stride-1 steps."""
    ij = np.asarray(grid_ij, np.int64)
    keep = ((ij[:, 0] % stride) == 0) & ((ij[:, 1] % stride) == 0)
    if stride == 1:
        return np.flatnonzero(keep)
    lo = ij.min(axis=0)
    shape = tuple(ij.max(axis=0) - lo + 1)
    occ = np.zeros(shape, bool)
    occ[tuple((ij[keep] - lo).T)] = True
    from scipy.ndimage import maximum_filter

    covered = maximum_filter(occ, size=2 * stride - 1, mode="constant")
    for p in np.flatnonzero(~covered[tuple((ij - lo).T)]):
        a = ij[p] - lo
        if not covered[tuple(a)]:
            keep[p] = True
            s0 = np.maximum(a - (stride - 1), 0)
            s1 = np.minimum(a + stride, shape)
            covered[s0[0] : s1[0], s0[1] : s1[1]] = True
    return np.flatnonzero(keep)


class _Search:
    """State shared by the stages of one fast search."""

    def __init__(self, pq, candidates: CandidateSet, provider: PanoramaProvider, be: Backend, n_threads: int = 1):
        self.pq, self.c, self.provider, self.be, self.n_threads = pq, candidates, provider, be, n_threads
        self.yaws = np.asarray(candidates.yaw_deg, float)
        self.pitches = np.asarray(candidates.pitch_deg, float)
        self.rolls = np.asarray(candidates.roll_deg, float)
        self.Y, self.T, self.Rr = len(self.yaws), len(self.pitches), len(self.rolls)
        self.TP = self.T * self.Rr
        self.yaw_ref = float(self.yaws[self.Y // 2])
        self.offsets = np.asarray(wrap_deg(self.yaws - self.yaw_ref), float).reshape(-1)
        self.panorama_s = 0.0
        self._levels: dict[tuple, _Level] = {}

    def panoramas(self, pos_idx: np.ndarray, H: int) -> np.ndarray:
        t = time.perf_counter()
        p = self.provider.panoramas(self.c.positions_m[pos_idx], H)
        self.panorama_s += time.perf_counter() - t
        return np.asarray(p)

    def tilt(self, tp: int) -> tuple[float, float]:
        return float(self.pitches[tp // self.Rr]), float(self.rolls[tp % self.Rr])

    def stage(self, res_deg: float, job_pos: np.ndarray, job_nlo: np.ndarray, S: int, yaw_idx: np.ndarray, tps: np.ndarray,
              with_bf: bool = True):
        """Score jobs at one level. Returns (position index, rotation index, scores (N, 3)) of
        every grid candidate (yaw in ``yaw_idx``, tilt pair in ``tps``) inside a job's window."""
        H = max(2, int(round(180.0 / res_deg)))
        cell = 180.0 / H
        n_m, phases, ph_idx = _split_offsets(self.offsets[yaw_idx], cell)
        used = np.unique(ph_idx)
        ph_pos = {int(u): i for i, u in enumerate(used)}
        rotations = [(self.yaw_ref + float(phases[u]), *self.tilt(int(tp))) for tp in tps for u in used]
        # shifts `step` columns apart when the yaws are (e.g. 4-degree yaws on 2-degree cells)
        step = int(np.gcd.reduce(np.abs(n_m - n_m[0]))) if len(n_m) > 1 else 1
        if step < 1 or np.any((job_nlo - n_m[0]) % step):
            step = 1
        n_out = (S - 1) // step + 1
        key = (H, tuple(rotations), n_out, step, bool(with_bf))
        level = self._levels.get(key)
        if level is None:
            level = self._levels[key] = _Level(self.pq, H, rotations, n_out, self.be, step, with_bf)
        upos, inv = np.unique(job_pos, return_inverse=True)
        W = 2 * H
        cols = _covering_columns(np.mod(level.win.c0 + job_nlo, W), level.L, W, level.margin_cols)
        bands = _Bands(self.be, self.panoramas(upos, H), level, cols=cols)
        sc = level.score(bands, inv.ravel(), job_nlo, self.n_threads)  # (J, len(tps) * len(used), n_out, 3)
        rel = n_m[None, :] - job_nlo[:, None]  # (J, Ys) columns from each job's first shift
        ok = (rel >= 0) & (rel < n_out * step) & (rel % step == 0)
        jj, mm = np.nonzero(ok)
        xs = np.array([ph_pos[int(u)] for u in ph_idx], np.int64)[mm]
        nu = len(used)
        ti = np.arange(len(tps))
        vals = sc[jj[:, None], ti[None, :] * nu + xs[:, None], (rel[jj, mm] // step)[:, None]]  # (N, nt, 3)
        rot = (yaw_idx[mm][:, None] * self.TP + np.asarray(tps)[None, :])  # (N, nt)
        pos = np.broadcast_to(job_pos[jj][:, None], rot.shape)
        return pos.ravel(), rot.ravel(), vals.reshape(-1, 3), {"level_res_deg": cell, "panorama_px": [H, 2 * H],
                                                             "window_cells": [level.win.R, level.L], "shift_step_cols": step,
                                                             "jobs": int(len(job_pos)), "rotations_binned": len(rotations),
                                                             "dilation_m_cells": level.m_cells,
                                                             "band_cols": int(W if cols is None else cols[1])}


def _covering_columns(starts: np.ndarray, L: int, W: int, margin: int) -> tuple[int, int] | None:
    """The smallest circular column range (first, width) holding every window [start, start + L)
    plus ``margin`` columns each side; None when that is (nearly) the whole circle."""
    u = np.unique(np.mod(starts, W))
    if len(u) == 1:
        first, span = int(u[0]), 0
    else:
        gaps = np.diff(np.r_[u, u[0] + W])
        i = int(np.argmax(gaps))
        first = int(u[(i + 1) % len(u)])
        span = int(W - gaps[i])
    width = span + L + 2 * margin
    if width >= W:
        return None
    return (first - margin) % W, width


def _merge_windows(jobs: np.ndarray, S: int) -> tuple[np.ndarray, int]:
    """Jobs (position, first column) of S-column windows -> fewer jobs with one common, longer
    window: per position, windows starting within S - 1 columns of a group's first are merged
    (a window of up to 2S - 1 columns), which reads each position's maps once instead of
    once per overlapping window."""
    jobs = np.unique(jobs, axis=0)  # sorted by position, then first column
    out, extra = [], 0
    i = 0
    while i < len(jobs):
        p, a = jobs[i]
        j = i
        while j + 1 < len(jobs) and jobs[j + 1, 0] == p and jobs[j + 1, 1] - a <= S - 1:
            j += 1
        extra = max(extra, int(jobs[j, 1] - a))
        out.append((p, a))
        i = j + 1
    return np.array(out, np.int64).reshape(-1, 2), S + extra


def _nearest_on_grid(grid_ij: np.ndarray, subset: np.ndarray) -> np.ndarray:
    """For every grid position, the index into ``subset`` of its nearest subset position."""
    from scipy.ndimage import distance_transform_edt

    lo = grid_ij.min(axis=0)
    shape = tuple(grid_ij.max(axis=0) - lo + 1)
    where = -np.ones(shape, np.int64)
    where[tuple((grid_ij[subset] - lo).T)] = np.arange(len(subset))
    _, (ii, jj) = distance_transform_edt(where < 0, return_indices=True)
    g = grid_ij - lo
    return where[ii[g[:, 0], g[:, 1]], jj[g[:, 0], g[:, 1]]]


def _top_unique(pos: np.ndarray, rot: np.ndarray, lik: np.ndarray, NR: int, k: int) -> np.ndarray:
    """Flat candidate ids (pos * NR + rot) of the k best distinct candidates."""
    flat = pos.astype(np.int64) * NR + rot
    order = np.argsort(-lik, kind="stable")
    _, first = np.unique(flat[order], return_index=True)
    best = order[np.sort(first)][:k]
    return flat[best]


def _nms(pos: np.ndarray, yaw_idx: np.ndarray, lik: np.ndarray, grid_ij: np.ndarray, offsets: np.ndarray,
         n: int, radius: int, yaw_half: float) -> list[tuple[int, int]]:
    """Greedy non-maximum suppression of (position, yaw) hypotheses: repeatedly keep the best
    remaining one and drop those within ``radius`` grid steps (Chebyshev) and ``yaw_half`` deg.

    Works on the best ``m`` hypotheses with a pairwise suppression matrix, doubling ``m``
    until ``n`` are kept or all are used (suppression only ever removes worse ones).
    """
    order = np.argsort(-lik, kind="stable")
    ij = np.asarray(grid_ij)[pos[order]].astype(np.int32)
    off = np.asarray(offsets)[yaw_idx[order]].astype(np.float32)
    m = min(len(order), max(64, 4 * n))
    while True:
        di = np.abs(ij[:m, None, 0] - ij[None, :m, 0])
        dj = np.abs(ij[:m, None, 1] - ij[None, :m, 1])
        dy = np.abs(np.mod(off[:m, None] - off[None, :m] + 180.0, 360.0) - 180.0)
        sup = (np.maximum(di, dj) <= radius) & (dy <= yaw_half + 1e-4)
        alive = np.ones(m, bool)
        picked = []
        for i in range(m):
            if alive[i]:
                picked.append(i)
                if len(picked) >= n:
                    break
                alive &= ~sup[i]
        if len(picked) >= n or m == len(order):
            return [(int(pos[order[i]]), int(yaw_idx[order[i]])) for i in picked]
        m = min(len(order), 2 * m)


def fast_search(
    query: np.ndarray,
    intrinsics: Intrinsics,
    candidates: CandidateSet,
    panoramas: PanoramaProvider | None,
    *,
    n_classes: int,
    pitch_deg: float | None = None,
    roll_deg: float | None = None,
    bf_threshold_px: float | None = None,
    params: LikelihoodParams = PAPER_TABLE_I,
    top_k: int = 16,
    coarse_to_fine: bool = True,
    pano_res_deg: float = 0.25,
    schedule: FastSchedule = DEFAULT_SCHEDULE,
    backend: str | Backend = "numpy",
    n_threads: int | None = None,
    caster=None,
    progress: Progress | None = None,
) -> FastSearchResult:
    """The search of :func:`~semvps.search.exact.exact_search`, fast (see the module docs).

    ``query``: (H, W) uint8 class ids (255 void) at ``intrinsics``' size (the working
    resolution).  ``panoramas`` supplies label panoramas at any height it is asked for (the
    default levels ask for 45, 90 and 180 rows, the exact re-ranking for ``pano_res_deg``);
    ``None`` renders them from ``caster`` (a :class:`~semvps.render.RayCaster`).
    ``pitch_deg``/``roll_deg``, when given, replace the candidate set's pitch and roll
    grids by that single IMU value (the paper-imu search); otherwise every (pitch, roll) of
    the set is searched, each with its own query binning.  The ``top_k`` best candidates of
    the last fast level are re-scored exactly; ``coarse_to_fine=False`` scores every
    candidate at ``schedule.single_res_deg`` instead of running the cascade.
    ``backend``: ``"numpy"`` or ``"cupy"`` (:mod:`semvps.search.backends`).  ``n_threads``
    (default: the CPU count, at most 8) batches of positions are scored in parallel, each
    with single-threaded BLAS.  ``progress(done, total)`` is called after each level.

    ``timing_s``: ``query_s``, ``level<i>_s``, ``exact_s``, ``fill_s`` (excluding the time
    spent in the panorama provider), ``panoramas_s`` (in the provider: rendering or reading),
    ``search_s`` (= ``total_s`` - ``panoramas_s``) and ``total_s`` (wall).
    """
    be = get_backend(backend)
    if n_threads is None:
        n_threads = min(8, os.cpu_count() or 1)
    if be.name != "numpy":
        return _fast_search(query, intrinsics, candidates, panoramas, n_classes, pitch_deg, roll_deg, bf_threshold_px,
                            params, top_k, coarse_to_fine, pano_res_deg, schedule, be, 1, caster, progress)
    with limit_blas_threads(1):
        return _fast_search(query, intrinsics, candidates, panoramas, n_classes, pitch_deg, roll_deg, bf_threshold_px,
                            params, top_k, coarse_to_fine, pano_res_deg, schedule, be, int(n_threads), caster, progress)


def _fast_search(query, intrinsics, candidates, panoramas, n_classes, pitch_deg, roll_deg, bf_threshold_px,
                 params, top_k, coarse_to_fine, pano_res_deg, schedule, be, n_threads, caster, progress) -> FastSearchResult:
    t_start = time.perf_counter()
    q = _check_inputs(query, intrinsics, n_classes)
    n_classes = int(n_classes)
    if int(top_k) < 1:
        raise ValueError(f"top_k must be >= 1, got {top_k}")
    if panoramas is None:
        if caster is None:
            raise ValueError("fast_search needs panoramas (a PanoramaProvider) or a caster to render them")
        panoramas = RenderedPanoramas(caster)
    if pitch_deg is not None or roll_deg is not None:
        candidates = replace(
            candidates,
            pitch_deg=np.array([float(pitch_deg if pitch_deg is not None else candidates.pitch_deg[len(candidates.pitch_deg) // 2])]),
            roll_deg=np.array([float(roll_deg if roll_deg is not None else candidates.roll_deg[len(candidates.roll_deg) // 2])]),
        )
    P = len(candidates.positions_m)
    if P == 0:
        raise ValueError("no candidate positions (all inside buildings or off the model)")
    H_e, W_e = pano_shape(pano_res_deg)
    pq = _PreparedQuery(q, intrinsics, n_classes, bf_threshold_px)
    S_ = _Search(pq, candidates, panoramas, be, n_threads)
    NR = candidates.n_rotations
    timing: dict[str, float] = {"query_s": time.perf_counter() - t_start}
    stats: dict = {"candidates": int(P * NR), "positions": int(P), "rotations": int(NR)}
    yaw_step = _grid_step(S_.offsets)
    pitch_step, roll_step = _grid_step(S_.pitches), _grid_step(S_.rolls)
    sch = schedule
    all_yaw = np.arange(S_.Y)
    all_tp = np.arange(S_.TP)
    levels = list(sch.levels) if coarse_to_fine else [Level(sch.single_res_deg)]
    n_stages = len(levels) + 1

    def columns(yaw_idx, res):
        H = max(2, int(round(180.0 / res)))
        return _split_offsets(S_.offsets[yaw_idx], 180.0 / H)[0]

    def tilt_subset(step):
        pt = _subset(S_.T, step, pitch_step)
        rt = _subset(S_.Rr, step, roll_step)
        return (pt[:, None] * S_.Rr + rt[None, :]).ravel()

    def level_likelihood(sc, with_bf):
        """eq. 20 for a level; without BF, the product of the Dice and Jaccard CDFs."""
        return likelihood(sc, params) if with_bf else likelihood(sc, params, ("dice", "jaccard"))

    ij = np.asarray(candidates.grid_ij)
    results = []  # per level: (pos, rot, scores, likelihood)
    first = None  # the first level's sub-grid, for filling never-scored candidates
    for li, lv in enumerate(levels):
        t0, f0 = time.perf_counter(), S_.panorama_s
        tps = tilt_subset(lv.tilt_step_deg)
        if li == 0:
            pos0 = _coarse_positions(ij, int(lv.position_stride)) if lv.position_stride > 1 else np.arange(P)
            yaw0 = _subset(S_.Y, lv.yaw_step_deg, yaw_step) if lv.yaw_step_deg > 0 else all_yaw
            n_c = columns(yaw0, lv.res_deg)
            lo, S = int(n_c.min()), int(n_c.max() - n_c.min() + 1)
            lp, lr, ls, info = S_.stage(lv.res_deg, pos0, np.full(len(pos0), lo), S, yaw0, tps, lv.bf)
            first = (pos0, yaw0, tps)
            info = {**info, "positions": int(len(pos0)), "yaws": int(len(yaw0))}
        else:
            pp, pr, _, pl = results[-1]
            m_of = pr // S_.TP
            key = pp.astype(np.int64) * S_.Y + m_of
            order = np.argsort(-pl, kind="stable")
            _, firsts = np.unique(key[order], return_index=True)
            sel = order[firsts]  # best tilt of each distinct (position, yaw)
            if lv.nms_radius_steps >= 0:
                hyps = _nms(pp[sel], m_of[sel], pl[sel], ij, S_.offsets, int(lv.keep), int(lv.nms_radius_steps), float(lv.nms_yaw_deg))
            else:
                best = sel[np.argsort(-pl[sel], kind="stable")[: int(lv.keep)]]
                hyps = [(int(p_), int(m_)) for p_, m_ in zip(pp[best], m_of[best])]
            centres = [(int(q_), m) for p, m in hyps
                       for q_ in (np.flatnonzero(np.abs(ij - ij[p]).max(axis=1) <= int(lv.radius_steps)) if lv.radius_steps else [p])]
            H = max(2, int(round(180.0 / lv.res_deg)))
            cell = 180.0 / H
            S = int(math.ceil(2.0 * lv.yaw_halfwidth_deg / cell - 1e-9)) + 1
            jobs = np.array([[p, int(np.floor((S_.offsets[m] - lv.yaw_halfwidth_deg) / cell + 1e-7))]
                             for p, m in centres], np.int64).reshape(-1, 2)
            jobs, S = _merge_windows(jobs, S)
            yaws = _subset(S_.Y, lv.yaw_step_deg, yaw_step) if lv.yaw_step_deg > 0 else all_yaw
            lp, lr, ls, info = S_.stage(lv.res_deg, jobs[:, 0], jobs[:, 1], S, yaws, tps, lv.bf)
            info = {**info, "hypotheses": [[int(p), int(m)] for p, m in hyps]}
        ll = level_likelihood(ls, lv.bf)
        results.append((lp, lr, ls, ll))
        name = f"level{li}_s"
        timing[name] = time.perf_counter() - t0 - (S_.panorama_s - f0)
        stats.setdefault("levels", []).append({**info, "bf": lv.bf, "tilts": int(len(tps)),
                                               "candidates_scored": int(len(np.unique(lp.astype(np.int64) * NR + lr)))})
        if progress:
            progress(li + 1, n_stages)
    lp, lr, ls, ll = results[-1]
    # per level: flat candidate ids (position * NR + rotation) and fast likelihoods, for diagnostics
    stats["level_values"] = [(p_.astype(np.int64) * NR + r_, l_) for p_, r_, _, l_ in results]

    # exact re-ranking of the top-K fast candidates
    t0, f0 = time.perf_counter(), S_.panorama_s
    top = _top_unique(lp, lr, ll, NR, int(top_k))
    ex_scores, ex_lik = _exact_rerank(S_, top, NR, H_e, W_e, bf_threshold_px, params)
    timing["exact_s"] = time.perf_counter() - t0 - (S_.panorama_s - f0)
    stats["reranked"] = int(len(top))
    if progress:
        progress(n_stages, n_stages)

    # every candidate's value: exact > later levels > first level > nearest first-level value
    t0 = time.perf_counter()
    scores = np.zeros((P, NR, 3))
    lik = np.zeros((P, NR))
    stage = np.zeros((P, NR), np.int8)
    if coarse_to_fine and first is not None and len(results) > 0:
        cpos, cyaw, ctp = first
        cp, cr, cs, cl = results[0]
        nct = len(ctp)
        grid = np.zeros((len(cpos), len(cyaw) * nct, 4))
        pi = np.searchsorted(cpos, cp)
        ri = np.searchsorted(cyaw, cr // S_.TP) * nct + np.searchsorted(ctp, cr % S_.TP)
        grid[pi, ri, :3] = cs
        grid[pi, ri, 3] = cl
        near_p = _nearest_on_grid(ij, cpos)
        near_m = np.argmin(np.abs(wrap_deg(S_.offsets[:, None] - S_.offsets[cyaw][None, :])), axis=1)  # (Y,)
        tp_all = np.arange(S_.TP)
        dt = (S_.pitches[tp_all // S_.Rr][:, None] - S_.pitches[ctp // S_.Rr][None, :]) ** 2 + (
            S_.rolls[tp_all % S_.Rr][:, None] - S_.rolls[ctp % S_.Rr][None, :]) ** 2
        near_t = np.argmin(dt, axis=1)  # (TP,)
        near_r = (near_m[:, None] * nct + near_t[None, :]).ravel()  # rotation r = m * TP + tp
        for a0 in range(0, P, 256):  # in slices: paper-full has ~9 M candidates
            g = grid[near_p[a0 : a0 + 256]][:, near_r]
            scores[a0 : a0 + 256] = g[..., :3]
            lik[a0 : a0 + 256] = g[..., 3]
    for li_, (lp_, lr_, ls_, ll_) in enumerate(results):
        scores[lp_, lr_] = ls_
        lik[lp_, lr_] = ll_
        stage[lp_, lr_] = 1 if li_ == 0 and coarse_to_fine else 2
    tp_, tr_ = top // NR, top % NR
    scores[tp_, tr_] = ex_scores
    lik[tp_, tr_] = ex_lik
    stage[tp_, tr_] = 3
    b_ = int(np.argmax(ex_lik))
    timing["fill_s"] = time.perf_counter() - t0
    timing["panoramas_s"] = S_.panorama_s
    timing["total_s"] = time.perf_counter() - t_start
    timing["search_s"] = timing["total_s"] - S_.panorama_s
    stats["scored_fast"] = int((stage >= 1).sum())
    stats["reranked_ids"] = top.tolist()
    return FastSearchResult(candidates, scores, lik, int(tp_[b_]), int(tr_[b_]), timing, stage=stage, stats=stats)


def _exact_rerank(S_: _Search, top: np.ndarray, NR: int, H: int, W: int, bf_threshold_px, params):
    """Exact eq. 9-18 of the candidates ``top`` (flat ids) on images gathered from the panoramas."""
    pq, c = S_.pq, S_.c
    scorer = QueryScorer(pq.q, n_classes=pq.n, threshold_px=bf_threshold_px)
    pos, rot = top // NR, top % NR
    upos, inv = np.unique(pos, return_inverse=True)
    panos = np.ascontiguousarray(S_.panoramas(upos, H)).reshape(-1)
    m, tp = rot // S_.TP, rot % S_.TP
    n_m, phases, ph_idx = _split_offsets(S_.offsets[m], 180.0 / H)
    imgs = np.empty((len(top), pq.shape[0] * pq.shape[1]), np.uint8)
    for key in {(int(a), int(b)) for a, b in zip(tp, ph_idx)}:  # one base lookup per (tilt, yaw phase)
        sel = np.flatnonzero((tp == key[0]) & (ph_idx == key[1]))
        ri, ci = pq.indices(pq.rotation(S_.yaw_ref + float(phases[key[1]]), *S_.tilt(key[0])), H)
        flat = ri[None, :] * W + np.mod(ci[None, :] + n_m[sel, None], W)  # the lookup shifted by whole columns
        imgs[sel] = np.take(panos, flat + (inv[sel] * (H * W))[:, None])
    imgs = imgs.reshape(len(top), *pq.shape)
    sc = scorer.score_many(imgs)
    return sc, likelihood(sc, params)


def scan_yaws(
    query: np.ndarray,
    intrinsics: Intrinsics,
    panoramas: np.ndarray,
    yaw_deg: np.ndarray,
    *,
    n_classes: int,
    pitch_deg: float = 0.0,
    roll_deg: float = 0.0,
    bf_threshold_px: float | None = None,
    backend: str | Backend = "numpy",
) -> np.ndarray:
    """One fast level: ``(N, H, 2H)`` label panoramas x yaws -> ``(N, len(yaw_deg), 3)`` [dice, jaccard, bf].

    The panoramas' resolution is the level.  At the exact scorer's resolution Dice and
    Jaccard equal eq. 9-14 of the gathered perspective images; BF is the approximation
    described in the module docs.
    """
    q = _check_inputs(query, intrinsics, n_classes)
    panos = np.asarray(panoramas)
    if panos.ndim != 3 or panos.shape[2] != 2 * panos.shape[1] or panos.dtype != np.uint8:
        raise ValueError(f"panoramas must be uint8 (N, H, 2H), got {panos.dtype} {panos.shape}")
    yaws = np.atleast_1d(np.asarray(yaw_deg, float))
    H = panos.shape[1]
    pq = _PreparedQuery(q, intrinsics, int(n_classes), bf_threshold_px)
    be = get_backend(backend)
    ref = float(yaws[0])
    n_m, phases, ph_idx = _split_offsets(np.asarray(wrap_deg(yaws - ref), float).reshape(-1), 180.0 / H)
    lo, S = int(n_m.min()), int(n_m.max() - n_m.min() + 1)
    N = len(panos)
    if S <= 2 * len(yaws):  # one window of consecutive shifts per panorama
        level = _Level(pq, H, [(ref + float(p), pitch_deg, roll_deg) for p in phases], S, be, precise=True)
        sc = level.score(_Bands(be, panos, level), np.arange(N), np.full(N, lo))  # (N, n_phases, S, 3)
        return sc[:, ph_idx, n_m - lo]
    # sparse yaws: one single-shift job per (panorama, yaw)
    level = _Level(pq, H, [(ref + float(p), pitch_deg, roll_deg) for p in phases], 1, be, precise=True)
    Y = len(yaws)
    sc = level.score(_Bands(be, panos, level), np.repeat(np.arange(N), Y), np.tile(n_m, N))  # (N*Y, n_phases, 1, 3)
    return sc.reshape(N, Y, -1, 3)[:, np.arange(Y), ph_idx]
