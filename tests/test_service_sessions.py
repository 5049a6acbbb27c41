"""Sessions: a phone walking a street sends frames; each answer carries the filtered pose;
the track is smoothed; sessions are bounded, expire, and belong to the key that made them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from test_service_common import FAST, SCENE, LiveServer, geopose_request, walk_case

KA, KB = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}


@pytest.fixture(scope="module")
def server():
    with LiveServer(SCENE, api_key="key-a,key-b", max_sessions=3, max_sessions_per_key=2, session_ttl_s=60.0, **FAST) as s:
        yield s


def _frame(i, labels, k, latlon, heading, t_s, odom=None):
    b = geopose_request(labels, k, latlon, heading, preset="tiny")
    b["sensorReadings"]["geolocationReadings"][0]["accuracy"] = 3.0
    b.update(t_s=t_s, id=f"frame-{i}")
    if odom is not None:
        b["odometry"] = odom
    return b


def test_a_walk_is_tracked_and_smoothed(server):
    frames = walk_case(4)
    with server.client() as c:
        r = c.post("/v1/sessions", headers=KA)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["expires"] > r.json()["created"]
        for i, (labels, k, truth, latlon, heading) in enumerate(frames):
            odom = {"x": 0.0, "y": 1.5 * i, "z": 0.0, "yaw_deg": 20.0}  # walking "north" in its own frame
            r = c.post(f"/v1/sessions/{sid}/frames", json=_frame(i, labels, k, latlon, heading, float(i), odom), headers=KA)
            assert r.status_code == 200, r.text
            b = r.json()
            assert b["semvps"]["session"]["frames"] == i + 1 and b["semvps"]["t_s"] == float(i)
            f = b["semvps"]["filtered"]
            assert f is not None and f["source"] == "filter"
            assert math.hypot(*(np.array(f["position_local"][:2]) - truth.position_m[:2])) < 1.5, (i, f)
        # another key: as unknown as a missing id
        assert c.get(f"/v1/sessions/{sid}", headers=KB).status_code == 404
        assert c.post(f"/v1/sessions/{sid}/frames", json=_frame(9, *frames[0][:2], *frames[0][3:], 9.0),
                      headers=KB).status_code == 404
        t = c.get(f"/v1/sessions/{sid}", headers=KA)
        assert t.status_code == 200, t.text
        rows = t.json()["frames"]
        assert len(rows) == 4 and all(r["smoothed"] is not None for r in rows)
        for row, (_, _, truth, _, _) in zip(rows, frames):
            assert math.hypot(*(np.array(row["smoothed"]["position_local"][:2]) - truth.position_m[:2])) < 1.5
        # time goes forward only
        bad = c.post(f"/v1/sessions/{sid}/frames", json=_frame(5, *frames[0][:2], *frames[0][3:], 0.5), headers=KA)
        assert bad.status_code == 422 and bad.json()["error"] == "invalid_t_s"
        assert c.delete(f"/v1/sessions/{sid}", headers=KB).status_code == 404
        assert c.delete(f"/v1/sessions/{sid}", headers=KA).status_code == 204
        assert c.get(f"/v1/sessions/{sid}", headers=KA).status_code == 404


def test_sessions_are_bounded(server):
    with server.client() as c:
        ids = [c.post("/v1/sessions", headers=KA).json()["id"] for _ in range(2)]
        r = c.post("/v1/sessions", headers=KA)
        assert r.status_code == 429 and r.json()["error"] == "too_many_sessions"
        ok = c.post("/v1/sessions", headers=KB, json={"ttl_s": 5})
        assert ok.status_code == 201
        full = c.post("/v1/sessions", headers=KB)
        assert full.status_code == 503 and full.json()["error"] == "sessions_full"
        for sid in ids:
            assert c.delete(f"/v1/sessions/{sid}", headers=KA).status_code == 204
        assert c.delete(f"/v1/sessions/{ok.json()['id']}", headers=KB).status_code == 204


def test_sessions_expire():
    from semvps.service.sessions import SessionStore

    now = [1000.0]
    st = SessionStore(ttl_s=10.0, clock=lambda: now[0])
    s = st.create("owner")
    assert st.get(s.id, "owner") is s
    now[0] += 9.0
    st.touch(s)
    now[0] += 9.0
    assert st.get(s.id, "owner") is s  # touched: 10 s from the last frame
    now[0] += 11.0
    with pytest.raises(Exception, match="no session"):
        st.get(s.id, "owner")
    assert len(st) == 0


def test_a_steady_walk_without_odometry_does_not_lag(server):
    """No odometry: the constant-velocity model keeps the filtered pose on a 1.5 m/s walk (a
    zero-mean random walk trails it by metres when each frame's likelihood is broad)."""
    frames = walk_case(8)
    errs = []
    with server.client() as c:
        sid = c.post("/v1/sessions", headers=KA).json()["id"]
        for i, (labels, k, truth, latlon, heading) in enumerate(frames):
            b = _frame(i, labels, k, latlon, heading, float(i))
            b["sensorReadings"]["geolocationReadings"][0]["accuracy"] = 10.0  # a phone's GNSS in a street
            r = c.post(f"/v1/sessions/{sid}/frames", json=b, headers=KA)
            assert r.status_code == 200, r.text
            errs.append(math.hypot(*(np.array(r.json()["semvps"]["filtered"]["position_local"][:2]) - truth.position_m[:2])))
        c.delete(f"/v1/sessions/{sid}", headers=KA)
    assert max(errs[2:]) < 1.0, errs
