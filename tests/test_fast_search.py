"""Fast matching (semvps.search.fast / refine / backends) against the exact reference."""

import math

import numpy as np
import pytest

from semvps import demo
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.classes import VOID
from semvps.frames import Pose, world_from_camera_rotation, wrap_deg
from semvps.metrics import QueryScorer
from semvps.projection import perspective_lut
from semvps.query import to_working_resolution
from semvps.render import RayCaster
from semvps.search.backends import BackendUnavailable, get_backend, limit_blas_threads
from semvps.search.candidates import SearchPreset, make_candidates
from semvps.search.exact import SearchResult, exact_search
from semvps.search.fast import FastSchedule, FastSearchResult, Level, _PreparedQuery, fast_search, scan_yaws, shifted_flat_index
from semvps.search.panoramas import RenderedPanoramas
from semvps.search.refine import refine_pose, refine_search

K_FULL = Intrinsics.from_fov(120.0, 1000, 750)
K = K_FULL.scaled(0.25)  # 250 x 188, the working size


@pytest.fixture(scope="module")
def cities():
    out = {}
    for sc in ("street", "foliage", "alley"):
        city = synthetic.make_city(sc, 0)
        out[sc] = (city, RayCaster(city.model), RayCaster(demo.dynamic_as_void(city.reality)))
    yield out
    for _, a, b in out.values():
        a.close()
        b.close()


def _query(city, reality_rc, model_rc, preset, seed, scenario):
    case = demo.draw_case(city, reality_rc, model_rc, preset, np.random.default_rng(seed), K_FULL, scenario)
    q, k = to_working_resolution(case.query_full, K_FULL, 250)
    return case, q, k


def test_shifted_lookup_is_perspective_lut():
    pq = _PreparedQuery(np.zeros(K.size, np.uint8), K, 6, None)
    ref, pitch, roll = 37.3, 1.7, -0.8
    _, az, el = pq.rotation(ref, pitch, roll)
    for d in (-30, -7, 0, 1, 12, 30):
        lut = perspective_lut(K, world_from_camera_rotation(ref + d, pitch, roll), 720, 1440)
        got = shifted_flat_index(az, el, 720, 1440, 4 * d)
        assert np.array_equal(got, lut.flat_index.ravel().astype(np.int64))


def _panos_and_query(cities, scenario="street", seed=3):
    city, model_rc, reality_rc = cities[scenario]
    rng = np.random.default_rng(seed)
    xy = city.sample_street_position(rng, margin_m=1.5)
    pos = (float(xy[0]), float(xy[1]), 1.5)
    truth = Pose(pos, 41.3, 1.2, -0.7)
    q = reality_rc.perspective(truth, K).labels
    positions = [(pos[0] + dx, pos[1] + dy, 1.5) for dx, dy in ((0, 0), (0.7, -0.4), (-1.1, 0.6))]
    return q, model_rc, positions, truth


@pytest.mark.parametrize("height,yaw_step,bf_tol", [(180, 1.0, 0.06), (90, 1.5, 0.15)])
def test_scan_yaws_dice_jaccard_are_exact_at_the_panorama_resolution(cities, height, yaw_step, bf_tol):
    q, model_rc, positions, truth = _panos_and_query(cities)
    panos = np.stack([model_rc.panorama(p, height).labels for p in positions])
    yaws = 40.0 + np.arange(-12, 13) * yaw_step  # 1.5° at 2° cells: four phases
    fast = scan_yaws(q, K, panos, yaws, n_classes=6, pitch_deg=truth.pitch_deg, roll_deg=truth.roll_deg)
    scorer = QueryScorer(q, 6)
    exact = np.array([[scorer.score_many(pano.ravel()[perspective_lut(K, world_from_camera_rotation(y, truth.pitch_deg, truth.roll_deg),
                                                                        height, 2 * height).flat_index][None])[0]
                       for y in yaws] for pano in panos])
    np.testing.assert_allclose(fast[..., :2], exact[..., :2], atol=1e-9)
    # BF is approximated in panorama space: same shape along yaw, offset growing with the cell size
    assert np.corrcoef(fast[..., 2].ravel(), exact[..., 2].ravel())[0, 1] > 0.95
    assert np.abs(fast[..., 2] - exact[..., 2]).mean() < bf_tol


def test_scan_yaws_void_in_panoramas_restricts_the_domain(cities):
    q, model_rc, positions, truth = _panos_and_query(cities, seed=5)
    panos = np.stack([model_rc.panorama(p, 90).labels for p in positions])
    panos[:, 30:40, 60:100] = VOID  # a hole in the stored panoramas
    panos[1, 50:, :] = VOID
    yaws = np.array([0.0, 90.0, 181.0, 270.0])  # sparse yaws: one job per (panorama, yaw)
    fast = scan_yaws(q, K, panos, yaws, n_classes=6, pitch_deg=truth.pitch_deg, roll_deg=truth.roll_deg)
    scorer = QueryScorer(q, 6)
    for i, pano in enumerate(panos):
        for j, y in enumerate(yaws):
            img = pano.ravel()[perspective_lut(K, world_from_camera_rotation(y, truth.pitch_deg, truth.roll_deg), 90, 180).flat_index]
            s = scorer.score(img)
            np.testing.assert_allclose(fast[i, j, :2], [s.dice, s.jaccard], atol=1e-9)


def _small_space(cities, scenario, seed, preset, pano_res_deg, **kw):
    city, model_rc, reality_rc = cities[scenario]
    case, q, k = _query(city, reality_rc, model_rc, preset, seed, scenario)
    c = make_candidates(model_rc, case.prior, preset)
    prov = RenderedPanoramas(model_rc)
    ex = exact_search(model_rc, q, k, c, n_classes=6, panoramas=prov, pano_res_deg=pano_res_deg)
    fr = fast_search(q, k, c, prov, n_classes=6, pano_res_deg=pano_res_deg, **kw)
    return case, q, k, c, ex, fr


def test_fast_search_returns_the_exhaustive_argmax(cities):
    """The small version of bench/fast_equivalence.py: 6 queries, 2 per scenario."""
    preset = SearchPreset("t", 3.0, 1.0, 10.0, 2.0, altitude="prior")
    same = 0
    for i in range(6):
        sc = ("street", "foliage", "alley")[i % 3]
        case, q, k, c, ex, fr = _small_space(cities, sc, 100 + i, preset, 1.0)
        assert isinstance(fr, FastSearchResult) and isinstance(fr, SearchResult)
        assert fr.scores.shape == ex.scores.shape and fr.likelihood.shape == ex.likelihood.shape
        assert fr.position_likelihood().shape == (len(c.positions_m),)
        assert set(np.unique(fr.stage)) <= {0, 1, 2, 3} and (fr.stage == 3).sum() == fr.stats["reranked"]
        # re-ranked values are the exact scorer's, bit for bit
        np.testing.assert_array_equal(fr.scores[fr.stage == 3], ex.scores[fr.stage == 3])
        assert fr.best_likelihood == pytest.approx(ex.likelihood[fr.best_position_index, fr.best_rotation_index])
        b_ex, b_fa = (ex.best_position_index, ex.best_rotation_index), (fr.best_position_index, fr.best_rotation_index)
        same += b_ex == b_fa
        rots = c.rotations()
        assert np.abs(c.grid_ij[b_ex[0]] - c.grid_ij[b_fa[0]]).max() <= 1
        assert abs(wrap_deg(rots[b_ex[1], 0] - rots[b_fa[1], 0])) <= preset.yaw_step_deg + 1e-9
        for key in ("query_s", "level0_s", f"level{len(fr.stats['levels']) - 1}_s", "exact_s", "panoramas_s", "search_s", "total_s"):
            assert key in fr.timing_s
    assert same >= 5


def test_fast_search_over_pitch_and_roll_and_single_level(cities):
    preset = SearchPreset("t", 2.0, 1.0, 6.0, 2.0, 1.0, 1.0, 1.0, 1.0, altitude="prior")
    case, q, k, c, ex, fr = _small_space(cities, "street", 7, preset, 1.0, top_k=48)
    assert c.n_rotations == 7 * 9
    assert (fr.best_position_index, fr.best_rotation_index) == (ex.best_position_index, ex.best_rotation_index)
    assert fr.stats["levels"][0]["tilts"] == 1  # the coarse level: central pitch/roll only
    assert fr.stats["levels"][-1]["rotations_binned"] == 9  # every (pitch, roll) pair binned (one yaw phase)
    one = fast_search(q, k, c, RenderedPanoramas(cities["street"][1]), n_classes=6, pano_res_deg=1.0, coarse_to_fine=False, top_k=48)
    assert (one.best_position_index, one.best_rotation_index) == (ex.best_position_index, ex.best_rotation_index)
    assert (one.stage >= 2).all() and "level1_s" not in one.timing_s
    # pitch/roll given: the IMU values replace the grid (paper-imu)
    imu = fast_search(q, k, c, RenderedPanoramas(cities["street"][1]), n_classes=6, pano_res_deg=1.0,
                      pitch_deg=case.prior.pitch_deg, roll_deg=case.prior.roll_deg)
    assert imu.candidates.n_rotations == 7 and imu.best_pose.pitch_deg == pytest.approx(case.prior.pitch_deg)


def test_fast_search_checks_its_inputs(cities):
    city, model_rc, _ = cities["street"]
    c = make_candidates(model_rc, Pose((0.0, 0.0, 1.5)), SearchPreset("t", 1.0, 1.0, 2.0, 2.0, altitude="prior"))
    prov = RenderedPanoramas(model_rc)
    q = np.zeros(K.size, np.uint8)
    with pytest.raises(ValueError, match="camera is 250x188"):
        fast_search(q[:, :-1], K, c, prov, n_classes=6)
    with pytest.raises(ValueError, match=r"labels \[7\]"):
        fast_search(np.full(K.size, 7, np.uint8), K, c, prov, n_classes=6)
    with pytest.raises(ValueError, match="top_k"):
        fast_search(q, K, c, prov, n_classes=6, top_k=0)
    with pytest.raises(ValueError, match="1..64 classes"):
        fast_search(q, K, c, prov, n_classes=65)
    with pytest.raises(ValueError, match="panoramas"):
        fast_search(q, K, c, None, n_classes=6)
    with pytest.raises(ValueError, match="at least one level"):
        FastSchedule(levels=())
    with pytest.raises(ValueError, match="res_deg"):
        Level(0.0)
    with pytest.raises(ValueError, match="keep >= 1"):
        FastSchedule(levels=(Level(4.0), Level(2.0)))


def test_backends():
    assert get_backend("numpy").name == "numpy"
    with pytest.raises(ValueError, match="unknown array backend 'nope'"):
        get_backend("nope")
    try:
        import cupy  # noqa: F401
    except ImportError:
        with pytest.raises(BackendUnavailable, match="pip install cupy"):
            get_backend("cupy")
    with limit_blas_threads(1):
        a = np.ones((64, 64), np.float32) @ np.ones((64, 64), np.float32)
    assert a[0, 0] == 64


def test_refinement_moves_towards_an_off_grid_truth(cities):
    city, model_rc, _ = cities["street"]
    k = K_FULL.scaled(0.125)
    xy = city.sample_street_position(np.random.default_rng(11), margin_m=2.0)
    truth = Pose((float(xy[0]) + 0.37, float(xy[1]) - 0.41, 1.5), 23.6)
    q = model_rc.perspective(truth, k).labels  # the model itself: the exact likelihood peaks at the truth
    start = Pose((float(xy[0]), float(xy[1]), 1.5), 24.0)
    r = refine_pose(model_rc, q, k, start, n_classes=6, max_evaluations=60)
    assert r.likelihood >= r.start_likelihood and r.n_evaluations <= 60
    err0 = math.hypot(start.position_m[0] - truth.position_m[0], start.position_m[1] - truth.position_m[1])
    err1 = math.hypot(r.pose.position_m[0] - truth.position_m[0], r.pose.position_m[1] - truth.position_m[1])
    assert err1 < err0 and abs(r.pose.yaw_deg - truth.yaw_deg) < abs(start.yaw_deg - truth.yaw_deg) + 0.25
    # refine_search starts from the best exactly scored candidate of a search
    c = make_candidates(model_rc, start, SearchPreset("t", 1.0, 1.0, 2.0, 1.0, altitude="prior"))
    fr = fast_search(q, k, c, RenderedPanoramas(model_rc), n_classes=6, pano_res_deg=0.5)
    rs = refine_search(model_rc, q, k, fr, n_classes=6, max_evaluations=40)
    assert rs.likelihood >= fr.best_likelihood - 1e-12


def test_cascade_helpers():
    from semvps.search.fast import _coarse_positions, _covering_columns, _merge_windows, _nms

    rng = np.random.default_rng(0)
    i, j = np.meshgrid(np.arange(-6, 7), np.arange(-6, 7), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    ij = ij[rng.random(len(ij)) > 0.3]  # holes, as buildings leave
    sub = _coarse_positions(ij, 2)
    d = np.abs(ij[:, None, :] - ij[None, sub, :]).max(axis=2).min(axis=1)
    assert d.max() <= 1  # every position within one step of the sub-grid
    jobs = np.array([[3, 10], [3, 12], [3, 20], [5, 0]])
    merged, S = _merge_windows(jobs, 5)
    assert merged.tolist() == [[3, 10], [3, 20], [5, 0]] and S == 7
    for p, a in jobs:  # every original window inside a merged one
        assert any(mp == p and ma <= a and a + 5 <= ma + S for mp, ma in merged)
    assert _covering_columns(np.array([350, 5]), 10, 360, 1) == (349, 27)
    assert _covering_columns(np.arange(0, 360, 30), 40, 360, 1) is None
    picked = _nms(np.array([0, 1, 2]), np.array([0, 0, 0]), np.array([0.9, 0.8, 0.7]),
                  np.array([[0, 0], [1, 0], [5, 5]]), np.zeros(1), 3, 1, 4.0)
    assert picked == [(0, 0), (2, 0)]  # position 1 is within a step of position 0
    from semvps.search.fast.selection import _neighbourhoods

    centre = int(np.flatnonzero((ij == [0, 0]).all(axis=1))[0]) if ((ij == [0, 0]).all(axis=1)).any() else 0
    kk, qq = _neighbourhoods(ij, np.array([centre, centre]), 2, 2)  # a stride-2 lattice around the centre
    off = ij[qq] - ij[centre]
    assert set(kk.tolist()) <= {0, 1} and np.all(np.abs(off) <= 2) and np.all(off % 2 == 0)
    full = {tuple(v) for v in ij.tolist() if max(abs(v[0] - ij[centre][0]), abs(v[1] - ij[centre][1])) <= 2
            and (v[0] - ij[centre][0]) % 2 == 0 and (v[1] - ij[centre][1]) % 2 == 0}
    assert {tuple(v) for v in ij[qq[kk == 0]].tolist()} == full
    _, q1 = _neighbourhoods(ij, np.array([centre]), 1)  # stride 1: the whole 3x3 neighbourhood
    assert sorted(q1.tolist()) == np.flatnonzero(np.abs(ij - ij[centre]).max(axis=1) <= 1).tolist()


def test_schedule_for_region_bounds_the_first_level():
    from semvps.search.fast import DEFAULT_SCHEDULE, _coarse_positions, schedule_for_region

    assert schedule_for_region(40.0, 1.0, 30.0, 1.0) is DEFAULT_SCHEDULE  # paper-imu: today's cascade
    sch = schedule_for_region(150.0, 1.0, 180.0, 1.0)  # the auto region's cap, compass-free
    n = 150
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    ij = np.column_stack([i.ravel(), j.ravel()])
    ij = ij[(ij**2).sum(axis=1) <= n * n]  # ~70 700 grid nodes
    first, later = sch.levels[0], sch.levels[1:]
    sub = _coarse_positions(ij, first.position_stride)
    assert 1000 <= len(sub) <= 3000 < len(ij) // 20
    # every column shift of a position at once: the yaw step is the first level's cell
    assert first.yaw_step_deg == pytest.approx(180.0 / round(180.0 / first.res_deg))
    # the later levels' neighbourhoods reach every node the sub-grid skipped
    from scipy.ndimage import distance_transform_cdt

    grid = np.ones((2 * n + 1, 2 * n + 1), bool)
    grid[tuple((ij[sub] + n).T)] = False
    d = distance_transform_cdt(grid, metric="chessboard")[tuple((ij + n).T)]
    inner = (ij**2).sum(axis=1) <= (n - 2 * first.position_stride) ** 2
    assert d[inner].max() == first.position_stride // 2  # inside the disc
    assert d.max() <= first.position_stride - 1  # at the rim, where the sub-grid's nodes fall outside
    assert later[0].radius_steps >= d[inner].max() and later[0].position_stride <= d[inner].max()
    assert later[0].radius_steps + later[1].radius_steps >= d.max()
    assert all(lv.keep >= 32 for lv in later)
    # grows with the disc, bounded
    strides = [schedule_for_region(r, 1.0, 180.0, 1.0).levels[0].position_stride for r in (10, 40, 70, 100, 150)]
    assert strides == sorted(strides) and strides[-1] <= 6
    with pytest.raises(ValueError, match="radius_m"):
        schedule_for_region(0.0, 1.0, 30.0, 1.0)
    with pytest.raises(ValueError, match="yaw_range_deg"):
        schedule_for_region(40.0, 1.0, float("nan"), 1.0)


def test_full_circle_finds_a_query_whose_prior_yaw_is_170_deg_off(cities):
    from semvps.search.fast import schedule_for_region

    city, model_rc, _ = cities["street"]
    xy = city.sample_street_position(np.random.default_rng(21), margin_m=3.0)
    truth = Pose((float(xy[0]) + 0.3, float(xy[1]) - 0.2, 1.5), 63.4, 1.0, -0.5)
    q = model_rc.perspective(truth, K).labels  # rendered from the model at a known pose
    prior = Pose((float(xy[0]) + 1.0, float(xy[1]) + 1.0, 1.5), float(wrap_deg(truth.yaw_deg + 170.0)), 1.0, -0.5)
    preset = SearchPreset("t", 3.0, 1.0, 180.0, 1.0, altitude="prior")  # compass-free: ±180° around the prior
    c = make_candidates(model_rc, prior, preset)
    assert len(c.yaw_deg) == 361
    sch = schedule_for_region(preset.radius_m, preset.spacing_m, preset.yaw_range_deg, preset.yaw_step_deg)
    fr = fast_search(q, K, c, RenderedPanoramas(model_rc), n_classes=6, schedule=sch, pano_res_deg=0.5,
                     pitch_deg=truth.pitch_deg, roll_deg=truth.roll_deg)
    best = fr.best_pose
    assert abs(wrap_deg(best.yaw_deg - truth.yaw_deg)) <= 1.0
    assert math.hypot(best.position_m[0] - truth.position_m[0], best.position_m[1] - truth.position_m[1]) <= 1.0
    lv0 = fr.stats["levels"][0]
    assert lv0["yaws"] >= 90 and lv0["candidates_scored"] == lv0["positions"] * lv0["yaws"]  # every 4° of the circle
    # the exact hill climb's values are exact too, and the answer is the best of them
    assert fr.stats["exact"] == int((fr.stage == 3).sum()) == fr.stats["polished"] + 16
    assert fr.best_likelihood == pytest.approx(fr.likelihood[fr.stage == 3].max())
    np.testing.assert_array_equal(fr.best_scores, fr.scores[fr.best_position_index, fr.best_rotation_index])


def test_large_region_finds_a_query_60_m_from_the_prior(cities):
    from semvps.search.fast import schedule_for_region

    city, model_rc, _ = cities["street"]
    rng = np.random.default_rng(5)
    lo, hi = city.model.bounds_m()[:, :2]
    for _ in range(200):  # a truth on a street with a prior 60 m away inside the city
        xy = city.sample_street_position(rng, margin_m=3.0)
        ang = rng.uniform(0, 2 * np.pi)
        pxy = xy + 60.0 * np.array([np.sin(ang), np.cos(ang)])
        if np.all(pxy > lo + 5) and np.all(pxy < hi - 5):
            break
    truth = Pose((float(xy[0]), float(xy[1]), 1.5), 211.3 - 360.0)
    q = model_rc.perspective(truth, K).labels
    prior = Pose((float(pxy[0]), float(pxy[1]), 1.5), float(wrap_deg(truth.yaw_deg - 12.0)))
    preset = SearchPreset("t", 70.0, 1.0, 20.0, 2.0, altitude="prior")
    c = make_candidates(model_rc, prior, preset)
    sch = schedule_for_region(preset.radius_m, preset.spacing_m, preset.yaw_range_deg, preset.yaw_step_deg)
    assert sch.levels[0].position_stride >= 3
    fr = fast_search(q, K, c, RenderedPanoramas(model_rc), n_classes=6, schedule=sch, pano_res_deg=0.5)
    best = fr.best_pose
    assert math.hypot(best.position_m[0] - truth.position_m[0], best.position_m[1] - truth.position_m[1]) <= 1.5
    assert abs(wrap_deg(best.yaw_deg - truth.yaw_deg)) <= 2.0
    # what each level scored, as the engine reports it under search.levels
    levels = fr.stats["levels"]
    assert isinstance(levels, list) and len(levels) == len(sch.levels)
    for lv in levels:
        assert isinstance(lv, dict) and lv["candidates_scored"] > 0 and lv["positions"] > 0
    assert levels[0]["positions"] < len(c.positions_m) / 5
    assert fr.stats["exact"] == int((fr.stage == 3).sum()) >= 16
    assert sum(lv["candidates_scored"] for lv in levels) < c.n_candidates / 8
