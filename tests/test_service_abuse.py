"""The service under abuse (issue 25): inputs whose declared limits allow huge allocations, a
client holding connections, learning flooded with copies or self-rendered traffic, the update
route called in a loop.  Every server runs on 127.0.0.1 (a free port) and stops itself."""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from test_service_common import FAST, SCENE, LiveServer, geopose_request, walk_case

KA, KB = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}


def _x(b: dict) -> dict:
    """Our part of an answer (under ``semvps`` in a GeoPose response, else the answer itself)."""
    return b.get("semvps", b)


def _peak_rss_reset() -> bool:
    """Reset this process's peak RSS (VmHWM) to its current RSS (Linux: clear_refs 5)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(field)


@pytest.fixture(scope="module")
def server():
    with LiveServer(SCENE, api_key="key-a,key-b", max_sessions=8, max_sessions_per_key=4, **FAST) as s:
        yield s


def _frame(labels, k, latlon, heading, t_s: float) -> dict:
    b = geopose_request(labels, k, latlon, heading, preset="tiny")
    b["sensorReadings"]["geolocationReadings"][0]["accuracy"] = 3.0
    b["t_s"] = t_s
    return b


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"), reason="needs Linux /proc (peak RSS reset)")
def test_a_t_s_jump_allocates_nothing_and_restarts_the_filter(server):
    """t_s 0, 1, 1e6 (vehicle) and 0, 1, 2, 1e12 (the schema's maximum): a kernel as wide as the
    gap took 2.9 GB and 116 TiB (a 500) before; now 200 with a restart, and the peak RSS of the
    process (server included) grows by at most 50 MB."""
    frames = walk_case(4)
    with server.client() as c:
        # warm: one session frame and its track, so that the first-use allocations are not measured
        sid = c.post("/v1/sessions", json={"motion": "vehicle"}, headers=KA).json()["id"]
        for t in (0.0, 1.0):
            assert c.post(f"/v1/sessions/{sid}/frames", json=_frame(*frames[0][:2], *frames[0][3:], t), headers=KA).status_code == 200
        assert c.get(f"/v1/sessions/{sid}", headers=KA).status_code == 200
        c.delete(f"/v1/sessions/{sid}", headers=KA)
        assert _peak_rss_reset()
        hwm0 = _rss_kib("VmHWM")
        for motion, ts in (("vehicle", (0.0, 1.0, 1e6)), ("pedestrian", (0.0, 1.0, 2.0, 1e12))):
            sid = c.post("/v1/sessions", json={"motion": motion}, headers=KA).json()["id"]
            for i, t in enumerate(ts):
                labels, k, _, latlon, heading = frames[i % len(frames)]
                r = c.post(f"/v1/sessions/{sid}/frames", json=_frame(labels, k, latlon, heading, t), headers=KA)
                assert r.status_code in (200, 422), r.text
                b = _x(r.json())
                if t >= 1e6:
                    assert r.status_code == 200 and b["restart"] and "restarted" in b["restart"], b.get("restart")
                    assert b["filtered"] is not None and b["prior_from"] == "gnss"
                else:
                    assert b["restart"] is None
            t = c.get(f"/v1/sessions/{sid}", headers=KA)
            assert t.status_code == 200, t.text
            rows = t.json()["frames"]
            assert len(rows) == len(ts) and all(row["smoothed"] is not None for row in rows)
            # the restarted frame is its own chain: its smoothed pose is its filtered one (from its own answer)
            assert rows[-1]["smoothed"]["position_local"] == rows[-1]["filtered"]["position_local"]
            mem = t.json()["session"]["memory_bytes"]
            assert mem > 1000 * len(ts)  # measured: each frame's record, its grid while in the window, the smoother
        growth_mb = (_rss_kib("VmHWM") - hwm0) / 1024
    print(f"peak RSS growth over the t_s jumps: {growth_mb:.1f} MB")
    assert growth_mb <= 50.0, growth_mb


def test_memory_bytes_is_measured():
    """A session's memory_bytes is what its objects hold (sys.getsizeof and array buffers, the
    smoother's work included), not a constant per frame."""
    from types import SimpleNamespace

    from semvps.service.sessions import OnlineTrack, measured_bytes

    a = np.zeros(1000)
    assert measured_bytes({"a": a, "b": [a, a]}) >= 8000  # the buffer once
    assert measured_bytes({"a": a, "b": [a, a]}) < 2 * 8000
    tr = OnlineTrack(window=3)

    class Cand:  # a tiny scored grid: 5 positions x 4 yaws
        positions_m = np.array([[x, 0.0, 1.5] for x in range(5)], float)
        spacing_m = 1.0
        grid_ij = None

        def rotations(self):
            return np.array([[y, 0.0, 0.0] for y in (0.0, 90.0, 180.0, 270.0)])

    lik = np.random.default_rng(0).uniform(0.1, 1.0, (5, 4))
    # the fields of a LocalizationResult the session reads (grid_pose None: a grid answer, nothing to snap to)
    res = SimpleNamespace(pose=SimpleNamespace(position_m=(2.0, 0.0, 1.5), yaw_deg=0.0), status="ok", reason="",
                          search=SimpleNamespace(candidates=Cand(), likelihood=lik), disagreement=0.1, grid_pose=None)
    sizes = []
    for t in range(6):
        tr.update(res, float(t))
        sizes.append(tr.nbytes())
    assert all(b > a for a, b in zip(sizes, sizes[1:]))  # grows with the frames
    before = tr.nbytes()
    need = tr.smoother_work_bytes()  # what GET /v1/sessions/{id} reserves from the server's budget first
    tr.track()
    assert tr.smoother_bytes > 0 and tr.nbytes() >= before  # the smoother's working memory is counted
    assert tr.smoother_bytes == need  # the reservation is what the run allocated (its arrays, measured)
    per_frame = measured_bytes(tr.frames[0])
    assert abs(per_frame - tr.frames[0].nbytes) < 64 and per_frame > 400  # what it holds (the old estimate: 400 B)
    out = tr.update(res, 1000.0)  # a gap: restart
    assert out["restart"] and tr.frames[-1].restart


# -- learning: copies, self-rendered traffic, the write route ------------------------------------------


@pytest.fixture(scope="module")
def self_rendered():
    """Six views rendered from the served model itself (street city, seed 2), each localized once
    by the engine (tiny preset, a prior ~1 m and 2° off): what a client replaying the model sends."""
    from types import SimpleNamespace

    import semvps
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.evaluate.updates import _pick_street, street_poses
    from semvps.frames import Pose
    from semvps.render import RayCaster

    city = synthetic.make_city("street", 2)
    poses = street_poses(city, np.random.default_rng(1), 6, _pick_street(city, "auto"))
    k = Intrinsics.from_fov(120.0, 200, 150)
    loc = semvps.Localizer(city.model)
    with RayCaster(city.model) as rc:
        labels = [rc.perspective(p, k).labels for p in poses]
    views = []
    for p, lab in zip(poses, labels):
        prior = Pose((p.position_m[0] + 0.6, p.position_m[1] - 0.7, p.position_m[2]), p.yaw_deg + 2.0, p.pitch_deg, p.roll_deg)
        res = loc.localize((lab, k), prior, "tiny", prior_accuracy_m=2.0)
        views.append((SimpleNamespace(labels=lab, intrinsics=k, request_id=f"v{len(views)}"), res))
    yield SimpleNamespace(model=city.model, localizer=loc, views=views)
    loc.close()


def _learner(tmp_path, w, **kw):
    from types import SimpleNamespace

    from semvps.service.learning import Learner

    lr = Learner(tmp_path, keyed=True, admin_keys=("admin",), queue_size=400, **kw)
    lr.start(SimpleNamespace(scene_spec=w.model, localizer=w.localizer))
    return lr


def _drain(lr, timeout_s: float = 60.0) -> dict:
    t0 = time.monotonic()
    while lr._counts()["views_queued"] and time.monotonic() - t0 < timeout_s:
        time.sleep(0.02)
    return lr.evidence()


def test_300_self_rendered_frames_change_nothing_and_copies_count_once(self_rendered, tmp_path):
    """300 frames of the served model (6 views, repeated, from two keys) through the service's
    learning path: each image counts once, no face changes, and nothing is written."""
    w = self_rendered
    assert sum(r.status == "ok" for _, r in w.views) >= 5
    lr = _learner(tmp_path, w)
    try:
        for i in range(300):
            prep, res = w.views[i % 6]
            lr.submit(prep, res, client=("key:a", "key:b")[i % 2])
        ev = _drain(lr)
        n_ok = sum(r.status == "ok" for _, r in w.views)
        assert ev["views"] == 300 and ev["views_dropped"] == 0
        assert ev["views_used"] <= n_ok, ev  # each image once, whoever sent it
        assert ev["skip_reasons"].get("duplicate view", 0) == 300 - 6, ev["skip_reasons"]
        assert ev["faces_changed"] == 0, ev
        status, out = lr.write()
        assert status == 200 and out["written"] is False and out["reason"] == "no face would change"
        assert list(tmp_path.iterdir()) == []
        recs = lr.acc.records()
        assert all(r["key"] in ("key:a", "key:b") and len(r["content_hash"]) == 32 for r in recs)
    finally:
        lr.stop()


def test_near_identical_views_of_one_key_count_once(self_rendered, tmp_path):
    """One pixel changed (a new content hash) at the same answered pose: from the same key a
    near-identical copy (0.2 m / 0.5°), from another key a view of its own."""
    from semvps.update.accumulate import EvidenceAccumulator, content_hash

    w = self_rendered
    prep, res = next(v for v in w.views if v[1].status == "ok")
    acc = EvidenceAccumulator(w.localizer, min_keys=2)
    a = acc.add(prep.labels, prep.intrinsics, res, key="k1", content_hash=content_hash(prep.labels))
    lab2 = prep.labels.copy()
    lab2[0, 0] = 1 if lab2[0, 0] != 1 else 2
    h2 = content_hash(lab2)
    assert h2 != content_hash(prep.labels)
    b = acc.add(lab2, prep.intrinsics, res, key="k1", content_hash=h2)
    c = acc.add(lab2, prep.intrinsics, res, key="k2", content_hash=content_hash(lab2 + 0))  # same image: a copy
    lab3 = lab2.copy()
    lab3[-1, -1] = 1 if lab3[-1, -1] != 1 else 2
    d = acc.add(lab3, prep.intrinsics, res, key="k2", content_hash=content_hash(lab3))
    assert a["used"] and not b["used"] and b["reason"].startswith("near-identical view")
    assert not c["used"] and c["reason"].startswith("duplicate view")
    assert d["used"], d["reason"]
    assert acc.summary()["views_used"] == 2


def test_update_calls_write_nothing_when_nothing_changed(tmp_path):
    """20 calls of POST /v1/model/updates with no change: 200 with the summary, 0 files; only an
    admin key may call it; without keys (loopback) anyone local may."""
    from test_service_common import query_case

    out = tmp_path / "learnt"
    with LiveServer(SCENE, api_key="key-a,key-b", learn_admin_keys="key-a", learn_out=out, **FAST) as s, s.client() as c:
        labels, k, _, latlon, heading = query_case()
        assert c.post("/v1/localize", json=geopose_request(labels, k, latlon, heading), headers=KB).status_code == 200
        t0 = time.monotonic()
        while True:
            ev = c.get("/v1/model/evidence", headers=KA).json()
            if ev["views_received"] >= 1 and ev["views_queued"] == 0:
                break
            assert time.monotonic() - t0 < 30
            time.sleep(0.05)
        assert ev["views_used"] == 1 and ev["faces_changed"] == 0, ev
        assert c.post("/v1/model/updates", headers=KB).status_code == 403  # not an admin key
        for _ in range(20):
            r = c.post("/v1/model/updates", headers=KA)
            assert r.status_code == 200 and r.json()["written"] is False, r.text
            assert r.json()["summary"]["views_used"] == 1
        assert c.get("/v1/info", headers=KA).json()["learning"]["admin_only"] is True
    assert list(out.iterdir()) == []
    with pytest.raises(ValueError, match="among the server's API keys"):
        LiveServer(SCENE, api_key="key-a", learn_admin_keys="other", learn_out=out, **FAST)


def test_writes_are_rate_limited_and_versions_capped(self_rendered, tmp_path):
    """A write at most every min_interval_s (429 with the wait), at most ``keep`` versions kept."""
    from semvps.service.errors import ServiceError
    from semvps.update.decide import Change

    w = self_rendered
    lr = _learner(tmp_path, w, keep=2, min_interval_s=0.3)
    try:
        prep, res = next(v for v in w.views if v[1].status == "ok")
        lr.submit(prep, res, client="key:a")
        _drain(lr)
        faces = iter(range(100))

        def one_change():  # a different change each time (the decision itself is tested above and in test_update*)
            f = next(faces)
            old = w.model.class_set.names[int(w.model.face_class[f])]
            return [Change(face=f, object=int(w.model.face_object[f]), old_class=old, new_class="glass" if old != "glass"
                           else "metal", share=0.9, old_share=0.1, views=[0], views_against=[], votes={}, pixels=10,
                           occluded=0.0, surface_group=f)]

        lr.acc._changes = one_change
        st, first = lr.write()
        assert st == 201 and first["written"] and (tmp_path / first["model"]).exists()
        with pytest.raises(ServiceError) as e:
            lr.write()
        assert e.value.status == 429 and e.value.code == "too_many_writes"
        names = [first]
        for _ in range(3):
            time.sleep(0.35)
            st, o = lr.write()
            assert st == 201
            names.append(o)
        stems = sorted({".".join(p.name.split(".")[:2]) for p in tmp_path.iterdir()})
        assert len(stems) == 2 and len(list(tmp_path.iterdir())) == 2 * 3  # two versions: OBJ, MTL, CHANGES.json each
        assert all(tmp_path.joinpath(n["model"]).exists() for n in names[-2:])
        assert not tmp_path.joinpath(first["model"]).exists() and first["model"] in names[2]["removed"]
    finally:
        lr.stop()


# -- fair slots ---------------------------------------------------------------------------------------


#: The other client, in its own process (as it would be): keeps ``N`` half-sent request heads open from
#: 127.0.0.2, reopening those the server closes every 0.2 s, for at most 60 s; prints the most it held.
_ATTACKER = r"""
import socket, sys, time
port, n = int(sys.argv[1]), int(sys.argv[2])
head = b"POST /v1/localize HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
def opened(k):
    out = []
    for _ in range(k):
        s = socket.socket()
        s.settimeout(1.0)
        try:
            s.bind(("127.0.0.2", 0)); s.connect(("127.0.0.1", port)); s.sendall(head); s.setblocking(False)
        except OSError:
            s.close(); continue
        out.append(s)
    return out
def alive(s):
    try:
        return s.recv(1, socket.MSG_PEEK) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False
socks, most, t_end = opened(n), 0, time.monotonic() + 60.0
print("ready", flush=True)
while time.monotonic() < t_end:
    keep = [s for s in socks if alive(s)]
    for s in socks:
        if s not in keep:
            s.close()
    most = max(most, len(keep))
    print("held", most, flush=True)
    socks = keep + opened(n - len(keep))
    time.sleep(0.2)
"""


def test_a_client_holding_70_half_heads_does_not_starve_an_authenticated_one():
    """Another client (127.0.0.2) keeps 70 half-sent heads open (reopening what the server closes)
    on a server with `semvps serve`'s concurrency limit (64): the authenticated client's p95 <= 2 s
    and no 503 (it got 503 in 26 of 27 tries before the per-address cap)."""

    try:
        with socket.socket() as probe:
            probe.bind(("127.0.0.2", 0))
    except OSError:
        pytest.skip("127.0.0.2 is not a local address here")
    with LiveServer(SCENE, api_key="key-a", server={"limit_concurrency": 64}, **FAST) as srv, srv.client() as c:
        body = geopose_request()
        assert c.post("/v1/localize", json=body, headers=KA).status_code == 200  # warm
        base = []
        for _ in range(3):
            t0 = time.perf_counter()
            assert c.post("/v1/localize", json=body, headers=KA).status_code == 200
            base.append(time.perf_counter() - t0)
        import subprocess
        import sys

        att = subprocess.Popen([sys.executable, "-c", _ATTACKER, str(srv.port), "70"], stdout=subprocess.PIPE, text=True)
        lat, codes = [], []
        try:
            assert att.stdout.readline().strip() == "ready"
            time.sleep(0.5)
            held = []  # the attacker's connections the server holds (accepted, open)
            for _ in range(8):
                t0 = time.perf_counter()
                r = c.post("/v1/localize", json=body, headers=KA)
                lat.append(time.perf_counter() - t0)
                codes.append(r.status_code)
                held.append(srv.server.config.http.open_by_address.get("127.0.0.2", 0))
        finally:
            att.kill()
            att.communicate(timeout=10)
    assert codes == [200] * len(codes), codes
    p95 = float(np.percentile(lat, 95))
    print(f"authenticated p95 {p95:.2f} s under 70 half heads (alone: median {np.median(base):.2f} s)")
    # 2 s on an idle machine; on a loaded one (the CI's 2 shared cores) no worse than twice the same request alone
    assert p95 <= max(2.0, 2.0 * float(np.median(base))), (p95, lat, base)
    assert 0 < max(held) <= 16, held  # the per-address cap: the rest were closed at once


def test_per_client_caps_and_turns():
    """The pool: a client's admitted requests are capped (429), heavy ones one at a time per client,
    and a free worker serves the clients in turn (a light request is not stuck behind another
    client's backlog)."""
    import asyncio

    from semvps.service.errors import ServiceError
    from semvps.service.pool import Pool, heavy_reason

    order: list[str] = []
    gate = threading.Event()

    def job(name):
        def fn(cancel, deadline):
            gate.wait(5)
            order.append(name)
            return name
        return fn

    async def main():
        pool = Pool(1, 6, max_client_requests=4)
        try:
            tasks = [asyncio.ensure_future(pool.run(job(f"a{i}"), 10, client="a")) for i in range(4)]
            await asyncio.sleep(0.05)
            with pytest.raises(ServiceError) as e:
                await pool.run(job("a4"), 10, client="a")
            assert e.value.status == 429 and e.value.code == "too_many_requests"
            tasks.append(asyncio.ensure_future(pool.run(job("b0"), 10, client="b")))
            await asyncio.sleep(0.05)
            gate.set()
            await asyncio.gather(*tasks)
            gate.clear()
            h = asyncio.ensure_future(pool.run(job("h0"), 10, client="a", heavy="scorer exact"))
            await asyncio.sleep(0.01)
            with pytest.raises(ServiceError) as e:
                await pool.run(job("h1"), 10, client="a", heavy="scorer exact")
            assert e.value.status == 429 and e.value.code == "heavy_busy"
            gate.set()
            await h
        finally:
            pool.shutdown()

    asyncio.run(main())
    assert order[:2] == ["a0", "b0"], order  # b's one request ran right after a's running one, before a's backlog
    req = type("R", (), {"scorer": "exact"})()
    assert heavy_reason(req, 250) == "scorer exact"
    assert "working_width_px" in heavy_reason(type("R", (), {"scorer": None, "working_width_px": 1000})(), 250)
    assert heavy_reason(type("R", (), {"scorer": "fast", "working_width_px": 200})(), 250) is None


# -- the small ones -----------------------------------------------------------------------------------


def test_booleans_and_numeric_strings_are_not_numbers(server):
    """In every numeric field, lists included: 422 naming the field (modelParams with true, size
    [true, true], a numeric string)."""
    cases = []
    b = geopose_request()
    b["sensorReadings"]["cameraReadings"][0]["params"]["modelParams"][0] = True
    cases.append((b, "modelParams[0]"))
    b = geopose_request()
    b["sensorReadings"]["cameraReadings"][0]["size"] = [True, True]
    cases.append((b, "size[0]"))
    b = geopose_request()
    b["sensorReadings"]["cameraReadings"][0]["size"] = ["200", "150"]
    cases.append((b, "size[0]"))
    b = geopose_request()
    b["sensorReadings"]["geolocationReadings"][0]["latitude"] = str(b["sensorReadings"]["geolocationReadings"][0]["latitude"])
    cases.append((b, "latitude"))
    b = geopose_request()
    b["sensorReadings"]["orientationReadings"][0]["yaw"] = "10"
    cases.append((b, "yaw"))
    b = geopose_request()
    b["working_width_px"] = True
    cases.append((b, "working_width_px"))
    with server.client() as c:
        for body, field in cases:
            r = c.post("/v1/localize", json=body, headers=KA)
            assert r.status_code == 422, (field, r.text)
            assert field in r.json()["message"], (field, r.json()["message"])
        ok = geopose_request()
        ok["timestamp"] = "2026-01-01T00:00:00Z"  # a string where the protocol allows one
        assert c.post("/v1/localize", json=ok, headers=KA).status_code == 200


def test_results_belong_to_the_key_that_made_them(server):
    with server.client() as c:
        lim = c.get("/v1/info", headers=KA).json()["limits"]  # the caps this server applies, as /v1/info states them
        assert lim["max_client_requests"] == 3 and lim["heavy"]["at_once"] == 1 and lim["sessions"]["max_gap_s"] == 30.0
        r = c.post("/v1/localize", json=geopose_request(visualize=True), headers=KA)
        assert r.status_code == 200, r.text
        rid = _x(r.json())["result_id"]
        assert c.get(f"/v1/results/{rid}", headers=KA).status_code == 200
        assert c.get(f"/v1/results/{rid}/query.png", headers=KA).status_code == 200
        assert c.get(f"/v1/results/{rid}", headers=KB).status_code == 404  # as unknown as a missing one
        assert c.get(f"/v1/results/{rid}/query.png", headers=KB).status_code == 404


def test_without_keys_sessions_are_capped_per_address_not_per_header():
    """On an unkeyed server the X-API-Key header is no identity: different headers from one
    address share that address's session cap."""
    with LiveServer(SCENE, max_sessions=8, max_sessions_per_key=2, **FAST) as s, s.client() as c:
        codes = [c.post("/v1/sessions", headers={"X-API-Key": f"made-up-{i}"}).status_code for i in range(4)]
        assert codes == [201, 201, 429, 429], codes
        assert s.app.state.sessions.stats()["sessions"] == 2
