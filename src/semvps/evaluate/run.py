"""The evaluation of paper §4.2-4.3 on the synthetic scenes: every method on the same queries.

:func:`evaluate` draws ``n_queries`` queries per scenario (:mod:`.scenarios`), builds the
candidate set of the preset around each prior (:func:`semvps.search.candidates.make_candidates`),
runs every method (:mod:`.methods`) with one shared panorama cache per query, and records
per query (``RUN/records/<scenario>-<index>.json``):

* truth, prior and the drawn GNSS/IMU errors, whether the truth lies inside the search
  disc and the yaw range (a truth outside them is a failure the search cannot avoid);
* the scores of the candidate image rendered at the exact ground-truth pose (the data
  :mod:`.calibrate` fits Table I from) and its likelihood;
* each method's estimate and its horizontal / yaw / pitch / roll errors and time;
* for the combined method the posterior's 68 % radius, yaw accuracy, status
  (:mod:`semvps.uncertainty`) and whether the truth lies inside the radius.

The combined method's likelihood array goes to ``RUN/arrays/<scenario>-<index>.npz``
(float32 log-likelihood ``(P, NR)``, positions, grid, yaws) so that :mod:`.calibrate` can
refit the posterior temperature without searching again.  The run is resumable: records
already in ``RUN`` with the same configuration are kept (``overwrite=True`` redoes them), and
a run asked for methods its records lack runs only those on each query and adds them to its
record (the run's methods are then the union: a study can grow one method at a time).
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..classes import VOID
from ..frames import Pose, wrap_deg
from ..io import atomic_write, atomic_write_json, check_resume
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ..local_accuracy import ACCURACY_TEMPERATURE
from ..metrics import QueryScorer
from .. import uncertainty as unc
from .methods import DEFAULT_METHODS, METHODS, check_methods
from .noise import parse_noise, segmentation_errors
from .scenarios import PAPER_CAMERA, SCENARIOS, EvalQuery, draw_query, query_rng

__all__ = ["EvalProgress", "EvaluationResult", "evaluate", "load_run", "record_name"]

#: progress(done, total, message)
EvalProgress = Callable[[int, int, str], None]
#: Queries per scenario whose heatmaps (Table V style) and match overlays are plotted.
N_HEATMAPS = 2


def record_name(scenario: str, index: int) -> str:
    return f"{scenario}-{int(index):03d}"


def _pose_json(p: Pose) -> dict:
    return {"position_local_m": [float(v) for v in p.position_m], "yaw_deg": float(p.yaw_deg),
            "pitch_deg": float(p.pitch_deg), "roll_deg": float(p.roll_deg)}


def _errors(est: Pose, truth: Pose) -> dict:
    return {
        "horizontal_error_m": float(math.hypot(est.position_m[0] - truth.position_m[0], est.position_m[1] - truth.position_m[1])),
        "yaw_error_deg": float(wrap_deg(est.yaw_deg - truth.yaw_deg)),
        "pitch_error_deg": float(est.pitch_deg - truth.pitch_deg),
        "roll_error_deg": float(est.roll_deg - truth.roll_deg),
    }


@dataclass
class EvaluationResult:
    run_dir: Path
    config: dict
    records: list[dict]
    timing_s: dict = field(default_factory=dict)

    def summary(self) -> dict:
        from .summary import summarize

        return summarize(self.records, self.config)

    def to_json(self) -> dict:
        return {"config": self.config, "timing_s": self.timing_s, "summary": self.summary()}


def _config(scenarios, n_queries, seed, noise, base, methods, search_name, params: LikelihoodParams,
            temperature, working_width_px, pano_res_deg, intrinsics, preset_note, query_source="reality") -> dict:
    return {
        "scenarios": list(scenarios), "n_queries": int(n_queries), "seed": int(seed), "noise": str(noise),
        "preset": {"name": base.name, "region": base.to_json()["region"], "spacing_m": base.spacing_m, "yaw_step_deg": base.yaw_step_deg,
                   "escalate": base.escalate, "refine": base.refine, "top_k": base.top_k},
        "preset_note": preset_note,
        "methods": list(methods), "search": search_name, "params": params.to_dict(), "temperature": float(temperature),
        "working_width_px": working_width_px, "pano_res_deg": pano_res_deg,
        "camera": {"fov_deg": round(intrinsics.diagonal_fov_deg, 6), "width": intrinsics.width, "height": intrinsics.height},
        "query_source": "reality (dynamic objects void)" if query_source == "reality" else "model (ideal image)",
        "matched_on": "model",
    }


#: Config keys that change a query's record (a resume must match them).
_RESUME_KEYS = ("seed", "noise", "preset", "methods", "search", "params", "working_width_px", "pano_res_deg", "camera",
                "query_source")


def _save_arrays(path: Path, res, q: EvalQuery, est_xy, basin: dict | None = None) -> None:
    c = res.candidates
    data = dict(
        log_likelihood=np.log(np.clip(res.likelihood, 1e-300, None)).astype(np.float32),
        positions_m=c.positions_m.astype(np.float64), grid_ij=c.grid_ij.astype(np.int32),
        yaw_deg=c.rotations()[:, 0].astype(np.float64), spacing_m=np.float64(c.spacing_m),
        yaw_step_deg=np.float64(float(np.min(np.abs(np.diff(np.unique(np.round(c.yaw_deg, 9)))))) if len(c.yaw_deg) > 1 else 0.0),
        prior_xy_m=np.asarray(q.prior.position_m[:2], float), prior_sigma_m=np.float64(q.gnss_sigma_m),
        truth_xy_m=np.asarray(q.truth.position_m[:2], float), estimate_xy_m=np.asarray(est_xy, float),
    )
    if basin is not None and "covariance_m2" in basin:  # the refined answer's measured precision (the judge's)
        data["basin_covariance_m2"] = np.asarray(basin["covariance_m2"], float)
        # what it was made of, so its constants can be refitted from a run (semvps.local_accuracy)
        data["basin_curvature"] = np.asarray(basin["curvature"], float)
        data["basin_footprint_sigma_m"] = np.float64(basin["footprint_sigma_m"])

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **data)

    atomic_write(path, write)


def near_truth(q: EvalQuery, cands, model_rc, params: LikelihoodParams, n_classes: int) -> dict | None:
    """Exact eq. 20 of the grid candidates next to the truth (within one grid step in position
    and one yaw step in yaw), rendered directly from the model: the best the grid offers at the
    truth.  None when no candidate is that close (truth outside the search space)."""
    if not len(cands.positions_m):
        return None
    d = np.hypot(*(cands.positions_m[:, :2] - np.asarray(q.truth.position_m[:2])).T)
    pi = np.flatnonzero(d <= cands.spacing_m + 1e-9)
    rots = cands.rotations()
    uy = np.unique(np.round(cands.yaw_deg, 9))
    ystep = float(np.min(np.abs(np.diff(uy)))) if len(uy) > 1 else 360.0
    ri = np.flatnonzero(np.abs(wrap_deg(rots[:, 0] - q.truth.yaw_deg)) <= ystep + 1e-9)
    if not len(pi) or not len(ri):
        return None
    imgs = np.stack([model_rc.perspective(cands.pose(int(p), int(r)), q.intrinsics).labels for p in pi for r in ri])
    sc = QueryScorer(q.query, n_classes=n_classes).score_many(imgs)
    lik = likelihood(sc, params)
    b = int(np.argmax(lik))
    return {"likelihood": float(lik[b]), "scores": {"dice": float(sc[b, 0]), "jaccard": float(sc[b, 1]), "bf": float(sc[b, 2])},
            "error_m": float(d[pi[b // len(ri)]]), "n": int(len(imgs))}


def method_config(m, base):
    """The configuration method ``m`` runs: the evaluation's own (``base``) ranked by its metric,
    or a named one (``paper-imu``) with ``base``'s likelihood and resolution settings."""
    from ..api import CONFIGS

    if m.config == "paper-imu":
        return CONFIGS["paper-imu"].with_(params=base.params, temperature=base.temperature, scorer=base.scorer,
                                          working_width_px=base.working_width_px, pano_res_deg=base.pano_res_deg)
    if m.config == "paper-likelihood":
        return base.with_(name=f"{base.name}+paper-likelihood", pick="likelihood", basins=1)
    if m.skyline:
        return base.with_(name=f"{base.name}+skyline", method="skyline", refine=False)
    if m.metrics is not None and len(m.metrics) == 1:
        return base.with_(name=f"{base.name}+{m.metrics[0]}", method=m.metrics[0])
    return base


def eval_prior(loc, q: EvalQuery, accuracy_scale: float = 1.0):
    """The query's prior as a phone states it: position, IMU angles and honest 68 % accuracies
    (times ``accuracy_scale``; 0.5 = twice too optimistic)."""
    from ..api import Prior

    pm = loc.scene.to_model(np.asarray(q.prior.position_m, dtype=float))
    return Prior(position_model=tuple(float(v) for v in pm), yaw_deg=q.prior.yaw_deg, pitch_deg=q.prior.pitch_deg,
                 roll_deg=q.prior.roll_deg, accuracy_m=q.prior_accuracy_m * accuracy_scale,
                 yaw_accuracy_deg=q.prior_yaw_accuracy_deg * accuracy_scale)


def _run_query(q: EvalQuery, *, loc, base, methods, params: LikelihoodParams, run_dir: Path, plots: bool, city_model,
               n_heatmaps: int = N_HEATMAPS) -> dict:
    """Every method on one query, each through :meth:`semvps.Localizer.localize` (the CLI's path)."""
    from .. import viz
    from ..localize import LocalizeError

    t_start = time.perf_counter()
    model_rc = loc.caster
    n = city_model.class_set.n
    rec: dict = {**q.to_json()}
    valid = q.query != VOID
    rec["query_valid_share"] = float(valid.mean())
    # the candidate image at the exact ground truth: Table I's data
    ideal = model_rc.perspective(q.truth, q.intrinsics).labels
    s_truth = QueryScorer(q.query, n_classes=n).score_many(ideal[None])[0]
    both = valid & (ideal != VOID)
    rec["truth_scores"] = {"dice": float(s_truth[0]), "jaccard": float(s_truth[1]), "bf": float(s_truth[2])}
    rec["truth_likelihood"] = float(likelihood(s_truth[None], params)[0])
    rec["truth_disagreement"] = float((q.query[both] != ideal[both]).mean()) if both.any() else 1.0
    rec["timing_s"] = {}
    rec["methods"] = {}
    heat = plots and q.index < n_heatmaps
    name = record_name(q.scenario, q.index)
    for m_name in methods:
        m = METHODS[m_name]
        if m.metrics is None:  # the prior itself
            rec["methods"][m_name] = {"pose": _pose_json(q.prior), **_errors(q.prior, q.truth), "time_s": 0.0, "failed": False}
            continue
        cfg = method_config(m, base)
        t0 = time.perf_counter()
        try:
            res = loc.localize((q.query, q.intrinsics), eval_prior(loc, q, m.accuracy_scale), cfg)
        except LocalizeError as e:
            rec["methods"][m_name] = {"pose": _pose_json(q.prior), **_errors(q.prior, q.truth), "time_s": 0.0, "failed": True,
                                      "status": "failed", "reason": str(e), "inside_68": False}
            if m_name == "combined":  # reachability of the region the search would have covered
                from ..api import region_and_preset

                reg = region_and_preset(eval_prior(loc, q, m.accuracy_scale), cfg)[0]
                rec["truth_in_disc"] = bool(q.gnss_error_m <= reg.radius_m)
                rec["truth_in_yaw_range"] = bool(abs(q.imu_yaw_error_deg) <= reg.yaw_range_deg)
                rec["truth_in_search_space"] = bool(rec["truth_in_disc"] and rec["truth_in_yaw_range"])
            continue
        dt = time.perf_counter() - t0
        best = res.pose
        rep = res.search_report.to_json()
        reg = rep["region"]
        mrec = {"pose": _pose_json(best), **_errors(best, q.truth), "time_s": dt, "failed": False,
                "scores": {k: float(res.scores[k]) for k in ("dice", "jaccard", "bf")},
                "likelihood": float(res.scores["likelihood"]), "config": cfg.name,
                "region": reg, "escalations": rep["escalations"],
                "truth_in_search_space": bool(q.gnss_error_m <= reg["radius_m"] and abs(q.imu_yaw_error_deg) <= reg["yaw_range_deg"]),
                "candidates_evaluated": int(res.candidates_evaluated), "basins": list(res.basins)}
        if res.uncertainty is not None:
            u = res.uncertainty
            mrec.update(uncertainty=u.to_json(), status=res.status, reason=res.reason, disagreement=float(res.disagreement),
                        inside_68=bool(mrec["horizontal_error_m"] <= u.horizontal_accuracy_m),
                        yaw_inside_accuracy=bool(abs(mrec["yaw_error_deg"]) <= u.yaw_accuracy_deg))
        if m_name == "combined":
            rec["truth_in_disc"] = bool(q.gnss_error_m <= reg["radius_m"])
            rec["truth_in_yaw_range"] = bool(abs(q.imu_yaw_error_deg) <= reg["yaw_range_deg"])
            rec["truth_in_search_space"] = bool(rec["truth_in_disc"] and rec["truth_in_yaw_range"])
            cands = res.search.candidates
            rec["n_positions"] = int(len(cands.positions_m))
            rec["n_candidates"] = int(cands.n_candidates)
            d = np.hypot(*(cands.positions_m[:, :2] - np.asarray(q.truth.position_m[:2])).T)
            rec["nearest_candidate_m"] = float(d.min()) if len(d) else None
            rec["near_truth"] = near_truth(q, cands, model_rc, params, n)
            _save_arrays(run_dir / "arrays" / f"{name}.npz", res.search, q, best.position_m[:2],
                         basin=res.uncertainty.basin if res.uncertainty is not None else None)
            if heat:
                viz.plot_match(run_dir / "img" / f"match-{name}.png", q.query, res.best_labels, city_model.class_set,
                               title=f"{q.scenario} #{q.index}: query (reality) vs best candidate (model), "
                                     f"error {mrec['horizontal_error_m']:.1f} m, {abs(mrec['yaw_error_deg']):.1f}°")
        if heat and not m.skyline and m_name in ("combined", "paper-imu"):
            c = res.search.candidates
            off = np.asarray(q.truth.position_m[:2]) - np.asarray(q.prior.position_m[:2])
            viz.plot_heatmap(run_dir / "img" / f"heatmap-{name}-{m_name}.png", c.grid_ij, c.spacing_m,
                             res.search.position_likelihood(), truth_offset_m=off,
                             title=f"{q.scenario} #{q.index}, {m.label}: error {mrec['horizontal_error_m']:.1f} m")
        rec["methods"][m_name] = mrec
    rec["timing_s"]["total_s"] = time.perf_counter() - t_start
    return rec


#: A record's fields that the combined method's search gives (its region and candidates).
_COMBINED_FIELDS = ("truth_in_disc", "truth_in_yaw_range", "truth_in_search_space", "n_positions", "n_candidates",
                    "nearest_candidate_m", "near_truth")


def _merge_methods(rec: dict, new: dict) -> dict:
    """``rec`` with ``new``'s methods (the same query's record, other methods) added, in METHODS'
    order (with ``combined``, the fields its search gives too); the query's total time is the sum
    of both runs'."""
    same = lambda k: json.loads(json.dumps(new.get(k))) == rec.get(k)  # noqa: E731  (as stored: lists, not tuples)
    if not (same("truth") and same("prior")):
        raise ValueError(f"{record_name(rec['scenario'], rec['index'])}: the stored record's query differs from this run's "
                         "draw (truth or prior): use another folder or overwrite=True")
    both = {**rec["methods"], **new["methods"]}
    out = dict(rec)
    if "combined" in new["methods"]:  # the fields the combined method's search gives come with it
        out.update({k: new[k] for k in _COMBINED_FIELDS if k in new})
    out["methods"] = {m: both[m] for m in (*[m for m in METHODS if m in both], *[m for m in both if m not in METHODS])}
    out["timing_s"] = {**rec.get("timing_s", {}),
                       "total_s": float(rec.get("timing_s", {}).get("total_s", 0.0)) + float(new["timing_s"]["total_s"])}
    return out


def _draw(city, sc, i, seed, model_rc, real_rc, working_width_px, query_source, nz) -> EvalQuery:
    """Query ``i`` of scenario ``sc`` with the run's noise applied (``q.ideal_query`` keeps the undistorted labels)."""
    q = draw_query(city, sc, i, seed=int(seed), model_caster=model_rc, reality_caster=real_rc,
                   working_width_px=working_width_px, source=query_source)
    q.ideal_query = q.query
    if nz.kind != "ideal":
        q.query = nz.apply(q.query, query_rng(int(seed), sc, i, stream=1))
    return q


def evaluate(
    scenarios=SCENARIOS,
    n_queries: int = 30,
    seed: int = 0,
    noise: str = "ideal",
    preset: str = "auto",
    out_dir: str | Path = "out/evaluation",
    methods=None,
    search="auto",
    params: LikelihoodParams | str | Path = PAPER_TABLE_I,
    temperature: float | None = None,
    working_width_px: int = 250,
    pano_res_deg: float = 0.25,
    query_source: str = "reality",
    overwrite: bool = False,
    plots: bool = True,
    n_heatmaps: int = N_HEATMAPS,
    progress: EvalProgress | None = None,
) -> EvaluationResult:
    """Run every method on ``n_queries`` queries of each scenario; records go to ``out_dir``.

    ``noise``: ``"ideal"`` or ``"elastic:ALPHA[:SIGMA]"`` (:mod:`.noise`) applied to each
    query at the working resolution.  ``search``: ``"auto"`` (the fast matcher when it can
    be imported, else the exact one on the ``small`` preset), ``"fast"``, ``"exact"`` or a
    :data:`~.methods.SearchFn`.  ``params``: Table I (default) or a params JSON written by
    :func:`.calibrate.calibrate`.  ``temperature``: the posterior's (default: the params
    file's ``posterior_temperature``, else :data:`semvps.uncertainty.DEFAULT_TEMPERATURE`).
    ``plots``: Table V heatmaps and match overlays of the first ``n_heatmaps`` queries per
    scenario go to ``out_dir/img``.  ``query_source``: ``"reality"`` (default: the photo sees the city as it is) or ``"model"``
    (the ideal case: the query is the model's own rendering at the truth).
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
    if query_source not in ("reality", "model"):
        raise ValueError(f"query_source must be 'reality' or 'model', got {query_source!r}")
    if int(n_queries) < 1:
        raise ValueError(f"n_queries must be >= 1, got {n_queries}")
    methods = check_methods(methods if methods is not None else DEFAULT_METHODS)
    nz = parse_noise(noise)
    if isinstance(params, (str, Path)):
        path = Path(params)
        params = LikelihoodParams.load(path)
        if temperature is None:
            temperature = unc.load_temperature(path)
    temperature = float(temperature if temperature is not None else unc.DEFAULT_TEMPERATURE)
    from ..api import get_config

    if search not in ("auto", "fast", "exact"):
        raise ValueError(f"search must be 'auto', 'fast' or 'exact', got {search!r}")
    base = get_config(preset).with_(params=params, temperature=temperature, working_width_px=working_width_px,
                                    pano_res_deg=pano_res_deg, scorer="exact" if search == "exact" else "fast")
    note = ""
    run_dir = Path(out_dir)
    cfg = _config(scenarios, n_queries, seed, nz, base, methods, base.scorer, params, temperature, working_width_px,
                  pano_res_deg, PAPER_CAMERA, note, query_source)
    cfg["machine"] = {"python": platform.python_version(), "platform": platform.platform(), "processor": platform.machine()}
    old_cfg = None if overwrite or not (run_dir / "config.json").exists() else json.loads((run_dir / "config.json").read_text())
    if old_cfg is not None:  # methods may grow: the run's methods are the union, in METHODS' order
        cfg["methods"] = [m for m in METHODS if m in set(old_cfg.get("methods", ())) | set(methods)]
        check_resume(run_dir / "config.json", {**cfg, "methods": old_cfg.get("methods")}, _RESUME_KEYS, overwrite=overwrite,
                     where=run_dir, what="a run")
    (run_dir / "records").mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "config.json", cfg)
    total = len(scenarios) * int(n_queries)
    done = 0
    records: list[dict] = []
    for sc in scenarios:
        city = synthetic.make_city(sc, int(seed))
        with Localizer(city.model) as loc, RayCaster(dynamic_as_void(city.reality)) as real_rc:
            model_rc = loc.caster
            for i in range(int(n_queries)):
                path = run_dir / "records" / f"{record_name(sc, i)}.json"
                if path.exists() and not overwrite:
                    rec = json.loads(path.read_text())
                    stored_t = rec.get("methods", {}).get("combined", {}).get("uncertainty", {}).get("posterior", {}).get("temperature")
                    if stored_t != temperature:
                        rec = recompute_uncertainty(rec, run_dir, temperature)
                        atomic_write_json(path, rec)
                    missing = [m for m in methods if m not in rec.get("methods", {})]
                    if missing:  # the methods this record lacks, on the same query, added to it
                        q = _draw(city, sc, i, seed, model_rc, real_rc, working_width_px, query_source, nz)
                        new = _run_query(q, loc=loc, base=base, methods=missing, params=params, run_dir=run_dir, plots=plots,
                                         city_model=city.model, n_heatmaps=n_heatmaps)
                        rec = _merge_methods(rec, new)
                        atomic_write_json(path, rec)
                    records.append(rec)
                    done += 1
                    if progress:
                        progress(done, total, f"{sc} #{i} ({'added ' + ', '.join(missing) if missing else 'kept'})")
                    continue
                q = _draw(city, sc, i, seed, model_rc, real_rc, working_width_px, query_source, nz)
                noise_info = {"spec": str(nz)}
                if nz.kind != "ideal":
                    noise_info.update(segmentation_errors(q.query, q.ideal_query, city.model.class_set.n))
                rec = _run_query(q, loc=loc, base=base, methods=methods, params=params, run_dir=run_dir, plots=plots,
                                 city_model=city.model, n_heatmaps=n_heatmaps)
                rec["noise"] = noise_info
                atomic_write_json(path, rec)
                records.append(rec)
                done += 1
                if progress:
                    c = rec["methods"]["combined"]
                    progress(done, total, f"{sc} #{i}: {c['horizontal_error_m']:.1f} m, {abs(c['yaw_error_deg']):.1f}° "
                                          f"({rec['timing_s']['total_s']:.0f} s)")
    result = EvaluationResult(run_dir, cfg, records, {"total_s": time.perf_counter() - t_all})
    atomic_write_json(run_dir / "evaluation.json", result.to_json())
    return result


def arrays_path(run_dir: str | Path, scenario: str, index: int) -> Path:
    return Path(run_dir) / "arrays" / f"{record_name(scenario, index)}.npz"


def posterior_from_arrays(arr: dict, temperature: float, density=None) -> unc.Posterior:
    """The combined method's posterior of a stored query (see :func:`_save_arrays`): with the
    engine's prior ``density`` (:func:`record_density`), the judge's own; without, a Gaussian
    GNSS prior of the drawn sigma."""
    if density is not None:
        return unc.posterior(arr["log_likelihood"], arr["positions_m"], arr["yaw_deg"], temperature=temperature,
                             grid_ij=arr["grid_ij"], spacing_m=float(arr["spacing_m"]), yaw_step_deg=float(arr["yaw_step_deg"]),
                             log_likelihood=True, log_prior_position=density.log_position(arr["positions_m"]),
                             log_prior_rotation=density.log_yaw(arr["yaw_deg"]))
    return unc.posterior(arr["log_likelihood"], arr["positions_m"], arr["yaw_deg"], temperature=temperature,
                         prior_xy_m=arr["prior_xy_m"], prior_sigma_m=float(arr["prior_sigma_m"]), grid_ij=arr["grid_ij"],
                         spacing_m=float(arr["spacing_m"]), yaw_step_deg=float(arr["yaw_step_deg"]), log_likelihood=True)


def record_density(rec: dict, floor: float):
    """The prior density the engine's judge used for a record's combined method (the prior as
    :func:`eval_prior` states it: position, compass yaw, their 68 % accuracies)."""
    from ..pipeline.prior_density import prior_density

    p = rec["prior"]
    pose = Pose(tuple(float(v) for v in p["position_local_m"]), float(p["yaw_deg"]), float(p["pitch_deg"]), float(p["roll_deg"]))
    return prior_density(pose, float(rec["prior_accuracy_m"]), float(rec["prior_yaw_accuracy_deg"]), has_compass=True,
                         floor=float(floor))


def recompute_uncertainty(rec: dict, run_dir: str | Path, temperature: float, prior_floor: float | None = None) -> dict:
    """A record's combined-method uncertainty and status at another temperature (from its
    arrays), by the judge's rule: the engine's prior density (``prior_floor``: the run's
    ``Config.prior_floor``, default the default configuration's)."""
    from ..api import DEFAULT_CONFIG
    from ..pipeline.judge import basins_second

    c = rec.get("methods", {}).get("combined")
    p = arrays_path(run_dir, rec["scenario"], rec["index"])
    if not c or c.get("failed") or not p.exists():
        return rec
    with np.load(p) as z:
        arr = {k: z[k] for k in z.files}
    floor = DEFAULT_CONFIG.prior_floor if prior_floor is None else prior_floor
    density = record_density(rec, floor)
    post = posterior_from_arrays(arr, temperature, density)
    cov = arr.get("basin_covariance_m2")
    acc = posterior_from_arrays(arr, ACCURACY_TEMPERATURE, density) if cov is not None else None
    basins = c.get("basins") or []
    answer = int(np.argmin([np.hypot(*(np.asarray(b["position_local_m"][:2]) - arr["estimate_xy_m"])) for b in basins])) if basins else 0
    sb = basins_second(basins, answer, density, temperature, DEFAULT_CONFIG.ok_max_accuracy_m)
    u = unc.estimate_uncertainty(post, arr["estimate_xy_m"], disagreement=c.get("disagreement"),
                                 ok_max_yaw_accuracy_deg=unc.OK_MAX_YAW_ACCURACY_DEG, basin_covariance_m2=cov, accuracy_post=acc,
                                 second_basin=sb, region_prior_mass=(c.get("uncertainty") or {}).get("region_prior_mass"))
    if u.basin is not None and (c.get("uncertainty") or {}).get("basin"):
        u.basin = {**c["uncertainty"]["basin"], **u.basin}
    c = dict(c, uncertainty=u.to_json(), status=u.status, reason=u.reason,
             inside_68=bool(c["horizontal_error_m"] <= u.horizontal_accuracy_m),
             yaw_inside_accuracy=bool(abs(c["yaw_error_deg"]) <= u.yaw_accuracy_deg))
    return dict(rec, methods=dict(rec["methods"], combined=c))


def load_run(run_dir: str | Path) -> EvaluationResult:
    """Read a run folder written by :func:`evaluate` (config + every record in it)."""
    d = Path(run_dir)
    p = d / "config.json"
    if not p.exists():
        raise FileNotFoundError(f"{d} is not an evaluation run (no config.json)")
    cfg = json.loads(p.read_text())
    recs = [json.loads(f.read_text()) for f in sorted((d / "records").glob("*.json"))]
    order = {s: k for k, s in enumerate(SCENARIOS)}
    recs.sort(key=lambda r: (order.get(r["scenario"], 99), r["index"]))
    timing = {}
    ev = d / "evaluation.json"
    if ev.exists():
        timing = json.loads(ev.read_text()).get("timing_s", {})
    return EvaluationResult(d, cfg, recs, timing)
