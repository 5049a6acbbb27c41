"""Stage 1, *plan*: the prior -> the search region -> the candidate poses.

The region is the ``auto`` disc and yaw range from the prior's stated accuracies
(:mod:`semvps.search.region`) or a fixed preset; the candidates are the free grid nodes
of the disc (:func:`semvps.search.candidates.make_candidates`) or a panorama DB's
positions there (:func:`semvps.db.candidates_from_db`).  :func:`escalation_reason` and
:func:`escalated_plan` give the next ring when an answer is on the rim or not trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import uncertainty as unc
from ..frames import Pose, wrap_deg
from ..localize import LocalizeError, check_prior
from ..render import RayCaster
from ..search import region as rg
from ..search.candidates import CandidateSet, SearchPreset, get_preset, make_candidates, wall_distance_m
from ..uncertainty import SECOND_BASIN_REASON
from .config import Config, Prior

__all__ = ["Plan", "auto_preset", "region_and_preset", "make_plan", "plan_candidates", "plan_candidates_with_coverage",
           "canyon_plan", "region_prior_mass", "escalation_reason", "escalated_plan"]


@dataclass(frozen=True)
class Plan:
    """Where to search: the prior as a local pose, the region and its grid, and why."""

    prior_pose: Pose
    region: rg.Region
    preset: SearchPreset
    escalate: bool  # whether a second, bigger search may follow
    #: the cameras' local height when the prior states its altitude with a vertical accuracy
    #: (None: the ground below each candidate + the preset's camera height)
    altitude_m: float | None = None
    #: why the grid is finer than the configuration's (the canyon grid; '' when it is not)
    grid_reason: str = ""
    #: the caller's own region (``search_region``, e.g. a track's predicted one), not made from the prior:
    #: the status does not weigh it against the prior's stated accuracy (:func:`region_prior_mass`)
    given: bool = False


def auto_preset(region: rg.Region, config: Config) -> SearchPreset:
    """The grid of an ``auto`` region: ``config.spacing_m`` / ``yaw_step_deg``, camera on the
    ground + ``config.camera_height_m``."""
    return SearchPreset("auto", region.radius_m, config.spacing_m, region.yaw_range_deg, config.yaw_step_deg,
                        height_above_ground_m=float(config.camera_height_m))


def region_and_preset(prior: Prior, config: Config) -> tuple[rg.Region, SearchPreset]:
    if config.region == "auto":
        region = rg.region_from_accuracy(prior.accuracy_m, prior.yaw_accuracy_deg, compass_free=prior.yaw_deg is None,
                                         names=("Prior.accuracy_m", "Prior.yaw_accuracy_deg"))
        return region, auto_preset(region, config)
    p = config.region if isinstance(config.region, SearchPreset) else get_preset(config.region)
    if prior.yaw_deg is None:  # no compass: a fixed preset still searches the full circle
        p = p.with_(yaw_range_deg=180.0)
    return rg.Region(p.radius_m, p.yaw_range_deg, f"preset {p.name}"), p


def make_plan(prior: Prior, prior_pose: Pose, config: Config,
              search_region: tuple[Pose, SearchPreset] | None = None) -> Plan:
    """The plan of a prior (``search_region=(centre, preset)``: that region, not escalated)."""
    altitude = float(prior_pose.position_m[2]) if (prior.has_height and prior.altitude_accuracy_m is not None) else None
    if search_region is not None:
        pose, preset = search_region
        alt = float(pose.position_m[2]) if altitude is not None else None
        return Plan(pose, rg.Region(preset.radius_m, preset.yaw_range_deg, f"given region {preset.name}"), preset, False, alt,
                    given=True)
    region, preset = region_and_preset(prior, config)
    if preset.altitude == "prior" and not prior.has_height:
        raise LocalizeError(f"configuration {config.name!r} (preset {preset.name}) takes the camera height from the "
                            "prior: give its height (U or h)")
    return Plan(prior_pose, region, preset, bool(config.escalate), altitude)


def plan_candidates(caster: RayCaster, db, plan: Plan) -> CandidateSet:
    """The candidate poses of a plan: the model's free grid nodes, or the DB's positions (see
    :func:`plan_candidates_with_coverage` for a region partly outside the DB)."""
    return plan_candidates_with_coverage(caster, db, plan)[0]


def plan_candidates_with_coverage(caster: RayCaster, db, plan: Plan) -> tuple[CandidateSet, dict | None]:
    """(candidates, DB coverage or None): with a DB, its positions in the region, plus the free
    grid nodes of the region outside the DB's area (rendered on demand:
    :class:`semvps.db.coverage.DBOrRenderedPanoramas`); the coverage says how many of each."""
    prior_pose, preset = plan.prior_pose, plan.preset
    check_prior(prior_pose, caster.scene, margin_m=preset.radius_m)
    coverage = None
    if db is not None:
        from ..db import candidates_from_db
        from ..db.coverage import db_lattice_pose, describe_db_extent, split_by_db

        finer = float(preset.spacing_m) < float(db.spacing_m) - 1e-9  # the canyon grid: nodes between the DB's
        if not finer and _region_inside_db(db, db_lattice_pose(db, prior_pose), preset):  # the usual case: nothing to render
            c = candidates_from_db(db, prior_pose, preset)
            coverage = {"db_positions": int(len(c.positions_m)), "rendered_positions": 0, "note": ""}
        else:
            cov = split_by_db(db, make_candidates(caster, db_lattice_pose(db, prior_pose), preset),
                              tol_m=0.25 * float(preset.spacing_m) if finer else None, render_unstored=finer)
            coverage = cov.to_json()
            c = cov.merged() if (cov.n_uncovered or finer) else candidates_from_db(db, prior_pose, preset)
        if len(c.positions_m) == 0:
            raise LocalizeError(
                f"no free camera position within {preset.radius_m:g} m of the prior in the panorama DB nor in the model "
                f"around it ({describe_db_extent(db)})")
    else:
        c = make_candidates(caster, prior_pose, preset, altitude_m=plan.altitude_m)
    if len(c.positions_m) == 0:
        raise LocalizeError(
            f"no free camera position within {preset.radius_m:g} m of the prior ({int(c.n_dropped)} grid nodes at "
            f"{preset.spacing_m:g} m tried in the model: all inside buildings, under roofs, at walls or off the model)")
    return c, coverage


def canyon_plan(caster: RayCaster, plan: Plan, candidates: CandidateSet, config: Config) -> Plan | None:
    """The plan at ``config.canyon_spacing_m`` when the region is a canyon: at least
    ``config.canyon_share`` of its grid nodes (``candidates``) have a wall within
    ``config.canyon_wall_m`` (16 horizontal rays).  None when it is not one, when the
    canyon grid is off or no finer, or for a fixed preset (its grid is the user's)."""
    fine = config.canyon_spacing_m
    if config.region != "auto" or fine is None or plan.grid_reason or float(fine) >= float(plan.preset.spacing_m) - 1e-12:
        return None
    if not len(candidates.positions_m):
        return None
    near = wall_distance_m(caster, candidates.positions_m, max_m=config.canyon_wall_m + 1.0) <= config.canyon_wall_m
    share = float(near.mean())
    if share < config.canyon_share:
        return None
    why = (f"canyon grid {float(fine):g} m: {100 * share:.0f} % of the {plan.preset.spacing_m:g} m grid's nodes have a wall "
           f"within {config.canyon_wall_m:g} m")
    return Plan(plan.prior_pose, plan.region, plan.preset.with_(spacing_m=float(fine)), plan.escalate, plan.altitude_m, why,
                plan.given)


def _region_inside_db(db, centre: Pose, preset: SearchPreset) -> bool:
    """Whether every grid node of the region's disc lies in the DB's recorded area (then no
    node needs rendering, and the model's free nodes need not be made to find out)."""
    from ..db.coverage import db_area

    area = db_area(db)
    if area is None:
        return False
    s, r = float(preset.spacing_m), float(preset.radius_m)
    n = int(math.ceil(r / s))
    g = np.arange(-n, n + 1) * s
    gx, gy = np.meshgrid(g, g, indexing="ij")
    inside = gx**2 + gy**2 <= r * r + 1e-9
    xy = np.column_stack([gx[inside], gy[inside]]) + np.asarray(centre.position_m[:2], float)
    return bool(np.all(area.contains(xy)))


def region_prior_mass(plan: Plan, density, margin_m: float = 0.0, margin_deg: float = 0.0) -> float | None:
    """The share of the stated prior (``density``: a
    :class:`~semvps.pipeline.prior_density.PriorDensity`, its Gaussian and von Mises parts)
    within reach of the plan's region: its disc widened by ``margin_m`` and its yaw range by
    ``margin_deg`` (the judge passes the ``ok`` promise's bounds: a truth that near the region
    can still lie within them of an answer inside it); :func:`semvps.uncertainty.region_prior_mass`.
    None for a caller's own region (``plan.given``: a track's predicted region comes from the
    track's posterior, not from this prior)."""
    if plan.given:
        return None
    c = plan.prior_pose
    yaw_range = min(180.0, float(plan.region.yaw_range_deg) + float(margin_deg))
    return unc.region_prior_mass(density.xy_m, density.sigma_m, c.position_m[:2], plan.region.radius_m + float(margin_m),
                                 prior_yaw_deg=density.yaw_deg, yaw_sigma_deg=density.yaw_sigma_deg,
                                 centre_yaw_deg=c.yaw_deg, yaw_range_deg=yaw_range)


def escalation_reason(grid_pose: Pose, status: str, reason: str, plan: Plan, likelihood_best: Pose | None = None,
                      second_mode_share: float | None = None) -> str:
    """Why an answer is not to be trusted as it stands ('' when it is): the best grid pose on
    the rim of the disc or of the yaw range, or a low-confidence match (a wide 68 % radius
    alone does not escalate: a bigger region cannot narrow it).  ``likelihood_best``: the
    likelihood's own best grid pose, when the answer is the posterior's: on the rim, it
    escalates too (a prior stated too optimistically holds the pick inside the disc while
    the match points beyond it).  ``second_mode_share``: the grid posterior's second mode
    (:func:`semvps.uncertainty.second_mode`); above the status's share it escalates at any
    distance (the status counts it only beyond ``ok_max_accuracy_m``: the search still looks
    wider when its grid is multi-modal); None: read from the status reason."""
    prior_pose, preset = plan.prior_pose, plan.preset
    reasons = []
    poses = [("best", grid_pose)] + ([("the likelihood's best", likelihood_best)] if likelihood_best is not None else [])
    for what, g in poses:
        d = math.hypot(g.position_m[0] - prior_pose.position_m[0], g.position_m[1] - prior_pose.position_m[1])
        if d >= preset.radius_m - 1.5 * preset.spacing_m:
            reasons.append(f"{what} position on the rim ({d:.1f} m of {preset.radius_m:g} m)")
        if preset.yaw_range_deg < 180.0:
            dy = abs(float(wrap_deg(g.yaw_deg - prior_pose.yaw_deg)))
            if dy >= preset.yaw_range_deg - 1.5 * preset.yaw_step_deg:
                reasons.append(f"{what} yaw at the edge of the range ({dy:.0f}° of ±{preset.yaw_range_deg:g}°)")
        if reasons:
            break
    if status == "low_confidence":
        # a wide 68 % radius or yaw accuracy alone does not escalate: a bigger region cannot narrow it;
        # nor does a second refined basin (both lie inside the region: a bigger one cannot tell them apart)
        match_reasons = [r for r in reason.split("; ") if r and "68 % radius" not in r and "yaw accuracy" not in r
                         and SECOND_BASIN_REASON not in r and unc.REGION_REASON not in r
                         and (second_mode_share is None or "multi-modal" not in r)]
        reasons.extend(match_reasons)
    if second_mode_share is not None and second_mode_share > unc.MULTIMODAL_SHARE:
        reasons.append(unc.multimodal_reason(second_mode_share))
    return "; ".join(reasons)


def escalated_plan(plan: Plan, config: Config) -> Plan | None:
    """The next ring (:func:`semvps.search.region.escalated`), or None when the region is
    already the largest (150 m and the full circle)."""
    region = plan.region
    if not (region.radius_m < rg.MAX_RADIUS_M or region.yaw_range_deg < 180.0):
        return None
    bigger = rg.escalated(region)
    if config.region == "auto":
        preset = auto_preset(bigger, config)
    else:
        preset = plan.preset.with_(radius_m=bigger.radius_m, yaw_range_deg=180.0)
    return Plan(plan.prior_pose, bigger, preset, False, plan.altitude_m)
