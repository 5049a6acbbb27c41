"""One fast level: the query binned into a panorama window per rotation, as Toeplitz stacks
for a range of column shifts, and the scores of candidate bands from the matrix products.

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ...classes import VOID
from ...frames import dirs_from_azimuth_elevation
from ...metrics import _max_sq_below
from ..backends import Backend
from .query_prep import _PreparedQuery

if TYPE_CHECKING:
    from .bands import _Bands

#: Budget for one batch of expanded candidate maps / one Toeplitz stack (bytes).
_BATCH_BYTES = 48 << 20
#: A level's jobs x window cells below which it runs in one thread (measured on the
#: project's 2-vCPU machine: splitting smaller levels costs more than it gains).
_PARALLEL_CELLS = 400_000
#: Extra panorama cells kept around the query's footprint.
_MARGIN = 2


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
