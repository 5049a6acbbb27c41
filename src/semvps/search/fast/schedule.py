"""The coarse-to-fine cascade's configuration (:class:`Level`, :class:`FastSchedule`) and its result.

See :mod:`semvps.search.fast` for the method.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..exact import SearchResult


@dataclass(frozen=True)
class Level:
    """One fast level of the coarse-to-fine cascade.

    The first level scores a sub-grid: every ``position_stride``-th grid position (plus any
    position that sub-grid leaves without such a node within ``position_stride - 1`` steps,
    e.g. at the disc's rim or beside buildings).  Every level scores the grid's yaws every
    ``yaw_step_deg`` (0: every grid yaw, counted from the middle one) and pitch/roll every
    ``tilt_step_deg`` (0: all).  A later level takes the ``keep``
    best (position, yaw) hypotheses of the level before it — after greedy non-maximum
    suppression within ``nms_radius_steps`` grid steps and ``nms_yaw_deg`` when
    ``nms_radius_steps >= 0`` — and scores the grid positions within ``radius_steps``
    (Chebyshev) of each whose offsets from it are multiples of ``position_stride`` (1: all
    of them; 2 with ``radius_steps=2``: the 3x3 lattice two steps apart), and every grid yaw
    within ``yaw_halfwidth_deg`` of its yaw (across ±180°), at the pitch/roll values
    selected by ``tilt_step_deg``.  ``bf=False`` skips the boundary maps and ranks by the
    Dice and Jaccard terms of eq. 20 only.  ``modes`` > 0: besides those ``keep``, the best
    hypothesis of each of up to ``modes`` distinct modes (non-maximum suppression within
    ``modes_radius_steps`` and ``modes_yaw_deg``): on a fine grid the ``keep`` best can all
    lie in one or two modes.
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
    modes: int = 0
    modes_radius_steps: int = 0
    modes_yaw_deg: float = 4.0

    def __post_init__(self) -> None:
        if not (self.res_deg > 0 and 180.0 / self.res_deg >= 2):
            raise ValueError(f"Level.res_deg must be in (0, 90], got {self.res_deg}")
        if int(self.position_stride) < 1:
            raise ValueError(f"Level.position_stride must be >= 1, got {self.position_stride}")
        for k in ("yaw_step_deg", "tilt_step_deg", "keep", "radius_steps", "yaw_halfwidth_deg", "nms_yaw_deg", "modes",
                  "modes_radius_steps", "modes_yaw_deg"):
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
    #: exact hill climb on the grid after the re-ranking (0: off): from each of the
    #: ``polish_starts`` best exactly scored candidates (at distinct positions), score exactly
    #: every candidate within ``polish_radius_steps`` grid steps and ``polish_yaw_halfwidth_deg``
    #: of it (same pitch/roll), move to the best, repeat up to ``polish_rounds`` times; the
    #: answer is then a local maximum of the exact likelihood on the grid
    polish_radius_steps: int = 0
    polish_yaw_halfwidth_deg: float = 0.0
    polish_rounds: int = 4
    polish_starts: int = 1
    #: besides the ``top_k`` best of the last fast level, re-rank exactly the best candidate of
    #: each of up to ``rerank_modes`` distinct modes of it (within ``rerank_modes_radius_steps``
    #: grid steps and 4° of yaw): the basins the refinement stage starts from are exact values
    rerank_modes: int = 0
    rerank_modes_radius_steps: int = 0

    def __post_init__(self) -> None:
        for k in ("polish_radius_steps", "polish_yaw_halfwidth_deg", "polish_rounds", "polish_starts", "rerank_modes",
                  "rerank_modes_radius_steps"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"FastSchedule.{k} must be >= 0, got {getattr(self, k)}")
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
    ``stats``: ``levels``, one dict per fast level (``positions``, ``jobs``,
    ``candidates_scored``, cells, hypotheses, ...), ``exact`` (candidates re-scored exactly,
    = ``reranked``; ``polished`` of them by the exact hill climb), the re-scored candidate
    ids (``position * NR + rotation``) and, per level, the ids and fast likelihoods it
    produced (``level_values``, for recall diagnostics).

    ``scores`` (P, NR, 3 float64: three times the likelihood's size, 180 MB for a 100 m
    compass-free region) is built on first use by ``scores_builder``; ``best_scores`` does
    not need it.
    """

    stage: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    scores_builder: Callable[[], np.ndarray] | None = field(default=None, repr=False, compare=False)
    best_exact_scores: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property  # type: ignore[override]  (a field of SearchResult; the dataclass __init__ sets it through this)
    def scores(self) -> np.ndarray:
        if self.__dict__.get("_scores") is None and self.__dict__.get("scores_builder") is not None:
            self._scores = self.scores_builder()
            self.scores_builder = None
        return self.__dict__.get("_scores")

    @scores.setter
    def scores(self, value) -> None:
        self._scores = value

    @property
    def best_scores(self) -> np.ndarray:
        if self.__dict__.get("_scores") is None and self.best_exact_scores is not None:
            return self.best_exact_scores
        return self.scores[self.best_position_index, self.best_rotation_index]


#: Grid nodes the first level of :func:`schedule_for_region` may score (its position stride
#: grows with the disc so that the sub-grid stays below this; free positions are fewer).
FIRST_LEVEL_NODES = 3000
#: Distinct modes carried to the 1° level on a grid finer than 1 m (half of them re-ranked exactly).
FINE_GRID_MODES = 16
#: The region the default cascade was tuned on (paper-imu: 40 m at 1 m, ±30°).
_PAPER_YAW_RANGE_DEG = 30.0
_PAPER_NODES = math.pi * 40.0**2


def schedule_for_region(radius_m: float, spacing_m: float, yaw_range_deg: float, yaw_step_deg: float) -> FastSchedule:
    """The cascade for a search region (``Config.schedule=None`` uses this).

    ``radius_m``: the disc, ``spacing_m`` its grid, ``yaw_range_deg`` the yaw half-width
    (180: compass-free), ``yaw_step_deg`` the yaw grid.

    * Regions up to the paper's (a disc of at most 1.1 x its grid nodes, ~42 m at 1 m, and
      yaw within ±30°): :data:`DEFAULT_SCHEDULE`, unchanged.
    * Larger discs or wider yaw ranges: the first level keeps the default's 4° cells and
      scores every 4° of yaw, i.e. every column shift of a position's panorama (the whole
      circle in one pass of the panorama-space scorer when compass-free), on a sub-grid of
      stride ``k`` = the smallest (>= 2) that leaves at most ``FIRST_LEVEL_NODES`` nodes
      (100 m at 1 m: k = 4, 150 m: k = 5).  Its best ``keep`` (position, yaw) hypotheses
      (44 x first-level candidates / paper-imu's, in [32, 512]: 384 for 100 m compass-free,
      512 for 150 m; suppressing neighbours within k steps and 4°) go to an intermediate 4°
      level on a lattice of stride ``k // 2`` around each (wide enough to reach every node
      the sub-grid skipped) for the yaws within ±4° (every 4°); its best 96 to the
      default's 2° level over their 5x5 neighbourhoods (k <= 2: no intermediate level, the
      2° level takes ``keep`` over 3x3); then the default's 1° level and an exact hill climb
      on the grid from the 4 best re-ranked positions (:attr:`FastSchedule.polish_radius_steps`).
      With compass-free alleys the 4° levels rank the truth's neighbourhood 100th-450th
      (look-alike alleys, the view reversed): hence the wide ``keep``.

    Every level asks for 4°, 2° or 1° panoramas: the levels a PanoramaDB stores by default.
    Chosen by measurement (bench/search.py; module docs of :mod:`semvps.search.fast`).
    """
    for name, v in (("radius_m", radius_m), ("spacing_m", spacing_m), ("yaw_step_deg", yaw_step_deg)):
        if not (isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v) and v > 0):
            raise ValueError(f"schedule_for_region: {name} must be a finite number > 0, got {v!r}")
    if not (isinstance(yaw_range_deg, (int, float, np.integer, np.floating)) and math.isfinite(yaw_range_deg) and yaw_range_deg >= 0):
        raise ValueError(f"schedule_for_region: yaw_range_deg must be a finite number >= 0, got {yaw_range_deg!r}")
    nodes = math.pi * (float(radius_m) / float(spacing_m)) ** 2
    k = max(2, math.ceil(math.sqrt(nodes / FIRST_LEVEL_NODES) - 1e-9))
    yaw_range = min(180.0, float(yaw_range_deg))
    if nodes <= 1.1 * _PAPER_NODES and yaw_range <= _PAPER_YAW_RANGE_DEG + 1e-9:
        return DEFAULT_SCHEDULE
    c0 = 4.0  # the first level's cell = its yaw step: one column per yaw, a single binning
    shifts = min(360.0, 2.0 * yaw_range + c0) / c0
    paper = (_PAPER_NODES / 4.0) * (2.0 * _PAPER_YAW_RANGE_DEG / c0 + 1.0)  # paper-imu's first-level candidates
    # the hypotheses kept grow with the first level's candidates (~0.2 % of them, as the
    # default's 32 of paper-imu's ~20 000 would be with a third more: 384 for 100 m compass-free)
    keep0 = int(min(512, max(32, round(44.0 * (nodes / k**2) * shifts / paper / 16.0) * 16)))
    levels = [Level(c0, position_stride=k, yaw_step_deg=c0, tilt_step_deg=4.0)]
    stride, keep = k, keep0
    while stride > 2:  # intermediate 4° levels on lattices of half the stride, reaching every skipped node
        s1 = stride // 2
        levels.append(Level(c0, keep=keep, nms_radius_steps=stride, nms_yaw_deg=c0, position_stride=s1,
                            radius_steps=s1 * math.ceil((stride // 2) / s1), yaw_halfwidth_deg=c0, yaw_step_deg=c0,
                            tilt_step_deg=4.0))
        stride, keep = s1, 96
    # the default's 2° level; after an intermediate level over 5x5 neighbourhoods (its lattice's
    # gaps plus a step for the 4° -> 2° drift of the best position)
    levels.append(Level(2.0, keep=keep, nms_radius_steps=1, nms_yaw_deg=4.0, radius_steps=1 if k <= 2 else 2,
                        yaw_halfwidth_deg=4.0, yaw_step_deg=2.0, tilt_step_deg=2.0))
    # on a grid finer than 1 m (the canyon grid, 0.25 m) the 48 best of the 2° level cover one or
    # two modes of ~1 m: the best of each of 16 modes 1 m apart go on to the 1° level too, and the
    # best of 8 of its modes to the exact re-ranking (alley, seed 0, #16: the truth's mode ranked
    # 77th at 2°, exact 0.53 at its node against a look-alike's 0.72, and never reached the basins)
    fine = float(spacing_m) < 1.0 - 1e-9
    m_steps = max(1, math.ceil(1.0 / float(spacing_m) - 1e-9)) if fine else 0
    levels.append(Level(1.0, keep=48, yaw_halfwidth_deg=2.0, modes=FINE_GRID_MODES if fine else 0, modes_radius_steps=m_steps))
    # the exact hill climb from the 4 best re-ranked positions: on 100 m compass-free queries
    # the coarse levels reach the truth's neighbourhood but the 1° level's optimum can sit a
    # step or two from the exact one (foliage: trees the model lacks)
    return FastSchedule(levels=tuple(levels), polish_radius_steps=1, polish_yaw_halfwidth_deg=2.0, polish_starts=4,
                        rerank_modes=FINE_GRID_MODES // 2 if fine else 0, rerank_modes_radius_steps=m_steps)
