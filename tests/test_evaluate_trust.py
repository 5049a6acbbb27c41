"""The trust report's figures from records with known errors (semvps.evaluate.trust_report)."""

from __future__ import annotations

import json

import pytest

from semvps.evaluate import trust_report as tr


def _rec(sc, i, err, status, inside, r68=3.0, yaw=1.0):
    u = {"horizontal_accuracy_m": r68}
    return {"scenario": sc, "index": i, "methods": {
        "combined": {"horizontal_error_m": err, "yaw_error_deg": yaw, "status": status, "inside_68": inside, "uncertainty": u,
                     "time_s": 2.0},
        "gnss": {"horizontal_error_m": 10.0, "yaw_error_deg": 20.0, "time_s": 0.0}}}


def _run(tmp_path, name, seed, recs):
    d = tmp_path / name
    (d / "records").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"seed": seed, "preset": "auto", "n_queries": len(recs)}))
    for r in recs:
        (d / "records" / f"{r['scenario']}-{r['index']:03d}.json").write_text(json.dumps(r))
    return d


def test_figures_and_goal_words_follow_the_records(tmp_path):
    # street: errors 0.5, 0.5, 2.0, 20.0 (ok, ok, ok, low); the ok answers: mean 1.0, max 2.0, all within 5 m
    recs = [_rec("street", 0, 0.5, "ok", True), _rec("street", 1, 0.5, "ok", True), _rec("street", 2, 2.0, "ok", False),
            _rec("street", 3, 20.0, "low_confidence", False)]
    d0 = _run(tmp_path, "s0", 0, recs)
    d1 = _run(tmp_path, "s1", 1, [_rec("street", 0, 0.2, "ok", True), _rec("street", 1, 12.0, "ok", False)])
    s = tr.summarize_trust([tr.load_run(d0), tr.load_run(d1)])
    c0 = s[0]["scenarios"]["street"]["methods"]["combined"]
    assert c0["error"]["mean"] == pytest.approx(5.75) and c0["ok_share"] == pytest.approx(0.75)
    assert c0["ok_error"]["mean"] == pytest.approx(1.0) and c0["ok_error"]["max"] == pytest.approx(2.0)
    assert c0["ok_error"]["within_5m"] == 1.0 and c0["coverage_68"] == pytest.approx(0.5)
    md = tr.trust_markdown(s)
    assert "seed 0, street: mean 5.75 m (goal ≤ 1 m: **missed**); GNSS prior 10.00 m (" in md
    assert "of the `ok` answers 100 % within 5 m, the largest 2.00 m (goal ≥ 95 % and none beyond 15 m: met)" in md
    # seed 1: an ok answer 12 m off: half the ok answers beyond 5 m -> the trust goal is missed
    assert "of the `ok` answers 50 % within 5 m, the largest 12.00 m (goal ≥ 95 % and none beyond 15 m: **missed**)" in md
    out = tmp_path / "t.md"
    assert tr.main([str(d0), str(d1), "--out", str(out)]) == 0 and out.read_text() == tr.trust_markdown(s, "`s0`, `s1`")
