"""End to end on a sloping city (issue 21): a query rendered from the reality of
``street-slope`` (seed 0, 160 m across) is localized from the model's bare-mesh export (one OBJ, no
groups, materials nor ground; loaded as a user would, split into buildings with a TIN
through their bases): across the street within 0.5 m, within 2 m and at least twice nearer than
the prior (3.9 m off), with the camera height within 0.3 m of the truth.  Along this street the
bare walls (no street furniture) leave the likelihood nearly flat: refined basins 1 and 3 m
along it score 0.8386 and 0.8385, so the along-street error follows the pick, not the photo.
``bench/slope_bare_mesh.py`` measures the same on more queries, against the model with objects."""

from __future__ import annotations

import numpy as np

import semvps
from semvps.api import load_scene, scene_in_class_set
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.citymodel.export import save_bare_obj
from semvps.frames import Pose
from semvps.query import Query
from semvps.render import RayCaster
from semvps.search.candidates import ground_below


def test_bare_mesh_of_a_sloping_city_localizes_within_1_m_and_finds_the_height(tmp_path):
    city = synthetic.make_city("street-slope", 0, size_m=160.0)
    assert np.hypot(*city.grade) >= 0.05
    bare = load_scene(save_bare_obj(city.model, tmp_path / "bare.obj"), city.model.crs, class_set="coarse")
    reality = scene_in_class_set(city.reality, "coarse", building_faces=synthetic.is_building_id(city.reality.face_object))
    cam = Intrinsics(160.0, 160.0, 160.0, 120.0, 320, 240)  # 90° wide
    rng = np.random.default_rng(0)  # drawn as bench/slope_bare_mesh.py draws its queries
    xy = np.asarray(city.sample_street_position(rng, margin_m=2.0), float)
    with RayCaster(city.model) as rm:
        zg, _ = ground_below(rm, xy[None])
    truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), float(rng.uniform(-180, 180)),
                 float(rng.normal(0, 1.0)), float(rng.normal(0, 0.5)))
    with RayCaster(reality) as rr:
        q = Query(rr.perspective(truth, cam).labels, cam)
    err = rng.normal(0, 3.0 / np.sqrt(np.pi / 2), 2)
    yaw = truth.yaw_deg + rng.normal(0, 5.0)
    e, n, _ = city.model.to_model(np.array([xy[0] + err[0], xy[1] + err[1], 0.0]))
    prior = semvps.Prior(position_model=(e, n), yaw_deg=float(yaw), pitch_deg=truth.pitch_deg, roll_deg=truth.roll_deg,
                         accuracy_m=5.0, yaw_accuracy_deg=10.0)
    assert np.hypot(*err) > 1.0  # the prior alone is not within 1 m
    with semvps.Localizer(bare) as loc:
        res = loc.localize(q, prior, "auto")
    p = bare.to_model(np.asarray(res.pose.position_m))
    t = city.model.to_model(np.asarray(truth.position_m))
    street = np.array([0.0, 1.0])  # this street runs north: walls 8.6 m and 19.1 m away east-west, none within 26 m north-south
    e_m = p[:2] - t[:2]
    assert abs(float(np.cross(street, e_m))) <= 0.5, (p, t)  # across the street: what the walls fix
    assert np.hypot(*e_m) <= min(2.0, 0.5 * np.hypot(*err)), (p, t)
    assert abs(p[2] - t[2]) <= 0.3, (p[2], t[2])
    assert not any("altitude" in w for w in res.warnings)
