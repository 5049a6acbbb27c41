"""The ground a model without terrain gets: a TIN through its buildings' base points.

:func:`building_components` splits a mesh into buildings by connectivity after welding
coincident vertices (1 cm: meshes that write every face with its own vertices, building
parts that touch); :func:`base_points` finds the points where the buildings meet the
ground; :func:`ground_surface` triangulates them into the ground part of a Scene and says
how (:class:`GroundInfo`).

Base points.  For city objects (CityJSON / CityGML buildings) each object's vertices within
0.3 m of its lowest one (a building's footprint at its ground level).  For meshes, whose
objects are not buildings (one mesh for a district, an OBJ grouped by material), a vertex is
a base point when it is at the bottom of a wall (within 0.3 m of the lowest corner of a
near-vertical face it belongs to, and no wall goes on below it: a ray through the face's
plane just below the corner hits nothing; facades tiled in rows of panels have such
corners at every row), nothing of the model lies below it (no vertex of its column lower
by more than 0.3 m, no surface hit by a ray cast down from 5 cm below it: a building part
on a roof, a chimney or a dormer is no base), and it is not far above its
neighbours (an arcade's underside: more than 2 m + 25 % of the distance above the median of
its 12 nearest base points).  This follows a sloping street along every wall, not only at
each building's lowest corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GroundInfo", "building_components", "base_points", "object_base_points", "ground_surface", "ground_quad",
           "WELD_TOL_M", "BASE_TOL_M"]

#: Vertices closer than this are one vertex when a mesh is split into buildings.
WELD_TOL_M = 0.01
#: A base point is within this of the lowest corner (of its object, or of its wall face).
BASE_TOL_M = 0.3


@dataclass
class GroundInfo:
    """How a model's ground was made (``ModelReport.ground``)."""

    method: str  # "terrain file", "own terrain", "tin", "flat", "none"
    relief_m: float | None = None  # highest minus lowest height of the ground's points (None: not measured)
    bases: int = 0  # objects / mesh buildings whose base points the TIN goes through
    base_points: int = 0
    buildings: int | None = None  # buildings a mesh was split into (None: not a mesh split)
    source: str = ""  # the terrain file, when one was given

    def line(self) -> str:
        """One line for ``semvps inspect``."""
        if self.method == "terrain file":
            s = f"terrain file {self.source}"
        elif self.method == "own terrain":
            s = "the model's own terrain"
        elif self.method == "tin":
            s = f"TIN through {self.bases} building bases ({self.base_points} points)"
        elif self.method == "flat":
            s = "flat, at the lowest vertex (fewer than 3 building bases)"
        else:
            s = "none"
        if self.buildings is not None:
            s += f"; mesh split into {self.buildings} buildings (welded at {WELD_TOL_M * 100:g} cm)"
        return s + (f"; relief {self.relief_m:.1f} m" if self.relief_m is not None else "")

    def to_dict(self) -> dict:
        relief = None if self.relief_m is None else round(float(self.relief_m), 3)
        return {"method": self.method, "relief_m": relief, "bases": int(self.bases),
                "base_points": int(self.base_points), "buildings": self.buildings, "source": self.source,
                "description": self.line()}


def _row_ids(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer rows (N, k) -> (index of each distinct row's first occurrence, (N,) id of
    each row's distinct value): np.unique(axis=0) through one int64 key (much faster)."""
    q = np.asarray(q, np.int64)
    if not len(q):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo = q.min(axis=0)
    dims = q.max(axis=0) - lo + 1
    if float(np.prod(dims.astype(np.float64))) < 2.0**62:
        key = np.ravel_multi_index(tuple((q - lo).T), tuple(int(d) for d in dims))
        _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    else:
        _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    return first, np.asarray(inv).reshape(-1)


def _mm(p: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(p, np.float64) * 1000.0).astype(np.int64)


def building_components(verts: np.ndarray, faces: np.ndarray, tol_m: float = WELD_TOL_M) -> tuple[int, np.ndarray]:
    """Split a triangle mesh into connected components after welding vertices closer than
    ``tol_m`` (two quantizations half a cell apart, so that no pair within ``tol_m`` is cut
    by a cell boundary in both). Returns ``(n, (F,) component of each face)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(faces, np.int64).reshape(-1, 3)
    nf = len(F)
    if not nf:
        return 0, np.zeros(0, np.int64)
    V = np.asarray(verts, np.float64)
    keys = []
    off = 0
    for q in (np.round(V / tol_m), np.floor(V / tol_m)):
        _, k = _row_ids(q.astype(np.int64))
        keys.append(k + off)
        off += int(k.max()) + 1
    rows = np.tile(np.repeat(np.arange(nf), 3), 2)
    cols = nf + np.concatenate([keys[0][F.reshape(-1)], keys[1][F.reshape(-1)]])
    n = nf + off
    g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    u, fc = np.unique(comp[:nf], return_inverse=True)
    return len(u), np.asarray(fc).reshape(-1)


def object_base_points(verts: np.ndarray, faces: np.ndarray, obj: np.ndarray) -> list[np.ndarray]:
    """Per object id >= 0: its vertices within :data:`BASE_TOL_M` of its lowest one."""
    out = []
    F = np.asarray(faces, np.int64)
    o = np.asarray(obj)
    for k in np.unique(o[o >= 0]):
        vv = verts[np.unique(F[o == k])]
        out.append(vv[vv[:, 2] <= vv[:, 2].min() + BASE_TOL_M])
    return out


def base_points(verts: np.ndarray, faces: np.ndarray, wall_max_nz: float = 0.5) -> np.ndarray:
    """(K, 3) base points of a mesh of buildings (see the module docstring)."""
    return _base_points_and_faces(verts, faces, wall_max_nz)[0]


def _base_points_and_faces(verts: np.ndarray, faces: np.ndarray, wall_max_nz: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """:func:`base_points` and, per point, a face it is a corner of (its building)."""
    V = np.asarray(verts, np.float64)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    none = (np.zeros((0, 3)), np.zeros(0, np.int64))
    if not len(F):
        return none
    t = V[F]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    ln = np.linalg.norm(n, axis=1)
    ok = ln > 1e-12
    nz = np.abs(n[:, 2]) / np.where(ok, ln, 1.0)
    wall = ok & (nz < wall_max_nz)
    if not wall.any():
        return none
    from ..render import RayCaster  # same layer; imported here, not at module import
    from .scene import Scene

    tw = t[wall]
    nw = n[wall] / ln[wall][:, None]
    low = tw[:, :, 2] <= tw[:, :, 2].min(axis=1, keepdims=True) + BASE_TOL_M
    fi, ci = np.nonzero(low)
    pv = tw[fi, ci]
    face_of = np.flatnonzero(wall)[fi]  # the mesh face of each wall corner
    sc = Scene(V, F, np.zeros(len(F), np.uint8), name="ground-probe")
    with RayCaster(sc, n_threads=1) as rc:
        # the wall goes on below the corner? A ray from 2 cm in front of the face, 2 cm into
        # its span from the corner and 5 cm below it, through the face's plane at 45 deg down
        nh = nw[fi].copy()
        nh[:, 2] = 0.0
        nh /= np.maximum(np.linalg.norm(nh, axis=1), 1e-12)[:, None]
        inward = tw[fi].mean(axis=1) - pv
        inward[:, 2] = 0.0
        inward -= np.einsum("ij,ij->i", inward, nh)[:, None] * nh
        inward /= np.maximum(np.linalg.norm(inward, axis=1), 1e-12)[:, None]
        start = pv + 0.02 * nh + 0.02 * inward - np.array([0.0, 0.0, 0.05])
        d = -nh - np.array([0.0, 0.0, 1.0])
        d /= np.linalg.norm(d, axis=1)[:, None]
        h = rc.cast(start, d)
        below = (h.prim >= 0) & (h.t < 0.1)
        first, inv = _row_ids(_mm(pv))
        ukey = np.round(pv[first], 3)
        bad = np.zeros(len(ukey), bool)
        np.logical_or.at(bad, inv, below)
        cand, cface = ukey[~bad], face_of[first][~bad]
        # nothing of the model in the candidate's column lower by more than BASE_TOL_M
        cell = 0.05
        used = np.zeros(len(V), bool)
        used[F.reshape(-1)] = True  # the vertices faces use (np.unique(F), without its sort)
        allv = V[used]
        ckey = np.round(allv[:, :2] / cell).astype(np.int64)
        qkey = np.round(cand[:, :2] / cell).astype(np.int64)
        kfirst, kinv = _row_ids(np.concatenate([ckey, qkey]))
        colmin = np.full(len(kfirst), np.inf)
        np.minimum.at(colmin, kinv[:len(ckey)], allv[:, 2])
        keep = colmin[kinv[len(ckey):]] >= cand[:, 2] - BASE_TOL_M
        cand, cface = cand[keep], cface[keep]
        if not len(cand):
            return cand, cface
        # nothing below: a ray cast down from 5 cm below the point hits no surface (a part on a roof)
        h = rc.cast(cand - np.array([0.0, 0.0, 0.05]), np.broadcast_to([0.0, 0.0, -1.0], cand.shape))
    keep = ~(h.prim >= 0)
    cand, cface = cand[keep], cface[keep]
    keep = _not_high_outliers(cand)
    return cand[keep], cface[keep]


def _not_high_outliers(p: np.ndarray, k: int = 12, rise_m: float = 2.0, grade: float = 0.25) -> np.ndarray:
    """(K,) False for points more than ``rise_m + grade * d`` above the median of their ``k``
    nearest neighbours (``d``: the median distance to them)."""
    if len(p) <= k:
        return np.ones(len(p), bool)
    from scipy.spatial import cKDTree

    d, idx = cKDTree(p[:, :2]).query(p[:, :2], k=k + 1)
    zn = np.median(p[idx[:, 1:], 2], axis=1)
    dn = np.median(d[:, 1:], axis=1)
    return p[:, 2] <= zn + rise_m + grade * dn


def ground_quad(lo: np.ndarray, hi: np.ndarray, margin: float, origin: np.ndarray, cls: int) -> dict:
    x0, y0, x1, y1, z = lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin, lo[2]
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]) - origin
    return {"verts": v, "faces": np.array([[0, 1, 2], [0, 2, 3]]), "obj": np.full(2, -1, np.int32),
            "cls": np.full(2, cls, np.uint8), "tex": np.full(2, -1, np.int32), "uv": None}


def ground_surface(parts: list[dict], lo: np.ndarray, hi: np.ndarray, margin: float, origin: np.ndarray, cls: int,
                   ) -> tuple[dict, GroundInfo]:
    """A terrain guessed from the buildings: a Delaunay TIN through their base points,
    extended ``margin`` beyond the bbox at the nearest base height. A part with
    ``part["mesh"]`` True (a mesh reader's) gives :func:`base_points` and is split into
    buildings (:func:`building_components`); a part of city objects gives each object's
    lowest points. On a sloping site (Zurich: 396-621 m) a flat quad at the lowest vertex
    would put most streets tens of metres above "the ground"; the TIN follows them. Falls
    back to the flat quad with fewer than 3 bases."""
    from scipy.spatial import Delaunay, QhullError, cKDTree

    pts: list[np.ndarray] = []
    n_bases = 0
    n_buildings = None
    for p in parts:
        v, f = p["verts"], p["faces"]
        if p.get("mesh", False):
            nb, comp = building_components(v, f)
            n_buildings = (n_buildings or 0) + nb
            bp, bface = _base_points_and_faces(v, f)
            if len(bp):
                pts.append(bp)
                # bases: the buildings that gave base points (a point is a corner of its face, so of
                # that face's building: vertices within the weld tolerance are one building)
                n_bases += len(np.unique(comp[bface]))
        else:
            ob = object_base_points(v, f, p["obj"])
            pts.extend(ob)
            n_bases += len(ob)
    base = np.concatenate(pts) if pts else np.zeros((0, 3))
    first, _ = _row_ids(_mm(base[:, :2]))
    if n_bases < 3 or len(first) < 3:
        g = ground_quad(lo, hi, margin, origin, cls)
        return g, GroundInfo("flat", 0.0, n_bases, len(base), n_buildings)
    base = base[np.sort(first)]
    x0, y0, x1, y1 = lo[0] - margin - origin[0], lo[1] - margin - origin[1], hi[0] + margin - origin[0], hi[1] + margin - origin[1]
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    _, near = cKDTree(base[:, :2]).query(corners)
    v = np.concatenate([base, np.column_stack([corners, base[near, 2]])])
    try:
        tri = Delaunay(v[:, :2]).simplices
    except QhullError:
        g = ground_quad(lo, hi, margin, origin, cls)
        return g, GroundInfo("flat", 0.0, n_bases, len(base), n_buildings)
    g = {"verts": v, "faces": tri.astype(np.int64), "obj": np.full(len(tri), -1, np.int32),
         "cls": np.full(len(tri), cls, np.uint8), "tex": np.full(len(tri), -1, np.int32), "uv": None}
    return g, GroundInfo("tin", float(np.ptp(base[:, 2])), n_bases, len(base), n_buildings)

