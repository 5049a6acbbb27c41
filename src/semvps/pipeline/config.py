"""The inputs of one localization besides the scene and the query: the phone's prior
(:class:`Prior`) and the run's configuration (:class:`Config`, the named :data:`CONFIGS`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from ..citymodel.scene import Scene
from ..frames import Pose
from ..geo import GeoFrame
from ..likelihood import LikelihoodParams
from ..localize import METHOD_NAMES, LocalizeError
from ..search import region as rg
from ..search.candidates import PRESETS, SearchPreset

__all__ = ["Prior", "Config", "CONFIGS", "DEFAULT_CONFIG", "get_config", "scene_geo", "PICKS"]

#: How the answer is picked among the refined basins: the posterior's maximum (likelihood x
#: GNSS x compass, the default) or the likelihood's argmax (eq. 21, the paper's rule).
PICKS = ("posterior", "likelihood")


def scene_geo(scene: Scene) -> GeoFrame | None:
    """The scene's local frame <-> model CRS <-> WGS84, or None for a scene without a CRS."""
    return GeoFrame(scene.crs, tuple(float(v) for v in scene.origin_m)) if scene.crs else None


@dataclass(frozen=True)
class Prior:
    """The phone's GNSS/IMU prior.

    Position: ``position_model`` (E, N[, U]) in the model CRS, or ``latlon`` (lat, lon[, h])
    in WGS84 (h in the model's vertical datum).  ``yaw_deg`` is the heading of the optical
    axis clockwise from grid north (None: no compass, the full circle is searched);
    pitch/roll from gravity.  ``accuracy_m`` is the stated 68 % horizontal radius
    (``Location.getAccuracy()``), ``yaw_accuracy_deg`` the 68 % compass half-width
    (``getBearingAccuracyDegrees()``); None = not stated.
    """

    position_model: tuple[float, ...] | None = None
    yaw_deg: float | None = None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    accuracy_m: float | None = None
    yaw_accuracy_deg: float | None = None
    latlon: tuple[float, ...] | None = None
    #: stated 68 % vertical accuracy of the prior's altitude (m; GST's sigma_alt, GeoPose
    #: ``altitudeAccuracy``); with an altitude it puts the cameras at that altitude
    altitude_accuracy_m: float | None = None

    def __post_init__(self) -> None:
        if (self.position_model is None) == (self.latlon is None):
            raise LocalizeError("Prior needs exactly one of position_model=(E, N[, U]) or latlon=(lat, lon[, h])")
        name, v = ("position_model", self.position_model) if self.latlon is None else ("latlon", self.latlon)
        try:
            vals = [float(x) for x in v]
        except (TypeError, ValueError):
            raise LocalizeError(f"Prior.{name} must be 2 or 3 numbers, got {v!r}") from None
        if not 2 <= len(vals) <= 3 or not all(math.isfinite(x) for x in vals):
            raise LocalizeError(f"Prior.{name} must be 2 or 3 finite numbers, got {v!r}")
        if self.latlon is not None and not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180):
            raise LocalizeError(f"Prior.latlon {v!r}: latitude must be in [-90, 90] and longitude in [-180, 180]")
        for k, lo, hi in (("yaw_deg", -360, 360), ("pitch_deg", -90, 90), ("roll_deg", -360, 360)):
            a = getattr(self, k)
            if a is None and k == "yaw_deg":
                continue
            if not (isinstance(a, (int, float)) and math.isfinite(a) and lo <= a <= hi):
                raise LocalizeError(f"Prior.{k} = {a!r}: must be a finite angle in [{lo}, {hi}] degrees")
        rg.check_accuracy(self.accuracy_m, "Prior.accuracy_m", max_value=rg.MAX_ACCURACY_M, unit="m")
        rg.check_accuracy(self.yaw_accuracy_deg, "Prior.yaw_accuracy_deg", max_value=1e6, unit="deg")
        rg.check_accuracy(self.altitude_accuracy_m, "Prior.altitude_accuracy_m", max_value=rg.MAX_ACCURACY_M, unit="m")

    @property
    def has_height(self) -> bool:
        return len(self.position_model if self.latlon is None else self.latlon) == 3

    def pose(self, scene: Scene, geo: GeoFrame | None = None) -> Pose:
        """The prior as a local-frame Pose (yaw 0 when there is no compass; height: the given
        one, else the scene origin's — the search puts cameras on the ground anyway)."""
        if self.latlon is not None:
            geo = geo or scene_geo(scene)
            if geo is None:
                raise LocalizeError(f"a latlon prior needs a scene with a CRS; scene {scene.name!r} has none (give its CRS)")
            p = geo.local_from_latlon(*self.latlon[:2], self.latlon[2] if len(self.latlon) > 2 else None)
        else:
            v = [float(x) for x in self.position_model]
            p = scene.to_local(np.array([v[0], v[1], v[2] if len(v) > 2 else scene.origin_m[2]]))
        return Pose(tuple(float(x) for x in p), float(self.yaw_deg or 0.0), float(self.pitch_deg), float(self.roll_deg))


@dataclass(frozen=True)
class Config:
    """Everything one localization run needs besides the scene, query and prior.

    ``region``: ``"auto"`` (the disc and yaw range from the prior's stated accuracies,
    :mod:`semvps.search.region`) or a fixed preset name (``paper-imu``, ``paper-full``,
    ``demo``, ``small``, ``tiny``).  ``method``: what the search ranks by (``combined`` =
    eq. 20; ``dice`` / ``jaccard`` / ``bf`` one metric; ``skyline`` sky vs non-sky [21]).
    ``escalate``: search once more over the next ring and the full yaw circle when the
    answer lies on the region's rim or is not trusted.
    """

    name: str = "auto"
    region: str | SearchPreset = "auto"  # "auto", a preset name, or a SearchPreset of one's own
    spacing_m: float = 1.0  # grid spacing of the auto region (the paper's)
    yaw_step_deg: float = 1.0
    scorer: str = "fast"
    method: str = "combined"
    schedule: object | None = None  # a semvps.search.fast.FastSchedule (None: the default cascade)
    top_k: int = 16
    backend: str = "numpy"
    refine: bool = True
    escalate: bool = True
    params: LikelihoodParams | None = None  # None: the class set's Table I (semvps.likelihood.params_for_class_set)
    temperature: float | None = None
    working_width_px: int | None = 250
    bf_threshold_px: float | None = None
    pano_res_deg: float = 0.25
    depth: bool = False  # also render the model's range image at the answer (result.depth_m)
    #: match only on classes both the model and the query can produce (semvps.classcompat):
    #: a facade material the model lacks merges into its facade class, foliage it lacks is void
    class_compat: bool = True
    #: the answer: the posterior's maximum over the refined basins ("posterior") or the
    #: likelihood's argmax ("likelihood", the paper's eq. 21; refines the winner only)
    pick: str = "posterior"
    #: distinct modes of the search (non-maximum suppression in position and yaw) refined
    #: continuously in x, y, yaw, pitch and roll before the pick ("posterior" only)
    basins: int = 4
    #: share of the heavy tail of the GNSS and compass priors (a prior stated too
    #: optimistically must not pull the answer away from a clear match)
    prior_floor: float = 0.1
    #: the temperature of the likelihood in the pick and the cascade's ranking (the posterior
    #: of the accuracies keeps ``temperature``, semvps.uncertainty.DEFAULT_TEMPERATURE = 24).
    #: Refined likelihoods of distinct basins differ by a few per cent where the match is clear:
    #: at 4, a 3 m nearer prior outweighed a 10 % better match (the demo); at 16, a prior 38 m
    #: nearer (GNSS 51 m off, stated 43 m) and 40° of compass outweighed 0.92 against 0.80
    #: (foliage). At 40 the prior decides between basins whose likelihoods differ by less than
    #: ~10 %, as between look-alike places (e^(3.6/40) = 1.09 for a 3.6-nat prior gap).
    #: At 120 (e^(3.6/120) = 1.03) the match decides more often: through the whole evaluation,
    #: foliage went from 2.10 to 1.71 m (seed 0) and from 3.45 to 1.20 m (seed 1), street and
    #: alley unchanged (docs/evaluation.md).
    pick_temperature: float = 120.0
    #: a prior or an answer farther than this from every building surface is ``failed``
    #: (nothing to match: the ground added around a model reaches ~1 km beyond it)
    max_building_distance_m: float = 50.0
    #: ``ok`` only when the posterior's spread (its 68 % radius, ``uncertainty.spread_m``) is at most
    #: this (m); above it the answer is ``low_confidence``
    ok_max_accuracy_m: float = 5.0
    #: ... and the yaw accuracy at most this (°; semvps.uncertainty.OK_MAX_YAW_ACCURACY_DEG says why)
    ok_max_yaw_accuracy_deg: float = 15.0
    #: the reported 68 % radius of a refined answer from its basin's measured precision (19 renders
    #: around it, semvps.local_accuracy); False: the posterior's spread, as the status reads it
    local_accuracy: bool = True
    #: camera height above the ground (m) where the prior states no altitude with an accuracy
    camera_height_m: float = 1.5
    #: the canyon grid (``auto`` regions): where at least ``canyon_share`` of the region's grid
    #: nodes have a wall within ``canyon_wall_m``, the region is searched at ``canyon_spacing_m``
    #: (None: never).  Between close walls the likelihood's peak is narrower than the grid: in
    #: the alley, 0.25 m across the street takes the exact likelihood from 0.96 to 0.001 (the
    #: boundary term), so no node of a 1 m grid sees the true basin and a look-alike wins.
    canyon_spacing_m: float | None = 0.25
    canyon_wall_m: float = 3.0
    canyon_share: float = 0.25

    def __post_init__(self) -> None:
        if not isinstance(self.region, SearchPreset) and self.region != "auto" and self.region not in PRESETS:
            raise LocalizeError(f"config {self.name!r}: region {self.region!r} is not 'auto' nor a preset ({', '.join(PRESETS)})")
        if self.scorer not in ("fast", "exact"):
            raise LocalizeError(f"config {self.name!r}: scorer must be 'fast' or 'exact', got {self.scorer!r}")
        if self.method not in METHOD_NAMES:
            raise LocalizeError(f"config {self.name!r}: method must be one of {', '.join(METHOD_NAMES)}, got {self.method!r}")
        if not (self.spacing_m > 0 and self.yaw_step_deg > 0 and self.pano_res_deg > 0):
            raise LocalizeError(f"config {self.name!r}: spacing_m, yaw_step_deg and pano_res_deg must be > 0")
        if self.canyon_spacing_m is not None and not (0 < float(self.canyon_spacing_m) <= self.spacing_m):
            raise LocalizeError(f"config {self.name!r}: canyon_spacing_m must be in (0, spacing_m] or None, got {self.canyon_spacing_m!r}")
        if not (self.canyon_wall_m > 0 and 0 < self.canyon_share <= 1):
            raise LocalizeError(f"config {self.name!r}: canyon_wall_m must be > 0 and canyon_share in (0, 1]")
        if int(self.top_k) < 1:
            raise LocalizeError(f"config {self.name!r}: top_k must be >= 1, got {self.top_k}")
        if self.pick not in PICKS:
            raise LocalizeError(f"config {self.name!r}: pick must be one of {', '.join(PICKS)}, got {self.pick!r}")
        if int(self.basins) < 1:
            raise LocalizeError(f"config {self.name!r}: basins must be >= 1, got {self.basins}")
        if not float(self.pick_temperature) > 0:
            raise LocalizeError(f"config {self.name!r}: pick_temperature must be > 0, got {self.pick_temperature}")
        if not 0.0 < float(self.prior_floor) < 1.0:
            raise LocalizeError(f"config {self.name!r}: prior_floor must be in (0, 1), got {self.prior_floor}")
        if not (float(self.ok_max_accuracy_m) > 0 and float(self.camera_height_m) >= 0):
            raise LocalizeError(f"config {self.name!r}: ok_max_accuracy_m must be > 0 and camera_height_m >= 0")
        if not float(self.ok_max_yaw_accuracy_deg) > 0:
            raise LocalizeError(f"config {self.name!r}: ok_max_yaw_accuracy_deg must be > 0, got {self.ok_max_yaw_accuracy_deg}")
        if self.working_width_px is not None and int(self.working_width_px) < 16:
            raise LocalizeError(f"config {self.name!r}: working_width_px must be >= 16 or None, got {self.working_width_px}")

    def with_(self, **kw) -> "Config":
        return replace(self, **kw)

    def to_json(self) -> dict:
        d = asdict(self)
        d["params"] = "Table I of the class set" if self.params is None else getattr(self.params, "source", str(self.params))
        d["schedule"] = None if self.schedule is None else repr(self.schedule)
        if isinstance(self.region, SearchPreset):
            d["region"] = asdict(self.region) | {"name": str(self.region.name)}
        return d


DEFAULT_CONFIG = Config()
#: Named configurations.  ``auto`` is the one default of the CLI, the Python API, the service
#: and ``semvps evaluate``; ``paper-imu`` is the paper's fixed space (40 m / 1 m, ±30° / 1°,
#: pitch/roll/altitude from the IMU); the baselines rank the same search by one metric or
#: by sky / non-sky.
CONFIGS: dict[str, Config] = {
    "auto": DEFAULT_CONFIG,
    "paper-likelihood": Config(name="paper-likelihood", pick="likelihood", basins=1),
    "paper-imu": Config(name="paper-imu", region="paper-imu", escalate=False),
    "paper-full": Config(name="paper-full", region="paper-full", escalate=False),
    "demo": Config(name="demo", region="demo", escalate=False),
    "small": Config(name="small", region="small", escalate=False),
    "tiny": Config(name="tiny", region="tiny", escalate=False),
    "exact": Config(name="exact", scorer="exact", region="small", escalate=False),
    "dice": Config(name="dice", method="dice"),
    "jaccard": Config(name="jaccard", method="jaccard"),
    "bf": Config(name="bf", method="bf"),
    "skyline": Config(name="skyline", method="skyline", refine=False),
}


def get_config(name: str | Config | None) -> Config:
    if name is None:
        return DEFAULT_CONFIG
    if isinstance(name, Config):
        return name
    if isinstance(name, SearchPreset):  # a search space of one's own, searched as given
        return Config(name=str(name.name), region=name, escalate=False)
    try:
        return CONFIGS[str(name)]
    except KeyError:
        raise LocalizeError(f"unknown configuration {name!r} (known: {', '.join(CONFIGS)})") from None


