"""Tables (Markdown, CSV, JSON) and plots of an evaluation, and the one command that regenerates docs/evaluation.md.

Layouts follow the paper: Table III (mean horizontal error per method and scenario, with
the paper's figures beside ours), extended by the median, 95th percentile and the share
of queries within 2 / 5 / 10 m; Table VI (mean |yaw|, |pitch|, |roll| error of the
estimate and of the IMU); Table I (calibrated Gaussians beside the paper's); the
posterior's coverage and the status rule; the Monte-Carlo breakdown (Fig. 6); Table V
style heatmaps.

Regenerate the committed report (about 51 minutes on 2 cores from scratch; a rerun keeps
finished queries and takes about a minute)::

    python -m semvps.evaluate.report --regenerate

which runs :func:`~.run.evaluate` (3 scenarios x 20 queries, every method through
``Localizer.localize``, configuration ``auto``) into ``out/evaluation``,
:func:`~.calibrate.calibrate_runs`, :func:`~.montecarlo.montecarlo` (60 draws, paper-imu)
into ``out/montecarlo``, the sequence study, the model-update study (40 queries on each of
street, foliage and alley; the 51 minutes predate foliage and alley, add about 4 minutes
each if they take the street's time) and the materials study (6 queries per scenario) into
``out/evaluation``, and :func:`write_report` into ``docs/evaluation.md`` and
``docs/img/eval-*``.  Finished queries are kept on a rerun (``--overwrite`` redoes them).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from ..io import atomic_write, atomic_write_json, atomic_write_text
from .methods import METHODS, VPS_METHODS
from .summary import summarize  # noqa: F401 (re-exported: the report's tables are built from it)

__all__ = ["PAPER_TABLE_III", "PAPER_TABLE_VI", "GOALS", "summarize", "table_iii_markdown", "table_stats_markdown",
           "table_vi_markdown", "table_rows_csv", "write_tables", "plot_error_cdf", "write_report", "regenerate", "main"]

#: Paper Table III, mean per location (m).  Loc. 1 foliage, 2 street, 3 alley.
PAPER_TABLE_III = {
    "foliage": {"combined": 5.56, "skyline": 17.56, "3dma": 7.96, "wls": 17.66, "nmea": 36.24},
    "street": {"combined": 1.97, "skyline": 6.42, "3dma": 6.87, "wls": 23.29, "nmea": 7.94},
    "alley": {"combined": 15.68, "skyline": 21.30, "3dma": 18.80, "wls": 46.58, "nmea": 18.89},
    "all": {"combined": 7.74, "skyline": 15.09, "3dma": 11.21, "wls": 29.18, "nmea": 21.02},
}
#: Paper Table VI, mean |error| (deg) of (yaw, pitch, roll): the VPS and the phone's IMU.
PAPER_TABLE_VI = {
    "foliage": {"vps": (3.3, 1.3, 1.3), "imu": (17.3, 1.0, 0.6)},
    "street": {"vps": (3.0, 1.3, 1.3), "imu": (16.0, 1.5, 0.5)},
    "alley": {"vps": (0.6, 1.7, 1.3), "imu": (28.6, 0.6, 1.8)},
    "all": {"vps": (2.3, 1.4, 1.3), "imu": (20.6, 1.0, 1.0)},
}
#: The project's goals (mean horizontal error in m per scenario; mean |yaw| error in deg).
GOALS = {"street": 1.0, "foliage": 3.0, "alley": 6.0, "yaw_deg": 1.5}  # issue "Search where the phone can actually be"
_LOC = {"foliage": "Loc. 1", "street": "Loc. 2", "alley": "Loc. 3"}
from .summary import _ORDER  # noqa: E402  the paper's table order


# ----------------------------------------------------------------------------- summary


def _f(v, nd=2, pct=False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{100 * v:.0f} %" if pct else f"{v:.{nd}f}"


def _label(g: str) -> str:
    return f"{g} ({_LOC[g]})" if g in _LOC else "all"


def table_iii_markdown(summary: dict, subset: str = "all") -> str:
    """Table III layout: mean horizontal error (m) per scenario and method, paper's figures beside."""
    ms = summary["methods"]
    head = ["scenario", *[METHODS[m].label for m in ms], "paper: combined", "paper: skyline", "paper: 3DMA", "paper: NMEA"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in [*summary["scenarios"], "all"]:
        gs = summary["groups"][g]
        src = gs["methods"] if subset == "all" else gs["reachable"]["methods"]
        vals = [src[m]["mean"] for m in ms]
        vps = [v for m, v in zip(ms, vals) if m in VPS_METHODS and v is not None]
        best = min(vps) if vps else None
        cells = [f"**{_f(v)}**" if (v is not None and v == best) else _f(v) for v in vals]
        p = PAPER_TABLE_III.get(g, {})
        n = gs["n"] if subset == "all" else gs["reachable"]["n"]
        lines.append(f"| {_label(g)} (n={n}) | " + " | ".join(cells) + f" | {_f(p.get('combined'))} | {_f(p.get('skyline'))} | "
                     f"{_f(p.get('3dma'))} | {_f(p.get('nmea'))} |")
    return "\n".join(lines)


def table_stats_markdown(summary: dict, subset: str = "all") -> str:
    """Per scenario and method: mean, median, 95th percentile, share within 2 / 5 / 10 m."""
    head = ["scenario", "method", "n", "mean (m)", "median (m)", "p95 (m)", "≤ 2 m", "≤ 5 m", "≤ 10 m", "search time (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in [*summary["scenarios"], "all"]:
        gs = summary["groups"][g]
        src = gs["methods"] if subset == "all" else gs["reachable"]["methods"]
        for m in summary["methods"]:
            s = src[m]
            lines.append(f"| {g} | {METHODS[m].label} | {s['n']} | {_f(s['mean'])} | {_f(s['median'])} | {_f(s['p95'])} | "
                         f"{_f(s['within_2m'], pct=True)} | {_f(s['within_5m'], pct=True)} | {_f(s['within_10m'], pct=True)} | "
                         f"{_f(s['mean_time_s'], 1)} |")
    return "\n".join(lines)


def table_vi_markdown(summary: dict) -> str:
    """Table VI layout: mean |yaw|, |pitch|, |roll| error (deg) of the estimate and of the IMU, paper beside."""
    head = ["scenario", "VPS ψ", "VPS θ", "VPS φ", "IMU ψ", "IMU θ", "IMU φ", "paper VPS ψ / θ / φ", "paper IMU ψ / θ / φ"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in [*summary["scenarios"], "all"]:
        gs = summary["groups"][g]["methods"]
        c, i = gs.get("combined", {}), gs.get("gnss", {})
        p = PAPER_TABLE_VI.get(g, {"vps": (None,) * 3, "imu": (None,) * 3})
        lines.append(f"| {_label(g)} | {_f(c.get('yaw_mae_deg'), 1)} | {_f(c.get('pitch_mae_deg'), 1)} | {_f(c.get('roll_mae_deg'), 1)} | "
                     f"{_f(i.get('yaw_mae_deg'), 1)} | {_f(i.get('pitch_mae_deg'), 1)} | {_f(i.get('roll_mae_deg'), 1)} | "
                     f"{' / '.join(_f(v, 1) for v in p['vps'])} | {' / '.join(_f(v, 1) for v in p['imu'])} |")
    return "\n".join(lines)


def table_rows_csv(summary: dict) -> str:
    """Long-format CSV: scenario, subset, method and every statistic."""
    keys = ["n", "mean", "median", "p95", "within_2m", "within_5m", "within_10m", "yaw_mae_deg", "pitch_mae_deg", "roll_mae_deg",
            "mean_time_s", "failed"]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scenario", "subset", "method", *keys, "paper_mean_m"])
    for g in [*summary["scenarios"], "all"]:
        gs = summary["groups"][g]
        for subset, src in (("all", gs["methods"]), ("truth_in_search_space", gs["reachable"]["methods"])):
            for m in summary["methods"]:
                pm = PAPER_TABLE_III.get(g, {}).get({"combined": "combined", "skyline": "skyline", "gnss": "nmea"}.get(m, ""), "")
                w.writerow([g, subset, m, *["" if src[m][k] is None else (f"{src[m][k]:.6g}" if isinstance(src[m][k], float) else src[m][k])
                                            for k in keys], pm])
    return buf.getvalue()


def write_tables(summary: dict, out_dir: str | Path, prefix: str = "eval-") -> dict[str, str]:
    """Table III/VI and the extended statistics as Markdown, CSV and JSON files in ``out_dir``."""
    d = Path(out_dir)
    files = {
        "table_iii_md": atomic_write_text(d / f"{prefix}table-iii.md", table_iii_markdown(summary) + "\n"),
        "table_stats_md": atomic_write_text(d / f"{prefix}table-stats.md", table_stats_markdown(summary) + "\n"),
        "table_vi_md": atomic_write_text(d / f"{prefix}table-vi.md", table_vi_markdown(summary) + "\n"),
        "csv": atomic_write_text(d / f"{prefix}tables.csv", table_rows_csv(summary)),
        "json": atomic_write_json(d / f"{prefix}summary.json", summary),
    }
    return {k: str(v) for k, v in files.items()}


# ----------------------------------------------------------------------------- plots


def _save(fig, path) -> Path:
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight"))


def plot_error_cdf(path, records: list[dict], methods=None, max_m: float = 40.0) -> Path:
    """Empirical CDF of the horizontal error, one panel per scenario, one line per method."""
    from .montecarlo import pyplot

    plt = pyplot()
    scen = [s for s in _ORDER if any(r["scenario"] == s for r in records)]
    methods = methods or [m for m in METHODS if any(m in r["methods"] for r in records)]
    fig, axes = plt.subplots(1, len(scen), figsize=(5.2 * len(scen), 4.2), sharey=True, squeeze=False)
    style = {"combined": ("k", "-", 2.2), "dice": ("#2b83ba", "--", 1.3), "jaccard": ("#abdda4", "--", 1.3),
             "bf": ("#fdae61", "--", 1.3), "skyline": ("#d7191c", "-.", 1.5), "gnss": ("grey", ":", 1.5)}
    for ax, s in zip(axes[0], scen):
        for m in methods:
            e = np.sort([r["methods"][m]["horizontal_error_m"] for r in records if r["scenario"] == s and m in r["methods"]])
            if not len(e):
                continue
            c, ls, lw = style.get(m, ("b", "-", 1))
            ax.step(np.r_[0, e], np.r_[0, np.arange(1, len(e) + 1) / len(e)], where="post", color=c, ls=ls, lw=lw,
                    label=METHODS[m].label)
        for x in (2, 5, 10):
            ax.axvline(x, color="#cccccc", lw=0.8, zorder=0)
        ax.set_xlim(0, max_m)
        ax.set_ylim(0, 1.0)
        ax.set_xlabel("horizontal error (m)")
        ax.set_title(f"{s} ({_LOC.get(s, '')})", fontsize=10)
    axes[0][0].set_ylabel("share of queries")
    axes[0][-1].legend(fontsize=8, loc="lower right")
    fig.suptitle("error CDF per method (same queries, same candidates)", fontsize=11)
    p = _save(fig, path)
    plt.close(fig)
    return p


def plot_coverage(path, temperature_fit: dict, default_temperature: float) -> Path:
    """Coverage of the 68 % radius and its median size against the posterior temperature."""
    from .montecarlo import pyplot

    plt = pyplot()
    rows = temperature_fit["curve"]
    t = [r["temperature"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.semilogx(t, [100 * r["coverage"] for r in rows], "k-o", ms=3, label="truth inside the 68 % radius")
    ax.axhspan(60, 76, color="green", alpha=0.12, label="well calibrated (60-76 %)")
    ax.axvline(temperature_fit["temperature"], color="k", ls="--", lw=1, label=f"fitted β = {temperature_fit['temperature']:g}")
    if default_temperature != temperature_fit["temperature"]:
        ax.axvline(default_temperature, color="b", ls=":", lw=1, label=f"default β = {default_temperature:g}")
    ax.set_xlabel("posterior temperature β")
    ax.set_ylabel("coverage (%)")
    ax.set_ylim(0, 100)
    ax2 = ax.twinx()
    ax2.semilogx(t, [r["median_radius_m"] for r in rows], color="#d7191c", lw=1.2)
    ax2.set_ylabel("median 68 % radius (m)", color="#d7191c")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title("calibration of the posterior temperature", fontsize=10)
    p = _save(fig, path)
    plt.close(fig)
    return p


# ----------------------------------------------------------------------------- the report


def _goal_lines(summary: dict, mc: dict | None) -> list[str]:
    g = summary["groups"]
    out = []
    for s in summary["scenarios"]:
        c = g[s]["methods"]["combined"]["mean"]
        goal = GOALS.get(s)
        paper = PAPER_TABLE_III[s]["combined"]
        verdict = "meets" if c is not None and c <= goal else "**misses**"
        out.append(f"- {s}: combined mean {_f(c)} m — {verdict} the goal of ≤ {goal:g} m; "
                   f"{'better' if c is not None and c < paper else '**worse**'} than the paper's {paper:g} m.")
        worse = [METHODS[m].label for m in ("dice", "jaccard", "bf", "skyline")
                 if m in g[s]["methods"] and g[s]["methods"][m]["mean"] is not None and g[s]["methods"][m]["mean"] <= c]
        if worse:
            out.append(f"  - combined is **not** better than every single metric / skyline here: "
                       f"{', '.join(worse)} {'is' if len(worse) == 1 else 'are'} as good or better.")
        else:
            out.append("  - combined is better than every single metric and than skyline matching here.")
    y = g["all"]["methods"]["combined"]["yaw_mae_deg"]
    ym = g["all"]["methods"]["combined"]["yaw_median_deg"]
    meets = "meets" if y is not None and y <= GOALS["yaw_deg"] else "**misses**"
    out.append(f"- yaw: mean |error| {_f(y, 1)}° (median {_f(ym, 1)}°) over all queries — {meets} "
               f"the goal of ≤ {GOALS['yaw_deg']:g}°; {'better' if y is not None and y < 2.3 else '**worse**'} than the paper's 2.3°.")
    if mc:
        lv = mc["regional"].get("level")
        out.append(f"- Monte-Carlo breakdown (50 % of draws within 5 m): regional error {_f(lv, pct=True)}, contour error "
                   f"{_f(mc['contour'].get('level'), pct=True)} (paper: 25 % and 20 %).")
    return out


def _copy_images(run_dir: Path, img_dir: Path, scenarios) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for s in scenarios:
        names = []
        for kind in ("match", "heatmap-combined", "heatmap-dice", "heatmap-jaccard", "heatmap-bf"):
            src = run_dir / "img" / (f"match-{s}-000.png" if kind == "match" else f"heatmap-{s}-000-{kind.split('-')[1]}.png")
            if src.exists():
                dst = img_dir / f"eval-{kind}-{s}.png"
                atomic_write(dst, lambda tmp, src=src: shutil.copyfile(src, tmp))
                names.append(dst.name)
        out[s] = names
    return out


def write_report(run_dir: str | Path, *, montecarlo_dir: str | Path | None = None, calibration_path: str | Path | None = None,
                 out_md: str | Path = "docs/evaluation.md", img_dir: str | Path | None = None,
                 timing: dict | None = None, command: str = "python -m semvps.evaluate.report --regenerate") -> Path:
    """Write the Markdown report of a run (plus CSV/JSON tables and plots in ``img_dir``)."""
    from ..likelihood import PAPER_TABLE_I
    from .. import uncertainty as unc
    from .montecarlo import load_montecarlo, plot_fig6
    from .run import load_run

    run = load_run(run_dir)
    out_md = Path(out_md)
    img = Path(img_dir) if img_dir is not None else out_md.parent / "img"
    img.mkdir(parents=True, exist_ok=True)
    summary = summarize(run.records, run.config)
    write_tables(summary, img)
    plot_error_cdf(img / "eval-error-cdf.png", run.records)
    pics = _copy_images(Path(run_dir), img, summary["scenarios"])
    cal = json.loads(Path(calibration_path).read_text()) if calibration_path and Path(calibration_path).exists() else None
    tfit = cal["calibration"].get("temperature_fit") if cal else None
    if tfit:
        plot_coverage(img / "eval-coverage.png", tfit, float(run.config.get("temperature", unc.DEFAULT_TEMPERATURE)))
    mc = None
    if montecarlo_dir and (Path(montecarlo_dir) / "draws.jsonl").exists():
        mc = load_montecarlo(montecarlo_dir)
        plot_fig6(img / "eval-fig6.png", mc.draws, mc.breakdown)
        atomic_write_text(img / "eval-montecarlo.csv", (Path(montecarlo_dir) / "draws.csv").read_text()
                          if (Path(montecarlo_dir) / "draws.csv").exists() else "")
        atomic_write_json(img / "eval-montecarlo.json", {"config": mc.config, "breakdown": mc.breakdown, "n_draws": len(mc.draws)})
    cfg = run.config
    g = summary["groups"]
    pr = cfg["preset"]
    L: list[str] = []
    add = L.append
    add("# Evaluation: the paper's tables on our synthetic scenes")
    add("")
    add(f"Generated by `{command}` (module `semvps.evaluate`); do not edit by hand.")
    if timing:
        add(f"Last regeneration: {timing.get('date', '')}, {timing.get('total_min', float('nan')):.1f} min wall-clock on "
            f"{timing.get('machine', 'this machine')} (evaluation {timing.get('evaluate_min', float('nan')):.1f} min, "
            f"calibration {timing.get('calibrate_min', float('nan')):.1f} min, "
            f"Monte-Carlo and the sequence, update and materials studies {timing.get('montecarlo_min', float('nan')):.1f} min; "
            "queries already in the run folders are kept, so a rerun only adds what is missing).")
    add("")
    add("## Headline")
    add("")
    L.extend(_goal_lines(summary, mc.breakdown if mc else None))
    c_all = g["all"]["combined"]
    add(f"- Posterior: the reported 68 % radius (`horizontal_accuracy_m`; for a refined answer its basin's measured "
        f"precision, `semvps.local_accuracy`) holds the truth in {_f(c_all.get('coverage_68'), pct=True)} of all queries "
        "(well calibrated: 60-76 %).")
    add(f"- One seed ({cfg['seed']}) here; both seeds, the `ok` promise per scenario and the goals they meet or miss: "
        "[`evaluation-trust.md`](evaluation-trust.md).")
    add(f"- Truth outside the search space (a failure no matcher can avoid): {_f(g['all']['truth_outside_search_space'], pct=True)} "
        f"of the queries ({_f(g['all']['truth_outside_disc'], pct=True)} outside the combined method's final search disc, "
        f"{_f(g['all']['truth_outside_yaw_range'], pct=True)} outside its yaw range; {_region_words(pr)}).")
    add("")
    add("## Set-up")
    add("")
    add(f"- Scenes: `synthetic.make_city(scenario, seed={cfg['seed']})` for street (Loc. 2-like), foliage (Loc. 1-like) and "
        f"alley (Loc. 3-like); {cfg['n_queries']} queries each, one random stream per query.")
    add("- Truth: a continuous position on a street or open lot (≥ 1.5 m from facades, clear of traffic), camera 1.5 m above "
        "the ground, yaw uniform, pitch ~ N(0, 2°), roll ~ N(0, 1°): off the candidate grid in position and yaw.")
    if str(cfg.get("query_source", "reality")).startswith("reality"):
        add("- Query: rendered from the city's **reality** (the model plus trees, pedestrians, vehicles and re-clad facades; "
            "pedestrians and vehicles void, as an ideal segmentation drops them) by the paper's camera (120° diagonal, 1000x750), "
            f"matched at {cfg['working_width_px']} px wide against the **model** (reality ≠ model, paper Table IV). "
            f"Noise: `{cfg['noise']}`.")
    else:
        add("- Query: rendered from the **model** itself at the truth (no reality/model discrepancy) by the paper's camera "
            f"(120° diagonal, 1000x750), matched at {cfg['working_width_px']} px wide. Noise: `{cfg['noise']}`.")
    add("- Prior: GNSS horizontal error Rayleigh-distributed with the paper's NMEA mean per scenario (8 m street, 36 m "
        "foliage, 19 m alley), IMU yaw error half-normal with mean |error| 20°, pitch/roll errors ~ N(0, 1°); **not clipped** "
        "to the search space. The altitude is the truth's.")
    add(f"- Search: every method is `semvps.Localizer.localize` (the path `semvps localize` runs) with configuration "
        f"`{pr['name']}`: {_region_words(pr)}; `{cfg['search']}` matcher (`semvps.search.fast.fast_search`: coarse-to-fine "
        f"panorama-space scoring, exact re-ranking of the top {pr.get('top_k', 16)} on {cfg['pano_res_deg']:g}° panoramas), "
        f"sub-grid refinement {'on' if pr.get('refine', True) else 'off'}, escalation {'on' if pr.get('escalate') else 'off'}; "
        f"pitch/roll from the IMU; likelihood parameters: {cfg['params'].get('source')}. The prior states honest 68 % "
        "accuracies (the scenario's GNSS error scale; the compass's ~25°), except in the *2x too optimistic* columns, whose "
        "prior states half of them.")
    add(_pick_words(pr.get("name", "auto")))
    if cfg.get("preset_note"):
        add(f"- **Note:** {cfg['preset_note']}.")
    add("- Methods, all on the same queries and candidate sets: combined (eq. 20, the default `auto`); the paper's pick "
        "(`paper-likelihood`: the likelihood's argmax, eq. 21, the winner alone refined, everything else as `auto`); the "
        "paper's fixed space (`paper-imu`); `auto` with a prior stated 2x too optimistically (and, where run, the paper's pick "
        "with it); Dice, Jaccard, BF only (each its own "
        "search with the other two CDFs saturated to 1, so every stage of the fast search, including its exact top-K re-ranking, "
        "ranks by that metric alone); skyline matching [21] (query and candidate panoramas mapped to sky / non-sky, 2 classes, "
        "eq. 20 with Table I on the 2-class scores); the GNSS/IMU prior itself.")
    add("")
    add("## Table III: horizontal error (m), mean per scenario")
    add("")
    add("Ours on all queries (bold: the best VPS method of the row), the paper's figures beside (the paper does not tabulate "
        "Dice / Jaccard / BF alone: its Table V shows them only as heatmaps; 3DMA and WLS are not reimplemented here).")
    add("")
    add(table_iii_markdown(summary, "all"))
    add("")
    add("The same restricted to queries whose truth lies inside the search disc and yaw range (the paper's nine images all did):")
    add("")
    add(table_iii_markdown(summary, "reachable"))
    add("")
    add("### Distribution of the horizontal error (all queries)")
    add("")
    add(table_stats_markdown(summary, "all"))
    add("")
    add("![error CDF](img/eval-error-cdf.png)")
    add("")
    add("### Failures the search cannot avoid")
    add("")
    add("| scenario | mean GNSS error (m) | truth outside disc | outside yaw range | outside either | mean IMU yaw error, abs. (°) | "
        "reality vs model at the truth (pixels differing) |")
    add("|---|---|---|---|---|---|---|")
    for s in [*summary["scenarios"], "all"]:
        x = g[s]
        add(f"| {s} | {_f(x['gnss_mean_error_m'], 1)} | {_f(x['truth_outside_disc'], pct=True)} | "
            f"{_f(x['truth_outside_yaw_range'], pct=True)} | "
            f"{_f(x['truth_outside_search_space'], pct=True)} | {_f(x['imu_yaw_mae_deg'], 1)} | {_f(x['truth_disagreement'], pct=True)} |")
    add("")
    add("Why the combined method's errors above 5 m happened, one cause per query (`report._failure_analysis`): the truth "
        "outside the search space; the **matcher missed** a grid candidate next to the truth (within 1 step in position and "
        "yaw, scored exactly) that beats the returned pose; **grid-limited**: only the exact truth (off the 1 m / 1° grid, and "
        "with the true pitch / roll instead of the IMU's) beats the returned pose, the likelihood peak at the truth being "
        "narrower than the grid; the **metric prefers a wrong pose** (it scores at least as high as the exact truth: "
        "reality ≠ model, repetitive facades).")
    add("")
    add("| scenario | queries | errors > 5 m | truth outside search space | matcher missed | grid-limited | metric prefers a wrong pose | "
        "likelihood gap truth − estimate when right (≤ 2 m) |")
    add("|---|---|---|---|---|---|---|---|")
    for s in [*summary["scenarios"], "all"]:
        fa = g[s]["failures"]
        add(f"| {s} | {fa['n']} | {fa['errors_above']} | {fa['outside_search_space']} | {fa['matcher_missed']} | "
            f"{fa['grid_limited']} | {fa['metric_prefers_wrong']} | {_f(fa['mean_likelihood_gap_when_right'], 3)} |")
    add("")
    add("A positive gap when right means the exact truth scores clearly higher than the best grid candidate: the 1 m / 1° "
        "grid and the IMU's tilt limit the accuracy of correct matches, and where the peak is narrow (close walls: the "
        "alley) a repetitive facade elsewhere can outscore every grid candidate near the truth. The `auto` pick refines "
        "several distinct basins (with pitch and roll) and searches canyons on a 0.25 m grid as well, so such a truth can "
        "still win after refinement; a truth whose neighbourhood the search did not keep among its basins cannot.")
    add("")
    L.extend(_updates_section(run_dir, img))
    from .materials import load_materials_study, materials_markdown
    from .sequences import load_sequences, sequences_markdown

    mat_dir = Path(run_dir) / "materials"
    if (mat_dir / "config.json").exists():
        md = materials_markdown(load_materials_study(mat_dir)).split("\n", 1)  # its heading, then the note
        L.extend([md[0], "", *_study_note(run_dir, "materials"), *md[1:]])
        add("")

    seqs = load_sequences(run_dir)
    if seqs:
        add("## Sequences: single frames vs online filter vs smoother (`semvps evaluate --sequences`)")
        add("")
        L.extend(_study_note(run_dir, "sequences"))
        add("Synthetic walks and a photo burst (`semvps.evaluate.sequences`, reality ≠ model): VIO with an unknown yaw offset, "
            "~3 % scale error and heading drift; GNSS with a slowly varying canyon bias (Gauss-Markov, 30 s); IMU yaw bias. "
            "Every frame is localized by `Localizer.localize` (`auto`); the sequence by `semvps.track.track` (an HMM over "
            "each frame's candidate grid, forward filter = `--online`, forward-backward smoother = default). Same frames in "
            "every row; the narrow camera is the issue's (fx = fy ≈ 2380 px at 2464x2056) at a quarter of the size, same "
            "field of view.")
        add("")
        add(sequences_markdown(seqs))
        add("")
    add("## Table VI: rotation error (°), mean |error|")
    add("")
    add(table_vi_markdown(summary))
    add("")
    add("The grid's candidates carry the IMU's pitch and roll (paper §4.3 / §4.5 recommend it); the `auto` pick polishes "
        "the refined basins that could still win in pitch and roll too (±3° around the IMU's), so its θ / φ columns may "
        "differ from the IMU's; ψ is the refined yaw against the continuous truth.")
    add("")
    add("## Table I: calibration of the Gaussians (eq. 19)")
    add("")
    if cal:
        add(f"Fitted by `semvps calibrate` on the scores of the candidate image rendered at the exact ground truth of all "
            f"{cal['calibration']['n_queries']} queries (the paper used its 9 images). Written to a params file that "
            "`LikelihoodParams.load` reads (`--params FILE`).")
        add("")
        add("| metric | ours: mean | ours: std | paper: mean | paper: std |")
        add("|---|---|---|---|---|")
        for m in ("dice", "jaccard", "bf"):
            pm = getattr(PAPER_TABLE_I, m)
            add(f"| {m} | {cal[m]['mean']:.4f} | {cal[m]['std']:.4f} | {pm.mean:.4f} | {pm.std:.4f} |")
        add("")
        per = cal["calibration"].get("per_scenario", {})
        if per:
            add("Per scenario (mean ± std): " + "; ".join(
                f"{s}: " + ", ".join(f"{m} {per[s][m]['mean']:.3f} ± {per[s][m]['std'] or 0:.3f}" for m in ("dice", "jaccard", "bf"))
                for s in per) + ".")
            add("")
        add("Our ground-truth scores are higher and tighter than the paper's: the synthetic facades differ from reality only "
            "where the city's reality re-clads a facade, adds trees or traffic, and the query is an ideal segmentation. The run "
            "above uses the paper's Table I (the CDFs are monotone, so the single-metric rankings do not depend on them; the "
            "combined ranking does).")
    else:
        add("(no calibration file given)")
    add("")
    add("## Uncertainty: posterior, 68 % radius, yaw accuracy, status")
    add("")
    add("Posterior over the candidates ∝ likelihood^β × the prior's density (the GNSS Gaussian whose 68 % radius is the "
        "stated accuracy and the compass's von Mises, each mixed with a broad floor: `semvps.pipeline.prior_density`). Its "
        "*spread* is the smallest circle around the reported position holding 68 % of its mass (each candidate's mass spread "
        "over its grid cell) at the temperature β below; the status reads it. The *68 % radius* an answer reports "
        "(`horizontal_accuracy_m`) is, for a refined answer, its basin's measured precision mixed with the other candidates' "
        "mass (`semvps.local_accuracy`); yaw accuracy is the circular standard deviation of the yaw marginal (with the "
        "grid's quantisation). See `semvps.uncertainty` for why a temperature β is needed (the raw product of CDFs is "
        "nearly flat over ~10⁵ candidates).")
    add("")
    if tfit:
        add(f"Temperature fit (`semvps calibrate`): β = {tfit['temperature']:g} gives coverage {_f(tfit['coverage'], pct=True)} over "
            f"{tfit['n_queries']} queries (held-out, two-fold by query index: {_f(tfit.get('heldout_coverage'), pct=True)}); the β "
            f"minimising the negative log posterior density at the truth is {tfit['nll_optimal_temperature']:g}. This run's "
            f"records use β = {cfg.get('temperature'):g}. The fit is of the grid posterior's own 68 % circle (the *spread*): "
            "the status reads the spread at this low β on purpose (a look-alike keeps mass there, and `ok` needs it within "
            "5 m), so it is far wider than the error; the radius an answer reports is measured apart (its coverage is the "
            "table's first column).")
        add("")
        add("![coverage vs temperature](img/eval-coverage.png)")
        add("")
    add("| scenario | truth inside 68 % radius | median 68 % radius (m) | yaw within yaw accuracy | median yaw accuracy (°) | "
        "ok / low_confidence / failed | mean error of `ok` (m) | mean error of the rest (m) | `ok` within 5 m | ≥ 5 m errors flagged |")
    add("|---|---|---|---|---|---|---|---|---|---|")
    for s in [*summary["scenarios"], "all"]:
        c = g[s]["combined"]
        st = c.get("status", {})
        add(f"| {s} | {_f(c.get('coverage_68'), pct=True)} | {_f(c.get('median_radius_68_m'), 1)} | "
            f"{_f(c.get('yaw_coverage'), pct=True)} | "
            f"{_f(c.get('median_yaw_accuracy_deg'), 1)} | {st.get('ok', 0)} / {st.get('low_confidence', 0)} / {st.get('failed', 0)} | "
            f"{_f(c.get('ok', {}).get('mean'))} | {_f(c.get('not_ok', {}).get('mean'))} | {_f(c.get('ok_precision_5m'), pct=True)} | "
            f"{_f(c.get('bad_flagged_5m'), pct=True)} |")
    add("")
    add(f"Status rule (`semvps.uncertainty.status_rule`): `failed` without candidates or valid query pixels; `low_confidence` "
        f"when the best candidate disagrees with the query on more than {unc.DISAGREEMENT_THRESHOLD:.0%} of the pixels (the "
        f"paper's 20-25 %, §4.4), a second mode of the grid's posterior (more than {unc.MODE_SEPARATION_STEPS} m away and "
        f"farther than the `ok` radius from the answer) or another refined basin farther than that holds more than "
        f"{unc.MULTIMODAL_SHARE:.0%} of the mass, the spread is above `Config.ok_max_accuracy_m` "
        f"({unc.OK_MAX_ACCURACY_M:g} m), the yaw accuracy above `Config.ok_max_yaw_accuracy_deg`, or the searched region "
        f"holds less than {unc.OK_MIN_REGION_PRIOR_MASS:.0%} of the stated prior within reach; `ok` otherwise.")
    add("")
    L.extend(_trust_section(run.records))
    add("")
    add("## Monte-Carlo: segmentation error vs positioning error (§4.4, Fig. 6)")
    add("")
    if mc:
        bd = mc.breakdown
        add(f"{len(mc.draws)} draws over {len({(d['scenario'], d['location']) for d in mc.draws})} query locations "
            f"({', '.join(mc.config['scenarios'])}), {mc.config['draws_per_location']} distortions per location. The ideal "
            "image is the model's candidate image at the exact truth (no reality/model discrepancy); each draw distorts it "
            f"elastically (Simard 2003: uniform(-1, 1) displacements, Gaussian σ = {mc.config['sigma_px']:g} px at the working "
            f"resolution, α = {mc.config['alpha_max_px']:g} u² px) and localizes it with the combined method on `{mc.config['preset']}`. "
            "The prior is drawn as above but redrawn until the truth lies in the search space, so that only segmentation "
            "error is studied. Regional error = 1 − mean(Dice, Jaccard), contour error = 1 − BF, of the distorted image "
            "against the ideal one (eq. 9-18, the ideal image as the candidate).")
        add("")
        add("![Fig. 6](img/eval-fig6.png)")
        add("")
        add("| error measure | 50 % of draws within 5 m at (logistic fit) | first 5 % bin with < 50 % success | paper |")
        add("|---|---|---|---|")
        for k, paper in (("regional", "25 %"), ("contour", "20 %"), ("pixel", "–")):
            b = bd[k]
            lvl = (b.get("logistic") or {}).get("level_50")
            add(f"| {k} | {_f(lvl, pct=True)} | {_f(b.get('first_bin_below_half'), pct=True)} | {paper} |")
        add("")
        add("Per 5 % bin of regional error: " + "; ".join(
            f"{100 * b['lo']:.0f}-{100 * b['hi']:.0f} %: n={b['n']}, median {b['median_error_m']:.1f} m, {100 * b['success']:.0f} % ≤ 5 m"
            for b in bd["regional"]["bins"]) + ".")
        add("")
        add("Reading it: the regional error and the plain pixel disagreement reproduce the paper's breakdown (positioning is "
            "mostly good below ~20-25 % and spreads to 10-30 m beyond). The contour error (1 − BF) saturates much earlier at "
            "our 250-px working width, where the BF threshold is 2.3 px (0.75 % of the diagonal): a displacement of 2-3 px "
            "already costs half the boundary score while costing little positioning accuracy, so on this axis the breakdown "
            "appears only at ~50 %. The draws with no distortion but a large error are alley queries where a repetitive "
            "facade outscores the grid candidates at the truth (see the failure table above).")
        add("")
        add("Data: `img/eval-montecarlo.csv` (one row per draw) and `img/eval-montecarlo.json`.")
    else:
        add("(no Monte-Carlo run given)")
    add("")
    add("## Table V: likelihood heatmaps (first query of each scenario)")
    add("")
    add("Best likelihood over rotations at each candidate position (fast-search values: exact where re-ranked, else the "
        "finest approximation computed); red dot: prior, green star: truth, cyan cross: the estimate.")
    add("")
    for s, names in pics.items():
        if not names:
            continue
        add(f"**{s}**")
        add("")
        match = [n for n in names if n.startswith("eval-match")]
        heat = [n for n in names if n.startswith("eval-heatmap")]
        if match:
            add(f"![{s} match](img/{match[0]})")
            add("")
        if heat:
            add("| " + " | ".join(n.split("-")[2] for n in heat) + " |")
            add("|" + "---|" * len(heat))
            add("| " + " | ".join(f"![{n}](img/{n})" for n in heat) + " |")
            add("")
    add("## Where we are worse, and why (as far as we know)")
    add("")
    L.extend(_caveats(summary, mc.breakdown if mc else None))
    add("")
    add("## Files")
    add("")
    add("- Tables: `img/eval-table-iii.md`, `img/eval-table-stats.md`, `img/eval-table-vi.md`, `img/eval-tables.csv` (long "
        "format, with the paper's figures), `img/eval-summary.json` (everything above).")
    add(f"- Raw run (not committed): `{Path(run_dir)}` (config, one JSON record per query, likelihood arrays)"
        + (f", Monte-Carlo `{Path(montecarlo_dir)}`" if montecarlo_dir else "")
        + (f", params `{Path(calibration_path)}`" if calibration_path else "") + ".")
    add("")
    p = atomic_write_text(out_md, "\n".join(L))
    return p


def _pick_words(config_name: str) -> str:
    """The Set-up line on how ``config_name`` picks its answer (its own values)."""
    from ..api import get_config
    from ..localize import LocalizeError

    try:
        c = get_config(config_name)
    except LocalizeError:  # a preset of the caller's own, not a named configuration
        return f"- Pick: as configuration `{config_name}` sets it (not one of `semvps.CONFIGS`)."
    if c.pick != "posterior":
        return "- Pick: the likelihood's argmax (the paper's eq. 21), the winner alone refined below the grid."
    canyon = (f" Where at least {c.canyon_share:.0%} of the region's grid nodes have a wall within {c.canyon_wall_m:g} m (a "
              f"canyon), the region is searched on a {c.canyon_spacing_m:g} m grid as well and the basins of both grids "
              "compete." if c.canyon_spacing_m else "")
    return (f"- Pick (`{c.name}`): the posterior's maximum, likelihood^{c.pick_temperature:g} × the prior's density, over up "
            f"to {c.basins} distinct basins of the search (non-maximum suppression in position and yaw), each refined "
            "below the grid in x, y and yaw, and those that could still win polished in pitch and roll." + canyon)


def _trust_section(records: list[dict]) -> list[str]:
    """The status per method and scenario: the share ``ok``, the errors of the ``ok`` answers, the
    68 % radius' coverage (:mod:`.trust_report`'s figures for this one run)."""
    from .trust_report import SCENARIOS as TRUST_SCENARIOS, _method

    names = [m for m in ("combined", "paper-likelihood", "paper-imu", "optimistic", "optimistic-likelihood")
             if any(m in r["methods"] for r in records)]
    L = ["### Status per method: can an app trust `ok`?", "",
         "The share of `ok` answers, how far off the `ok` answers are, and how often the reported 68 % radius holds the "
         "truth. Two seeds, the goals and the reasons of `low_confidence`: "
         "[`evaluation-trust.md`](evaluation-trust.md).", "",
         "| scenario | method | `ok` | `ok`: mean (m) | `ok`: p95 (m) | `ok`: max (m) | `ok` within 5 m | all: mean (m) | "
         "68 % coverage | median 68 % radius (m) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for sc in TRUST_SCENARIOS:
        rs = [r for r in records if r["scenario"] == sc]
        for m in names:
            if not any(m in r["methods"] for r in rs):
                continue
            c = _method(rs, m)
            oe = c["ok_error"]
            L.append(f"| {sc} | {METHODS[m].label} | {_f(c['ok_share'], pct=True)} | {_f(oe['mean'])} | {_f(oe['p95'])} | "
                     f"{_f(oe['max'])} | {_f(oe['within_5m'], pct=True)} | {_f(c['error']['mean'])} | "
                     f"{_f(c['coverage_68'], pct=True)} | {_f(c['median_radius_68_m'])} |")
    return L + [""]


#: A run folder's notes on its stored studies (``{"sequences" | "updates" | "materials": text}``),
#: printed under the study's heading: what a reader must know that the study's own files do not
#: say (e.g. that it was made before an engine change and not re-run).
REPORT_NOTES = "report-notes.json"


def _study_note(run_dir: str | Path, key: str) -> list[str]:
    p = Path(run_dir) / REPORT_NOTES
    if not p.exists():
        return []
    try:
        text = json.loads(p.read_text()).get(key)
    except (json.JSONDecodeError, AttributeError) as e:
        raise ValueError(f"{p}: not a JSON object of notes ({e})") from None
    return [f"> **Note.** {text}", ""] if text else []


def _updates_section(run_dir: str | Path, img: Path) -> list[str]:
    """The model-update section: the studies stored in ``run_dir`` (one per scenario), side by
    side when there are several, the first in detail, every plan copied to ``img``."""
    from .updates import SCENARIOS, TITLE, load_updates, scenarios_markdown, updates_markdown

    upds = [u for u in (load_updates(run_dir, scenario=s) for s in SCENARIOS) if u]
    if not upds:
        return []
    L = [TITLE, "", *_study_note(run_dir, "updates")]
    several = len(upds) > 1
    if several:
        L += ["One study per synthetic scenario, each on its own city and street (the same phone, query seed and decision "
              "rule); the first scenario in detail below.", "", scenarios_markdown(upds), ""]
    for i, upd in enumerate(upds):
        if i == 0:
            if several:
                L += [f"### The {upd.get('scenario', 'street')} study in detail", ""]
            L += [updates_markdown(upd, goals=not several), ""]
        for rel in upd.get("plots", []) or []:
            src = Path(run_dir) / rel
            if src.exists():
                shutil.copyfile(src, img / f"eval-{src.name}")
                L += [f"![facades coloured by change ({upd.get('scenario', 'street')})](img/eval-{src.name})", ""]
    return L


def _caveats(summary: dict, mc: dict | None) -> list[str]:
    g = summary["groups"]
    out = []
    for s in summary["scenarios"]:
        c = g[s]["methods"]["combined"]
        r = g[s]["reachable"]["methods"]["combined"]
        paper = PAPER_TABLE_III[s]["combined"]
        goal = GOALS[s]
        if c["mean"] is not None and (c["mean"] > paper or c["mean"] > goal):
            out.append(f"- **{s}**: mean {_f(c['mean'])} m (median {_f(c['median'])} m, p95 {_f(c['p95'])} m) vs the paper's "
                       f"{paper:g} m and the goal {goal:g} m. {_f(g[s]['truth_outside_search_space'], pct=True)} of the truths lie "
                       f"outside the search space; on the rest the mean is {_f(r['mean'])} m (median {_f(r['median'])} m)."
                       + (" The mean is dominated by a few gross failures (see p95 and the CDF)."
                          if c["median"] is not None and c["mean"] > 2 * c["median"] else ""))
    y = g["all"]["methods"]["combined"]
    if y["yaw_mae_deg"] is not None and y["yaw_mae_deg"] > GOALS["yaw_deg"]:
        out.append(f"- **yaw**: mean |error| {_f(y['yaw_mae_deg'], 1)}° (median {_f(y['yaw_median_deg'], 1)}°) vs the goal "
                   f"{GOALS['yaw_deg']:g}°: wrong-position matches (the alley's look-alikes) carry wrong yaws; the median "
                   "is the typical case.")
    for s_ in summary["scenarios"]:
        gm = g[s_]["methods"]
        better = [METHODS[m].label for m in ("dice", "jaccard", "bf", "skyline")
                  if m in gm and gm[m]["mean"] is not None and gm[m]["mean"] <= gm["combined"]["mean"]]
        if better:
            out.append(f"- **{s_}**: the combined method is not better than {', '.join(better)} on the mean "
                       f"({_f(gm['combined']['mean'])} m vs "
                       f"{', '.join(_f(gm[m]['mean']) for m in ('dice', 'jaccard', 'bf', 'skyline') if METHODS[m].label in better)} m).")
    st = g["all"]["combined"]
    if st.get("ok", {}).get("mean") is not None:
        prec = st.get("ok_precision_5m")
        out.append(f"- **status**: `ok` answers average {_f(st['ok']['mean'])} m ({_f(prec, pct=True)} within 5 m); the rule "
                   f"flags {_f(st.get('bad_flagged_5m'), pct=True)} of the errors above 5 m"
                   + (". Confidently wrong matches (a compact posterior at a repetitive facade, or around a wrong place when "
                      "the truth is outside the region) pass it." if prec is not None and prec < 0.95 else
                      ". The price is caution: correct answers between look-alikes (the alley's repeated facades, a second "
                      "basin holding more than 20 % of the mass) are `low_confidence` too (the reasons: "
                      "[`evaluation-trust.md`](evaluation-trust.md))."))
    cov = g["all"]["combined"].get("coverage_68")
    if cov is not None and not (0.60 <= cov <= 0.76):
        out.append(f"- **68 % radius**: coverage {_f(cov, pct=True)} is outside 60-76 % at this run's temperature.")
    if mc and mc["regional"].get("level") is not None and mc["regional"]["level"] < 0.20:
        out.append(f"- **segmentation robustness**: positioning breaks down at {_f(mc['regional']['level'], pct=True)} regional error, "
                   "earlier than the paper's 25 %.")
    n_q = int((summary.get("config") or {}).get("n_queries") or 0)
    out.append("- The paper's figures come from 9 real images (3 per location) with ground truth good to ±1 m / ±2°; ours from "
               f"{n_q} synthetic queries per scene whose truths are exact and whose priors are drawn from the paper's error sizes, "
               f"not its 3 fixed priors per location. Means over {n_q} draws with heavy tails move by metres between seeds.")
    out.append("- 3DMA GNSS and WLS (Table III) are not reimplemented; the GNSS column is the drawn prior.")
    return out


# ----------------------------------------------------------------------------- regenerate


def _region_words(pr: dict) -> str:
    reg = pr.get("region")
    if reg == "auto":
        return ("the `auto` region: a disc of 2.01x the stated 68 % accuracy (the 99 % radius of an honest Gaussian) in "
                "[10, 150] m at 1 m, yaw ±3x the stated compass accuracy at 1°, escalated once to the next ring and the full "
                "yaw circle when the answer is on the rim or not trusted")
    if isinstance(reg, dict):
        return (f"preset `{reg.get('name')}` (radius {reg.get('radius_m'):g} m at {reg.get('spacing_m'):g} m, yaw "
                f"±{reg.get('yaw_range_deg'):g}° at {reg.get('yaw_step_deg'):g}°)")
    return f"preset `{reg}`"


def regenerate(*, n_queries: int = 20, n_draws: int = 60, draws_per_location: int = 6, run_dir: str | Path = "out/evaluation",
               montecarlo_dir: str | Path = "out/montecarlo", docs_dir: str | Path = "docs", preset: str = "auto",
               seed: int = 0, temperature: float | None = None, overwrite: bool = False, progress=None,
               sequences: bool = True, materials_queries: int = 6, update_queries: int = 40,
               update_scenarios=("street", "foliage", "alley")) -> Path:
    """Evaluate, calibrate, run the Monte-Carlo study and write ``docs/evaluation.md`` (see the module docs).
    ``update_scenarios``: the synthetic scenarios of the model-update study (each with its default city seed)."""
    import datetime
    import os
    import platform

    from .calibrate import calibrate_runs
    from .montecarlo import montecarlo
    from .run import evaluate
    from .updates import SCENARIOS as UPDATE_SCENARIOS

    bad = [s for s in update_scenarios if s not in UPDATE_SCENARIOS]
    if bad:
        raise ValueError(f"update_scenarios: unknown {', '.join(map(repr, bad))} (choose from {', '.join(UPDATE_SCENARIOS)})")
    t0 = time.perf_counter()
    evaluate(n_queries=n_queries, seed=seed, preset=preset, out_dir=run_dir, temperature=temperature, overwrite=overwrite,
             progress=progress)
    t1 = time.perf_counter()
    cal_path = Path(run_dir) / "params.json"
    calibrate_runs([run_dir], cal_path)
    t2 = time.perf_counter()
    if n_draws > 0:
        montecarlo(n_draws, draws_per_location=draws_per_location, seed=seed, preset="paper-imu", out_dir=montecarlo_dir,
                   overwrite=overwrite, progress=progress)
    if sequences:
        from .sequences import sequence_study

        sequence_study(seed=seed, out_dir=run_dir, overwrite=overwrite, progress=progress)
    if update_queries > 0:
        from .updates import update_study

        for sc in update_scenarios:
            update_study(n_queries=update_queries, seed=seed, out_dir=run_dir, overwrite=overwrite, progress=progress, scenario=sc)
    if materials_queries > 0:
        from .materials import materials_study

        materials_study(n_queries=materials_queries, seed=seed, out_dir=Path(run_dir) / "materials", overwrite=overwrite,
                        progress=progress)
    t3 = time.perf_counter()
    timing = {"date": datetime.date.today().isoformat(), "total_min": (t3 - t0) / 60, "evaluate_min": (t1 - t0) / 60,
              "calibrate_min": (t2 - t1) / 60, "montecarlo_min": (t3 - t2) / 60,
              "machine": f"{os.cpu_count()} CPU cores, {platform.machine()}, Python {platform.python_version()}"}
    tpath = Path(run_dir) / "regenerate-timing.json"
    old = json.loads(tpath.read_text()) if tpath.exists() else None
    # a resumed regeneration is fast; keep the timing of the longest (the complete) one
    if old is None or old.get("total_min", 0) < timing["total_min"] or overwrite:
        atomic_write_json(tpath, timing)
    else:
        timing = old
    docs = Path(docs_dir)
    return write_report(run_dir, montecarlo_dir=montecarlo_dir if n_draws > 0 else None, calibration_path=cal_path,
                        out_md=docs / "evaluation.md", img_dir=docs / "img", timing=timing)


def _print_progress(done: int, total: int, msg: str) -> None:
    print(f"[{done}/{total}] {msg}", file=sys.stderr, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m semvps.evaluate.report", description=__doc__.split("\n")[0])
    ap.add_argument("--regenerate", action="store_true", help="run evaluation + calibration + Monte-Carlo, then write the report")
    ap.add_argument("--run", default="out/evaluation", help="evaluation run folder")
    ap.add_argument("--montecarlo", default="out/montecarlo", help="Monte-Carlo run folder")
    ap.add_argument("--params", default=None, help="calibration params JSON (default: RUN/params.json)")
    ap.add_argument("--docs", default="docs", help="folder of evaluation.md (images go to DOCS/img)")
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--draws", type=int, default=60)
    ap.add_argument("--draws-per-location", type=int, default=6)
    ap.add_argument("--preset", default="auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--materials-queries", type=int, default=6, help="queries per scenario of the materials study (0: skip)")
    ap.add_argument("--no-sequences", action="store_true", help="skip the sequence study")
    a = ap.parse_args(argv)
    try:
        if a.regenerate:
            p = regenerate(n_queries=a.queries, n_draws=a.draws, draws_per_location=a.draws_per_location, run_dir=a.run,
                           montecarlo_dir=a.montecarlo, docs_dir=a.docs, preset=a.preset, seed=a.seed, overwrite=a.overwrite,
                           progress=_print_progress, sequences=not a.no_sequences, materials_queries=a.materials_queries)
        else:
            tpath = Path(a.run) / "regenerate-timing.json"
            p = write_report(a.run, montecarlo_dir=a.montecarlo, calibration_path=a.params or Path(a.run) / "params.json",
                             out_md=Path(a.docs) / "evaluation.md", img_dir=Path(a.docs) / "img",
                             timing=json.loads(tpath.read_text()) if tpath.exists() else None)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
