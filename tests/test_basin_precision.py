"""The basin's precision measured on ray-cast renderings (semvps.pipeline.precision) in an analytic
scene: a long straight corridor, where moving along it hardly changes the image and moving across it
changes it a lot.  So the basin's covariance is long along the corridor, and it turns with it."""

import math

import numpy as np
import pytest

from semvps.camera import Intrinsics
from semvps.citymodel.scene import Scene
from semvps.frames import Pose
from semvps.likelihood import PAPER_TABLE_I
from semvps.local_accuracy import local_covariance_m2
from semvps.pipeline.precision import basin_precision
from semvps.render import RayCaster


def corridor(heading_deg: float, half_width_m: float = 3.0, half_length_m: float = 150.0, height_m: float = 12.0) -> Scene:
    """Two walls (stone west, glass east) and a ground (others) along ``heading_deg`` (clockwise from
    north), centred on the origin; open above."""
    h = math.radians(heading_deg)
    along, across = np.array([math.sin(h), math.cos(h)]), np.array([math.cos(h), -math.sin(h)])
    verts, faces, cls = [], [], []

    def quad(pts, k):
        i = len(verts)
        verts.extend(pts)
        faces.extend([(i, i + 1, i + 2), (i, i + 2, i + 3)])
        cls.extend([k, k])

    def at(a, c, z):
        xy = a * along + c * across
        return (float(xy[0]), float(xy[1]), float(z))

    L, W = half_length_m, half_width_m
    quad([at(-L, -W, 0), at(L, -W, 0), at(L, W, 0), at(-L, W, 0)], 5)
    for c, k in ((-W, 1), (W, 2)):
        quad([at(-L, c, 0), at(L, c, 0), at(L, c, height_m), at(-L, c, height_m)], k)
    return Scene(np.array(verts, float), np.array(faces), np.array(cls, np.uint8), name="corridor")


def _major_axis_deg(cov: np.ndarray) -> float:
    """Heading (clockwise from north, mod 180) of the covariance's long axis."""
    w, V = np.linalg.eigh(cov)
    v = V[:, int(np.argmax(w))]
    return math.degrees(math.atan2(v[0], v[1])) % 180.0


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 75.0])
def test_the_basin_is_long_along_the_corridor_and_turns_with_it(heading_deg):
    k = Intrinsics.from_fov(90.0, 160, 120)
    # looking 40° off the corridor's axis, so both walls and their far ends are in view
    pose = Pose((0.0, 0.0, 1.5), heading_deg + 40.0, 0.0, 0.0)
    with RayCaster(corridor(heading_deg)) as rc:
        query = rc.perspective(pose, k).labels  # the model's own view: the basin's peak is at the pose
        bp = basin_precision(rc, query, k, pose, n_classes=6, params=PAPER_TABLE_I)
    assert bp.n_renders == 19
    # the likelihood's own shape (temperature 1, no footprint): long along the corridor
    lap = local_covariance_m2(bp.curvature, temperature=1.0)
    w = np.linalg.eigvalsh(lap)
    assert np.all(w > 0) and w[1] > 4.0 * w[0], lap
    # the stencil's diagonals are along x and y, so a quadratic fitted to this far-from-quadratic
    # peak (flat along, saturating across) tilts its axis by up to ~13° for a turned corridor
    d = abs((_major_axis_deg(lap) - heading_deg + 90.0) % 180.0 - 90.0)
    assert d < 15.0, (heading_deg, _major_axis_deg(lap), lap)
    # the reported covariance adds 1 px of footprint at the median range of the answer's view
    assert 0.0 < bp.footprint_sigma_m == pytest.approx(bp.median_range_m / k.fx)
    np.testing.assert_allclose(bp.covariance_m2, local_covariance_m2(bp.curvature, footprint_sigma_m=bp.footprint_sigma_m))
