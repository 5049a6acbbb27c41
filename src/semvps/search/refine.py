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

Cost: ray casting (~45-60 perspective images per refinement, the caster's threads in
parallel: embreex releases the GIL).  The trial poses of a step are cast in one batch
(the start with the first step's), with the camera's rays computed once, and a pose the
search steps back to is not cast again; the poses visited and the answer are those of
evaluating every trial one by one.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..classes import VOID
from ..frames import Pose, wrap_deg
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ..metrics import QueryScorer
from ..render import RayCaster
from .exact import SearchResult
from .fast.query_prep import camera_rays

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


def _render_many(caster: RayCaster, poses: list[Pose], intrinsics: Intrinsics, rays_cam: np.ndarray,
                 pixels: np.ndarray | None = None) -> np.ndarray:
    """(N, H, W) label images at ``poses``: what ``caster.perspective(pose, intrinsics).labels``
    gives for each (the same ray directions, expression for expression), cast in one batch.
    ``pixels`` (flat indices): cast only these, VOID elsewhere."""
    h, w = rays_cam.shape[:2]
    if not hasattr(caster, "cast_labels"):
        return np.stack([caster.perspective(p, intrinsics).labels for p in poses])
    rays = rays_cam.reshape(-1, 3) if pixels is None else rays_cam.reshape(-1, 3)[pixels]
    n = len(rays)
    # float32 as the caster takes them (the same rounding of the same float64 values)
    dirs = np.empty((len(poses), n, 3), np.float32)
    for i, p in enumerate(poses):
        dirs[i] = rays @ p.world_from_camera.T
    origins = np.repeat(np.array([p.position_m for p in poses], np.float64).astype(np.float32), n, axis=0)
    lab = caster.cast_labels(origins, dirs.reshape(-1, 3)).reshape(len(poses), n)
    if pixels is None:
        return lab.reshape(len(poses), h, w)
    out = np.full((len(poses), h * w), VOID, np.uint8)
    out[:, pixels] = lab
    return out.reshape(len(poses), h, w)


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
    ``scorer``: a :class:`QueryScorer` of this very ``query`` (built here when None).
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

    rays_cam = camera_rays(intrinsics)  # once: every trial pose shares the camera
    # where the query is void the scorer voids the candidate too (metrics.QueryScorer: the
    # common valid domain), so those pixels are not cast: the scores are the same
    q_valid = np.flatnonzero(q.ravel() != VOID)
    pixels = q_valid if len(q_valid) < q.size else None
    # scored trials: a step back to where the search came from is not rendered again (it
    # differs from the stored one by float rounding of x + s - s only)
    seen: dict[tuple, tuple[np.ndarray, float]] = {}

    def evaluate(vs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        keys = [tuple(np.round(v, 9).tolist()) for v in vs]
        new = [i for i, key in enumerate(keys) if key not in seen]
        if new:
            imgs = _render_many(caster, [pose_of(vs[i]) for i in new], intrinsics, rays_cam, pixels)
            s_new = sc.score_many(imgs)
            for i, si, li in zip(new, s_new, likelihood(s_new, params)):
                seen[keys[i]] = (si, float(li))
        return np.stack([seen[key][0] for key in keys]), np.array([seen[key][1] for key in keys])

    def pattern(v0: np.ndarray, st: np.ndarray) -> list[np.ndarray]:
        trials = []
        for i in range(d):
            if st[i] < min_step[i]:
                continue
            for sgn in (1.0, -1.0):
                v = v0.copy()
                v[i] += sgn * st[i]
                v = _clip(v, lo, hi)
                if not np.allclose(v, v0):
                    trials.append(v)
        return trials

    # the start and the first pattern around it in one batch (the pattern does not depend
    # on the start's value)
    first = pattern(x0[:d], step) if max_evaluations > 1 and np.any(step >= min_step) else []
    first = first[: max(1, max_evaluations - 1)] if first else []
    s0, l0 = evaluate([x0[:d]] + first)
    best_v, best_s, best_l = x0[:d].copy(), s0[0], float(l0[0])
    start_l = best_l
    n_eval = 1
    while n_eval < max_evaluations and np.any(step >= min_step):
        if first:
            trials, s, l = first, s0[1:], l0[1:]
            first = []
        else:
            trials = pattern(best_v, step)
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
