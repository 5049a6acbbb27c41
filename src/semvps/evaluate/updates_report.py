"""The Markdown of the model-update study (:mod:`.updates`): one study in detail and the
comparison table of several scenarios, with the goals of issue 15."""

from __future__ import annotations

__all__ = ["TITLE", "DETECTION_HEADER", "SCENARIOS_HEADER", "updates_markdown", "scenarios_markdown"]

import math
from collections import Counter

#: A heading for the section of ``docs/evaluation.md`` (:func:`updates_markdown` writes none).
TITLE = "## The model learns from the photos: change detection from localized queries (issue 15)"
#: The header of the detection table in :func:`updates_markdown`.
DETECTION_HEADER = "| changed faces (truth: the reality) | by count | by area |"
#: The header of the comparison table in :func:`scenarios_markdown`.
SCENARIOS_HEADER = ("| scenario (city seed) | frames used / skipped | precision | recall among seen | recall among seen by 2+ views | "
                    "wrong facade px before → after (held-out) | false repaints (faces / px) | new queries mean (m) before → after | "
                    "median (m) before → after |")


# ----------------------------------------------------------------------------- Markdown


def _f(v, nd=2) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def _pct(v, nd=0) -> str:
    return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.{nd}f} %"


def _skip_words(skips: list[str]) -> str:
    if not skips:
        return ""
    why = Counter(r.split(" (")[0].split(":")[0] for r in skips)
    return " (" + ", ".join(f"{n} {w}" for w, n in why.most_common()) + ")"


def _rule_line(r: dict) -> str:
    how = "per surface: the faces of one object, class and plane pooled" if r.get("pool_surfaces") else "per face"
    return (f"Decision rule (`semvps.update.decide`, {how}): "
            f"a Dirichlet posterior over the classes with the current label as prior (strength {r.get('prior_strength'):g}, "
            f"pseudo-count {r.get('pseudo_count'):g}); the label changes to the posterior's mode only when its mean share is "
            f"≥ {r.get('min_share'):g} and at least {r.get('min_views')} independent views (≥ {r.get('min_separation_m'):g} m apart) "
            f"each give it a share ≥ {r.get('min_view_share'):g} (a view's weight saturates at {r.get('saturation_px'):g} px); "
            "low-confidence localizations contribute nothing.")


def updates_markdown(result: dict, goals: bool = True) -> str:
    """The study as Markdown: set-up, the detection table (against the reality's truth), the
    held-out pixels before / after, the new queries on the original vs the updated model,
    timing, the decision rule, and (``goals``) the issue's goals (met or missed).  ``""`` for ``{}``."""
    if not result:
        return ""
    det, held, nq = result["detection"], result["heldout"], result["new_queries"]
    cam, stt = result["camera"], result["street"]
    n = result["queries"]
    skips = result.get("frame_skips", [])
    from .updates import GNSS_MEAN_M, YAW_MEAN_ABS_DEG  # the study's phone (imported here: updates imports this module)

    pr = result.get("prior") or {"gnss_mean_m": GNSS_MEAN_M, "yaw_mean_abs_deg": YAW_MEAN_ABS_DEG}
    whose = "the paper's" if pr.get("gnss_mean_m") == GNSS_MEAN_M else "simulated"
    L = [
        f"Module `semvps.evaluate.updates` (`update_study`): synthetic {result.get('scenario', 'street')} city, "
        f"seed {result['city_seed']} (its reality "
        f"re-clads facades; truth: the model faces whose class differs in the reality). {n} phone-like queries walk along "
        f"the {stt['axis']} street at {stt['center_m']:.0f} m ({stt['facing_walls_exposed_changed'][0]} exposed walls face it, "
        f"{stt['facing_walls_exposed_changed'][1]} changed), {cam['width']}×{cam['height']} px, {cam['fov_deg_diagonal']:g}° "
        "diagonal, labels rendered from the reality (pedestrians and vehicles void, trees foliage), priors with "
        f"{whose} errors "
        f"(GNSS mean {pr.get('gnss_mean_m'):g} m, "
        f"|yaw| mean {pr.get('yaw_mean_abs_deg', '?'):g}°), localized with `{result['config']}` by "
        f"`semvps.update.update_model`; query seed {result['seed']}.",
        "",
        DETECTION_HEADER,
        "|---|---|---|",
        f"| frames used / skipped | {result['frames_used']} / {len(skips)}{_skip_words(skips)} | |",
    ]
    tl = result.get("train_localization_error_m")
    if tl:
        L.append(f"| localization error of the frames: median / p90 (m) | {_f(tl['median'])} / {_f(tl['p90'])} | |")
    L += [
        f"| faces changed in the reality / seen / changed among seen (seen by 2+ views) | {det['faces_changed_in_reality']} / "
        f"{det['faces_seen']} / {det['changed_seen']} ({det['changed_seen_2_views']}) | "
        f"{_f(det.get('area_changed_seen_m2'), 0)} m² changed seen |",
        f"| relabelled by the update (whole surfaces: may include faces no view hit) | {det['predicted']} | "
        f"{_f(det.get('area_predicted_m2'), 0)} m² |",
        f"| precision | {_f(det['precision'], 3)} ({det['true_positives']} / {det['predicted']}) | {_f(det['precision_area'], 3)} |",
        f"| precision, right new class | {_f(det['precision_right_class'], 3)} | {_f(det.get('precision_right_class_area'), 3)} |",
        f"| recall among seen changed faces | {_f(det['recall_seen'], 3)} | {_f(det['recall_seen_area'], 3)} |",
        f"| recall among changed faces seen by 2+ views | {_f(det['recall_seen_2_views'], 3)} | "
        f"{_f(det.get('recall_seen_2_views_area'), 3)} |",
    ]
    fp = det.get("false_positives_by_pair") or {}
    fps = ", ".join(f"{k} {v}" for k, v in sorted(fp.items())) if fp else "none"
    L += [f"| false repaints (faces unchanged in the reality) | {det.get('false_positives', sum(fp.values()))} ({fps}) | |", ""]
    L += [
        f"Held-out views ({held.get('views', result.get('n_heldout'))} other poses on the same street): facade pixels (the reality "
        "hits a building face of the model) whose class the model gets wrong.",
        "",
        "| facade pixels | pixels | wrong before | wrong after |",
        "|---|---|---|---|",
        f"| all | {held['facade']} | {held['wrong_before']} ({_pct(held['wrong_share_before'], 2)}) | "
        f"{held['wrong_after']} ({_pct(held['wrong_share_after'], 2)}) |",
        f"| on faces changed in the reality | {held['changed_px']} | {held['changed_px']} | {held['changed_wrong_after']} |",
        f"| on unchanged faces (false repaints) | {held['unchanged_px']} | 0 | {held['unchanged_wrong_after']} |",
        "",
        f"New queries ({nq['original'].get('n', 0)} other poses on the same street, the same queries on both models):",
        "",
        "| model | n | mean (m) | median (m) | p90 (m) | ≤ 1 m | median \\|yaw\\| (°) | status ok |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("original", "updated"):
        s = nq[name]
        if not s.get("n"):
            continue
        L.append(f"| {name} | {s['n']} | {_f(s['mean_m'])} | {_f(s['median_m'])} | {_f(s['p90_m'])} | {_pct(s['within_1m'])} | "
                 f"{_f(s['median_yaw_deg'])} | {_pct(s['ok'] / s['n'])} |")
    L.append("")
    t = result.get("timing_s", {})
    if t:
        tot = t.get("total", sum(t.get(k, 0.0) for k in ("setup", "update_model", "heldout", "new_queries_both_models")))
        L.append(f"Timing: {tot / 60:.1f} min "
                 f"wall-clock (set-up {_f(t.get('setup'), 0)} s; `update_model` {_f(t.get('update_model'), 0)} s, of which "
                 f"localization {_f(t.get('update_localize_s'), 0)} s and evidence {_f(t.get('update_evidence_s'), 0)} s; "
                 f"held-out views {_f(t.get('heldout'), 0)} s; new queries on both models {_f(t.get('new_queries_both_models'), 0)} s).")
        L.append("")
    if result.get("decision_rule"):
        L += [_rule_line(result["decision_rule"]), ""]
    if not goals:
        return "\n".join(L)
    goals = []
    p, r = det["precision"], det["recall_seen"]
    if p is not None and r is not None:
        goals.append(f"- precision {p:.3f} (goal ≥ 0.9) and recall {r:.3f} (goal ≥ 0.7) on seen changed faces — "
                     f"{'**meets**' if p >= 0.9 and r >= 0.7 else '**misses**'} the goal.")
    rb = held.get("after_over_before")
    if rb is not None:
        goals.append(f"- wrong facade pixels at held-out views after / before = {rb:.3f} (goal ≤ 0.5) — "
                     f"{'**meets**' if rb <= 0.5 else '**misses**'}; wrong pixels on unchanged faces after the update: "
                     f"{held['unchanged_wrong_after']} ({'**no growth**' if held['unchanged_wrong_after'] == 0 else '**growth**'}).")
    o, u = nq["original"], nq["updated"]
    if o.get("n") and u.get("n"):
        ok = u["mean_m"] <= o["mean_m"] + 1e-9
        goals.append(f"- new queries: mean {u['mean_m']:.2f} m on the updated model vs {o['mean_m']:.2f} m on the original — "
                     f"{'**at least as accurate**' if ok else '**less accurate**'} (goal: at least as accurate).")
    if goals:
        small = f" (small sample: {n} queries)" if n < 40 else ""
        L += [f"Goals (issue 15){small}:", "", *goals, ""]
    return "\n".join(L)


def _arrow(a, b, fmt) -> str:
    return f"{fmt(a)} → {fmt(b)}"


def scenarios_markdown(results: list[dict]) -> str:
    """Several studies (one per scenario) side by side: one row per result (precision, recall
    among seen and among seen by 2+ views, held-out wrong facade pixels before / after, false
    repaints, new queries before / after, frames used), then issue 15's goals (stated for the
    street) for each scenario beside the street's.  ``""`` when ``results`` holds none."""
    results = [r for r in results if r]
    if not results:
        return ""
    L = [SCENARIOS_HEADER, "|" + "---|" * SCENARIOS_HEADER.count(" | ") + "---|"]
    for r in results:
        det, held, nq = r["detection"], r["heldout"], r["new_queries"]
        o, u = nq["original"], nq["updated"]
        L.append(f"| {r.get('scenario', 'street')} ({r['city_seed']}) | {r['frames_used']} / {len(r.get('frame_skips', []))} | "
                 f"{_f(det['precision'], 3)} ({det['true_positives']} / {det['predicted']}) | {_f(det['recall_seen'], 3)} | "
                 f"{_f(det['recall_seen_2_views'], 3)} | "
                 f"{_arrow(held['wrong_share_before'], held['wrong_share_after'], lambda v: _pct(v, 2))} | "
                 f"{det.get('false_positives', 0)} / {held['unchanged_wrong_after']} | "
                 f"{_arrow(o.get('mean_m'), u.get('mean_m'), _f)} | {_arrow(o.get('median_m'), u.get('median_m'), _f)} |")
    L.append("")
    pr, rb, nw = [], [], []
    for r in results:
        det, held, nq = r["detection"], r["heldout"], r["new_queries"]
        name = r.get("scenario", "street")
        p, rc = det["precision"], det["recall_seen"]
        met = p is not None and rc is not None and p >= 0.9 and rc >= 0.7
        pr.append(f"{name} {_f(p, 3)} / {_f(rc, 3)} {'**meets**' if met else '**misses**'}")
        x = held.get("after_over_before")
        grow = held["unchanged_wrong_after"]
        rb.append(f"{name} {_f(x, 3)} {'**meets**' if x is not None and x <= 0.5 else '**misses**'}, "
                  f"{grow} px on unchanged faces ({'**no growth**' if grow == 0 else '**growth**'})")
        o, u = nq["original"], nq["updated"]
        if o.get("n") and u.get("n"):
            ok = u["mean_m"] <= o["mean_m"] + 1e-9
            nw.append(f"{name} {u['mean_m']:.2f} vs {o['mean_m']:.2f} m {'**at least as accurate**' if ok else '**less accurate**'}")
        else:
            nw.append(f"{name} –")
    small = min(r["queries"] for r in results)
    L += [f"Goals (issue 15; stated for the street, the other scenarios beside it)"
          f"{f' (small sample: {small} queries)' if small < 40 else ''}:", "",
          "- precision (goal ≥ 0.9) / recall (goal ≥ 0.7) on seen changed faces: " + "; ".join(pr) + ".",
          "- wrong facade pixels at held-out views after / before (goal ≤ 0.5): " + "; ".join(rb) + ".",
          "- new queries, mean on the updated vs the original model (goal: at least as accurate): " + "; ".join(nw) + ".", ""]
    return "\n".join(L)
