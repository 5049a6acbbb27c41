
import numpy as np
import pytest
from scipy import ndimage

from semvps.camera import Intrinsics
from semvps.citymodel.scene import Scene
from semvps.frames import Pose, dirs_from_azimuth_elevation
from semvps.render import RayCaster



def test_camera_in_a_box_sees_known_labels_and_ranges(box):
    with RayCaster(box) as rc:
        c = (1.0, -0.5, 2.0)
        k = Intrinsics.from_fov(90, 64, 48, kind="horizontal")
        for yaw, cls, dist in ((0, 2, 4.0 + 0.5), (90, 4, 5.0 - 1.0), (180, 1, 4.0 - 0.5), (-90, 0, 5.0 + 1.0)):
            r = rc.perspective(Pose(c, yaw), k, with_range=True)
            # the centre 2x2 pixels look (almost) straight at the wall
            assert (r.labels[23:25, 31:33] == cls).all()
            ray = k.rays_in_camera(np.array(32.5), np.array(24.5))
            assert r.range_m[24, 32] == pytest.approx(dist / ray[2], rel=1e-5)
        up = rc.perspective(Pose(c, 0, 90), k, with_range=True)
        assert (up.labels[20:28, 28:36] == 3).all()
        down = rc.perspective(Pose(c, 0, -90), k, with_range=True)
        assert (down.labels[20:28, 28:36] == 5).all()


def test_panorama_range_matches_box_geometry(box):
    c = np.array([1.0, -0.5, 2.0])
    with RayCaster(box) as rc:
        r = rc.panorama(c, 90, 180, with_range=True)
    from semvps.projection import equirect_angles

    az, el = equirect_angles(90, 180)
    d = dirs_from_azimuth_elevation(*np.meshgrid(az, el))
    lo, hi = np.array([-5.0, -4.0, 0.0]), np.array([5.0, 4.0, 6.0])
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (hi - c) / d, np.where(d < 0, (lo - c) / d, np.inf))
    expected = t.min(axis=-1)
    np.testing.assert_allclose(r.range_m, expected, rtol=1e-4)
    assert not np.isinf(r.range_m).any()  # a closed box: no sky


def test_open_scene_sees_sky():
    v = np.array([[-10, -10, 0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], float)
    s = Scene(v, [[0, 1, 2], [0, 2, 3]], [5, 5])
    with RayCaster(s) as rc:
        r = rc.panorama((0, 0, 1.5), 60, 120, with_range=True)
    assert (r.labels[:30] == 0).all() and np.isinf(r.range_m[:30]).all()
    assert (r.labels[45:] == 5).all()


def test_label_texture_sampled_at_uv():
    # one wall quad 2 m wide facing south at y = 5, textured with a 2x2 label texture
    v = np.array([[-1, 5, 0], [1, 5, 0], [1, 5, 2], [-1, 5, 2]], float)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], np.float32)
    tex = np.array([[2, 3], [1, 4]], np.uint8)  # row 0 = top (v = 1): glass | metal; bottom: stone | foliage
    s = Scene(v, [[0, 1, 2], [0, 2, 3]], [5, 5], face_uv=uv, face_texture=[0, 0], label_textures=[tex])
    with RayCaster(s) as rc:
        for target, want in (((-0.5, 1.5), 2), ((0.5, 1.5), 3), ((-0.5, 0.5), 1), ((0.5, 0.5), 4)):
            o = np.array([target[0], 0.0, target[1]])
            h = rc.cast(o, np.array([[0.0, 1.0, 0.0]]))
            assert rc.labels_from_hits(h)[0] == want


def test_cube_path_agrees_with_direct_perspective():
    """The paper's cube -> equirect -> perspective path vs a direct render: >= 99 % of labels away from class edges."""
    from semvps.citymodel import synthetic

    city = synthetic.make_city("street", 1)
    rng = np.random.default_rng(3)
    k = Intrinsics.from_fov(120, 250, 188)
    with RayCaster(city.model) as rc:
        for _ in range(3):
            xy = city.sample_street_position(rng, margin_m=2.0)
            pose = Pose((float(xy[0]), float(xy[1]), 1.5), float(rng.uniform(-180, 180)), float(rng.normal(0, 5)), float(rng.normal(0, 3)))
            direct = rc.perspective(pose, k).labels
            via = rc.perspective_via_cube(pose, k, face_px=512, pano_height_px=1024)
            edge = np.zeros(direct.shape, bool)
            for c in np.unique(direct):
                m = direct == c
                edge |= ndimage.binary_dilation(m, iterations=2) & ~ndimage.binary_erosion(m, iterations=2)
            agree = (direct == via)[~edge].mean()
            assert agree >= 0.99, agree


def test_cast_labels_equals_labels_from_hits_and_with_classes_equals_a_rebuilt_caster():
    """The label-only cast is the full cast's labels; a caster sharing the BVH with remapped
    classes renders what a caster built from the remapped scene renders."""
    from semvps.citymodel import synthetic
    from semvps.classcompat import remap_scene

    scene = synthetic.make_city("street", 0).model
    rng = np.random.default_rng(3)
    centre = np.array([0.0, 0.0, 1.6])
    dirs = rng.normal(size=(150_001, 3))  # not a multiple of the chunk size nor of the threads
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    lut = np.arange(256, dtype=np.uint8)
    lut[[1, 2, 3]] = [3, 3, 1]  # stone and glass -> metal, metal -> stone
    with RayCaster(scene) as rc:
        full = rc.labels_from_hits(rc.cast(centre, dirs))
        assert np.array_equal(rc.cast_labels(centre, dirs), full)
        assert len(np.unique(full)) >= 3  # the rays see several classes: the check means something
        k = Intrinsics.from_fov(90, 96, 72, kind="horizontal")
        mapped = rc.with_classes(remap_scene(scene, lut))
        with RayCaster(remap_scene(scene, lut)) as rebuilt:
            for yaw in (0.0, 90.0, 200.0):
                a = mapped.perspective(Pose(tuple(centre), yaw), k).labels
                assert np.array_equal(a, rebuilt.perspective(Pose(tuple(centre), yaw), k).labels)
                assert np.array_equal(a, lut[rc.perspective(Pose(tuple(centre), yaw), k).labels])
        mapped.close()
        assert np.array_equal(rc.cast_labels(centre, dirs[:10]), full[:10])  # closing the copy leaves the original working
        other = synthetic.make_city("street", 1).model
        with pytest.raises(ValueError, match="does not have the geometry"):
            rc.with_classes(other)


def test_apply_lut_equals_numpy_indexing():
    from semvps.search.panoramas import apply_lut

    rng = np.random.default_rng(0)
    lut = rng.integers(0, 256, 256).astype(np.uint8)
    for shape in ((7, 33, 65), (2, 3), (5,)):
        a = rng.integers(0, 256, shape).astype(np.uint8)
        assert np.array_equal(apply_lut(lut, a), lut[a])
    b = rng.integers(0, 6, (4, 10, 20)).astype(np.uint8)[:, ::2]  # not contiguous
    assert np.array_equal(apply_lut(lut, b), lut[b])
