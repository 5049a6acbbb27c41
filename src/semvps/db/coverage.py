"""Where a model (and a panorama DB built from it) can answer: distance to its building
surfaces, the buildings' extent, street positions to try, and the part of a search region a
DB covers.

A model's added ground reaches far beyond its buildings (a ground TIN around a CityJSON
tile, ~1 km), but a camera there sees no building to match: the coverage of a model is its
*building surfaces* (walls: faces within 45° of vertical and at least ``MIN_WALL_HEIGHT_M``
tall), plus a margin. Everything is in the scene's local frame (x east, y north, metres).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .area import Area
from .layout import DatabaseError

#: A prior or an answer farther than this from every building surface has nothing to match.
DEFAULT_MAX_BUILDING_DISTANCE_M = 50.0
MIN_WALL_HEIGHT_M = 1.0
_SAMPLE_STEP_M = 1.0


def wall_samples_xy(scene, step_m: float = _SAMPLE_STEP_M) -> np.ndarray:
    """(K, 2) local xy points along the footprints of the scene's walls, at most ``step_m`` apart
    (each wall triangle's edges, sampled): a KD-tree on them gives the distance to the nearest
    building surface within ``step_m / 2``. Cached on the scene."""
    key = (scene.vertices_m, scene.faces, float(step_m))
    hit = getattr(scene, "_semvps_wall_xy", None)
    if hit is not None and hit[0][0] is key[0] and hit[0][1] is key[1] and hit[0][2] == key[2]:
        return hit[1]
    tri = scene.vertices_m[scene.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    z = tri[:, :, 2]
    wall = (np.abs(n[:, 2]) < 0.7071 * np.maximum(norm, 1e-12)) & (z.max(axis=1) - z.min(axis=1) >= MIN_WALL_HEIGHT_M)
    t = tri[wall][:, :, :2]
    pts = [np.zeros((0, 2))]
    for a, b in ((0, 1), (1, 2), (2, 0)):
        p0, p1 = t[:, a], t[:, b]
        k = np.maximum(1, np.ceil(np.linalg.norm(p1 - p0, axis=1) / step_m).astype(np.int64))
        rep = np.repeat(np.arange(len(t)), k + 1)
        frac = np.concatenate([np.linspace(0.0, 1.0, int(m) + 1) for m in k]) if len(k) else np.zeros(0)
        pts.append(p0[rep] + (p1[rep] - p0[rep]) * frac[:, None])
    out = np.unique(np.round(np.concatenate(pts), 2), axis=0)
    try:
        object.__setattr__(scene, "_semvps_wall_xy", (key, out))
    except (AttributeError, TypeError):
        pass
    return out


def _tree(scene):
    from scipy.spatial import cKDTree

    hit = getattr(scene, "_semvps_wall_tree", None)
    pts = wall_samples_xy(scene)
    if hit is not None and hit[0] is pts:
        return hit[1]
    tree = cKDTree(pts) if len(pts) else None
    try:
        object.__setattr__(scene, "_semvps_wall_tree", (pts, tree))
    except (AttributeError, TypeError):
        pass
    return tree


def distance_to_buildings_m(scene, xy_m) -> np.ndarray:
    """Horizontal distance (m) from each local (x, y) (or (x, y, z)) to the nearest building
    surface of ``scene`` (to within 0.5 m); inf when the scene has no walls. A scalar for one point."""
    a = np.asarray(xy_m, dtype=float)
    one = a.ndim == 1
    p = a.reshape(-1, a.shape[-1])[:, :2]
    tree = _tree(scene)
    d = np.full(len(p), np.inf) if tree is None else tree.query(p, k=1)[0]
    return float(d[0]) if one else d


def buildings_extent(scene, margin_m: float = DEFAULT_MAX_BUILDING_DISTANCE_M) -> Area | None:
    """The box around the scene's building surfaces grown by ``margin_m`` (local frame): what a
    coverage polygon should show (the added ground beyond it has nothing to match). None
    without walls."""
    pts = wall_samples_xy(scene)
    if not len(pts):
        return None
    lo, hi = pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m
    return Area.box(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def far_from_buildings_reason(scene, xy_m, what: str, max_distance_m: float = DEFAULT_MAX_BUILDING_DISTANCE_M) -> str:
    """'' when ``xy_m`` (local) lies within ``max_distance_m`` of a building surface, else the
    reason a localization there must fail (naming ``what``: "the prior", "the answer")."""
    d = distance_to_buildings_m(scene, np.asarray(xy_m, float)[:2])
    if d <= max_distance_m:
        return ""
    far = "the model has no building surfaces" if not np.isfinite(d) else f"the nearest building surface is {d:.0f} m away"
    return (f"{what} is farther than {max_distance_m:g} m from every building of the model ({far}): "
            "nothing to match there")


@dataclass(frozen=True)
class StreetPosition:
    """A free camera position of a model to try (local frame and model CRS), with how much
    wall lies within ``radius_m`` of it (metres of wall footprint) and the nearest wall."""

    position_local_m: tuple[float, float, float]
    position_model_m: tuple[float, float, float]
    wall_length_m: float
    nearest_wall_m: float
    latlon: tuple[float, float] | None = None


def street_positions(caster, n: int = 5, *, spacing_m: float = 2.0, radius_m: float = 30.0,
                     min_separation_m: float = 25.0, height_m: float = 1.5, max_cells: int = 60,
                     min_wall_distance_m: float = 2.0) -> list[StreetPosition]:
    """Up to ``n`` free camera positions (``height_m`` above the ground, off the walls) with the
    most building wall within ``radius_m``, at least ``min_separation_m`` apart: street positions
    of a model to try ``render`` / ``localize`` at. The grid (``spacing_m``) is planned only in
    20 m cells next to walls (at most ``max_cells`` of them, the most walled first), so a
    city-wide model of scattered buildings costs as little as a street; positions closer than
    ``min_wall_distance_m`` to a wall are not proposed."""
    from scipy.spatial import cKDTree

    from .build import plan_grid

    scene = caster.scene
    walls = wall_samples_xy(scene)
    if not len(walls):
        return []
    cell = 20.0
    keys, counts = np.unique(np.floor(walls / cell).astype(np.int64), axis=0, return_counts=True)
    keys = keys[np.argsort(-counts, kind="stable")[:max_cells]]
    found = []
    for x0, y0 in (keys.astype(float) * cell).tolist():  # one small plan per cell: the cells' union may span a city
        try:
            found.append(plan_grid(caster, Area.box(x0, y0, x0 + cell, y0 + cell), spacing_m=spacing_m,
                                   height_m=height_m).positions_local)
        except DatabaseError:
            continue
    pos = np.concatenate(found) if found else np.zeros((0, 3))
    if not len(pos):
        return []
    near = cKDTree(walls)
    counts = np.array([len(v) for v in near.query_ball_point(pos[:, :2], radius_m)], float) * _SAMPLE_STEP_M
    dmin = near.query(pos[:, :2], k=1)[0]
    counts[dmin < min_wall_distance_m] = 0.0  # not pressed against a wall
    order = np.argsort(-counts, kind="stable")
    chosen: list[int] = []
    for i in order:
        if counts[i] <= 0 or len(chosen) >= n:
            break
        if all(np.hypot(*(pos[i, :2] - pos[j, :2])) >= min_separation_m for j in chosen):
            chosen.append(int(i))
    geo = None
    if scene.crs:
        from ..geo import GeoFrame

        geo = GeoFrame(scene.crs, tuple(float(v) for v in scene.origin_m))
    out = []
    for i in chosen:
        p = pos[i]
        pm = np.asarray(p, float) + np.asarray(scene.origin_m, float)
        ll = None
        if geo is not None:
            lat, lon, _ = geo.latlon_from_local(p)
            ll = (lat, lon)
        out.append(StreetPosition(tuple(float(v) for v in p), tuple(float(v) for v in pm), float(counts[i]), float(dmin[i]), ll))
    return out


@dataclass(frozen=True)
class DBCoverage:
    """A search's candidates split by a panorama DB: ``covered`` (the DB's own positions, read
    from it) and ``uncovered`` (free positions of the region outside the DB's area, to be
    rendered); :meth:`merged` is the one CandidateSet to search, :meth:`to_json` what the
    search report states."""

    covered: object  # CandidateSet
    uncovered: object  # CandidateSet
    n_covered: int
    n_uncovered: int

    def merged(self):
        c, u = self.covered, self.uncovered
        g = None
        if c.ground_m is not None or u.ground_m is not None:
            g = np.concatenate([_ground(c), _ground(u)])
        return replace(c, positions_m=np.concatenate([np.asarray(c.positions_m, float).reshape(-1, 3),
                                                      np.asarray(u.positions_m, float).reshape(-1, 3)]),
                       grid_ij=np.concatenate([np.asarray(c.grid_ij).reshape(-1, 2), np.asarray(u.grid_ij).reshape(-1, 2)]),
                       ground_m=g)

    def to_json(self) -> dict:
        return {"db_positions": self.n_covered, "rendered_positions": self.n_uncovered,
                "note": ("" if not self.n_uncovered else
                         f"{self.n_uncovered} positions of the region lie outside the panorama DB's area and were rendered")}


def _ground(c) -> np.ndarray:
    return np.full(len(c.positions_m), np.nan) if c.ground_m is None else np.asarray(c.ground_m, float)


def db_area(db) -> Area | None:
    """The area a DB was built over (local frame), from its metadata; None when not recorded."""
    meta = getattr(db, "meta", None) or {}
    a = meta.get("area") or (meta.get("grid") or {}).get("area")
    return Area.from_json(a) if a else None


def describe_db_extent(db) -> str:
    """The DB's extent in words (model-CRS box of its positions)."""
    p = np.asarray(db.positions_local, float)
    if not len(p):
        return f"panorama DB {db.path} holds no positions"
    lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
    o = np.asarray(db.origin_m, float)
    return (f"panorama DB {db.path} covers model-CRS E {lo[0] + o[0]:.1f}..{hi[0] + o[0]:.1f}, "
            f"N {lo[1] + o[1]:.1f}..{hi[1] + o[1]:.1f} ({len(p)} positions)")


def db_lattice_pose(db, pose):
    """``pose`` moved to the DB grid node nearest it (x, y): rendered candidates made around it
    (:func:`semvps.search.candidates.make_candidates`) lie on the DB's lattice, so that
    :func:`split_by_db` can match them to stored positions and ``grid_ij`` is one lattice."""
    s = float(db.spacing_m)
    p = np.asarray(pose.position_m, float)
    return replace(pose, position_m=(float(np.round(p[0] / s) * s), float(np.round(p[1] / s) * s), float(p[2])))


def split_by_db(db, rendered, tol_m: float | None = None, *, render_unstored: bool = False) -> DBCoverage:
    """Split the candidates a region would have without a DB (``rendered``: a CandidateSet of
    :func:`semvps.search.candidates.make_candidates` around :func:`db_lattice_pose`) into those
    the DB holds (a stored position at the same x, y within ``tol_m``; the DB's position and
    camera height are used) and those outside the DB's area (kept, to be rendered). Nodes inside
    the DB's area that the DB left out (a building, a wall) are dropped: the DB decided them;
    with ``render_unstored`` (a grid finer than the DB's, whose nodes ``make_candidates`` has
    already checked) they are kept and rendered too."""
    from scipy.spatial import cKDTree

    if tol_m is None:
        tol_m = 0.25 * float(db.spacing_m)
    pos = np.asarray(rendered.positions_m, float).reshape(-1, 3)
    stored = stored_near(db, pos, tol_m)
    if len(pos) and len(stored):
        d, idx = cKDTree(stored[:, :2]).query(pos[:, :2], k=1)
        hit = d <= tol_m
    else:
        idx, hit = np.zeros(len(pos), np.int64), np.zeros(len(pos), bool)
    area = db_area(db)
    inside = area.contains(pos[:, :2]) if (area is not None and len(pos)) else hit.copy()
    unc_sel = ~hit if render_unstored else ~hit & ~inside
    cov = _subset(rendered, hit, stored[idx[hit]])
    unc = _subset(rendered, unc_sel, None)
    return DBCoverage(cov, unc, int(hit.sum()), int(unc_sel.sum()))


def stored_near(db, points_m: np.ndarray, tol_m: float) -> np.ndarray:
    """(K, 3) the DB's stored positions that may lie within ``tol_m`` (x, y) of one of
    ``points_m``: one ``within`` query around the points' bounding disc (a tiled DB reads only
    the tiles it touches; a single DB's KD-tree answers it)."""
    p = np.asarray(points_m, float).reshape(len(points_m), -1)[:, :2]
    if not len(p):
        return np.zeros((0, 3))
    c = 0.5 * (p.min(axis=0) + p.max(axis=0))
    r = float(np.hypot(*(p - c).T).max()) + float(tol_m)
    return np.asarray(db.positions_local[db.within(c, r)], float).reshape(-1, 3)


def _subset(c, sel: np.ndarray, positions: np.ndarray | None):
    """The positions ``sel`` of a CandidateSet (replaced by the DB's stored ones when given;
    their ground is then unknown, as from a DB); the rotations are shared."""
    pos = np.asarray(c.positions_m, float).reshape(-1, 3)[sel] if positions is None else np.asarray(positions, float)
    g = None if c.ground_m is None else np.asarray(c.ground_m, float)[sel]
    if positions is not None and g is not None:
        g = np.full(len(pos), np.nan)
    return replace(c, positions_m=pos.reshape(-1, 3), grid_ij=np.asarray(c.grid_ij).reshape(-1, 2)[sel], ground_m=g)


class DBOrRenderedPanoramas:
    """A PanoramaProvider: the DB's stored panoramas where a position is one of its own, the
    ``rendered`` provider's elsewhere (the part of a region outside the DB's area)."""

    def __init__(self, db, rendered, tol_m: float = 1e-3, stored=None):
        # ``stored``: the provider of the DB's panoramas (default the DB; its class-mapped view, say)
        self.db, self.rendered, self.tol_m = db, rendered, float(tol_m)
        self.stored = db if stored is None else stored
        self.levels = getattr(self.stored, "levels", None)
        self._heights = {int(lv["height_px"]) for lv in self.levels} if self.levels else None

    def panoramas(self, positions_m: np.ndarray, height_px: int) -> np.ndarray:
        from scipy.spatial import cKDTree

        p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
        if not len(p):
            return self.rendered.panoramas(p, height_px)
        if self._heights is not None and int(height_px) not in self._heights:
            return self.rendered.panoramas(p, height_px)
        stored = stored_near(self.db, p, self.tol_m)
        d = cKDTree(stored).query(p, k=1)[0] if len(stored) else np.full(len(p), np.inf)
        in_db = d <= self.tol_m
        if in_db.all():
            return self.stored.panoramas(p, height_px)
        out = None
        for sel, src in ((in_db, self.stored), (~in_db, self.rendered)):
            if not sel.any():
                continue
            part = src.panoramas(p[sel], height_px)
            if out is None:
                out = np.zeros((len(p), *part.shape[1:]), part.dtype)
            out[sel] = part
        return out
