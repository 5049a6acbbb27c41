"""What one localization returns (:class:`LocalizationResult`), its input errors and error
measures.  The online stage itself is :meth:`semvps.api.Localizer.localize`, whose stages are
the modules of :mod:`semvps.pipeline` (plan, search, refine, judge)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .camera import Intrinsics
from .citymodel.scene import Scene
from .frames import Pose, wrap_deg
from .search.exact import SearchResult
from .uncertainty import Uncertainty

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
    pick: str = "likelihood"  # how the answer was picked: "posterior" or "likelihood" (Config.pick)
    basins: list[dict] = field(default_factory=list)  # the refined modes the pick chose from
    db_coverage: dict | None = None  # with a DB: its positions and the rendered ones outside its area
    grid_reason: str = ""  # why the grid searched is finer than the configuration's ('' when it is not)

    @property
    def candidates_scored(self) -> int:
        """The (position, rotation) candidates actually scored: each fast level's, plus the exact
        re-ranking (``candidates_evaluated`` is the grid's size; an exact search scores all)."""
        st = getattr(self.search, "stats", None) or {}
        levels = [lv for lv in st.get("levels", []) or [] if isinstance(lv, dict)]
        if not levels:
            return int(self.candidates_evaluated)
        return int(sum(int(lv.get("candidates_scored", 0)) for lv in levels) + int(st.get("exact", 0) or 0))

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
            "candidates_scored": self.candidates_scored,
            "positions_evaluated": int(len(self.search.candidates.positions_m)),
            "preset": self.preset,
            "scorer": self.scorer,
            "refined": self.grid_pose is not None and self.grid_pose != self.pose,
            "working_size_px": list(self.working_size_px),
            "search": self.search_report.to_json() | ({"db_coverage": self.db_coverage} if self.db_coverage else {})
            if self.search_report is not None else None,
            "class_set": self.class_set,
            "classes_used": self.classes_used,
            "warnings": list(self.warnings),
            "method": self.method,
            "pick": self.pick,
            "basins": list(self.basins),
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


def horizontal_error_m(a: Pose, b: Pose) -> float:
    return math.hypot(a.position_m[0] - b.position_m[0], a.position_m[1] - b.position_m[1])


def yaw_error_deg(a: Pose, b: Pose) -> float:
    return abs(float(wrap_deg(a.yaw_deg - b.yaw_deg)))
