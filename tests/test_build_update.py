"""``semvps build --update DB --model UPDATED`` (issue 22's form of ``semvps db update``): the DB
follows a relabelled model in place and then equals a build from scratch on that model."""

from __future__ import annotations

import numpy as np
from typer.testing import CliRunner

from semvps.citymodel.export import save_obj
from semvps.citymodel.scene import Scene
from semvps.citymodel.synthetic import make_city
from semvps.classes import GLASS, STONE


def _labels(path) -> dict[str, np.ndarray]:
    import zarr

    g = zarr.open_group(store=str(path), mode="r")
    return {k: np.asarray(g[k][:]) for k in ("labels/0", "labels/1", "checksums")}


def test_build_update_follows_the_db_to_the_updated_model(tmp_path):
    from semvps.cli import app
    from semvps.db import db_info, verify_database

    old = make_city("street", 0).model
    c = old.triangles_m().mean(1)
    faces = np.flatnonzero((old.face_class == STONE) & (np.abs(c[:, 0] + 15) < 8) & (np.abs(c[:, 1] + 96) < 20) & (c[:, 2] < 6))[:6]
    assert len(faces) >= 4
    cls = old.face_class.copy()
    cls[faces] = GLASS
    new = Scene(old.vertices_m, old.faces, cls, old.origin_m, old.crs, old.class_set, old.face_object, name="updated")
    src, upd = save_obj(old, tmp_path / "city.obj"), save_obj(new, tmp_path / "updated.obj")
    crs = old.crs
    bbox = ",".join(str(v) for v in (old.origin_m[0] - 50, old.origin_m[1] - 102, old.origin_m[0] - 40, old.origin_m[1] - 90))
    common = ["--crs", crs, "--bbox", bbox, "--spacing-m", "2", "--pano-res-deg", "2", "--levels-deg", "4", "--class-set", "materials"]
    runner = CliRunner()
    db, scratch = tmp_path / "db.zarr", tmp_path / "scratch.zarr"
    r = runner.invoke(app, ["build", str(src), "--out", str(db), *common])
    assert r.exit_code == 0, r.output
    before = _labels(db)
    r = runner.invoke(app, ["build", "--update", str(db), "--model", str(upd), "--crs", crs])
    assert r.exit_code == 0 and f"updated {db}" in r.output, r.output
    r = runner.invoke(app, ["build", str(upd), "--out", str(scratch), *common])
    assert r.exit_code == 0, r.output
    a, b = _labels(db), _labels(scratch)
    for k in a:
        assert np.array_equal(a[k], b[k]), k  # bit-identical to the build from scratch
    assert not np.array_equal(a["labels/0"], before["labels/0"])  # and something did change
    assert verify_database(db).ok and db_info(db)["scene"]["sha256"] == db_info(scratch)["scene"]["sha256"]
    r = runner.invoke(app, ["build", "--update", str(db), "--model", str(upd), "--crs", crs])
    assert r.exit_code == 0 and "nothing to do" in r.output, r.output
    # one-line errors naming the flags
    for args, msg in ((["--update", str(db)], "go together"), (["--model", str(upd)], "go together"),
                      ([str(src), "--update", str(db), "--model", str(upd)], "no model arguments"),
                      (["--out", str(db)], "give the model(s)"),
                      ([str(src), "--out", str(db), "--changes", "x.json"], "only with --update")):
        r = runner.invoke(app, ["build", *args])
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
