"""The public engine: ``load_scene``, ``load_query``, ``Prior``, ``Config`` / ``CONFIGS`` and
``Localizer``.  The CLI, the service, the evaluation, the demo and the benchmarks all
localize through :meth:`Localizer.localize`, so a number one of them reports is what the
others give for the same inputs.

    import semvps
    scene = semvps.load_scene("synthetic:street:0")
    loc = semvps.Localizer(scene)
    query = semvps.load_query("labels.png", camera="fov_deg=120")
    prior = semvps.Prior(position_model=(E, N, U), yaw_deg=40.0, accuracy_m=12.0)
    result = loc.localize(query, prior)
    result.to_json()
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .camera import Intrinsics
from .classes import VOID
from .citymodel.scene import Scene
from .frames import Pose, wrap_deg
from .geo import GeoFrame
from .likelihood import LikelihoodParams, params_for_class_set
from .localize import METHOD_NAMES, LocalizationResult, LocalizeError, check_prior, localize as search_and_score
from .query import Query
from .render import RayCaster
from .search import region as rg
from .search.candidates import PRESETS, CandidateSet, SearchPreset, get_preset, make_candidates
from .search.panoramas import MappedPanoramas

__all__ = ["load_scene", "load_query", "Prior", "Config", "CONFIGS", "DEFAULT_CONFIG", "Localizer", "scene_geo", "choose_class_set",
           "scene_in_class_set", "query_in_class_set"]

Progress = Callable[[int, int], None]


# ----------------------------------------------------------------------------- scenes and queries


def scene_geo(scene: Scene) -> GeoFrame | None:
    """The scene's local frame <-> model CRS <-> WGS84, or None for a scene without a CRS."""
    return GeoFrame(scene.crs, tuple(float(v) for v in scene.origin_m)) if scene.crs else None


def load_scene(spec: str | Path | list, crs: str | None = None, *, lod: str | None = None,
               rules: str | Path | None = None, class_set=None) -> Scene:
    """A city model: a CityJSON / CityGML / OBJ / glTF / PLY / VRML97 file, a folder of tiles,
    a comma-separated list of files, or ``synthetic:PRESET[:SEED][:model|reality]``.

    ``crs`` supplies (or overrides) the model's CRS, e.g. ``"EPSG:2326"``. ``class_set``
    (``"materials"``, ``"coarse"``, ``"fine"`` or a ClassSet; None: the rules', default
    materials) labels a model file with that set's shipped rules; a synthetic city is
    relabelled into it (:func:`scene_in_class_set`).
    """
    if class_set is not None:
        from .classes import get_class_set

        class_set = get_class_set(class_set)
    if isinstance(spec, (list, tuple)):
        paths = [Path(p) for p in spec]
    else:
        text = str(spec)
        if text.startswith("synthetic:"):
            from .citymodel import synthetic

            parts = text.split(":")
            preset = parts[1] if len(parts) > 1 and parts[1] else "street"
            try:
                seed = int(parts[2]) if len(parts) > 2 else 0
            except ValueError:
                raise LocalizeError(f"scene {text!r}: the seed must be an integer") from None
            which = parts[3] if len(parts) > 3 else "model"
            if which not in ("model", "reality"):
                raise LocalizeError(f"scene {text!r}: the last part must be 'model' or 'reality'")
            sc = getattr(synthetic.make_city(preset, seed), which)
            if class_set is None:
                return sc
            return scene_in_class_set(sc, class_set, building_faces=synthetic.is_building_id(sc.face_object))
        paths = [Path(p) for p in text.split(",")]
    for p in paths:
        if not p.exists():
            raise LocalizeError(f"model {str(p)!r} not found")
    from .citymodel.load import load_model

    return load_model(paths if len(paths) > 1 else paths[0], crs=crs, lod=lod, rules=rules, class_set=class_set).scene


def load_query(path, palette: str = "auto", camera: str | Intrinsics | None = None, *, unknown: str = "error",
               exif=True, distortion=None, class_set=None, max_pixels: int | None = None) -> Query:
    """A label image as segmenters write it (class ids, the paper palette, Cityscapes, ADE20K
    or a TOML mapping) and its camera (``camera`` spec, else the photo's EXIF, else 120°).
    ``class_set``: the set to read it into (a name or ClassSet; default materials)."""
    from .classes import MATERIALS, get_class_set
    from .query import DEFAULT_MAX_PIXELS, load_query as _load

    return _load(path, palette=palette, unknown=unknown, camera_spec=camera, exif=exif, distortion=distortion,
                 class_set=get_class_set(class_set) if class_set is not None else MATERIALS,
                 max_pixels=max_pixels or DEFAULT_MAX_PIXELS)


def choose_class_set(scene: Scene, query: Query):
    """The class set ``--class-set auto`` picks for this model and query
    (:func:`semvps.classcompat.choose_class_set`: coarse for an LoD2 model with a generic
    segmenter, fine when both carry fine materials, else materials); a ``ClassSetChoice``
    with ``.class_set`` and ``.reason``."""
    from .classcompat import choose_for_scene

    return choose_for_scene(scene, getattr(query, "class_set", None) or scene.class_set,
                            getattr(query, "producible_classes", None), getattr(query, "labels", None))


def scene_in_class_set(scene: Scene, class_set, *, building_faces=None) -> Scene:
    """``scene`` relabelled into ``class_set`` (by :func:`semvps.classes.class_set_lut`);
    ``building_faces`` (bool per face) stay building surfaces (roofs and doors are
    ``building`` in coarse, as the coarse rules label them; ``load_scene`` passes a synthetic
    city's buildings). A model file is better reloaded with ``load_scene(..., class_set=)``:
    its rules label it directly."""
    from .classcompat import scene_in_class_set as _convert
    from .classes import get_class_set

    return _convert(scene, get_class_set(class_set), building_faces=building_faces)


def query_in_class_set(query: Query, class_set) -> Query:
    """``query`` with its labels converted into ``class_set`` (reload the label image with
    ``load_query(..., class_set=)`` where you can: a palette preset maps into each set directly)."""
    from .classes import MATERIALS, get_class_set

    cs = get_class_set(class_set)
    src = getattr(query, "class_set", None) or MATERIALS
    if src == cs:
        return query
    labels, prod = _labels_in_class_set(np.asarray(query.labels, dtype=np.uint8), query.producible_classes, src, cs)
    return replace(query, labels=labels, producible_classes=prod, class_set=cs)


def _labels_in_class_set(labels: np.ndarray, producible, src, dst) -> tuple[np.ndarray, tuple[int, ...] | None]:
    """uint8 labels of class set ``src`` and the classes its source can produce (None: all), in ``dst``."""
    from .classes import class_set_lut

    lut = class_set_lut(src, dst)
    return lut[labels], None if producible is None else tuple(sorted({int(lut[i]) for i in producible} - {VOID}))


# ----------------------------------------------------------------------------- prior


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


# ----------------------------------------------------------------------------- configuration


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
    #: ``ok`` only when the 68 % radius is at most this (m); above it the answer is ``low_confidence``
    ok_max_accuracy_m: float = 5.0
    #: camera height above the ground (m) where the prior states no altitude with an accuracy
    camera_height_m: float = 1.5

    def __post_init__(self) -> None:
        if not isinstance(self.region, SearchPreset) and self.region != "auto" and self.region not in PRESETS:
            raise LocalizeError(f"config {self.name!r}: region {self.region!r} is not 'auto' nor a preset ({', '.join(PRESETS)})")
        if self.scorer not in ("fast", "exact"):
            raise LocalizeError(f"config {self.name!r}: scorer must be 'fast' or 'exact', got {self.scorer!r}")
        if self.method not in METHOD_NAMES:
            raise LocalizeError(f"config {self.name!r}: method must be one of {', '.join(METHOD_NAMES)}, got {self.method!r}")
        if not (self.spacing_m > 0 and self.yaw_step_deg > 0 and self.pano_res_deg > 0):
            raise LocalizeError(f"config {self.name!r}: spacing_m, yaw_step_deg and pano_res_deg must be > 0")
        if int(self.top_k) < 1:
            raise LocalizeError(f"config {self.name!r}: top_k must be >= 1, got {self.top_k}")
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


def auto_preset(region: rg.Region, config: Config) -> SearchPreset:
    """The grid of an ``auto`` region: ``config.spacing_m`` / ``yaw_step_deg``, camera on the
    ground (+1.5 m: a phone's GNSS height is worse than the terrain model's)."""
    return SearchPreset("auto", region.radius_m, config.spacing_m, region.yaw_range_deg, config.yaw_step_deg)


def region_and_preset(prior: Prior, config: Config) -> tuple[rg.Region, SearchPreset]:
    if config.region == "auto":
        region = rg.region_from_accuracy(prior.accuracy_m, prior.yaw_accuracy_deg, compass_free=prior.yaw_deg is None,
                                         names=("Prior.accuracy_m", "Prior.yaw_accuracy_deg"))
        return region, auto_preset(region, config)
    p = config.region if isinstance(config.region, SearchPreset) else get_preset(config.region)
    if prior.yaw_deg is None:  # no compass: a fixed preset still searches the full circle
        p = p.with_(yaw_range_deg=180.0)
    return rg.Region(p.radius_m, p.yaw_range_deg, f"preset {p.name}"), p


# ----------------------------------------------------------------------------- the engine


@dataclass
class SearchReport:
    """What the search did: its region, each attempt, and how many candidates each level scored."""

    region: dict
    escalations: list[dict] = field(default_factory=list)
    levels: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"region": self.region, "escalations": self.escalations, "final_radius_m": self.region["radius_m"],
                "final_yaw_range_deg": self.region["yaw_range_deg"], "levels": self.levels}


def _plain(v):
    """A JSON-ready scalar (numpy ints and floats as Python's)."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


def _level_stats(res) -> list[dict]:
    st = getattr(res, "stats", None) or {}
    out = []
    for i, lv in enumerate(st.get("levels", []) or []):
        if isinstance(lv, dict):
            out.append({"level": i, **{k: _plain(v) for k, v in lv.items() if isinstance(v, (int, float, str, np.integer, np.floating))}})
    if "exact" in st and isinstance(st["exact"], (int, np.integer)):
        out.append({"level": "exact", "candidates": int(st["exact"])})
    return out


class Localizer:
    """One scene (its ray caster, geo frame and optional panorama DB), loaded once; localizes
    queries against it.  Thread-safe for concurrent :meth:`localize` calls."""

    def __init__(self, scene: Scene | str | Path, db: str | Path | object | None = None, *, crs: str | None = None,
                 strict_db: bool = True, caster: RayCaster | None = None):
        self.scene = load_scene(scene, crs) if isinstance(scene, (str, Path)) else scene
        self.caster = caster or RayCaster(self.scene)
        self.caster.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]))  # build the BVH before threads share it
        self.geo = scene_geo(self.scene)
        self._lock = threading.Lock()
        self._mapped_casters: dict[bytes, RayCaster] = {}
        self.db = None
        if db is not None:
            from .db import PanoramaDB

            self.db = PanoramaDB.open(db) if isinstance(db, (str, Path)) else db
            # the one DB check rule: rendered from this very model (class set, CRS, origin and content)
            self.db.check_scene(self.scene, strict=strict_db)

    def close(self) -> None:
        self.caster.close()
        for c in self._mapped_casters.values():
            c.close()
        if self.db is not None and hasattr(self.db, "close"):
            self.db.close()

    def __enter__(self) -> "Localizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- inputs ------------------------------------------------------------------------------
    def prior_pose(self, prior: Prior | Pose) -> Pose:
        return prior if isinstance(prior, Pose) else prior.pose(self.scene, self.geo)

    def candidates(self, prior_pose: Pose, preset: SearchPreset) -> CandidateSet:
        check_prior(prior_pose, self.scene, margin_m=preset.radius_m)
        if self.db is not None:
            from .db import candidates_from_db

            c = candidates_from_db(self.db, prior_pose, preset)
        else:
            c = make_candidates(self.caster, prior_pose, preset)
        if len(c.positions_m) == 0:
            n_nodes = int(c.n_dropped)
            where = "in the panorama DB" if self.db is not None else "in the model"
            raise LocalizeError(
                f"no free camera position within {preset.radius_m:g} m of the prior ({n_nodes} grid nodes at "
                f"{preset.spacing_m:g} m tried {where}: all inside buildings, under roofs, at walls or off the model)")
        return c

    # -- the one localization path ----------------------------------------------------------
    def localize(self, query: Query | tuple, prior: Prior | Pose, config: Config | str | None = None, *,
                 progress: Progress | None = None, prior_accuracy_m: float | None = None,
                 search_region: tuple[Pose, SearchPreset] | None = None, refine: bool | None = None) -> LocalizationResult:
        """Localize one query (a :class:`~semvps.query.Query` or ``(labels, intrinsics)``)
        around a prior.  The CLI, the service, the evaluation, the demo and the sequence filter
        call this.  ``search_region=(centre, preset)`` searches that region instead of the one
        the prior's accuracies give, without escalation (a filter's predicted region);
        ``refine`` overrides the configuration's."""
        cfg = get_config(config)
        t0 = time.perf_counter()
        labels, k = (query.labels, query.intrinsics) if hasattr(query, "labels") else query
        if isinstance(prior, Pose):  # internal callers with a local-frame prior
            prior = Prior(position_model=tuple(self.scene.to_model(np.asarray(prior.position_m))), yaw_deg=prior.yaw_deg,
                          pitch_deg=prior.pitch_deg, roll_deg=prior.roll_deg, accuracy_m=prior_accuracy_m)
        pose = self.prior_pose(prior)
        if search_region is not None:
            pose, preset = search_region
            region = rg.Region(preset.radius_m, preset.yaw_range_deg, f"given region {preset.name}")
            cfg = cfg.with_(escalate=False)
        else:
            region, preset = region_and_preset(prior, cfg)
        if refine is not None:
            cfg = cfg.with_(refine=bool(refine))
        if preset.altitude == "prior" and not prior.has_height:
            raise LocalizeError(f"configuration {cfg.name!r} (preset {preset.name}) takes the camera height from the "
                                "prior: give its height (U or h)")
        report = SearchReport(region.to_json())
        labels, caster, panoramas, resolution = self._resolve_classes(np.asarray(labels), cfg,
                                                                      getattr(query, "producible_classes", None),
                                                                      getattr(query, "class_set", None))
        res = self._search(labels, k, pose, preset, cfg, prior, progress, caster, panoramas)
        report.levels = _level_stats(res.search)
        if cfg.escalate:
            why = self._escalation_reason(res, pose, preset)
            if why and (region.radius_m < rg.MAX_RADIUS_M or region.yaw_range_deg < 180.0):
                bigger = rg.escalated(region)
                p2 = auto_preset(bigger, cfg) if cfg.region == "auto" else preset.with_(radius_m=bigger.radius_m, yaw_range_deg=180.0)
                try:
                    res2 = self._search(labels, k, pose, p2, cfg, prior, progress, caster, panoramas)
                except LocalizeError:
                    res2 = None
                taken = res2 is not None and res2.scores["likelihood"] > res.scores["likelihood"]
                report.escalations.append({"reason": why, "radius_m": bigger.radius_m, "yaw_range_deg": bigger.yaw_range_deg,
                                           "likelihood_before": res.scores["likelihood"],
                                           "likelihood_after": None if res2 is None else res2.scores["likelihood"],
                                           "taken": bool(taken)})
                if taken:
                    res, region, preset = res2, bigger, p2
                    report.region = bigger.to_json()
                    report.levels = _level_stats(res.search)
        res.search_report = report
        if resolution is not None:
            res.classes_used = list(resolution.classes_used)
            res.warnings = list(resolution.warnings)
        res.class_set = self.scene.class_set.name
        res.preset = cfg.name if cfg.region == "auto" else str(preset.name)
        res.region_radius_m = float(region.radius_m)
        if cfg.depth:
            res.depth_m = self.depth_at(res.pose, k)
        res.timing_s["total_s"] = time.perf_counter() - t0
        return res

    def depth_at(self, pose: Pose, intrinsics: Intrinsics) -> np.ndarray:
        """The model's range image (m along each pixel's ray, inf = sky) at a pose and camera."""
        return self.caster.perspective(pose, intrinsics, with_range=True).range_m

    def _resolve_classes(self, labels: np.ndarray, cfg: Config, query_classes=None, query_class_set=None):
        """(query labels, caster, panoramas, resolution) after model/query class compatibility
        (a query in another class set than the model's is converted into the model's)."""
        from .classcompat import ClassCompatibilityError, resolve_for_scene

        if query_class_set is not None and query_class_set != self.scene.class_set and labels.dtype == np.uint8:
            labels, query_classes = _labels_in_class_set(labels, query_classes, query_class_set, self.scene.class_set)
        if not cfg.class_compat or labels.dtype != np.uint8 or labels.ndim != 2:
            return labels, self.caster, self.db, None
        try:
            r = resolve_for_scene(self.scene, labels, query_classes=query_classes)
        except ClassCompatibilityError as e:
            raise LocalizeError(str(e)) from None
        if r.identity:
            return labels, self.caster, self.db, r
        ident = np.where(np.arange(256) < self.scene.class_set.n, np.arange(256), VOID).astype(np.uint8)
        if np.array_equal(r.model_mapping, ident):
            return r.apply(labels), self.caster, self.db, r
        # the model renders classes the query can never show: render a remapped copy (cached per mapping)
        key = r.model_mapping.tobytes()
        with self._lock:
            caster = self._mapped_casters.get(key)
            if caster is None:
                from .classcompat import remap_scene

                caster = self.caster.with_classes(remap_scene(self.scene, r.model_mapping))  # the BVH shared
                self._mapped_casters[key] = caster
        panoramas = None if self.db is None else MappedPanoramas(self.db, r.model_mapping)
        return r.apply(labels), caster, panoramas, r

    def _search(self, labels, k, pose: Pose, preset: SearchPreset, cfg: Config, prior: Prior, progress,
                caster: RayCaster, panoramas) -> LocalizationResult:
        cands = self.candidates(pose, preset)
        schedule = cfg.schedule
        if schedule is None and cfg.scorer == "fast":
            from .search.fast import schedule_for_region

            schedule = schedule_for_region(preset.radius_m, preset.spacing_m, preset.yaw_range_deg, preset.yaw_step_deg)
        return search_and_score(
            caster, labels, k, pose, preset, geo=self.geo, working_width_px=cfg.working_width_px,
            bf_threshold_px=cfg.bf_threshold_px, params=cfg.params or params_for_class_set(self.scene.class_set),
            pano_res_deg=cfg.pano_res_deg, progress=progress,
            scorer=cfg.scorer, refine=cfg.refine, panoramas=panoramas, candidates=cands, prior_accuracy_m=prior.accuracy_m,
            temperature=cfg.temperature, top_k=cfg.top_k, schedule=schedule, backend=cfg.backend, method=cfg.method)

    @staticmethod
    def _escalation_reason(res: LocalizationResult, prior_pose: Pose, preset: SearchPreset) -> str:
        """Why the answer is not to be trusted as it stands ('' when it is)."""
        g = res.grid_pose or res.pose
        d = math.hypot(g.position_m[0] - prior_pose.position_m[0], g.position_m[1] - prior_pose.position_m[1])
        reasons = []
        if d >= preset.radius_m - 1.5 * preset.spacing_m:
            reasons.append(f"best position on the rim ({d:.1f} m of {preset.radius_m:g} m)")
        if preset.yaw_range_deg < 180.0:
            dy = abs(float(wrap_deg(g.yaw_deg - prior_pose.yaw_deg)))
            if dy >= preset.yaw_range_deg - 1.5 * preset.yaw_step_deg:
                reasons.append(f"best yaw at the edge of the range ({dy:.0f}° of ±{preset.yaw_range_deg:g}°)")
        if res.status == "low_confidence":
            reasons.append(res.reason)
        return "; ".join(reasons)
