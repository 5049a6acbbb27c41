"""The coarse-to-fine cascade's configuration (:class:`Level`, :class:`FastSchedule`) and its result.

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..exact import SearchResult


@dataclass(frozen=True)
class Level:
    """One fast level of the coarse-to-fine cascade.

    The first level scores a sub-grid: every ``position_stride``-th grid position (plus any
    position that sub-grid leaves uncovered).  Every level scores the grid's yaws every
    ``yaw_step_deg`` (0: every grid yaw, counted from the middle one) and pitch/roll every
    ``tilt_step_deg`` (0: all).  A later level takes the ``keep``
    best (position, yaw) hypotheses of the level before it — after greedy non-maximum
    suppression within ``nms_radius_steps`` grid steps and ``nms_yaw_deg`` when
    ``nms_radius_steps >= 0`` — and scores every grid position within ``radius_steps``
    (Chebyshev) of each and every grid yaw within ``yaw_halfwidth_deg`` of its yaw, at the
    pitch/roll values selected by ``tilt_step_deg``.  ``bf=False`` skips the boundary maps
    and ranks by the Dice and Jaccard terms of eq. 20 only.
    """

    res_deg: float
    bf: bool = True
    position_stride: int = 1
    yaw_step_deg: float = 0.0
    tilt_step_deg: float = 0.0
    keep: int = 0
    nms_radius_steps: int = -1
    nms_yaw_deg: float = 0.0
    radius_steps: int = 0
    yaw_halfwidth_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (self.res_deg > 0 and 180.0 / self.res_deg >= 2):
            raise ValueError(f"Level.res_deg must be in (0, 90], got {self.res_deg}")
        if int(self.position_stride) < 1:
            raise ValueError(f"Level.position_stride must be >= 1, got {self.position_stride}")
        for k in ("yaw_step_deg", "tilt_step_deg", "keep", "radius_steps", "yaw_halfwidth_deg", "nms_yaw_deg"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"Level.{k} must be >= 0, got {getattr(self, k)}")


@dataclass(frozen=True)
class FastSchedule:
    """The coarse-to-fine cascade (paper §5.2): ``levels[0]`` scores a sub-grid, each later
    level the neighbourhoods of the previous level's best; ``single_res_deg`` is the one
    level used when ``fast_search(coarse_to_fine=False)`` scores every candidate.

    Default, chosen by measurement on the synthetic cities (bench/fast_equivalence.py and
    the module docs): 4° cells over every 2nd position and every 4° of yaw (central
    pitch/roll); its best 32 (position, yaw) hypotheses, suppressing neighbours within one
    grid step and 4°, expanded to their 3x3 grid neighbourhoods at 2° for the yaws within
    ±4° every 2° (pitch/roll every 2°); the best 48 candidates of that re-scored at 1° for
    every yaw within ±2° and every pitch/roll; then ``top_k`` exactly.
    """

    levels: tuple[Level, ...] = (
        Level(4.0, position_stride=2, yaw_step_deg=4.0, tilt_step_deg=4.0),
        Level(2.0, keep=32, nms_radius_steps=1, nms_yaw_deg=4.0, radius_steps=1, yaw_halfwidth_deg=4.0, yaw_step_deg=2.0,
              tilt_step_deg=2.0),
        Level(1.0, keep=48, yaw_halfwidth_deg=2.0),
    )
    single_res_deg: float = 2.0

    def __post_init__(self) -> None:
        if not self.levels:
            raise ValueError("FastSchedule needs at least one level")
        if not all(isinstance(lv, Level) for lv in self.levels):
            raise ValueError("FastSchedule.levels must be Level instances")
        if any(lv.keep < 1 for lv in self.levels[1:]):
            raise ValueError("every FastSchedule level after the first needs keep >= 1")
        if not (self.single_res_deg > 0 and 180.0 / self.single_res_deg >= 2):
            raise ValueError(f"FastSchedule.single_res_deg must be in (0, 90], got {self.single_res_deg}")


DEFAULT_SCHEDULE = FastSchedule()


@dataclass
class FastSearchResult(SearchResult):
    """:class:`SearchResult` plus where each value came from and per-level statistics.

    ``stage`` (P, NR) int8: 3 exact (re-ranked), 2 a later fast level, 1 the first fast
    level, 0 copied from the nearest first-level position/rotation (never scored itself).
    ``stats``: counts per level (jobs, cells, candidates scored, hypotheses), the re-ranked
    candidate ids (``position * NR + rotation``) and, per level, the ids and fast
    likelihoods it produced (``level_values``, for recall diagnostics).
    """

    stage: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


def schedule_for_region(radius_m: float, spacing_m: float, yaw_range_deg: float, yaw_step_deg: float) -> FastSchedule:
    """The cascade for a search region (``Config.schedule=None`` uses this).

    Today: the default cascade for every region (to be tuned for large discs and the full
    circle of yaw: coarser position grids at the coarse levels)."""
    return DEFAULT_SCHEDULE
