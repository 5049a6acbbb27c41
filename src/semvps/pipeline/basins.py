"""Stage 3, *refine*: the search's distinct modes (basins) refined below the grid, and the pick.

Between close walls the likelihood's peak is sharper than the grid: a 0.5 m / 0.5° offset
loses a third of it, so the best grid candidate of the true basin can rank below a
look-alike elsewhere.  So several basins are refined, not only the winner:

1. :func:`find_basins`: the exactly scored candidates (a fast search's re-ranked ones;
   every candidate of an exact search), ranked by the log posterior ``beta log L +
   log prior`` (or by ``L`` for the paper's pick), thinned by non-maximum suppression: a
   basin is more than ``sep_steps`` grid steps (Chebyshev) or ``sep_deg`` of yaw from every
   better one.
2. :func:`refine_basins`: each basin's start refined continuously (a pattern search on the
   exact likelihood of ray-cast images, :func:`semvps.search.refine.refine_pose`) in x, y
   and yaw inside one grid cell; :func:`polish_tilt` then polishes in pitch and roll too
   every basin within ``beta log MAX_POLISH_GAIN`` of the best.
3. :func:`pick`: the refined basin with the highest log posterior (``rule="posterior"``) or
   likelihood (``rule="likelihood"``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..frames import Pose
from ..metrics import QueryScorer
from ..render import RayCaster
from ..search.exact import SearchResult
from ..search.refine import refine_pose
from .prior_density import PriorDensity
from .search import SearchStage

__all__ = ["Basin", "Pick", "find_basins", "refine_basins", "pick", "refine_and_pick", "with_exact_values"]


@dataclass(frozen=True)
class Basin:
    """One mode of the search, before and after refinement."""

    grid_pose: Pose
    pose: Pose
    scores: np.ndarray  # (3,) exact [dice, jaccard, bf] at ``pose``
    likelihood: float
    log_posterior: float  # beta log L + log prior at ``pose``
    refined: bool
    n_evaluations: int = 0

    def to_json(self) -> dict:
        return {"position_local_m": [float(v) for v in self.pose.position_m], "yaw_deg": float(self.pose.yaw_deg),
                "pitch_deg": float(self.pose.pitch_deg), "roll_deg": float(self.pose.roll_deg),
                "likelihood": float(self.likelihood), "log_posterior": float(self.log_posterior), "refined": self.refined}


@dataclass(frozen=True)
class Pick:
    best: Basin
    basins: list[Basin]
    rule: str
    refine_s: float


def _exact_ids(result: SearchResult) -> np.ndarray:
    """Flat ids (position * NR + rotation) of the candidates with exact values."""
    stage = getattr(result, "stage", None)
    if stage is not None:
        return np.flatnonzero(np.asarray(stage).ravel() == 3)
    return np.arange(np.asarray(result.likelihood).size)


def basin_scores(result: SearchResult, ids: np.ndarray, density: PriorDensity | None, beta: float) -> np.ndarray:
    """The ranking value of candidates: ``beta log L + log prior`` (``density``) or ``L``."""
    lik = np.asarray(result.likelihood).ravel()[ids]
    if density is None:
        return lik
    c = result.candidates
    nr = c.n_rotations
    p, r = ids // nr, ids % nr
    return beta * np.log(np.clip(lik, 1e-300, None)) + density.log_position(c.positions_m[p]) + density.log_yaw(c.rotations()[r, 0])


#: A refined basin whose log posterior is more than beta x log(this) below the best one's is not
#: polished in tilt (polishing raised a basin's likelihood by at most ~3 % in the measured queries).
MAX_POLISH_GAIN = 1.05

#: Basins closer than this (Chebyshev, in metres) are one (2 steps of the 1 m grid).
BASIN_SEPARATION_M = 2.0

#: A basin whose grid value is more than beta x log(this) below the best one's is not refined:
#: refinement raised the likelihood of a basin by at most ~20 % in the measured queries.
MAX_REFINE_GAIN = 1.25
#: ... and on a grid finer than 1 m (the canyon grid, 0.25 m), where the grid's tilt (the IMU's,
#: off by ~1°) and a quarter-step offset cost more between close walls: alley seed 0 #16, the
#: truth's node 0.53, 0.60 at the truth with the IMU's tilt, 0.70 with the true tilt (1.31x);
#: there every basin within this is refined in pitch and roll too (MAX_POLISH_GAIN elsewhere)
FINE_GRID_MAX_GAIN = 1.4
#: ... and there twice ``Config.basins`` are refined: the same query's #16 had four basins 6 m
#: apart along a look-alike street above the truth's (found 5th, 0.69 against the answer's 0.73)
FINE_GRID_BASINS_FACTOR = 2


def _on_canyon_grid(stage: SearchStage) -> bool:
    """Whether a search ran on a grid finer than 1 m (the canyon grid, 0.25 m)."""
    return float(stage.result.candidates.spacing_m) < 1.0 - 1e-9


def find_basins(result: SearchResult, n: int, *, density: PriorDensity | None = None, beta: float = 4.0,
                sep_steps: int = 2, sep_deg: float = 5.0, max_gain: float = MAX_REFINE_GAIN) -> list[tuple[int, int]]:
    """Up to ``n`` (position index, rotation index) starts of distinct modes, best first; with
    a ``density``, only those whose log posterior is within ``beta log MAX_REFINE_GAIN`` of the
    best (a worse one cannot win after refinement; ``max_gain``: :data:`MAX_REFINE_GAIN`)."""
    c = result.candidates
    nr = c.n_rotations
    ids = _exact_ids(result)
    best_id = result.best_position_index * nr + result.best_rotation_index
    if ids.size == 0:
        ids = np.array([best_id])
    val = basin_scores(result, ids, density, beta)
    order = ids[np.argsort(-val, kind="stable")]
    ij = np.asarray(c.grid_ij)
    yaws = c.rotations()[:, 0]
    kept: list[int] = []
    floor = float(val.max()) - beta * math.log(max_gain) if density is not None else -np.inf
    val_of = dict(zip(ids.tolist(), val.tolist()))
    for o in order:
        if val_of[int(o)] < floor:
            break
        p, r = divmod(int(o), nr)
        far = True
        for k in kept:
            pk, rk = divmod(k, nr)
            dyaw = abs((yaws[r] - yaws[rk] + 180.0) % 360.0 - 180.0)
            if np.abs(ij[p] - ij[pk]).max() <= sep_steps and dyaw <= sep_deg:
                far = False
                break
        if far:
            kept.append(int(o))
            if len(kept) >= int(n):
                break
    if best_id not in kept:  # the search's own answer (the likelihood's argmax) is always refined too
        kept = [best_id] + kept[: max(0, int(n) - 1)] if density is None else kept + [best_id]
    return [divmod(k, nr) for k in kept]


def refine_basins(caster: RayCaster, stage: SearchStage, starts: list[tuple[int, int]], *,
                  density: PriorDensity | None, beta: float, refine: bool = True,
                  bf_threshold_px: float | None = None, max_evaluations: int = 120) -> list[Basin]:
    """Each start refined (``refine``) or as it is, with its log posterior."""
    res = stage.result
    c = res.candidates
    yaw_step = float(np.median(np.abs(np.diff(c.yaw_deg)))) if len(c.yaw_deg) > 1 else 1.0
    lik = np.asarray(res.likelihood)
    scorer = QueryScorer(np.asarray(stage.query), n_classes=stage.n_classes, threshold_px=bf_threshold_px) if refine else None
    out = []
    for p, r in starts:
        g = c.pose(p, r)
        if refine:
            rr = refine_pose(caster, stage.query, stage.intrinsics, g, n_classes=stage.n_classes,
                             bf_threshold_px=bf_threshold_px, params=stage.params, box_m=float(c.spacing_m),
                             box_deg=yaw_step, scorer=scorer, max_evaluations=max_evaluations)
            pose, sc, lk, n_ev = rr.pose, np.asarray(rr.scores), float(rr.likelihood), rr.n_evaluations
            is_best = p == res.best_position_index and r == res.best_rotation_index
            if is_best and lk < float(lik[p, r]):  # the search's answer scored better on its panorama: keep it
                pose, sc, lk = g, np.asarray(res.best_scores), float(lik[p, r])
        else:
            pose, sc, lk, n_ev = g, _grid_scores(res, p, r), float(lik[p, r]), 0
        lp = beta * math.log(max(lk, 1e-300)) + (density.log_pose(pose.position_m, pose.yaw_deg) if density else 0.0)
        out.append(Basin(g, pose, sc, lk, lp, bool(refine), n_ev))
    return out


def polish_tilt(caster: RayCaster, stage: SearchStage, basin: Basin, *, density: PriorDensity | None, beta: float,
                bf_threshold_px: float | None = None, max_evaluations: int = 60) -> Basin:
    """``basin`` refined once more in x, y, yaw, pitch and roll in a small box (a quarter grid
    step, ±3° of tilt) around its refined pose; kept only when the likelihood rises."""
    c = stage.result.candidates
    yaw_step = float(np.median(np.abs(np.diff(c.yaw_deg)))) if len(c.yaw_deg) > 1 else 1.0
    rr = refine_pose(caster, stage.query, stage.intrinsics, basin.pose, n_classes=stage.n_classes,
                     bf_threshold_px=bf_threshold_px, params=stage.params, box_m=0.25 * float(c.spacing_m),
                     box_deg=0.25 * yaw_step, tilt=True, max_evaluations=max_evaluations)
    if rr.likelihood <= basin.likelihood:
        return basin
    lp = beta * math.log(max(rr.likelihood, 1e-300)) + (density.log_pose(rr.pose.position_m, rr.pose.yaw_deg) if density else 0.0)
    return Basin(basin.grid_pose, rr.pose, np.asarray(rr.scores), float(rr.likelihood), lp, True,
                 basin.n_evaluations + rr.n_evaluations)


def _grid_scores(res: SearchResult, p: int, r: int) -> np.ndarray:
    """A candidate's scores: the search's best, or a fast search's re-ranked ones, without
    building its full (P, NR, 3) score array (hundreds of MB for a 150 m compass-free region)."""
    if p == res.best_position_index and r == res.best_rotation_index:
        return np.asarray(res.best_scores)
    st = getattr(res, "stats", None) or {}
    if "reranked_scores" in st:
        ids = st["reranked_ids"]
        flat = p * res.candidates.n_rotations + r
        if flat in ids:
            return np.asarray(st["reranked_scores"][ids.index(flat)])
    return np.asarray(res.scores[p, r])


def pick(basins: list[Basin], rule: str, refine_s: float = 0.0) -> Pick:
    """The answer among refined basins: the highest log posterior, or likelihood."""
    if not basins:
        raise ValueError("no basin to pick from")
    key = (lambda b: b.log_posterior) if rule == "posterior" else (lambda b: b.likelihood)
    best = max(basins, key=key)
    return Pick(best, list(basins), rule, float(refine_s))


def refine_and_pick(caster: RayCaster, stage: SearchStage, *, rule: str, n_basins: int, density: PriorDensity,
                    beta: float, refine: bool, bf_threshold_px: float | None = None,
                    also: tuple[SearchStage, ...] = ()) -> Pick:
    """Stage 3 end to end: find basins, refine them, pick.  ``also``: more searches of the same
    query and prior (the 1 m grid's beside the canyon grid's) whose basins compete too: the
    pick is then at least as good as each search's alone."""
    t0 = time.perf_counter()
    refine = bool(refine and stage.refine_allowed)
    if rule == "posterior":
        basins: list[Basin] = []
        owner: list[SearchStage] = []
        for st in (stage, *also):
            # distinct basins lie BASIN_SEPARATION_M apart whatever the grid (the canyon grid's steps are 0.25 m)
            sep = max(2, int(math.ceil(BASIN_SEPARATION_M / float(st.result.candidates.spacing_m) - 1e-9)))
            fine = _on_canyon_grid(st)  # look-alike modes along a street fill n_basins there
            starts = find_basins(st.result, max(1, int(n_basins)) * (FINE_GRID_BASINS_FACTOR if fine else 1), density=density,
                                 beta=beta, sep_steps=sep, max_gain=FINE_GRID_MAX_GAIN if fine else MAX_REFINE_GAIN)
            got = refine_basins(caster, st, starts, density=density, beta=beta, refine=refine,
                                bf_threshold_px=bf_threshold_px)
            basins += got
            owner += [st] * len(got)
        if refine:  # the last polish, pitch and roll too (the IMU's are off by ~1°), of every basin that
            # could still win: between close walls 1° of roll costs the true basin ~2 % of its likelihood,
            # as much as separates it from a look-alike
            top = max(b.log_posterior for b in basins)
            floor = {False: top - beta * math.log(MAX_POLISH_GAIN), True: top - beta * math.log(FINE_GRID_MAX_GAIN)}
            basins = [polish_tilt(caster, st, b, density=density, beta=beta, bf_threshold_px=bf_threshold_px)
                      if b.log_posterior >= floor[_on_canyon_grid(st)] else b for b, st in zip(basins, owner)]
    else:  # the paper's rule: the likelihood's argmax, the winner alone refined in x, y, yaw
        starts = find_basins(stage.result, 1, density=None)
        basins = refine_basins(caster, stage, starts, density=density, beta=beta, refine=refine,
                               bf_threshold_px=bf_threshold_px)
    return pick(basins, rule, time.perf_counter() - t0)


def with_exact_values(result: SearchResult, others: tuple[SearchResult, ...] = ()) -> np.ndarray:
    """``result``'s likelihood (P, NR) where, at each grid node another search on the same
    lattice scored exactly (``others``: the 1 m grid's beside the canyon grid's), that exact
    value replaces the fast levels' estimate (same pose, same renders: the exact value is the
    node's).  The refined basins' values are *not* put in: a refined value is a maximum over a
    cell, the other nodes' are point values, and mixing them makes a refined look-alike's node
    outweigh everything (foliage seed 0 #3: a 21 m error's radius fell from 7.9 m to 0.9 m)."""
    c = result.candidates
    lik = np.array(result.likelihood, dtype=float, copy=True)
    rots = c.rotations()
    key = lambda xy: np.round(np.asarray(xy, float)[:, :2] / 1e-3).astype(np.int64)  # noqa: E731  (mm keys)
    index = {tuple(k): i for i, k in enumerate(key(c.positions_m))}
    for o in others:
        oc = o.candidates
        if oc.n_rotations != c.n_rotations or not np.allclose(oc.rotations(), rots):
            continue
        ids = _exact_ids(o)
        if ids.size == 0:
            continue
        p, r = ids // oc.n_rotations, ids % oc.n_rotations
        at = np.array([index.get(tuple(k), -1) for k in key(oc.positions_m[p])])
        ok = at >= 0
        lik[at[ok], r[ok]] = np.asarray(o.likelihood).ravel()[ids[ok]]
    return lik
