"""The exact (reference) search: every candidate rendered and scored by eq. 9-18.

Two ways to make a candidate image, both exact in the paper's sense:
* ``render="panorama"`` (the paper's path, §3.3-3.4): one label panorama per position,
  each rotation's perspective image gathered from it with the gnomonic lookup table
  (cached per rotation, since it does not depend on the position);
* ``render="direct"``: each candidate ray-cast straight from the scene.

This scorer is the reference every faster matcher is measured against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..camera import Intrinsics
from ..frames import Pose, world_from_camera_rotation
from ..likelihood import PAPER_TABLE_I, LikelihoodParams, likelihood
from ..metrics import QueryScorer
from ..projection import perspective_lut
from ..render import RayCaster
from .candidates import CandidateSet
from .panoramas import PanoramaProvider, RenderedPanoramas

Progress = Callable[[int, int], None]

#: Rotations gathered and scored together (bounds memory at paper-full's ~3000 rotations).
_BATCH = 64


@dataclass
class SearchResult:
    candidates: CandidateSet
    scores: np.ndarray  # (P, NR, 3) [dice, jaccard, bf]
    likelihood: np.ndarray  # (P, NR)
    best_position_index: int
    best_rotation_index: int
    timing_s: dict[str, float] = field(default_factory=dict)

    @property
    def best_pose(self) -> Pose:
        return self.candidates.pose(self.best_position_index, self.best_rotation_index)

    @property
    def best_scores(self) -> np.ndarray:
        return self.scores[self.best_position_index, self.best_rotation_index]

    @property
    def best_likelihood(self) -> float:
        return float(self.likelihood[self.best_position_index, self.best_rotation_index])

    def position_likelihood(self) -> np.ndarray:
        """(P,) best likelihood over rotations at each position (the Table V heatmap)."""
        return self.likelihood.max(axis=1)


def pano_shape(pano_res_deg: float) -> tuple[int, int]:
    if not pano_res_deg > 0:
        raise ValueError(f"pano_res_deg must be > 0, got {pano_res_deg}")
    h = int(round(180.0 / pano_res_deg))
    return h, 2 * h


def _flat_lut(intrinsics: Intrinsics, rot: np.ndarray, pano_h: int, pano_w: int) -> np.ndarray:
    return perspective_lut(intrinsics, world_from_camera_rotation(*rot), pano_h, pano_w).flat_index.ravel()


def exact_search(
    caster: RayCaster,
    query: np.ndarray,
    intrinsics: Intrinsics,
    candidates: CandidateSet,
    *,
    n_classes: int,
    bf_threshold_px: float | None = None,
    params: LikelihoodParams = PAPER_TABLE_I,
    render: str = "panorama",
    pano_res_deg: float = 0.25,
    lut_cache_limit: int = 512,
    progress: Progress | None = None,
    panoramas: PanoramaProvider | None = None,
) -> SearchResult:
    """Score every candidate pose against the query label image; argmax of eq. 20 (eq. 21).

    ``panoramas`` (render="panorama" only) supplies the stored panoramas (a PanoramaDB);
    by default they are ray-cast from ``caster``'s scene.
    """
    if query.shape != intrinsics.size:
        raise ValueError(f"query is {query.shape[1]}x{query.shape[0]} but the camera is {intrinsics.width}x{intrinsics.height}")
    if render not in ("panorama", "direct"):
        raise ValueError(f"render must be 'panorama' or 'direct', got {render!r}")
    P = len(candidates.positions_m)
    rots = candidates.rotations()
    NR = len(rots)
    if P == 0:
        raise ValueError("no candidate positions (all inside buildings or off the model)")
    scorer = QueryScorer(query, n_classes=n_classes, threshold_px=bf_threshold_px)
    scores = np.zeros((P, NR, 3))
    t_render = t_score = 0.0
    t0 = time.perf_counter()
    if render == "panorama":
        ph, pw = pano_shape(pano_res_deg)
        cache_luts = NR <= lut_cache_limit
        luts = [_flat_lut(intrinsics, r, ph, pw) for r in rots] if cache_luts else None
        t_lut = time.perf_counter() - t0
        source = panoramas if panoramas is not None else RenderedPanoramas(caster, cache_size=1)
        for p in range(P):
            a = time.perf_counter()
            pano = source.panoramas(candidates.positions_m[p : p + 1], ph)[0].ravel()
            b = time.perf_counter()
            for s in range(0, NR, _BATCH):
                e = min(NR, s + _BATCH)
                idx = np.stack([luts[r] if luts is not None else _flat_lut(intrinsics, rots[r], ph, pw) for r in range(s, e)])
                scores[p, s:e] = scorer.score_many(pano[idx].reshape(e - s, *intrinsics.size))
            t_render += b - a
            t_score += time.perf_counter() - b
            if progress:
                progress(p + 1, P)
    else:
        t_lut = 0.0
        for p in range(P):
            for r in range(NR):
                a = time.perf_counter()
                pose = Pose(tuple(candidates.positions_m[p]), *rots[r])
                img = caster.perspective(pose, intrinsics).labels
                b = time.perf_counter()
                scores[p, r] = scorer.score_many(img[None])[0]
                t_render += b - a
                t_score += time.perf_counter() - b
            if progress:
                progress(p + 1, P)
    lik = likelihood(scores.reshape(-1, 3), params).reshape(P, NR)
    flat = int(np.argmax(lik))
    return SearchResult(
        candidates, scores, lik, flat // NR, flat % NR,
        {"lut_s": t_lut, "render_s": t_render, "score_s": t_score, "total_s": time.perf_counter() - t0},
    )
