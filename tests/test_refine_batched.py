"""The interleaved refinement (semvps.search.refine.refine_poses, used by the basins of
semvps.pipeline.basins) against the sequential one it replaced, on real queries of the
synthetic cities: every basin's pose, scores, likelihood, log posterior and evaluation count,
and so the pick, are the same bits.

The reference is the sequential code as it was before (commit 209942e: refine_pose with
_render_many, and refine_basins / polish_tilt called basin after basin), frozen below: each
basin's pattern search alone, its trial poses cast in batches of that search only, its own
QueryScorer per polish.  Queries are made as bench/pick.py makes its paper-imu ones (the
city's reality rendered at an off-grid truth, the paper-imu grid around a demo prior), at a
160 px working width and 0.5° panoramas to keep the tests short.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pytest

from semvps import demo
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.classes import VOID
from semvps.frames import Pose, wrap_deg
from semvps.likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from semvps.metrics import QueryScorer
from semvps.pipeline import basins as B
from semvps.pipeline.prior_density import prior_density
from semvps.pipeline.search import run_search
from semvps.query import to_working_resolution
from semvps.render import RayCaster
from semvps.search import refine as R
from semvps.search.candidates import PRESETS, make_candidates
from semvps.search.fast.query_prep import camera_rays

BETA = 40.0  # Config.pick_temperature


# -- the sequential reference (frozen copy of the code before the interleaving) ----------------

@dataclass(frozen=True)
class _RefResult:
    pose: Pose
    scores: np.ndarray
    likelihood: float
    start_pose: Pose
    start_likelihood: float
    n_evaluations: int
    time_s: float


def _clip(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(v, lo), hi)


def _ref_render_many(caster: RayCaster, poses: list[Pose], intrinsics: Intrinsics, rays_cam: np.ndarray,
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


def _ref_refine_pose(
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
) -> _RefResult:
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
            imgs = _ref_render_many(caster, [pose_of(vs[i]) for i in new], intrinsics, rays_cam, pixels)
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
    return _RefResult(pose_of(best_v), np.asarray(best_s), best_l, start, start_l, n_eval, time.perf_counter() - t0)

def _ref_refine_basins(caster, stage, starts, *, density, beta, refine=True, bf_threshold_px=None, max_evaluations=120):
    res = stage.result
    c = res.candidates
    yaw_step = float(np.median(np.abs(np.diff(c.yaw_deg)))) if len(c.yaw_deg) > 1 else 1.0
    lik = np.asarray(res.likelihood)
    scorer = QueryScorer(np.asarray(stage.query), n_classes=stage.n_classes, threshold_px=bf_threshold_px) if refine else None
    out = []
    for p, r in starts:
        g = c.pose(p, r)
        if refine:
            rr = _ref_refine_pose(caster, stage.query, stage.intrinsics, g, n_classes=stage.n_classes,
                                  bf_threshold_px=bf_threshold_px, params=stage.params, box_m=float(c.spacing_m),
                                  box_deg=yaw_step, scorer=scorer, max_evaluations=max_evaluations)
            pose, sc, lk, n_ev = rr.pose, np.asarray(rr.scores), float(rr.likelihood), rr.n_evaluations
            is_best = p == res.best_position_index and r == res.best_rotation_index
            if is_best and lk < float(lik[p, r]):
                pose, sc, lk = g, np.asarray(res.best_scores), float(lik[p, r])
        else:
            pose, sc, lk, n_ev = g, B._grid_scores(res, p, r), float(lik[p, r]), 0
        lp = beta * math.log(max(lk, 1e-300)) + (density.log_pose(pose.position_m, pose.yaw_deg) if density else 0.0)
        out.append(B.Basin(g, pose, sc, lk, lp, bool(refine), n_ev))
    return out


def _ref_polish_tilt(caster, stage, basin, *, density, beta, bf_threshold_px=None, max_evaluations=60):
    c = stage.result.candidates
    yaw_step = float(np.median(np.abs(np.diff(c.yaw_deg)))) if len(c.yaw_deg) > 1 else 1.0
    rr = _ref_refine_pose(caster, stage.query, stage.intrinsics, basin.pose, n_classes=stage.n_classes,
                          bf_threshold_px=bf_threshold_px, params=stage.params, box_m=0.25 * float(c.spacing_m),
                          box_deg=0.25 * yaw_step, tilt=True, max_evaluations=max_evaluations)
    if rr.likelihood <= basin.likelihood:
        return basin
    lp = beta * math.log(max(rr.likelihood, 1e-300)) + (density.log_pose(rr.pose.position_m, rr.pose.yaw_deg) if density else 0.0)
    return B.Basin(basin.grid_pose, rr.pose, np.asarray(rr.scores), float(rr.likelihood), lp, True,
                   basin.n_evaluations + rr.n_evaluations)


def _ref_refine_and_pick(caster, stage, *, rule, n_basins, density, beta, refine, bf_threshold_px=None, also=()):
    t0 = time.perf_counter()
    refine = bool(refine and stage.refine_allowed)
    if rule == "posterior":
        basins, owner = [], []
        for st in (stage, *also):
            sep = max(2, int(math.ceil(B.BASIN_SEPARATION_M / float(st.result.candidates.spacing_m) - 1e-9)))
            starts = B.find_basins(st.result, max(1, int(n_basins)), density=density, beta=beta, sep_steps=sep)
            got = _ref_refine_basins(caster, st, starts, density=density, beta=beta, refine=refine, bf_threshold_px=bf_threshold_px)
            basins += got
            owner += [st] * len(got)
        if refine:
            top = max(b.log_posterior for b in basins)
            floor = top - beta * math.log(B.MAX_POLISH_GAIN)
            basins = [_ref_polish_tilt(caster, st, b, density=density, beta=beta, bf_threshold_px=bf_threshold_px)
                      if b.log_posterior >= floor else b for b, st in zip(basins, owner)]
    else:
        starts = B.find_basins(stage.result, 1, density=None)
        basins = _ref_refine_basins(caster, stage, starts, density=density, beta=beta, refine=refine, bf_threshold_px=bf_threshold_px)
    return B.pick(basins, rule, time.perf_counter() - t0)


# -- queries as bench/pick.py makes its paper-imu ones -------------------------------------------

K_FULL = Intrinsics.from_fov(120.0, 1000, 750)


@pytest.fixture(scope="module")
def cities():
    made = {}
    yield made
    for _, model_rc, reality_rc in made.values():
        model_rc.close()
        reality_rc.close()


def _case(cities: dict, scenario: str, i: int):
    """bench/pick.py's i-th paper-imu query of ``scenario`` (its city seed (i // 3) % 2), its
    fast search ranked by the log posterior, and the prior's density."""
    key = (scenario, (i // 3) % 2)
    if key not in cities:
        city = synthetic.make_city(*key)
        cities[key] = (city, RayCaster(city.model), RayCaster(demo.dynamic_as_void(city.reality)))
    city, model_rc, reality_rc = cities[key]
    imu = PRESETS["paper-imu"]
    case = demo.draw_case(city, reality_rc, model_rc, imu, np.random.default_rng([0, 40, i]), K_FULL, scenario)
    q, k = to_working_resolution(case.query_full, K_FULL, 160)
    cands = make_candidates(model_rc, case.prior, imu)
    density = prior_density(case.prior, demo.stated_accuracy_m(scenario), demo.stated_yaw_accuracy_deg(), has_compass=True)
    rank = (density.log_position(cands.positions_m), density.log_yaw(cands.rotations()[:, 0]), BETA)
    stage = run_search(model_rc, q, k, cands, params=PAPER_TABLE_I, rank_prior=rank, pano_res_deg=0.5)
    return model_rc, stage, density, case.truth


def _assert_same_bits(got, want) -> None:
    assert len(got.basins) == len(want.basins)
    for b, w in zip(got.basins, want.basins):
        assert b.grid_pose == w.grid_pose and b.pose == w.pose  # float fields compared exactly
        assert np.asarray(b.scores).tobytes() == np.asarray(w.scores).tobytes()
        assert (b.likelihood, b.log_posterior, b.n_evaluations, b.refined) == (w.likelihood, w.log_posterior, w.n_evaluations,
                                                                              w.refined)
    assert got.best.pose == want.best.pose and got.best.log_posterior == want.best.log_posterior


@pytest.mark.parametrize("scenario, i", [("street", 0), ("alley", 2)])
def test_the_basins_and_the_pick_are_the_bits_of_the_sequential_refinement(cities, scenario, i):
    rc, stage, density, _ = _case(cities, scenario, i)
    kw = dict(rule="posterior", n_basins=4, density=density, beta=BETA, refine=True)
    got, want = B.refine_and_pick(rc, stage, **kw), _ref_refine_and_pick(rc, stage, **kw)
    _assert_same_bits(got, want)
    assert all(b.refined and b.n_evaluations > 20 for b in got.basins)
    assert any(b.pose != b.grid_pose for b in got.basins)  # the refinement moved below the grid
    if scenario == "alley":  # several basins: their searches ran interleaved
        assert len(got.basins) >= 2
    kw = dict(rule="likelihood", n_basins=1, density=density, beta=BETA, refine=True)  # the paper's pick
    _assert_same_bits(B.refine_and_pick(rc, stage, **kw), _ref_refine_and_pick(rc, stage, **kw))


class _Counting:
    """A caster that counts the rays it is asked to cast (and, without ``labels``, has only
    ``perspective``: the fallback path)."""

    def __init__(self, rc: RayCaster, labels: bool = True):
        self.rc, self.rays, self.images = rc, 0, 0
        if labels:
            self.cast_labels = self._cast_labels

    def _cast_labels(self, origins, dirs):
        self.rays += len(dirs)
        return self.rc.cast_labels(origins, dirs)

    def perspective(self, pose, intrinsics):
        self.images += 1
        return self.rc.perspective(pose, intrinsics)


def _same_result(got, want) -> None:
    assert (got.pose, got.likelihood, got.start_pose, got.start_likelihood, got.n_evaluations) == (
        want.pose, want.likelihood, want.start_pose, want.start_likelihood, want.n_evaluations)
    assert np.asarray(got.scores).tobytes() == np.asarray(want.scores).tobytes()


def test_each_interleaved_search_is_its_sequential_search_and_a_pose_is_cast_once(cities):
    rc, stage, _, truth = _case(cities, "street", 0)
    q, k, n = stage.query, stage.intrinsics, stage.n_classes
    g = stage.result.best_pose
    off = Pose((truth.position_m[0] + 0.6, truth.position_m[1] - 0.4, truth.position_m[2]), truth.yaw_deg + 0.7, 0.5, -0.3)
    opts = [dict(start=g), dict(start=off, tilt=True, max_evaluations=40), dict(start=g, max_evaluations=5),
            dict(start=off, box_m=0.5, box_deg=2.0, step_m=0.2, step_deg=0.5, min_step_m=0.1, max_evaluations=30)]
    counting = _Counting(rc)
    rq = R.RefineQuery(q, k, n_classes=n, params=stage.params)
    got = R.refine_poses(counting, [R.RefineTask(rq, **o) for o in opts])
    for o, r in zip(opts, got):
        o = dict(o)
        _same_result(r, _ref_refine_pose(rc, q, k, o.pop("start"), n_classes=n, params=stage.params, **o))
    assert got[2].n_evaluations == 5 and got[0].n_evaluations > 20
    # an image cast is the caster's own perspective image on the query's valid pixels
    img = R._cast_image(rc, rq, off)
    valid = q != VOID
    assert np.array_equal(img[valid], rc.perspective(off, k).labels[valid]) and np.all(img[~valid] == VOID)
    # the rays cast: the valid pixels of each distinct pose once (the queue holds no pose twice
    # once it is scored); casting again the poses of a search already made casts nothing
    n_valid = int(np.count_nonzero(q != VOID))
    assert 0 < n_valid < q.size and counting.rays % n_valid == 0
    cast = counting.rays
    again = R.refine_poses(counting, [R.RefineTask(rq, **opts[0])])[0]
    _same_result(again, got[0])
    assert counting.rays == cast
    # refine_pose is one task alone; a caster with only `perspective` gets the same answer
    _same_result(R.refine_pose(rc, q, k, off, n_classes=n, tilt=True, max_evaluations=40), got[1])
    persp = _Counting(rc, labels=False)
    _same_result(R.refine_pose(persp, q, k, g, n_classes=n, max_evaluations=12),
                 _ref_refine_pose(persp, q, k, g, n_classes=n, max_evaluations=12))
    assert persp.images > 0


def test_a_bad_box_or_query_is_named():
    k = Intrinsics.from_fov(90.0, 8, 6)
    rq = R.RefineQuery(np.zeros((6, 8), np.uint8), k, n_classes=2)
    with pytest.raises(ValueError, match="box_m must be a positive number, got 0.0"):
        R.RefineTask(rq, Pose((0.0, 0.0, 1.5)), box_m=0.0)
    with pytest.raises(ValueError, match="min_step_deg must be a positive number, got nan"):
        R.RefineTask(rq, Pose((0.0, 0.0, 1.5)), min_step_deg=float("nan"))
    with pytest.raises(ValueError, match="query is 7x6 but the camera is 8x6"):
        R.RefineQuery(np.zeros((6, 7), np.uint8), k, n_classes=2)
