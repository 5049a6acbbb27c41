"""Calibration from evaluation runs: Table I (Gaussian per metric) and the posterior temperature.

* Table I (paper §3.10): the paper fits a Gaussian to each metric's scores *at the ground
  truth* of its 9 test images and uses its CDF in eq. 19.  Every evaluation record holds
  the scores of the candidate image rendered at the exact truth pose against the query
  (``truth_scores``); :func:`fit_table_i` takes their mean and sample standard deviation.
* The posterior temperature beta (:mod:`semvps.uncertainty`): from the stored likelihood
  arrays, for each beta on a grid, the 68 % radius around each query's estimate and
  whether it holds the truth; the fitted beta is the one whose coverage is closest to
  68 % (ties: the lower negative log posterior density at the truth).  A two-fold split
  (even / odd query indices) reports the held-out coverage too.  This is the temperature of
  the posterior's *spread* (what the status reads).  The 68 % radius the engine reports for
  a refined answer is the basin's (:mod:`semvps.local_accuracy`), whose constants were fitted
  apart (``docs/evaluation-trust.md``) and are not refitted here.

* Table I of another class set (``class_set="coarse"``): the runs' ground truths (scenario,
  index, truth pose, camera, working width, noise) re-rendered in that set -- the query from
  the city's reality as a generic segmenter sees it, the candidate from the model as its
  rules label it (:func:`semvps.evaluate.materials.coarse_city`), class compatibility
  applied as :meth:`semvps.Localizer.localize` does -- and scored. The posterior
  temperature is not refitted then (the runs' likelihood arrays are the paper set's).
  ``fine``: the synthetic cities carry no concrete, wood nor brick, so a fit in ``fine``
  would be the paper set's fit again; ``fine`` keeps the paper's Table I.

The params JSON written by :func:`calibrate` is what ``LikelihoodParams.load`` reads
(``dice`` / ``jaccard`` / ``bf`` with ``mean`` and ``std``, ``source``), plus
``posterior_temperature`` (read by :func:`semvps.uncertainty.load_temperature`) and a
``calibration`` section with the details.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import atomic_write_json
from ..likelihood import PAPER_TABLE_I, Gaussian, LikelihoodParams
from .. import uncertainty as unc

__all__ = ["TEMPERATURE_GRID", "Calibration", "fit_table_i", "load_records", "load_arrays", "coverage_curve",
           "fit_temperature", "calibrate", "calibrate_runs", "truth_scores_in_class_set", "CALIBRATED_SETS"]

#: Class sets :func:`calibrate_runs` can re-score the synthetic ground truths in (besides the paper's).
CALIBRATED_SETS = ("materials", "coarse")

#: Temperatures tried by :func:`fit_temperature` (log-spaced 1 .. 1000).
TEMPERATURE_GRID = tuple(float(v) for v in np.round(np.logspace(0, 3, 31), 3))
_METRICS = ("dice", "jaccard", "bf")


def fit_table_i(scores: np.ndarray, source: str = "fitted") -> LikelihoodParams:
    """(N, 3) [dice, jaccard, bf] scores at the true pose -> their Gaussians (mean, sample std)."""
    s = np.asarray(scores, dtype=float)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"scores must be (N, 3) [dice, jaccard, bf], got shape {s.shape}")
    s = s[np.isfinite(s).all(axis=1)]
    if len(s) < 2:
        raise ValueError(f"need at least 2 scored ground truths to fit Table I, got {len(s)}")
    mu = s.mean(axis=0)
    sd = np.maximum(s.std(axis=0, ddof=1), 1e-6)
    return LikelihoodParams(*(Gaussian(float(m), float(d)) for m, d in zip(mu, sd)), source=source)


def load_records(run_dirs) -> list[dict]:
    from .run import load_run

    dirs = [run_dirs] if isinstance(run_dirs, (str, Path)) else list(run_dirs)
    if not dirs:
        raise ValueError("no run folders given")
    out: list[dict] = []
    for d in dirs:
        r = load_run(d)
        for rec in r.records:
            rec = dict(rec)
            rec["_run_dir"] = str(d)
            out.append(rec)
    if not out:
        raise ValueError(f"no query records in {', '.join(str(d) for d in dirs)}")
    return out


def load_arrays(rec: dict) -> dict | None:
    from .run import arrays_path

    p = arrays_path(rec["_run_dir"], rec["scenario"], rec["index"])
    if not p.exists():
        return None
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def _query_eval(arr: dict, temperature: float, density=None) -> tuple[bool, float, float]:
    """(truth inside the 68 % radius, the radius, -log posterior density at the truth);
    ``density``: the prior density the judge used (:func:`semvps.evaluate.run.record_density`),
    else a Gaussian GNSS prior of the drawn sigma."""
    from .run import posterior_from_arrays

    post = posterior_from_arrays(arr, temperature, density)
    est, truth = arr["estimate_xy_m"], arr["truth_xy_m"]
    r = unc.radius_containing(post, est)
    inside = bool(math.hypot(*(truth - est)) <= r)
    w = post.position_weights
    d = np.abs(post.positions_m[:, :2] - truth).max(axis=1)
    s = post.spacing_m
    cell = d <= 0.5 * s + 1e-9
    dens = float(w[cell].sum()) / s**2 if cell.any() else 0.0
    return inside, r, -math.log(max(dens, 1e-8))


def coverage_curve(arrays: list[dict], temperatures=TEMPERATURE_GRID, densities: list | None = None) -> dict:
    """Per temperature: coverage of the 68 % radius, median radius, mean NLL at the truth
    (``densities``: each query's prior density, as the judge used it)."""
    rows = []
    dens = densities if densities is not None else [None] * len(arrays)
    for t in temperatures:
        ev = [_query_eval(a, float(t), d) for a, d in zip(arrays, dens)]
        rows.append({"temperature": float(t), "coverage": float(np.mean([e[0] for e in ev])),
                     "median_radius_m": float(np.median([e[1] for e in ev])), "mean_nll": float(np.mean([e[2] for e in ev])),
                     "inside": [bool(e[0]) for e in ev]})
    return {"rows": rows}


def _pick(rows: list[dict], idx: np.ndarray, target: float) -> dict:
    best = None
    for r in rows:
        cov = float(np.mean(np.asarray(r["inside"])[idx])) if len(idx) else float("nan")
        key = (round(abs(cov - target), 6), r["mean_nll"])
        if best is None or key < best[0]:
            best = (key, r, cov)
    return {"temperature": best[1]["temperature"], "coverage": best[2]}


def fit_temperature(arrays: list[dict], target: float = 0.68, temperatures=TEMPERATURE_GRID,
                    densities: list | None = None) -> dict:
    """The temperature whose 68 % radius covers the truth closest to ``target`` (see the module
    docs); ``densities``: each query's prior density as the judge used it (the engine's
    heavy-tailed GNSS x compass, :func:`semvps.evaluate.run.record_density`)."""
    if not arrays:
        raise ValueError("no likelihood arrays to fit the temperature from")
    curve = coverage_curve(arrays, temperatures, densities)
    rows = curve["rows"]
    n = len(arrays)
    allidx = np.arange(n)
    fit = _pick(rows, allidx, target)
    best_nll = min(rows, key=lambda r: r["mean_nll"])
    # two-fold split: fit on one half, measure the coverage on the other
    held = []
    for a, b in ((allidx[0::2], allidx[1::2]), (allidx[1::2], allidx[0::2])):
        if len(a) and len(b):
            t = _pick(rows, a, target)["temperature"]
            r = next(r for r in rows if r["temperature"] == t)
            held.extend(np.asarray(r["inside"])[b].tolist())
    return {
        "temperature": fit["temperature"], "coverage": fit["coverage"], "target": target, "n_queries": n,
        "heldout_coverage": float(np.mean(held)) if held else None,
        "nll_optimal_temperature": best_nll["temperature"],
        "curve": [{k: v for k, v in r.items() if k != "inside"} for r in rows],
    }


def _run_config(run_dir: str) -> dict:
    p = Path(run_dir) / "config.json"
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read the run's configuration {p}: {e}") from None


def truth_scores_in_class_set(recs: list[dict], class_set: str) -> np.ndarray:
    """(N, 3) [dice, jaccard, bf] at each record's ground truth, re-rendered in ``class_set``
    (see the module docstring); records in the order given."""
    from ..api import Localizer
    from ..camera import Intrinsics
    from ..citymodel import synthetic
    from ..classcompat import resolve_for_scene
    from ..classes import get_class_set
    from ..frames import Pose
    from ..metrics import QueryScorer
    from ..query import to_working_resolution
    from ..render import RayCaster
    from .materials import coarse_city
    from .noise import parse_noise
    from .scenarios import query_rng

    cs = get_class_set(class_set)
    if cs.name not in CALIBRATED_SETS or cs.name == "materials":
        raise ValueError(f"class set {cs.name!r}: re-scoring the synthetic ground truths is implemented for "
                         f"{', '.join(s for s in CALIBRATED_SETS if s != 'materials')} (the paper's set: use the runs' own scores)")
    out = np.full((len(recs), 3), np.nan)
    by_city: dict[tuple[str, int], list[int]] = {}
    cfgs = {d: _run_config(d) for d in {r["_run_dir"] for r in recs}}
    for k, r in enumerate(recs):
        by_city.setdefault((r["scenario"], int(cfgs[r["_run_dir"]]["seed"])), []).append(k)
    for (scen, seed), idx in by_city.items():
        city = synthetic.make_city(scen, seed)
        model, real = coarse_city(city)
        with Localizer(model) as loc, RayCaster(real) as real_rc:
            for k in idx:
                r, cfg = recs[k], cfgs[recs[k]["_run_dir"]]
                cam = cfg["camera"]
                k_full = Intrinsics.from_fov(float(cam["fov_deg"]), int(cam["width"]), int(cam["height"]))
                t = r["truth"]
                truth = Pose(tuple(t["position_local_m"]), t["yaw_deg"], t["pitch_deg"], t["roll_deg"])
                q = real_rc.perspective(truth, k_full).labels
                ww = cfg.get("working_width_px")
                kq = k_full
                if ww and ww < k_full.width:
                    q, kq = to_working_resolution(q, k_full, int(ww))
                nz = parse_noise(cfg.get("noise", "ideal"))
                if nz.kind != "ideal":
                    q = nz.apply(q, query_rng(seed, scen, int(r["index"]), stream=1))
                res = resolve_for_scene(loc.scene, q)  # what localize matches
                ideal = res.apply_model(loc.caster.perspective(truth, kq).labels)
                out[k] = QueryScorer(res.apply(q), n_classes=cs.n).score_many(ideal[None])[0]
    return out


@dataclass
class Calibration:
    params: LikelihoodParams
    temperature: float | None
    n_queries: int
    per_scenario: dict = field(default_factory=dict)
    temperature_fit: dict | None = None
    path: Path | None = None
    class_set: str = "materials"
    runs: dict = field(default_factory=dict)  # run folder -> what made it (scenarios, queries, seed, noise, preset)

    def to_json(self) -> dict:
        d = self.params.to_dict()
        d["posterior_temperature"] = self.temperature
        d["class_set"] = self.class_set
        d["calibration"] = {
            "n_queries": self.n_queries, "what": "scores of the candidate image at the exact ground-truth pose (paper §3.10)",
            "class_set": self.class_set, "runs": self.runs, "paper_table_i": PAPER_TABLE_I.to_dict(),
            "per_scenario": self.per_scenario,
            "temperature_fit": self.temperature_fit,
        }
        return d


def calibrate_runs(run_dirs, out_path: str | Path | None = None, *, fit_temp: bool = True, target_coverage: float = 0.68,
                   temperatures=TEMPERATURE_GRID, class_set: str = "materials", source: str | None = None) -> Calibration:
    """Fit Table I and the posterior temperature from evaluation runs; write the params JSON to ``out_path``.

    ``class_set``: the set to fit Table I in (``materials``: the runs' own truth scores;
    ``coarse``: re-rendered, :func:`truth_scores_in_class_set`; no temperature fit then).
    ``source``: the command that made them, for the params' ``source`` (the number of ground
    truths is appended; default: ``semvps calibrate`` and the runs used)."""
    from ..classes import get_class_set

    cs_name = get_class_set(class_set).name
    recs = load_records(run_dirs)
    names = sorted({r["_run_dir"] for r in recs})
    if cs_name == "materials":
        sc = np.array([[r["truth_scores"][m] for m in _METRICS] for r in recs], float)
    else:
        sc = truth_scores_in_class_set(recs, cs_name)
        fit_temp = False
    what = f" in class set {cs_name}" if cs_name != "materials" else ""
    params = fit_table_i(sc, source=f"{source}: {len(recs)} ground truths{what}" if source else
                         f"semvps calibrate: {len(recs)} ground truths{what} from {', '.join(names)}")
    per = {}
    for s in sorted({r["scenario"] for r in recs}):
        x = np.array([sc[k] for k, r in enumerate(recs) if r["scenario"] == s], float)
        per[s] = {m: {"mean": float(x[:, k].mean()), "std": float(x[:, k].std(ddof=1)) if len(x) > 1 else None, "n": len(x)}
                  for k, m in enumerate(_METRICS)}
    tfit = None
    temp = None
    if fit_temp:
        from ..api import DEFAULT_CONFIG
        from .run import record_density

        pairs = [(a, r) for a, r in ((load_arrays(r), r) for r in recs) if a is not None]
        arrays = [a for a, _ in pairs]
        if arrays:  # the judge's own prior: the engine's density of each record's stated prior
            has = ("prior", "prior_accuracy_m", "prior_yaw_accuracy_deg")
            densities = [record_density(r, DEFAULT_CONFIG.prior_floor) if all(r.get(k) is not None for k in has) else None
                         for _, r in pairs]
            tfit = fit_temperature(arrays, target_coverage, temperatures, densities)
            tfit["prior"] = "the engine's heavy-tailed GNSS x compass density (evaluate.run.record_density)"
            temp = tfit["temperature"]
    runs = {}
    for d in names:
        c = _run_config(d)
        runs[d] = {k: c.get(k) for k in ("scenarios", "n_queries", "seed", "noise", "query_source", "working_width_px")}
        runs[d]["preset"] = (c.get("preset") or {}).get("name")
    cal = Calibration(params, temp, len(recs), per, tfit, class_set=cs_name, runs=runs)
    if out_path is not None:
        cal.path = atomic_write_json(out_path, cal.to_json())
    return cal


def calibrate(run_dirs, out_path: str | Path | None = None, **kw) -> LikelihoodParams:
    """Table I fitted on the runs' ground-truth scores (the params JSON, with the posterior
    temperature, is written to ``out_path`` when given; ``LikelihoodParams.load`` reads it)."""
    return calibrate_runs(run_dirs, out_path, **kw).params


def read_calibration(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())
