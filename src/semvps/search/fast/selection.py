"""Grid bookkeeping of the cascade: yaw offsets as whole columns plus phases, sub-grids,
job windows, and the selection of hypotheses (non-maximum suppression, top-K).

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import numpy as np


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


def _neighbourhoods(grid_ij: np.ndarray, centres: np.ndarray, radius: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Grid positions around each centre: those within ``radius`` steps (Chebyshev) whose
    offset from the centre is a multiple of ``stride`` along both axes (a lattice around the
    centre; stride 1: the whole neighbourhood).  Returns (centre number k, position index)
    pairs, ordered by k, then by offset."""
    ij = np.asarray(grid_ij, np.int64)
    c = np.asarray(centres, np.int64).reshape(-1)
    if radius <= 0 or len(c) == 0:
        return np.arange(len(c)), c.copy()
    lo = ij.min(axis=0)
    shape = ij.max(axis=0) - lo + 1
    where = -np.ones(tuple(shape), np.int64)
    where[tuple((ij - lo).T)] = np.arange(len(ij))
    s = max(1, int(stride))
    k = np.arange(-(radius // s), radius // s + 1) * s
    di, dj = np.meshgrid(k, k, indexing="ij")
    a = (ij[c] - lo)[:, None, :] + np.stack([di.ravel(), dj.ravel()], axis=1)[None]  # (C, n, 2)
    inside = ((a >= 0) & (a < shape)).all(axis=-1)
    idx = np.full(inside.shape, -1, np.int64)
    idx[inside] = where[a[inside][:, 0], a[inside][:, 1]]
    kk, jj = np.nonzero(idx >= 0)
    return kk, idx[kk, jj]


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
