"""A new user's first hour (issue 24): the DB's class set with real LoD2, palettes in and out,
inputs that are wrong but look right, pictures and help that say what they show.

Each test names the item of the issue it covers; all run on the shipped real models or on
analytic scenes, in seconds.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from conftest import block_scene, data_path

from semvps.classes import COARSE, FINE, MATERIALS, VOID, convert_labels
from semvps.query import load_query, read_label_image
from semvps.segment import mappings as mp

runner = CliRunner()
ROTTERDAM = data_path("citymodels", "rotterdam_subset.city.json")
STREET_E, STREET_N = 90962.0, 435648.0  # a free street position of the Rotterdam subset (`inspect --streets`)


def cli(*args: str):
    from semvps.cli import app

    return runner.invoke(app, list(args), terminal_width=80)


# --- 1: the DB's class set ------------------------------------------------------------------


@pytest.fixture(scope="module")
def rotterdam_coarse():
    from semvps.api import load_scene

    return load_scene(str(ROTTERDAM), "EPSG:7415", class_set="coarse")


def _small_db(scene, out: Path):
    from semvps.db import Area, PanoramaDB, build_database

    o = np.asarray(scene.origin_m, float)
    x, y = STREET_E - o[0], STREET_N - o[1]
    build_database(scene, Area.box(x - 1.5, y - 1.5, x + 1.5, y + 1.5), out=out, spacing_m=1.0, pano_res_deg=2.0,
                   levels_deg=())
    return PanoramaDB.open(out)


def test_build_default_class_set_is_what_localize_auto_picks_for_lod2(tmp_path):
    """Item 1: `semvps build` with defaults on real LoD2 stores coarse (what localize --class-set auto
    picks with a Cityscapes query), and `db info` says so."""
    out = tmp_path / "r.zarr"
    r = cli("build", str(ROTTERDAM), "--crs", "EPSG:7415", "--bbox", f"{STREET_E - 1},{STREET_N - 1},{STREET_E + 1},{STREET_N + 1}",
            "--pano-res-deg", "2", "--levels-deg", "", "--out", str(out))
    assert r.exit_code == 0, r.output
    assert "class set coarse (auto:" in r.output
    info = cli("db", "info", str(out), "--json")
    assert json.loads(info.stdout)["class_set"] == "coarse"
    assert "coarse: sky, building, vegetation, ground" in cli("db", "info", str(out)).output
    r2 = cli("build", str(ROTTERDAM), "--crs", "EPSG:7415", "--bbox", "1,2,3", "--class-set", "bogus", "--out", str(tmp_path / "x"))
    assert r2.exit_code == 2 and "--class-set bogus" in r2.output


def test_materials_db_serves_a_coarse_search_by_a_merge(tmp_path, rotterdam_coarse):
    """Item 1: a DB in materials serves a coarse scene through the merge LUT (the Localizer accepts
    it); a coarse DB cannot serve materials, and the message names both fixes."""
    from semvps.api import Localizer, load_scene
    from semvps.db.mapped import ClassMappedDB, db_for_class_set
    from semvps.errors import DatabaseError

    sc_m = load_scene(str(ROTTERDAM), "EPSG:7415")
    db = _small_db(sc_m, tmp_path / "m.zarr")
    assert db.class_set == MATERIALS
    with pytest.raises(DatabaseError, match="class set"):
        db.check_scene(rotterdam_coarse)  # the plain DB refuses, as before
    served = db_for_class_set(db, COARSE)
    assert isinstance(served, ClassMappedDB) and served.class_set == COARSE
    raw = db.panoramas(db.positions_local[:3], db.levels[0]["height_px"])
    got = served.panoramas(db.positions_local[:3], db.levels[0]["height_px"])
    assert np.array_equal(got, convert_labels(raw, MATERIALS, COARSE))
    assert set(np.unique(got)) <= set(range(COARSE.n)) | {VOID} and len(np.unique(got)) >= 3
    with Localizer(rotterdam_coarse, db=served, strict_db=False) as loc:  # the engine's own DB check passes
        assert loc.db is served
    coarse_db = _small_db(rotterdam_coarse, tmp_path / "c.zarr")
    with pytest.raises(DatabaseError) as e:
        db_for_class_set(coarse_db, MATERIALS)
    assert "semvps build ... --class-set materials" in str(e.value) and "--class-set coarse" in str(e.value)


# --- 2: regions partly outside the DB -----------------------------------------------------------


def test_split_by_db_reads_what_the_db_holds_and_renders_the_rest(tmp_path, rotterdam_coarse):
    from semvps.db.coverage import DBOrRenderedPanoramas, db_area, db_lattice_pose, describe_db_extent, split_by_db
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import PRESETS, make_candidates
    from semvps.search.panoramas import RenderedPanoramas

    db = _small_db(rotterdam_coarse, tmp_path / "c.zarr")
    o = np.asarray(rotterdam_coarse.origin_m, float)
    prior = Pose((STREET_E - o[0] + 2.0, STREET_N - o[1], 1.5), 30.0, 0.0, 0.0)  # the DB's box is 3 m wide
    preset = PRESETS["tiny"].with_(radius_m=4.0, spacing_m=1.0)
    with RayCaster(rotterdam_coarse) as rc:
        rendered = make_candidates(rc, db_lattice_pose(db, prior), preset)
        cov = split_by_db(db, rendered)
        assert cov.n_covered == len(db.positions_local) and cov.n_uncovered > 0
        assert cov.n_covered + cov.n_uncovered <= len(rendered.positions_m)
        assert np.array_equal(np.sort(db.index_of(cov.covered.positions_m)), np.arange(len(db.positions_local)))
        x0, y0, x1, y1 = db_area(db).bounds()
        u = cov.uncovered.positions_m
        assert not np.any((u[:, 0] >= x0) & (u[:, 0] <= x1) & (u[:, 1] >= y0) & (u[:, 1] <= y1))
        merged = cov.merged()
        assert len(merged.positions_m) == cov.n_covered + cov.n_uncovered
        h = db.levels[0]["height_px"]
        src = DBOrRenderedPanoramas(db, RenderedPanoramas(rc))
        pick = np.concatenate([merged.positions_m[:1], merged.positions_m[-1:]])
        got = src.panoramas(pick, h)
        assert np.array_equal(got[0], db.panoramas(pick[:1], h)[0])
        assert np.array_equal(got[1], rc.panorama(pick[1], h).labels)
    assert f"E {STREET_E - 1.0:.1f}" in describe_db_extent(db)
    assert cov.to_json()["rendered_positions"] == cov.n_uncovered


# --- 3: CRS typos -------------------------------------------------------------------------------


def test_crs_typo_is_a_one_line_error_naming_the_flag(tmp_path):
    from semvps.errors import GeoError
    from semvps.geo import validate_crs

    assert validate_crs("epsg:28992") == "EPSG:28992" and validate_crs("local") == "local"
    for bad in ("EPSG:28991x", "EPSG:999999", "28992", "EPSG 28992", "+proj=foo"):
        with pytest.raises(GeoError, match="--crs"):
            validate_crs(bad)
    r = cli("render", str(ROTTERDAM), "--crs", "EPSG:28991x", "--position", f"{STREET_E},{STREET_N}", "--out", str(tmp_path / "x.png"))
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --crs 'EPSG:28991x'"), r.output
    assert not (tmp_path / "x.png").exists()
    for cmd in (["serve", "--model", "synthetic:street:0"], ["inspect", str(ROTTERDAM)]):
        r = cli(*cmd, "--crs", "EPSG:28991x")
        assert r.exit_code == 2 and r.output.startswith("error: --crs 'EPSG:28991x'"), (cmd, r.output)


# --- 4: far from every building -----------------------------------------------------------------


def test_distance_to_buildings_and_their_extent_are_analytic():
    from semvps.db.coverage import buildings_extent, distance_to_buildings_m, far_from_buildings_reason

    sc = block_scene()  # one 10 x 10 x 20 m building at x, y in [0, 10] on a 200 m ground
    d = distance_to_buildings_m(sc, np.array([[20.0, 5.0], [5.0, 60.0], [-30.0, -30.0], [5.0, 5.0]]))
    assert d[0] == pytest.approx(10.0, abs=0.51) and d[1] == pytest.approx(50.0, abs=0.51)
    assert d[2] == pytest.approx(np.hypot(30, 30), abs=0.51) and d[3] == pytest.approx(5.0, abs=0.51)
    assert buildings_extent(sc, 50.0).bounds() == pytest.approx((-50.0, -50.0, 60.0, 60.0), abs=0.01)  # not the 200 m ground
    assert far_from_buildings_reason(sc, (20.0, 5.0), "the prior") == ""
    why = far_from_buildings_reason(sc, (5.0, 80.0), "the prior")
    assert "farther than 50 m" in why and "70 m away" in why


# --- 5: a guessed camera ------------------------------------------------------------------------


def test_a_guessed_camera_is_flagged(tmp_path):
    p = tmp_path / "q.png"
    Image.fromarray(np.zeros((30, 40), np.uint8)).save(p)
    q = load_query(p)
    assert q.camera_guessed and any(w.startswith("camera guessed") for w in q.warnings)
    q2 = load_query(p, camera_spec="fov_deg=70")
    assert not q2.camera_guessed and not any("camera guessed" in w for w in q2.warnings)


# --- 6: palettes in -----------------------------------------------------------------------------


def _cityscapes_street() -> np.ndarray:
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[:8] = (70, 130, 180)  # Cityscapes sky
    rgb[8:14] = (70, 70, 70)  # building
    rgb[14:16] = (107, 142, 35)  # vegetation
    rgb[16:] = (128, 64, 128)  # road
    rgb[10, 5] = (220, 20, 60)  # a person: void
    return rgb


@pytest.mark.parametrize("cs", [MATERIALS, COARSE, FINE], ids=lambda c: c.name)
def test_auto_reads_cityscapes_sky_as_sky_in_every_class_set(tmp_path, cs):
    p = tmp_path / "cs.png"
    Image.fromarray(_cityscapes_street()).save(p)
    li = read_label_image(p, class_set=cs)
    assert li.source.startswith("rgb:cityscapes")
    assert np.all(li.labels[:8] == cs.id("sky")) and li.labels[10, 5] == VOID
    assert not li.warnings


@pytest.mark.parametrize("src", ["paper", "coarse", "fine", "cityscapes", "ade20k"])
@pytest.mark.parametrize("cs", [MATERIALS, COARSE], ids=lambda c: c.name)
def test_auto_recognises_each_palette_whichever_class_set(tmp_path, src, cs):
    """Every palette `render --palette` writes is read back by auto in any class set: the same
    labels as converting the rendered ids (up to the merges the data set implies)."""
    src_set = {"paper": MATERIALS, "coarse": COARSE, "fine": FINE}.get(src, MATERIALS)
    ids = np.repeat(np.array([*range(src_set.n), VOID], np.uint8)[None], 3, 0)
    p = tmp_path / "x.png"
    Image.fromarray(mp.colorize(ids, "materials" if src in ("paper", "coarse", "fine") else src, src_set)).save(p)
    li = read_label_image(p, class_set=cs)
    want = convert_labels(ids, src_set, cs)
    if src in ("cityscapes", "ade20k"):  # every facade material is "building" (ADE20K keeps windows: glass)
        want = convert_labels(convert_labels(ids, src_set, COARSE), COARSE, cs)
        if src == "ade20k" and cs == MATERIALS:
            want[ids == MATERIALS.id("glass")] = MATERIALS.id("glass")
    assert np.array_equal(li.labels, want), (li.source, li.labels[0], want[0])


KEYWORD = re.compile(r"\b[a-z][a-z0-9_]*=('|True\b|False\b|None\b)")


def test_cli_messages_name_flags_not_python_keywords(tmp_path):
    """Item 6: what the CLI prints names its flags (`--unknown void`), never `unknown='void'`."""
    from semvps.cli import cli_words

    rgb = _cityscapes_street()
    rgb[0, 0] = (1, 2, 3)  # a colour no palette has
    q = tmp_path / "q.png"
    Image.fromarray(rgb).save(q)
    args = ["localize", "--model", str(ROTTERDAM), "--crs", "EPSG:7415", "--query", str(q), "--camera", "fov_deg=120",
            "--prior-position", f"{STREET_E},{STREET_N}", "--json", str(tmp_path / "o.json")]
    r = cli(*args)
    assert r.exit_code == 2 and "--unknown void" in r.output and not KEYWORD.search(r.output), r.output
    grey = tmp_path / "g.png"
    Image.fromarray(np.full((10, 10, 3), 200, np.uint8)).save(grey)
    r = cli(*args[:6], str(grey), *args[7:], "--palette", "ids")
    assert r.exit_code == 2 and "--palette auto" in r.output and not KEYWORD.search(r.output), r.output
    # every message of the input readers, as the CLI prints it
    root = Path(__file__).resolve().parents[1] / "src" / "semvps"
    found = 0
    for f in ("query.py", "segment/mappings.py", "geo.py", "db/mapped.py", "citymodel/load.py"):
        for lit in re.findall(r"\"([^\"\n]*[a-z_]='[^\"\n]*)\"", (root / f).read_text()):
            found += 1
            assert not KEYWORD.search(cli_words(lit)), (f, lit, cli_words(lit))
    assert found >= 4


# --- 7: palettes out ----------------------------------------------------------------------------


@pytest.mark.parametrize("palette", ["cityscapes", "ade20k", "materials", "coarse", "ids"])
def test_render_writes_the_palette_a_segmenter_would(tmp_path, palette):
    pos = ["--position", f"{STREET_E},{STREET_N}", "--yaw-deg", "30", "--camera", "fov_deg=120,width=160,height=120"]
    ids = tmp_path / "ids.png"
    assert cli("render", str(ROTTERDAM), "--crs", "EPSG:7415", *pos, "--class-set", "coarse", "--palette", "ids",
               "--out", str(ids)).exit_code == 0
    truth = np.asarray(Image.open(ids))
    out = tmp_path / f"{palette}.png"
    r = cli("render", str(ROTTERDAM), "--crs", "EPSG:7415", *pos, "--class-set", "coarse", "--palette", palette, "--out", str(out))
    assert r.exit_code == 0 and f"palette {palette}" in " ".join(r.output.split())  # wrapped at 80 columns
    li = read_label_image(out, class_set=COARSE)
    assert np.array_equal(li.labels, truth)
    if palette == "cityscapes":
        cols = {tuple(c) for c in np.asarray(Image.open(out)).reshape(-1, 3).tolist()}
        assert (70, 130, 180) in cols and cols <= set(map(tuple, mp.cityscapes_labels().colors_rgb)) | {(0, 0, 0)}
    assert len(np.unique(truth)) >= 3
    bad = cli("render", str(ROTTERDAM), "--crs", "EPSG:7415", *pos, "--palette", "viridis", "--out", str(out))
    assert bad.exit_code == 2 and "--palette viridis" in bad.output


# --- 10: progress, help, streets ----------------------------------------------------------------


def test_progress_bar_names_what_it_counts():
    from semvps import cli as c

    assert c.SEARCH_UNITS == {"fast": "cascade levels", "exact": "positions"}
    c.console.begin_capture()
    with c.progress_bar("fast search", c.SEARCH_UNITS["fast"]) as upd:
        upd(2, 4)
    text = c.console.end_capture()
    assert "2/4 cascade levels" in text and "positions" not in text


@pytest.mark.parametrize("cmd", ["localize", "render", "build", "inspect", "serve", "evaluate", "track", "update-model", "demo"])
def test_help_is_readable_at_80_columns(cmd):
    r = cli(cmd, "--help")
    assert r.exit_code == 0
    lines = r.output.splitlines()
    assert all(len(ln) <= 80 for ln in lines), [ln for ln in lines if len(ln) > 80]
    assert "…" not in r.output
    if cmd == "localize":
        assert "--prior-yaw-accuracy-deg" in r.output


def test_inspect_streets_prints_free_street_positions():
    from semvps.api import load_scene
    from semvps.db.coverage import distance_to_buildings_m
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    r = cli("inspect", str(ROTTERDAM), "--crs", "EPSG:7415", "--streets", "3")
    assert r.exit_code == 0, r.output
    found = [tuple(map(float, m)) for m in re.findall(r"--position ([\d.]+),([\d.]+),([-\d.]+)", r.output)]
    assert len(found) == 3
    sc = load_scene(str(ROTTERDAM), "EPSG:7415")
    o = np.asarray(sc.origin_m, float)
    xy = np.array([(e - o[0], n - o[1]) for e, n, _ in found])
    d = distance_to_buildings_m(sc, xy)
    assert np.all((d >= 1.5) & (d <= 30.0))
    with RayCaster(sc) as rc:
        zg, ok = ground_below(rc, xy)
        assert ok.all()
        up = rc.cast(np.c_[xy, zg + 1.5], np.tile([0.0, 0.0, 1.0], (len(xy), 1)))  # open sky above: not under a roof
        assert np.all(up.prim < 0)


# --- 11: the pictures ---------------------------------------------------------------------------


def test_heatmap_and_map_share_colour_map_axes_circles_and_legend():
    import matplotlib.pyplot as plt

    from semvps import viz
    from semvps.frames import Pose

    sc = block_scene()
    g = np.array([(i, j) for i in range(-6, 7) for j in range(-6, 7)])
    vals = np.exp(-((g[:, 0] - 2) ** 2 + (g[:, 1] + 1) ** 2) / 4.0)
    prior = Pose((20.0, -20.0, 1.5), 0.0, 0, 0)
    est, truth = Pose((22.1, -21.0, 1.5), 10.0, 0, 0), Pose((22.0, -21.0, 1.5), 12.0, 0, 0)
    pos = np.c_[g + np.array([20.0, -20.0]), np.full(len(g), 1.5)]
    hm = viz.heatmap_figure(g, 1.0, vals, truth_offset_m=(2.0, -1.0), estimate_offset_m=(2.1, -1.0), accuracy_m=1.5, radius_m=6.0)
    mp_ = viz.map_figure(sc, prior=prior, estimate=est, truth=truth, radius_m=6.0, positions_m=pos, values=vals, accuracy_m=1.5)
    axes = {"heatmap": hm.axes[0], "map": mp_.axes[0]}
    cmaps = {k: {a.get_cmap().name for a in ax.images + ax.collections if getattr(a, "get_array", lambda: None)() is not None
                 and hasattr(a, "get_cmap")} for k, ax in axes.items()}
    assert cmaps["heatmap"] == cmaps["map"] == {viz.LIKELIHOOD_CMAP}
    for k, ax in axes.items():
        assert ax.get_xlabel() == viz.AXIS_X_LABEL and ax.get_ylabel() == viz.AXIS_Y_LABEL, k
        texts = [t.get_text() for t in ax.get_legend().get_texts()]
        for want in ("prior", "estimate", "truth", "search region (6.0 m)", "68 % radius of the estimate (1.5 m)"):
            assert any(t.startswith(want) for t in texts), (k, want, texts)
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        t = next(v for n, v in lines.items() if n.startswith("truth"))
        e = next(v for n, v in lines.items() if n.startswith("estimate"))
        assert t.get_zorder() > e.get_zorder(), k  # the truth is drawn above the estimate
        circ = [p for p in ax.patches if p.get_label().startswith("68 %")]
        assert len(circ) == 1 and circ[0].get_radius() == pytest.approx(1.5)
        marks = [*ax.lines, *ax.patches, *ax.collections]
        assert marks and all(a.get_label() in texts for a in marks), (k, [a.get_label() for a in marks], texts)  # a legend for every mark
    assert "buildings (roofs)" in [t.get_text() for t in axes["map"].get_legend().get_texts()]
    # the estimate lies in the same place, metres from the prior, in both
    me = next(ln for ln in axes["map"].get_lines() if ln.get_label() == "estimate").get_xydata()[0]
    he = next(ln for ln in axes["heatmap"].get_lines() if ln.get_label().startswith("estimate")).get_xydata()[0]
    assert me == pytest.approx(he, abs=1e-9)
    plt.close("all")


# --- the goal: a DB built with the defaults serves localize --db on real LoD2 with a Cityscapes query


def test_default_db_serves_a_cityscapes_query_on_rotterdam(tmp_path):
    """Before: build wrote materials, auto picked coarse, and localize --db stopped on the class
    set mismatch. Now the defaults agree and the answer is the rendered pose."""
    db, q, out = tmp_path / "r.zarr", tmp_path / "q.png", tmp_path / "out.json"
    m = ["--crs", "EPSG:7415"]
    r = cli("build", str(ROTTERDAM), *m, "--bbox", f"{STREET_E - 2},{STREET_N - 2},{STREET_E + 2},{STREET_N + 2}", "--out", str(db))
    assert r.exit_code == 0, r.output
    cam = ["--camera", "fov_deg=120,width=320,height=240"]
    r = cli("render", str(ROTTERDAM), *m, "--position", f"{STREET_E},{STREET_N}", "--yaw-deg", "30", *cam, "--palette", "cityscapes",
            "--out", str(q))
    assert r.exit_code == 0, r.output
    r = cli("localize", "--model", str(ROTTERDAM), *m, "--query", str(q), *cam, "--prior-position", f"{STREET_E + 1.2},{STREET_N - 0.9}",
            "--prior-yaw-deg", "36", "--prior-accuracy-m", "2", "--prior-yaw-accuracy-deg", "5", "--db", str(db), "--json", str(out))
    assert r.exit_code == 0, r.output
    assert "class set coarse (auto:" in r.output and "cascade levels" in r.output
    d = json.loads(out.read_text())
    assert d["class_set"] == "coarse" and d["status"] in ("ok", "low_confidence")
    e, n = d["pose"]["position_model"][:2]
    assert np.hypot(e - STREET_E, n - STREET_N) < 1.0 and abs(d["pose"]["yaw_deg"] - 30.0) < 3.0, d["pose"]
