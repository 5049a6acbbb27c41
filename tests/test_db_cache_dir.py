"""``--cache-dir`` of ``semvps localize`` / ``semvps serve``: a DB on a local S3 server (moto on
127.0.0.1) read through a disk copy of its objects; a restarted server's warm-up reads them
from that folder instead of the store, and the answers do not change."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from test_db_store import CENTER, KW, s3  # noqa: F401 (the moto S3 server fixture)
from test_service_common import FAST, LiveServer

from semvps.cli import app
from semvps.db import Area, build_database

SCENE = "synthetic:street:0"  # the city test_db_store's DBs are rendered from


@pytest.fixture(scope="module")
def url(s3):  # noqa: F811
    from semvps.citymodel.synthetic import make_city

    out = f"{s3}/cache/street.zarr"
    build_database(make_city("street", 0).model, Area.disc(CENTER, 2.0), out=out, **KW)
    return out


def _objects(folder) -> int:
    return sum(1 for f in folder.rglob("*") if f.is_file())


def test_serve_cache_dir_keeps_the_objects_and_a_restart_reads_them_from_disk(url, tmp_path):
    cache = tmp_path / "cache"
    kw = FAST | {"db": url, "db_cache_dir": cache}
    with LiveServer(SCENE, **kw) as srv, srv.client() as c:
        first = c.get("/v1/info").json()["scene"]
    st = first["db_cache"]["store"]
    assert first["warm_up"]["levels"] and st["objects_read"] > 0 and st["disk_cache_hits"] == 0
    assert st["disk_cache_bytes"] == st["bytes_read"] > 0 and _objects(cache) > 0  # every object the warm-up read, on disk
    with LiveServer(SCENE, **kw) as srv, srv.client() as c:
        second = c.get("/v1/info").json()["scene"]
    st2 = second["db_cache"]["store"]
    # the same warm-up (same answer), its objects from the folder: only what is never cached (zarr.json) from the store
    assert second["warm_up"]["self_localization_error_m"] == first["warm_up"]["self_localization_error_m"]
    assert st2["disk_cache_hits"] > 0 and st2["objects_read"] < st["objects_read"]


def test_localize_cache_dir_same_answer(url, tmp_path):
    """`semvps localize --db URL --cache-dir DIR`: the objects it read land in DIR; with and
    without the folder, cold and warm, the pose is the same."""
    from PIL import Image

    import semvps
    from semvps.camera import parse_camera
    from semvps.db import PanoramaDB
    from semvps.frames import Pose

    cam = "fov_deg=90,width=120,height=90"
    with PanoramaDB.open(url) as db:
        local, model = db.positions_local[0], db.positions_model[0]
    with semvps.Localizer(semvps.load_scene(SCENE)) as loc:
        labels = loc.caster.perspective(Pose(tuple(float(v) for v in local), 20.0, 0.0, 0.0), parse_camera(cam)).labels
    q = tmp_path / "q.png"
    Image.fromarray(labels).save(q)
    base = ["localize", "--model", SCENE, "--db", url, "--query", str(q), "--prior-position", f"{model[0] + 0.5},{model[1] - 0.4}",
            "--prior-yaw-deg", "24", "--prior-accuracy-m", "1", "--prior-yaw-accuracy-deg", "3", "--preset", "tiny",
            "--working-width-px", "64", "--palette", "ids", "--camera", cam]
    cache = tmp_path / "c"
    poses = []
    for extra in ([], ["--cache-dir", str(cache)], ["--cache-dir", str(cache)]):
        out = tmp_path / f"r{len(poses)}.json"
        r = CliRunner().invoke(app, [*base, *extra, "--json", str(out)])
        assert r.exit_code == 0, r.output
        poses.append(json.loads(out.read_text())["pose"])
        assert _objects(cache) > 0 if extra else not cache.exists()  # the objects it read are kept
    assert poses[0] == poses[1] == poses[2]
    r = CliRunner().invoke(app, ["serve", "--model", SCENE, "--cache-dir", str(cache)])
    assert r.exit_code == 2 and "--cache-dir is used only with --db" in r.output
