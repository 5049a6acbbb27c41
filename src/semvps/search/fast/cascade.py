"""The fast search end to end (:func:`fast_search`: levels, exact re-ranking, filling every
candidate's value) and one fast level over given panoramas (:func:`scan_yaws`).

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ...camera import Intrinsics
from ...frames import wrap_deg
from ...likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ...render import default_threads
from ..backends import Backend, get_backend, limit_blas_threads
from ..candidates import CandidateSet
from ..exact import Progress, pano_shape
from ..panoramas import PanoramaProvider, RenderedPanoramas
from .bands import _Bands
from .levels import _Level
from .query_prep import _check_inputs, _PreparedQuery
from .schedule import DEFAULT_SCHEDULE, FastSchedule, FastSearchResult, Level
from .selection import (_coarse_positions, _grid_step, _merge_windows, _nearest_on_grid, _neighbourhoods, _nms, _split_offsets,
                        _subset, _top_unique)
from .stages import _exact_rerank, _Search


def _mode_bests(lp: np.ndarray, lr: np.ndarray, ll: np.ndarray, grid_ij: np.ndarray, S_: _Search, n: int,
                radius_steps: int, yaw_deg: float = 4.0) -> np.ndarray:
    """Flat ids of the best candidate (its best tilt) of each of up to ``n`` distinct (position,
    yaw) modes of a level's values (non-maximum suppression within ``radius_steps`` and ``yaw_deg``)."""
    yi = lr // S_.TP
    NR, NY = S_.c.n_rotations, int(yi.max()) + 1
    order = np.argsort(-ll, kind="stable")
    uk, first = np.unique(lp[order].astype(np.int64) * NY + yi[order], return_index=True)  # each (position, yaw)'s best
    best = dict(zip(uk.tolist(), order[first].tolist()))
    out = [best[int(p_) * NY + int(y_)] for p_, y_ in _nms(lp, yi, ll, grid_ij, S_.offsets, n, radius_steps, yaw_deg)]
    return np.array([int(lp[i]) * NR + int(lr[i]) for i in out], np.int64)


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
    rank_prior: tuple[np.ndarray, np.ndarray, float] | None = None,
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

    ``rank_prior = (log_prior_position (P,), log_prior_rotation (NR,), beta)``: each level
    keeps (and the exact re-ranking takes) the hypotheses it keeps by ``L`` *and* half as many
    more by the log posterior ``beta * log L + log_prior_position + log_prior_rotation`` (the
    ``auto`` pick, :mod:`semvps.pipeline.basins`, chooses among both: ranking by the posterior
    alone let the prior prune a clear match far from it at the coarse levels, where the
    likelihood is approximate); the stored values stay likelihoods and ``best_*`` stays the
    exact likelihood's argmax among the re-ranked candidates.
    """
    be = get_backend(backend)
    if n_threads is None:
        n_threads = default_threads()
    if be.name != "numpy":
        return _fast_search(query, intrinsics, candidates, panoramas, n_classes, pitch_deg, roll_deg, bf_threshold_px,
                            params, top_k, coarse_to_fine, pano_res_deg, schedule, be, 1, caster, progress, rank_prior)
    with limit_blas_threads(1):
        return _fast_search(query, intrinsics, candidates, panoramas, n_classes, pitch_deg, roll_deg, bf_threshold_px,
                            params, top_k, coarse_to_fine, pano_res_deg, schedule, be, int(n_threads), caster, progress,
                            rank_prior)


def _fast_search(query, intrinsics, candidates, panoramas, n_classes, pitch_deg, roll_deg, bf_threshold_px,
                 params, top_k, coarse_to_fine, pano_res_deg, schedule, be, n_threads, caster, progress,
                 rank_prior=None) -> FastSearchResult:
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

    def rank(p_, r_, l_):
        """What hypotheses are kept by: the likelihood, or the log posterior with ``rank_prior``."""
        if rank_prior is None:
            return l_
        lp_pos, lp_rot, beta = rank_prior
        return float(beta) * np.log(np.clip(l_, 1e-300, None)) + lp_pos[p_] + lp_rot[r_]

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
            # a long run of shifts (the full circle) in blocks of about the footprint's width:
            # a Toeplitz stack for S shifts holds (footprint + S - 1) columns per shift, so one
            # block of 90 shifts at 4° costs ~2x the GEMM work of three blocks of 30
            wf = S_.footprint_cols(lv.res_deg, int(tps[0]))
            nb = max(1, int(round(S / wf))) if S >= 2 * wf else 1
            Sb = -(-S // nb)
            starts = lo + Sb * np.arange(nb)
            lp, lr, ls, info = S_.stage(lv.res_deg, np.repeat(pos0, nb), np.tile(starts, len(pos0)), Sb, yaw0, tps, lv.bf)
            if nb * Sb > 2 * int(round(180.0 / lv.res_deg)):  # blocks overlap around the circle: keep one value each
                _, keep_ = np.unique(lp.astype(np.int64) * NR + lr, return_index=True)
                lp, lr, ls = lp[keep_], lr[keep_], ls[keep_]
            info = {**info, "shift_blocks": nb}
            first = (pos0, yaw0, tps)
            info = {**info, "positions": int(len(pos0)), "yaws": int(len(yaw0))}
        else:
            pp, pr, _, pl = results[-1]
            m_of = pr // S_.TP
            key = pp.astype(np.int64) * S_.Y + m_of
            order = np.argsort(-pl, kind="stable")
            _, firsts = np.unique(key[order], return_index=True)
            sel = order[firsts]  # best tilt of each distinct (position, yaw) (the prior does not depend on tilt)

            def keep_by(values, n):
                if lv.nms_radius_steps >= 0:
                    return _nms(pp[sel], m_of[sel], values[sel], ij, S_.offsets, int(n), int(lv.nms_radius_steps),
                                float(lv.nms_yaw_deg))
                best = sel[np.argsort(-values[sel], kind="stable")[: int(n)]]
                return [(int(p_), int(m_)) for p_, m_ in zip(pp[best], m_of[best])]

            hyps = keep_by(pl, lv.keep)
            if lv.modes > 0:  # the best of each distinct mode too (a fine grid's best few modes fill ``keep``)
                seen = set(hyps)
                hyps = hyps + [h for h in _nms(pp[sel], m_of[sel], pl[sel], ij, S_.offsets, int(lv.modes),
                                               int(lv.modes_radius_steps), float(lv.modes_yaw_deg)) if h not in seen]
            if rank_prior is not None:  # the likelihood's best (as without a prior) and the posterior's best
                extra = [h for h in keep_by(rank(pp, pr, pl), max(1, int(lv.keep) // 2)) if h not in set(hyps)]
                hyps = hyps + extra
            hp = np.array([p for p, _ in hyps], np.int64)
            hm = np.array([m for _, m in hyps], np.int64)
            kk, qq = _neighbourhoods(ij, hp, int(lv.radius_steps), int(lv.position_stride))
            H = max(2, int(round(180.0 / lv.res_deg)))
            cell = 180.0 / H
            S = int(math.ceil(2.0 * lv.yaw_halfwidth_deg / cell - 1e-9)) + 1
            first_col = np.floor((S_.offsets[hm[kk]] - lv.yaw_halfwidth_deg) / cell + 1e-7).astype(np.int64)
            jobs = np.column_stack([qq, first_col]).reshape(-1, 2)
            jobs, S = _merge_windows(jobs, S)
            yaws = _subset(S_.Y, lv.yaw_step_deg, yaw_step) if lv.yaw_step_deg > 0 else all_yaw
            lp, lr, ls, info = S_.stage(lv.res_deg, jobs[:, 0], jobs[:, 1], S, yaws, tps, lv.bf)
            info = {**info, "positions": int(len(np.unique(jobs[:, 0]))),
                    "hypotheses": [[int(p), int(m)] for p, m in hyps]}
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
    if rank_prior is not None:  # and the posterior's best, which the pick compares with the likelihood's
        top = np.concatenate([top, np.setdiff1d(_top_unique(lp, lr, rank(lp, lr, ll), NR, max(1, int(top_k) // 2)), top)])
    if sch.rerank_modes > 0:  # the best candidate of each distinct mode of the last level too
        top = np.concatenate([top, np.setdiff1d(_mode_bests(lp, lr, ll, ij, S_, int(sch.rerank_modes),
                                                            int(sch.rerank_modes_radius_steps)), top)])
    ex_scores, ex_lik = _exact_rerank(S_, top, NR, H_e, W_e, bf_threshold_px, params)
    n_top = len(top)
    if coarse_to_fine and sch.polish_radius_steps > 0 and sch.polish_rounds > 0:
        top, ex_scores, ex_lik = _polish(S_, top, ex_scores, ex_lik, ij, NR, sch, H_e, W_e, bf_threshold_px, params)
    timing["exact_s"] = time.perf_counter() - t0 - (S_.panorama_s - f0)
    stats["reranked"] = stats["exact"] = int(len(top))
    stats["polished"] = int(len(top) - n_top)
    if progress:
        progress(n_stages, n_stages)

    # every candidate's value: exact > later levels > first level > nearest first-level value
    t0 = time.perf_counter()
    filled = coarse_to_fine and first is not None and len(results) > 0  # every value written below
    lik = np.empty((P, NR)) if filled else np.zeros((P, NR))
    stage = np.zeros((P, NR), np.int8)
    first_table = None
    if filled:
        cpos, cyaw, ctp = first
        cp, cr, cs, cl = results[0]
        nct = len(ctp)
        R0 = len(cyaw) * nct  # first-level rotations per first-level position
        pi = np.searchsorted(cpos, cp)
        ri = np.searchsorted(cyaw, cr // S_.TP) * nct + np.searchsorted(ctp, cr % S_.TP)
        g_sc = np.zeros((len(cpos) * R0, 3))
        g_lik = np.zeros(len(cpos) * R0)
        g_sc[pi * R0 + ri] = cs
        g_lik[pi * R0 + ri] = cl
        near_p = _nearest_on_grid(ij, cpos)
        near_m = np.argmin(np.abs(wrap_deg(S_.offsets[:, None] - S_.offsets[cyaw][None, :])), axis=1)  # (Y,)
        tp_all = np.arange(S_.TP)
        dt = (S_.pitches[tp_all // S_.Rr][:, None] - S_.pitches[ctp // S_.Rr][None, :]) ** 2 + (
            S_.rolls[tp_all % S_.Rr][:, None] - S_.rolls[ctp % S_.Rr][None, :]) ** 2
        near_t = np.argmin(dt, axis=1)  # (TP,)
        near_r = (near_m[:, None] * nct + near_t[None, :]).ravel()  # rotation r = m * TP + tp
        # each first-level position's values for every rotation (small: first-level positions
        # x NR), then whole rows gathered straight into the output (paper-full has ~9 M
        # candidates, a 150 m disc with the full circle ~25 M)
        np.take(g_lik.reshape(len(cpos), R0)[:, near_r], near_p, axis=0, out=lik, mode="clip")
        first_table = (g_sc.reshape(len(cpos), R0, 3), near_p, near_r)
    for li_, (lp_, lr_, _, ll_) in enumerate(results):
        lik[lp_, lr_] = ll_
        stage[lp_, lr_] = 1 if li_ == 0 and coarse_to_fine else 2
    tp_, tr_ = top // NR, top % NR
    lik[tp_, tr_] = ex_lik
    stage[tp_, tr_] = 3
    b_ = int(np.argmax(ex_lik))

    def build_scores() -> np.ndarray:
        """(P, NR, 3) scores with the same precedence as the likelihood (built on first use)."""
        scores = np.zeros((P, NR, 3)) if first_table is None else np.empty((P, NR, 3))
        if first_table is not None:
            g, n_p, n_r = first_table
            np.take(g[:, n_r], n_p, axis=0, out=scores, mode="clip")
        for lp_, lr_, ls_, _ in results:
            scores[lp_, lr_] = ls_
        scores[tp_, tr_] = ex_scores
        return scores

    timing["fill_s"] = time.perf_counter() - t0
    timing["panoramas_s"] = S_.panorama_s
    timing["total_s"] = time.perf_counter() - t_start
    timing["search_s"] = timing["total_s"] - S_.panorama_s
    stats["scored_fast"] = int((stage >= 1).sum())
    stats["reranked_ids"] = top.tolist()
    stats["reranked_scores"] = np.asarray(ex_scores)  # (len(top), 3) exact [dice, jaccard, bf], aligned with the ids
    return FastSearchResult(candidates, None, lik, int(tp_[b_]), int(tr_[b_]), timing, stage=stage, stats=stats,
                            scores_builder=build_scores, best_exact_scores=np.array(ex_scores[b_]))


def _polish(S_: _Search, top, ex_scores, ex_lik, ij, NR, sch: FastSchedule, H_e, W_e, bf_threshold_px, params):
    """The exact hill climb of :attr:`FastSchedule.polish_radius_steps`: from each start,
    exact values of the grid neighbourhood (positions within the radius, yaws within the
    half-width, the same pitch/roll) of the current best, until it stops moving."""
    r = int(sch.polish_radius_steps)
    order = np.argsort(-ex_lik, kind="stable")
    starts: list[int] = []
    for o in order:  # the best exact candidates, more than one grid step apart
        p = int(top[o]) // NR
        if all(np.abs(ij[p] - ij[int(q) // NR]).max() > 1 for q in starts):
            starts.append(int(top[o]))
        if len(starts) >= int(sch.polish_starts):
            break
    for cur in starts:
        for _ in range(int(sch.polish_rounds)):
            p, rot = divmod(cur, NR)
            m, tp = divmod(rot, S_.TP)
            _, qq = _neighbourhoods(ij, np.array([p]), r)
            ms = np.flatnonzero(np.abs(wrap_deg(S_.offsets - S_.offsets[m])) <= sch.polish_yaw_halfwidth_deg + 1e-9)
            ids = (qq[:, None].astype(np.int64) * NR + ms[None, :] * S_.TP + tp).ravel()
            new = np.setdiff1d(ids, top)
            if len(new):
                sc_, lk_ = _exact_rerank(S_, new, NR, H_e, W_e, bf_threshold_px, params)
                top = np.concatenate([top, new])
                ex_scores = np.concatenate([ex_scores, sc_])
                ex_lik = np.concatenate([ex_lik, lk_])
            at = np.flatnonzero(np.isin(top, ids))
            nxt = int(top[at[int(np.argmax(ex_lik[at]))]])
            if nxt == cur:
                break
            cur = nxt
    return top, ex_scores, ex_lik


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
