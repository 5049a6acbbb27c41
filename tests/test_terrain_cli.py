"""The command line of the ground: ``inspect --terrain``, ``synth --bare-mesh``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from semvps.cli import app

sys.path.insert(0, str(Path(__file__).parent))
pytest.importorskip("rasterio")
from test_terrain import CENTRES, box_obj, write_dtm_utm  # noqa: E402


def test_inspect_says_how_the_ground_was_made(tmp_path):
    obj = box_obj(tmp_path / "boxes.obj", CENTRES, unshared=True)
    dtm = tmp_path / "dtm.tif"
    write_dtm_utm(dtm)
    r = CliRunner().invoke(app, ["inspect", str(obj), "--crs", "EPSG:2056", "--json"])
    assert r.exit_code == 0, r.output
    g = json.loads(r.stdout)["ground"]
    assert g["method"] == "tin" and g["buildings"] == 5 and g["bases"] == 5 and "TIN through 5 building bases" in g["description"]
    r = CliRunner().invoke(app, ["inspect", str(obj), "--crs", "EPSG:2056", "--json", "--terrain", str(dtm)])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["ground"]["method"] == "terrain file"
    r = CliRunner().invoke(app, ["inspect", str(obj), "--crs", "EPSG:2056", "--terrain", str(tmp_path / "no.tif")])
    assert r.exit_code == 2 and "no.tif: no such file" in r.output


def test_synth_bare_mesh(tmp_path):
    out = tmp_path / "bare.obj"
    r = CliRunner().invoke(app, ["synth", "--out", str(out), "--scenario", "alley-slope", "--bare-mesh", "--unshared-vertices"])
    assert r.exit_code == 0, r.output
    lines = out.read_text().splitlines()
    assert {ln.split()[0] for ln in lines if ln and not ln.startswith("#")} == {"v", "f"}
    assert not out.with_suffix(".mtl").exists()
    nv = sum(ln.startswith("v ") for ln in lines)
    assert nv == 3 * sum(ln.startswith("f ") for ln in lines)
    r = CliRunner().invoke(app, ["synth", "--out", str(out), "--unshared-vertices"])
    assert r.exit_code == 2 and "--unshared-vertices goes with --bare-mesh" in r.output


def test_terrain_and_height_flags_on_track_update_model_serve(tmp_path):
    """``--terrain`` on track, update-model and serve; track's height flags: one-line errors naming the flag."""
    obj = box_obj(tmp_path / "boxes.obj", CENTRES, unshared=True)
    frames = tmp_path / "FRAMES.csv"
    frames.write_text("image,t_s,E,N\nf.png,0,2684600,1246400\n")
    common = ["--model", str(obj), "--crs", "EPSG:2056", "--frames", str(frames), "--camera", "fov_deg=60"]
    cases = [
        (["track", *common, "--json", str(tmp_path / "o.json"), "--terrain", str(tmp_path / "no.tif")], "no.tif: no such file"),
        (["track", "--model", "synthetic:street-slope:0", "--frames", str(frames), "--camera", "fov_deg=60", "--json",
          str(tmp_path / "o.json"), "--terrain", str(tmp_path / "no.tif")], "synthetic city has its own ground"),
        (["track", *common, "--json", str(tmp_path / "o.json"), "--camera-height-m", "-1"], "--camera-height-m -1"),
        (["track", *common, "--json", str(tmp_path / "o.json"), "--prior-altitude-accuracy-m", "0"],
         "--prior-altitude-accuracy-m must be"),
        (["update-model", *common, "--out", str(tmp_path / "u.obj"), "--terrain", str(tmp_path / "no.tif")],
         "no.tif: no such file"),
        (["serve", "--model", str(obj), "--crs", "EPSG:2056", "--terrain", str(tmp_path / "no.tif")], "no.tif: no such file"),
        (["serve", "--model", "synthetic:street:0", "--terrain", str(obj)], "synthetic city has its own ground"),
    ]
    for args, msg in cases:
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
    # --help lists them where the issue asks for them
    for cmd, flags in (("track", ("--terrain", "--camera-height-m", "--prior-altitude-accuracy-m")), ("update-model", ("--terrain",)),
                       ("serve", ("--terrain",)), ("localize", ("--terrain", "--camera-height-m", "--prior-altitude-accuracy-m")),
                       ("render", ("--terrain",)), ("build", ("--terrain",)), ("inspect", ("--terrain",))):
        out = CliRunner().invoke(app, [cmd, "--help"], terminal_width=200).output
        assert all(f in out for f in flags), (cmd, out)
