"""Sloping synthetic cities (``synthetic:street-slope:SEED``), their bare-mesh export, and
the heights the candidates stand at."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from semvps.citymodel import synthetic
from semvps.citymodel.export import save_bare_obj
from semvps.citymodel.load import load_model
from semvps.frames import Pose
from semvps.render import RayCaster
from semvps.search.candidates import SearchPreset, camera_altitude_m, ground_height_m, height_warning, make_candidates

sys.path.insert(0, str(Path(__file__).parent))
from test_mesh_split import street_ground_difference  # noqa: E402


@pytest.fixture(scope="module")
def cities():
    return synthetic.make_city("street", 1, size_m=160.0), synthetic.make_city("street-slope", 1, size_m=160.0)


def test_slope_raises_the_flat_city_by_its_grade(cities):
    flat, slope = cities
    g = np.hypot(*slope.grade)
    assert flat.grade == (0.0, 0.0) and synthetic.SLOPE_GRADE_RANGE[0] <= g <= synthetic.SLOPE_GRADE_RANGE[1]
    for a, b in ((flat.model, slope.model), (flat.reality, slope.reality)):
        assert np.array_equal(a.faces, b.faces) and np.array_equal(a.face_class, b.face_class)
        assert np.array_equal(a.vertices_m[:, :2], b.vertices_m[:, :2])
        dz = b.vertices_m[:, 2] - a.vertices_m[:, 2]
        assert np.allclose(dz, slope.ground_height_m(a.vertices_m[:, :2]), atol=1e-9)
    assert flat.model.name == "synthetic-street-1-model" and slope.model.name == "synthetic-street-slope-1-model"
    gv = slope.model.vertices_m[slope.model.faces[slope.model.face_object == synthetic.GROUND_ID]].reshape(-1, 3)
    assert np.ptp(gv[:, 2]) > 0.05 * 700  # the ground plane (160 m + 2 x 300 m margin) is tilted
    with pytest.raises(ValueError, match="slope must be a grade"):
        synthetic.make_city("street", 0, size_m=120.0, slope=2.0)


@pytest.mark.parametrize("unshared", [False, True])
def test_sloping_city_bare_mesh_has_the_ground_of_the_model(cities, tmp_path, unshared):
    _, slope = cities
    obj = save_bare_obj(slope.model, tmp_path / "bare.obj", unshared=unshared)
    text = obj.read_text()
    assert "\ng " not in text and "usemtl" not in text and "mtllib" not in text
    m = load_model(obj, crs=slope.model.crs)
    g = m.report.ground
    assert g["method"] == "tin" and g["buildings"] >= g["bases"] >= 3
    d = street_ground_difference(slope.model, m.scene)
    assert np.median(d) <= 0.5 and np.percentile(d, 95) <= 1.5, (np.median(d), np.percentile(d, 95))


def test_candidates_stand_on_the_ground_or_at_the_prior_altitude(cities):
    _, slope = cities
    p = slope.sample_street_position(np.random.default_rng(0), margin_m=3.0)
    with RayCaster(slope.model) as rc:
        zg = ground_height_m(rc, p)
        assert zg == pytest.approx(float(slope.ground_height_m(p)[0]), abs=1e-3)
        assert ground_height_m(rc, [5000.0, 5000.0]) is None  # off the model
        pre = SearchPreset("t", 3.0, 1.0, 0.0, 1.0)
        c = make_candidates(rc, Pose((p[0], p[1], 0.0)), pre, camera_height_m=1.7)
        truth = slope.ground_height_m(c.positions_m[:, :2])
        assert len(c.positions_m) > 10
        assert np.allclose(c.positions_m[:, 2], truth + 1.7, atol=1e-3) and np.allclose(c.ground_m, truth, atol=1e-3)
        c2 = make_candidates(rc, Pose((p[0], p[1], 0.0)), pre)  # the preset's 1.5 m
        assert np.allclose(c2.positions_m[:, 2] - c2.ground_m, 1.5, atol=1e-9)
        c3 = make_candidates(rc, Pose((p[0], p[1], 0.0)), pre, altitude_m=zg + 2.2)
        assert np.allclose(c3.positions_m[:, 2], zg + 2.2)
        with pytest.raises(ValueError, match="camera_height_m"):
            make_candidates(rc, Pose((p[0], p[1], 0.0)), pre, camera_height_m=-1.0)


def test_camera_altitude_and_the_height_warning():
    assert camera_altitude_m(10.0, 1.5) == (11.5, "ground")
    assert camera_altitude_m(10.0, 1.5, prior_altitude_m=14.0) == (11.5, "ground")  # no stated accuracy: not trusted
    assert camera_altitude_m(10.0, 1.5, prior_altitude_m=14.0, altitude_accuracy_m=2.0) == (14.0, "prior")
    assert camera_altitude_m(None, 1.5) == (None, "ground")
    assert height_warning(12.0, 10.0, 1.5, 0.5) is None  # 0.5 m off, within 0.5 + 1 m
    w = height_warning(16.7, 10.0, 1.5, 1.0)  # 5.2 m off
    assert w is not None and "16.70 m" in w and "11.50 m" in w and "5.2 m above" in w
    assert "below" in height_warning(6.0, 10.0, 1.5, 1.0)
    assert height_warning(16.7, 10.0, 1.5, None) is None and height_warning(None, 10.0, 1.5, 1.0) is None
