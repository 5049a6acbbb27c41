"""The trust report: accuracy, status and 68 % coverage per scenario and method, on several
seeds' evaluation runs (``semvps evaluate --seed S --out RUN``), against the goals of the
"answers you can trust" issue.

    python -m semvps.evaluate.trust_report out/eval-seed0 out/eval-seed1 --out docs/evaluation-trust.md

Several folders of one seed (methods run separately on the same queries) are merged.

Every figure is computed from the runs' records (what ``Localizer.localize``, the path of
``semvps localize``, returned for each query); nothing is typed by hand.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..io import atomic_write_text
from .methods import METHODS

__all__ = ["load_run", "merge_runs", "summarize_trust", "trust_markdown", "main"]

SCENARIOS = ("street", "foliage", "alley")
#: The goals (mean horizontal error, m) per scenario, and the others.
GOAL_MEAN_M = {"street": 1.0, "foliage": 3.0, "alley": 6.0}
GOAL_YAW_MEAN_DEG = 1.5
GOAL_OK_WITHIN_5M = 0.95
GOAL_OK_MAX_M = 15.0
GOAL_OK_SHARE = {"street": 0.70, "foliage": 0.70, "alley": 0.50}
GOAL_COVERAGE = (0.60, 0.76)


def load_run(run_dir: str | Path) -> tuple[dict, list[dict]]:
    """(config.json, records) of one evaluation run folder."""
    d = Path(run_dir)
    cfg = json.loads((d / "config.json").read_text())
    recs = [json.loads(p.read_text()) for p in sorted((d / "records").glob("*.json"))]
    return cfg, recs


def _stats(x) -> dict:
    x = np.asarray(x, float)
    if not len(x):
        return {"n": 0, "mean": None, "median": None, "p95": None, "max": None, "within_5m": None}
    return {"n": int(len(x)), "mean": float(x.mean()), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "max": float(x.max()), "within_5m": float((x <= 5.0).mean())}


def _method(recs: list[dict], m: str) -> dict:
    rs = [r["methods"][m] for r in recs if m in r["methods"]]
    err = np.array([x["horizontal_error_m"] for x in rs], float)
    yaw = np.array([abs(x["yaw_error_deg"]) for x in rs], float)
    out = {"error": _stats(err), "yaw_mean_deg": float(yaw.mean()) if len(yaw) else None,
           "mean_time_s": float(np.mean([x.get("time_s", 0.0) for x in rs])) if rs else None}
    if METHODS[m].metrics is None:
        return out
    st = [x.get("status", "failed") for x in rs]
    ok = np.array([s == "ok" for s in st])
    r68 = np.array([(x.get("uncertainty") or {}).get("horizontal_accuracy_m", np.nan) for x in rs], float)
    out.update({
        "ok_share": float(ok.mean()) if len(ok) else None,
        "ok_error": _stats(err[ok]),
        "status": {s: int(sum(v == s for v in st)) for s in ("ok", "low_confidence", "failed")},
        "coverage_68": float(np.mean([bool(x.get("inside_68")) for x in rs])) if rs else None,
        "median_radius_68_m": float(np.nanmedian(r68)) if np.isfinite(r68).any() else None,
        "reasons": _reasons(rs),
    })
    u = [x.get("uncertainty") or {} for x in rs]
    spread = np.array([v.get("spread_m", v.get("horizontal_accuracy_m", np.nan)) for v in u], float)
    out["median_spread_m"] = float(np.nanmedian(spread)) if np.isfinite(spread).any() else None
    return out


def _answer(m: dict) -> tuple:
    """What must agree when one method of one query is in two runs (``evaluate`` always runs ``combined``)."""
    return (m.get("pose"), m.get("horizontal_error_m"), m.get("yaw_error_deg"), m.get("status"), m.get("reason"))


def merge_runs(runs: list[tuple[dict, list[dict]]]) -> list[tuple[dict, list[dict]]]:
    """Runs of one seed as one: the methods of several run folders on the same queries (a
    method run later, e.g. ``--methods optimistic --out RUN_S_OPT``).  A query drawn differently
    (another truth), other settings, or one method of one query answering differently in two
    runs (the engine is deterministic) is an error."""
    by_seed: dict[int, tuple[dict, dict]] = {}
    for cfg, recs in runs:
        seed = int(cfg.get("seed", 0))
        if seed not in by_seed:
            by_seed[seed] = ({**cfg, "methods": list(cfg.get("methods") or []), "runs": [cfg]},
                             {(r["scenario"], r["index"]): json.loads(json.dumps(r)) for r in recs})
            continue
        mcfg, merged = by_seed[seed]
        for k in ("noise", "preset", "search", "params", "working_width_px", "pano_res_deg", "query_source"):
            if cfg.get(k) != mcfg.get(k):
                raise ValueError(f"runs of seed {seed} differ in {k!r}: {mcfg.get(k)!r} and {cfg.get(k)!r}")
        mcfg["methods"] += [m for m in cfg.get("methods") or [] if m not in mcfg["methods"]]
        mcfg["runs"].append(cfg)
        for r in recs:
            key = (r["scenario"], r["index"])
            if key not in merged:
                merged[key] = json.loads(json.dumps(r))
                continue
            if r.get("truth") != merged[key].get("truth"):
                raise ValueError(f"seed {seed}, {key[0]} #{key[1]}: the runs drew different queries (another truth)")
            both = set(r["methods"]) & set(merged[key]["methods"])
            differ = sorted(m for m in both if _answer(r["methods"][m]) != _answer(merged[key]["methods"][m]))
            if differ:  # the engine is deterministic: the same method on the same query gives the same answer
                raise ValueError(f"seed {seed}, {key[0]} #{key[1]}: method(s) {differ} answered differently in two runs")
            merged[key]["methods"].update({m: v for m, v in r["methods"].items() if m not in both})
    return [(cfg, [recs[k] for k in sorted(recs, key=lambda k: (SCENARIOS.index(k[0]) if k[0] in SCENARIOS else 99, k[1]))])
            for cfg, recs in by_seed.values()]


#: Kinds of ``low_confidence`` reasons (words of :func:`semvps.uncertainty.status_rule`).
REASON_KINDS = (("disagreement", "disagrees with the query"), ("second mode", "multi-modal posterior"),
                ("second basin", "refined basin"), ("spread", "68 % radius"), ("yaw accuracy", "yaw accuracy"),
                ("region", "search region"))


def _reasons(rs: list[dict]) -> dict:
    """How many ``low_confidence`` answers give each kind of reason (one answer may give several)."""
    low = [x.get("reason") or "" for x in rs if x.get("status") == "low_confidence"]
    return {"low_confidence": len(low), **{k: sum(w in r for r in low) for k, w in REASON_KINDS}}


def _basin_calibration(recs: list[dict], cfg: dict) -> dict | None:
    """Temperature scaling of ``combined``'s refined-basin weights (:mod:`.basin_calibration`):
    the NLL of the right basins at the status's temperature, at the pick's and at the fitted one."""
    from ..api import DEFAULT_CONFIG
    from ..uncertainty import DEFAULT_TEMPERATURE
    from .basin_calibration import fit_temperature, mean_nll, samples_from_records

    samples, missed = samples_from_records(recs, prior_floor=DEFAULT_CONFIG.prior_floor)
    if not samples:
        return None
    t_status = float(cfg.get("temperature") or DEFAULT_TEMPERATURE)
    t_pick = float(DEFAULT_CONFIG.pick_temperature)
    best, table = fit_temperature(samples)
    return {"n": len(samples), "missed": missed, "status_temperature": t_status, "status_nll": mean_nll(samples, t_status),
            "pick_temperature": t_pick, "pick_nll": mean_nll(samples, t_pick), "fitted_temperature": best,
            "fitted_nll": table[best], "at_grid_edge": best in (min(table), max(table))}


def summarize_trust(runs: list[tuple[dict, list[dict]]]) -> dict:
    """Per seed, per scenario, per method (runs of one seed merged: :func:`merge_runs`)."""
    out = {}
    for cfg, recs in merge_runs(runs):
        seed = int(cfg.get("seed", 0))
        methods = [m for m in METHODS if any(m in r["methods"] for r in recs)]
        per = {}
        for sc in SCENARIOS:
            rs = [r for r in recs if r["scenario"] == sc]
            if rs:
                per[sc] = {"n": len(rs), "methods": {m: _method(rs, m) for m in methods}}
        out[seed] = {"config": {k: cfg.get(k) for k in ("preset", "noise", "n_queries", "temperature", "search")},
                     "methods": methods, "scenarios": per, "basin_calibration": _basin_calibration(recs, cfg),
                     "runs": [{"methods": list(c.get("methods") or []), "n_queries": c.get("n_queries"),
                               "scenarios": c.get("scenarios")} for c in cfg.get("runs", [cfg])]}
    return out


def _f(v, nd=2, pct=False) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{100 * v:.0f} %" if pct else f"{v:.{nd}f}"


def _goal_lines(seed: int, s: dict) -> list[str]:
    out = []
    sc = s["scenarios"]
    yaws = []
    for name, g in sc.items():
        c = g["methods"].get("combined")
        if not c:
            continue
        prior = g["methods"].get("gnss", {}).get("error", {}).get("mean")
        mean = c["error"]["mean"]
        yaws.append((c["yaw_mean_deg"], g["n"]))
        met = "met" if mean is not None and mean <= GOAL_MEAN_M[name] else "**missed**"
        two_x = prior is not None and mean is not None and mean * 2 <= prior
        out.append(f"- seed {seed}, {name}: mean {_f(mean)} m (goal ≤ {GOAL_MEAN_M[name]:g} m: {met}); GNSS prior {_f(prior)} m "
                   f"({'at least 2x better: met' if two_x else '**not 2x better than the prior**'}).")
        oe = c["ok_error"]
        w5, mx, share = oe["within_5m"], oe["max"], c["ok_share"]
        trust = (w5 is None or w5 >= GOAL_OK_WITHIN_5M) and (mx is None or mx <= GOAL_OK_MAX_M)
        cov = c["coverage_68"]
        cov_met = cov is not None and GOAL_COVERAGE[0] <= cov <= GOAL_COVERAGE[1]
        out.append(f"  - `ok` {_f(share, pct=True)} of the queries (goal ≥ {GOAL_OK_SHARE[name]:.0%}: "
                   f"{'met' if share is not None and share >= GOAL_OK_SHARE[name] else '**missed**'}); of the `ok` answers "
                   f"{_f(w5, pct=True)} within 5 m, the largest {_f(mx)} m (goal ≥ 95 % and none beyond 15 m: "
                   f"{'met' if trust else '**missed**'}); 68 % radius coverage {_f(cov, pct=True)} "
                   f"(goal 60-76 %: {'met' if cov_met else '**missed**'}).")
        opt, today = g["methods"].get("optimistic"), g["methods"].get("optimistic-likelihood")
        if opt and today:  # a prior stated 2x too optimistically: the posterior's pick against the paper's, same prior
            om, tm = opt["error"]["mean"], today["error"]["mean"]
            ok_o, ok_t = (opt.get("ok_error") or {}).get("within_5m"), (today.get("ok_error") or {}).get("within_5m")
            not_worse = om is not None and tm is not None and om <= tm
            out.append(f"  - stated accuracy 2x too optimistic: mean {_f(om)} m against the paper's pick's {_f(tm)} m with the "
                       f"same prior (goal: not worse: {'met' if not_worse else '**missed**'}); `ok` within 5 m "
                       f"{_f(ok_o, pct=True)} against {_f(ok_t, pct=True)}.")
    if yaws:
        ym = sum(y * n for y, n in yaws) / sum(n for _, n in yaws)
        out.append(f"- seed {seed}, yaw: mean |error| {_f(ym, 1)}° over all queries (goal ≤ {GOAL_YAW_MEAN_DEG:g}°: "
                   f"{'met' if ym <= GOAL_YAW_MEAN_DEG else '**missed**'}).")
    return out


def _basin_calibration_lines(summary: dict) -> list[str]:
    rows = [(seed, s["basin_calibration"]) for seed, s in summary.items() if s.get("basin_calibration")]
    if not rows:
        return []
    lines = ["## Are the status's basin weights calibrated?", "",
             "The status weighs each refined basin by T log L + log prior and reads a basin more than 5 m away with over "
             "20 % of the mass as a look-alike (`pipeline.judge.basins_second`). Temperature scaling asks which T makes those "
             "weights probabilities: a basin within 5 m of the truth is right, and the fitted T minimises the mean negative "
             "log-likelihood of the right basins over `combined`'s answers (`semvps.evaluate.basin_calibration`; answers "
             "none of whose basins is near the truth are left out). A fit on one seed is checked on the other.", "",
             "| seed | answers | left out | NLL at the status's T | NLL at the pick's T | fitted T | NLL at the fitted T |",
             "|---|---|---|---|---|---|---|"]
    for seed, c in rows:
        edge = " (the grid's edge)" if c["at_grid_edge"] else ""
        lines.append(f"| {seed} | {c['n']} | {c['missed']} | {c['status_nll']:.3f} (T = {c['status_temperature']:g}) | "
                     f"{c['pick_nll']:.3f} (T = {c['pick_temperature']:g}) | {c['fitted_temperature']:g}{edge} | {c['fitted_nll']:.3f} |")
    return lines + [""]


def trust_markdown(summary: dict, command: str = "") -> str:
    lines = ["# Evaluation: answers you can trust (two seeds)", "",
             "Generated by `python -m semvps.evaluate.trust_report` from `semvps evaluate` runs; do not edit by hand.", ""]
    if command:
        lines += [f"Runs: {command}", ""]
    lines += ["Reproduce (resumable runs):", ""]
    seeds = ", ".join(str(k) for k in summary)
    done = []
    for s in summary.values():
        for r in s.get("runs", []):
            key = (tuple(r["methods"]), r["n_queries"])
            if r["methods"] and key not in done:
                done.append(key)
    for methods, n in done:
        lines.append(f"    semvps evaluate --scenario all --queries {n} --seed S --methods {','.join(methods)} --out RUN_S")
    lines += ["", f"for S = {seeds} (one folder per line), then `python -m semvps.evaluate.trust_report` with every folder "
              "and `--out docs/evaluation-trust.md` (the runs of one seed are merged).", ""]
    lines += ["Every method is `semvps.Localizer.localize` (the path of `semvps localize`) on the same queries of "
              "`docs/evaluation.md`'s set-up (the synthetic scenes' *reality* matched against their *model*, GNSS and "
              "compass errors not clipped to the search, honest stated accuracies). `combined` is the default `auto` "
              "configuration (the posterior's maximum over refined basins); `paper-likelihood` the same with the paper's "
              "pick (the likelihood's argmax, eq. 21); `paper-imu` the paper's fixed 40 m / ±30° space; `optimistic` "
              "`auto` with a prior that states half its true errors (`optimistic-likelihood`: the paper's pick with that "
              "prior); `gnss` the prior itself.", "",
              "The 68 % radius is what an answer reports (`horizontal_accuracy_m`: for a refined answer its basin's "
              "measured precision mixed with the other candidates' mass, `semvps.local_accuracy`); the *spread* is the "
              "status posterior's own 68 % radius (temperature 24), which `ok` reads (at most 5 m).", "", "## Goals", ""]
    for seed, s in summary.items():
        lines += _goal_lines(seed, s)
    lines += [""]
    lines += _basin_calibration_lines(summary)
    for seed, s in summary.items():
        lines += [f"## Seed {seed}", "", "| scenario | method | n | mean (m) | median (m) | p95 (m) | ≤ 5 m | yaw mean (°) | `ok` | "
                  "`ok`: mean (m) | `ok`: p95 (m) | `ok`: max (m) | `ok` within 5 m | 68 % coverage | median 68 % radius (m) | "
                  "median spread (m) | time (s) |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for sc, g in s["scenarios"].items():
            for m in s["methods"]:
                c = g["methods"][m]
                e = c["error"]
                oe = c.get("ok_error") or {}
                lines.append(f"| {sc} | {METHODS[m].label} | {e['n']} | {_f(e['mean'])} | {_f(e['median'])} | {_f(e['p95'])} | "
                             f"{_f(e['within_5m'], pct=True)} | {_f(c['yaw_mean_deg'], 1)} | {_f(c.get('ok_share'), pct=True)} | "
                             f"{_f(oe.get('mean'))} | {_f(oe.get('p95'))} | {_f(oe.get('max'))} | {_f(oe.get('within_5m'), pct=True)} | "
                             f"{_f(c.get('coverage_68'), pct=True)} | {_f(c.get('median_radius_68_m'), 2)} | "
                             f"{_f(c.get('median_spread_m'), 1)} | {_f(c['mean_time_s'], 1)} |")
        lines.append("")
        lines += [f"Why `combined` answers were `low_confidence` (seed {seed}; one answer may give several reasons):", "",
                  "| scenario | `low_confidence` | " + " | ".join(k for k, _ in REASON_KINDS) + " |",
                  "|---|---|" + "---|" * len(REASON_KINDS)]
        for sc, g in s["scenarios"].items():
            rz = (g["methods"].get("combined") or {}).get("reasons")
            if rz:
                lines.append(f"| {sc} | {rz['low_confidence']} | " + " | ".join(str(rz[k]) for k, _ in REASON_KINDS) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m semvps.evaluate.trust_report", description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="evaluation run folders (semvps evaluate --out)")
    ap.add_argument("--out", required=True, help="Markdown file to write")
    a = ap.parse_args(argv)
    runs = [load_run(r) for r in a.runs]
    text = trust_markdown(summarize_trust(runs), command=", ".join(f"`{Path(r).name}`" for r in a.runs))
    atomic_write_text(Path(a.out), text)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
