"""The CLI contract: demo / render / localize / synth, JSON fields, one-line errors with exit code 2."""

import json

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from semvps.classes import MATERIALS
from semvps.cli import app

runner = CliRunner()


def run(*args):
    r = runner.invoke(app, [str(a) for a in args], catch_exceptions=False)
    return r


def test_demo_small(tmp_path):
    r = run("demo", "--preset", "tiny", "--out", tmp_path / "d", "--seed", "3")
    assert r.exit_code == 0, r.output
    assert "estimate" in r.output and "err (m)" in r.output
    data = json.loads((tmp_path / "d" / "result.json").read_text())
    for k in ("match", "heatmap", "map", "query"):
        assert (tmp_path / "d" / f"{k}.png").stat().st_size > 1000
    assert set(data["estimate"]["pose"]) >= {"lat", "lon", "h", "yaw_deg", "pitch_deg", "roll_deg", "position_model", "crs"}
    assert 22.2 < data["estimate"]["pose"]["lat"] < 22.4  # synthetic cities sit in Hong Kong (EPSG:2326)


def test_render_then_localize_roundtrip(tmp_path):
    """Render a query from the model with the CLI, localize it with the CLI: the pose comes back."""
    from semvps.citymodel import synthetic
    from semvps.geo import GeoFrame

    city = synthetic.make_city("street", 2)
    xy = city.sample_street_position(np.random.default_rng(1), margin_m=4.0)
    e, n = city.model.to_model(np.array([xy[0], xy[1], 0.0]))[:2]
    q = tmp_path / "q.png"
    r = run("render", "synthetic:street:2", "--position", f"{e},{n}", "--yaw-deg", "40",
            "--camera", "fov_deg=120,width=400,height=300", "--out", q)
    assert r.exit_code == 0, r.output
    rgb = np.asarray(Image.open(q))
    assert rgb.shape == (300, 400, 3)
    out = tmp_path / "r.json"
    r = run("localize", "--model", "synthetic:street:2", "--query", q, "--prior-position", f"{e + 1.0},{n - 1.0}",
            "--prior-yaw-deg", "44", "--preset", "tiny", "--json", out, "--plots", tmp_path / "plots")
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    # the truth is a grid pose; sub-grid refinement may move it by a few centimetres / tenths of a degree
    assert d["pose"]["position_model"][0] == pytest.approx(e, abs=0.2)
    assert d["pose"]["position_model"][1] == pytest.approx(n, abs=0.2)
    assert d["pose"]["yaw_deg"] == pytest.approx(40.0, abs=0.5)
    assert d["status"] != "failed" and d["candidates_evaluated"] > 0 and d["timing_s"]["total_s"] > 0
    assert d["horizontal_accuracy_m"] > 0 and d["yaw_accuracy_deg"] > 0 and d["scorer"] == "fast"
    lat, lon, _ = GeoFrame(city.model.crs, tuple(city.model.origin_m)).latlon_from_local(np.array([xy[0], xy[1], 0.0]))
    assert d["pose"]["lat"] == pytest.approx(lat, abs=3e-6) and d["pose"]["lon"] == pytest.approx(lon, abs=3e-6)
    assert (tmp_path / "plots" / "heatmap.png").exists()


@pytest.fixture
def query_png(tmp_path):
    p = tmp_path / "q.png"
    Image.fromarray(MATERIALS.colorize(np.full((30, 40), 1, np.uint8))).save(p)
    return p


@pytest.mark.parametrize(
    "args, message",
    [
        (["demo", "--preset", "nope"], "--preset nope: unknown"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "836000,818500",
          "--prior-accuracy-m", "0", "--json", "{t}/o.json"], "--prior-accuracy-m must be a finite number > 0 m"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "836000,818500",
          "--prior-accuracy-m", "nan", "--json", "{t}/o.json"], "--prior-accuracy-m"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "836000,818500",
          "--prior-accuracy-m", "20000", "--json", "{t}/o.json"], "--prior-accuracy-m = 20000 m is absurd"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "836000,818500",
          "--prior-yaw-accuracy-deg", "-3", "--json", "{t}/o.json"], "--prior-yaw-accuracy-deg"),
        (["demo", "--scenario", "desert"], "desert"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "1e7,1e7",
          "--prior-yaw-deg", "0", "--json", "{t}/o.json"], "outside the scene"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "836000,818500",
          "--prior-yaw-deg", "nan", "--json", "{t}/o.json"], "--prior-yaw-deg"),
        (["localize", "--model", "synthetic:street:0", "--query", "{q}", "--prior-position", "836000,818500",
          "--prior-yaw-deg", "0", "--camera", "fov_deg=120,width=100,height=100", "--json", "{t}/o.json"], "100x100"),
        (["localize", "--model", "synthetic:street:0", "--query", "{bad}", "--prior-position", "836000,818500",
          "--prior-yaw-deg", "0", "--json", "{t}/o.json"], "(7, 7, 7)"),
        (["localize", "--model", "missing.obj", "--query", "{q}", "--prior-position", "1,2",
          "--prior-yaw-deg", "0", "--json", "{t}/o.json"], "missing.obj"),
        (["render", "synthetic:street:0", "--position", "a,b", "--out", "{t}/x.png"], "--position"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, tmp_path, query_png):
    bad = tmp_path / "bad.png"
    img = MATERIALS.colorize(np.full((30, 40), 1, np.uint8))
    img[:5, :5] = 7
    Image.fromarray(img).save(bad)
    args = [a.format(q=query_png, t=tmp_path, bad=bad) for a in args]
    r = runner.invoke(app, args)
    assert r.exit_code == 2, r.output
    assert message in r.output, r.output
    assert "Traceback" not in r.output


def test_synth_obj_then_localize_from_file(tmp_path):
    """`semvps synth` writes OBJ+MTL (materials = class names); `localize --model city.obj --crs` finds the pose."""
    from semvps.citymodel import synthetic

    obj = tmp_path / "city.obj"
    r = run("synth", "--out", obj, "--scenario", "street", "--seed", "2")
    assert r.exit_code == 0, r.output
    r = run("inspect", obj, "--crs", "EPSG:2326", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    city = synthetic.make_city("street", 2)
    assert rep["triangles"] == city.model.n_faces
    assert 22.2 < rep["centre_wgs84"][0] < 22.4 and 114.0 < rep["centre_wgs84"][1] < 114.3
    want = city.model.area_per_class_m2()
    for name in ("stone", "glass", "metal"):
        assert rep["area_per_class_m2"][name] == pytest.approx(want[name], rel=1e-6)
    xy = city.sample_street_position(np.random.default_rng(4), margin_m=4.0)
    e, n = city.model.to_model(np.array([xy[0], xy[1], 0.0]))[:2]
    q = tmp_path / "q.png"
    assert run("render", obj, "--crs", "EPSG:2326", "--position", f"{e},{n}", "--yaw-deg", "-100", "--out", q).exit_code == 0
    out = tmp_path / "r.json"
    r = run("localize", "--model", obj, "--crs", "EPSG:2326", "--query", q, "--prior-position", f"{e - 1.0},{n}",
            "--prior-yaw-deg", "-96", "--preset", "tiny", "--json", out)
    assert r.exit_code == 0, r.output
    d = json.loads(out.read_text())
    assert d["pose"]["position_model"][:2] == pytest.approx([e, n], abs=0.2)
    assert d["pose"]["yaw_deg"] == pytest.approx(-100.0, abs=0.5)
    assert d["pose"]["crs"] == "EPSG:2326"


def test_inspect_without_crs_is_a_clear_error(tmp_path):
    from conftest import data_path

    r = runner.invoke(app, ["inspect", str(data_path("citymodels", "rotterdam_subset.city.json"))])
    assert r.exit_code == 2 and "no CRS" in r.output


def test_build_db_then_localize_with_db(tmp_path):
    """`semvps build` a small DB, then `localize --db` reads candidates and panoramas from it
    and returns the pose that rendering on demand returns."""
    from semvps.citymodel import synthetic

    city = synthetic.make_city("street", 2)
    xy = city.sample_street_position(np.random.default_rng(1), margin_m=4.0)
    e, n = (round(float(v)) for v in city.model.to_model(np.array([xy[0], xy[1], 0.0]))[:2])
    db = tmp_path / "db.zarr"
    r = run("build", "synthetic:street:2", "--bbox", f"{e - 3},{n - 3},{e + 3},{n + 3}", "--spacing-m", "1", "--out", db)
    assert r.exit_code == 0, r.output
    assert run("db", "verify", db).exit_code == 0
    q = tmp_path / "q.png"
    assert run("render", "synthetic:street:2", "--position", f"{e},{n}", "--yaw-deg", "75", "--out", q).exit_code == 0
    outs = []
    for extra in (["--db", db], []):
        o = tmp_path / f"r{len(outs)}.json"
        r = run("localize", "--model", "synthetic:street:2", "--query", q, "--prior-position", f"{e + 1},{n}",
                "--prior-yaw-deg", "71", "--preset", "tiny", "--json", o, *extra)
        assert r.exit_code == 0, r.output
        outs.append(json.loads(o.read_text()))
    a, b = outs
    assert a["pose"]["position_model"][:2] == pytest.approx([e, n], abs=0.2)
    assert a["pose"]["position_model"] == pytest.approx(b["pose"]["position_model"], abs=1e-6)
    assert a["pose"]["yaw_deg"] == pytest.approx(b["pose"]["yaw_deg"], abs=1e-6)


def test_errors_name_flags_as_typed(tmp_path):
    """The library names its parameters (crs=...); the CLI says which flag to pass."""
    r = runner.invoke(app, ["synth", "--out", str(tmp_path / "c.obj")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["inspect", str(tmp_path / "c.obj")])
    assert r.exit_code == 2 and "pass --crs EPSG:N" in r.output and "crs='" not in r.output, r.output
    from semvps.search.candidates import get_preset

    assert f"{get_preset('demo').name!r}" == "'demo'"  # never "<PresetName.DEMO: 'demo'>"
