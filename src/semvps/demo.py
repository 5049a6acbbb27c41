"""The demo job: a generated city, a phone-like query from its *reality*, localized on its *model*."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Intrinsics
from .citymodel import synthetic
from .frames import Pose, wrap_deg
from .io import atomic_write_json
from .api import Config, Localizer, Prior, get_config, scene_geo  # noqa: F401 (scene_geo: re-exported)
from .localize import LocalizationResult, horizontal_error_m, yaw_error_deg
from .render import RayCaster
from .search.candidates import SearchPreset, get_preset, ground_below
from . import viz

from .citymodel.phone import (  # noqa: F401 (re-exported for the demo's users)
    CAMERA_HEIGHT_M, GNSS_MEAN_ERROR_M, IMU_TILT_STD_DEG, IMU_YAW_MEAN_ABS_ERROR_DEG, dynamic_as_void, stated_accuracy_m,
    stated_yaw_accuracy_deg)


@dataclass
class DemoCase:
    truth: Pose
    prior: Pose
    query_full: np.ndarray  # (H, W) labels rendered from reality at the truth
    intrinsics: Intrinsics
    gnss_error_m: float
    clipped: bool  # prior error clipped to fit the search radius


def draw_case(city, reality_caster: RayCaster, model_caster: RayCaster, preset: SearchPreset | None, rng: np.random.Generator,
              intrinsics: Intrinsics, scenario: str) -> DemoCase:
    """A ground truth off the grid, the query rendered from reality, and a phone-like prior.

    With a fixed ``preset`` the errors are clipped to fit its space (the old demo); with
    None (the ``auto`` region) they are not: the search must follow the stated accuracy."""
    xy = np.asarray(city.sample_street_position(rng, margin_m=1.5), dtype=float)
    zg, _ = ground_below(model_caster, xy[None])
    truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + CAMERA_HEIGHT_M),
                 float(wrap_deg(rng.uniform(-180, 180))), float(rng.normal(0, 2.0)), float(rng.normal(0, 1.0)))
    query = reality_caster.perspective(truth, intrinsics).labels
    # GNSS: Rayleigh-distributed horizontal error whose mean is the paper's NMEA figure.
    sigma = GNSS_MEAN_ERROR_M[scenario] / math.sqrt(math.pi / 2)
    err = rng.normal(0, sigma, 2)
    limit = np.inf if preset is None else preset.radius_m - preset.spacing_m
    clipped = bool(np.hypot(*err) > limit)
    if clipped:
        err *= limit / np.hypot(*err)
    # IMU: |yaw error| with the paper's mean (half-normal), tilt ~1°; clipped to the yaw range.
    yaw_sigma = IMU_YAW_MEAN_ABS_ERROR_DEG / math.sqrt(2 / math.pi)
    yaw_lim = np.inf if preset is None else preset.yaw_range_deg - preset.yaw_step_deg
    yaw_err = float(np.clip(rng.normal(0, yaw_sigma), -yaw_lim, yaw_lim))
    prior = Pose((truth.position_m[0] + err[0], truth.position_m[1] + err[1], truth.position_m[2]),
                 float(wrap_deg(truth.yaw_deg + yaw_err)),
                 truth.pitch_deg + float(rng.normal(0, IMU_TILT_STD_DEG)), truth.roll_deg + float(rng.normal(0, IMU_TILT_STD_DEG)))
    return DemoCase(truth, prior, query, intrinsics, float(np.hypot(*err)), clipped)


@dataclass
class DemoResult:
    scenario: str
    seed: int
    case: DemoCase
    result: LocalizationResult
    horizontal_error_m: float
    yaw_error_deg: float
    prior_error_m: float
    prior_yaw_error_deg: float
    files: dict[str, str]

    def to_json(self) -> dict:
        t, p = self.case.truth, self.case.prior
        return {
            "scenario": self.scenario, "seed": self.seed,
            "truth": {"position_local_m": list(t.position_m), "yaw_deg": t.yaw_deg, "pitch_deg": t.pitch_deg, "roll_deg": t.roll_deg},
            "prior": {"position_local_m": list(p.position_m), "yaw_deg": p.yaw_deg, "pitch_deg": p.pitch_deg, "roll_deg": p.roll_deg,
                      "gnss_error_clipped_to_search_radius": self.case.clipped},
            "estimate": self.result.to_json(),
            "horizontal_error_m": self.horizontal_error_m, "yaw_error_deg": self.yaw_error_deg,
            "prior_horizontal_error_m": self.prior_error_m, "prior_yaw_error_deg": self.prior_yaw_error_deg,
            "files": self.files,
        }


def run_demo(scenario: str = "street", seed: int = 0, out_dir: str | Path = "out/demo", config: str | Config = "auto",
             intrinsics: Intrinsics | None = None, save_model: str | Path | None = None, progress=None, plots: bool = True,
             scorer: str | None = None) -> DemoResult:
    """The demo job, localized by :meth:`semvps.Localizer.localize` with ``config`` (default ``auto``:
    the region from the honest stated accuracy of the scenario's GNSS and compass)."""
    if scenario not in GNSS_MEAN_ERROR_M:
        raise ValueError(f"unknown scenario {scenario!r} (choose from {', '.join(GNSS_MEAN_ERROR_M)})")
    cfg = get_config(config)
    if scorer is not None:
        cfg = cfg.with_(scorer=scorer)
    intrinsics = intrinsics or Intrinsics.from_fov(120.0, 1000, 750)
    out = Path(out_dir)
    city = synthetic.make_city(scenario, seed)
    if save_model:
        from .citymodel.export import save_obj

        save_obj(city.model, save_model)
    rng = np.random.default_rng(seed)
    fixed = None if cfg.region == "auto" else cfg.region if isinstance(cfg.region, SearchPreset) else get_preset(cfg.region)
    with Localizer(city.model) as loc, RayCaster(dynamic_as_void(city.reality)) as reality_caster:
        case = draw_case(city, reality_caster, loc.caster, fixed, rng, intrinsics, scenario)
        pr = case.prior
        prior = Prior(position_model=tuple(float(v) for v in city.model.to_model(np.asarray(pr.position_m))), yaw_deg=pr.yaw_deg,
                      pitch_deg=pr.pitch_deg, roll_deg=pr.roll_deg, accuracy_m=stated_accuracy_m(scenario),
                      yaw_accuracy_deg=stated_yaw_accuracy_deg())
        res = loc.localize((case.query_full, intrinsics), prior, cfg, progress=progress)
        files: dict[str, str] = {}
        if plots:
            err = horizontal_error_m(res.pose, case.truth)
            files["match"] = str(viz.plot_match(out / "match.png", res.query_labels, res.best_labels, city.model.class_set,
                                                title=f"{scenario}: query from reality vs best candidate from the model "
                                                      f"(error {err:.1f} m, {yaw_error_deg(res.pose, case.truth):.1f}°)"))
            c = res.search.candidates
            vals = res.search.position_likelihood()
            off = np.asarray(case.truth.position_m[:2]) - np.asarray(case.prior.position_m[:2])
            files["heatmap"] = str(viz.plot_heatmap(out / "heatmap.png", c.grid_ij, c.spacing_m, vals, truth_offset_m=off,
                                                    title=f"{scenario}: likelihood over positions (Table V style)"))
            files["map"] = str(viz.plot_map(out / "map.png", city.model, truth=case.truth, prior=case.prior, estimate=res.pose,
                                            radius_m=res.region_radius_m, positions_m=c.positions_m, values=vals,
                                            title=f"{scenario} seed {seed}: truth, prior and estimate"))
            files["query"] = str(viz.save_png_atomic(out / "query.png", city.model.class_set.colorize(case.query_full)))
    dr = DemoResult(scenario, seed, case, res, horizontal_error_m(res.pose, case.truth), yaw_error_deg(res.pose, case.truth),
                    horizontal_error_m(case.prior, case.truth), yaw_error_deg(case.prior, case.truth), files)
    if plots:
        dr.files["json"] = str(atomic_write_json(out / "result.json", dr.to_json()))
    return dr
