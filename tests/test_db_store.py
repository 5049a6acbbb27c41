"""The DB on object storage: a local S3 server (moto, started here on 127.0.0.1) holds a DB
built to it; read back through zarr's store layer it gives bit-identical panoramas and poses
to the same DB on disk; verify and info work remotely; the build resumes and discards
safely; the reader's caches count what they read."""

from __future__ import annotations

import re


import numpy as np
import pytest

from conftest import moto_s3_bucket
from semvps.db import Area, DatabaseError, PanoramaDB, build_database, db_info, verify_database
from semvps.db import store as S

pytest.importorskip("moto.server", reason="pip install -e '.[test]' (moto[server])")
CENTER = (-45.0, -96.0)  # a street of make_city("street", 0), on the 1 m grid
KW = dict(pano_res_deg=1.0, levels_deg=(2.0, 4.0))


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on 127.0.0.1 with a bucket of its own; the standard AWS variables point at it."""
    yield from moto_s3_bucket("city")


@pytest.fixture(scope="module")
def caster():
    from semvps.citymodel.synthetic import make_city
    from semvps.render import RayCaster

    with RayCaster(make_city("street", 0).model) as rc:
        yield rc


@pytest.fixture(scope="module")
def dbs(s3, caster, tmp_path_factory):
    local = tmp_path_factory.mktemp("db") / "street.zarr"
    area = Area.disc(CENTER, 3.0)
    a = build_database(caster, area, out=local, **KW)
    b = build_database(caster, area, out=f"{s3}/dbs/street.zarr", **KW)
    return local, f"{s3}/dbs/street.zarr", a, b


def test_locations():
    assert S.location("city.zarr").is_local and S.location("city.zarr").path.endswith("/city.zarr")
    assert S.location("file:///data/city.zarr") == S.Location("file", "/data/city.zarr")
    loc = S.location("s3://bucket/a/b/city.zarr/")
    assert (loc.protocol, loc.path, loc.url) == ("s3", "bucket/a/b/city.zarr", "s3://bucket/a/b/city.zarr")
    assert S.location("gcs://b/x").protocol == "gs" and S.location("abfs://c/x").protocol == "az"
    for bad, why in (("s3:///x", "no bucket"), ("ftp://h/x", "unsupported"), ("file://host/x", "local path"),
                     ("s3://b/x?versionId=1", "no query"), ("", "path or URL")):
        with pytest.raises(DatabaseError, match=why):
            S.location(bad)


def test_a_db_built_to_s3_is_the_same_db(dbs, caster):
    local, url, a, b = dbs
    assert b.status == "complete" and b.path == url and b.n_positions == a.n_positions > 10
    assert b.bytes_on_disk == a.bytes_on_disk  # the same objects, byte for byte in size
    da, db_ = PanoramaDB.open(local), PanoramaDB.open(url)
    idx = np.arange(len(da))
    for lv in range(len(da.levels)):
        assert np.array_equal(da.read(idx, lv), db_.read(idx, lv))
    assert np.array_equal(da.positions_local, db_.positions_local)
    rep = verify_database(url)
    assert rep.ok and rep.n_positions_checked == a.n_positions, rep.problems
    info = db_info(url)
    assert info["path"] == url and info["status"] == "complete" and info["n_units_complete"] == info["n_units"]
    assert set(info["bytes_by_array"]) >= {"labels", "checksums", "positions_local", "zarr.json"}
    # building again is a no-op (complete), on the object store as on disk
    again = build_database(caster, Area.disc(CENTER, 3.0), out=url, **KW)
    assert again.noop


def test_poses_from_s3_are_bit_identical_to_disk(dbs, caster, tmp_path):
    import semvps
    from semvps.camera import Intrinsics
    from semvps.frames import Pose

    local, url, *_ = dbs
    cfg = semvps.CONFIGS["tiny"].with_(pano_res_deg=1.0)
    remote = PanoramaDB.open(url, cache_dir=tmp_path / "cache")
    la = semvps.Localizer(caster.scene, db=PanoramaDB.open(local), caster=caster)
    lb = semvps.Localizer(caster.scene, db=remote, caster=caster)
    k = Intrinsics.from_fov(120.0, 200, 150)
    pos = la.db.positions_local
    for i in range(5):
        truth = Pose(tuple(pos[2 * i] + np.array([0.2, -0.1, 0.0])), 30.0 + 40 * i, 0.0, 0.0)
        labels = caster.perspective(truth, k).labels
        prior = Pose(tuple(pos[2 * i] + np.array([0.6, 0.4, 0.0])), 35.0 + 40 * i, 0.0, 0.0)
        ra, rb = la.localize((labels, k), prior, cfg), lb.localize((labels, k), prior, cfg)
        assert ra.pose.position_m == rb.pose.position_m and ra.pose.yaw_deg == rb.pose.yaw_deg
        assert (ra.pose.pitch_deg, ra.pose.roll_deg, ra.status) == (rb.pose.pitch_deg, rb.pose.roll_deg, rb.status)
        assert ra.scores == rb.scores
    st = remote.cache_stats()
    assert st["location"] == url and st["store"]["objects_read"] > 0 and st["store"]["bytes_read"] > 0
    assert st["memory"]["hits"] > 0  # the second and later queries reuse decoded chunks
    assert st["store"]["disk_cache_bytes"] == st["store"]["bytes_read"]  # every object read was kept on disk
    # a second reader with the same cache folder reads the chunks from disk, not from the store
    warm = PanoramaDB.open(url, cache_dir=tmp_path / "cache")
    warm.read(np.arange(len(warm)), 0)
    w = warm.cache_stats()["store"]
    assert w["disk_cache_hits"] > 0
    cold = PanoramaDB.open(url)
    cold.read(np.arange(len(cold)), 0)
    assert w["objects_read"] < cold.cache_stats()["store"]["objects_read"]


def test_disk_cache_is_bounded(dbs, tmp_path):
    _, url, *_ = dbs
    db = PanoramaDB.open(url, cache_dir=tmp_path / "c", cache_dir_bytes=20_000)
    for lv in range(len(db.levels)):
        db.read(np.arange(len(db)), lv)
    files = [f for f in (tmp_path / "c").rglob("*") if f.is_file()]
    assert sum(f.stat().st_size for f in files) <= 20_000 and db.cache_stats()["store"]["bytes_read"] > 20_000


def test_resume_and_overwrite_on_s3(s3, caster):
    url = f"{s3}/dbs/resume.zarr"
    area = Area.disc(CENTER, 2.0)
    full = build_database(caster, area, out=url, **KW)
    loc = S.location(url)
    fs = S.filesystem(loc)
    # a killed build: the completion marker not written yet, one unit's chunks and checksums gone
    import json

    root = json.loads(fs.cat_file(loc.key_path("zarr.json")))
    root["attributes"]["semvps"]["status"] = "building"
    fs.pipe_file(loc.key_path("zarr.json"), json.dumps(root).encode())
    fs.rm([f for f in fs.find(loc.key_path("checksums/c")) if f.endswith("/0/0")])
    with pytest.raises(DatabaseError, match="not complete"):
        PanoramaDB.open(url)
    rep = build_database(caster, area, out=url, **KW)
    assert rep.resumed and rep.n_rendered > 0 and rep.n_already_done + rep.n_rendered == full.n_positions
    assert verify_database(url).ok
    # overwrite discards the old DB first (marker, then objects), then builds afresh
    rep = build_database(caster, area, out=url, overwrite=True, **KW)
    assert not rep.resumed and rep.n_rendered == full.n_positions and verify_database(url).ok


def test_remote_errors_name_the_location(s3):
    with pytest.raises(DatabaseError, match=re.escape(f"{s3}/nothing.zarr not found")):
        PanoramaDB.open(f"{s3}/nothing.zarr")
    fs = S.filesystem(S.location(s3))
    fs.pipe_file(f"{s3[len('s3://'):]}/junk/readme.txt", b"hello")
    with pytest.raises(DatabaseError, match="is not a semvps panorama DB"):
        PanoramaDB.open(f"{s3}/junk")


def test_cli_db_info_and_verify_take_a_url(dbs):
    from typer.testing import CliRunner

    from semvps.cli import app

    _, url, a, _ = dbs
    r = CliRunner().invoke(app, ["db", "verify", url])
    assert r.exit_code == 0 and f"{url}: OK" in r.output and f"{a.n_positions} positions" in r.output, r.output
    r = CliRunner().invoke(app, ["db", "info", url, "--json"])
    assert r.exit_code == 0 and url in r.output, r.output
