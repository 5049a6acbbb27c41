"""Stage 4, *judge*: the posterior over the candidates, the accuracy of the picked pose, and
the status an app reads.

The posterior is the tempered likelihood times the prior's density
(:mod:`semvps.pipeline.prior_density`), normalised over the candidates
(:func:`semvps.uncertainty.posterior`); the 68 % radius is taken around the picked
(refined) pose from the basin's measured precision (:mod:`.precision`,
:mod:`semvps.local_accuracy`), and the status follows :func:`semvps.uncertainty.status_rule`:
``ok`` only for a unimodal posterior, a match that agrees with the query and a spread (the
posterior's own 68 % radius) of at most
``Config.ok_max_accuracy_m`` and a yaw accuracy of at most ``Config.ok_max_yaw_accuracy_deg``,
no other refined basin farther than that (:func:`basins_second`) holding more than a fifth
of its and the answer's posterior mass (the grid's second mode counts only farther than that
too: a nearer one keeps the promise whichever is the truth), and a searched region that holds
at least 95 % of the stated prior.
"""

from __future__ import annotations

import math

import numpy as np

from ..classes import VOID, to_skyline
from ..geo import GeoFrame
from ..local_accuracy import ACCURACY_TEMPERATURE
from ..localize import LOW_CONFIDENCE_DISAGREEMENT, LocalizationResult
from ..render import RayCaster
from ..uncertainty import OK_MAX_ACCURACY_M, Posterior, Uncertainty, estimate_uncertainty, posterior_from_search, second_basin
from .basins import Pick, with_exact_values
from .precision import basin_precision
from .prior_density import PriorDensity
from .search import SearchStage

__all__ = ["search_posterior", "basins_second", "judge"]


def search_posterior(stage: SearchStage, density: PriorDensity, temperature: float) -> Posterior:
    """The posterior over a search's candidates: ``L ** beta x GNSS x compass``."""
    return posterior_from_search(stage.result, temperature=temperature, log_prior=density)


def basins_second(basins: list[dict], answer_index: int, density: PriorDensity, temperature: float,
                  separation_m: float | None = OK_MAX_ACCURACY_M) -> dict | None:
    """:func:`semvps.uncertainty.second_basin` of refined basins as a result lists them
    (``LocalizationResult.basins``): each weighted by ``temperature log L + log prior`` (the
    status posterior's weights, at the basin's refined pose), farther than ``separation_m``
    (``Config.ok_max_accuracy_m``; None: the default's) from the answer."""
    if len(basins) < 2:
        return None
    xy = np.array([b["position_local_m"][:2] for b in basins], dtype=float)
    lw = [float(temperature) * math.log(max(float(b["likelihood"]), 1e-300))
          + density.log_pose(np.asarray(b["position_local_m"], float), float(b["yaw_deg"])) for b in basins]
    sep = OK_MAX_ACCURACY_M if separation_m is None else float(separation_m)
    return second_basin(xy, lw, xy[int(answer_index)], int(answer_index), separation_m=sep)


def judge(caster: RayCaster, stage: SearchStage, chosen: Pick, density: PriorDensity, *, temperature: float,
          ok_max_accuracy_m: float, geo: GeoFrame | None, preset_name: str, scorer: str,
          ok_max_yaw_accuracy_deg: float | None = None, others: tuple[SearchStage, ...] = (),
          local_accuracy: bool = True, bf_threshold_px: float | None = None,
          region_prior_mass: float | None = None) -> LocalizationResult:
    """The :class:`~semvps.localize.LocalizationResult` of a picked pose.  The search's
    likelihood first takes the exact values the ``others`` searches found at its nodes
    (:func:`~semvps.pipeline.basins.with_exact_values`).  ``local_accuracy``: the 68 % radius
    of a refined answer from its basin's measured precision (:mod:`.precision`), else the
    posterior's spread.  ``region_prior_mass``: the share of the stated prior the searched region
    holds (:func:`~semvps.pipeline.plan.region_prior_mass`; ``ok`` needs 95 %)."""
    scene = caster.scene
    if others:
        stage.result.likelihood = with_exact_values(stage.result, tuple(o.result for o in others))
    best = chosen.best
    q, k = stage.query, stage.intrinsics
    rendering = caster.perspective(best.pose, k, with_range=True)
    img = rendering.labels
    if stage.method == "skyline":
        img = to_skyline(img)
    valid = (q != VOID) & (img != VOID)
    disagreement = float((q[valid] != img[valid]).mean()) if valid.any() else 1.0
    post = search_posterior(stage, density, temperature)
    precision = None
    if local_accuracy and best.refined and stage.method != "skyline":  # the refined basin's own precision
        precision = basin_precision(caster, stage.query, k, best.pose, n_classes=stage.n_classes, params=stage.params,
                                    bf_threshold_px=bf_threshold_px, range_m=rendering.range_m)
    # the refined basins are the sharp peaks the grid under-samples
    sb = basins_second([b.to_json() for b in chosen.basins], next(i for i, b in enumerate(chosen.basins) if b is best),
                       density, temperature, ok_max_accuracy_m)
    unc: Uncertainty = estimate_uncertainty(
        post, best.pose.position_m[:2], disagreement=disagreement, valid_pixels=int(valid.sum()),
        disagreement_threshold=LOW_CONFIDENCE_DISAGREEMENT, ok_max_accuracy_m=ok_max_accuracy_m,
        ok_max_yaw_accuracy_deg=ok_max_yaw_accuracy_deg,
        basin_covariance_m2=None if precision is None else precision.covariance_m2,
        accuracy_post=None if precision is None else search_posterior(stage, density, ACCURACY_TEMPERATURE),
        second_basin=sb, region_prior_mass=region_prior_mass)
    if precision is not None:
        unc.basin = {**(unc.basin or {}), **precision.to_json()}
    s = best.scores
    res = stage.result
    timing = {**stage.timing_s, "refine_s": chosen.refine_s, **({"precision_s": precision.time_s} if precision else {})}
    return LocalizationResult(
        pose=best.pose, position_model_m=scene.to_model(np.asarray(best.pose.position_m)),
        latlon_h=geo.latlon_from_local(best.pose.position_m) if geo is not None else None, crs=scene.crs,
        scores={"dice": float(s[0]), "jaccard": float(s[1]), "bf": float(s[2]), "likelihood": float(best.likelihood),
                "log_posterior": float(best.log_posterior)},
        status=unc.status, reason=unc.reason, disagreement=disagreement,
        candidates_evaluated=int(res.candidates.n_candidates), search=res, timing_s=timing, preset=preset_name,
        query_labels=stage.query_labels, intrinsics=k, best_labels=img, scorer=scorer, grid_pose=best.grid_pose,
        uncertainty=unc, method=stage.method, pick=chosen.rule, basins=[b.to_json() for b in chosen.basins])
