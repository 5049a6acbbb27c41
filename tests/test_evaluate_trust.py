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


def test_runs_of_one_seed_merge_and_the_reasons_are_counted(tmp_path):
    low = _rec("street", 1, 30.0, "low_confidence", False)
    low["methods"]["combined"]["reason"] = ("a refined basin 31 m away holds 40% of its and the answer's posterior mass (> 20%); "
                                            "posterior spread (its 68 % radius) 9.0 m is above 5 m")
    a = [_rec("street", 0, 0.5, "ok", True), low]
    for r in a:
        r["truth"] = {"yaw_deg": float(r["index"])}
    d0 = _run(tmp_path, "s0", 0, a)
    opt = []
    for r in a:  # the same queries, another method run later
        o = json.loads(json.dumps(r))
        c = o["methods"]["combined"]
        o["methods"] = {"optimistic": dict(c, horizontal_error_m=2.0 * c["horizontal_error_m"]),
                        "optimistic-likelihood": dict(c, horizontal_error_m=3.0 * c["horizontal_error_m"])}
        opt.append(o)
    d0o = _run(tmp_path, "s0-opt", 0, opt)
    for d, ms in ((d0, ["combined", "gnss"]), (d0o, ["optimistic", "optimistic-likelihood"])):
        cfg = json.loads((d / "config.json").read_text())
        (d / "config.json").write_text(json.dumps({**cfg, "methods": ms}))
    s = tr.summarize_trust([tr.load_run(d0), tr.load_run(d0o)])
    assert list(s) == [0] and s[0]["methods"] == ["combined", "optimistic", "optimistic-likelihood", "gnss"]
    g = s[0]["scenarios"]["street"]
    assert g["n"] == 2 and g["methods"]["optimistic"]["error"]["mean"] == pytest.approx(30.5)
    rz = g["methods"]["combined"]["reasons"]
    assert rz["low_confidence"] == 1 and rz["second basin"] == 1 and rz["spread"] == 1 and rz["second mode"] == 0
    md = tr.trust_markdown(s)
    assert "--methods combined,gnss --out RUN_S" in md and "--methods optimistic,optimistic-likelihood --out RUN_S" in md
    assert "| street | 1 | 0 | 0 | 1 | 1 | 0 | 0 |" in md
    # the optimistic prior: the posterior's pick (mean 30.5 m) against the paper's with the same prior (45.75 m)
    assert ("stated accuracy 2x too optimistic: mean 30.50 m against the paper's pick's 45.75 m with the same prior "
            "(goal: not worse: met)") in md
    # another truth for the same query, or the same method twice: an error that says so
    bad = json.loads(json.dumps(opt))
    bad[0]["truth"] = {"yaw_deg": 99.0}
    with pytest.raises(ValueError, match="different queries"):
        tr.summarize_trust([tr.load_run(d0), tr.load_run(_run(tmp_path, "s0-bad", 0, bad))])
    # the same method in two runs (evaluate always runs combined): kept once when it agrees ...
    assert tr.summarize_trust([tr.load_run(d0), tr.load_run(d0)])[0]["scenarios"]["street"]["n"] == 2
    other = json.loads(json.dumps(a))
    other[1]["methods"]["combined"]["status"] = "ok"
    with pytest.raises(ValueError, match=r"method\(s\) \['combined'\] answered differently in two runs"):
        tr.summarize_trust([tr.load_run(d0), tr.load_run(_run(tmp_path, "s0-other", 0, other))])


def test_the_basin_weights_section_reads_the_records_basins(tmp_path):
    """Two basins of equal likelihood, equally far from the stated position, one of them at the
    truth: P(right) = 1/2 at every temperature, so every NLL is log 2; a record without basins adds
    nothing, one whose basins all miss the truth is left out."""
    import math

    def with_basins(i, xys, truth):
        r = _rec("alley", i, 0.1, "low_confidence", True)
        r.update(truth={"position_local_m": [*truth, 1.5]}, prior_accuracy_m=20.0, prior_yaw_accuracy_deg=25.0,
                 prior={"position_local_m": [0.0, 0.0, 1.5], "yaw_deg": 0.0, "pitch_deg": 0.0, "roll_deg": 0.0})
        r["methods"]["combined"]["basins"] = [{"position_local_m": [x, y, 1.5], "yaw_deg": 0.0, "likelihood": 0.9}
                                              for x, y in xys]
        return r

    recs = [with_basins(0, [(10.0, 0.0), (-10.0, 0.0)], (10.0, 0.5)), with_basins(1, [(30.0, 0.0), (-30.0, 0.0)], (0.0, 0.0)),
            _rec("alley", 2, 0.1, "ok", True)]
    s = tr.summarize_trust([tr.load_run(_run(tmp_path, "s0", 0, recs))])
    c = s[0]["basin_calibration"]
    assert c["n"] == 1 and c["missed"] == 1 and c["status_temperature"] == 24.0
    assert c["status_nll"] == pytest.approx(math.log(2)) and c["fitted_nll"] == pytest.approx(math.log(2))
    md = tr.trust_markdown(s)
    assert "## Are the status's basin weights calibrated?" in md and "| 0 | 1 | 1 | 0.693 (T = 24) |" in md
    no_basins = tr.summarize_trust([tr.load_run(_run(tmp_path, "s1", 1, [_rec("street", 0, 0.2, "ok", True)]))])
    assert no_basins[1]["basin_calibration"] is None and "basin weights calibrated" not in tr.trust_markdown(no_basins)
