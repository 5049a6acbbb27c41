"""Evaluation (semvps.evaluate): query drawing, methods, an easy case, a tiny run and its report."""

import csv
import io
import json
import math

import numpy as np
import pytest
from scipy.special import ndtr

from semvps.citymodel import synthetic
from semvps.classes import SKYLINE, VOID, to_skyline
from semvps.frames import Pose
from semvps.likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from semvps.render import RayCaster
from semvps.search.candidates import SearchPreset, get_preset, make_candidates
from semvps.search.panoramas import RenderedPanoramas
from semvps.evaluate import scenarios as S
from semvps.evaluate.methods import SkylinePanoramas, check_methods, resolve_search, single_metric_params
from semvps.evaluate.report import summarize, table_iii_markdown, table_rows_csv, table_vi_markdown, write_report
from semvps.evaluate.run import evaluate, load_run
from semvps.uncertainty import status_rule

TINY = SearchPreset("test-tiny", 3.0, 1.0, 6.0, 2.0)
SMALL = SearchPreset("test-small", 6.0, 1.0, 10.0, 2.0)


@pytest.fixture(scope="module")
def street():
    city = synthetic.make_city("street", 0)
    with RayCaster(city.model) as rc:
        yield city, rc


def test_prior_errors_have_the_papers_sizes_and_are_not_clipped():
    truth = Pose((0.0, 0.0, 1.5), 10.0, 0.0, 0.0)
    for sc, mean in (("street", 8.0), ("foliage", 36.0), ("alley", 19.0)):
        rng = np.random.default_rng(0)
        draws = [S.draw_prior(truth, sc, rng) for _ in range(3000)]
        err = np.array([d[1] for d in draws])
        yaw = np.array([d[2] for d in draws])
        assert err.mean() == pytest.approx(mean, rel=0.05)
        assert np.abs(yaw).mean() == pytest.approx(20.0, rel=0.05)
        tilt = np.array([d[0].pitch_deg for d in draws])
        assert tilt.std() == pytest.approx(1.0, rel=0.1)
        if sc == "foliage":
            assert (err > 40.0).mean() > 0.3  # outside the paper's 40 m disc: kept, not clipped
    # the Monte-Carlo option keeps the truth in the search space
    rng = np.random.default_rng(0)
    paper = get_preset("paper-imu")
    for _ in range(50):
        prior, e, y = S.draw_prior(truth, "foliage", rng, within=paper)
        assert e <= paper.radius_m and abs(y) <= paper.yaw_range_deg


def test_queries_are_off_grid_and_reproducible(street):
    city, rc = street
    a = S.draw_query(city, "street", 3, seed=0, model_caster=rc, reality_caster=None, source="model")
    b = S.draw_query(city, "street", 3, seed=0, model_caster=rc, reality_caster=None, source="model")
    assert a.truth == b.truth and np.array_equal(a.query, b.query)
    assert a.query.shape == (188, 250) and a.intrinsics.width == 250
    assert a.truth.position_m[0] % 1.0 != 0.0 and a.truth.yaw_deg % 1.0 != 0.0
    assert a.prior_accuracy_m == pytest.approx(S.gnss_sigma_m("street") * 1.5096, rel=1e-3)
    with pytest.raises(ValueError):
        S.gnss_sigma_m("desert")


def test_single_metric_params_give_that_metrics_cdf():
    rng = np.random.default_rng(0)
    s = rng.uniform(0, 1, (50, 3))
    for k, m in enumerate(("dice", "jaccard", "bf")):
        p = single_metric_params(PAPER_TABLE_I, m)
        g = getattr(PAPER_TABLE_I, m)
        np.testing.assert_allclose(likelihood(s, p), ndtr((s[:, k] - g.mean) / g.std), rtol=0, atol=0)
        assert LikelihoodParams.from_dict(p.to_dict()) == p  # the saturated Gaussians are valid parameters
    assert check_methods(["dice"]) == ("combined", "dice")
    with pytest.raises(ValueError):
        check_methods(["sift"])


def test_skyline_panoramas_map_to_two_classes():
    class P:
        def panoramas(self, pos, h):
            return np.array([[[0, 1, 2, 3, 4, 5, VOID, 0]]], np.uint8)

    out = SkylinePanoramas(P()).panoramas(np.zeros((1, 3)), 1)
    assert out.tolist() == [[[0, 1, 1, 1, 1, 1, VOID, 0]]]
    q = np.array([[0, 5, VOID]], np.uint8)
    assert to_skyline(q).tolist() == [[0, 1, VOID]] and SKYLINE.n == 2


def test_combined_beats_the_gnss_prior_on_an_easy_case(street):
    """Query rendered from the model itself, truth inside a small search space: the combined
    method must land far closer to the truth than the prior it started from."""
    city, rc = street
    fn = resolve_search("auto", pano_res_deg=0.5)
    preset = SMALL if fn.name == "fast" else TINY
    vps, prior = [], []
    for i in range(3):
        q = S.draw_query(city, "street", 100 + i, seed=0, model_caster=rc, reality_caster=None, source="model", within=preset)
        cands = make_candidates(rc, q.prior, preset)
        res = fn(q.query, q.intrinsics, cands, RenderedPanoramas(rc), n_classes=6, params=PAPER_TABLE_I, caster=rc)
        b = res.best_pose
        vps.append(math.hypot(b.position_m[0] - q.truth.position_m[0], b.position_m[1] - q.truth.position_m[1]))
        prior.append(q.gnss_error_m)
    assert np.mean(vps) < 0.5 * np.mean(prior), (vps, prior)
    assert np.median(vps) < 1.5, vps


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("evalrun")
    r = evaluate(scenarios=("street",), n_queries=2, seed=0, preset=TINY, out_dir=d, pano_res_deg=0.5, n_heatmaps=1)
    return d, r


def test_tiny_run_records(tiny_run):
    d, r = tiny_run
    assert len(r.records) == 2
    rec = r.records[0]
    assert set(rec["methods"]) == {"combined", "paper-likelihood", "paper-imu", "optimistic", "dice", "jaccard", "bf", "skyline", "gnss"}
    for m in rec["methods"].values():
        assert {"horizontal_error_m", "yaw_error_deg", "pitch_error_deg", "roll_error_deg"} <= set(m)
    assert rec["methods"]["gnss"]["horizontal_error_m"] == pytest.approx(rec["gnss_error_m"])
    assert set(rec["truth_scores"]) == {"dice", "jaccard", "bf"}
    c = rec["methods"]["combined"]
    assert c["status"] in ("ok", "low_confidence", "failed")
    if not c["failed"]:
        assert c["uncertainty"]["horizontal_accuracy_m"] > 0
    # every number of a record recomputed from its poses (a record that copies the prior, or mislabels a
    # neighbour, fails): errors, the search-space flags, the 68 % flag and the status rule
    for rec in r.records:
        truth, prior = np.array(rec["truth"]["position_local_m"][:2]), np.array(rec["prior"]["position_local_m"][:2])
        assert rec["gnss_error_m"] == pytest.approx(float(np.hypot(*(prior - truth))), abs=1e-9)
        assert rec["truth_in_disc"] == (rec["gnss_error_m"] <= TINY.radius_m)
        c = rec["methods"]["combined"]
        if c["failed"]:
            continue
        est = np.array(c["pose"]["position_local_m"][:2])
        assert c["horizontal_error_m"] == pytest.approx(float(np.hypot(*(est - truth))), abs=1e-9)
        dyaw = (c["pose"]["yaw_deg"] - rec["truth"]["yaw_deg"] + 180.0) % 360.0 - 180.0
        assert abs(c["yaw_error_deg"]) == pytest.approx(abs(dyaw), abs=1e-9)
        # the answer lies in the 3 m region around the prior (refinement moves x and y each by at most a grid step)
        assert float(np.hypot(*(est - prior))) <= TINY.radius_m + math.sqrt(2) * TINY.spacing_m + 1e-9
        u = c["uncertainty"]
        assert c["inside_68"] == (c["horizontal_error_m"] <= u["horizontal_accuracy_m"])
        status, _ = status_rule(has_candidates=True, valid_pixels=1, disagreement=c["disagreement"],
                                second_mode_share=u["posterior"]["second_mode_share"],
                                second_mode_distance_m=u["posterior"].get("second_mode_distance_m"),
                                region_prior_mass=u.get("region_prior_mass"),
                                horizontal_accuracy_m=u["spread_m"])  # the status reads the spread
        assert c["status"] == u["status"] == status, c
        if u.get("basin"):  # a refined answer: the reported radius is the basin's, never the spread by accident
            assert u["basin"]["n_renders"] == 19 and 0 <= u["basin"]["share"] <= 1
        assert (d / "arrays" / "street-000.npz").exists()
        assert (d / "img" / "heatmap-street-000-combined.png").exists()
    # resumable: a second call keeps the records, a different configuration is refused
    again = evaluate(scenarios=("street",), n_queries=2, seed=0, preset=TINY, out_dir=d, pano_res_deg=0.5, n_heatmaps=1)
    assert [x["truth"] for x in again.records] == [x["truth"] for x in r.records]
    with pytest.raises(ValueError, match="different configuration"):
        evaluate(scenarios=("street",), n_queries=1, seed=1, preset=TINY, out_dir=d, pano_res_deg=0.5)
    assert len(load_run(d).records) == 2


def test_a_run_grows_by_the_methods_its_records_lack(tmp_path):
    """Asking a run for more methods runs only those on each stored query and adds them to its
    record: the stored methods are kept as they were (not re-run), the new ones are those a
    fresh run of all of them gives (the same query, the same engine)."""
    d = tmp_path / "grow"
    first = evaluate(scenarios=("street",), n_queries=1, seed=0, preset=TINY, out_dir=d, pano_res_deg=0.5, n_heatmaps=0,
                     methods=("combined", "gnss"))
    assert set(first.records[0]["methods"]) == {"combined", "gnss"}
    t_first = first.records[0]["timing_s"]["total_s"]
    grown = evaluate(scenarios=("street",), n_queries=1, seed=0, preset=TINY, out_dir=d, pano_res_deg=0.5, n_heatmaps=0,
                     methods=("dice", "skyline"))
    rec = grown.records[0]
    assert list(rec["methods"]) == ["combined", "dice", "skyline", "gnss"]  # METHODS' order
    assert rec["methods"]["combined"] == json.loads(json.dumps(first.records[0]["methods"]["combined"]))  # kept, not re-run
    assert rec["timing_s"]["total_s"] > t_first
    assert json.loads((d / "config.json").read_text())["methods"] == ["combined", "dice", "skyline", "gnss"]
    fresh = evaluate(scenarios=("street",), n_queries=1, seed=0, preset=TINY, out_dir=tmp_path / "fresh", pano_res_deg=0.5,
                     n_heatmaps=0, methods=("dice", "skyline")).records[0]
    for m in ("dice", "skyline"):
        assert rec["methods"][m]["pose"] == fresh["methods"][m]["pose"], m
    # nothing left to add: the records are kept as they are
    again = evaluate(scenarios=("street",), n_queries=1, seed=0, preset=TINY, out_dir=d, pano_res_deg=0.5, n_heatmaps=0,
                     methods=("combined", "dice"))
    assert again.records[0] == rec
    # a record whose stored query is not this run's draw is refused, naming it
    p = d / "records" / "street-000.json"
    bad = json.loads(p.read_text())
    bad["truth"]["yaw_deg"] += 1.0
    p.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="street-000.*differs"):
        evaluate(scenarios=("street",), n_queries=1, seed=0, preset=TINY, out_dir=d, pano_res_deg=0.5, n_heatmaps=0,
                 methods=("bf",))


def test_report_has_table_iii_and_vi_layout(tiny_run, tmp_path):
    from semvps.evaluate.calibrate import calibrate_runs
    from semvps.evaluate.montecarlo import montecarlo

    d, r = tiny_run
    s = summarize(r.records, r.config)
    t3 = table_iii_markdown(s).splitlines()
    assert t3[0].startswith("| scenario | VPS combined (eq. 20) | combined, the paper's pick (likelihood argmax) | "
                            "combined, paper's fixed space (40 m, ±30°) | "
                            "combined, stated accuracy 2x too optimistic | Dice only | Jaccard only | BF only | "
                            "Skyline matching [21] | GNSS/IMU prior")
    assert "paper: combined" in t3[0]
    assert t3[2].startswith("| street (Loc. 2) (n=2) |") and "| 1.97 |" in t3[2]
    assert t3[3].startswith("| all (n=2) |")
    t6 = table_vi_markdown(s).splitlines()
    assert t6[0].startswith("| scenario | VPS ψ | VPS θ | VPS φ | IMU ψ | IMU θ | IMU φ |")
    assert len(t6) == 4
    rows = list(csv.DictReader(io.StringIO(table_rows_csv(s))))
    assert {"scenario", "subset", "method", "mean", "median", "p95", "within_2m", "within_5m", "within_10m"} <= set(rows[0])
    comb = [x for x in rows if x["scenario"] == "street" and x["subset"] == "all" and x["method"] == "combined"][0]
    assert float(comb["mean"]) == pytest.approx(np.mean([x["methods"]["combined"]["horizontal_error_m"] for x in r.records]))
    cal = calibrate_runs([d], d / "params.json")
    assert LikelihoodParams.load(d / "params.json") == cal.params
    mc = montecarlo(2, scenarios=("street",), draws_per_location=2, preset=TINY, out_dir=tmp_path / "mc", pano_res_deg=0.5)
    assert len(mc.draws) == 2 and {"regional", "contour", "horizontal_error_m"} <= set(mc.draws[0])
    assert (tmp_path / "mc" / "fig6.png").exists() and (tmp_path / "mc" / "draws.csv").exists()
    md = write_report(d, montecarlo_dir=tmp_path / "mc", calibration_path=d / "params.json", out_md=tmp_path / "docs" / "evaluation.md")
    text = md.read_text()
    for h in ("## Table III", "## Table VI", "## Table I", "## Monte-Carlo", "## Uncertainty", "## Where we are worse"):
        assert h in text
    img = tmp_path / "docs" / "img"
    for f in ("eval-error-cdf.png", "eval-fig6.png", "eval-tables.csv", "eval-summary.json", "eval-table-iii.md", "eval-coverage.png"):
        assert (img / f).exists(), f
    json.loads((img / "eval-summary.json").read_text())


def test_evaluation_combined_is_the_cli_localize(tiny_run, street):
    """The evaluation's combined method is Localizer.localize: the same query and prior give the same pose."""
    import semvps
    from semvps.evaluate.run import eval_prior, method_config
    from semvps.evaluate.methods import METHODS

    d, r = tiny_run
    city, rc = street
    rec = r.records[0]
    q = S.draw_query(city, "street", rec["index"], seed=0, model_caster=rc, reality_caster=None, source="model")
    # the run's query came from reality: redraw it exactly as the run did
    from semvps.demo import dynamic_as_void
    from semvps.render import RayCaster

    with RayCaster(dynamic_as_void(city.reality)) as real_rc, semvps.Localizer(city.model) as loc:
        q = S.draw_query(city, "street", rec["index"], seed=0, model_caster=loc.caster, reality_caster=real_rc)
        cfg = method_config(METHODS["combined"], semvps.api.get_config(TINY).with_(pano_res_deg=0.5))
        res = loc.localize((q.query, q.intrinsics), eval_prior(loc, q), cfg)
    got = rec["methods"]["combined"]["pose"]
    assert np.allclose(res.pose.position_m, got["position_local_m"], atol=1e-9)
    assert res.pose.yaw_deg == pytest.approx(got["yaw_deg"], abs=1e-9)


def test_a_failed_localization_is_summarized_with_the_region_it_would_have_searched(tmp_path, monkeypatch):
    """A query whose search fails (LocalizeError) is a failed record; the summary still counts
    whether its truth lay inside the region (it used to stop with a KeyError)."""
    from semvps.api import Localizer
    from semvps.localize import LocalizeError

    def fail(self, *a, **kw):
        raise LocalizeError("no free camera position (test)")

    monkeypatch.setattr(Localizer, "localize", fail)
    r = evaluate(scenarios=("street",), n_queries=1, seed=0, preset=TINY, out_dir=tmp_path / "ev", pano_res_deg=0.5,
                 n_heatmaps=0, methods=("combined",))
    rec = r.records[0]
    assert rec["methods"]["combined"]["failed"] and rec["methods"]["combined"]["status"] == "failed"
    assert rec["truth_in_disc"] == (rec["gnss_error_m"] <= TINY.radius_m)
    g = r.summary()["groups"]["street"]
    assert g["n"] == 1 and g["truth_outside_disc"] == (0.0 if rec["truth_in_disc"] else 1.0)


def test_stored_arrays_reproduce_the_judges_radius_and_the_calibration_reads_the_same_prior(tiny_run):
    """The judge's 68 % radius and status come back exactly from a record's stored arrays and the
    engine's prior density (evaluate.run.record_density) and the stored basin covariance, and
    `semvps calibrate`'s coverage at the run's temperature is the records' spread's."""
    from semvps.api import DEFAULT_CONFIG
    from semvps.evaluate.calibrate import coverage_curve, load_arrays, load_records
    from semvps.evaluate.run import record_density, recompute_uncertainty

    d, r = tiny_run
    temp = float(json.loads((d / "config.json").read_text())["temperature"])
    recs = [x for x in load_records([d]) if not x["methods"]["combined"]["failed"]]
    assert recs
    for rec in recs:
        again = recompute_uncertainty(rec, d, temp)["methods"]["combined"]
        c = rec["methods"]["combined"]
        assert again["uncertainty"]["horizontal_accuracy_m"] == pytest.approx(c["uncertainty"]["horizontal_accuracy_m"], abs=1e-9)
        assert again["status"] == c["status"]
        with np.load(d / "arrays" / f"{rec['scenario']}-{rec['index']:03d}.npz") as z:
            if "basin_covariance_m2" in z.files:  # a refined answer: its curvature gives its covariance back
                from semvps.local_accuracy import local_covariance_m2

                np.testing.assert_allclose(local_covariance_m2(z["basin_curvature"], footprint_sigma_m=float(z["basin_footprint_sigma_m"])),
                                           z["basin_covariance_m2"], rtol=1e-12)
    arrays = [load_arrays(x) for x in recs]
    dens = [record_density(x, DEFAULT_CONFIG.prior_floor) for x in recs]
    row = coverage_curve(arrays, [temp], dens)["rows"][0]
    # the calibration fits the status posterior's temperature: its coverage is the spread's
    assert row["inside"] == [bool(x["methods"]["combined"]["horizontal_error_m"] <= x["methods"]["combined"]["uncertainty"]["spread_m"])
                             for x in recs]


def test_a_record_regrown_with_combined_takes_its_search_fields_from_the_new_run():
    """Growing a record by ``combined`` (after an engine change its stored ``combined`` was dropped)
    takes the fields its search gives (region reach, candidates, near-truth) from the new run; growing
    by another method keeps the record's."""
    from semvps.evaluate.run import _COMBINED_FIELDS, _merge_methods

    q = {"truth": {"position_local_m": [1.0, 2.0, 1.5]}, "prior": {"position_local_m": [0.0, 0.0, 1.5]}, "scenario": "street", "index": 0}
    old = {**q, "methods": {"gnss": {"x": 1}}, "timing_s": {"total_s": 1.0}, **{k: "old" for k in _COMBINED_FIELDS}}
    new = {**q, "methods": {"combined": {"x": 2}}, "timing_s": {"total_s": 2.0}, **{k: "new" for k in _COMBINED_FIELDS}}
    got = _merge_methods(old, new)
    assert list(got["methods"]) == ["combined", "gnss"] and got["timing_s"]["total_s"] == 3.0
    assert all(got[k] == "new" for k in _COMBINED_FIELDS)
    other = {**new, "methods": {"paper-imu": {"x": 3}}}
    assert all(_merge_methods(old, other)[k] == "old" for k in _COMBINED_FIELDS)
