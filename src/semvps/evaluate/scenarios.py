"""Evaluation queries: a ground truth off the grid, the photo's labels, a phone-like GNSS/IMU prior.

What is drawn (all on by default, paper §3.5, §4.1-4.3):

* truth: a continuous position on a street or open lot (>= 1.5 m from facades, clear of
  traffic, not under a tree when avoidable), camera at the ground below + 1.5 m, yaw
  uniform in [-180, 180), pitch ~ N(0, 2°), roll ~ N(0, 1°);
* the query: rendered at the truth from the city's *reality* (model + trees + traffic +
  re-clad facades) with pedestrians and vehicles void (:func:`semvps.demo.dynamic_as_void`,
  the ideal segmentation drops them), by the paper's camera (120° diagonal, 1000x750),
  then resampled to the working width; ``source="model"`` renders from the model instead
  (no reality/model discrepancy: the paper's "ideal image" of §4.4);
* the GNSS prior: a horizontal error with a Rayleigh distribution whose mean is the
  paper's NMEA error for the scenario (Table III: ~8 m street, ~36 m foliage, ~19 m alley),
  **not clipped**: a truth outside the search disc is a real failure and is counted;
* the IMU prior: yaw error half-normal in magnitude with the paper's mean |error| of ~20°
  (Table VI; a zero-mean normal with sigma = 20 / sqrt(2/pi) = 25.1°), **not clipped** to
  the search's ±30°; pitch and roll errors ~ N(0, 1°); the altitude is the truth's (the
  paper keeps the phone's altitude, §3.6).

Each query has its own random stream (``SeedSequence([seed, scenario salt, index])``), so
a run can be resumed or extended query by query.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..citymodel.phone import (CAMERA_HEIGHT_M, GNSS_MEAN_ERROR_M, IMU_TILT_STD_DEG, IMU_YAW_MEAN_ABS_ERROR_DEG,
                               stated_yaw_accuracy_deg)
from ..frames import Pose, wrap_deg
from ..query import to_working_resolution
from ..render import RayCaster
from ..search.candidates import SearchPreset, ground_below
from ..uncertainty import R68_PER_SIGMA

__all__ = ["SCENARIOS", "PAPER_CAMERA", "TRUTH_PITCH_STD_DEG", "TRUTH_ROLL_STD_DEG", "EvalQuery", "gnss_sigma_m",
           "imu_yaw_sigma_deg", "query_rng", "draw_truth", "draw_prior", "draw_query"]

SCENARIOS: tuple[str, ...] = ("street", "foliage", "alley")
#: The paper's phone camera (§3.5).
PAPER_CAMERA = Intrinsics.from_fov(120.0, 1000, 750)
TRUTH_PITCH_STD_DEG = 2.0
TRUTH_ROLL_STD_DEG = 1.0
_SALT = {"street": 11, "foliage": 22, "alley": 33}


def gnss_sigma_m(scenario: str) -> float:
    """Per-axis sigma of the scenario's GNSS error: a Rayleigh's mean is sigma * sqrt(pi / 2)."""
    try:
        return GNSS_MEAN_ERROR_M[scenario] / math.sqrt(math.pi / 2.0)
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})") from None


def imu_yaw_sigma_deg() -> float:
    """Sigma of the IMU yaw error: a half-normal's mean is sigma * sqrt(2 / pi)."""
    return IMU_YAW_MEAN_ABS_ERROR_DEG / math.sqrt(2.0 / math.pi)


def query_rng(seed: int, scenario: str, index: int, stream: int = 0) -> np.random.Generator:
    if scenario not in _SALT:
        raise ValueError(f"unknown scenario {scenario!r} (choose from {', '.join(SCENARIOS)})")
    return np.random.default_rng(np.random.SeedSequence([int(seed), _SALT[scenario], int(index), int(stream)]))


@dataclass
class EvalQuery:
    scenario: str
    index: int
    truth: Pose
    prior: Pose
    query: np.ndarray  # (h, w) labels at the working resolution
    intrinsics: Intrinsics  # the camera at the working resolution
    gnss_error_m: float
    gnss_sigma_m: float  # per-axis sigma the error was drawn with
    imu_yaw_error_deg: float  # prior yaw - truth yaw (wrapped)
    source: str  # "reality" | "model"
    ideal_query: np.ndarray | None = None  # the labels before any segmentation noise (set by the evaluation)

    @property
    def prior_accuracy_m(self) -> float:
        """The receiver's stated horizontal accuracy (68 % radius) for this error distribution."""
        return self.gnss_sigma_m * R68_PER_SIGMA

    @property
    def prior_yaw_accuracy_deg(self) -> float:
        """The compass's stated accuracy (68 % half-width) of the drawn IMU yaw error: ~1 sigma."""
        return stated_yaw_accuracy_deg()

    def truth_in_disc(self, preset: SearchPreset) -> bool:
        return self.gnss_error_m <= preset.radius_m

    def truth_in_yaw_range(self, preset: SearchPreset) -> bool:
        return abs(self.imu_yaw_error_deg) <= preset.yaw_range_deg

    def to_json(self) -> dict:
        def pose(p: Pose) -> dict:
            return {"position_local_m": [float(v) for v in p.position_m], "yaw_deg": p.yaw_deg, "pitch_deg": p.pitch_deg,
                    "roll_deg": p.roll_deg}

        return {"scenario": self.scenario, "index": self.index, "truth": pose(self.truth), "prior": pose(self.prior),
                "gnss_error_m": self.gnss_error_m, "gnss_sigma_m": self.gnss_sigma_m,
                "prior_accuracy_m": self.prior_accuracy_m, "prior_yaw_accuracy_deg": self.prior_yaw_accuracy_deg,
                "imu_yaw_error_deg": self.imu_yaw_error_deg,
                "imu_pitch_error_deg": float(wrap_deg(self.prior.pitch_deg - self.truth.pitch_deg)),
                "imu_roll_error_deg": float(wrap_deg(self.prior.roll_deg - self.truth.roll_deg)),
                "source": self.source}


def draw_truth(city, model_caster: RayCaster, rng: np.random.Generator) -> Pose:
    xy = np.asarray(city.sample_street_position(rng, margin_m=1.5), dtype=float)
    zg, ok = ground_below(model_caster, xy[None])
    z = (float(zg[0]) if ok[0] else 0.0) + CAMERA_HEIGHT_M
    return Pose((float(xy[0]), float(xy[1]), z), float(wrap_deg(rng.uniform(-180.0, 180.0))),
                float(rng.normal(0.0, TRUTH_PITCH_STD_DEG)), float(rng.normal(0.0, TRUTH_ROLL_STD_DEG)))


def draw_prior(truth: Pose, scenario: str, rng: np.random.Generator, *, within: SearchPreset | None = None,
               max_tries: int = 100_000) -> tuple[Pose, float, float]:
    """A GNSS/IMU prior around the truth: (prior, horizontal error m, yaw error deg).

    ``within`` (the Monte-Carlo study only) redraws until the truth lies inside that
    preset's search disc and yaw range; the evaluation never does.
    """
    sigma = gnss_sigma_m(scenario)
    ys = imu_yaw_sigma_deg()
    for _ in range(max_tries):
        err = rng.normal(0.0, sigma, 2)
        yaw_err = float(rng.normal(0.0, ys))
        dp, dr = rng.normal(0.0, IMU_TILT_STD_DEG, 2)
        if within is None or (math.hypot(*err) <= within.radius_m - within.spacing_m and abs(yaw_err) <= within.yaw_range_deg):
            break
    else:
        raise RuntimeError(f"no prior inside the search space after {max_tries} draws")
    prior = Pose((truth.position_m[0] + float(err[0]), truth.position_m[1] + float(err[1]), truth.position_m[2]),
                 float(wrap_deg(truth.yaw_deg + yaw_err)), truth.pitch_deg + float(dp), truth.roll_deg + float(dr))
    return prior, float(math.hypot(*err)), yaw_err


def draw_query(city, scenario: str, index: int, *, seed: int, model_caster: RayCaster, reality_caster: RayCaster | None,
               intrinsics: Intrinsics = PAPER_CAMERA, working_width_px: int | None = 250, source: str = "reality",
               within: SearchPreset | None = None) -> EvalQuery:
    """Query ``index`` of ``scenario`` (reproducible from ``seed``; see the module docs)."""
    if source not in ("reality", "model"):
        raise ValueError(f"source must be 'reality' or 'model', got {source!r}")
    rng = query_rng(seed, scenario, index)
    truth = draw_truth(city, model_caster, rng)
    prior, err, yaw_err = draw_prior(truth, scenario, rng, within=within)
    caster = model_caster if source == "model" or reality_caster is None else reality_caster
    full = caster.perspective(truth, intrinsics).labels
    if working_width_px and working_width_px < intrinsics.width:
        q, k = to_working_resolution(full, intrinsics, working_width_px)
    else:
        q, k = full, intrinsics
    return EvalQuery(scenario, int(index), truth, prior, q, k, err, gnss_sigma_m(scenario), yaw_err,
                     "model" if caster is model_caster else "reality")
