"""Polygons with holes -> triangles: Newell normal, plane projection, mapbox_earcut."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Triangulation", "triangulate_packed", "triangulate_polygon"]


@dataclass
class Triangulation:
    corners: np.ndarray  # (T, 3) positions into the packed flat ring-vertex list
    poly: np.ndarray  # (T,) polygon index
    normal: np.ndarray  # (P, 3) unit Newell normals
    degenerate: np.ndarray  # (P,) bool
    nonplanar: np.ndarray  # (P,) bool


def triangulate_packed(P: np.ndarray, rl: np.ndarray, pn: np.ndarray, tol_m: float) -> Triangulation:
    """Triangulate polygons given as flat ring vertices ``P`` (K, 3), ring lengths and rings
    per polygon: project each on the plane of its outer ring's Newell normal, earcut with
    holes, keep orientation along the normal. Zero-area or < 3-distinct-point polygons are
    flagged degenerate and give no triangles; non-planar ones are flagged and triangulated."""
    import mapbox_earcut

    npoly = len(pn)
    if npoly == 0:
        z = np.zeros(0, bool)
        return Triangulation(np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), z, z)
    K = len(P)
    ring_start = np.concatenate([[0], np.cumsum(rl)])
    poly_rstart = np.concatenate([[0], np.cumsum(pn)])
    vstart = ring_start[poly_rstart[:-1]]
    vcount = ring_start[poly_rstart[1:]] - vstart
    outer_len = rl[poly_rstart[:-1]]
    pid = np.repeat(np.arange(npoly), vcount)
    nxt = np.arange(1, K + 1)
    nxt[ring_start[1:] - 1] = ring_start[:-1]
    Q = P - P[vstart][pid]
    is_outer = (np.arange(K) - vstart[pid]) < outer_len[pid]
    Qn = Q[nxt]
    C = np.cross(Q, Qn) * is_outer[:, None]
    N = np.add.reduceat(C, vstart, axis=0)
    nlen = np.linalg.norm(N, axis=1)
    edge_ok = (np.linalg.norm(Qn - Q, axis=1) > 1e-7) & is_outer
    n_distinct = np.add.reduceat(edge_ok.astype(np.int64), vstart)
    degenerate = (n_distinct < 3) | (nlen < 2e-9) | ~np.isfinite(nlen)
    nrm = N / np.where(nlen > 0, nlen, 1.0)[:, None]
    nrm[degenerate] = (0.0, 0.0, 1.0)
    cen = np.add.reduceat(Q * is_outer[:, None], vstart, axis=0) / outer_len[:, None]
    dist = np.abs(np.einsum("ij,ij->i", Q - cen[pid], nrm[pid]))
    nonplanar = (np.maximum.reduceat(dist, vstart) > tol_m) & ~degenerate
    # plane basis: u = e x n / |e x n| with e the axis least aligned with n, v = n x u (u x v = n)
    ax = np.argmin(np.abs(nrm), axis=1)
    e = np.eye(3)[ax]
    u = np.cross(e, nrm)
    u /= np.linalg.norm(u, axis=1)[:, None]
    v = np.cross(nrm, u)
    x = np.einsum("ij,ij->i", Q, u[pid])
    y = np.einsum("ij,ij->i", Q, v[pid])
    xy = np.stack([x, y], axis=1)

    tris: list[np.ndarray] = []
    owners: list[np.ndarray] = []
    good = ~degenerate
    single = pn == 1
    # fast paths: triangles, convex quads
    t3 = good & single & (vcount == 3)
    if t3.any():
        s = vstart[t3]
        tris.append(np.stack([s, s + 1, s + 2], axis=1))
        owners.append(np.nonzero(t3)[0])
    q4 = good & single & (vcount == 4)
    if q4.any():
        idx = np.nonzero(q4)[0]
        s = vstart[idx]
        c = xy[s[:, None] + np.arange(4)]  # (n, 4, 2)
        d1 = np.roll(c, -1, axis=1) - c
        d2 = np.roll(d1, -1, axis=1)
        cr = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
        convex = np.all(cr > 0, axis=1) | np.all(cr < 0, axis=1)
        s = s[convex]
        tris.append(np.concatenate([np.stack([s, s + 1, s + 2], 1), np.stack([s, s + 2, s + 3], 1)]))
        owners.append(np.concatenate([idx[convex], idx[convex]]))
        q4[idx[~convex]] = False
    rest = np.nonzero(good & ~t3 & ~q4)[0]
    if len(rest):
        ring_end_local = (ring_start[1:] - vstart[np.repeat(np.arange(npoly), pn)]).astype(np.uint32)
        earcut = mapbox_earcut.triangulate_float64
        out, own = [], []
        for p in rest.tolist():
            s = int(vstart[p])
            r0, r1 = int(poly_rstart[p]), int(poly_rstart[p + 1])
            t = earcut(xy[s:s + int(vcount[p])], ring_end_local[r0:r1])
            if len(t):
                out.append(t.astype(np.int64) + s)
                own.append(np.full(len(t) // 3, p, np.int64))
        if out:
            tris.append(np.concatenate(out).reshape(-1, 3))
            owners.append(np.concatenate(own))
    if tris:
        T = np.concatenate(tris).astype(np.int64)
        own = np.concatenate(owners).astype(np.int64)
    else:
        T, own = np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    # orientation along the polygon normal; drop zero-area slivers
    a = xy[T[:, 0]]
    b = xy[T[:, 1]]
    c = xy[T[:, 2]]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    flip = area2 < 0
    T[flip] = T[flip][:, [0, 2, 1]]
    keep = np.abs(area2) > 1e-12
    T, own = T[keep], own[keep]
    # polygons that gave no triangle at all (e.g. all collinear after projection) are degenerate
    has = np.zeros(npoly, bool)
    has[own] = True
    degenerate |= good & ~has
    order = np.argsort(own, kind="stable")
    return Triangulation(T[order], own[order], nrm, degenerate, nonplanar)


def triangulate_polygon(rings, tol_m: float = 0.05) -> tuple[np.ndarray, np.ndarray, dict]:
    """Triangulate one 3D polygon with holes: ``rings`` = [outer, hole, ...], each (n, 3).

    Returns ``(vertices (n, 3), triangles (t, 3) indices into them, info)`` where info has
    ``normal``, ``degenerate`` and ``nonplanar``. Triangles are oriented along the outer
    ring's Newell normal.
    """
    rings = [np.asarray(r, dtype=np.float64).reshape(-1, 3) for r in rings]
    rings = [r[:-1] if len(r) > 3 and np.array_equal(r[0], r[-1]) else r for r in rings]
    rings = [r for i, r in enumerate(rings) if len(r) >= 3 or i == 0]
    P = np.concatenate(rings) if rings else np.zeros((0, 3))
    if not rings or len(rings[0]) < 3:
        return P, np.zeros((0, 3), np.int64), {"normal": np.array([0.0, 0.0, 1.0]), "degenerate": True, "nonplanar": False}
    t = triangulate_packed(P, np.array([len(r) for r in rings]), np.array([len(rings)]), tol_m)
    return P, t.corners, {"normal": t.normal[0], "degenerate": bool(t.degenerate[0]), "nonplanar": bool(t.nonplanar[0])}

