"""Fast matching: all yaws of a position at once in panorama space, coarse-to-fine, exact re-ranking.

The exhaustive search (:func:`semvps.search.exact.exact_search`) cuts a perspective image
out of each position's panorama for every rotation and scores it with eq. 9-18.  This
module returns the same answer much faster, in three stages:

1. **Panorama-space scorer** (one "level" = one panorama resolution).  With pitch and roll
   fixed, a yaw change is a column shift of the panorama.  The query is *binned* once per
   (pitch, roll) into panorama cells: each query pixel's ray (the same ray the exact
   scorer's gnomonic lookup table uses) lands in one cell, which gives per-class pixel
   counts ``Q_c`` and the footprint ``W`` (non-void pixels per cell).  For a candidate
   panorama with one-hot maps ``P_c``, the terms of eq. 9-14 at a yaw shift ``s`` are sums
   over rows of circular correlations along azimuth::

       |A_c ∩ B_c|(s) = Σ Q_c[r, j] P_c[r, j + s]      |B_c|(s) = Σ W[r, j] P_c[r, j + s]

   (``|A_c|`` and ``N_total`` are the query's own counts; where a panorama has void cells,
   they become correlations with its validity map too).  Because the candidate image of
   the exact scorer *is* ``pano[row(p), col(p) + s]``, Dice and Jaccard computed this way
   at the exact scorer's panorama resolution are the exact eq. 9-14 values (tested); at a
   coarser level they are the scores of the query against that coarser panorama.

   Boundary F1 (eq. 15-18) is approximated.  Counts per class ``k``:

   * ``bq_k`` (query boundary pixels): exact, from the query image (4-neighbour class
     change, void excluded), as the exact scorer counts it.
   * recall numerator ``mq_k(s) = Σ Bq_k ⋆ D(Pb_k)``: the query's boundary pixels binned
     into cells (exact positions), against the candidate panorama's boundary ``Pb_k``
     (4-neighbour class change *in panorama cells*, void excluded, wrapping in azimuth)
     dilated by a digital disk whose radius is the pixel threshold converted to panorama
     cells near the image centre (``t_px / f_px`` radians).  Approximation: the candidate's
     boundary and the distances are measured in panorama cells, not image pixels; away
     from the image centre a pixel subtends a smaller angle (``cos²`` of the off-axis
     angle), so there the tolerance is effectively larger than the exact one, and at
     elevations away from the horizon the equirectangular cells are narrower in azimuth.
   * ``bc_k(s) = Σ λ ⋆ Pb_k`` and precision numerator ``mc_k(s) = Σ λ·D_q,k ⋆ Pb_k``: the
     candidate's boundary cells inside the query's (non-void) footprint, each weighted by
     ``λ`` = image pixels per panorama cell along a line (``sqrt`` of the pinhole's pixel
     density ``fx·fy / cos³θ`` times the cell's solid angle), so that a boundary of a given
     angular length counts about as many cells as it has boundary pixels in the image.
     ``D_q,k`` is exact: the query's own "within the threshold of its class-k boundary"
     map, computed in image pixels and looked up (backward warp) at each cell centre.
     Approximation: the candidate boundary's length in the image is estimated from its
     length in the panorama with an isotropic scale (the pinhole and the equirectangular
     grid are both anisotropic off-centre).
   * Candidate void: where a panorama is void the exact scorer also restricts the *query*
     boundary to the common valid domain; here ``bq_k`` and the boundary maps ignore that.

   Every term is linear in the candidate maps, so a level evaluates, for a batch of
   positions and a window of column shifts, ``(jobs × rows·cols) @ (rows·cols ×
   maps·shifts)`` matrix products per class against Toeplitz stacks of the query maps
   (built once per query and level): all shifts at once, batched over positions, the query
   side precomputed.  An FFT along azimuth was not used: at the measured pocketfft
   throughput here (1-2 M rows of 96-192 samples per second on 2 cores) the candidate
   side's transforms (per position, class, map and row; they are not shared) alone would
   take longer than the whole matrix-product path for ±30° windows.

   Yaws are arbitrary: each yaw offset from the reference yaw (the middle of the grid) is
   ``n`` whole columns plus a phase ``φ`` in ``[0, cell)``; the query is binned once per
   phase at the reference yaw ``+ φ``, so every yaw is an integer shift of one binning
   (no interpolation).  Each (pitch, roll) pair is its own binning.

2. **Coarse-to-fine** (paper §5.2), :class:`FastSchedule` / :class:`Level`: a cascade of
   levels.  By default: 4° cells over every 2nd grid position (plus positions that sub-grid
   leaves uncovered) and every 4° of yaw; its best 32 (position, yaw) hypotheses (after
   non-maximum suppression within one grid step and 4°) expanded to their 3x3 grid
   neighbourhoods at 2° (yaws within ±4°, every 2°); the best 48 candidates of that
   re-scored at 1° (every yaw within ±2°); the best ``top_k`` = 16 re-scored exactly (the
   reference's rank at the 1° level was at most 6 in all 66 measured queries).  Each level ranks by eq. 20 on its
   approximate scores; the coarse levels keep BF because on the paper's 40 m space Dice and
   Jaccard alone rank distant look-alike places (repetitive alleys) too high.  Measured
   (bench/fast_equivalence.py): on 54 queries of a small space with the exhaustive exact
   search as reference, the exhaustive argmax was re-ranked, and returned, every time; on
   12 paper-imu queries (up to 4770 positions) against a proxy reference, 11 of 12 (the
   miss: an ambiguous query, best exact likelihood 0.23, the fast pick 0.21).  A peak
   narrower than the coarse grid (one position whose neighbours one step away all score
   far lower) can be missed: the price of not scoring every position.

   Larger regions (:func:`schedule_for_region`, what the engine's ``auto`` region uses):
   the default cascade up to the paper's space (40 m at 1 m, ±30°); beyond it the first
   level keeps 4° cells and 4° yaws — every column shift of a panorama, the whole circle
   in one pass when compass-free, in blocks of shifts about as wide as the query's
   footprint (a Toeplitz stack for S shifts has footprint + S - 1 columns per shift) — on
   a sub-grid whose stride grows with the disc (<= 3000 nodes: 4 at 100 m, 5 at 150 m);
   an intermediate 4° level on half-stride lattices around its best 96-128 hypotheses,
   the default's 2° level over 5x5 neighbourhoods and its 1° level; then, after the
   exact re-ranking, an exact hill climb on the grid from the 4 best re-ranked positions
   (:attr:`FastSchedule.polish_radius_steps`).  Measured on 100 m compass-free queries
   (bench/search.py): the coarse levels bring the truth's neighbourhood through, but the
   1° level's optimum can sit a step or two from the exact one (foliage, whose trees the
   model lacks); the hill climb recovers it.  9° or 6° first-level cells were cheaper but
   ranked the truth's neighbourhood far lower (foliage: beyond the 400th hypothesis for 9°
   where 4° had it within the first 30).

3. **Exact re-ranking**: the ``top_k`` best candidates of the last fast level are scored by
   :class:`semvps.metrics.QueryScorer` on perspective images gathered from the panoramas
   at ``pano_res_deg`` with the gnomonic lookup, exactly as ``exact_search`` does (the
   lookup for a grid yaw is the reference lookup shifted by whole columns: the same indices
   as :func:`semvps.projection.perspective_lut` up to floating-point ties at cell
   borders, tested).  The result is the exact scorer's argmax among them.

The returned :class:`FastSearchResult` is a :class:`~semvps.search.exact.SearchResult`:
``scores``/``likelihood`` cover every candidate so heatmaps work (``scores``, three times
the likelihood's size, is built on first use).  They hold the exact
values where re-ranked (``stage`` 3), else the finest fast level's approximation that scored
the candidate (2: a later level, 1: the first level), else the first level's value at the
nearest first-level position, yaw and pitch/roll (0: never scored itself).  Levels scored
without BF (``Level(bf=False)``) leave BF as NaN and store the Dice x Jaccard likelihood.
The best pose is the exact argmax among the re-ranked candidates, *not* the argmax of the
arrays (approximations may exceed it).

Threads: the numpy backend scores batches of positions in ``n_threads`` threads and keeps
the BLAS at one thread meanwhile (:func:`semvps.search.backends.limit_blas_threads`).
"""

from __future__ import annotations

from .cascade import fast_search, scan_yaws
from .query_prep import MAX_CLASSES, shifted_flat_index  # noqa: F401  (MAX_CLASSES: not in __all__)
from .schedule import DEFAULT_SCHEDULE, FastSchedule, FastSearchResult, Level, schedule_for_region

# internals that tests/test_fast_search.py and bench/fast_equivalence.py reach through this package
from ..backends import get_backend  # noqa: F401
from .query_prep import _PreparedQuery  # noqa: F401
from .selection import _coarse_positions, _covering_columns, _merge_windows, _nms  # noqa: F401
from .stages import _exact_rerank, _Search  # noqa: F401

__all__ = [
    "Level",
    "FastSchedule",
    "DEFAULT_SCHEDULE",
    "schedule_for_region",
    "FastSearchResult",
    "fast_search",
    "scan_yaws",
    "shifted_flat_index",
]
