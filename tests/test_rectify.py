"""Rectification / de-rectification (paper §3.7)."""

import math

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from semvps.camera import Intrinsics
from semvps.classes import VOID
from semvps.frames import world_from_camera_rotation
from semvps.query import QueryError
from semvps.rectify import (
    derectify,
    level_from_camera,
    rectification_homography,
    rectified_intrinsics,
    rectify,
    rectify_example,
    rectify_with_mask,
)

K = Intrinsics.from_fov(100.0, 160, 120)


def apply_h(H, u, v):
    p = H @ np.array([u, v, 1.0])
    return p[0] / p[2], p[1] / p[2]


def blocks(h=120, w=160, size=10, seed=0):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 6, (h // size + 1, w // size + 1), dtype=np.uint8)
    return np.kron(small, np.ones((size, size), np.uint8))[:h, :w]


def test_level_camera_is_identity():
    np.testing.assert_allclose(rectification_homography(K, 0, 0), np.eye(3), atol=1e-12)
    lab = blocks()
    out, H = rectify(lab, K, 0.0, 0.0)
    np.testing.assert_array_equal(out, lab)


@pytest.mark.parametrize("yaw,pitch,roll", [(37.0, 20.0, 10.0), (-120.0, -15.0, -25.0), (0.0, 45.0, 0.0)])
def test_horizon_straight_ahead_lands_on_row_cy(yaw, pitch, roll):
    R = world_from_camera_rotation(yaw, pitch, roll)
    H = rectification_homography(K, pitch, roll)
    for daz in (0.0, 10.0, -20.0):
        a = math.radians(yaw + daz)
        d_world = np.array([math.sin(a), math.cos(a), 0.0])  # horizontal direction
        u, v, front = K.project(R.T @ d_world)
        assert front
        ur, vr = apply_h(H, float(u), float(v))
        assert vr == pytest.approx(K.cy, abs=1e-9)
        if daz == 0.0:  # straight ahead -> the principal point
            assert ur == pytest.approx(K.cx, abs=1e-9)


def test_horizon_point_moves_there_in_the_image():
    pitch, roll = 20.0, 8.0
    R = world_from_camera_rotation(0.0, pitch, roll)
    u, v, _ = K.project(R.T @ np.array([0.0, 1.0, 0.0]))
    lab = np.zeros((K.height, K.width), np.uint8)
    lab[int(v) - 1 : int(v) + 2, int(u) - 1 : int(u) + 2] = 3
    out, _ = rectify(lab, K, pitch, roll)
    rows, cols = np.nonzero(out == 3)
    assert abs(rows.mean() + 0.5 - K.cy) < 1.0 and abs(cols.mean() + 0.5 - K.cx) < 1.0


def test_pitch_and_roll_signs():
    # pitched up 30°: the tilted image's centre (optical axis) is 30° above the horizon
    _, vr = apply_h(rectification_homography(K, 30.0, 0.0), K.cx, K.cy)
    assert vr == pytest.approx(K.cy - K.fy * math.tan(math.radians(30.0)))
    # rolled +90° (right edge down): a point right of centre in the photo is below centre when level
    ur, vr = apply_h(rectification_homography(K, 0.0, 90.0), K.cx + 30.0, K.cy)
    assert (ur, vr) == pytest.approx((K.cx, K.cy + 30.0), abs=1e-9)


def test_rotation_does_not_depend_on_yaw():
    p, r = 12.0, -7.0
    for yaw in (0.0, 50.0, -170.0):
        R = world_from_camera_rotation(yaw, 0, 0).T @ world_from_camera_rotation(yaw, p, r)
        np.testing.assert_allclose(R, level_from_camera(p, r), atol=1e-12)


@pytest.mark.parametrize("pitch,roll", [(15.0, -10.0), (-25.0, 5.0), (5.0, 30.0)])
def test_derectify_after_rectify_is_identity_on_labels(pitch, roll):
    lab = blocks()
    kr = rectified_intrinsics(K, pitch, roll)
    rect, _ = rectify(lab, K, pitch, roll, out_intrinsics=kr)
    back = derectify(rect, K, pitch, roll, rect_intrinsics=kr)
    edge = ndimage.morphological_gradient(lab, size=3) > 0
    interior = ~ndimage.binary_dilation(edge, iterations=1)
    valid = back != VOID
    assert valid.mean() > 0.99
    np.testing.assert_array_equal(back[interior & valid], lab[interior & valid])


def test_rectify_after_derectify_is_identity_away_from_borders():
    pitch, roll = 10.0, 6.0
    lab = blocks(seed=4)  # now a level-camera (rectified) label image
    tilted = derectify(lab, K, pitch, roll)
    again, _ = rectify(tilted, K, pitch, roll)
    edge = ndimage.morphological_gradient(lab, size=3) > 0
    interior = ~ndimage.binary_dilation(edge, iterations=1)
    valid = again != VOID
    assert valid.mean() > 0.6
    np.testing.assert_array_equal(again[interior & valid], lab[interior & valid])


def test_no_source_is_void_and_no_fold_back():
    # looking 80° up: most level-camera pixels have no source; none may come from behind
    lab = np.full((K.height, K.width), 2, np.uint8)
    out, _ = rectify(lab, K, 80.0, 0.0)
    assert (out == VOID).any() and set(np.unique(out).tolist()) <= {2, VOID}
    # the level camera's lower half looks below the horizon, which an 80°-up camera
    # (vertical half-FOV < 40°) never sees
    assert (out[K.height // 2 + 2 :] == VOID).all()


def test_photo_linear_and_mask():
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (K.height, K.width, 3), dtype=np.uint8)
    out, valid = rectify_with_mask(photo, K, 10.0, 5.0)
    assert out.shape == photo.shape and out.dtype == np.uint8
    assert (out[~valid] == 0).all() and valid.mean() > 0.7


def test_bad_angles_and_sizes():
    lab = blocks()
    for p, r in ((float("nan"), 0.0), (0.0, float("inf")), (95.0, 0.0), (0.0, 200.0)):
        with pytest.raises(QueryError):
            rectify(lab, K, p, r)
    with pytest.raises(QueryError, match="camera is 160x120"):
        rectify(lab[:, :100], K, 5.0, 0.0)
    with pytest.raises(QueryError, match="interpolation"):
        rectify(lab, K, 5.0, 0.0, interpolation="cubic")


def test_rectify_example_png(tmp_path):
    p = rectify_example(tmp_path / "fig4.png", width=200, height=150)
    im = Image.open(p)
    assert im.mode == "RGB" and im.size[0] > 400 and im.size[1] >= 150
