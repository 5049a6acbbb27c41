"""Projection tests: py360convert fixtures (independent truth) and geometric invariants."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from semvps.camera import Intrinsics
from semvps.frames import dirs_from_azimuth_elevation, world_from_camera_rotation
from semvps.projection import (
    CUBE_FACES,
    cube_coords_from_dirs,
    cube_face_intrinsics,
    cube_face_rotation,
    cube_lut,
    cube_to_equirect,
    dirs_from_cube_coords,
    dirs_from_equirect_coords,
    equirect_angles,
    equirect_coords_from_dirs,
    equirect_dirs,
    equirect_to_cube,
    equirect_to_perspective,
    perspective_lut,
)

from conftest import data_path


def _fixture(name: str) -> np.ndarray:
    """A py360convert fixture from tests/data/reference/projection (fails when missing)."""
    with Image.open(data_path("reference", "projection", name)) as im:
        return np.asarray(im)


def dice_to_faces(dice: np.ndarray) -> np.ndarray:
    """Slice a py360convert "dice" cube image into (6, N, N[, C]) faces in CUBE_FACES order.

    py360convert documents the dice net as a 3 x 4 grid of N-px faces::

              [U]
        [L]   [F]   [R]   [B]
              [D]

    i.e. (column, row) = F (1, 1), R (2, 1), B (3, 1), L (0, 1), U (1, 0), D (1, 2).
    The net is the natural unfolding around the front face: U's bottom edge touches F's
    top edge, D's top edge touches F's bottom edge, and the lateral faces are upright
    and follow each other to the right (azimuth increasing).  Our up face camera
    (yaw 0, pitch +90) has east to the right and north towards its bottom edge, our down
    face camera (yaw 0, pitch -90) east to the right and north towards its top edge: that
    is exactly the net's orientation, so no flip or rotation is needed (checked below by
    the fixture match and by a test that a flipped up face matches worse).
    """
    n = dice.shape[0] // 3
    if dice.shape[1] != 4 * n:
        raise ValueError(f"dice image must be 3N x 4N, got {dice.shape}")
    cells = {"front": (1, 1), "right": (2, 1), "back": (3, 1), "left": (0, 1), "up": (1, 0), "down": (1, 2)}
    return np.stack([dice[r * n:(r + 1) * n, c * n:(c + 1) * n] for c, r in (cells[f] for f in CUBE_FACES)])


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.abs(a.astype(float) - b.astype(float))))


def _smooth(dirs: np.ndarray) -> np.ndarray:
    """A smooth scalar field on the sphere (no azimuth seam, no pole singularity)."""
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    return 100.0 + 40.0 * x - 25.0 * y + 30.0 * z + 20.0 * x * y - 15.0 * y * z + 10.0 * z * z


# --------------------------------------------------------------------------- fixtures


def test_demo_cube_to_equirect_matches_py360convert():
    # py360convert's c2e output grid is edge-to-edge (column j at azimuth
    # -180 + j * 360 / (W - 1)) and its face grid likewise, while ours uses pixel centres;
    # that is at most half a pixel of shift, which is why the bound is a MAD and not
    # exact equality. No constant column shift is needed: the azimuth origin matches
    # (centre column = front face = north), see the shifted comparison below.
    faces = dice_to_faces(_fixture("demo_cube.png"))
    ref = _fixture("demo_equirec.png")
    assert faces.shape == (6, 256, 256, 3)
    pano = cube_to_equirect(faces, 512, 1024, interpolation="bilinear")
    assert pano.shape == ref.shape and pano.dtype == np.uint8
    mad = _mad(pano, ref)
    assert mad < 1.2, mad  # measured 0.89
    # The match is in the right place: a one-column shift either way is worse.
    assert mad < _mad(np.roll(pano, 1, axis=1), ref)
    assert mad < _mad(np.roll(pano, -1, axis=1), ref)
    # And the up/down faces need no flip: flipping the up face makes it clearly worse.
    flipped = faces.copy()
    flipped[CUBE_FACES.index("up")] = flipped[CUBE_FACES.index("up"), ::-1]
    assert _mad(cube_to_equirect(flipped, 512, 1024, interpolation="bilinear"), ref) > mad + 1.0
    # Nearest is close too.
    assert _mad(cube_to_equirect(faces, 512, 1024, interpolation="nearest"), ref) < 1.5


def test_example_e2p_matches_py360convert():
    pano = _fixture("example_input.png")
    ref = _fixture("example_e2p.png")
    R = world_from_camera_rotation(120.0, 23.0, 0.0)  # yaw positive right, pitch positive up
    # Our camera: the 60° FOV spans the pixel *area* (edges of the outer pixels).
    K = Intrinsics.from_fov(60.0, 300, 300, kind="horizontal")
    img = equirect_to_perspective(pano, K, R, interpolation="bilinear")
    assert img.shape == ref.shape and img.dtype == np.uint8
    mad = _mad(img, ref)
    assert mad < 1.5, mad  # measured 0.30
    # py360convert spans the FOV with the outer pixel *centres* (linspace(-tan, tan, n)),
    # i.e. focal (n - 1) / (2 tan(fov / 2)). With that camera the geometry is identical.
    f = (300 - 1) / (2.0 * np.tan(np.radians(30.0)))
    K_p360 = Intrinsics(f, f, 150.0, 150.0, 300, 300)
    img2 = equirect_to_perspective(pano, K_p360, R, interpolation="bilinear")
    assert _mad(img2, ref) < 0.1  # measured 0.0


# --------------------------------------------------------------------------- conventions


def test_equirect_angles_pixel_centres():
    az, el = equirect_angles(4, 8)
    np.testing.assert_allclose(az, [-157.5, -112.5, -67.5, -22.5, 22.5, 67.5, 112.5, 157.5])
    np.testing.assert_allclose(el, [67.5, 22.5, -22.5, -67.5])
    az, el = equirect_angles(3, 5)
    assert az[2] == 0.0 and el[1] == 0.0  # odd sizes: the centre pixel looks north, at the horizon
    d = equirect_dirs(3, 5)
    np.testing.assert_allclose(d[1, 2], [0.0, 1.0, 0.0], atol=1e-12)  # north
    np.testing.assert_allclose(d[1, 3], dirs_from_azimuth_elevation(72.0, 0.0), atol=1e-12)  # right = east-ward
    assert d[0, 2, 2] > 0.8  # top row looks up


def test_equirect_coords_round_trip():
    H, W = 37, 90
    rows, cols = np.meshgrid(np.arange(H, dtype=float), np.arange(W, dtype=float), indexing="ij")
    d = dirs_from_equirect_coords(rows, cols, H, W)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    r2, c2 = equirect_coords_from_dirs(d, H, W)
    np.testing.assert_allclose(r2, rows, atol=1e-9)
    np.testing.assert_allclose(c2, cols, atol=1e-9)
    np.testing.assert_allclose(equirect_dirs(H, W), d, atol=1e-12)
    # Fractional coordinates too, and the azimuth wraps into [-0.5, W - 0.5).
    rng = np.random.default_rng(0)
    fr, fc = rng.uniform(-0.49, H - 0.51, 500), rng.uniform(-0.5, W - 0.5, 500)
    r3, c3 = equirect_coords_from_dirs(dirs_from_equirect_coords(fr, fc, H, W), H, W)
    np.testing.assert_allclose(r3, fr, atol=1e-9)
    np.testing.assert_allclose(np.mod(c3 - fc + W / 2, W) - W / 2, 0.0, atol=1e-9)
    assert c3.min() >= -0.5 and c3.max() < W - 0.5
    _, c4 = equirect_coords_from_dirs(dirs_from_azimuth_elevation(180.0, 0.0), H, W)
    assert c4 == pytest.approx(-0.5)


def test_cube_coords_round_trip():
    n = 16
    f, r, c = np.meshgrid(np.arange(6), np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    d = dirs_from_cube_coords(f, r, c, n)
    f2, r2, c2 = cube_coords_from_dirs(d, n)
    np.testing.assert_array_equal(f2, f)
    np.testing.assert_allclose(r2, r, atol=1e-9)
    np.testing.assert_allclose(c2, c, atol=1e-9)


def test_cube_face_cameras():
    n = 9
    K = cube_face_intrinsics(n)
    assert (K.width, K.height) == (n, n) and K.fx == pytest.approx(n / 2.0)
    forward = {"front": (0, 1, 0), "right": (1, 0, 0), "back": (0, -1, 0), "left": (-1, 0, 0), "up": (0, 0, 1), "down": (0, 0, -1)}
    for face in CUBE_FACES:
        R = cube_face_rotation(face)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], forward[face], atol=1e-12)
    # Up face: east to the right, north towards the bottom; down face: east right, north up.
    np.testing.assert_allclose(cube_face_rotation("up")[:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(cube_face_rotation("up")[:, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(cube_face_rotation("down")[:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(cube_face_rotation("down")[:, 1], [0, -1, 0], atol=1e-12)
    # Each face is an ordinary perspective camera: the cube from equirect_to_cube is the
    # stack of perspective renders.
    pano = np.random.default_rng(1).integers(0, 6, (20, 40), dtype=np.uint8)
    cube = equirect_to_cube(pano, n)
    for k, face in enumerate(CUBE_FACES):
        np.testing.assert_array_equal(cube[k], equirect_to_perspective(pano, K, cube_face_rotation(face)))
    with pytest.raises(ValueError):
        cube_face_rotation("top")


# --------------------------------------------------------------------------- invariants


def test_cube_equirect_round_trip_smooth():
    H, W, n = 96, 192, 64
    pano = _smooth(equirect_dirs(H, W))
    cube = equirect_to_cube(pano, n, interpolation="bilinear")
    back = cube_to_equirect(cube, H, W, interpolation="bilinear")
    assert back.shape == pano.shape and back.dtype == pano.dtype
    err = np.abs(back - pano)
    assert err.mean() < 0.05 and err.max() < 0.5, (err.mean(), err.max())  # measured 0.008, 0.21
    # Equirect -> cube -> equirect with pixel ids and nearest: with cube pixels finer than
    # the panorama's, every pixel up to 60° elevation comes back exactly (nearer the
    # poles panorama pixels shrink in azimuth below the cube's resolution).
    idx = np.arange(H * W).reshape(H, W)
    back_idx = cube_to_equirect(equirect_to_cube(idx, 2 * n), H, W)
    _, el = equirect_angles(H, W)
    np.testing.assert_array_equal(back_idx[np.abs(el) < 60], idx[np.abs(el) < 60])


def test_cube_bilinear_has_no_seams():
    # Faces rendered analytically at their pixel centres; bilinear cube -> equirect must
    # follow the field everywhere, including across face edges (taps off a face are taken
    # from the neighbouring face) and at the poles.
    n, H, W = 32, 128, 256
    f, r, c = np.meshgrid(np.arange(6), np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    faces = _smooth(dirs_from_cube_coords(f, r, c, n))
    pano = cube_to_equirect(faces, H, W, interpolation="bilinear")
    err = np.abs(pano - _smooth(equirect_dirs(H, W)))
    assert err.max() < 0.5, err.max()  # measured 0.34; clamping within the face gives 1.05


def test_perspective_bilinear_wraps_azimuth_and_pole():
    H, W = 90, 180
    pano = _smooth(equirect_dirs(H, W))
    K = Intrinsics.from_fov(70.0, 41, 31, kind="horizontal")
    for yaw, pitch, roll in ((180.0, 0.0, 0.0), (-179.0, 10.0, 30.0), (0.0, 89.0, 0.0), (45.0, -90.0, 10.0)):
        R = world_from_camera_rotation(yaw, pitch, roll)
        img = equirect_to_perspective(pano, K, R, interpolation="bilinear")
        truth = _smooth(K.rays_in_camera() @ R.T)
        err = np.abs(img - truth)
        assert err.max() < 0.1, (yaw, pitch, err.max())  # measured <= 0.016


def test_perspective_centre_pixel_looks_along_yaw_pitch():
    rng = np.random.default_rng(2)
    H, W = 180, 360
    pano = np.arange(H * W, dtype=np.int64).reshape(H, W)  # each pixel holds its own flat index
    K = Intrinsics.from_fov(90.0, 51, 41, kind="horizontal")  # odd: the centre pixel is on the axis
    for _ in range(20):
        yaw, pitch, roll = rng.uniform(-180, 180), rng.uniform(-85, 85), rng.uniform(-180, 180)
        R = world_from_camera_rotation(yaw, pitch, roll)
        lut = perspective_lut(K, R, H, W)
        row_expected = (90.0 - pitch) * H / 180.0 - 0.5
        col_expected = np.mod((yaw + 180.0) * W / 360.0, W) - 0.5
        assert lut.rows[20, 25] == pytest.approx(row_expected, abs=1e-3)
        dc = np.mod(lut.cols[20, 25] - col_expected + W / 2, W) - W / 2
        assert dc == pytest.approx(0.0, abs=1e-3)
        img = equirect_to_perspective(pano, K, R)
        assert img[20, 25] == lut.row_index[20, 25] * W + lut.col_index[20, 25]
        assert abs(lut.row_index[20, 25] - row_expected) <= 0.5 + 1e-6


def test_nearest_keeps_labels():
    rng = np.random.default_rng(3)
    labels = np.array([0, 1, 2, 3, 4, 5], dtype=np.uint8)
    pano = rng.choice(labels[[0, 2, 5]], size=(60, 120))
    K = Intrinsics.from_fov(120.0, 100, 75)
    img = equirect_to_perspective(pano, K, world_from_camera_rotation(33.0, 12.0, -7.0), interpolation="nearest")
    assert img.dtype == np.uint8 and img.shape == (75, 100)
    assert set(np.unique(img)) <= {0, 2, 5}
    cube = rng.choice(labels[[1, 3, 4]], size=(6, 24, 24))
    eq = cube_to_equirect(cube, 48, 96, interpolation="nearest")
    assert eq.dtype == cube.dtype and set(np.unique(eq)) <= {1, 3, 4}
    faces = equirect_to_cube(pano, 16)
    assert faces.shape == (6, 16, 16) and set(np.unique(faces)) <= {0, 2, 5}
    # Multi-channel images pass through with their channels.
    rgb = np.stack([pano, pano * 2, pano * 3], axis=-1)
    out = equirect_to_perspective(rgb, K, world_from_camera_rotation(0.0, 0.0, 0.0), interpolation="bilinear")
    assert out.shape == (75, 100, 3) and out.dtype == np.uint8


def test_lut_cache_returns_same_object():
    K = Intrinsics.from_fov(60.0, 40, 30)
    R = world_from_camera_rotation(10.0, 5.0, 2.0)
    a = perspective_lut(K, R, 50, 100)
    assert perspective_lut(K, R.copy(), 50, 100) is a
    assert perspective_lut(K, R + 1e-13, 50, 100) is a  # rounded key
    assert perspective_lut(Intrinsics.from_fov(60.0, 40, 30), R, 50, 100) is a
    assert perspective_lut(K, world_from_camera_rotation(11.0, 5.0, 2.0), 50, 100) is not a
    assert perspective_lut(K, R, 50, 102) is not a
    assert not a.rows.flags.writeable and not a.flat_index.flags.writeable
    c = cube_lut(8, 16, 32)
    assert cube_lut(8, 16, 32) is c and cube_lut(8, 16, 40) is not c


def test_bad_arguments():
    K = Intrinsics.from_fov(60.0, 8, 8)
    with pytest.raises(ValueError):
        equirect_to_perspective(np.zeros((4, 8)), K, np.eye(3), interpolation="cubic")
    with pytest.raises(ValueError):
        equirect_to_perspective(np.zeros((4,)), K, np.eye(3))
    with pytest.raises(ValueError):
        perspective_lut(K, np.eye(2), 4, 8)
    with pytest.raises(ValueError):
        cube_to_equirect(np.zeros((5, 4, 4)), 8, 16)
    with pytest.raises(ValueError):
        perspective_lut(K, np.eye(3), 4, 8).sample(np.zeros((5, 8)))
