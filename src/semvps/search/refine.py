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
parallel: embreex releases the GIL).  :func:`refine_poses` runs several pattern searches
(:class:`RefineTask`) interleaved: one thread casts the trial images in the order asked
while the caller's thread scores those already cast and steps the searches (Embree gives a
ray the same bits alone or in a batch, and each search takes its steps exactly as alone).
The camera's rays of the query's valid pixels and the scorer are made once a query
(:class:`RefineQuery`); a pose the search steps back to is not cast again, nor a pose
another search of the same :class:`RefineQuery` already cast (the tilt polish starts where
the x, y, yaw refinement ended: the same pose floats, so the same rays, labels and
scores).  The poses visited and the answer are those of evaluating every trial one by one.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Generator
from concurrent.futures import Future, ThreadPoolExecutor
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

__all__ = ["RefineQuery", "RefineResult", "RefineTask", "refine_pose", "refine_poses", "refine_search"]


@dataclass(frozen=True)
class RefineResult:
    pose: Pose
    scores: np.ndarray  # (3,) exact [dice, jaccard, bf] at ``pose``
    likelihood: float
    start_pose: Pose
    start_likelihood: float
    n_evaluations: int
    time_s: float  # from the start of refine_poses to the end of this search (searches run interleaved)


#: A pose's exact identity for :class:`RefineQuery`'s memo: the floats the rays are made of.
_PoseKey = tuple[float, float, float, float, float, float]


def _pose_key(p: Pose) -> _PoseKey:
    x, y, z = p.position_m
    return (float(x), float(y), float(z), float(p.yaw_deg), float(p.pitch_deg), float(p.roll_deg))


def _spread_rank(n: int) -> np.ndarray:
    """Rank of each of ``n`` rows in van der Corput order (0, n/2, n/4, 3n/4, ...: bit-reversed
    indices), so that any run of consecutive ranks is spread over all rows."""
    bits = max(1, (n - 1).bit_length())
    rev = np.array([int(format(r, f"0{bits}b")[::-1], 2) for r in range(n)])
    rank = np.empty(n, np.int64)
    rank[np.argsort(rev, kind="stable")] = np.arange(n)
    return rank


class RefineQuery:
    """A query prepared once for any number of refinements against it: its scorer, the
    likelihood's parameters, the camera's rays of the pixels that are cast, and a memo of the
    exact scores of every pose cast so far (a pose scored again gets the same floats).

    Where the query is void the scorer voids the candidate too (:class:`QueryScorer`: the
    common valid domain), so those pixels are not cast: the scores are the same.
    ``scorer``: a :class:`QueryScorer` of this very ``query`` (built here when None).
    """

    def __init__(self, query: np.ndarray, intrinsics: Intrinsics, *, n_classes: int, bf_threshold_px: float | None = None,
                 params: LikelihoodParams = PAPER_TABLE_I, scorer: QueryScorer | None = None) -> None:
        q = np.asarray(query)
        if q.shape != intrinsics.size:
            raise ValueError(f"query is {q.shape[1]}x{q.shape[0]} but the camera is {intrinsics.width}x{intrinsics.height}")
        self.query = q
        self.intrinsics = intrinsics
        self.params = params
        self.scorer = scorer or QueryScorer(q, n_classes=n_classes, threshold_px=bf_threshold_px)
        self.shape_px: tuple[int, int] = (int(q.shape[0]), int(q.shape[1]))
        q_valid = np.flatnonzero(q.ravel() != VOID)
        self.pixels: np.ndarray | None = q_valid if len(q_valid) < q.size else None
        rays_cam = camera_rays(intrinsics)  # once: every trial pose shares the camera
        self.rays_in_camera = rays_cam.reshape(-1, 3) if self.pixels is None else rays_cam.reshape(-1, 3)[self.pixels]
        # the order the rays are cast in: whole rows, spread (van der Corput) so that every
        # contiguous chunk the caster hands a thread samples the whole image (the top rows,
        # façades and sky far away, cost ~1.7x the ground's: row-major halves leave a thread idle)
        flat = np.arange(q.size) if self.pixels is None else self.pixels
        h, w = self.shape_px
        self.cast_order = np.argsort(_spread_rank(h)[flat // w], kind="stable")
        self.cast_pixels = flat[self.cast_order]  # the pixel of each ray cast
        # one memo a caster (each caster held, so none is mistaken for another: another scene, other labels)
        self._memos: list[tuple[object, dict[_PoseKey, tuple[np.ndarray, float]]]] = []

    def _memo(self, caster: object) -> dict[_PoseKey, tuple[np.ndarray, float]]:
        for c, m in self._memos:
            if c is caster:
                return m
        self._memos.append((caster, {}))
        return self._memos[-1][1]

    def scored(self, caster: RayCaster, poses: list[Pose]
               ) -> Generator[list[Pose], list[Future], tuple[list[np.ndarray], list[float]]]:
        """Scores and likelihoods of ``poses`` as ``caster`` renders them: yields the ones never
        scored before, is sent one future label image each (:func:`_cast_image`), scores each
        image as it comes and their likelihoods together, and returns."""
        memo = self._memo(caster)
        keys = [_pose_key(p) for p in poses]
        todo = [i for i, k in enumerate(keys) if k not in memo]
        if todo:
            images = yield [poses[i] for i in todo]
            # image by image (score_many scores each image alone: the same floats as one batch)
            s_new = np.stack([self.scorer.score_many(f.result()[None])[0] for f in images])
            for i, si, li in zip(todo, s_new, likelihood(s_new, self.params)):
                memo[keys[i]] = (si, float(li))
        return [memo[k][0] for k in keys], [memo[k][1] for k in keys]


@dataclass(frozen=True)
class RefineTask:
    """One pattern search of :func:`refine_poses` (the options of :func:`refine_pose`)."""

    query: RefineQuery
    start: Pose
    box_m: float = 1.0
    box_deg: float = 1.0
    step_m: float | None = None
    step_deg: float | None = None
    min_step_m: float = 0.05
    min_step_deg: float = 0.05
    tilt: bool = False
    tilt_limit_deg: float = 3.0
    max_evaluations: int = 120

    def __post_init__(self) -> None:
        for name in ("box_m", "box_deg", "min_step_m", "min_step_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")


def _clip(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(v, lo), hi)


def _cast_image(caster: RayCaster, rq: RefineQuery, pose: Pose) -> np.ndarray:
    """(H, W) label image: what ``caster.perspective(pose, rq.intrinsics).labels`` gives on the
    query's cast pixels (the same ray directions, expression for expression, cast in
    ``rq.cast_order``: Embree gives a ray the same bits wherever it is), VOID elsewhere."""
    if not hasattr(caster, "cast_labels"):
        return caster.perspective(pose, rq.intrinsics).labels
    n = len(rq.rays_in_camera)
    # float32 as the caster takes them (the same rounding of the same float64 values)
    dirs = np.take((rq.rays_in_camera @ pose.world_from_camera.T).astype(np.float32), rq.cast_order, axis=0)
    o = np.array(pose.position_m, np.float64).astype(np.float32)
    origins = np.frombuffer(bytearray(o.tobytes() * n), np.float32).reshape(n, 3)  # n copies, 20x faster than broadcasting
    lab = caster.cast_labels(origins, dirs)
    h, w = rq.shape_px
    img = np.full(h * w, VOID, np.uint8)
    img[rq.cast_pixels] = lab
    return img.reshape(h, w)


def _pattern_search(caster: RayCaster, t: RefineTask
                    ) -> Generator[list[Pose], list[Future], tuple[Pose, np.ndarray, float, float, int]]:
    """The pattern search of one task (today's :func:`refine_pose`, step for step): yields the
    poses it needs cast, is sent a future label image each, returns (pose, scores,
    likelihood, start likelihood, evaluations)."""
    start, rq = t.start, t.query
    x0 = np.array([start.position_m[0], start.position_m[1], start.yaw_deg, start.pitch_deg, start.roll_deg], float)
    d = 5 if t.tilt else 3
    box = np.array([t.box_m, t.box_m, t.box_deg, t.tilt_limit_deg, t.tilt_limit_deg])[:d]
    lo, hi = x0[:d] - box, x0[:d] + box
    step_m, step_deg = t.step_m, t.step_deg
    step = np.array([step_m or t.box_m / 2, step_m or t.box_m / 2, step_deg or t.box_deg / 2, step_deg or 1.0, step_deg or 1.0])[:d]
    min_step = np.array([t.min_step_m, t.min_step_m, t.min_step_deg, t.min_step_deg, t.min_step_deg])[:d]
    max_evaluations = t.max_evaluations
    z = float(start.position_m[2])

    def pose_of(v: np.ndarray) -> Pose:
        full = x0.copy()
        full[:d] = v
        return Pose((float(full[0]), float(full[1]), z), float(wrap_deg(full[2])), float(full[3]), float(full[4]))

    # scored trials: a step back to where the search came from is not rendered again (it
    # differs from the stored one by float rounding of x + s - s only)
    seen: dict[tuple, tuple[np.ndarray, float]] = {}

    def evaluate(vs: list[np.ndarray]):
        keys = [tuple(np.round(v, 9).tolist()) for v in vs]
        new = [i for i, key in enumerate(keys) if key not in seen]
        if new:
            s_new, l_new = yield from rq.scored(caster, [pose_of(vs[i]) for i in new])
            for i, si, li in zip(new, s_new, l_new):
                seen[keys[i]] = (si, li)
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
    s0, l0 = yield from evaluate([x0[:d]] + first)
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
            s, l = yield from evaluate(trials)
        n_eval += len(trials)
        i = int(np.argmax(l))
        if l[i] > best_l:
            best_v, best_s, best_l = trials[i], s[i], float(l[i])
        else:
            step = step / 2.0
    return pose_of(best_v), np.asarray(best_s), best_l, start_l, n_eval


def refine_poses(caster: RayCaster, tasks: list[RefineTask]) -> list[RefineResult]:
    """The pattern searches of ``tasks`` interleaved; each result is bit for bit
    :func:`refine_pose`'s of its task alone.

    One thread casts the trial poses one image at a time, in the order asked, while this one
    scores the images already cast and steps the searches: a search's next trials join the
    queue as soon as its step is taken, so with two searches or more the ray casting hardly
    waits for the scoring (and with one, it waits for the last image's only).
    """
    t0 = time.perf_counter()
    searches = [_pattern_search(caster, t) for t in tasks]
    out: list[RefineResult | None] = [None] * len(tasks)
    queue: deque[tuple[int, list[Future]]] = deque()
    pool = ThreadPoolExecutor(1, thread_name_prefix="semvps-refine-cast")

    def advance(i: int, images: list[Future] | None) -> None:
        try:
            poses = next(searches[i]) if images is None else searches[i].send(images)
        except StopIteration as stop:
            pose, s, lk, start_l, n_eval = stop.value
            out[i] = RefineResult(pose, s, lk, tasks[i].start, start_l, n_eval, time.perf_counter() - t0)
            return
        queue.append((i, [pool.submit(_cast_image, caster, tasks[i].query, p) for p in poses]))

    try:
        for i in range(len(tasks)):
            advance(i, None)
        while queue:
            advance(*queue.popleft())
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return out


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
    rq = RefineQuery(query, intrinsics, n_classes=n_classes, bf_threshold_px=bf_threshold_px, params=params, scorer=scorer)
    task = RefineTask(rq, start, box_m=box_m, box_deg=box_deg, step_m=step_m, step_deg=step_deg, min_step_m=min_step_m,
                      min_step_deg=min_step_deg, tilt=tilt, tilt_limit_deg=tilt_limit_deg, max_evaluations=max_evaluations)
    return refine_poses(caster, [task])[0]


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

    The box is one grid step in position and one yaw step (the candidate grid's); the
    refinements run interleaved (:func:`refine_poses`).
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
    rq = RefineQuery(query, intrinsics, n_classes=n_classes, bf_threshold_px=bf_threshold_px, params=params)
    tasks = [RefineTask(rq, c.pose(*divmod(int(o), lik.shape[1])), box_m=float(c.spacing_m), box_deg=yaw_step, tilt=tilt, **kw)
             for o in order]
    best: RefineResult | None = None
    for res in refine_poses(caster, tasks):
        if best is None or res.likelihood > best.likelihood:
            best = res
    return best
