"""``semvps update-model --scheduler local --workers 2``: the frames localized on a Dask cluster of
2 worker processes on 127.0.0.1, the evidence folded in the client in frame order: the same
CHANGES.json decisions and the same written model as the serial run, bad rows in their place."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

pytest.importorskip("dask.distributed")

CRS = "EPSG:2326"
CAM_SPEC = "fov_deg=100"
W, H = 120, 90
#: (along-street offset m, across m, yaw deg) of the true poses: two views a spot, 1.5 m apart
POSES = tuple((a + d, 2.0, y) for a, y in ((-12.0, 100.0), (6.0, -95.0)) for d in (0.0, 1.5))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A 120 m synthetic city as OBJ, label PNGs rendered from its reality (re-clad facades, people
    and cars void) at known poses, FRAMES.csv with priors 0.8 m and 2° off, one missing image."""
    import semvps
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.citymodel.export import save_obj
    from semvps.citymodel.phone import dynamic_as_void
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    d = tmp_path_factory.mktemp("update_sched")
    city = synthetic.make_city("street", 0, size_m=120)
    obj = save_obj(city.model, d / "city.obj")
    scene = semvps.load_scene(str(obj), CRS)
    street = next(s for s in city.street_axes if s.axis == 0)
    k = Intrinsics.from_fov(100.0, W, H)
    rows = ["image,t_s,E,N,accuracy_m,yaw_deg,yaw_accuracy_deg"]
    with RayCaster(scene) as ground, RayCaster(dynamic_as_void(city.reality)) as rc:
        for i, (along, across, yaw) in enumerate(POSES):
            xy = np.array([along, street.center_m + across])
            z = float(ground_below(ground, xy[None])[0][0]) + 1.5
            Image.fromarray(rc.perspective(Pose((float(xy[0]), float(xy[1]), z), yaw, 0.0, 0.0), k).labels).save(d / f"f{i}.png")
            e, n, _ = scene.to_model(np.array([xy[0], xy[1], z]))
            rows.append(f"f{i}.png,{2 * i},{e + 0.6:.3f},{n - 0.5:.3f},1.5,{yaw + 2.0},3")
    rows.insert(3, f"missing.png,3,{e:.3f},{n:.3f},3,0,5")
    (d / "FRAMES.csv").write_text("\n".join(rows) + "\n")
    return d


def _run(site, tag: str, *extra: str):
    from semvps.cli import app

    out, rep = site / f"{tag}.obj", site / f"{tag}.CHANGES.json"
    r = CliRunner().invoke(app, ["update-model", "--model", str(site / "city.obj"), "--crs", CRS, "--frames",
                                 str(site / "FRAMES.csv"), "--camera", CAM_SPEC, "--palette", "ids", "--out", str(out),
                                 "--report", str(rep), *extra])
    assert r.exit_code == 0, r.output
    return out, json.loads(rep.read_text())


def _decisions(doc: dict) -> dict:
    """CHANGES.json without what differs run to run (timings, the output paths)."""
    return {k: v for k, v in doc.items() if k not in ("timing_s", "outputs")}


def test_scheduler_local_gives_the_serial_result(site):
    serial_obj, serial = _run(site, "serial")
    dask_obj, remote = _run(site, "dask", "--scheduler", "local", "--workers", "2")
    s = serial["summary"]
    print(f"update-model: {s['frames_used']}/{s['frames']} frames used, {s['faces_changed']} faces changed; "
          f"serial {serial['timing_s']}, dask {remote['timing_s']}")
    assert s["faces_changed"] > 0 and s["frames_used"] >= 3, s  # a case with decisions to agree on
    assert [f["index"] for f in remote["frames"]] == list(range(len(POSES) + 1))  # frame order
    missing = next(f for f in remote["frames"] if f["image"].endswith("missing.png"))
    assert not missing["used"] and "unreadable image" in missing["reason"]
    assert _decisions(remote) == _decisions(serial)  # the same changes, evidence, frame records
    # the same written model (its mtllib line names its own MTL)
    assert dask_obj.read_bytes().replace(b"mtllib dask.mtl", b"mtllib serial.mtl") == serial_obj.read_bytes()
    assert dask_obj.with_suffix(".mtl").read_bytes() == serial_obj.with_suffix(".mtl").read_bytes()


def test_scheduler_flags_are_checked(site):
    from semvps.cli import app

    base = ["update-model", "--model", str(site / "city.obj"), "--crs", CRS, "--frames", str(site / "FRAMES.csv"),
            "--camera", CAM_SPEC, "--out", str(site / "x.obj")]
    r = CliRunner().invoke(app, [*base, "--workers", "3"])
    assert r.exit_code == 2 and "--workers is used only with --scheduler" in r.output, r.output
    r = CliRunner().invoke(app, [*base, "--scheduler", "local", "--workers", "0"])
    assert r.exit_code == 2 and "--workers 0" in r.output, r.output
