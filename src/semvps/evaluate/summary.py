"""Summary statistics of an evaluation run's records (per scenario, subset and method).

Kept apart from :mod:`.report` (tables and plots) and :mod:`.run` (running queries) so
both can use it without importing each other.
"""

from __future__ import annotations


import numpy as np

from .methods import METHODS, VPS_METHODS  # noqa: F401

#: The paper's table order (Loc. 1 foliage, 2 street, 3 alley).
_ORDER = ("foliage", "street", "alley")

def _stats(e: np.ndarray) -> dict:
    e = np.asarray(e, float)
    if not len(e):
        return {"n": 0, "mean": None, "median": None, "p95": None, "within_2m": None, "within_5m": None, "within_10m": None}
    return {"n": int(len(e)), "mean": float(e.mean()), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
            "within_2m": float((e <= 2).mean()), "within_5m": float((e <= 5).mean()), "within_10m": float((e <= 10).mean())}


def _method_summary(recs: list[dict], m: str) -> dict:
    rs = [r["methods"][m] for r in recs if m in r["methods"]]
    out = _stats(np.array([x["horizontal_error_m"] for x in rs]))
    for k in ("yaw", "pitch", "roll"):
        v = np.array([abs(x[f"{k}_error_deg"]) for x in rs], float)
        out[f"{k}_mae_deg"] = float(v.mean()) if len(v) else None
        out[f"{k}_median_deg"] = float(np.median(v)) if len(v) else None
    t = np.array([x.get("time_s", 0.0) for x in rs], float)
    out["mean_time_s"] = float(t.mean()) if len(t) else None
    out["failed"] = int(sum(bool(x.get("failed")) for x in rs))
    return out


def _combined_extras(recs: list[dict]) -> dict:
    cs = [r["methods"]["combined"] for r in recs if "combined" in r["methods"]]
    if not cs:
        return {}
    r68 = np.array([c.get("uncertainty", {}).get("horizontal_accuracy_m", np.nan) for c in cs], float)
    yacc = np.array([c.get("uncertainty", {}).get("yaw_accuracy_deg", np.nan) for c in cs], float)
    status = [c.get("status", "failed") for c in cs]
    err = np.array([c["horizontal_error_m"] for c in cs], float)
    yerr = np.array([abs(c["yaw_error_deg"]) for c in cs], float)
    ok = np.array([s == "ok" for s in status])
    out = {
        "coverage_68": float(np.mean([bool(c.get("inside_68")) for c in cs])),
        "yaw_coverage": float(np.mean([bool(c.get("yaw_inside_accuracy")) for c in cs])),
        "median_radius_68_m": float(np.nanmedian(r68)) if np.isfinite(r68).any() else None,
        "mean_radius_68_m": float(np.nanmean(r68)) if np.isfinite(r68).any() else None,
        "median_yaw_accuracy_deg": float(np.nanmedian(yacc)) if np.isfinite(yacc).any() else None,
        "status": {s: int(sum(x == s for x in status)) for s in ("ok", "low_confidence", "failed")},
        "ok": {**_stats(err[ok]), "yaw_mae_deg": float(yerr[ok].mean()) if ok.any() else None},
        "not_ok": {**_stats(err[~ok]), "yaw_mae_deg": float(yerr[~ok].mean()) if (~ok).any() else None},
        "mean_disagreement": float(np.mean([c.get("disagreement", np.nan) for c in cs])),
    }
    # how well the status separates good (<= 5 m) from bad
    good = err <= 5.0
    out["ok_precision_5m"] = float(good[ok].mean()) if ok.any() else None
    out["bad_flagged_5m"] = float((~ok[~good]).mean()) if (~good).any() else None
    return out


def _failure_analysis(recs: list[dict], threshold_m: float = 5.0) -> dict:
    """Why the combined method's errors above ``threshold_m`` happened, one cause each.

    * ``outside_search_space``: the truth is outside the disc or the yaw range;
    * ``matcher_missed``: a grid candidate next to the truth (within one step in position and
      yaw, exact eq. 20: ``near_truth``) scores higher than the returned pose: the search
      did not find it;
    * ``grid_limited``: the candidate image at the exact truth (off the grid, and with the true
      pitch / roll rather than the IMU's) scores higher than the returned pose, but no grid
      candidate next to it does: the likelihood peak at the truth is narrower than the grid;
    * ``metric_prefers_wrong``: the returned pose scores at least as high as the exact truth:
      the metric itself prefers a wrong place (reality ≠ model, repetitive facades).
    """
    out = {"n": len(recs), "errors_above": 0, "outside_search_space": 0, "matcher_missed": 0, "grid_limited": 0,
           "metric_prefers_wrong": 0}
    gaps = []
    for r in recs:
        c = r["methods"].get("combined")
        if not c or c.get("failed"):
            continue
        near = (r.get("near_truth") or {}).get("likelihood")
        if c["horizontal_error_m"] <= 2.0 and "likelihood" in c:
            gaps.append(r["truth_likelihood"] - c["likelihood"])
        if c["horizontal_error_m"] <= threshold_m:
            continue
        out["errors_above"] += 1
        L = c.get("likelihood", 0.0)
        if not r.get("truth_in_search_space"):
            out["outside_search_space"] += 1
        elif near is not None and near > L:
            out["matcher_missed"] += 1
        elif r["truth_likelihood"] > L:
            out["grid_limited"] += 1
        else:
            out["metric_prefers_wrong"] += 1
    out["threshold_m"] = threshold_m
    out["mean_likelihood_gap_when_right"] = float(np.mean(gaps)) if gaps else None
    return out


def summarize(records: list[dict], config: dict | None = None) -> dict:
    """Per scenario (and ``all``), per method: error statistics; reachability; the combined method's posterior/status."""
    order = [s for s in _ORDER if any(r["scenario"] == s for r in records)]
    groups = {s: [r for r in records if r["scenario"] == s] for s in order}
    groups["all"] = list(records)
    methods = [m for m in METHODS if any(m in r["methods"] for r in records)]
    out: dict = {"scenarios": order, "methods": methods, "groups": {}}
    for g, rs in groups.items():
        reach = [r for r in rs if r.get("truth_in_search_space")]
        gs = {
            "n": len(rs),
            "truth_outside_disc": float(np.mean([not r["truth_in_disc"] for r in rs])) if rs else None,
            "truth_outside_yaw_range": float(np.mean([not r["truth_in_yaw_range"] for r in rs])) if rs else None,
            "truth_outside_search_space": float(np.mean([not r["truth_in_search_space"] for r in rs])) if rs else None,
            "gnss_mean_error_m": float(np.mean([r["gnss_error_m"] for r in rs])) if rs else None,
            "imu_yaw_mae_deg": float(np.mean([abs(r["imu_yaw_error_deg"]) for r in rs])) if rs else None,
            "truth_disagreement": float(np.mean([r["truth_disagreement"] for r in rs])) if rs else None,
            "truth_scores": {k: float(np.mean([r["truth_scores"][k] for r in rs])) for k in ("dice", "jaccard", "bf")} if rs else {},
            "mean_query_time_s": float(np.mean([r["timing_s"]["total_s"] for r in rs])) if rs else None,
            "methods": {m: _method_summary(rs, m) for m in methods},
            "reachable": {"n": len(reach), "methods": {m: _method_summary(reach, m) for m in methods}},
            "combined": _combined_extras(rs),
            "combined_reachable": _combined_extras(reach),
            "failures": _failure_analysis(rs),
        }
        out["groups"][g] = gs
    if config is not None:
        out["config"] = {k: config.get(k) for k in ("preset", "noise", "search", "temperature", "n_queries", "seed", "preset_note")}
    return out


# ----------------------------------------------------------------------------- tables


