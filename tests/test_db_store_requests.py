"""What a DB reader asks of an object store, counted by the store itself: a moto S3 server on
127.0.0.1 behind a WSGI layer that records every HTTP request it receives (method, path,
query). A warm reader repeats a localization without a single request; at a new place it
sends one GET per chunk it does not hold yet (no HEAD, no LIST, no metadata); a restart on a
filled ``cache_dir`` reads only the root ``zarr.json``; a DB replaced on the store (new
``build_id``) is read afresh through the same folder. The answers are bit-identical to the
same DB read from disk, and ``StoreStats`` (``/v1/info``'s ``db_cache.store``) counts what the
server saw."""

from __future__ import annotations

import threading
import uuid
from pathlib import Path

import numpy as np
import pytest

from test_db_store import CENTER, KW

from semvps.db import Area, PanoramaDB, build_database
from semvps.db import store as S

werkzeug_app = pytest.importorskip("moto.moto_server.werkzeug_app", reason="pip install -e '.[test]' (moto[server])")


class RecordingS3:
    """moto's S3 as a WSGI app that records (method, key, query) of each request it serves."""

    def __init__(self) -> None:
        self.app = werkzeug_app.DomainDispatcherApplication(werkzeug_app.create_backend_app)
        self.log: list[tuple[str, str, str]] = []
        self._lock = threading.Lock()

    def __call__(self, environ, start_response):
        with self._lock:
            self.log.append((environ["REQUEST_METHOD"], environ.get("PATH_INFO", ""), environ.get("QUERY_STRING", "")))
        return self.app(environ, start_response)

    def take(self) -> list[tuple[str, str, str]]:
        """The requests since the last take (and forget them)."""
        with self._lock:
            out, self.log = self.log, []
        return out


def kind(req: tuple[str, str, str]) -> str:
    """GET, HEAD, LIST (a GET of the bucket itself: ListObjects), PUT, ..."""
    method, path, query = req
    if method == "GET" and (path.strip("/").count("/") == 0 or "list-type" in query):
        return "LIST"
    return method


@pytest.fixture(scope="module")
def s3rec():
    """The recording S3 server on a free loopback port, the AWS variables pointing at it, a bucket."""
    from werkzeug.serving import make_server

    rec = RecordingS3()
    srv = make_server("127.0.0.1", 0, rec, threaded=True)
    th = threading.Thread(target=srv.serve_forever, daemon=True, name="recording-s3")
    th.start()
    mp = pytest.MonkeyPatch()
    mp.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{srv.server_port}")
    for k, v in (("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"), ("AWS_DEFAULT_REGION", "us-east-1")):
        mp.setenv(k, v)
    mp.delenv("AWS_ENDPOINT_URL_S3", raising=False)
    mp.delenv("AWS_PROFILE", raising=False)
    bucket = f"req-{uuid.uuid4().hex[:8]}"  # moto's backend is shared by the process's servers
    S.filesystem(S.location(f"s3://{bucket}")).mkdir(bucket)
    rec.bucket = bucket
    yield rec
    mp.undo()
    srv.shutdown()
    th.join(10)


@pytest.fixture(scope="module")
def caster():
    from semvps.citymodel.synthetic import make_city
    from semvps.render import RayCaster

    with RayCaster(make_city("street", 0).model) as rc:
        yield rc


def upload(folder: Path, url: str) -> None:
    """A DB folder copied object by object to ``url`` (the same bytes as on disk)."""
    loc = S.location(url)
    fs = S.filesystem(loc)
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            fs.pipe_file(loc.key_path(f.relative_to(folder).as_posix()), f.read_bytes())


@pytest.fixture(scope="module")
def dbs(s3rec, caster, tmp_path_factory):
    local = tmp_path_factory.mktemp("db") / "street.zarr"
    build_database(caster, Area.disc(CENTER, 3.0), out=local, **KW)
    url = f"s3://{s3rec.bucket}/street.zarr"
    upload(local, url)
    s3rec.take()
    return local, url


def localize(caster, db, i: int):
    """The localization of a query at the DB's position ``2 i`` (prior 0.7 m and 5° off)."""
    import semvps
    from semvps.camera import Intrinsics
    from semvps.frames import Pose

    cfg = semvps.CONFIGS["tiny"].with_(pano_res_deg=1.0)
    k = Intrinsics.from_fov(120.0, 200, 150)
    pos = db.positions_local
    truth = Pose(tuple(pos[2 * i] + np.array([0.2, -0.1, 0.0])), 30.0 + 40 * i, 0.0, 0.0)
    prior = Pose(tuple(pos[2 * i] + np.array([0.6, 0.4, 0.0])), 35.0 + 40 * i, 0.0, 0.0)
    loc = semvps.Localizer(caster.scene, db=db, caster=caster)
    return loc.localize((caster.perspective(truth, k).labels, k), prior, cfg)


def same_answer(a, b) -> None:
    assert a.pose.position_m == b.pose.position_m and a.pose.yaw_deg == b.pose.yaw_deg
    assert (a.pose.pitch_deg, a.pose.roll_deg, a.status) == (b.pose.pitch_deg, b.pose.roll_deg, b.status)
    assert a.scores == b.scores


def chunk_keys(log, bucket: str) -> list[str]:
    return [p[len(f"/{bucket}/"):] for m, p, q in log if "/c/" in p]


A, B = 0, 3  # two places of the DB, 6 positions apart


def test_a_warm_reader_sends_nothing_and_one_get_per_new_chunk(s3rec, dbs, caster):
    local, url = dbs
    disk = PanoramaDB.open(local)
    db = PanoramaDB.open(url)
    assert [kind(r) for r in s3rec.take()] == ["GET"]  # open: the root zarr.json
    pos = db.positions_local
    first = localize(caster, db, A)
    log_a = s3rec.take()
    # the first localization: the arrays' zarr.json (v3 only: no .zarray/.zattrs probes) and the chunks, one GET each
    assert {kind(r) for r in log_a} == {"GET"} and len(set(log_a)) == len(log_a), log_a
    st0 = db.store_stats.to_json()
    assert st0["get_requests"] == len(log_a) and st0["head_requests"] == st0["list_requests"] == st0["range_requests"] == 0
    assert st0["metadata_requests"] == sum(p.endswith("/zarr.json") for _, p, _ in log_a) >= 4  # positions, labels/0..2

    again = localize(caster, db, A)
    assert s3rec.take() == [] and db.store_stats.to_json()["get_requests"] == st0["get_requests"]  # warm: no request at all
    same_answer(first, again)

    mem0 = db.cache_stats()["memory"]["misses"]
    at_b = localize(caster, db, B)
    log_b = s3rec.take()
    st1 = db.store_stats.to_json()
    # a new place: only GETs of chunk objects, each once, as many as the memory cache lacked
    assert log_b and {kind(r) for r in log_b} == {"GET"} and len(set(log_b)) == len(log_b), log_b
    assert all("/c/" in p for _, p, _ in log_b), log_b
    assert st1["get_requests"] - st0["get_requests"] == len(log_b) == db.cache_stats()["memory"]["misses"] - mem0
    assert st1["metadata_requests"] == st0["metadata_requests"] and st1["head_requests"] == st1["list_requests"] == 0
    assert st1["objects_read"] == st1["get_requests"] and st1["store_s"] > 0

    # the chunks a cold reader needs at B, less those already read at A, are exactly the ones fetched
    cold = PanoramaDB.open(url)
    s3rec.take()
    same_answer(localize(caster, cold, B), at_b)
    need_b = set(chunk_keys(s3rec.take(), s3rec.bucket))
    assert set(chunk_keys(log_b, s3rec.bucket)) == need_b - set(chunk_keys(log_a, s3rec.bucket))

    # bit-identical to the same DB on disk (which reads files: no store requests either, counted the same way)
    same_answer(localize(caster, disk, A), first)
    same_answer(localize(caster, disk, B), at_b)
    assert np.array_equal(disk.positions_local, pos)
    sd = disk.store_stats.to_json()
    assert sd["get_requests"] == sd["objects_read"] > 0 and sd["head_requests"] == sd["list_requests"] == 0
    assert s3rec.take() == []  # the disk DB never touches the store


def test_a_restart_on_the_cache_dir_reads_only_the_root_and_a_replaced_db_afresh(s3rec, dbs, caster, tmp_path):
    local, url = dbs
    cache = tmp_path / "cache"
    ref = localize(caster, PanoramaDB.open(local), A)
    localize(caster, PanoramaDB.open(url, cache_dir=cache), A)
    s3rec.take()
    restarted = PanoramaDB.open(url, cache_dir=cache)
    same_answer(localize(caster, restarted, A), ref)
    assert [(m, p) for m, p, _ in s3rec.take()] == [("GET", f"/{s3rec.bucket}/street.zarr/zarr.json")]
    st = restarted.store_stats.to_json()
    assert st["get_requests"] == 0 and st["disk_cache_hits"] > 0 and st["disk_cache_s"] > 0

    # the DB replaced on the store by another build (another area: other panoramas under the same chunk keys)
    other = tmp_path / "other.zarr"
    build_database(caster, Area.disc((CENTER[0] + 4.0, CENTER[1]), 2.0), out=other, **KW)
    new = PanoramaDB.open(other)
    old = PanoramaDB.open(local)
    assert new.meta["build_id"] != old.meta["build_id"]
    assert not np.array_equal(new.read(np.arange(4), 0), old.read(np.arange(4), 0))  # else the test proves nothing
    S.discard(S.location(url))
    upload(other, url)
    s3rec.take()
    fresh = PanoramaDB.open(url, cache_dir=cache)
    idx = np.arange(len(new))
    for lv in range(len(new.levels)):
        assert np.array_equal(fresh.read(idx, lv), new.read(idx, lv))
    assert fresh.store_stats.to_json()["disk_cache_hits"] == 0  # nothing of the old build's copy was served
    assert sorted(p.name for p in cache.iterdir()) == sorted([old.meta["build_id"], new.meta["build_id"]])
    # put the module's DB back for the next test
    S.discard(S.location(url))
    upload(local, url)
    s3rec.take()


def test_a_warm_service_sends_nothing_and_info_counts_requests(s3rec, dbs, caster):
    from test_service_common import FAST, LiveServer, geopose_request

    from semvps.api import scene_geo
    from semvps.camera import Intrinsics
    from semvps.frames import Pose

    _, url = dbs
    disk = PanoramaDB.open(dbs[0])
    p = disk.positions_local[8]
    k = Intrinsics.from_fov(120.0, 200, 150)
    geo = scene_geo(caster.scene)
    conv = geo.grid_convergence_deg(np.array([p[0], p[1], 0.0]))
    labels = caster.perspective(Pose(tuple(p + np.array([0.2, -0.1, 0.0])), 50.0 + conv, 0.0, 0.0), k).labels
    lat, lon, _ = geo.latlon_from_local(np.array([p[0] + 0.6, p[1] - 0.5, 0.0]))
    body = geopose_request(labels, k, (lat, lon), 52.0)
    with LiveServer("synthetic:street:0", **FAST, db=url) as srv, srv.client() as c:
        r1 = c.post("/v1/localize", json=body)
        assert r1.status_code == 200, r1.text
        s3rec.take()
        st1 = c.get("/v1/info").json()["scene"]["db_cache"]["store"]
        r2 = c.post("/v1/localize", json=body)
        assert r2.status_code == 200, r2.text
        st2 = c.get("/v1/info").json()["scene"]["db_cache"]["store"]
        assert s3rec.take() == []  # the repeat: no request reached the store
    assert r1.json()["geopose"] == r2.json()["geopose"]
    for key in ("get_requests", "metadata_requests", "head_requests", "list_requests", "range_requests", "store_s"):
        assert key in st1 and st2[key] == st1[key], key
    assert st1["get_requests"] >= st1["objects_read"] > 0 and st1["head_requests"] == st1["list_requests"] == 0
