"""Patch a DB's panoramas after a label update: re-cast only the pixels whose rays may meet a change.

With the geometry unchanged, a stored pixel (its label, and its range when the DB stores
depth) can differ under the new model only where its ray's first hit is a changed face.
The changed faces are grouped into 5 m bins (:func:`bins`: cut, for the bounds only, to
edges of at most 5 m; each bin bounded by a ball of centre ``c`` and radius ``r``, padded
by :data:`PAD_M`).  From a position ``p`` a ray can meet a bin only inside the cone of
half-angle ``asin(r / |c - p|)`` about ``c - p``; the pixels whose centres lie in that
cone's elevation band and azimuth range (``asin(sin a / cos el)``; every azimuth where the
band reaches a pole; the whole panorama when ``p`` is inside the ball) are that bin's
*window* (:func:`window_rects`).  The union of a position's windows (:func:`window_mask`)
holds every ray that can see a change, so:

* :func:`affected_positions` (the search) casts a position's window pixels into the new
  model, a sparse probe (every :data:`PROBE_STRIDE`-th row and column) first, and calls the
  position affected as soon as one of them first hits a changed face;
* :func:`patch_unit` re-casts, for each position of a unit, exactly the pixels of its
  windows with the new model and overwrites them in the stored level 0 (labels; ``depth/0``
  when stored), keeps every other pixel, recomputes the coarse levels from the patched level 0
  with the build's :func:`~semvps.db.layout.downsample_pyramid` and writes data then checksums
  as the build's unit writer does.  A position whose windows cover more than
  :data:`WHOLE_SHARE` of its panorama is rendered whole (it then needs none of the stored
  pixels).

A ray cast alone, or among the window's rays, gives the bits it gives in the full panorama's
batch (same float32 origin and direction; checked in tests/test_db_patch.py), so a patched
panorama equals the new model's render bit for bit.  Patching is idempotent (the window
pixels come from the new model whatever is stored there; the others are untouched), which
makes an interrupted update safe to run again.

A refinement (faces replaced by cells that tile them) patches the windows of the cells and
of the replaced faces (the old model's, so the windows do not depend on the cells tiling
exactly), cast in the new model.
"""

from __future__ import annotations

from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..citymodel.scene import Scene
from ..projection import equirect_angles
from ..render import RayCaster, _pano_dirs
from . import layout as L
from .build import write_unit

__all__ = ["BIN_M", "PAD_M", "WHOLE_SHARE", "PROBE_STRIDE", "GIVE_UP_SHARE", "GIVE_UP_SAMPLE", "UnitPatch", "bins",
           "window_rects", "window_mask", "affected_positions", "patch_unit", "patch_units"]

BIN_M = 5.0  # changed faces are grouped into cells of this size for the visibility cones
#: Each bin's ball is padded by this (m): the rays are cast from float32 origins (~1e-5 m off at a few
#: hundred metres from the origin) along float32 directions, and Embree has its own tolerance.
PAD_M = 1e-3
_MARGIN_DEG = 1e-4  # angular slack on the bands and azimuth ranges (float32 directions are off by < 1e-5 deg)
#: A position whose windows cover more than this share of its panorama is rendered whole (its stored
#: pixels are not needed; patching it would save at most half a render).
WHOLE_SHARE = 0.5
#: The search casts every PROBE_STRIDE-th row and column of the windows first: most affected
#: positions are found by 1/64 of their windows' rays.
PROBE_STRIDE = 8
#: :func:`affected_positions` with ``give_up_share``: once at least GIVE_UP_SAMPLE positions are
#: searched and more than this share of them is affected, every position is returned as affected.
#: ``update_database`` no longer gives up (a patch costs the windows, not a render: module docstring
#: of :mod:`semvps.db.follow`); the constant is kept for the API.
GIVE_UP_SHARE = 0.7
GIVE_UP_SAMPLE = 64


def bins(scene: Scene, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding balls (centres (B, 3), radii (B,), local frame, m) of ``scene``'s ``faces``, cut
    (longest-edge bisection, for the bounds only) to edges of at most BIN_M and binned into
    BIN_M cells; the radii padded by PAD_M."""
    faces = np.unique(np.asarray(faces, dtype=np.int64))
    if not len(faces):
        return np.zeros((0, 3)), np.zeros(0)
    tri = scene.triangles_m()[faces]  # (k, 3, 3)
    for _ in range(64):
        el = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)
        big = el.max(1) > BIN_M
        if not big.any():
            break
        t, j = tri[big], el[big].argmax(1)
        r = np.arange(len(t))
        a, b, c = t[r, j], t[r, (j + 1) % 3], t[r, (j + 2) % 3]
        m = 0.5 * (a + b)
        tri = np.concatenate([tri[~big], np.stack([a, m, c], 1), np.stack([m, b, c], 1)])
    cell = np.floor(tri.mean(axis=1) / BIN_M).astype(np.int64)
    _, b = np.unique(cell, axis=0, return_inverse=True)
    b = np.asarray(b).reshape(-1)
    order = np.argsort(b, kind="stable")
    pts = tri[order].reshape(len(tri), 9)
    starts = np.r_[0, np.flatnonzero(np.diff(b[order])) + 1]
    lo = np.minimum.reduceat(np.minimum(np.minimum(pts[:, 0:3], pts[:, 3:6]), pts[:, 6:9]), starts)
    hi = np.maximum.reduceat(np.maximum(np.maximum(pts[:, 0:3], pts[:, 3:6]), pts[:, 6:9]), starts)
    centres = 0.5 * (lo + hi)
    radii = 0.5 * np.linalg.norm(hi - lo, axis=1) + PAD_M  # the box's half-diagonal: the ball holds every corner
    return centres, radii


@dataclass(frozen=True)
class _Angles:
    """Pixel-centre angles of a panorama (semvps.projection's convention): row i at elevation
    90 - (i + 0.5) * 180 / H deg, column j at azimuth -180 + (j + 0.5) * 360 / W deg."""

    height_px: int
    width_px: int
    az_deg: np.ndarray  # (W,)
    el_deg: np.ndarray  # (H,) decreasing
    neg_el_deg: np.ndarray  # (H,) -el_deg, increasing (for searchsorted)

    @staticmethod
    def of(height_px: int, width_px: int) -> "_Angles":
        az, el = equirect_angles(height_px, width_px)
        return _Angles(int(height_px), int(width_px), az, el, -el)


def window_rects(position_m, centres: np.ndarray, radii: np.ndarray, height_px: int, width_px: int,
                 angles: _Angles | None = None) -> np.ndarray | None:
    """The windows of the balls seen from ``position_m`` (local frame) as pixel rectangles
    (K, 5) int64 ``(ball, row0, row1, col0, col1)``, half-open, a ball's azimuth range split in
    two where it wraps; ``None`` where the position lies inside a ball (the whole panorama)."""
    ang = angles or _Angles.of(height_px, width_px)
    w = ang.width_px
    d = np.asarray(centres, dtype=np.float64).reshape(-1, 3) - np.asarray(position_m, dtype=np.float64).reshape(3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    dist = np.linalg.norm(d, axis=1)
    if (dist <= r * (1 + 1e-9) + 1e-6).any():
        return None
    a = np.arcsin(np.clip(r / dist, 0.0, 1.0))
    el_c = np.arcsin(np.clip(d[:, 2] / dist, -1.0, 1.0))
    lo, hi = np.degrees(el_c - a) - _MARGIN_DEG, np.degrees(el_c + a) + _MARGIN_DEG
    r0 = np.searchsorted(ang.neg_el_deg, -hi, side="left")  # first row with el <= hi
    r1 = np.searchsorted(ang.neg_el_deg, -lo, side="right")  # past the last row with el >= lo
    keep = r1 > r0
    pole = keep & ((hi >= 90.0) | (lo <= -90.0))  # the band reaches a pole: every azimuth
    band = np.flatnonzero(keep & ~pole)
    out = [np.column_stack([np.flatnonzero(pole), r0[pole], r1[pole], np.zeros(int(pole.sum()), np.int64),
                            np.full(int(pole.sum()), w, np.int64)])]
    if len(band):
        az_c = np.degrees(np.arctan2(d[band, 0], d[band, 1]))
        half = np.degrees(np.arcsin(np.minimum(1.0, np.sin(a[band]) / np.cos(el_c[band])))) + _MARGIN_DEG
        # columns j whose centre azimuth -180 + (j + 0.5) * 360 / W lies within half of az_c (cyclic)
        j0 = np.ceil((az_c - half + 180.0) * w / 360.0 - 0.5).astype(np.int64)
        j1 = np.floor((az_c + half + 180.0) * w / 360.0 - 0.5).astype(np.int64) + 1  # past the last
        full = j1 - j0 >= w
        start = np.where(full, 0, np.mod(j0, w))
        stop = np.where(full, w, start + (j1 - j0))
        wrap = stop > w
        out.append(np.column_stack([band, r0[band], r1[band], start, np.minimum(stop, w)]))
        bw = band[wrap]
        out.append(np.column_stack([bw, r0[bw], r1[bw], np.zeros(len(bw), np.int64), stop[wrap] - w]))
    return np.concatenate(out).astype(np.int64)


def window_mask(position_m, centres: np.ndarray, radii: np.ndarray, height_px: int, width_px: int,
                angles: _Angles | None = None) -> np.ndarray:
    """(H, W) bool: the union of the windows of the balls seen from ``position_m`` (module docstring)."""
    rects = window_rects(position_m, centres, radii, height_px, width_px, angles)
    if rects is None:
        return np.ones((height_px, width_px), bool)
    mask = np.zeros((height_px, width_px), bool)
    for _, r0, r1, c0, c1 in rects.tolist():
        mask[r0:r1, c0:c1] = True
    return mask


def _probe(height_px: int, width_px: int) -> np.ndarray:
    """(H * W,) bool: the probe pixels (every PROBE_STRIDE-th row and column)."""
    g = np.zeros((height_px, width_px), bool)
    g[::PROBE_STRIDE, ::PROBE_STRIDE] = True
    return g.reshape(-1)


def _search_one(caster: RayCaster, p: np.ndarray, centres, radii, is_changed, ang: _Angles, dirs, probe) -> tuple[bool, int]:
    """(affected, rays cast) of one position: its window pixels cast, the probe first."""
    idx = np.flatnonzero(window_mask(p, centres, radii, ang.height_px, ang.width_px, ang).reshape(-1))
    first = probe[idx]
    n = 0
    for part in (idx[first], idx[~first]):
        if not len(part):
            continue
        prim = caster.cast(p, dirs[part]).prim
        n += len(part)
        if is_changed[prim[prim >= 0]].any():
            return True, n
    return False, n


def affected_positions(caster: RayCaster, positions_m: np.ndarray, faces: np.ndarray, height_px: int, width_px: int,
                       progress: Callable[[int, int], None] | None = None,
                       give_up_share: float | None = None, n_workers: int = 1) -> tuple[np.ndarray, int]:
    """(N,) bool: the positions (local frame) some of whose panorama pixels see one of
    ``faces`` first in ``caster``'s scene, and the number of rays cast (module docstring).

    ``give_up_share``: the positions are searched in a fixed random order, and once at least
    :data:`GIVE_UP_SAMPLE` are searched and more than this share of them is affected, every
    position is returned as affected.  ``n_workers`` positions are searched at a time."""
    pos = np.asarray(positions_m, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(pos), bool)
    faces = np.unique(np.asarray(faces, dtype=np.int64))
    if not len(faces) or not len(pos):
        return out, 0
    is_changed = np.zeros(caster.scene.n_faces, bool)
    is_changed[faces] = True
    centres, radii = bins(caster.scene, faces)
    ang = _Angles.of(height_px, width_px)
    dirs = _pano_dirs(height_px, width_px).reshape(-1, 3)  # the build's own rays
    probe = _probe(height_px, width_px)
    order = np.random.default_rng(0).permutation(len(pos)) if give_up_share is not None else np.arange(len(pos))
    n_rays = 0
    with ThreadPoolExecutor(max(1, int(n_workers)), thread_name_prefix="semvps-search") as ex:
        for b0 in range(0, len(pos), GIVE_UP_SAMPLE):
            if give_up_share is not None and b0 >= GIVE_UP_SAMPLE and out.sum() > give_up_share * b0:
                out[:] = True
                break
            batch = order[b0:b0 + GIVE_UP_SAMPLE].tolist()
            for i, (hit, n) in zip(batch, ex.map(lambda i: _search_one(caster, pos[i], centres, radii, is_changed, ang, dirs,
                                                                        probe), batch)):
                out[i] = hit
                n_rays += n
            if progress:
                progress(min(len(pos), b0 + GIVE_UP_SAMPLE), len(pos))
    if progress:
        progress(len(pos), len(pos))
    return out, n_rays


@dataclass
class UnitPatch:
    """What patching a unit did: its positions, those patched (window pixels re-cast), those
    rendered whole, and the rays cast."""

    n_positions: int = 0
    n_patched: int = 0
    n_whole: int = 0
    pixels_cast: int = 0

    def add(self, o: "UnitPatch") -> None:
        self.n_positions += o.n_positions
        self.n_patched += o.n_patched
        self.n_whole += o.n_whole
        self.pixels_cast += o.pixels_cast


def patch_unit(caster: RayCaster, arrs: dict, spec, positions: np.ndarray, u: int, centres: np.ndarray,
               radii: np.ndarray) -> UnitPatch:
    """Patch unit ``u`` of the DB opened as ``arrs`` (``build._open_arrays``; ``spec`` its
    ``build._Spec``) to ``caster``'s model: the window pixels of the balls (``centres``,
    ``radii``) re-cast, the rest kept, the coarse levels recomputed, data then checksums written."""
    h, w = spec.height_px, spec.width_px
    s, e = u * spec.chunk, min(spec.n_positions, (u + 1) * spec.chunk)
    n = e - s
    key0 = spec.levels[0][0]
    labs = np.array(arrs[key0][s:e], dtype=np.uint8)  # (n, H, W), a writable copy
    dep = np.array(arrs["depth/0"][s:e], dtype=np.float16) if spec.depth else None
    if labs.shape != (n, h, w) or (dep is not None and dep.shape != (n, h, w)):
        raise L.DatabaseError(f"unit {u}: stored level 0 has shape {labs.shape}, expected {(n, h, w)}")
    ang = _Angles.of(h, w)
    dirs = _pano_dirs(h, w).reshape(-1, 3)
    lab_flat = labs.reshape(n, -1)
    dep_flat = dep.reshape(n, -1) if dep is not None else None
    rep = UnitPatch(n_positions=n)
    for k in range(n):
        p = positions[s + k]
        mask = window_mask(p, centres, radii, h, w, ang).reshape(-1)
        n_px = int(mask.sum())
        if n_px > WHOLE_SHARE * h * w:
            r = caster.panorama(p, h, w, with_range=spec.depth)  # what build._render_unit casts
            labs[k] = r.labels
            if dep is not None:
                dep[k] = r.range_m.astype(np.float16)
            rep.n_whole += 1
            rep.pixels_cast += h * w
        elif n_px:
            idx = np.flatnonzero(mask)
            r = caster.render_dirs(p, dirs[idx], with_range=spec.depth)  # the same rays, a subset of the batch
            lab_flat[k, idx] = r.labels
            if dep_flat is not None:
                dep_flat[k, idx] = r.range_m.astype(np.float16)
            rep.n_patched += 1
            rep.pixels_cast += n_px
    write_unit(arrs, spec, s, e, labs, dep)  # as a build writes it: data first, the checksums last
    return rep


def patch_units(caster: RayCaster, arrs: dict, spec, positions: np.ndarray, todo: np.ndarray, centres: np.ndarray,
                radii: np.ndarray, n_workers: int, on_done: Callable[[int], None]) -> UnitPatch:
    """:func:`patch_unit` of every unit in ``todo`` on ``n_workers`` threads (Embree releases the
    GIL), at most two units a worker in flight; ``on_done(positions)`` after each unit."""
    total = UnitPatch()
    it = iter(np.asarray(todo, dtype=np.int64).tolist())
    n_workers = max(1, int(n_workers))
    with ThreadPoolExecutor(max_workers=n_workers, thread_name_prefix="semvps-patch") as ex:
        inflight = set()

        def submit() -> None:
            u = next(it, None)
            if u is not None:
                inflight.add(ex.submit(patch_unit, caster, arrs, spec, positions, u, centres, radii))

        for _ in range(2 * n_workers):
            submit()
        try:
            while inflight:
                fin, inflight = wait(inflight, return_when=FIRST_COMPLETED)
                for f in fin:
                    r = f.result()
                    total.add(r)
                    on_done(r.n_positions)
                    submit()
        except BaseException:
            for f in inflight:
                f.cancel()
            raise
    return total
