"""semvps.evaluate.updates: a tiny update study runs, writes its JSON, scores the changes
against the reality's truth, reruns from the stored JSON without localizing, and writes
its Markdown table.  (About 25 s: 8 + 2 x 2 localizations with a tiny search region.)"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import semvps
import semvps.update
from semvps.citymodel import synthetic
from semvps.evaluate import updates as U
from semvps.evaluate import updates_report as R

CITY_SEED = 5
ARGS = dict(city_seed=CITY_SEED, n_queries=8, n_heldout=3, n_new=2, seed=0)
# a tiny search around priors a few decimetres off (so the frames localize and vote)
CONFIG = semvps.CONFIGS["auto"].with_(name="test-tiny", region="tiny", escalate=False, refine=False, working_width_px=100)
KW = dict(config=CONFIG, width_px=200)


def _tiny_prior_errors(mp) -> None:
    mp.setattr(U, "GNSS_MEAN_M", 0.6)
    mp.setattr(U, "YAW_MEAN_ABS_DEG", 1.5)
    mp.setattr(U, "TILT_STD_DEG", 0.3)
    # ... stated as honestly (68 %: 1.06x the mean GNSS error, 1.25x the mean |yaw error|): with the
    # study's 8.6 m / 25° the tiny region would hold too little of the prior for an ``ok``
    mp.setattr(U, "STATED_ACCURACY_M", 0.64)
    mp.setattr(U, "STATED_YAW_ACCURACY_DEG", 1.9)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("updates")
    captured = []
    real_update = semvps.update.update_model

    def spy(*a, **k):
        res = real_update(*a, **k)
        captured.append(res)
        return res

    with pytest.MonkeyPatch.context() as mp:
        _tiny_prior_errors(mp)
        mp.setattr(semvps.update, "update_model", spy)
        res = U.update_study(**ARGS, out_dir=out, **KW)
    assert len(captured) == 1
    return out, res, captured[0]


def test_study_writes_its_json_and_plot(study):
    out, res, _ = study
    path = out / "updates" / f"street-{CITY_SEED}.json"
    assert path == U.result_path(out, CITY_SEED) and path.exists()
    assert json.loads(path.read_text()) == json.loads(json.dumps(res))
    assert res["queries"] == 8 and res["n_heldout"] == 3 and res["config"] == "test-tiny" and res["prior"]["gnss_mean_m"] == 0.6
    assert res["frames_used"] + len(res["frame_skips"]) == 8
    assert res["new_queries"]["original"]["n"] == res["new_queries"]["updated"]["n"] == 2
    assert res["heldout"]["views"] == 3 and res["heldout"]["facade"] > 0
    assert res["plots"] and (out / res["plots"][0]).exists()
    assert not list((out / "updates").glob(".*.tmp"))  # atomic writes leave no temp file


def test_detection_is_scored_against_the_reality(study):
    _, res, upd = study
    det = res["detection"]
    # the count it reports is the UpdateResult's
    assert det["predicted"] == len(upd.changes) == res["update_summary"]["faces_changed"] > 0
    faces = np.array([c["face"] for c in res["changed_faces"]])
    assert sorted(faces.tolist()) == sorted(c.face for c in upd.changes)
    # precision and recall from the reality's truth, recomputed here
    city = synthetic.make_city("street", CITY_SEED)
    model, reality = city.model, city.reality
    truth = reality.face_class[: model.n_faces]
    changed = truth != model.face_class
    assert det["faces_changed_in_reality"] == int(changed.sum())
    tp = int(changed[faces].sum())
    assert det["true_positives"] == tp and det["false_positives"] == len(faces) - tp
    assert det["precision"] == pytest.approx(tp / len(faces))
    new = np.array([model.class_set.id(c["new"]) for c in res["changed_faces"]])
    assert det["true_positives_right_class"] == int((changed[faces] & (new == truth[faces])).sum())
    assert [c["truth"] for c in res["changed_faces"]] == [model.class_set.names[truth[f]] for f in faces]
    seen = np.zeros(model.n_faces, bool)
    seen[upd.evidence.seen_faces()] = True
    assert det["faces_seen"] == int(seen.sum()) and det["changed_seen"] == int((seen & changed).sum())
    assert det["recall_seen"] == pytest.approx(int((seen & changed)[faces].sum()) / int((seen & changed).sum()))
    # held-out: before the update every pixel on a changed face is wrong, none on an unchanged one
    h = res["heldout"]
    assert h["wrong_before"] == h["changed_px"] and h["facade"] == h["changed_px"] + h["unchanged_px"]
    assert h["wrong_after"] == h["changed_wrong_after"] + h["unchanged_wrong_after"]


def test_rerun_keeps_the_stored_result_without_localizing(study, monkeypatch):
    out, res, _ = study
    path = U.result_path(out, CITY_SEED)
    mtime = path.stat().st_mtime_ns

    def boom(*a, **k):
        raise AssertionError("a rerun must not localize again")

    _tiny_prior_errors(monkeypatch)
    monkeypatch.setattr(semvps.Localizer, "localize", boom)
    monkeypatch.setattr(synthetic, "make_city", boom)
    again = U.update_study(**ARGS, out_dir=out, **KW)
    assert again == json.loads(json.dumps(res))
    assert path.stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="other parameters"):
        U.update_study(**{**ARGS, "n_new": 3}, out_dir=out, **KW)
    assert U.load_updates(out) == again == U.load_updates(out, CITY_SEED)
    assert U.load_updates(out / "nothing-here") == {}
    monkeypatch.undo()  # the paper's prior errors: another study than the stored one
    with pytest.raises(ValueError, match="prior"):
        U.update_study(**ARGS, out_dir=out, **KW)


def test_markdown_table(study):
    _, res, _ = study
    md = U.updates_markdown(res)
    assert U.DETECTION_HEADER in md
    for row in ("| frames used / skipped |", "| precision |", "| precision, right new class |", "| recall among seen changed faces |",
                "| recall among changed faces seen by 2+ views |", "| false repaints", "| facade pixels | pixels | wrong before |",
                "| original |", "| updated |", "Timing:", "semvps.update.decide"):
        assert row in md, row
    assert f"| {res['frames_used']} / {len(res['frame_skips'])}" in md
    assert U.updates_markdown({}) == ""


def test_imports_no_front_end():
    src = Path(U.__file__).read_text()
    mods = [n.module or "" for n in ast.walk(ast.parse(src)) if isinstance(n, ast.ImportFrom)]
    mods += [a.name for n in ast.walk(ast.parse(src)) if isinstance(n, ast.Import) for a in n.names]
    bad = [m for m in mods if m.lstrip(".").split(".")[0] in ("cli", "service", "demo") or m.startswith(("semvps.cli", "semvps.service",
                                                                                                          "semvps.demo"))]
    assert not bad, bad
    code = ("import sys, semvps.evaluate.updates; bad = [m for m in sys.modules if m.split('.')[:2] in "
            "(['semvps','cli'], ['semvps','service'], ['semvps','demo'])]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


# ----------------------------------------------------------------------------- scenarios


@pytest.fixture(scope="module")
def foliage(study):
    """A tiny study on the foliage city (its default seed), next to the street's in the same folder."""
    out = study[0]
    presets = []
    real_make = synthetic.make_city

    def spy(preset, seed=0, *a, **k):
        presets.append((preset, seed))
        return real_make(preset, seed, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        _tiny_prior_errors(mp)
        mp.setattr(synthetic, "make_city", spy)
        res = U.update_study(n_queries=4, n_heldout=1, n_new=1, seed=0, out_dir=out, scenario="foliage", **KW)
    return out, res, presets


def test_scenario_reaches_the_city(study, foliage):
    out, res, presets = foliage
    assert presets == [("foliage", U.DEFAULT_CITY_SEED["foliage"])]
    assert res["scenario"] == "foliage" and res["city_seed"] == U.DEFAULT_CITY_SEED["foliage"] != CITY_SEED
    path = out / "updates" / f"foliage-{res['city_seed']}.json"
    assert path == U.result_path(out, res["city_seed"], "foliage") and path.exists()
    assert res["plots"] and res["plots"][0].endswith(f"foliage-{res['city_seed']}-changes.png") and (out / res["plots"][0]).exists()
    # scored against the foliage city's own truth, not the street's
    city = synthetic.make_city("foliage", res["city_seed"])
    changed = city.reality.face_class[: city.model.n_faces] != city.model.face_class
    assert res["detection"]["faces"] == city.model.n_faces and res["detection"]["faces_changed_in_reality"] == int(changed.sum())
    assert res["detection"]["faces"] != study[1]["detection"]["faces"]
    # each scenario loads its own result; the street's is untouched
    assert U.load_updates(out, scenario="foliage") == json.loads(path.read_text())
    assert U.load_updates(out)["scenario"] == "street" and U.load_updates(out) == json.loads(json.dumps(study[1]))
    assert U.load_updates(out, scenario="alley") == {}
    assert f"synthetic foliage city, seed {res['city_seed']}" in U.updates_markdown(res)


def test_a_stored_result_of_another_scenario_is_not_taken(study, tmp_path, monkeypatch):
    _, res, _ = study
    _tiny_prior_errors(monkeypatch)
    p = U.result_path(tmp_path, CITY_SEED)  # street-5.json, but written by a foliage study
    p.parent.mkdir(parents=True)
    p.write_text(json.dumps({**res, "scenario": "foliage"}))
    monkeypatch.setattr(synthetic, "make_city", lambda *a, **k: pytest.fail("must not build a city"))
    with pytest.raises(ValueError, match="scenario"):
        U.update_study(**ARGS, out_dir=tmp_path, **KW)


def test_unknown_scenario_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(synthetic, "make_city", lambda *a, **k: pytest.fail("must not build a city"))
    for call in (lambda: U.update_study(out_dir=tmp_path, scenario="suburb", **KW), lambda: U.result_path(tmp_path, 0, "suburb"),
                 lambda: U.load_updates(tmp_path, scenario="suburb")):
        with pytest.raises(ValueError, match=r"unknown scenario 'suburb' \(choose from street, foliage, alley\)"):
            call()
    assert not (tmp_path / "updates").exists()
    import semvps.evaluate.run as run_mod
    from semvps.evaluate import report

    monkeypatch.setattr(run_mod, "evaluate", lambda *a, **k: pytest.fail("must fail before evaluating"))
    with pytest.raises(ValueError, match="update_scenarios: unknown 'suburb'"):
        report.regenerate(run_dir=tmp_path, update_scenarios=("street", "suburb"))


def test_scenarios_markdown_has_a_row_per_scenario(study, foliage):
    s, f = study[1], foliage[1]
    md = U.scenarios_markdown([s, f])
    lines = md.splitlines()
    assert lines[0] == U.SCENARIOS_HEADER and set(lines[1]) == {"|", "-"}
    ncol = U.SCENARIOS_HEADER.count("|")
    rows = [ln for ln in lines if ln.startswith("| street (") or ln.startswith("| foliage (")]
    assert [r.split(" |")[0] for r in rows] == [f"| street ({CITY_SEED})", f"| foliage ({f['city_seed']})"]
    assert all(r.count("|") == ncol for r in rows) and lines[1].count("|") == ncol
    for r, res in zip(rows, (s, f)):
        det, held, nq = res["detection"], res["heldout"], res["new_queries"]
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert cells[1] == f"{res['frames_used']} / {len(res['frame_skips'])}"
        assert cells[2].endswith(f"({det['true_positives']} / {det['predicted']})")
        assert cells[3] == R._f(det["recall_seen"], 3) and cells[4] == R._f(det["recall_seen_2_views"], 3)
        assert cells[5] == f"{R._pct(held['wrong_share_before'], 2)} → {R._pct(held['wrong_share_after'], 2)}"
        assert cells[6] == f"{det['false_positives']} / {held['unchanged_wrong_after']}"
        assert cells[7] == f"{nq['original']['mean_m']:.2f} → {nq['updated']['mean_m']:.2f}"
    goals = [ln for ln in lines if ln.startswith("- ")]
    assert len(goals) == 3 and all("street " in g and "foliage " in g for g in goals)
    assert U.scenarios_markdown([]) == U.scenarios_markdown([{}]) == ""
    # the street's own section reads as before, goal lines optional
    assert "Goals (issue 15)" in U.updates_markdown(s) and "Goals" not in U.updates_markdown(s, goals=False)


def test_report_section_shows_every_stored_scenario(study, foliage, tmp_path):
    from semvps.evaluate.report import _updates_section

    out = study[0]
    img = tmp_path / "img"
    img.mkdir()
    text = "\n".join(_updates_section(out, img))
    assert text.startswith(U.TITLE) and U.SCENARIOS_HEADER in text
    assert U.scenarios_markdown([study[1], foliage[1]]) in text  # street first, then foliage (SCENARIOS order)
    assert "### The street study in detail" in text and U.updates_markdown(study[1], goals=False) in text
    assert text.count(U.DETECTION_HEADER) == 1  # the others only in the comparison
    for res in (study[1], foliage[1]):
        name = Path(res["plots"][0]).name
        assert (img / f"eval-{name}").exists() and f"(img/eval-{name})" in text
    # a run folder with the street's study alone renders it as before (with its goal lines)
    solo = tmp_path / "solo"
    (solo / "updates").mkdir(parents=True)
    (solo / "updates" / f"street-{CITY_SEED}.json").write_text(json.dumps(study[1]))
    assert "\n".join(_updates_section(solo, img)).startswith(f"{U.TITLE}\n\n{U.updates_markdown(study[1])}")
    assert _updates_section(tmp_path / "empty", img) == []


def test_a_run_folders_note_on_a_study_is_printed_under_its_heading(study, tmp_path):
    """``report-notes.json`` in a run folder puts a reader's note under a stored study's heading (e.g.
    that the study predates an engine change); a folder without one renders as before; a file that
    is not a JSON object of notes is refused naming it."""
    from semvps.evaluate.report import REPORT_NOTES, _study_note, _updates_section

    run = tmp_path / "run"
    (run / "updates").mkdir(parents=True)
    (run / "updates" / f"street-{CITY_SEED}.json").write_text(json.dumps(study[1]))
    img = tmp_path / "img"
    img.mkdir()
    plain = "\n".join(_updates_section(run, img))
    (run / REPORT_NOTES).write_text(json.dumps({"updates": "made with the engine of commit abc, not re-run."}))
    noted = "\n".join(_updates_section(run, img))
    assert noted == plain.replace(f"{U.TITLE}\n\n", f"{U.TITLE}\n\n> **Note.** made with the engine of commit abc, not re-run.\n\n", 1)
    assert _study_note(run, "sequences") == []
    (run / REPORT_NOTES).write_text("[1, 2]")
    with pytest.raises(ValueError, match=REPORT_NOTES):
        _study_note(run, "updates")
