"""``semvps evaluate`` and ``semvps calibrate``: the paper's comparison on the synthetic
scenes, and the fit of Table I and the posterior temperature from its runs."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .common import UserError, out_console, progress_bar, user_errors


def evaluate(
    scenario: str = typer.Option("all", help="street | foliage | alley | all, or a comma-separated list"),
    queries: int = typer.Option(30, help="queries per scenario"),
    seed: int = typer.Option(0, help="seed of the cities and of the queries"),
    noise: str = typer.Option("ideal", help="ideal | elastic:ALPHA[:SIGMA] (pixels at the working resolution)"),
    preset: str = typer.Option(
        "auto", help="configuration of the combined method (auto: region from the stated accuracy; paper-imu: the paper's fixed space)",
    ),
    out: Path = typer.Option(Path("out/evaluation"), help="run folder (resumable: finished queries are kept; "
                                                        "the methods a kept query lacks are run and added)"),
    methods: str = typer.Option("all", help="all (every method but optimistic-likelihood) | comma-separated names of "
                                              "combined,paper-likelihood,paper-imu,optimistic,optimistic-likelihood,dice,jaccard,bf,"
                                              "skyline,gnss"),
    search: str = typer.Option("auto", help="auto (fast if available) | fast | exact"),
    params: Optional[Path] = typer.Option(None, help="likelihood params JSON from `semvps calibrate` (default: paper Table I)"),
    temperature: Optional[float] = typer.Option(None, help="posterior temperature (default: the params file's, else built in)"),
    query_source: str = typer.Option("reality", help="reality | model (the ideal case)"),
    overwrite: bool = typer.Option(False, help="redo queries already in the run folder"),
    report: Optional[Path] = typer.Option(None, help="also write a Markdown report here (plots in its img/ folder)"),
    sequences: bool = typer.Option(False, "--sequences", help="also run the sequence study (walks, a burst): single vs online vs smoothed"),
):
    """The paper's comparison (Tables III and VI) on the synthetic scenes: every method on the same queries."""
    from ..evaluate import evaluate as run_evaluate
    from ..evaluate.report import table_iii_markdown, table_vi_markdown, write_report, write_tables
    from ..likelihood import PAPER_TABLE_I

    with user_errors():
        scen = ("street", "foliage", "alley") if scenario == "all" else tuple(s.strip() for s in scenario.split(",") if s.strip())
        ms = None if methods == "all" else tuple(m.strip() for m in methods.split(",") if m.strip())
        with progress_bar("evaluate", "queries") as upd:
            r = run_evaluate(scen, queries, seed, noise, preset, out, methods=ms, search=search,
                             params=params if params is not None else PAPER_TABLE_I, temperature=temperature,
                             query_source=query_source, overwrite=overwrite, progress=lambda d, t, msg: upd(d, t))
        s = r.summary()
        files = write_tables(s, out)
        if sequences:
            from ..evaluate.sequences import sequence_study, sequences_markdown

            with progress_bar("sequences", "sequences") as upd:
                seq = sequence_study(seed=seed, out_dir=out, overwrite=overwrite, progress=lambda d, t, msg: upd(d, t))
            out_console.print(sequences_markdown(seq), highlight=False)
        if report is not None:
            files["report"] = str(write_report(out, out_md=report, calibration_path=params))
    if not out_console.is_terminal:
        out_console.width = 160
    out_console.print(table_iii_markdown(s), highlight=False)
    out_console.print(table_vi_markdown(s), highlight=False)
    c = s["groups"]["all"]["combined"]
    out_console.print(f"{len(r.records)} queries; truth inside the 68 % radius: {100 * c['coverage_68']:.0f} %; "
                      f"status ok/low_confidence/failed: {c['status']['ok']}/{c['status']['low_confidence']}/{c['status']['failed']}")
    for k, v in files.items():
        out_console.print(f"wrote {k}: {v}")


def calibrate(
    runs: list[Path] = typer.Argument(..., help="evaluation run folders (from `semvps evaluate`)"),
    out: Path = typer.Option(..., "--out", help="params JSON to write (give it to localize/evaluate --params)"),
    no_temperature: bool = typer.Option(False, help="fit Table I only, not the posterior temperature"),
    target_coverage: float = typer.Option(0.68, help="coverage the 68 % radius should reach"),
    class_set: str = typer.Option(
        "materials", help="class set to fit Table I in: materials (the runs' scores) | coarse (their ground truths re-rendered "
        "in the coarse set; no temperature fit)",
    ),
):
    """Fit Table I (Gaussian per metric at the ground truth) and the posterior temperature from runs."""
    from ..evaluate.calibrate import CALIBRATED_SETS, calibrate_runs
    from ..likelihood import PAPER_TABLE_I

    with user_errors():
        if class_set not in CALIBRATED_SETS:
            raise UserError(f"--class-set {class_set}: choose from {', '.join(CALIBRATED_SETS)} (fine keeps the paper's Table I: "
                            "the synthetic cities carry no fine-only materials)")
        cmd = " ".join(["semvps calibrate", *(str(r) for r in runs), "--out", str(out)]
                       + (["--class-set", class_set] if class_set != "materials" else [])
                       + (["--no-temperature"] if no_temperature else []))
        cal = calibrate_runs(runs, out, fit_temp=not no_temperature, target_coverage=target_coverage, class_set=class_set,
                             source=cmd)
    tab = Table(title=f"Table I from {cal.n_queries} ground truths" + (f", class set {class_set}" if class_set != "materials" else ""))
    for c in ("metric", "mean", "std", "paper mean", "paper std"):
        tab.add_column(c, justify="right")
    for m in ("dice", "jaccard", "bf"):
        g, p = getattr(cal.params, m), getattr(PAPER_TABLE_I, m)
        tab.add_row(m, f"{g.mean:.4f}", f"{g.std:.4f}", f"{p.mean:.4f}", f"{p.std:.4f}")
    out_console.print(tab)
    if cal.temperature_fit:
        t = cal.temperature_fit
        held = f"{100 * t['heldout_coverage']:.0f} %" if t.get("heldout_coverage") is not None else "n/a"
        out_console.print(f"posterior temperature {t['temperature']:g}: truth inside the 68 % radius in {100 * t['coverage']:.0f} % "
                          f"of {t['n_queries']} queries (held-out {held})")
    out_console.print(f"wrote {out}")
