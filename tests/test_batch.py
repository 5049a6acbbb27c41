"""semvps.batch / `semvps localize-batch`: a frame table localized row by row on a Dask
cluster of 2 worker processes on 127.0.0.1, against `Localizer.localize` and `semvps
localize` one frame at a time, resumed after a torn line, with bad rows in their place."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

import semvps
from semvps.batch import BatchSpec, done_rows, frame_prior, run_batch, worker_opens
from semvps.camera import Intrinsics
from semvps.citymodel import synthetic
from semvps.citymodel.export import save_obj
from semvps.cli import app
from semvps.frames import Pose
from semvps.render import RayCaster
from semvps.search.candidates import ground_below
from semvps.track.frames import read_frames

CAM = Intrinsics(155.0, 155.0, 80.0, 67.0, 160, 134)
CAM_SPEC = "fx=155,fy=155,cx=80,cy=67,width=160,height=134"
CRS = "EPSG:2326"
#: `semvps localize --working-width-px 64` (everything else its defaults)
CFG = semvps.CONFIGS["auto"].with_(working_width_px=64)
#: (along-street offset m, yaw deg) of each frame's true pose; its prior is 2-3 m and 6 deg off
POSES = ((-30.0, 80.0), (-12.0, 100.0), (6.0, -95.0))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A 120 m synthetic city as OBJ (EPSG:2326), 3 label PNGs rendered from it at known poses, FRAMES.csv."""
    d = tmp_path_factory.mktemp("batch")
    city = synthetic.make_city("street", 0, size_m=120)
    obj = save_obj(city.model, d / "city.obj")
    scene = semvps.load_scene(str(obj), CRS)
    street = next(s for s in city.street_axes if s.axis == 0)
    truths, rows = [], ["image,t_s,E,N,accuracy_m,yaw_deg,yaw_accuracy_deg"]
    with RayCaster(scene) as rc:
        for i, (along, yaw) in enumerate(POSES):
            xy = np.array([along, street.center_m + 2.0])
            z = float(ground_below(rc, xy[None])[0][0]) + 1.5
            pose = Pose((float(xy[0]), float(xy[1]), z), yaw, 0.0, 0.0)
            Image.fromarray(rc.perspective(pose, CAM).labels).save(d / f"f{i}.png")
            e, n, _ = scene.to_model(np.array(pose.position_m))
            rows.append(f"f{i}.png,{i},{e + 2.0:.3f},{n - 1.5:.3f},4,{yaw + 6.0},5")
            truths.append(pose)
    csv = d / "FRAMES.csv"
    csv.write_text("\n".join(rows) + "\n")
    return {"dir": d, "obj": obj, "scene": scene, "csv": csv, "truths": truths}


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes on loopback; its scheduler address (the --scheduler ADDRESS path)."""
    from dask.distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                     silence_logs=logging.ERROR)
    yield c
    c.close()


def _spec(site) -> BatchSpec:
    return BatchSpec(model=str(site["obj"]), camera=CAM_SPEC, config=CFG, crs=CRS, palette="ids")


def _lines(path) -> list[dict]:
    return [json.loads(s) for s in path.read_text().splitlines()]


def _answer(doc: dict) -> dict:
    """The document without what differs run to run (timings) or what the batch adds (image, row)."""
    return {k: v for k, v in doc.items() if k not in ("timing_s", "image", "row")}


@pytest.fixture(scope="module")
def batch_run(site, cluster, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch_out") / "RESULTS.jsonl"
    summary = run_batch(_spec(site), site["csv"], out, scheduler=cluster.scheduler_address)
    return out, summary


def test_results_identical_to_localize_one_by_one(site, cluster, batch_run):
    out, summary = batch_run
    assert (summary.rows, summary.skipped, summary.localized, summary.failed) == (3, 0, 3, 0)
    by_row = {d["row"]: d for d in _lines(out)}
    assert sorted(by_row) == [2, 3, 4] and [by_row[r]["image"] for r in (2, 3, 4)] == ["f0.png", "f1.png", "f2.png"]
    frames = read_frames(site["csv"])
    with semvps.Localizer(site["scene"]) as loc:
        for f, truth in zip(frames, site["truths"]):
            q = semvps.load_query(f.image, palette="ids", camera=CAM_SPEC, class_set=site["scene"].class_set)
            ref = loc.localize(q, frame_prior(f), CFG).to_json()
            got = by_row[f.index + 2]
            assert _answer(got) == json.loads(json.dumps(_answer(ref)))  # bit-identical poses, scores, search
            pm = site["scene"].to_model(np.array(truth.position_m))
            # and right: nearer the truth than the prior (2.5 m, 6 deg off)
            assert np.hypot(*(np.array(got["pose"]["position_model"][:2]) - pm[:2])) < 2.5
            assert abs(got["pose"]["yaw_deg"] - truth.yaw_deg) < 2.0
    # `semvps localize` on the last frame writes the same document
    f = frames[2]
    js = site["dir"] / "one.json"
    r = CliRunner().invoke(app, ["localize", "--model", str(site["obj"]), "--crs", CRS, "--query", str(f.image), "--camera", CAM_SPEC,
                                 "--palette", "ids", "--working-width-px", "64",
                                 "--prior-position", f"{f.position_model[0]},{f.position_model[1]}",
                                 "--prior-yaw-deg", str(f.yaw_deg), "--prior-accuracy-m", "4", "--prior-yaw-accuracy-deg", "5",
                                 "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert _answer(json.loads(js.read_text())) == _answer(by_row[4])
    # each worker opened the scene and its Localizer once (before its first row), and kept them
    from dask.distributed import Client

    with Client(cluster) as client:
        opens = client.run(worker_opens)
    assert list(opens.values()) == [{"scene": 1, "engine": 1}] * 2


def test_resume_skips_done_rows_and_drops_a_torn_line(site, cluster, batch_run, tmp_path):
    full, _ = batch_run
    lines = full.read_text().splitlines(keepends=True)
    out = tmp_path / "RESULTS.jsonl"
    out.write_text(lines[0] + lines[1] + lines[2][: len(lines[2]) // 2])  # a crash while the third line was written
    assert done_rows(out) == {(json.loads(s)["row"], json.loads(s)["image"]) for s in lines[:2]}
    assert out.read_text() == lines[0] + lines[1]  # the torn line is gone
    summary = run_batch(_spec(site), site["csv"], out, scheduler=cluster.scheduler_address)
    assert (summary.skipped, summary.localized, summary.failed) == (2, 1, 0)
    again = out.read_text().splitlines(keepends=True)
    assert again[:2] == lines[:2]  # the done rows were not redone
    assert sorted(json.loads(s)["row"] for s in again) == [2, 3, 4]
    assert {json.loads(s)["row"]: _answer(json.loads(s)) for s in again} == {json.loads(s)["row"]: _answer(json.loads(s)) for s in lines}
    s2 = run_batch(_spec(site), site["csv"], out, scheduler=cluster.scheduler_address)  # all done: nothing runs
    assert (s2.skipped, s2.localized, s2.failed, s2.where) == (3, 0, 0, "nothing to do")
    with pytest.raises(ValueError, match=r"line 1 is not a result line"):
        bad = tmp_path / "other.jsonl"
        bad.write_text("not json\n" + lines[0])
        done_rows(bad)


def test_cli_bad_rows_are_reported_in_their_place_and_the_rest_runs(site, cluster, tmp_path):
    text = site["csv"].read_text().splitlines()
    cells = text[2].split(",")
    cells[2] = "east"  # row 3: column E unreadable
    text[2] = ",".join(cells)
    text[3] = text[3].replace("f2.png", "nope.png")  # row 4: no such image
    csv = site["dir"] / "BAD.csv"
    csv.write_text("\n".join(text) + "\n")
    out = tmp_path / "R.jsonl"
    r = CliRunner().invoke(app, ["localize-batch", "--model", str(site["obj"]), "--crs", CRS, "--frames", str(csv), "--camera", CAM_SPEC,
                                 "--palette", "ids", "--working-width-px", "64", "--scheduler", cluster.scheduler_address,
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "1 localized, 2 failed" in r.output
    by_row = {d["row"]: d for d in _lines(out)}
    assert sorted(by_row) == [2, 3, 4]
    assert by_row[3]["status"] == "failed" and "row 3: column 'E' = 'east' is not a number" in by_row[3]["error"]
    assert by_row[4]["status"] == "failed" and "nope.png" in by_row[4]["error"] and "not found" in by_row[4]["error"]
    assert by_row[2]["pose"] is not None and "error" not in by_row[2]
    # an unusable input fails the command in one line, before any worker starts
    r = CliRunner().invoke(app, ["localize-batch", "--model", str(site["obj"]), "--frames", str(tmp_path / "none.csv"),
                                 "--camera", CAM_SPEC, "--out", str(tmp_path / "x.jsonl")])
    assert r.exit_code == 2 and "none.csv" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["localize-batch", "--model", str(site["obj"]), "--crs", CRS, "--frames", str(csv), "--camera",
                                 "fov_deg=500", "--out", str(tmp_path / "x.jsonl")])
    assert r.exit_code == 2 and "error:" in r.output and "Traceback" not in r.output
    # a model the workers cannot open stops the batch with one line (before any row runs)
    junk = tmp_path / "junk.obj"
    junk.write_text("this is not a mesh\n")
    r = CliRunner().invoke(app, ["localize-batch", "--model", str(junk), "--crs", CRS, "--frames", str(csv), "--camera", CAM_SPEC,
                                 "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "y.jsonl")])
    assert r.exit_code == 2 and f"model {junk}" in r.output and "Traceback" not in r.output, r.output
    assert (tmp_path / "y.jsonl").read_text().count("\n") == 1  # the unreadable row only: nothing was localized
