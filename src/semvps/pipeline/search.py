"""Stage 2, *search*: the query at the working resolution scored against every candidate of
a plan (the fast cascade, :mod:`semvps.search.fast`, or the exact reference,
:func:`semvps.search.exact.exact_search`), ranked by the likelihood or, with a prior
density, by the log posterior."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..camera import Intrinsics
from ..classes import VOID, to_skyline
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, single_metric_params
from ..localize import METHOD_NAMES, LocalizeError
from ..query import to_working_resolution
from ..render import RayCaster
from ..search.candidates import CandidateSet
from ..search.exact import Progress, SearchResult, exact_search
from ..search.panoramas import FallbackPanoramas, PanoramaProvider, RenderedPanoramas, SkylinePanoramas

__all__ = ["SearchStage", "check_query_image", "working_query", "run_search"]


@dataclass
class SearchStage:
    """The search's result and what the later stages score with."""

    result: SearchResult
    query: np.ndarray  # the working-resolution labels matched (sky/non-sky for skyline)
    query_labels: np.ndarray  # the working-resolution labels as given (for plots)
    intrinsics: Intrinsics  # the camera at the working resolution
    n_classes: int
    params: LikelihoodParams
    method: str
    refine_allowed: bool  # skyline matching is not refined
    candidates_s: float = 0.0
    timing_s: dict[str, float] = field(default_factory=dict)


def check_query_image(query: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """A 2-D uint8 label image of the camera's size (else a :class:`LocalizeError` naming both)."""
    query = np.asarray(query)
    if query.ndim != 2 or query.dtype != np.uint8:
        raise LocalizeError(f"query must be a 2-D uint8 label image, got shape {query.shape} dtype {query.dtype}")
    if query.shape != intrinsics.size:
        raise LocalizeError(
            f"query is {query.shape[1]}x{query.shape[0]} px but the camera is {intrinsics.width}x{intrinsics.height} px")
    return query


def working_query(caster: RayCaster, query: np.ndarray, intrinsics: Intrinsics,
                  working_width_px: int | None) -> tuple[np.ndarray, Intrinsics]:
    """The query checked against the scene's class set and brought to the working width."""
    scene = caster.scene
    query = check_query_image(query, intrinsics)
    n = scene.class_set.n
    bad = np.setdiff1d(np.unique(query), np.r_[np.arange(n), VOID])
    if bad.size:
        raise LocalizeError(f"query has labels {bad.tolist()} not in class set {scene.class_set.name!r} (0..{n - 1}, 255 void)")
    if working_width_px and working_width_px < intrinsics.width:
        q, k = to_working_resolution(query, intrinsics, working_width_px)
        return q, k
    return query, intrinsics


def run_search(caster: RayCaster, query: np.ndarray, intrinsics: Intrinsics, candidates: CandidateSet, *,
               scorer: str = "fast", method: str = "combined", params: LikelihoodParams = PAPER_TABLE_I,
               panoramas: PanoramaProvider | None = None, bf_threshold_px: float | None = None,
               pano_res_deg: float = 0.25, top_k: int = 16, schedule=None, backend: str = "numpy",
               progress: Progress | None = None, rank_prior: tuple[np.ndarray, np.ndarray, float] | None = None,
               candidates_s: float = 0.0) -> SearchStage:
    """Score a working-resolution query (:func:`working_query`) against ``candidates``.

    ``method``: ``combined`` (eq. 20), one metric's CDF, or ``skyline`` (sky / non-sky, 2
    classes, Table I).  ``rank_prior`` (``(log prior per position, per rotation, beta)``)
    makes the fast cascade keep its hypotheses by the log posterior.
    """
    if scorer not in ("fast", "exact"):
        raise LocalizeError(f"scorer must be 'fast' or 'exact', got {scorer!r}")
    if method not in METHOD_NAMES:
        raise LocalizeError(f"method must be one of {', '.join(METHOD_NAMES)}, got {method!r}")
    n = caster.scene.class_set.n
    provider = RenderedPanoramas(caster) if panoramas is None else FallbackPanoramas(panoramas, RenderedPanoramas(caster))
    q, refine_allowed = query, True
    if method == "skyline":  # the paper's baseline [21]: sky / non-sky, Table I's parameters
        q, provider, n, params, refine_allowed = to_skyline(query), SkylinePanoramas(provider), 2, PAPER_TABLE_I, False
    elif method != "combined":  # one metric's CDF alone (the paper's Table VI columns)
        params = single_metric_params(params, method)
    t0 = time.perf_counter()
    if scorer == "fast":
        from ..search.fast import DEFAULT_SCHEDULE, fast_search

        res = fast_search(q, intrinsics, candidates, provider, n_classes=n, bf_threshold_px=bf_threshold_px, params=params,
                          pano_res_deg=pano_res_deg, caster=caster, progress=progress, top_k=top_k,
                          schedule=schedule or DEFAULT_SCHEDULE, backend=backend, rank_prior=rank_prior)
    else:
        res = exact_search(caster, q, intrinsics, candidates, n_classes=n, bf_threshold_px=bf_threshold_px, params=params,
                           render="panorama", pano_res_deg=pano_res_deg, progress=progress, panoramas=provider)
    timing = {"candidates_s": float(candidates_s), **res.timing_s, "search_wall_s": time.perf_counter() - t0}
    return SearchStage(res, q, query if method != "skyline" else q, intrinsics, n, params, method, refine_allowed,
                       candidates_s, timing)
