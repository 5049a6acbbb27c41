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

import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from .camera import Intrinsics
from .classes import VOID
from .citymodel.scene import Scene
from .frames import Pose
from .likelihood import params_for_class_set
from .localize import LocalizationResult, LocalizeError
from .pipeline import basins as stage_refine
from .pipeline import judge as stage_judge
from .pipeline import plan as stage_plan
from .pipeline import search as stage_search
from .pipeline.config import CONFIGS, DEFAULT_CONFIG, Config, Prior, get_config, scene_geo  # noqa: F401 (public names)
from .pipeline.plan import auto_preset, region_and_preset  # noqa: F401 (used by the evaluation)
from .pipeline.prior_density import prior_density
from .query import Query
from .render import RayCaster
from .search.candidates import CandidateSet, SearchPreset
from .search.panoramas import MappedPanoramas
from .uncertainty import DEFAULT_TEMPERATURE

__all__ = ["load_scene", "load_query", "Prior", "Config", "CONFIGS", "DEFAULT_CONFIG", "Localizer", "scene_geo", "choose_class_set",
           "scene_in_class_set", "query_in_class_set"]

Progress = Callable[[int, int], None]


# ----------------------------------------------------------------------------- scenes and queries


def load_scene(spec: str | Path | list, crs: str | None = None, *, lod: str | None = None,
               rules: str | Path | None = None, class_set=None, terrain: str | Path | None = None) -> Scene:
    """A city model: a CityJSON / CityGML / OBJ / glTF / PLY / VRML97 file, a folder of tiles,
    a comma-separated list of files, or ``synthetic:PRESET[:SEED][:model|reality]``.

    ``crs`` supplies (or overrides) the model's CRS, e.g. ``"EPSG:2326"``. ``class_set``
    (``"materials"``, ``"coarse"``, ``"fine"`` or a ClassSet; None: the rules', default
    materials) labels a model file with that set's shipped rules; a synthetic city is
    relabelled into it (:func:`scene_in_class_set`).  ``terrain``: a GeoTIFF DTM (any CRS)
    used as the ground (:mod:`semvps.citymodel.terrain`).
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

            if terrain is not None:
                raise LocalizeError(f"scene {text!r}: a synthetic city makes its own ground; --terrain is for model files")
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

    return load_model(paths if len(paths) > 1 else paths[0], crs=crs, lod=lod, rules=rules, class_set=class_set,
                      terrain=terrain).scene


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


# ----------------------------------------------------------------------------- prior and configuration
# (defined in semvps.pipeline.config, the engine's inputs; re-exported here as the public names)


# ----------------------------------------------------------------------------- the engine


@dataclass
class SearchReport:
    """What the search did: its region, each attempt, and how many candidates each level scored."""

    region: dict
    escalations: list[dict] = field(default_factory=list)
    levels: list[dict] = field(default_factory=list)
    #: the grid searched: spacing and why it is finer than the configuration's (the canyon grid)
    grid: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"region": self.region, "escalations": self.escalations, "final_radius_m": self.region["radius_m"],
                "final_yaw_range_deg": self.region["yaw_range_deg"], "levels": self.levels, "grid": self.grid}


def _plain(v):
    """A JSON-ready scalar (numpy ints and floats as Python's)."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


def _grid(res) -> dict:
    return {"spacing_m": float(res.search.candidates.spacing_m), "reason": res.grid_reason}


def _after(progress: Progress | None, first: dict) -> Progress | None:
    """``progress`` of the second of two searches in a row (the canyon's 0.25 m grid after its 1 m
    grid): its steps counted after the first's (``first["total"]``, which :func:`_counting` keeps)."""
    if progress is None:
        return None
    return lambda done, total: progress(first["total"] + int(done), first["total"] + int(total))


def _counting(progress: Progress | None, first: dict) -> Progress | None:
    """``progress`` that also keeps its last total in ``first["total"]``."""
    if progress is None:
        return None

    def on(done: int, total: int) -> None:
        first["total"] = int(total)
        progress(done, total)

    return on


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
            from .db import open_db

            from .db.mapped import db_for_class_set

            # a DB in another class set serves this one when its classes merge into it (materials -> coarse);
            # a path or URL: one DB or a catalog of tiles (open_db)
            self.db = db_for_class_set(open_db(db) if isinstance(db, (str, Path)) else db, self.scene.class_set)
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
        """The candidate poses of a region around a local prior pose (the plan stage's)."""
        from .search.region import Region

        plan = stage_plan.Plan(prior_pose, Region(preset.radius_m, preset.yaw_range_deg, str(preset.name)), preset, False)
        return stage_plan.plan_candidates(self.caster, self.db, plan)

    # -- the one localization path ----------------------------------------------------------
    def localize(self, query: Query | tuple, prior: Prior | Pose, config: Config | str | None = None, *,
                 progress: Progress | None = None, prior_accuracy_m: float | None = None,
                 search_region: tuple[Pose, SearchPreset] | None = None, refine: bool | None = None) -> LocalizationResult:
        """Localize one query (a :class:`~semvps.query.Query` or ``(labels, intrinsics)``)
        around a prior.  The CLI, the service, the evaluation, the demo and the sequence filter
        call this.  ``search_region=(centre, preset)`` searches that region instead of the one
        the prior's accuracies give, without escalation (a filter's predicted region);
        ``refine`` overrides the configuration's.

        The stages (:mod:`semvps.pipeline`): *plan* (prior -> region -> candidates),
        *search* (the cascade, ranked by the log posterior), *refine* (the distinct basins
        refined below the grid, the pick) and *judge* (posterior, accuracy, status); then,
        when the answer is on the region's rim or not trusted, once more over the next ring.
        """
        cfg = get_config(config)
        t0 = time.perf_counter()
        labels, k = (query.labels, query.intrinsics) if hasattr(query, "labels") else query
        if isinstance(prior, Pose):  # internal callers with a local-frame prior
            prior = Prior(position_model=tuple(self.scene.to_model(np.asarray(prior.position_m))), yaw_deg=prior.yaw_deg,
                          pitch_deg=prior.pitch_deg, roll_deg=prior.roll_deg, accuracy_m=prior_accuracy_m)
        if refine is not None:
            cfg = cfg.with_(refine=bool(refine))
        plan = stage_plan.make_plan(prior, self.prior_pose(prior), cfg, search_region)
        if np.asarray(labels).ndim == 2 and np.asarray(labels).dtype == np.uint8:
            stage_search.check_query_image(labels, k)
        labels, caster, panoramas, resolution = self._resolve_classes(np.asarray(labels), cfg,
                                                                      getattr(query, "producible_classes", None),
                                                                      getattr(query, "class_set", None))
        q, kw = stage_search.working_query(caster, labels, k, cfg.working_width_px)
        density = prior_density(plan.prior_pose, prior.accuracy_m, prior.yaw_accuracy_deg, has_compass=prior.yaw_deg is not None,
                                floor=cfg.prior_floor)
        res = self._run(q, kw, plan, cfg, density, progress, caster, panoramas)
        report = SearchReport(plan.region.to_json(), levels=_level_stats(res.search), grid=_grid(res))
        lik_best = res.search.best_pose if cfg.pick == "posterior" else None
        sm = None if res.uncertainty is None else float(res.uncertainty.second_mode_share)
        why = (stage_plan.escalation_reason(res.grid_pose or res.pose, res.status, res.reason, plan, lik_best, second_mode_share=sm)
               if plan.escalate else "")
        bigger = stage_plan.escalated_plan(plan, cfg) if why else None
        if bigger is not None:
            try:
                res2 = self._run(q, kw, bigger, cfg, density, progress, caster, panoramas)
            except LocalizeError:
                res2 = None
            key = "log_posterior" if cfg.pick == "posterior" else "likelihood"
            taken = res2 is not None and res2.scores[key] > res.scores[key]
            report.escalations.append({"reason": why, "radius_m": bigger.region.radius_m,
                                       "yaw_range_deg": bigger.region.yaw_range_deg, "compared_by": key,
                                       "likelihood_before": res.scores["likelihood"],
                                       "likelihood_after": None if res2 is None else res2.scores["likelihood"],
                                       "log_posterior_before": res.scores["log_posterior"],
                                       "log_posterior_after": None if res2 is None else res2.scores["log_posterior"],
                                       "taken": bool(taken)})
            if taken:
                res, plan = res2, bigger
                report.region = bigger.region.to_json()
                report.levels = _level_stats(res.search)
                report.grid = _grid(res)
        res.search_report = report
        if resolution is not None:
            res.classes_used = list(resolution.classes_used)
            res.warnings = list(resolution.warnings)
        w = self._height_warning(plan, prior, cfg)
        if w:
            res.warnings.append(w)
        self._trust_checks(res, plan, cfg, query)
        res.class_set = self.scene.class_set.name
        res.preset = cfg.name if cfg.region == "auto" else str(plan.preset.name)
        res.region_radius_m = float(plan.region.radius_m)
        if cfg.depth:
            res.depth_m = self.depth_at(res.pose, k)
        res.timing_s["total_s"] = time.perf_counter() - t0
        return res

    def _trust_checks(self, res: LocalizationResult, plan: stage_plan.Plan, cfg: Config, query) -> None:
        """What the match cannot see: a prior or answer far from every building is ``failed``
        (nothing to match); a camera that was guessed (no camera given, no EXIF) is at best
        ``low_confidence``."""
        from .db.coverage import far_from_buildings_reason

        for what, pose in (("the prior", plan.prior_pose), ("the answer", res.pose)):
            why = far_from_buildings_reason(self.scene, pose.position_m[:2], what, cfg.max_building_distance_m)
            if why:
                res.status, res.reason = "failed", why
                if res.uncertainty is not None:
                    res.uncertainty.status, res.uncertainty.reason = res.status, res.reason
                return
        if getattr(query, "camera_guessed", False):
            res.warnings.append("camera guessed: no camera given and no EXIF; the paper's 120° phone camera was assumed "
                                "(give --camera)")
            if res.status == "ok":
                res.status, res.reason = "low_confidence", "camera guessed (give --camera or a photo with EXIF)"
                if res.uncertainty is not None:
                    res.uncertainty.status, res.uncertainty.reason = res.status, res.reason

    def _height_warning(self, plan: stage_plan.Plan, prior: Prior, cfg: Config) -> str | None:
        """The prior's altitude against the ground + camera height below it (None when they agree
        within the stated vertical accuracy + 1 m, or nothing can be compared)."""
        if not prior.has_height or prior.altitude_accuracy_m is None:
            return None
        from .search.candidates import ground_height_m, height_warning

        oz = float(self.scene.origin_m[2])  # the message names model heights
        g = ground_height_m(self.caster, plan.prior_pose.position_m)
        return height_warning(float(plan.prior_pose.position_m[2]) + oz, None if g is None else g + oz,
                              float(cfg.camera_height_m), prior.altitude_accuracy_m)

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

    def _run(self, q: np.ndarray, k: Intrinsics, plan: stage_plan.Plan, cfg: Config, density, progress,
             caster: RayCaster, panoramas) -> LocalizationResult:
        """One search of a plan: candidates, search, refine and pick, judge.  Where the region is
        a canyon (:func:`~semvps.pipeline.plan.canyon_plan`) it is searched on both grids, the
        configuration's and the canyon's, and the basins of both compete: the fine grid finds the
        needle-sharp peaks between close walls, but its cascade, spread over 16x the nodes, can
        lose a basin the 1 m cascade keeps."""
        from .search.panoramas import RenderedPanoramas

        t0 = time.perf_counter()
        db = self.db if panoramas is not None else None
        rendered = RenderedPanoramas(caster)  # one cache for both grids: the canyon grid holds the 1 m grid's nodes
        cands, coverage = stage_plan.plan_candidates_with_coverage(caster, db, plan)
        canyon = stage_plan.canyon_plan(caster, plan, cands, cfg)
        first = {"total": 0}  # the 1 m search's steps, that the canyon search's progress counts after
        st = self._search(q, k, plan, cands, coverage, cfg, density, _counting(progress, first), caster, panoramas,
                          rendered, time.perf_counter() - t0)
        others: tuple = ()
        if canyon is not None:  # between close walls: the finer grid too (nodes off the DB's lattice are rendered)
            t1 = time.perf_counter()
            fine, fine_cov = stage_plan.plan_candidates_with_coverage(caster, db, canyon)
            st_fine = self._search(q, k, canyon, fine, fine_cov, cfg, density, _after(progress, first), caster,
                                   panoramas, rendered, time.perf_counter() - t1)
            st_fine.timing_s["coarse_search_s"] = float(st.timing_s.get("search_wall_s", 0.0) + st.candidates_s)
            st, others, plan, coverage = st_fine, (st,), canyon, fine_cov
        beta = float(cfg.pick_temperature)
        chosen = stage_refine.refine_and_pick(caster, st, rule=cfg.pick, n_basins=cfg.basins, density=density, beta=beta,
                                              refine=cfg.refine, bf_threshold_px=cfg.bf_threshold_px,
                                              also=others if cfg.pick == "posterior" else ())
        res = stage_judge.judge(caster, st, chosen, density, temperature=cfg.temperature or DEFAULT_TEMPERATURE,
                                ok_max_accuracy_m=cfg.ok_max_accuracy_m, ok_max_yaw_accuracy_deg=cfg.ok_max_yaw_accuracy_deg,
                                geo=self.geo, preset_name=str(plan.preset.name), scorer=cfg.scorer, others=others,
                                local_accuracy=cfg.local_accuracy, bf_threshold_px=cfg.bf_threshold_px,
                                region_prior_mass=stage_plan.region_prior_mass(plan, density, cfg.ok_max_accuracy_m,
                                                                               cfg.ok_max_yaw_accuracy_deg))
        res.db_coverage = coverage
        res.grid_reason = plan.grid_reason
        return res

    def _search(self, q: np.ndarray, k: Intrinsics, plan: stage_plan.Plan, cands, coverage, cfg: Config, density,
                progress, caster: RayCaster, panoramas, rendered, t_cand: float) -> stage_search.SearchStage:
        """The cascade over a plan's candidates: DB panoramas (``panoramas``), ``rendered`` (a
        :class:`~semvps.search.panoramas.RenderedPanoramas`) for the nodes the DB lacks or
        without a DB."""
        if panoramas is None:
            panoramas = rendered
        elif coverage is not None and coverage["rendered_positions"]:  # the region reaches beyond the DB's area
            from .db.coverage import DBOrRenderedPanoramas

            panoramas = DBOrRenderedPanoramas(self.db, rendered, stored=panoramas)
        preset = plan.preset
        schedule = cfg.schedule
        if schedule is None and cfg.scorer == "fast":
            from .search.fast import schedule_for_region

            schedule = schedule_for_region(preset.radius_m, preset.spacing_m, preset.yaw_range_deg, preset.yaw_step_deg)
        rank_prior = None
        if cfg.pick == "posterior":
            rank_prior = (density.log_position(cands.positions_m), density.log_yaw(cands.rotations()[:, 0]),
                          float(cfg.pick_temperature))
        return stage_search.run_search(
            caster, q, k, cands, scorer=cfg.scorer, method=cfg.method,
            params=cfg.params or params_for_class_set(self.scene.class_set), panoramas=panoramas,
            bf_threshold_px=cfg.bf_threshold_px, pano_res_deg=cfg.pano_res_deg, top_k=cfg.top_k, schedule=schedule,
            backend=cfg.backend, progress=progress, rank_prior=rank_prior, candidates_s=t_cand)
