"""The service learns from its own traffic (--learn --learn-out DIR): evidence counts from
answered queries, an explicit write whose changed faces are truly changed ones (the synthetic
city's reality is the truth), and nothing at all when learning is off."""

from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from test_service_common import FAST, LiveServer, geopose_request, png_bytes, shared_server

KEY = {"X-API-Key": "learn-key"}  # an admin key (--learn-admin-keys)
KEY2 = {"X-API-Key": "learn-key-2"}  # a second client: a change needs views of two keys
N_QUERIES = 10


@pytest.fixture(scope="module")
def world():
    """The street city (seed 2), poses along its most changed street, labels rendered from the
    reality (pedestrians and vehicles void, trees foliage) with a 200 x 150 camera."""
    from semvps.api import scene_geo
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.citymodel.phone import dynamic_as_void
    from semvps.evaluate.updates import _pick_street, street_poses
    from semvps.render import RayCaster

    city = synthetic.make_city("street", 2)
    poses = street_poses(city, np.random.default_rng(0), N_QUERIES, _pick_street(city, "auto"))
    k = Intrinsics.from_fov(120.0, 200, 150)
    with RayCaster(dynamic_as_void(city.reality)) as rc:
        labels = [rc.perspective(p, k).labels for p in poses]
    geo = scene_geo(city.model)
    queries = []
    for p, lab in zip(poses, labels):  # GNSS ~1 m off, heading 2° off (true north), the IMU's tilt
        lat, lon, _ = geo.latlon_from_local(np.array([p.position_m[0] + 0.6, p.position_m[1] - 0.7, 0.0]))
        heading = p.yaw_deg - geo.grid_convergence_deg(np.array(p.position_m)) + 2.0
        queries.append((lab, k, (lat, lon), heading, p))
    truth = city.reality.face_class[: city.model.n_faces] != city.model.face_class
    return SimpleNamespace(model=city.model, queries=queries, truth=truth)


def _body(q, i: int) -> dict:
    lab, k, latlon, heading, p = q
    b = geopose_request(lab, k, latlon, heading, preset="tiny", id=f"learn-{i}")
    b["sensorReadings"]["orientationReadings"][0].update(pitch=p.pitch_deg, roll=p.roll_deg)
    return b


def _drained(c, n_received: int, timeout_s: float = 60.0) -> dict:
    t0 = time.monotonic()
    while True:
        e = c.get("/v1/model/evidence", headers=KEY)
        assert e.status_code == 200, e.text
        e = e.json()
        if e["views_received"] >= n_received and e["views_queued"] == 0:
            return e
        assert time.monotonic() - t0 < timeout_s, e
        time.sleep(0.1)


def test_learns_from_traffic_and_writes_true_changes_on_request(world, tmp_path):
    import semvps

    out = tmp_path / "learnt"
    with LiveServer(world.model, api_key="learn-key,learn-key-2", learn_admin_keys="learn-key", learn_out=out, **FAST) as s, \
            s.client() as c:
        info = c.get("/v1/info", headers=KEY).json()
        assert info["learning"]["enabled"] and info["learning"]["output_format"] == "obj"
        for path in ("/v1/model/evidence",):
            assert c.get(path).status_code == 401  # the API key, as everywhere
        assert c.post("/v1/model/updates").status_code == 401
        for r in (c.get("/v1/model/evidence", headers=KEY2), c.post("/v1/model/updates", headers=KEY2)):
            assert r.status_code == 403 and r.json()["error"] == "forbidden", r.text  # not an admin key
        early = c.post("/v1/model/updates", headers=KEY)  # nothing learnt yet: nothing written
        assert early.status_code == 409 and early.json()["error"] == "no_evidence", early.text
        assert list(out.iterdir()) == []
        # the traffic: the JSON route, the OSCP path, the multipart upload, session frames
        qs = world.queries
        for i, q in enumerate(qs[:5]):
            r = c.post("/v1/localize" if i % 2 == 0 else "/geopose", json=_body(q, i), headers=KEY if i % 2 else KEY2)
            assert r.status_code == 200, r.text
        lab, k, (lat, lon), heading, p = qs[5]
        r = c.post("/v1/localize/upload", headers=KEY2, files={"image": ("q.png", png_bytes(lab), "image/png")},
                   data={"lat": lat, "lon": lon, "heading_deg": heading, "pitch_deg": p.pitch_deg, "roll_deg": p.roll_deg,
                         "accuracy_m": 1.5, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "preset": "tiny"})
        assert r.status_code == 200, r.text
        sid = c.post("/v1/sessions", headers=KEY).json()["id"]
        for j, q in enumerate(qs[6:]):
            b = _body(q, 6 + j)
            b["t_s"] = float(j)
            r = c.post(f"/v1/sessions/{sid}/frames", json=b, headers=KEY)
            assert r.status_code == 200, r.text
        ev = _drained(c, len(qs))
        assert ev["learning"] and ev["views_received"] == ev["views"] == len(qs) and ev["views_dropped"] == 0
        assert ev["views_used"] + ev["views_skipped"] == len(qs) and ev["views_used"] >= len(qs) - 2, ev
        assert ev["faces_seen"] > 100 and ev["faces_changed"] > 0 and ev["top_changes"], ev
        assert sum(ev["changes_by_class"].values()) == ev["faces_changed"]
        assert list(out.iterdir()) == []  # evidence only: nothing is written without the explicit call
        w = c.post("/v1/model/updates", headers=KEY)
        assert w.status_code == 201, w.text
        w = w.json()
        again = c.post("/v1/model/updates", headers=KEY)  # nothing new since: nothing written
        assert again.status_code == 200 and again.json()["written"] is False, again.text
    assert w["written"] and all("/" not in w[k] for k in ("model", "mtl", "changes"))  # names, no server path
    written = {out / w["model"], out / w["mtl"], out / w["changes"]}
    assert set(out.iterdir()) == written
    assert w["model"].startswith("updated-") and w["model"].endswith(".obj")
    rep = json.loads((out / w["changes"]).read_text())
    faces = np.array([ch["face"] for ch in rep["changes"]], np.int64)
    assert len(faces) == w["summary"]["faces_changed"] == ev["faces_changed"]
    precision = float(world.truth[faces].mean())
    assert precision >= 0.9, (precision, rep["summary"])
    # recall among the changed faces the traffic saw from 2+ views (the study's "recall among changed faces seen by 2+ views")
    seen2 = np.zeros_like(world.truth)
    seen2[s.app.state.learner.acc.seen_faces(min_views=2)] = True
    found = np.zeros_like(world.truth)
    found[faces] = True
    recall = float((found & world.truth & seen2).sum() / max(1, (world.truth & seen2).sum()))
    print(f"service learning, 2 keys, {len(world.queries)} views: precision {precision:.3f}, recall (seen by 2+) {recall:.3f}")
    assert recall >= 0.7, recall
    # the written model: semvps reads it, the same faces, the changed ones relabelled (faces come back grouped by class)
    m = world.model
    back = semvps.load_scene(out / w["model"], crs=m.crs)
    assert back.n_faces == m.n_faces
    from scipy.spatial import cKDTree

    d, order = cKDTree(m.to_model(m.triangles_m().mean(1))).query(back.to_model(back.triangles_m().mean(1)))
    assert d.max() < 0.005 and len(set(order.tolist())) == m.n_faces  # each written face is one model face
    expect = m.face_class.copy()
    expect[faces] = [m.class_set.id(ch["new_class"]) for ch in rep["changes"]]
    assert np.array_equal(back.face_class, expect[order])


def test_learning_off_answers_409_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = shared_server()  # started without --learn
    with s.client() as c:
        assert c.get("/v1/info").json()["learning"]["enabled"] is False
        assert c.post("/v1/localize", json=geopose_request()).status_code == 200
        for r in (c.get("/v1/model/evidence"), c.post("/v1/model/updates")):
            assert r.status_code == 409 and r.json()["error"] == "learning_off", r.text
            assert "--learn" in r.json()["message"]
    assert list(tmp_path.iterdir()) == []


def test_a_full_queue_drops_and_never_blocks_the_answer(tmp_path):
    from semvps.citymodel import synthetic
    from semvps.service.learning import Learner

    model = synthetic.make_city("street", 2).model
    from semvps.api import Localizer

    with Localizer(model) as loc:
        lr = Learner(tmp_path, queue_size=1)
        lr.start(SimpleNamespace(scene_spec=model, localizer=loc))
        entered, release = threading.Event(), threading.Event()

        def slow_add(*a, **kw):
            entered.set()
            release.wait(10)

        lr.acc.add = slow_add
        prep = SimpleNamespace(labels=np.zeros((4, 4), np.uint8), intrinsics=None, request_id="r")
        res = SimpleNamespace(pose=None, status="ok", reason="", uncertainty=None)
        lr.submit(prep, res)
        assert entered.wait(5)
        t0 = time.perf_counter()
        for _ in range(3):
            lr.submit(prep, res)
        assert time.perf_counter() - t0 < 0.05  # the answer never waits for the learning thread
        c = lr._counts()
        assert (c["views_received"], c["views_dropped"], c["views_queued"]) == (2, 2, 2)  # one being cast, one waiting
        release.set()
        t0 = time.monotonic()
        while lr._counts()["views_queued"] and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        assert lr._counts()["views_queued"] == 0
        lr.stop()


def test_learn_flags_are_checked(tmp_path):
    from typer.testing import CliRunner

    from semvps.cli import app
    from semvps.service.__main__ import main

    r = CliRunner().invoke(app, ["serve", "--model", "synthetic:street:2", "--learn"])
    assert r.exit_code == 2 and "--learn needs --learn-out" in r.output
    r = CliRunner().invoke(app, ["serve", "--model", "synthetic:street:2", "--learn-out", str(tmp_path)])
    assert r.exit_code == 2 and "only with --learn" in r.output
    with pytest.raises(SystemExit) as e:
        main(["--model", "synthetic:street:2", "--learn"])
    assert e.value.code == 2
    f = tmp_path / "file"
    f.write_text("x")
    from semvps.service.learning import Learner

    with pytest.raises(ValueError, match="not a folder"):
        Learner(f)
