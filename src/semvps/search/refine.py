"""Below the grid: refine the best candidate's position and yaw (and optionally pitch/roll).

The search grid quantises the pose (1 m, 1° for the paper's space).  Around the best grid
candidate, :func:`refine_pose` maximises the *exact* likelihood (eq. 9-20 on a perspective
image ray-cast straight from the scene at the trial pose, :meth:`RayCaster.perspective`)
with a compass (pattern) search over ``(x, y, yaw)`` — plus ``(pitch, roll)`` with
``tilt=True`` — moving by the best improving step and halving the steps when none improves,
inside a box of one grid cell (and ``tilt_limit_deg`` for pitch/roll) around the start.
:func:`refine_search` runs it from the best ``n_starts`` distinct candidates of a search
(the exactly re-ranked ones for a fast search) and keeps the best refined pose.

Altitude is not refined (the paper's IMU-aided search takes it from the prior/ground).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..frames import Pose, wrap_deg
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ..metrics import QueryScorer
from ..render import RayCaster
from .exact import SearchResult

__all__ = ["RefineResult", "refine_pose", "refine_search"]


@dataclass(frozen=True)
class RefineResult:
    pose: Pose
    scores: np.ndarray  # (3,) exact [dice, jaccard, bf] at ``pose``
    likelihood: float
    start_pose: Pose
    start_likelihood: float
    n_evaluations: int
    time_s: float


def _clip(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(v, lo), hi)


def refine_pose(
    caster: RayCaster,
    query: np.ndarray,
    intrinsics: Intrinsics,
    start: Pose,
    *,
    n_classes: int,
    bf_threshold_px: float | None = None,
    params: LikelihoodParams = PAPER_TABLE_I,
    box_m: float = 1.0,
    box_deg: float = 1.0,
    step_m: float | None = None,
    step_deg: float | None = None,
    min_step_m: float = 0.05,
    min_step_deg: float = 0.05,
    tilt: bool = False,
    tilt_limit_deg: float = 3.0,
    max_evaluations: int = 120,
    scorer: QueryScorer | None = None,
) -> RefineResult:
    """Pattern search for the exact-likelihood maximum near ``start``.

    ``box_m`` / ``box_deg``: how far from ``start`` x, y and yaw may move (one grid step by
    default: the grid search already chose this cell); steps start at half the box.
    """
    t0 = time.perf_counter()
    q = np.asarray(query)
    if q.shape != intrinsics.size:
        raise ValueError(f"query is {q.shape[1]}x{q.shape[0]} but the camera is {intrinsics.width}x{intrinsics.height}")
    for name, v in (("box_m", box_m), ("box_deg", box_deg), ("min_step_m", min_step_m), ("min_step_deg", min_step_deg)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v}")
    sc = scorer or QueryScorer(q, n_classes=n_classes, threshold_px=bf_threshold_px)
    x0 = np.array([start.position_m[0], start.position_m[1], start.yaw_deg, start.pitch_deg, start.roll_deg], float)
    d = 5 if tilt else 3
    box = np.array([box_m, box_m, box_deg, tilt_limit_deg, tilt_limit_deg])[:d]
    lo, hi = x0[:d] - box, x0[:d] + box
    step = np.array([step_m or box_m / 2, step_m or box_m / 2, step_deg or box_deg / 2, step_deg or 1.0, step_deg or 1.0])[:d]
    min_step = np.array([min_step_m, min_step_m, min_step_deg, min_step_deg, min_step_deg])[:d]
    z = float(start.position_m[2])

    def pose_of(v: np.ndarray) -> Pose:
        full = x0.copy()
        full[:d] = v
        return Pose((float(full[0]), float(full[1]), z), float(wrap_deg(full[2])), float(full[3]), float(full[4]))

    def evaluate(vs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        imgs = np.stack([caster.perspective(pose_of(v), intrinsics).labels for v in vs])
        s = sc.score_many(imgs)
        return s, likelihood(s, params)

    s, l = evaluate([x0[:d]])
    best_v, best_s, best_l = x0[:d].copy(), s[0], float(l[0])
    start_l = best_l
    n_eval = 1
    while n_eval < max_evaluations and np.any(step >= min_step):
        trials = []
        for i in range(d):
            if step[i] < min_step[i]:
                continue
            for sgn in (1.0, -1.0):
                v = best_v.copy()
                v[i] += sgn * step[i]
                v = _clip(v, lo, hi)
                if not np.allclose(v, best_v):
                    trials.append(v)
        if not trials:
            break
        trials = trials[: max(1, max_evaluations - n_eval)]
        s, l = evaluate(trials)
        n_eval += len(trials)
        i = int(np.argmax(l))
        if l[i] > best_l:
            best_v, best_s, best_l = trials[i], s[i], float(l[i])
        else:
            step = step / 2.0
    return RefineResult(pose_of(best_v), np.asarray(best_s), best_l, start, start_l, n_eval, time.perf_counter() - t0)


def refine_search(
    caster: RayCaster,
    query: np.ndarray,
    intrinsics: Intrinsics,
    result: SearchResult,
    *,
    n_classes: int,
    n_starts: int = 1,
    bf_threshold_px: float | None = None,
    params: LikelihoodParams = PAPER_TABLE_I,
    tilt: bool = False,
    **kw,
) -> RefineResult:
    """Refine the best ``n_starts`` distinct candidates of ``result`` (exact values only:
    for a fast search, the re-ranked ones) and return the best refined pose.

    The box is one grid step in position and one yaw step (the candidate grid's).
    """
    c = result.candidates
    lik = np.asarray(result.likelihood)
    flat = lik.ravel()
    stage = getattr(result, "stage", None)
    n = max(1, int(n_starts))
    if stage is not None:  # a fast search: only the exactly re-ranked values are exact
        ids = np.flatnonzero(np.asarray(stage).ravel() == 3)
    else:
        ids = np.argpartition(-flat, min(n, flat.size) - 1)[:n] if flat.size > n else np.arange(flat.size)
    order = ids[np.argsort(-flat[ids], kind="stable")][:n].tolist()
    best_id = result.best_position_index * lik.shape[1] + result.best_rotation_index
    if best_id not in order:  # the search's own answer always starts a refinement
        order = [best_id] + order[: n - 1]
    yaw_step = float(np.median(np.abs(np.diff(c.yaw_deg)))) if len(c.yaw_deg) > 1 else 1.0
    scorer = QueryScorer(np.asarray(query), n_classes=n_classes, threshold_px=bf_threshold_px)
    best: RefineResult | None = None
    for o in order:
        p, r = divmod(int(o), lik.shape[1])
        res = refine_pose(caster, query, intrinsics, c.pose(p, r), n_classes=n_classes, bf_threshold_px=bf_threshold_px,
                          params=params, box_m=float(c.spacing_m), box_deg=yaw_step, tilt=tilt, scorer=scorer, **kw)
        if best is None or res.likelihood > best.likelihood:
            best = res
    return best
