"""The online stage as one function: query labels + camera + prior -> pose (paper §3.5-3.11)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Intrinsics
from .citymodel.scene import Scene
from .classes import VOID, to_skyline
from .frames import Pose, wrap_deg
from .geo import GeoFrame
from .likelihood import PAPER_TABLE_I, LikelihoodParams, single_metric_params
from .query import to_working_resolution
from .uncertainty import DEFAULT_TEMPERATURE, Uncertainty, estimate_uncertainty, posterior_from_search
from .render import RayCaster
from .search.candidates import CandidateSet, SearchPreset, make_candidates
from .search.exact import Progress, SearchResult, exact_search
from .search.panoramas import FallbackPanoramas, PanoramaProvider, RenderedPanoramas, SkylinePanoramas

#: Share of disagreeing pixels between query and best candidate above which the match is
#: not trusted: the paper finds positioning breaks down at 20-25 % segmentation error (§4.4).
LOW_CONFIDENCE_DISAGREEMENT = 0.25
#: What a search ranks by: eq. 20 (combined), one metric's CDF, or sky/non-sky (skyline [21]).
METHOD_NAMES = ("combined", "dice", "jaccard", "bf", "skyline")


class LocalizeError(ValueError):
    """Bad localization input (names the problem)."""


@dataclass
class LocalizationResult:
    pose: Pose  # best pose, local frame
    position_model_m: np.ndarray  # (3,) in the model CRS
    latlon_h: tuple[float, float, float] | None  # WGS84 lat, lon (deg) and height (m, model datum)
    crs: str | None
    scores: dict[str, float]
    status: str  # ok | low_confidence | failed
    reason: str
    disagreement: float  # share of valid pixels where query and best candidate differ
    candidates_evaluated: int
    search: SearchResult
    timing_s: dict[str, float] = field(default_factory=dict)
    preset: str = ""
    scorer: str = "fast"
    grid_pose: Pose | None = None  # the best grid candidate before sub-grid refinement
    query_labels: np.ndarray | None = None  # the query at the working resolution
    intrinsics: Intrinsics | None = None  # the camera at the working resolution
    best_labels: np.ndarray | None = None  # the best candidate rendered at the working resolution
    uncertainty: Uncertainty | None = None  # posterior accuracies (semvps.uncertainty)
    search_report: object | None = None  # semvps.api.SearchReport: region, escalations, per-level counts
    region_radius_m: float | None = None
    depth_m: np.ndarray | None = None  # the model's range image at the answer (query camera), when asked
    classes_used: list[str] | None = None  # the class set actually matched (after model/query compatibility)
    method: str = "combined"
    warnings: list[str] = field(default_factory=list)  # what the engine changed about the inputs (class merges)
    class_set: str | None = None  # the class set matched in (semvps.classes), and so Table I's

    @property
    def working_size_px(self) -> tuple[int, int]:
        return (self.intrinsics.width, self.intrinsics.height) if self.intrinsics else (0, 0)

    def to_json(self) -> dict:
        lat, lon, h = self.latlon_h if self.latlon_h else (None, None, float(self.position_model_m[2]))
        return {
            "pose": {
                "lat": lat,
                "lon": lon,
                "h": h,
                "yaw_deg": self.pose.yaw_deg,
                "pitch_deg": self.pose.pitch_deg,
                "roll_deg": self.pose.roll_deg,
                "position_model": [float(v) for v in self.position_model_m],
                "crs": self.crs,
            },
            "status": self.status,
            "reason": self.reason,
            "scores": self.scores,
            "horizontal_accuracy_m": self.uncertainty.horizontal_accuracy_m if self.uncertainty else None,
            "yaw_accuracy_deg": self.uncertainty.yaw_accuracy_deg if self.uncertainty else None,
            "posterior": self.uncertainty.to_json()["posterior"] if self.uncertainty else None,
            "disagreement": self.disagreement,
            "candidates_evaluated": self.candidates_evaluated,
            "positions_evaluated": int(len(self.search.candidates.positions_m)),
            "preset": self.preset,
            "scorer": self.scorer,
            "refined": self.grid_pose is not None and self.grid_pose != self.pose,
            "working_size_px": list(self.working_size_px),
            "search": self.search_report.to_json() if self.search_report is not None else None,
            "class_set": self.class_set,
            "classes_used": self.classes_used,
            "warnings": list(self.warnings),
            "method": self.method,
            "depth": None if self.depth_m is None else {
                "shape": list(self.depth_m.shape), "min_m": _finite_stat(self.depth_m, np.min),
                "median_m": _finite_stat(self.depth_m, np.median), "sky_share": float(np.isinf(self.depth_m).mean())},
            "timing_s": self.timing_s,
        }


def _finite_stat(a: np.ndarray, fn) -> float | None:
    f = a[np.isfinite(a)]
    return float(fn(f)) if f.size else None


def check_prior(prior: Pose, scene: Scene, margin_m: float = 0.0) -> None:
    lo, hi = scene.bounds_m()
    x, y, _ = prior.position_m
    if not (lo[0] - margin_m <= x <= hi[0] + margin_m and lo[1] - margin_m <= y <= hi[1] + margin_m):
        o = scene.origin_m
        raise LocalizeError(
            f"prior position ({x + o[0]:.1f}, {y + o[1]:.1f}) is outside the scene "
            f"{scene.name!r} (E {lo[0] + o[0]:.1f}..{hi[0] + o[0]:.1f}, N {lo[1] + o[1]:.1f}..{hi[1] + o[1]:.1f})"
        )


def localize(
    caster: RayCaster,
    query: np.ndarray,
    intrinsics: Intrinsics,
    prior: Pose,
    preset: SearchPreset,
    *,
    geo: GeoFrame | None = None,
    working_width_px: int | None = 250,
    bf_threshold_px: float | None = None,
    params: LikelihoodParams = PAPER_TABLE_I,
    render: str = "panorama",
    pano_res_deg: float = 0.25,
    progress: Progress | None = None,
    scorer: str = "fast",
    refine: bool = True,
    panoramas: PanoramaProvider | None = None,
    candidates: CandidateSet | None = None,
    prior_accuracy_m: float | None = None,
    temperature: float | None = None,
    top_k: int = 16,
    schedule=None,
    backend: str = "numpy",
    method: str = "combined",
) -> LocalizationResult:
    """Localize one query label image (uint8 class ids, 255 void) around a prior pose.

    ``scorer="fast"`` (default): the panorama-space FFT scorer, coarse-to-fine, with the
    top-K re-scored exactly (:mod:`semvps.search.fast`); ``"exact"``: every candidate
    rendered and scored (the paper's method, the reference). ``refine`` then refines the
    best pose below the grid spacing and yaw step by exact rendering. ``panoramas`` and
    ``candidates`` come from a PanoramaDB (``database.candidates_from_db``); by default the
    candidates are made around the prior and their panoramas ray-cast on demand.
    """
    if scorer not in ("fast", "exact"):
        raise LocalizeError(f"scorer must be 'fast' or 'exact', got {scorer!r}")
    if method not in METHOD_NAMES:
        raise LocalizeError(f"method must be one of {', '.join(METHOD_NAMES)}, got {method!r}")
    t0 = time.perf_counter()
    scene = caster.scene
    query = np.asarray(query)
    if query.ndim != 2 or query.dtype != np.uint8:
        raise LocalizeError(f"query must be a 2-D uint8 label image, got shape {query.shape} dtype {query.dtype}")
    if query.shape != intrinsics.size:
        raise LocalizeError(
            f"query is {query.shape[1]}x{query.shape[0]} px but the camera is {intrinsics.width}x{intrinsics.height} px"
        )
    n = scene.class_set.n
    bad = np.setdiff1d(np.unique(query), np.r_[np.arange(n), VOID])
    if bad.size:
        raise LocalizeError(f"query has labels {bad.tolist()} not in class set {scene.class_set.name!r} (0..{n - 1}, 255 void)")
    check_prior(prior, scene, margin_m=preset.radius_m)
    if working_width_px and working_width_px < intrinsics.width:
        q, k = to_working_resolution(query, intrinsics, working_width_px)
    else:
        k, q = intrinsics, query
    cands = candidates if candidates is not None else make_candidates(caster, prior, preset)
    if len(cands.positions_m) == 0:
        raise LocalizeError(f"no free candidate positions within {preset.radius_m} m of the prior (inside buildings or off the model)")
    t_cand = time.perf_counter() - t0
    provider = RenderedPanoramas(caster) if panoramas is None else FallbackPanoramas(panoramas, RenderedPanoramas(caster))
    q_full = q
    if method == "skyline":  # the paper's baseline [21]: sky / non-sky, Table I's parameters
        q, provider, n, params, refine = to_skyline(q), SkylinePanoramas(provider), 2, PAPER_TABLE_I, False
    elif method != "combined":  # one metric's CDF alone (the paper's Table VI columns)
        params = single_metric_params(params, method)
    if scorer == "fast":
        from .search.fast import DEFAULT_SCHEDULE, fast_search

        res = fast_search(q, k, cands, provider, n_classes=n, bf_threshold_px=bf_threshold_px, params=params,
                          pano_res_deg=pano_res_deg, caster=caster, progress=progress, top_k=top_k,
                          schedule=schedule or DEFAULT_SCHEDULE, backend=backend)
    else:
        res = exact_search(
            caster, q, k, cands, n_classes=n, bf_threshold_px=bf_threshold_px, params=params,
            render=render, pano_res_deg=pano_res_deg, progress=progress, panoramas=provider,
        )
    best = res.best_pose
    best_scores, best_lik = res.best_scores, res.best_likelihood
    grid_pose = best
    if refine:
        from .search.refine import refine_search

        t_ref = time.perf_counter()
        rr = refine_search(caster, q, k, res, n_classes=n, bf_threshold_px=bf_threshold_px, params=params)
        if rr.likelihood >= best_lik:
            best, best_scores, best_lik = rr.pose, rr.scores, rr.likelihood
        res.timing_s["refine_s"] = time.perf_counter() - t_ref
    img = caster.perspective(best, k).labels
    if method == "skyline":
        img = to_skyline(img)
    valid = (q != VOID) & (img != VOID)
    disagreement = float((q[valid] != img[valid]).mean()) if valid.any() else 1.0
    post = posterior_from_search(res, temperature=temperature or DEFAULT_TEMPERATURE, prior=prior,
                                 prior_accuracy_m=prior_accuracy_m)
    unc = estimate_uncertainty(post, best.position_m[:2], disagreement=disagreement, valid_pixels=int(valid.sum()),
                               disagreement_threshold=LOW_CONFIDENCE_DISAGREEMENT)
    status, reason = unc.status, unc.reason
    pos_model = scene.to_model(np.asarray(best.position_m))
    latlon = geo.latlon_from_local(best.position_m) if geo is not None else None
    s = best_scores
    timing = {"candidates_s": t_cand, **res.timing_s, "total_s": time.perf_counter() - t0}
    return LocalizationResult(
        pose=best, position_model_m=pos_model, latlon_h=latlon, crs=scene.crs,
        scores={"dice": float(s[0]), "jaccard": float(s[1]), "bf": float(s[2]), "likelihood": float(best_lik)},
        status=status, reason=reason, disagreement=disagreement,
        candidates_evaluated=int(cands.n_candidates), search=res, timing_s=timing,
        preset=str(preset.name), query_labels=q_full if method != "skyline" else q, intrinsics=k, best_labels=img, scorer=scorer,
        grid_pose=grid_pose,
        uncertainty=unc, method=method,
    )


def horizontal_error_m(a: Pose, b: Pose) -> float:
    return math.hypot(a.position_m[0] - b.position_m[0], a.position_m[1] - b.position_m[1])


def yaw_error_deg(a: Pose, b: Pose) -> float:
    return abs(float(wrap_deg(a.yaw_deg - b.yaw_deg)))
