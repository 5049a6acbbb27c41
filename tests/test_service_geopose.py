"""GeoPose conventions of the service (no server): quaternion <-> frames.world_from_camera,
grid -> true north, the OpenGL variant, and the likelihood-spread accuracy."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from semvps.frames import world_from_camera_rotation
from semvps.service import geopose as gp


@pytest.mark.parametrize("seed", range(6))
def test_quaternion_matches_world_from_camera(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        yaw, pitch, roll = rng.uniform(-180, 180), rng.uniform(-89, 89), rng.uniform(-180, 180)
        R = world_from_camera_rotation(yaw, pitch, roll)
        q = gp.quaternion_from_matrix(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(gp.matrix_from_quaternion(q), R, atol=1e-12)
        conv = rng.uniform(-3, 3)
        qt, qgl = gp.geopose_quaternions(R, conv)
        Rt = gp.matrix_from_quaternion(qt)
        # true-north ENU: the same camera with its yaw measured from true north
        np.testing.assert_allclose(Rt, world_from_camera_rotation(yaw - conv, pitch, roll), atol=1e-9)
        np.testing.assert_allclose(gp.matrix_from_quaternion(qgl), Rt @ np.diag([1.0, -1.0, -1.0]), atol=1e-12)
        y2, p2, r2 = gp.grid_angles_from_quaternion(qt, conv)
        np.testing.assert_allclose(world_from_camera_rotation(y2, p2, r2), R, atol=1e-9)


def test_identity_and_axes():
    # yaw 0, level: camera x (right) = east, y (down) = -up, z (forward) = north
    R = world_from_camera_rotation(0.0, 0.0, 0.0)
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    q = gp.quaternion_from_matrix(R)  # -90° about east
    np.testing.assert_allclose(q, (-math.sqrt(0.5), 0, 0, math.sqrt(0.5)), atol=1e-12)
    # looking east: forward = +x
    Rq = gp.matrix_from_quaternion(gp.geopose_quaternions(world_from_camera_rotation(90, 0, 0), 0.0)[0])
    np.testing.assert_allclose(Rq[:, 2], [1, 0, 0], atol=1e-12)
    with pytest.raises(ValueError):
        gp.matrix_from_quaternion((0, 0, 0, 0))


def test_convergence_sign_against_geodesic_azimuth():
    """UTM 50N, 300 km west of its central meridian (117°E) at 22°N: true north lies ~1.1° east
    of grid north there. The quaternion's optical axis must point along the true (geodesic)
    azimuth of the grid line the camera looks along."""
    from pyproj import Geod

    from semvps.geo import GeoFrame

    geo = GeoFrame("EPSG:32650", (200000.0, 2470000.0, 0.0))
    p = np.array([0.0, 0.0, 0.0])
    conv = geo.grid_convergence_deg(p)
    assert 0.5 < conv < 1.5  # grid azimuth of true north
    geod = Geod(ellps="WGS84")
    for yaw_grid in (0.0, 37.0, 90.0, -120.0):
        fwd = np.array([math.sin(math.radians(yaw_grid)), math.cos(math.radians(yaw_grid)), 0.0])
        a = geo.latlon_from_local(p)
        b = geo.latlon_from_local(p + 200.0 * fwd)
        az, _, _ = geod.inv(a[1], a[0], b[1], b[0])
        q, _ = gp.geopose_quaternions(world_from_camera_rotation(yaw_grid, 0.0, 0.0), conv)
        f = gp.matrix_from_quaternion(q)[:, 2]
        yaw_true = math.degrees(math.atan2(f[0], f[1]))
        assert ((yaw_true - az + 180) % 360 - 180) == pytest.approx(0.0, abs=0.01)


def _search(lik, yaws, spacing=1.0):
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [1, 1, 0], [-1, -1, 0]], float)[: lik.shape[0]]
    c = SimpleNamespace(positions_m=pos, yaw_deg=np.asarray(yaws, float), spacing_m=spacing)
    flat = int(np.argmax(lik))
    return SimpleNamespace(candidates=c, likelihood=lik, best_position_index=flat // lik.shape[1],
                           best_rotation_index=flat % lik.shape[1])


def test_likelihood_spread():
    yaws = [-4.0, -2.0, 0.0, 2.0, 4.0]
    sharp = np.full((7, 5), 1e-9)
    sharp[0, 2] = 1.0
    a = gp.likelihood_spread(_search(sharp, yaws))
    assert a["horizontal_m"] == 0.5 and a["yaw_deg"] == 1.0 and not a["bounded_by_search"]
    flat = np.ones((7, 5))
    a = gp.likelihood_spread(_search(flat, yaws))
    assert a["horizontal_m"] >= 1.0 and a["yaw_deg"] >= 2.0 and a["bounded_by_search"]
    peak = np.full((7, 5), 0.01)  # the peak holds 75 % of the weight
    peak[3, 1] = 1.0
    a = gp.likelihood_spread(_search(peak, yaws))
    assert a["horizontal_m"] == 0.5 and a["yaw_deg"] == 1.0 and not a["bounded_by_search"]
    assert a["confidence"] == 0.68 and a["method"] == "likelihood-spread"
    zero = np.zeros((7, 5))
    assert gp.likelihood_spread(_search(zero, yaws))["horizontal_m"] >= 0.5
