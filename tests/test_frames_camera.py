import math

import numpy as np
import pytest

from semvps.camera import Intrinsics, parse_camera
from semvps.frames import (Pose, azimuth_elevation_from_dirs, dirs_from_azimuth_elevation, world_from_camera_rotation,
                           yaw_pitch_roll_from_rotation)

rng = np.random.default_rng(0)


@pytest.mark.parametrize("ypr", [tuple(v) for v in rng.uniform([-180, -89, -180], [180, 89, 180], (20, 3))])
def test_rotation_invariants_and_roundtrip(ypr):
    R = world_from_camera_rotation(*ypr)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    y, p, r = yaw_pitch_roll_from_rotation(R)
    np.testing.assert_allclose(world_from_camera_rotation(y, p, r), R, atol=1e-9)


def test_convention_directions():
    # yaw 0 looks north, yaw 90 east; pitch up raises the optical axis; image down is world down when level
    np.testing.assert_allclose(world_from_camera_rotation(0, 0, 0)[:, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(world_from_camera_rotation(90, 0, 0)[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(world_from_camera_rotation(0, 30, 0)[:, 2], [0, math.cos(math.radians(30)), 0.5], atol=1e-12)
    np.testing.assert_allclose(world_from_camera_rotation(0, 0, 0)[:, 1], [0, 0, -1], atol=1e-12)
    # roll +90 (clockwise as the photographer sees it): the image's right edge points down
    np.testing.assert_allclose(world_from_camera_rotation(0, 0, 90)[:, 0], [0, 0, -1], atol=1e-12)


def test_azimuth_elevation_roundtrip():
    az = rng.uniform(-180, 180, 100)
    el = rng.uniform(-89, 89, 100)
    a2, e2 = azimuth_elevation_from_dirs(dirs_from_azimuth_elevation(az, el))
    np.testing.assert_allclose(a2, az, atol=1e-9)
    np.testing.assert_allclose(e2, el, atol=1e-9)


def test_intrinsics_from_paper_default():
    k = Intrinsics.from_fov(120, 1000, 750)
    assert (k.width, k.height, k.cx, k.cy) == (1000, 750, 500.0, 375.0)
    assert k.fx == pytest.approx(625 / math.tan(math.radians(60)))
    assert k.diagonal_fov_deg == pytest.approx(120.0)
    # the corner pixel's outer corner is 60° off axis
    ray = k.rays_in_camera(np.array(0.0), np.array(0.0))
    assert math.degrees(math.acos(ray[2])) == pytest.approx(60.0)


def test_project_unproject_identity():
    k = parse_camera("fx=800,fy=790,cx=510.5,cy=370.25,width=1024,height=768")
    u, v = k.pixel_grid()
    rays = k.rays_in_camera(u, v)
    depth = rng.uniform(0.5, 100, u.shape)
    pts = rays * (depth / rays[..., 2])[..., None]
    u2, v2, front = k.project(pts)
    assert front.all()
    np.testing.assert_allclose(u2, u, atol=1e-9)
    np.testing.assert_allclose(v2, v, atol=1e-9)


def test_pixel_centre_convention():
    k = Intrinsics.from_fov(90, 4, 4, kind="horizontal")
    u, v = k.pixel_grid()
    assert u[0, 0] == 0.5 and v[0, 0] == 0.5
    # the two centre pixels are symmetric about the optical axis
    r = k.rays_in_camera(u, v)
    np.testing.assert_allclose(r[1, 1, :2], -r[2, 2, :2], atol=1e-12)


def test_scaled_camera_keeps_fov():
    k = Intrinsics.from_fov(120, 1000, 750).scaled(0.25)
    assert (k.width, k.height) == (250, 188)
    assert k.diagonal_fov_deg == pytest.approx(120.0, abs=0.1)


@pytest.mark.parametrize("spec", ["fov_deg=abc", "fx=1,foo=2", "width", "fov_deg=190", "fx=-5"])
def test_bad_camera_spec(spec):
    with pytest.raises(ValueError) as e:
        parse_camera(spec)
    assert str(e.value)


def test_pose_rejects_nan():
    with pytest.raises(ValueError, match="finite"):
        Pose((0.0, 0.0, 0.0), float("nan"))
