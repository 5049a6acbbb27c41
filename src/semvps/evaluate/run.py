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
already in ``RUN`` with the same configuration are kept (``overwrite=True`` redoes them).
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
from ..io import atomic_write, atomic_write_json
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ..metrics import QueryScorer
from ..search.candidates import SearchPreset, get_preset, make_candidates
from ..search.panoramas import RenderedPanoramas
from .. import uncertainty as unc
from .methods import METHODS, SkylinePanoramas, check_methods, method_params, resolve_search
from .noise import parse_noise, segmentation_errors
from .scenarios import PAPER_CAMERA, SCENARIOS, EvalQuery, draw_query, query_rng

__all__ = ["EvalProgress", "EvaluationResult", "evaluate", "load_run", "record_name"]

#: progress(done, total, message)
EvalProgress = Callable[[int, int, str], None]
#: Queries per scenario whose heatmaps (Table V style) and match overlays are plotted.
N_HEATMAPS = 2
#: Presets the exact search can run in reasonable time (used when the fast matcher is missing).
_EXACT_FALLBACK_PRESET = "small"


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
        from .report import summarize

        return summarize(self.records, self.config)

    def to_json(self) -> dict:
        return {"config": self.config, "timing_s": self.timing_s, "summary": self.summary()}


def _config(scenarios, n_queries, seed, noise, preset: SearchPreset, methods, search_name, params: LikelihoodParams,
            temperature, working_width_px, pano_res_deg, intrinsics, preset_note, query_source="reality") -> dict:
    return {
        "scenarios": list(scenarios), "n_queries": int(n_queries), "seed": int(seed), "noise": str(noise),
        "preset": {"name": str(preset.name), "radius_m": preset.radius_m, "spacing_m": preset.spacing_m,
                   "yaw_range_deg": preset.yaw_range_deg, "yaw_step_deg": preset.yaw_step_deg,
                   "pitch_range_deg": preset.pitch_range_deg, "roll_range_deg": preset.roll_range_deg,
                   "altitude": preset.altitude},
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


def _check_resume(run_dir: Path, cfg: dict, overwrite: bool) -> None:
    p = run_dir / "config.json"
    if not p.exists() or overwrite:
        return
    old = json.loads(p.read_text())
    diff = [k for k in _RESUME_KEYS if old.get(k) != cfg.get(k)]
    if diff:
        raise ValueError(f"{run_dir} holds a run with a different configuration ({', '.join(diff)}); "
                         "use another folder or overwrite=True")


def _save_arrays(path: Path, res, q: EvalQuery, est_xy) -> None:
    c = res.candidates
    data = dict(
        log_likelihood=np.log(np.clip(res.likelihood, 1e-300, None)).astype(np.float32),
        positions_m=c.positions_m.astype(np.float64), grid_ij=c.grid_ij.astype(np.int32),
        yaw_deg=c.rotations()[:, 0].astype(np.float64), spacing_m=np.float64(c.spacing_m),
        yaw_step_deg=np.float64(float(np.min(np.abs(np.diff(np.unique(np.round(c.yaw_deg, 9)))))) if len(c.yaw_deg) > 1 else 0.0),
        prior_xy_m=np.asarray(q.prior.position_m[:2], float), prior_sigma_m=np.float64(q.gnss_sigma_m),
        truth_xy_m=np.asarray(q.truth.position_m[:2], float), estimate_xy_m=np.asarray(est_xy, float),
    )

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


def _run_query(q: EvalQuery, *, model_rc, preset: SearchPreset, methods, search, params: LikelihoodParams,
               temperature: float, run_dir: Path, plots: bool, city_model, n_heatmaps: int = N_HEATMAPS) -> dict:
    from .. import viz

    t_start = time.perf_counter()
    n = city_model.class_set.n
    rec: dict = {**q.to_json(), "truth_in_disc": q.truth_in_disc(preset), "truth_in_yaw_range": q.truth_in_yaw_range(preset)}
    rec["truth_in_search_space"] = bool(rec["truth_in_disc"] and rec["truth_in_yaw_range"])
    valid = q.query != VOID
    rec["query_valid_share"] = float(valid.mean())
    # the candidate image at the exact ground truth: Table I's data
    ideal = model_rc.perspective(q.truth, q.intrinsics).labels
    s_truth = QueryScorer(q.query, n_classes=n).score_many(ideal[None])[0]
    both = valid & (ideal != VOID)
    rec["truth_scores"] = {"dice": float(s_truth[0]), "jaccard": float(s_truth[1]), "bf": float(s_truth[2])}
    rec["truth_likelihood"] = float(likelihood(s_truth[None], params)[0])
    rec["truth_disagreement"] = float((q.query[both] != ideal[both]).mean()) if both.any() else 1.0
    t0 = time.perf_counter()
    cands = make_candidates(model_rc, q.prior, preset)
    rec["timing_s"] = {"candidates_s": time.perf_counter() - t0}
    rec["n_positions"] = int(len(cands.positions_m))
    rec["n_candidates"] = int(cands.n_candidates)
    if len(cands.positions_m):
        d = np.hypot(*(cands.positions_m[:, :2] - np.asarray(q.truth.position_m[:2])).T)
        rec["nearest_candidate_m"] = float(d.min())
    else:
        rec["nearest_candidate_m"] = None
    rec["near_truth"] = near_truth(q, cands, model_rc, params, n)
    cache = RenderedPanoramas(model_rc, cache_size=16384)
    rec["methods"] = {}
    heat = plots and q.index < n_heatmaps
    name = record_name(q.scenario, q.index)
    for m_name in methods:
        m = METHODS[m_name]
        if m.metrics is None:  # the prior itself
            rec["methods"][m_name] = {"pose": _pose_json(q.prior), **_errors(q.prior, q.truth), "time_s": 0.0, "failed": False}
            continue
        if not len(cands.positions_m) or not valid.any():
            rec["methods"][m_name] = {"pose": _pose_json(q.prior), **_errors(q.prior, q.truth), "time_s": 0.0, "failed": True}
            continue
        qq, provider, nc = (q.query, cache, n)
        if m.skyline:
            from ..classes import to_skyline

            qq, provider, nc = to_skyline(q.query), SkylinePanoramas(cache), 2
        t0 = time.perf_counter()
        res = search(qq, q.intrinsics, cands, provider, n_classes=nc, params=method_params(m, params), caster=model_rc)
        dt = time.perf_counter() - t0
        best = res.best_pose
        s = res.best_scores
        mrec = {"pose": _pose_json(best), **_errors(best, q.truth), "time_s": dt, "failed": False,
                "scores": {"dice": float(s[0]), "jaccard": float(s[1]), "bf": float(s[2])},
                "likelihood": float(res.best_likelihood)}
        if m_name == "combined":
            img = model_rc.perspective(best, q.intrinsics).labels
            vv = valid & (img != VOID)
            dis = float((q.query[vv] != img[vv]).mean()) if vv.any() else 1.0
            post = unc.posterior_from_search(res, temperature=temperature, prior=q.prior, prior_accuracy_m=q.prior_accuracy_m)
            u = unc.estimate_uncertainty(post, best.position_m[:2], disagreement=dis, valid_pixels=int(vv.sum()))
            mrec["uncertainty"] = u.to_json()
            mrec["inside_68"] = bool(mrec["horizontal_error_m"] <= u.horizontal_accuracy_m)
            mrec["yaw_inside_accuracy"] = bool(abs(mrec["yaw_error_deg"]) <= u.yaw_accuracy_deg)
            mrec["status"] = u.status
            mrec["reason"] = u.reason
            mrec["disagreement"] = dis
            _save_arrays(run_dir / "arrays" / f"{name}.npz", res, q, best.position_m[:2])
            if heat:
                viz.plot_match(run_dir / "img" / f"match-{name}.png", q.query, img, city_model.class_set,
                               title=f"{q.scenario} #{q.index}: query (reality) vs best candidate (model), "
                                     f"error {mrec['horizontal_error_m']:.1f} m, {abs(mrec['yaw_error_deg']):.1f}°")
        if heat and not m.skyline:
            off = np.asarray(q.truth.position_m[:2]) - np.asarray(q.prior.position_m[:2])
            viz.plot_heatmap(run_dir / "img" / f"heatmap-{name}-{m_name}.png", cands.grid_ij, cands.spacing_m,
                             res.position_likelihood(), truth_offset_m=off,
                             title=f"{q.scenario} #{q.index}, {m.label}: error {mrec['horizontal_error_m']:.1f} m")
        rec["methods"][m_name] = mrec
    if "combined" in rec["methods"] and rec["methods"]["combined"].get("failed"):
        rec["methods"]["combined"].update(status="failed", reason="no candidates or no valid query pixels", inside_68=False)
    rec["timing_s"]["total_s"] = time.perf_counter() - t_start
    return rec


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
    preset: str | SearchPreset = "paper-imu",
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
    from ..citymodel import synthetic
    from ..demo import dynamic_as_void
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
    methods = check_methods(methods if methods is not None else METHODS)
    nz = parse_noise(noise)
    if isinstance(params, (str, Path)):
        path = Path(params)
        params = LikelihoodParams.load(path)
        if temperature is None:
            temperature = unc.load_temperature(path)
    temperature = float(temperature if temperature is not None else unc.DEFAULT_TEMPERATURE)
    preset = get_preset(preset) if isinstance(preset, str) else preset
    fn = resolve_search(search, pano_res_deg)
    note = ""
    if search == "auto" and fn.name == "exact" and preset.name in ("paper-full", "paper-imu", "demo"):
        note = (f"the fast matcher could not be imported: exact search on preset {_EXACT_FALLBACK_PRESET!r} "
                f"instead of {preset.name!r}")
        preset = get_preset(_EXACT_FALLBACK_PRESET)
    run_dir = Path(out_dir)
    cfg = _config(scenarios, n_queries, seed, nz, preset, methods, fn.name, params, temperature, working_width_px,
                  pano_res_deg, PAPER_CAMERA, note, query_source)
    cfg["machine"] = {"python": platform.python_version(), "platform": platform.platform(), "processor": platform.machine()}
    _check_resume(run_dir, cfg, overwrite)
    (run_dir / "records").mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "config.json", cfg)
    total = len(scenarios) * int(n_queries)
    done = 0
    records: list[dict] = []
    for sc in scenarios:
        city = synthetic.make_city(sc, int(seed))
        with RayCaster(city.model) as model_rc, RayCaster(dynamic_as_void(city.reality)) as real_rc:
            for i in range(int(n_queries)):
                path = run_dir / "records" / f"{record_name(sc, i)}.json"
                if path.exists() and not overwrite:
                    rec = json.loads(path.read_text())
                    if "near_truth" not in rec:  # records of an earlier version: add the diagnostic
                        q = _draw(city, sc, i, seed, model_rc, real_rc, working_width_px, query_source, nz)
                        rec["near_truth"] = near_truth(q, make_candidates(model_rc, q.prior, preset), model_rc, params,
                                                       city.model.class_set.n)
                        atomic_write_json(path, rec)
                    if rec.get("methods", {}).get("combined", {}).get("uncertainty", {}).get("posterior", {}).get("temperature") != temperature:
                        rec = recompute_uncertainty(rec, run_dir, temperature)
                        atomic_write_json(path, rec)
                    records.append(rec)
                    done += 1
                    if progress:
                        progress(done, total, f"{sc} #{i} (kept)")
                    continue
                q = _draw(city, sc, i, seed, model_rc, real_rc, working_width_px, query_source, nz)
                noise_info = {"spec": str(nz)}
                if nz.kind != "ideal":
                    noise_info.update(segmentation_errors(q.query, q.ideal_query, city.model.class_set.n))
                rec = _run_query(q, model_rc=model_rc, preset=preset, methods=methods, search=fn, params=params,
                                 temperature=temperature, run_dir=run_dir, plots=plots, city_model=city.model,
                                 n_heatmaps=n_heatmaps)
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


def posterior_from_arrays(arr: dict, temperature: float) -> unc.Posterior:
    """The combined method's posterior of a stored query (see :func:`_save_arrays`)."""
    return unc.posterior(arr["log_likelihood"], arr["positions_m"], arr["yaw_deg"], temperature=temperature,
                         prior_xy_m=arr["prior_xy_m"], prior_sigma_m=float(arr["prior_sigma_m"]), grid_ij=arr["grid_ij"],
                         spacing_m=float(arr["spacing_m"]), yaw_step_deg=float(arr["yaw_step_deg"]), log_likelihood=True)


def recompute_uncertainty(rec: dict, run_dir: str | Path, temperature: float) -> dict:
    """A record's combined-method uncertainty and status at another temperature (from its arrays)."""
    c = rec.get("methods", {}).get("combined")
    p = arrays_path(run_dir, rec["scenario"], rec["index"])
    if not c or c.get("failed") or not p.exists():
        return rec
    with np.load(p) as z:
        arr = {k: z[k] for k in z.files}
    post = posterior_from_arrays(arr, temperature)
    u = unc.estimate_uncertainty(post, arr["estimate_xy_m"], disagreement=c.get("disagreement"))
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
