"""``priorPoses`` as a motion prior (semvps.service.motion): the constant-velocity prediction
checked analytically, then live: a walker whose GNSS reading is 25 m off but whose earlier
answers are right is found where it is; stale or inconsistent poses fall back to the GNSS
reading with a warning; malformed ones are a 422 naming the field."""

from __future__ import annotations

import copy
import math
import time
from functools import lru_cache

import numpy as np
import pytest

from semvps.search.region import RADIUS_99_PER_68
from semvps.service import motion as mo
from semvps.service.motion import PastPose, choose_prior, predict, timestamp_s

# -- the model, analytically ------------------------------------------------------------------


def test_two_poses_extrapolate_their_velocity():
    # 1.4 m/s along +x, poses at t = 8 and 9 s, the request at 10 s
    p = predict([PastPose(9.0, (11.4, 5.0), 1.0), PastPose(8.0, (10.0, 5.0), 1.0)], 10.0)
    assert p.xy_m == pytest.approx((12.8, 5.0), abs=1e-12)
    assert p.velocity_mps == pytest.approx((1.4, 0.0), abs=1e-12)
    assert p.n_poses == 2 and p.age_s == pytest.approx(1.0) and not p.speed_clamped
    # LS line at t: var ∝ 1/n + (t - t̄)²/S = 1/2 + 1.5²/0.5 = 5; plus ½ a dt² = 0.5 m in quadrature
    assert p.accuracy_m == pytest.approx(math.hypot(math.sqrt(5.0), 0.5), rel=1e-12)


def test_least_squares_over_many_poses_and_the_window():
    v = np.array([0.6, -1.1])
    ts = [0.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    # the pose at t = 0 lies more than 5 s before the latest (7 s): outside the window, and far off the line
    poses = [PastPose(t, tuple(np.array([3.0, 4.0]) + v * t + (np.array([40.0, 0.0]) if t == 0 else 0)), 2.0) for t in ts]
    p = predict(poses, 7.5)
    assert p.n_poses == 5
    assert p.xy_m == pytest.approx(tuple(np.array([3.0, 4.0]) + v * 7.5), abs=1e-9)
    t = np.array(ts[1:])
    expect = 2.0 * math.sqrt(1 / 5 + (7.5 - t.mean()) ** 2 / ((t - t.mean()) ** 2).sum())
    assert p.accuracy_m == pytest.approx(math.hypot(expect, 0.5 * 0.25), rel=1e-12)


def test_one_pose_stays_put_with_an_unknown_walk():
    p = predict([PastPose(0.0, (1.0, 2.0), 3.0)], 2.0)
    assert p.xy_m == (1.0, 2.0) and p.velocity_mps == (0.0, 0.0)
    assert p.accuracy_m == pytest.approx(math.hypot(3.0, mo.WALK_SPEED_MPS * 2.0))
    # no stated accuracy: the default
    assert predict([PastPose(0.0, (0.0, 0.0), None)], 0.0).accuracy_m == pytest.approx(mo.DEFAULT_POSE_ACCURACY_M)


def test_pedestrian_speed_is_clamped_keeping_the_direction():
    p = predict([PastPose(0.0, (0.0, 0.0), 1.0), PastPose(1.0, (6.0, 8.0), 1.0)], 2.0)  # 10 m/s
    assert p.speed_clamped
    assert math.hypot(*p.velocity_mps) == pytest.approx(mo.MAX_SPEED_MPS)
    assert p.velocity_mps[1] / p.velocity_mps[0] == pytest.approx(8 / 6)
    # the line runs through the poses' mean (3, 4) at t̄ = 0.5 s with the clamped velocity
    assert p.xy_m == pytest.approx((3.0 + 1.5 * 1.8, 4.0 + 1.5 * 2.4))


def _walk(age_s=1.0, acc=1.0):
    # two poses 1.4 m/s along +y, the latest ``age_s`` before the request at t = 100
    t1 = 100.0 - age_s
    return [PastPose(t1 - 1.0, (0.0, -1.4), acc), PastPose(t1, (0.0, 0.0), acc)]


def test_choice_uses_the_prediction_and_never_widens():
    pred = predict(_walk(), 100.0)
    c = choose_prior(_walk(), 100.0, (0.0, 20.0), 15.0, 30.2)
    assert c.source == "priorPoses" and c.xy_m == pytest.approx((0.0, 1.4))
    assert c.accuracy_m == pytest.approx(pred.accuracy_m) and c.gnss_distance_m == pytest.approx(18.6)
    # poses claiming less than the GNSS: the GNSS accuracy bounds the answer's (never wider)
    loose = choose_prior(_walk(acc=30.0), 100.0, (0.0, 1.0), 4.0, 10.0)
    assert loose.source == "priorPoses" and loose.accuracy_m == 4.0
    # unstated GNSS accuracy: at most the accuracy whose auto radius is the GNSS search radius
    un = choose_prior(_walk(acc=30.0), 100.0, (0.0, 1.0), None, 40.0)
    assert un.accuracy_m == pytest.approx(40.0 / RADIUS_99_PER_68)


def test_choice_falls_back_when_stale_future_inconsistent_or_outside():
    stale = choose_prior(_walk(age_s=10.5), 100.0, (0.0, 5.0), 15.0, 30.0)
    assert stale.source == "gnss" and "stale" in stale.reason and stale.xy_m == (0.0, 5.0) and stale.accuracy_m == 15.0
    assert choose_prior(_walk(age_s=9.5), 100.0, (0.0, 5.0), 15.0, 30.0).source == "priorPoses"
    fut = choose_prior(_walk(age_s=-2.0), 100.0, (0.0, 5.0), 15.0, 30.0)
    assert fut.source == "gnss" and "future" in fut.reason
    # consistency: the 99 % radius of the difference, 2.01 sqrt(A_pred² + A_gnss²)
    a = predict(_walk(), 100.0).accuracy_m
    limit = RADIUS_99_PER_68 * math.hypot(a, 3.0)
    inside = choose_prior(_walk(), 100.0, (0.0, 1.4 + 0.99 * limit), 3.0, 10.0)
    outside = choose_prior(_walk(), 100.0, (0.0, 1.4 + 1.01 * limit), 3.0, 10.0)
    assert inside.source == "priorPoses"
    assert outside.source == "gnss" and "inconsistent" in outside.reason
    # no stated GNSS accuracy: consistent while within the radius the GNSS prior searches
    assert choose_prior(_walk(), 100.0, (0.0, 1.4 + 39.0), None, 40.0).source == "priorPoses"
    assert choose_prior(_walk(), 100.0, (0.0, 1.4 + 41.0), None, 40.0).source == "gnss"
    out = choose_prior(_walk(), 100.0, (0.0, 0.5), 5.0, 10.0, bounds_xy=(-5.0, -5.0, 5.0, 1.0))
    assert out.source == "gnss" and "outside" in out.reason
    assert choose_prior([], 100.0, (1.0, 2.0), None, 40.0).source == "gnss"


def test_timestamps():
    assert timestamp_s(1_700_000_000_500, "t") == pytest.approx(1_700_000_000.5)
    assert timestamp_s("1700000000500", "t") == pytest.approx(1_700_000_000.5)
    assert timestamp_s("2023-11-14T22:13:20.5Z", "t") == pytest.approx(1_700_000_000.5)
    for bad in ("yesterday", -5, float("nan"), True):
        with pytest.raises(mo.MotionError, match=r"priorPoses\[2\]\.timestamp"):
            timestamp_s(bad, "priorPoses[2].timestamp")


# -- live: the service ------------------------------------------------------------------------


@lru_cache(maxsize=1)
def _case():
    """A walker 14 m into the first street, heading along it (+20°); its GNSS reading 25 m
    ahead; its two earlier answers 1 and 2 s ago at 1.4 m/s, each a few dm off."""
    from semvps.api import scene_geo
    from semvps.camera import Intrinsics
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below
    from semvps.service import geopose as gp
    from test_service_common import city

    c = city()
    st = c.street_axes[0]
    d = np.asarray(st.direction, float)
    n = np.array([d[1], -d[0]])
    geo = scene_geo(c.model)
    k = Intrinsics.from_fov(120.0, 200, 150)
    xy = np.asarray(st.start_xy, float) + 14.0 * d
    with RayCaster(c.model) as rc:
        zg, _ = ground_below(rc, xy[None])
        yaw_grid = float(np.degrees(np.arctan2(d[0], d[1]))) + 20.0
        truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), yaw_grid, 0.0, 0.0)
        labels = rc.perspective(truth, k).labels
    conv = geo.grid_convergence_deg(np.array([xy[0], xy[1], 0.0]))
    q, _ = gp.geopose_quaternions(truth.world_from_camera, conv)
    past = [xy - 1.4 * d + 0.3 * n, xy - 2.8 * d - 0.2 * n]  # 1 s and 2 s ago
    poses = []
    for i, p in enumerate(past):
        lat, lon, _ = geo.latlon_from_local(np.array([p[0], p[1], 0.0]))
        poses.append({"id": f"answer-{i}", "type": "geopose", "accuracy": {"position": 1.0, "orientation": 5.0},
                      "geopose": {"position": {"lat": lat, "lon": lon, "h": 0.0}, "quaternion": dict(zip("xyzw", q))}})
    gnss = geo.latlon_from_local(np.array([xy[0] + 25.0 * d[0], xy[1] + 25.0 * d[1], 0.0]))[:2]
    return labels, k, truth, gnss, yaw_grid - conv, poses, past


def _request(preset="small", ages_s=(1.0, 2.0), gnss_accuracy_m=15.0, poses=True):
    from test_service_common import geopose_request

    labels, k, _, gnss, heading, prior_poses, _ = _case()
    now_ms = int(time.time() * 1000)
    b = geopose_request(labels, k, gnss, heading, preset=preset, timestamp=now_ms)
    b["sensorReadings"]["geolocationReadings"][0]["accuracy"] = gnss_accuracy_m
    if poses:
        b["priorPoses"] = [dict(copy.deepcopy(p), timestamp=now_ms - int(1000 * a)) for p, a in zip(prior_poses, ages_s)][::-1]
    return b


def _error_m(body) -> float:
    truth = _case()[2]
    return float(np.hypot(*(np.array(body["semvps"]["pose"]["position_local"][:2]) - truth.position_m[:2])))


@pytest.fixture(scope="module")
def client():
    from test_service_common import shared_server

    with shared_server().client() as c:
        yield c


def test_prior_poses_beat_a_gnss_reading_25_m_off(client):
    without = client.post("/v1/localize", json=_request(poses=False))
    with_ = client.post("/v1/localize", json=_request())
    assert without.status_code == 200 and with_.status_code == 200, (without.text, with_.text)
    w, p = without.json(), with_.json()
    assert w["semvps"]["prior"]["position_source"] == "gnss" and w["semvps"]["prior"]["motion"] is None
    assert p["semvps"]["prior"]["position_source"] == "priorPoses", p["semvps"]["warnings"]
    assert any("constant-velocity prediction" in s for s in p["semvps"]["warnings"])
    # the search centre is the constant-velocity extrapolation 2 p(-1 s) - p(-2 s) of the poses
    past = _case()[6]
    assert np.array(p["semvps"]["prior"]["position_local"][:2]) == pytest.approx(2 * past[0] - past[1], abs=0.02)
    m = p["semvps"]["prior"]["motion"]["prediction"]
    assert m["n_poses"] == 2 and math.hypot(*m["velocity_mps"]) == pytest.approx(math.hypot(1.4, 0.5 / 1.0), abs=0.01)
    assert p["semvps"]["prior"]["accuracy_m"] == pytest.approx(m["accuracy_m"]) and p["semvps"]["prior"]["accuracy_m"] < 15.0
    assert _error_m(p) < 1.5, p["semvps"]["pose"]
    assert _error_m(w) > 10.0, w["semvps"]["pose"]  # the 6 m search around the GNSS reading cannot reach the walker


def test_stale_or_inconsistent_prior_poses_are_ignored(client):
    gnss_local = None
    for body, why in ((_request("tiny", ages_s=(12.0, 13.0)), "stale"), (_request("tiny", gnss_accuracy_m=3.0), "inconsistent")):
        r = client.post("/v1/localize", json=body)
        assert r.status_code == 200, r.text
        b = r.json()
        assert b["semvps"]["prior"]["position_source"] == "gnss"
        assert any(why in s and "the GNSS prior centres the search" in s for s in b["semvps"]["warnings"]), b["semvps"]["warnings"]
        assert b["semvps"]["prior"]["motion"]["source"] == "gnss"
        if gnss_local is None:
            gnss_local = b["semvps"]["prior"]["position_local"]
        assert b["semvps"]["prior"]["position_local"] == pytest.approx(gnss_local)
    ref = client.post("/v1/localize", json=_request("tiny", poses=False)).json()
    assert ref["semvps"]["prior"]["position_local"] == pytest.approx(gnss_local)


def test_untimed_prior_poses_are_no_motion_prior(client):
    body = _request("tiny")
    for p in body["priorPoses"]:
        del p["timestamp"]
    b = client.post("/v1/localize", json=body).json()
    assert b["semvps"]["prior"]["position_source"] == "gnss"
    assert any("carry no timestamp" in s for s in b["semvps"]["warnings"]), b["semvps"]["warnings"]


@pytest.mark.parametrize("edit, field", [
    (lambda b: b["priorPoses"][0].update(timestamp="yesterday"), "priorPoses[0].timestamp"),
    (lambda b: b["priorPoses"][1]["geopose"]["position"].update(lat=200.0), "priorPoses.1.geopose.position.lat"),
    (lambda b: b["priorPoses"][0]["geopose"].pop("quaternion"), "priorPoses.0.geopose.quaternion"),
    (lambda b: b.update(priorPoses=b["priorPoses"] * 9), "priorPoses"),
    (lambda b: b.update(timestamp="soon"), "timestamp = 'soon'"),
])
def test_malformed_prior_poses_are_422_naming_the_field(client, edit, field):
    body = _request("tiny")
    edit(body)
    r = client.post("/v1/localize", json=body)
    assert r.status_code == 422, r.text
    assert field in r.json()["message"], r.json()
