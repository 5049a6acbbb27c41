"""What materials buy, measured (issue 13 item 4): the paper's central claim on the same queries.

On the queries of :func:`semvps.evaluate.scenarios.draw_query` (rendered from the city's
*reality*, pedestrians and vehicles void, :func:`semvps.citymodel.phone.dynamic_as_void`;
reality != model), every case localizes through :meth:`semvps.Localizer.localize` with
``semvps.CONFIGS["auto"]`` and the prior's honest stated accuracies
(:func:`semvps.evaluate.run.eval_prior`):

* ``materials`` -- the material-labelled model and paper-palette queries (today's path;
  class compatibility on: the model has no trees, so query foliage is void);
* ``lod2``      -- the model with its materials stripped (:func:`strip_materials`: LoD2-like,
  every facade one class ``stone``, foliage faces ``others``) and the queries as a generic
  segmenter gives them (:func:`generic_segmenter`: mapped to the Cityscapes classes and back
  through the shipped ``cityscapes`` preset: glass is "building" -> stone, metal "pole" ->
  metal; the query's source can produce no glass);
* ``coarse``    -- the same LoD2 user in the ``coarse`` class set (sky / building /
  vegetation / ground, :func:`coarse_city`): the model as the coarse rules label an LoD2
  model (walls and roofs ``building``, terrain ``ground``), the queries as a generic
  segmenter sees the reality in that set (buildings ``building`` whatever their material,
  trees ``vegetation``, streets ``ground``), matched with the coarse set's Table I
  (:func:`semvps.likelihood.params_for_class_set`);
* ``skyline``   -- skyline matching [21] (``CONFIGS["skyline"]``) on the material model;
* ``no-compat`` -- (the scenarios in ``compat_scenarios``, default foliage) the ``materials``
  case with the compatibility rule off (``class_compat=False``: query foliage counts as a
  mismatch against every candidate, the behaviour before issue 13).

Per case: mean / median horizontal error, mean |yaw| error, share within 2 m, and the share
of the queries within 2 m whose status is ``ok``. One JSON record per query
(``OUT/records/<scenario>-<index>.json``, atomic writes); a rerun keeps the cases already
recorded and adds what is missing. :func:`materials_markdown` writes the tables.

    from semvps.evaluate.materials import materials_study, materials_markdown
    res = materials_study(n_queries=6, out_dir="out/materials")
    print(materials_markdown(res))
"""

from __future__ import annotations

import json
import math
import platform
import statistics
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..classes import MATERIALS, VOID
from ..frames import Pose, wrap_deg
from ..io import atomic_write_json, atomic_write_text, check_resume
from .scenarios import PAPER_CAMERA, SCENARIOS, draw_query

__all__ = ["CASES", "CASE_LABELS", "strip_materials", "generic_segmenter", "coarse_city", "materials_study", "summarize_materials",
           "materials_markdown", "load_materials_study"]

#: The cases, in table order (``no-compat`` only for ``compat_scenarios``).
CASES: tuple[str, ...] = ("materials", "lod2", "coarse", "skyline", "no-compat")
CASE_LABELS = {
    "materials": "materials model + paper-palette query",
    "lod2": "LoD2-like model (materials stripped) + generic segmenter (Cityscapes)",
    "coarse": "LoD2-like model + generic segmenter, coarse class set (sky / building / vegetation / ground), its Table I",
    "skyline": "skyline matching [21]",
    "no-compat": "materials model + paper-palette query, compatibility rule off",
}
#: What a Cityscapes-trained segmenter calls each paper class (it has no glass class).
CITYSCAPES_OF_MATERIAL = {"sky": "sky", "stone": "building", "glass": "building", "metal": "pole",
                          "foliage": "vegetation", "others": "road"}
#: A query counts as right within this horizontal error.
RIGHT_M = 2.0
#: Record keys that must match to resume a run.
_RESUME_KEYS = ("seed", "working_width_px", "camera", "query_source", "version")
_VERSION = 1

Progress = Callable[[int, int, str], None]


# ----------------------------------------------------------------------------- the two LoD2-like inputs


def _strip_lut() -> np.ndarray:
    lut = np.full(256, VOID, dtype=np.uint8)
    m = MATERIALS
    for n in m.names:
        lut[m.id(n)] = m.id({"glass": "stone", "metal": "stone", "foliage": "others"}.get(n, n))
    return lut


def strip_materials(scene):
    """The scene as an LoD2 model without materials would load: facade materials (stone,
    glass, metal) all ``stone``, foliage ``others``, the rest (roofs, ground: others; sky;
    void) as they are. Geometry shared, not copied; label textures go through the same table.
    Only for the paper's class set."""
    if scene.class_set != MATERIALS:
        raise ValueError(f"strip_materials: scene {scene.name!r} has class set {scene.class_set.name!r}; "
                         "it strips the paper's materials only")
    from ..classcompat import remap_scene

    return replace(remap_scene(scene, _strip_lut()), name=f"{scene.name}-lod2")


def _generic_lut() -> tuple[np.ndarray, tuple[int, ...]]:
    from ..segment.mappings import cityscapes_labels, cityscapes_mapping

    labels = cityscapes_labels()
    back = cityscapes_mapping(MATERIALS).class_lut(MATERIALS)  # the shipped preset: Cityscapes class -> material
    lut = np.full(256, VOID, dtype=np.uint8)
    for n in MATERIALS.names:
        lut[MATERIALS.id(n)] = back[labels.index(CITYSCAPES_OF_MATERIAL[n])]
    producible = tuple(sorted(cityscapes_mapping(MATERIALS).output_classes(MATERIALS)))
    return lut, producible


def generic_segmenter(labels: np.ndarray) -> tuple[np.ndarray, tuple[int, ...]]:
    """A paper-class label image as a generic (Cityscapes) segmenter's output read back through
    the shipped ``cityscapes`` preset: (labels, the classes that source can produce).
    Glass becomes stone (both "building"); metal stays metal ("pole"); void stays void."""
    lut, producible = _generic_lut()
    return lut[np.asarray(labels, dtype=np.uint8)], producible


def coarse_city(city):
    """(model, reality) of a synthetic city in the ``coarse`` class set: buildings (walls, roofs,
    doors) ``building``, the ground ``ground``, trees ``vegetation``; the reality's pedestrians
    and vehicles void (a generic segmenter's people and cars are void in the coarse presets).
    What the coarse rules make of an LoD2 model, and what a generic segmenter sees."""
    from ..api import scene_in_class_set
    from ..citymodel.phone import dynamic_as_void
    from ..citymodel.synthetic import is_building_id
    from ..classes import COARSE

    real = dynamic_as_void(city.reality)
    return (scene_in_class_set(city.model, COARSE, building_faces=is_building_id(city.model.face_object)),
            scene_in_class_set(real, COARSE, building_faces=is_building_id(real.face_object)))


def coarse_query(q, reality_caster) -> np.ndarray:
    """Query ``q`` (:func:`draw_query`) as the coarse reality renders it at the same truth and camera."""
    from ..query import to_working_resolution

    full = reality_caster.perspective(q.truth, PAPER_CAMERA).labels
    return to_working_resolution(full, PAPER_CAMERA, q.intrinsics.width)[0] if q.intrinsics.width < PAPER_CAMERA.width else full


# ----------------------------------------------------------------------------- one query


def _case_record(loc, q, labels, producible, cfg) -> dict:
    from ..localize import LocalizeError
    from ..query import Query
    from .run import eval_prior

    t0 = time.perf_counter()
    query = Query(labels, q.intrinsics, source="evaluation", producible_classes=producible, class_set=loc.scene.class_set)
    try:
        res = loc.localize(query, eval_prior(loc, q), cfg)
    except LocalizeError as e:
        d = math.hypot(q.prior.position_m[0] - q.truth.position_m[0], q.prior.position_m[1] - q.truth.position_m[1])
        return {"failed": True, "status": "failed", "reason": str(e), "horizontal_error_m": d,
                "yaw_error_deg": float(wrap_deg(q.prior.yaw_deg - q.truth.yaw_deg)), "time_s": time.perf_counter() - t0}
    e: Pose = res.pose
    rep = res.search_report.to_json()
    return {
        "failed": False, "status": res.status, "reason": res.reason,
        "pose": {"position_local_m": [float(v) for v in e.position_m], "yaw_deg": float(e.yaw_deg)},
        "horizontal_error_m": float(math.hypot(e.position_m[0] - q.truth.position_m[0], e.position_m[1] - q.truth.position_m[1])),
        "yaw_error_deg": float(wrap_deg(e.yaw_deg - q.truth.yaw_deg)),
        "likelihood": float(res.scores["likelihood"]), "class_set": res.class_set,
        "classes_used": list(res.classes_used) if res.classes_used is not None else None,
        "warnings": list(res.warnings), "region_radius_m": float(rep["region"]["radius_m"]),
        "region_yaw_range_deg": float(rep["region"]["yaw_range_deg"]),
        "escalated": bool(any(x.get("taken") for x in rep["escalations"])),
        "time_s": time.perf_counter() - t0,
    }


def _case_config(case: str):
    from ..api import CONFIGS

    if case == "skyline":
        return CONFIGS["skyline"]
    if case == "no-compat":
        return CONFIGS["auto"].with_(name="auto-no-compat", class_compat=False)
    return CONFIGS["auto"]


def _run_case(case: str, q, locs: dict) -> dict:
    labels = q.query
    producible = None
    if case == "lod2":
        labels, producible = generic_segmenter(labels)
    if case == "coarse":
        labels = coarse_query(q, locs["coarse-reality"])
    loc = locs[case if case in ("lod2", "coarse") else "materials"]
    return _case_record(loc, q, labels, producible, _case_config(case))


# ----------------------------------------------------------------------------- the study


def _record_name(scenario: str, index: int) -> str:
    return f"{scenario}-{int(index):03d}"


def materials_study(
    scenarios=SCENARIOS,
    n_queries: int = 6,
    seed: int = 0,
    out_dir: str | Path = "out/materials",
    *,
    compat_scenarios=("foliage",),
    working_width_px: int = 250,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> dict:
    """Run every case on ``n_queries`` queries per scenario (see the module docstring).

    Returns ``{"config", "records", "summary", "timing_s"}``; ``summary[scenario][case]`` as
    :func:`summarize_materials`. Records already in ``out_dir`` (same seed, camera and working
    width) are kept, and only their missing cases are run (``overwrite=True`` redoes all).
    """
    from ..api import Localizer
    from ..citymodel import synthetic
    from ..citymodel.phone import dynamic_as_void
    from ..render import RayCaster

    t_all = time.perf_counter()
    scenarios = tuple(scenarios)
    bad = [s for s in scenarios if s not in SCENARIOS]
    if bad or not scenarios:
        raise ValueError(f"unknown scenarios {bad} (choose from {', '.join(SCENARIOS)})")
    if int(n_queries) < 1:
        raise ValueError(f"n_queries must be >= 1, got {n_queries}")
    compat_scenarios = tuple(s for s in compat_scenarios)
    bad = [s for s in compat_scenarios if s not in SCENARIOS]
    if bad:
        raise ValueError(f"unknown compat_scenarios {bad} (choose from {', '.join(SCENARIOS)})")
    out = Path(out_dir)
    cfg = {
        "version": _VERSION, "scenarios": list(scenarios), "n_queries": int(n_queries), "seed": int(seed),
        "compat_scenarios": list(compat_scenarios), "working_width_px": int(working_width_px),
        "camera": {"fov_deg": round(PAPER_CAMERA.diagonal_fov_deg, 6), "width": PAPER_CAMERA.width, "height": PAPER_CAMERA.height},
        "query_source": "reality (dynamic objects void)", "config": "auto", "prior": "stated accuracies (eval_prior)",
        "cases": {c: CASE_LABELS[c] for c in CASES},
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "processor": platform.machine()},
    }
    cpath = out / "config.json"
    check_resume(cpath, cfg, _RESUME_KEYS, overwrite=overwrite, where=out, what="a materials study")
    (out / "records").mkdir(parents=True, exist_ok=True)
    atomic_write_json(cpath, cfg)

    total = len(scenarios) * int(n_queries)
    done = 0
    records: list[dict] = []
    for sc in scenarios:
        cases = [c for c in CASES if c != "no-compat" or sc in compat_scenarios]
        city = synthetic.make_city(sc, int(seed))
        locs: dict = {}
        real_rc = None
        try:
            for i in range(int(n_queries)):
                path = out / "records" / f"{_record_name(sc, i)}.json"
                rec = json.loads(path.read_text()) if path.exists() and not overwrite else None
                missing = cases if rec is None else [c for c in cases if c not in rec.get("cases", {})]
                if missing:
                    if not locs:
                        locs["materials"] = Localizer(city.model)
                        locs["lod2"] = Localizer(strip_materials(city.model))
                        if "coarse" in cases:
                            coarse_model, coarse_real = coarse_city(city)
                            locs["coarse"] = Localizer(coarse_model)
                            locs["coarse-reality"] = RayCaster(coarse_real)
                        real_rc = RayCaster(dynamic_as_void(city.reality))
                    q = draw_query(city, sc, i, seed=int(seed), model_caster=locs["materials"].caster,
                                   reality_caster=real_rc, working_width_px=int(working_width_px), source="reality")
                    if rec is None:
                        valid = q.query != VOID
                        rec = {**q.to_json(), "query_valid_share": float(valid.mean()),
                               "query_foliage_share": float((q.query == MATERIALS.id("foliage")).mean()), "cases": {}}
                    for c in missing:
                        rec["cases"][c] = _run_case(c, q, locs)
                        atomic_write_json(path, rec)  # per case: an interrupted query keeps what it did
                records.append(rec)
                done += 1
                if progress:
                    msg = ", ".join(f"{c} {rec['cases'][c]['horizontal_error_m']:.1f} m" for c in cases)
                    progress(done, total, f"{sc} #{i}: {msg}" + (" (kept)" if not missing else ""))
        finally:
            for loc in locs.values():
                loc.close()
            if real_rc is not None:
                real_rc.close()
    result = {"config": cfg, "records": records, "summary": summarize_materials(records),
              "timing_s": {"total_s": time.perf_counter() - t_all}}
    atomic_write_json(out / "materials.json", {k: v for k, v in result.items() if k != "records"})
    atomic_write_text(out / "materials.md", materials_markdown(result))
    return result


def load_materials_study(out_dir: str | Path) -> dict:
    """Read a folder written by :func:`materials_study` (config and every record)."""
    d = Path(out_dir)
    if not (d / "config.json").exists():
        raise FileNotFoundError(f"{d} is not a materials study (no config.json)")
    cfg = json.loads((d / "config.json").read_text())
    order = {s: k for k, s in enumerate(SCENARIOS)}
    recs = [json.loads(p.read_text()) for p in sorted((d / "records").glob("*.json"))]
    recs.sort(key=lambda r: (order.get(r["scenario"], 99), r["index"]))
    timing = {}
    if (d / "materials.json").exists():
        timing = json.loads((d / "materials.json").read_text()).get("timing_s", {})
    return {"config": cfg, "records": recs, "summary": summarize_materials(recs), "timing_s": timing}


# ----------------------------------------------------------------------------- summary and table


def _stats(rows: list[dict]) -> dict:
    h = [float(r["horizontal_error_m"]) for r in rows]
    y = [abs(float(r["yaw_error_deg"])) for r in rows]
    right = [r for r in rows if not r.get("failed") and float(r["horizontal_error_m"]) <= RIGHT_M]
    ok_right = [r for r in right if r.get("status") == "ok"]
    wrong = [r for r in rows if r.get("failed") or float(r["horizontal_error_m"]) > RIGHT_M]
    ok_wrong = [r for r in wrong if r.get("status") == "ok"]
    used = Counter(tuple(r["classes_used"]) for r in rows if r.get("classes_used"))
    return {
        "n": len(rows),
        "mean_m": statistics.fmean(h) if h else None,
        "median_m": statistics.median(h) if h else None,
        "mean_abs_yaw_deg": statistics.fmean(y) if y else None,
        "within_2m": len(right) / len(rows) if rows else None,
        "n_within_2m": len(right),
        "ok_among_within_2m": (len(ok_right) / len(right)) if right else None,
        "n_over_2m": len(wrong),
        "ok_among_over_2m": (len(ok_wrong) / len(wrong)) if wrong else None,
        "ok": sum(r.get("status") == "ok" for r in rows) / len(rows) if rows else None,
        "failed": sum(bool(r.get("failed")) for r in rows),
        "mean_time_s": statistics.fmean(float(r.get("time_s", 0.0)) for r in rows) if rows else None,
        "classes_used": [list(k) for k, _ in used.most_common()],
    }


def summarize_materials(records: list[dict]) -> dict:
    """``{scenario | "all": {case: stats}}`` (stats: n, mean_m, median_m, mean_abs_yaw_deg,
    within_2m, n_within_2m, ok_among_within_2m, n_over_2m, ok_among_over_2m (wrong answers that
    still say ``ok``), ok, failed, mean_time_s, classes_used)."""
    out: dict = {}
    scen = [s for s in SCENARIOS if any(r["scenario"] == s for r in records)]
    for s in scen + ["all"]:
        rs = [r for r in records if s == "all" or r["scenario"] == s]
        out[s] = {}
        for c in CASES:
            rows = [r["cases"][c] for r in rs if c in r.get("cases", {})]
            if rows:
                out[s][c] = _stats(rows)
    return out


def _f(v, fmt="{:.2f}") -> str:
    return "–" if v is None else fmt.format(v)


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def materials_markdown(result: dict) -> str:
    """The study as Markdown: set-up, one row per scenario and case, the compatibility rule on
    vs off, and the issue's goals (met or missed, whichever way it comes out)."""
    cfg = result.get("config", {})
    summ = result.get("summary") or summarize_materials(result.get("records", []))
    n = cfg.get("n_queries", "?")
    lines = [
        "## What materials buy: material model vs LoD2-like model vs skyline",
        "",
        f"Module `semvps.evaluate.materials` (`materials_study`), seed {cfg.get('seed', 0)}, {n} queries per scenario, "
        "the same queries in every case: rendered from the city's reality (trees, re-clad facades; pedestrians and "
        "vehicles void) by the paper's camera, matched at "
        f"{cfg.get('working_width_px', 250)} px wide; every case through `semvps.Localizer.localize` with "
        "`CONFIGS[\"auto\"]` (search region from the prior's stated accuracies, escalation on) and Table I.",
        "",
        "- **materials**: the material-labelled model and paper-palette queries (today's path; the model has no trees, "
        "so the compatibility rule makes query foliage void).",
        "- **LoD2**: the model with its materials stripped (every facade `stone`, glass / metal faces `stone`, "
        "foliage `others`), queries from a generic segmenter (paper classes -> Cityscapes -> back through the shipped "
        "`cityscapes` preset: glass is `building` -> stone, metal is `pole` -> metal, foliage is `vegetation`; "
        "the compatibility rule matches sky / stone / others).",
        "- **coarse**: the same LoD2 user in the `coarse` class set (sky / building / vegetation / ground): walls and "
        "roofs `building`, terrain `ground`; the queries as a generic segmenter sees the reality in that set (buildings "
        "`building` whatever their material, trees `vegetation`); the coarse set's default Table I "
        "(`semvps.likelihood.params_for_class_set`: the paper's; the fit in `likelihood_coarse_fitted.json` ranked "
        "worse, README).",
        "- **skyline**: skyline matching [21] (`CONFIGS[\"skyline\"]`) on the material model.",
        "- **no compat**: the materials case with `Config(class_compat=False)` (query foliage counts as a mismatch).",
        "",
        "Status columns: the share of the queries within 2 m whose answer says `ok` (and how many are within 2 m), "
        "and the share of the wrong answers (> 2 m) that still say `ok`.",
        "",
        "| scenario | case | n | mean (m) | median (m) | mean \\|yaw\\| (°) | ≤ 2 m | status ok among ≤ 2 m | "
        "status ok among > 2 m | failed | time / query (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    names = {"materials": "materials", "lod2": "LoD2 + generic segmenter", "coarse": "LoD2 + generic segmenter, coarse set",
             "skyline": "skyline [21]",
             "no-compat": "materials, no compat rule"}
    for s, cases in summ.items():
        for c in CASES:
            st = cases.get(c)
            if st is None:
                continue
            ok = f"{_pct(st['ok_among_within_2m'])} ({st['n_within_2m']})"
            ok_wrong = f"{_pct(st.get('ok_among_over_2m'))} ({st.get('n_over_2m', '?')})"
            lines.append(f"| {s} | {names[c]} | {st['n']} | {_f(st['mean_m'])} | {_f(st['median_m'])} | "
                         f"{_f(st['mean_abs_yaw_deg'], '{:.1f}')} | {_pct(st['within_2m'])} | {ok} | {ok_wrong} | "
                         f"{st['failed']} | {_f(st['mean_time_s'], '{:.1f}')} |")
    lines.append("")
    # the compatibility rule on vs off, same queries
    pairs = [(s, cases["materials"], cases["no-compat"]) for s, cases in summ.items()
             if s != "all" and "materials" in cases and "no-compat" in cases]
    if pairs:
        lines += ["Class compatibility rule on vs off (same queries; foliage void where the model has none):", "",
                  "| scenario | n | rule on: mean (m) | rule off: mean (m) | rule on: median (m) | rule off: median (m) | "
                  "on: ≤ 2 m | off: ≤ 2 m |", "|---|---|---|---|---|---|---|---|"]
        for s, on, off in pairs:
            lines.append(f"| {s} | {on['n']} | {_f(on['mean_m'])} | {_f(off['mean_m'])} | {_f(on['median_m'])} | "
                         f"{_f(off['median_m'])} | {_pct(on['within_2m'])} | {_pct(off['within_2m'])} |")
        lines.append("")
    goals = []
    fol = summ.get("foliage", {}).get("materials")
    if fol and fol["mean_m"] is not None:
        goals.append(f"- foliage, compatibility rule on, `auto`: mean {fol['mean_m']:.2f} m — "
                     f"{'**meets**' if fol['mean_m'] <= 3.0 else '**misses**'} the goal of ≤ 3.0 m.")
    for case, what in (("lod2", ""), ("coarse", " (coarse class set, its Table I)")):
        st = summ.get("street", {}).get(case)
        if st and st["mean_m"] is not None:
            okv = st["ok_among_within_2m"]
            goals.append(f"- street, materials stripped + generic segmenter{what}, `auto`: mean {st['mean_m']:.2f} m — "
                         f"{'**meets**' if st['mean_m'] <= 2.0 else '**misses**'} the goal of ≤ 2.0 m; status ok in "
                         f"{_pct(okv)} of the queries within 2 m — "
                         f"{'**meets**' if okv is not None and okv >= 0.8 else '**misses**'} the goal of ≥ 80 %.")
    for s, cases in summ.items():
        if s == "all" or "materials" not in cases or "lod2" not in cases:
            continue
        a, b = cases["materials"]["mean_m"], cases["lod2"]["mean_m"]
        if a is not None and b is not None:
            word = "better" if a < b else "worse" if a > b else "the same"
            goals.append(f"- {s}: materials {a:.2f} m vs LoD2 {b:.2f} m mean — materials are **{word}** here.")
    if goals:
        lines += ["Goals (issue 13) and the paper's claim, whichever way it comes out"
                  f"{' (small sample: ' + str(n) + ' queries per scenario)' if isinstance(n, int) and n < 30 else ''}:", ""]
        lines += goals
        lines.append("")
    search_s = sum(st["mean_time_s"] * st["n"] for s, cases in summ.items() if s != "all" for st in cases.values()
                   if st["mean_time_s"] is not None)
    t = result.get("timing_s", {}).get("total_s")
    run = f"; this invocation {t / 60:.1f} min wall-clock (it keeps the records already in its folder)" if t is not None else ""
    lines += [f"Localization time, every query and case: {search_s / 60:.1f} min{run}.", ""]
    return "\n".join(lines)
