
import numpy as np
import pytest
from scipy.stats import norm

from semvps.frames import Pose
from semvps.likelihood import PAPER_TABLE_I, Gaussian, LikelihoodParams, likelihood, metric_probabilities
from semvps.render import RayCaster
from semvps.search.candidates import PRESETS, SearchPreset, get_preset, ground_below, make_candidates

from conftest import block_scene


def test_paper_presets_match_section_3_6():
    full, imu = PRESETS["paper-full"], PRESETS["paper-imu"]
    assert (full.radius_m, full.spacing_m, full.yaw_range_deg, full.yaw_step_deg) == (40, 1, 30, 1)
    y, p, r = full.offsets()
    assert (len(y), len(p), len(r)) == (61, 7, 7)
    y, p, r = imu.offsets()
    assert (len(y), len(p), len(r)) == (61, 1, 1)
    with pytest.raises(ValueError, match="unknown search preset 'nope'"):
        get_preset("nope")


def test_candidates_exclude_buildings_walls_and_overhangs():
    scene = block_scene(ground_z=2.0)
    preset = SearchPreset("t", radius_m=15, spacing_m=0.5, yaw_range_deg=0, yaw_step_deg=1)
    with RayCaster(scene) as rc:
        c = make_candidates(rc, Pose((5.0, 5.0, 0.0)), preset)
    xy = c.positions_m[:, :2]
    assert len(xy) > 0
    # nothing inside the building or within 0.5 m of its walls
    inside = (xy[:, 0] > -0.5) & (xy[:, 0] < 10.5) & (xy[:, 1] > -0.5) & (xy[:, 1] < 10.5)
    assert not inside.any()
    # nothing under the overhang (x in [0, 10], y in [-3, 0])
    under = (xy[:, 0] >= 0) & (xy[:, 0] <= 10) & (xy[:, 1] >= -3) & (xy[:, 1] <= 0)
    assert not under.any()
    # everything else on the disc is kept: the excluded zone is the building + overhang grown by the
    # 0.5 m clearance (compare away from the zone's boundary, where the clearance is exactly 0.5 m)
    n = int(15 / 0.5)
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    gx, gy = 5 + 0.5 * i.ravel(), 5 + 0.5 * j.ravel()
    disc = (i.ravel() ** 2 + j.ravel() ** 2) * 0.25 <= 225
    zone = (gx >= -0.5) & (gx <= 10.5) & (gy >= -3.5) & (gy <= 10.5)
    boundary = zone & ((np.abs(gx + 0.5) < 1e-9) | (np.abs(gx - 10.5) < 1e-9) | (np.abs(gy + 3.5) < 1e-9) | (np.abs(gy - 10.5) < 1e-9))
    got = {p for p in map(tuple, np.round(xy, 3))}
    exp = set(zip(np.round(gx[disc & ~zone], 3), np.round(gy[disc & ~zone], 3)))
    bnd = set(zip(np.round(gx[boundary], 3), np.round(gy[boundary], 3)))
    assert got - bnd == exp
    # camera height: ground (z = 2) + 1.5 m
    np.testing.assert_allclose(c.positions_m[:, 2], 3.5, atol=1e-4)


def test_ground_below_finds_lowest_surface():
    scene = block_scene(ground_z=1.0)
    with RayCaster(scene) as rc:
        z, ok = ground_below(rc, np.array([[5.0, 5.0], [5.0, -1.0], [50.0, 50.0], [500.0, 0.0]]))
    np.testing.assert_allclose(z[:3], [1.0, 1.0, 1.0], atol=1e-4)
    assert ok.tolist() == [True, True, True, False]


def test_likelihood_is_product_of_gaussian_cdfs():
    s = np.array([[0.6686, 0.5399, 0.4275], [0.9, 0.8, 0.7], [0.1, 0.05, 0.0]])
    p = metric_probabilities(s)
    np.testing.assert_allclose(p[0], 0.5)
    np.testing.assert_allclose(p[1], [norm.cdf(0.9, 0.6686, 0.1813), norm.cdf(0.8, 0.5399, 0.1567), norm.cdf(0.7, 0.4275, 0.1387)])
    np.testing.assert_allclose(likelihood(s), p.prod(axis=1))
    assert np.argmax(likelihood(s)) == 1
    np.testing.assert_allclose(likelihood(s, metrics=("dice",)), p[:, 0])
    with pytest.raises(ValueError, match="unknown metrics"):
        likelihood(s, metrics=("iou",))


def test_likelihood_params_roundtrip(tmp_path):
    import json

    f = tmp_path / "p.json"
    f.write_text(json.dumps(PAPER_TABLE_I.to_dict()))
    assert LikelihoodParams.load(f) == PAPER_TABLE_I
    f.write_text('{"dice": {"mean": 1}}')
    with pytest.raises(ValueError, match="missing"):
        LikelihoodParams.load(f)
    with pytest.raises(ValueError, match="std > 0"):
        Gaussian(0.5, 0.0)
