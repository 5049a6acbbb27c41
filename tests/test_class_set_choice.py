"""Which class set a model / query pair is matched in (issue 13 item 3): the ``auto`` rule
(:func:`semvps.classcompat.choose_class_set`) on real models and queries, ``--class-set`` on
the command line, the per-set Table I shipped as data, and the errors.

Real data: the Zurich and Rotterdam LoD2 CityJSON models and the CityGML 1.0 sample with its
material-named textures (tests/data/SOURCES.md); the queries are rendered from the models and
written as a generic segmenter writes them (Cityscapes colours) or in a class set's palette."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

import semvps
from semvps.api import choose_class_set
from semvps.camera import Intrinsics
from semvps.citymodel.load import load_model
from semvps.classcompat import ClassCompatibilityError, choose_class_set as choose_raw, choose_for_scene
from semvps.classes import COARSE, FINE, MATERIALS, VOID
from semvps.cli import app
from semvps.likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood, params_for_class_set, shipped_params_path
from semvps.localize import LocalizeError
from semvps.render import RayCaster

from conftest import data_path
from test_real_models_localize import CAMERA, QUERY_K, densest_cluster, street_pose, write_cityscapes_png

runner = CliRunner()


@pytest.fixture(scope="module")
def zurich_view(zurich, tmp_path_factory):
    """(truth pose, Cityscapes PNG, paper-palette PNG) of a street view of the Zurich model."""
    d = tmp_path_factory.mktemp("zurich")
    with RayCaster(zurich) as rc:
        truth = street_pose(rc, *densest_cluster(zurich))
        labels = rc.perspective(truth, QUERY_K).labels
    cs_png = write_cityscapes_png(d / "cityscapes.png", labels)
    paper_png = d / "paper.png"
    Image.fromarray(MATERIALS.colorize(labels)).save(paper_png)
    return truth, cs_png, paper_png


# ----------------------------------------------------------------------------- the auto rule on real inputs


@pytest.mark.parametrize("which", ["zurich", "rotterdam"])
def test_lod2_model_with_a_cityscapes_query_is_coarse(request, tmp_path, which):
    scene = request.getfixturevalue(which)
    area = dict(zip(MATERIALS.names, semvps.classcompat.model_class_area_m2(scene)))
    assert area["stone"] > 100 and area["glass"] == area["metal"] == 0  # LoD2: walls, no facade materials
    with RayCaster(scene) as rc:
        labels = rc.perspective(street_pose(rc, *densest_cluster(scene)), QUERY_K).labels
    q = semvps.load_query(write_cityscapes_png(tmp_path / "q.png", labels), palette="cityscapes", camera=CAMERA)
    assert MATERIALS.id("glass") not in q.producible_classes  # Cityscapes has no window class
    c = choose_class_set(scene, q)
    assert c.name == "coarse" and c.class_set == COARSE
    assert c.model_facades == ("stone",) and c.query_facades == ("stone",)
    assert "1 facade class" in c.reason and "cannot tell facade materials apart" in c.reason


def test_lod2_model_with_a_paper_palette_query_stays_materials(zurich, zurich_view):
    """The paper's palette can say glass: the query could tell facade materials apart."""
    q = semvps.load_query(zurich_view[2], palette="materials", camera=CAMERA)
    assert q.producible_classes is None
    c = choose_class_set(zurich, q)
    assert c.name == "materials" and "the query can tell facade materials apart (glass, stone)" in c.reason


@pytest.mark.parametrize("palette", ["materials", "cityscapes"])
def test_synthetic_material_model_stays_materials(tmp_path, palette):
    """A model whose facades carry stone, glass and metal is matched in the paper's set, whatever the query."""
    from semvps.citymodel.synthetic import make_city

    city = make_city("street", 0)
    rng = np.random.default_rng(5)
    xy = city.sample_street_position(rng, margin_m=2.0)
    with RayCaster(city.model) as rc:
        labels = rc.perspective(semvps.frames.Pose((float(xy[0]), float(xy[1]), 1.5), 30.0, 0.0, 0.0), QUERY_K).labels
    png = tmp_path / "q.png"
    if palette == "materials":
        Image.fromarray(MATERIALS.colorize(labels)).save(png)
    else:
        write_cityscapes_png(png, labels)
    q = semvps.load_query(png, palette=palette, camera=CAMERA)
    c = choose_class_set(city.model, q)
    assert c.name == "materials"
    assert set(c.model_facades) == {"stone", "glass", "metal"} and "3 facade classes" in c.reason


def test_fine_needs_fine_materials_on_both_sides():
    """The CityGML sample's textures are named Concrete..., Wood..., Brick...: the fine rules give
    those classes; a query in the fine palette that shows concrete picks fine, a Cityscapes one cannot."""
    m = load_model(data_path("citymodels", "georesearch_lod3", "geoRES_testdata.xml"), class_set=FINE).scene
    area = dict(zip(FINE.names, semvps.classcompat.model_class_area_m2(m)))
    assert area["concrete"] > 100 and area["wood"] > 1
    q = np.full((30, 40), FINE.id("sky"), np.uint8)
    q[10:] = FINE.id("concrete")
    q[20:] = FINE.id("others")
    c = choose_for_scene(m, FINE, None, q)
    assert c.name == "fine" and "concrete" in c.reason
    from semvps.segment.mappings import cityscapes_mapping

    generic = sorted(cityscapes_mapping(FINE).output_classes(FINE))
    c2 = choose_for_scene(m, FINE, generic, np.where(q == FINE.id("concrete"), FINE.id("stone"), q).astype(np.uint8))
    assert c2.name == "materials"
    # the same model in the paper's set (concrete is stone there): no fine class to match on
    m6 = load_model(data_path("citymodels", "georesearch_lod3", "geoRES_testdata.xml")).scene
    assert choose_for_scene(m6, MATERIALS, None, np.zeros((4, 4), np.uint8)).name == "materials"


def test_a_coarse_labelled_model_stays_coarse(zurich):
    cz = semvps.load_scene(str(data_path("citymodels", "zurich_subset_lod2.city.json")), class_set="coarse")
    assert cz.class_set == COARSE
    c = choose_raw(COARSE, semvps.classcompat.model_class_area_m2(cz), MATERIALS, None)
    assert c.name == "coarse" and "nothing finer" in c.reason


def test_choosing_is_cheap(zurich):
    q = np.random.default_rng(0).integers(0, 6, (750, 1000)).astype(np.uint8)
    choose_for_scene(zurich, MATERIALS, None, q)  # the model's areas are computed once, then cached
    best = 1.0
    for _ in range(5):
        t = time.perf_counter()
        choose_for_scene(zurich, MATERIALS, (0, 1, 3, 4, 5), q)
        best = min(best, time.perf_counter() - t)
    assert best < 5e-3


# ----------------------------------------------------------------------------- explicit sets, conversions, errors


def test_unknown_class_set_is_a_clear_error(tmp_path, zurich_view):
    with pytest.raises(KeyError, match=r"unknown class set 'nope' \(known: materials, skyline, coarse, fine\)"):
        semvps.load_scene("synthetic:street:0", class_set="nope")
    with pytest.raises(KeyError, match="unknown class set 'nope'"):
        semvps.load_query(zurich_view[1], palette="cityscapes", class_set="nope")
    r = runner.invoke(app, ["localize", "--model", "synthetic:street:0", "--query", str(zurich_view[1]), "--prior-position",
                            "836000,818500", "--json", str(tmp_path / "o.json"), "--class-set", "nope"])
    assert r.exit_code == 2
    assert "--class-set nope: unknown class set 'nope' (known: materials, skyline, coarse, fine) or auto" in " ".join(r.output.split())


def test_synthetic_scene_in_coarse_keeps_roofs_building():
    """Relabelled into coarse, a synthetic city's roofs (paper class others or stone) are building, its ground ground."""
    m = semvps.load_scene("synthetic:street:0")
    c = semvps.load_scene("synthetic:street:0", class_set="coarse")
    assert c.class_set == COARSE and np.array_equal(c.vertices_m, m.vertices_m)
    from semvps.citymodel.synthetic import GROUND_ID, is_building_id

    b = is_building_id(m.face_object)
    assert (m.face_class[b] == MATERIALS.id("others")).any()  # roofs / doors in the paper's set
    assert set(np.unique(c.face_class[b]).tolist()) == {COARSE.id("building")}
    assert set(np.unique(c.face_class[m.face_object == GROUND_ID]).tolist()) == {COARSE.id("ground")}


def test_query_in_another_class_set_is_converted_by_the_localizer(zurich, zurich_view):
    """A coarse-set query against the paper-set Zurich model: matched in the model's set (building -> stone)."""
    truth, cs_png, _ = zurich_view
    q = semvps.load_query(cs_png, palette="cityscapes", camera=CAMERA, class_set="coarse")
    assert q.class_set == COARSE and set(np.unique(q.labels).tolist()) <= {0, 1, 3, VOID}
    with semvps.Localizer(zurich) as loc:
        prior = semvps.Prior(position_model=tuple(zurich.to_model(np.asarray(truth.position_m))), yaw_deg=truth.yaw_deg,
                             accuracy_m=3.0, yaw_accuracy_deg=5.0)
        res = loc.localize(q, prior, semvps.CONFIGS["tiny"])
    assert res.class_set == "materials" and res.classes_used == ["sky", "stone", "others"]
    assert res.to_json()["class_set"] == "materials"


def test_nothing_in_common_but_sky_in_coarse_is_an_error_before_any_search(rotterdam):
    rc = semvps.api.scene_in_class_set(rotterdam, COARSE)
    labels = np.full((60, 80), COARSE.id("vegetation"), np.uint8)
    labels[:25] = COARSE.id("sky")
    loc = semvps.Localizer(rc)

    def no_search(done, total):  # every search reports its progress (the cascade after each level)
        pytest.fail("searched although nothing can be matched")

    c = (rc.bounds_m()[0] + rc.bounds_m()[1]) / 2
    prior = semvps.Prior(position_model=tuple(rc.to_model(c)[:2]), yaw_deg=0.0, accuracy_m=3.0, yaw_accuracy_deg=8.0)
    q = semvps.query.Query(labels, Intrinsics.from_fov(100.0, 80, 60), class_set=COARSE)
    with pytest.raises(LocalizeError, match="no class in common except sky") as e:
        loc.localize(q, prior, semvps.CONFIGS["tiny"], progress=no_search)
    assert "'coarse'" in str(e.value) and "vegetation" in str(e.value)
    assert issubclass(ClassCompatibilityError, ValueError)
    loc.close()


# ----------------------------------------------------------------------------- Table I per class set


def test_shipped_params_per_class_set():
    assert params_for_class_set("materials") is PAPER_TABLE_I
    assert params_for_class_set(FINE) is PAPER_TABLE_I  # the synthetic cities carry no fine-only material to fit on
    # coarse: the fit loses to Table I on LoD2 street queries (README), so it is shipped as an option, not the default
    assert not shipped_params_path("coarse").exists() and params_for_class_set("coarse") is PAPER_TABLE_I
    path = shipped_params_path("coarse_fitted")
    d = json.loads(path.read_text())
    p = LikelihoodParams.load(path)
    assert d["class_set"] == "coarse" and p.source.startswith("semvps calibrate ") and "--class-set coarse" in p.source
    for m in ("dice", "jaccard", "bf"):
        g, t = getattr(p, m), getattr(PAPER_TABLE_I, m)
        assert 0 < g.mean < 1 and 0 < g.std < 0.5
        assert (g.mean, g.std) != (t.mean, t.std)
    assert d["calibration"]["n_queries"] >= 10
    # four coarse classes agree more often than six materials: the fitted means are higher
    assert p.dice.mean > PAPER_TABLE_I.dice.mean and p.jaccard.mean > PAPER_TABLE_I.jaccard.mean


def test_a_shipped_file_becomes_the_class_sets_default(tmp_path, monkeypatch):
    """The per-set rule itself: a ``likelihood_<set>.json`` in the data folder is that set's Table I."""
    import semvps.likelihood as lk

    src = shipped_params_path("coarse_fitted")
    (tmp_path / "likelihood_coarse.json").write_text(src.read_text())
    monkeypatch.setattr(lk, "_DATA", tmp_path)
    monkeypatch.setattr(lk, "_PER_SET", {})
    p = lk.params_for_class_set("coarse")
    assert p.dice == LikelihoodParams.load(src).dice and lk.params_for_class_set("materials") is PAPER_TABLE_I


# ----------------------------------------------------------------------------- the CLI end to end


def test_cli_class_set_auto_and_explicit(zurich, zurich_view, tmp_path):
    truth, cs_png, _ = zurich_view
    model = str(data_path("citymodels", "zurich_subset_lod2.city.json"))
    e, n = zurich.to_model(np.asarray(truth.position_m))[:2]
    base = ["localize", "--model", model, "--query", str(cs_png), "--palette", "cityscapes", "--camera", CAMERA,
            "--prior-position", f"{e + 1.0},{n}", "--prior-yaw-deg", f"{truth.yaw_deg + 3.0}", "--preset", "tiny",
            "--no-escalate", "--no-refine"]
    r = runner.invoke(app, [*base, "--json", str(tmp_path / "auto.json")], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "class set coarse (auto:" in r.output
    d = json.loads((tmp_path / "auto.json").read_text())
    assert d["class_set"] == "coarse" and d["classes_used"] == ["sky", "building", "ground"]
    # the coarse set's Table I scored it
    s = np.array([[d["scores"]["dice"], d["scores"]["jaccard"], d["scores"]["bf"]]])
    assert d["scores"]["likelihood"] == pytest.approx(float(likelihood(s, params_for_class_set("coarse"))[0]), rel=1e-6)
    assert abs(d["pose"]["position_model"][0] - e) <= 2.0 and abs(d["pose"]["position_model"][1] - n) <= 2.0

    r = runner.invoke(app, [*base, "--json", str(tmp_path / "m.json"), "--class-set", "materials"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "auto:" not in r.output
    d = json.loads((tmp_path / "m.json").read_text())
    assert d["class_set"] == "materials" and d["classes_used"] == ["sky", "stone", "others"]


def test_track_picks_the_class_set_from_the_model_and_its_first_frame(zurich, zurich_view, tmp_path):
    """`semvps track --class-set auto` on an LoD2 model with Cityscapes frames: coarse, as `localize`."""
    truth, cs_png, _ = zurich_view
    e, n = zurich.to_model(np.asarray(truth.position_m))[:2]
    csv = tmp_path / "FRAMES.csv"
    csv.write_text("image,t_s,E,N,accuracy_m,yaw_deg,pitch_deg,roll_deg\n"
                   + "".join(f"{cs_png},{t},{e + 1.0},{n},3,{truth.yaw_deg + 2.0},0,0\n" for t in (0.0, 1.0)))
    base = ["track", "--model", str(data_path("citymodels", "zurich_subset_lod2.city.json")), "--frames", str(csv),
            "--camera", CAMERA, "--palette", "cityscapes"]
    r = runner.invoke(app, [*base, "--json", str(tmp_path / "t.json")], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "class set coarse (auto, from cityscapes.png:" in r.output
    d = json.loads((tmp_path / "t.json").read_text())
    for row in d["frames"]:
        assert row["status"] != "failed"
        assert np.hypot(row["pose"]["position_model"][0] - e, row["pose"]["position_model"][1] - n) <= 2.0
    r = runner.invoke(app, [*base, "--json", str(tmp_path / "x.json"), "--class-set", "nope"], catch_exceptions=False)
    assert r.exit_code == 2 and "--class-set nope: unknown class set 'nope'" in " ".join(r.output.split())
