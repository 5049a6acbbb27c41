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

CITY_SEED = 5
ARGS = dict(city_seed=CITY_SEED, n_queries=8, n_heldout=3, n_new=2, seed=0)
# a tiny search around priors a few decimetres off (so the frames localize and vote)
CONFIG = semvps.CONFIGS["auto"].with_(name="test-tiny", region="tiny", escalate=False, refine=False, working_width_px=100)
KW = dict(config=CONFIG, width_px=200)


def _tiny_prior_errors(mp) -> None:
    mp.setattr(U, "GNSS_MEAN_M", 0.6)
    mp.setattr(U, "YAW_MEAN_ABS_DEG", 1.5)
    mp.setattr(U, "TILT_STD_DEG", 0.3)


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
