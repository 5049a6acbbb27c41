"""Sessions in Redis (``serve --session-store redis://``): a real redis-server (Debian's, `make
redis`) on 127.0.0.1, two service replicas on two ports, a client alternating between them
frame by frame gets the very filtered poses one replica with in-process sessions gives;
ownership, bounds and the smoothed track hold across replicas."""

from __future__ import annotations

import concurrent.futures as cf
import shutil
import socket
import subprocess
import threading
import time

import numpy as np
import pytest

from test_service_common import FAST, IN_CI, SCENE, LiveServer, free_port, walk_case

redis = pytest.importorskip("redis", reason="pip install -e '.[test]' (redis)")
if shutil.which("redis-server") is None:
    if IN_CI:
        raise RuntimeError("redis-server is missing: `make redis` installs Debian's package")
    pytest.skip("redis-server is not installed (make redis)", allow_module_level=True)

KA, KB = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}
KW = dict(api_key="key-a,key-b", max_sessions=3, max_sessions_per_key=2, session_ttl_s=60.0, **FAST)
N_FRAMES = 6


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    port = free_port()
    d = tmp_path_factory.mktemp("redis")
    proc = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(port), "--save", "", "--appendonly", "no",
                             "--dir", str(d)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.monotonic()
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                break
        except OSError:
            if proc.poll() is not None or time.monotonic() - t0 > 20:
                raise RuntimeError("redis-server did not start")
            time.sleep(0.05)
    yield f"redis://127.0.0.1:{port}/0"
    proc.terminate()
    proc.wait(10)


def _frame(i, labels, k, latlon, heading):
    from test_service_common import geopose_request

    b = geopose_request(labels, k, latlon, heading, preset="tiny")
    b["sensorReadings"]["geolocationReadings"][0]["accuracy"] = 3.0
    b.update(t_s=float(i), id=f"frame-{i}", odometry={"x": 0.0, "y": 1.5 * i, "z": 0.0, "yaw_deg": 20.0})
    return b


def _walk(clients, frames) -> tuple[list[dict], list[dict]]:
    """One session: created on the first client, frame i sent to clients[i % n]; (filtered poses, smoothed track)."""
    r = clients[0].post("/v1/sessions", headers=KA)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    out = []
    for i, (labels, k, _, latlon, heading) in enumerate(frames):
        r = clients[i % len(clients)].post(f"/v1/sessions/{sid}/frames", json=_frame(i, labels, k, latlon, heading), headers=KA)
        assert r.status_code == 200, r.text
        assert r.json()["semvps"]["session"]["frames"] == i + 1
        out.append(r.json()["semvps"]["filtered"])
    t = clients[-1].get(f"/v1/sessions/{sid}", headers=KA)
    assert t.status_code == 200, t.text
    return out, t.json()["frames"], sid


def test_two_replicas_on_one_redis_give_one_replicas_poses(redis_url):
    frames = walk_case(N_FRAMES)
    with LiveServer(SCENE, **KW) as one, one.client() as c:
        ref, ref_track, _ = _walk([c], frames)
    with LiveServer(SCENE, session_store=redis_url, **KW) as a, LiveServer(SCENE, session_store=redis_url, **KW) as b, \
            a.client() as ca, b.client() as cb:
        got, track, sid = _walk([ca, cb], frames)
        assert got == ref  # the same filtered poses, to the last bit, frame by frame
        assert track == ref_track  # and the same smoothed track
        truth = np.array([f[2].position_m[:2] for f in frames])
        assert np.hypot(*(np.array([g["position_local"][:2] for g in got]) - truth).T).max() < 1.5  # and right
        # ownership across replicas: another key sees nothing; the owner deletes it on the other replica
        assert cb.get(f"/v1/sessions/{sid}", headers=KB).status_code == 404
        assert ca.delete(f"/v1/sessions/{sid}", headers=KB).status_code == 404
        assert cb.delete(f"/v1/sessions/{sid}", headers=KA).status_code == 204
        assert ca.get(f"/v1/sessions/{sid}", headers=KA).status_code == 404
        # the bounds are the cluster's: 2 per key, 3 in all, whichever replica is asked
        ids = [ca.post("/v1/sessions", headers=KA).json()["id"], cb.post("/v1/sessions", headers=KA).json()["id"]]
        r = ca.post("/v1/sessions", headers=KA)
        assert r.status_code == 429 and r.json()["error"] == "too_many_sessions"
        assert cb.post("/v1/sessions", headers=KB).status_code == 201
        r = ca.post("/v1/sessions", headers=KB)
        assert r.status_code == 503 and r.json()["error"] == "sessions_full"
        for sid in ids:
            assert cb.delete(f"/v1/sessions/{sid}", headers=KA).status_code == 204


def test_every_worker_thread_computes_the_same_bits():
    """Why two replicas' answers were ~1e-8 m apart: OpenBLAS's float32 GEMM gives other bits at 2
    threads than at 1, and the fast scorer's one-thread limit (threadpoolctl) held only in the first
    thread that set it while that thread lives: a search on another worker ran at the default count.
    The service pins BLAS to one thread process-wide (``semvps.service.blas``), so a product made
    under the scorer's limit is the same in the first worker, in another, and on one thread."""
    from semvps.search.backends import _openblas_controls, limit_blas_threads
    from semvps.service.blas import pin_blas_threads

    controls = _openblas_controls()
    if not controls:
        pytest.skip("no OpenBLAS in this process: nothing to pin")
    rng = np.random.default_rng(0)
    a = rng.standard_normal((13, 2976)).astype(np.float32)  # a fast-scorer product's shape
    b = rng.standard_normal((2976, 15)).astype(np.float32)
    before = [get() for get, _ in controls]

    def scorer_product():
        with limit_blas_threads(1):
            return a @ b

    searched, done = threading.Event(), threading.Event()

    def first_worker():  # the first to search, alive while another worker searches
        out = scorer_product()
        searched.set()
        done.wait(30)
        return out

    try:
        try:  # threadpoolctl >= 3.8: the first thread to limit OpenBLAS controls it (another live test's may)
            from threadpoolctl import OpenBLASController

            OpenBLASController.clear_controlling_thread(force=True)
        except (ImportError, AttributeError):
            pass
        for _, set_threads in controls:
            set_threads(2)  # OpenBLAS's default on a machine with cores to spare
        pin_blas_threads()  # as Engine.start does
        assert [get() for get, _ in controls] == [1] * len(controls)
        with cf.ThreadPoolExecutor(1) as w1, cf.ThreadPoolExecutor(1) as w2:
            f = w1.submit(first_worker)
            assert searched.wait(30)
            other = w2.submit(scorer_product).result()
            done.set()
            first = f.result()
        for _, set_threads in controls:
            set_threads(1)
        single = a @ b
        assert np.array_equal(first, other) and np.array_equal(first, single)
        assert [get() for get, _ in controls] == [1] * len(controls)  # the scorer's limit restored the pin
    finally:
        done.set()
        for (_, set_threads), n in zip(controls, before):
            set_threads(n)


def test_state_round_trip_is_exact():
    """encode_state / decode_state keep every array and number of a filter that has seen frames."""
    from semvps.service.session_store import decode_state, encode_state
    from semvps.service.sessions import OnlineTrack

    t = OnlineTrack(window=3)
    t._pairs = [(1.5, np.float64(2.25))]
    t._alpha = np.random.default_rng(0).random((4, 5)).astype(np.float32)
    t.n_frames = 7
    u = decode_state(encode_state(t))
    assert u._alpha.dtype == np.float32 and np.array_equal(u._alpha, t._alpha)
    assert u._pairs == t._pairs and u.n_frames == 7 and u.window == 3 and u.params == t.params
    with pytest.raises(TypeError, match="does not encode"):
        t.frames = [object()]
        encode_state(t)


def test_a_bad_session_store_is_one_line():
    from semvps.service.app import create_app

    with pytest.raises(ValueError, match="give a redis://HOST:PORT/DB URL"):
        create_app(SCENE, session_store="memcached://127.0.0.1:1", **FAST)
    with pytest.raises(ValueError, match="cannot reach Redis"):
        create_app(SCENE, session_store=f"redis://127.0.0.1:{free_port()}/0", **FAST)
