"""The candidate side of the fast scorer: panorama bands (labels, class-bit boundaries and
their dilation) on a level's rows, cut into per-job windows.

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ...classes import VOID
from ..backends import Backend
from .query_prep import _bit_dtype

if TYPE_CHECKING:
    from .levels import _Level


class _Bands:
    """Candidate panoramas' label, boundary-bit and dilated-boundary-bit maps on a level's rows."""

    def __init__(self, be: Backend, panos: np.ndarray, level: _Level, cols: tuple[int, int] | None = None):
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
        xp, cols, m = self.be.xp, self.cols, level.m_cells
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
        srcs = [self.lab] + ([self.bnd] if with_boundary else [])
        if with_dilated:
            srcs.append(self.dil if self.dil is not None else self.bnd)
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
