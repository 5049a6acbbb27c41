"""The state of one fast search and its two kinds of stage: a fast level over jobs
(:meth:`_Search.stage`) and the exact re-ranking (:func:`_exact_rerank`).

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import time

import numpy as np

from ...frames import wrap_deg
from ...likelihood import likelihood
from ...metrics import QueryScorer
from ..backends import Backend
from ..candidates import CandidateSet
from ..panoramas import PanoramaProvider
from .bands import _Bands
from .levels import _Level
from .selection import _covering_columns, _split_offsets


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

    def footprint_cols(self, res_deg: float, tp: int) -> int:
        """Panorama columns the query covers at the reference yaw (a level's window width)."""
        from .levels import _choose_window

        H = max(2, int(round(180.0 / res_deg)))
        rot = self.pq.rotation(self.yaw_ref, *self.tilt(tp), precise=False)
        return max(1, _choose_window([self.pq.indices(rot, H)], H, 2 * H).wf)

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
        # (J, Ys) columns from each job's first shift, modulo the circle: a window that crosses
        # the ±180° seam of the yaw offsets holds the yaws on its other side too
        rel = np.mod(n_m[None, :] - job_nlo[:, None], W)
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


def _exact_rerank(S_: _Search, top: np.ndarray, NR: int, H: int, W: int, bf_threshold_px, params):
    """Exact eq. 9-18 of the candidates ``top`` (flat ids) on images gathered from the panoramas."""
    pq = S_.pq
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
