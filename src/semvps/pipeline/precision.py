"""Part of stage 4 (*judge*): the refined answer's own precision, from a stencil of renderings.

The exact likelihood is rendered at the 19 poses of :func:`semvps.local_accuracy.stencil_offsets`
around the answer (±0.5 m, ±0.5° in x, y and yaw; pitch, roll and height kept), and its
curvature gives the basin's covariance (:func:`semvps.local_accuracy.local_covariance_m2`), with
the footprint of :data:`~semvps.local_accuracy.FOOTPRINT_PX` pixels at the median range of the
answer's rendering.  19 ray-cast images at the working resolution: on 9 evaluation queries
(street, foliage, alley; a loaded 2-core machine) 170-314 ms, a median 1.6 % of the answer
(``timing_s["precision_s"]``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera import Intrinsics
from ..classes import VOID
from ..frames import Pose
from ..likelihood import LikelihoodParams, likelihood
from ..local_accuracy import FOOTPRINT_PX, LOCAL_TEMPERATURE, fit_curvature, local_covariance_m2, stencil_offsets
from ..metrics import QueryScorer
from ..render import RayCaster

__all__ = ["BasinPrecision", "basin_precision"]


@dataclass(frozen=True)
class BasinPrecision:
    """The answer's basin: its horizontal covariance and what it came from."""

    covariance_m2: np.ndarray  # (2, 2)
    curvature: np.ndarray  # (3, 3) Hessian of -log L in (x m, y m, yaw deg)
    footprint_sigma_m: float
    median_range_m: float | None
    n_renders: int
    time_s: float

    def to_json(self) -> dict:
        return {"covariance_m2": [[float(v) for v in row] for row in self.covariance_m2],
                "curvature": [[float(v) for v in row] for row in self.curvature],
                "footprint_sigma_m": float(self.footprint_sigma_m),
                "median_range_m": None if self.median_range_m is None else float(self.median_range_m),
                "n_renders": int(self.n_renders)}


def basin_precision(caster: RayCaster, query: np.ndarray, intrinsics: Intrinsics, pose: Pose, *, n_classes: int,
                    params: LikelihoodParams, bf_threshold_px: float | None = None,
                    range_m: np.ndarray | None = None) -> BasinPrecision:
    """The basin's covariance at ``pose`` (the refined answer).  ``range_m``: the answer's
    rendered range image (the judge has it), else rendered here."""
    t0 = time.perf_counter()
    q = np.asarray(query)
    offsets = stencil_offsets()
    x, y, z = (float(v) for v in pose.position_m)
    imgs = np.stack([caster.perspective(Pose((x + d[0], y + d[1], z), float(pose.yaw_deg + d[2]), float(pose.pitch_deg),
                                             float(pose.roll_deg)), intrinsics).labels for d in offsets])
    scores = QueryScorer(q, n_classes=n_classes, threshold_px=bf_threshold_px).score_many(imgs)
    lik = likelihood(scores, params)
    curv = fit_curvature(offsets, np.log(np.clip(lik, 1e-300, None)))
    if range_m is None:
        range_m = caster.perspective(pose, intrinsics, with_range=True).range_m
    rg = np.asarray(range_m, dtype=float)
    seen = np.isfinite(rg) & (q != VOID)
    med = float(np.median(rg[seen])) if seen.any() else None
    foot = FOOTPRINT_PX * (med or 0.0) / float(intrinsics.fx)
    cov = local_covariance_m2(curv, temperature=LOCAL_TEMPERATURE, footprint_sigma_m=foot)
    return BasinPrecision(cov, curv, foot, med, len(offsets), time.perf_counter() - t0)
