"""The answer's own precision below the grid, and the 68 % radius it gives (Laplace + grid mixture).

Why.  The posterior over the candidates (:mod:`semvps.uncertainty`) is a set of point masses
1 m (the canyon grid: 0.25 m) apart, at the status's temperature (24, chosen so that a
look-alike keeps enough mass to make the answer ``low_confidence``).  The refined answer is
far more precise than that: on the evaluation its median error is 0.06-0.7 m, while the grid
posterior's 68 % radius was 1.2-3.5 m and held the truth in 85-100 % of the queries.  The
radius an app reads must hold the truth in about 68 % of them.

How.  The 68 % radius is taken over a mixture:

* the answer's own basin (the grid nodes within :data:`BASIN_RADIUS_M` of it) is replaced by a
  Gaussian centred on the refined answer, whose covariance is the Laplace approximation of the
  likelihood there: the curvature of ``log L`` fitted to a stencil of ray-cast renderings
  (:func:`fit_curvature`, ±0.5 m and ±0.5° in x, y and yaw), tempered by
  :data:`LOCAL_TEMPERATURE`, marginalised over yaw, plus the footprint of
  :data:`FOOTPRINT_PX` pixels at the scene's median range (the match cannot resolve less, and
  reality differs from the model at about that scale);
* the rest of the candidates keep their posterior mass, at :data:`ACCURACY_TEMPERATURE`, each
  spread over its grid cell.

The temperatures, the footprint and the basin's radius were chosen on the evaluation's seed 0
(``semvps evaluate --scenario all --queries 20``; a sweep of 720 settings on the stored answers'
stencils) for a coverage of 60-76 % in each scenario, and hold on seed 1: street 60 / 60 %,
foliage 75 / 70 %, alley 75 / 70 % (seeds 0 / 1, ``docs/evaluation-trust.md``).  The curvature
alone would need a temperature of 31-377 depending on the scene; the footprint floor is what
makes one setting hold in all three.  The status (:func:`semvps.uncertainty.status_rule`) does not
read this radius: it reads the spread of the status posterior (temperature 24), which keeps
look-alikes visible.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

__all__ = ["ACCURACY_TEMPERATURE", "LOCAL_TEMPERATURE", "FOOTPRINT_PX", "BASIN_RADIUS_M", "STENCIL_STEP_M",
           "STENCIL_STEP_DEG", "stencil_offsets", "fit_curvature", "local_covariance_m2", "disc_probability",
           "mixture_radius"]

#: Temperature of the candidates' mass outside the answer's basin, for the 68 % radius.
ACCURACY_TEMPERATURE = 192.0
#: Temperature of the Laplace approximation of the answer's basin.
LOCAL_TEMPERATURE = 384.0
#: Pixels of footprint, at the scene's median range, added to the basin's sigma.
FOOTPRINT_PX = 1.0
#: Grid nodes this close to the answer (m) are its basin: the Gaussian stands for their mass.
BASIN_RADIUS_M = 1.0
#: Stencil of the curvature fit: steps in x and y (m) and in yaw (deg).
STENCIL_STEP_M = 0.5
STENCIL_STEP_DEG = 0.5

#: The fitted curvature's eigenvalues are clipped to at least this (1/m², 1/deg²): a flat or
#: noisy direction then reads as sigma ~ 30 m / sqrt(beta) instead of infinity.
_MIN_CURVATURE = 1e-3
#: Gauss-Legendre nodes of a Gaussian's mass inside a disc (:func:`disc_probability`).
_N_NODES = 96
#: Sub-samples a side of each grid cell (as :func:`semvps.uncertainty.radius_containing`).
_CELL_SUBSAMPLES = 4


def stencil_offsets(step_m: float = STENCIL_STEP_M, step_deg: float = STENCIL_STEP_DEG) -> np.ndarray:
    """(19, 3) offsets in (x m, y m, yaw deg): the centre, ± each axis, ± each pair's two
    diagonals: enough for a full quadratic in three variables (10 coefficients)."""
    h = np.array([step_m, step_m, step_deg], dtype=float)
    pts = [np.zeros(3)]
    for a in range(3):
        e = np.zeros(3)
        e[a] = h[a]
        pts += [e, -e]
    for a, b in itertools.combinations(range(3), 2):
        for sb in (1.0, -1.0):
            e = np.zeros(3)
            e[a], e[b] = h[a], sb * h[b]
            pts += [e, -e]
    return np.array(pts)


def fit_curvature(offsets: np.ndarray, log_likelihood: np.ndarray) -> np.ndarray:
    """(3, 3) Hessian of ``-log L`` in (x, y, yaw), least squares of a full quadratic on the stencil."""
    d = np.asarray(offsets, dtype=float)
    f = np.asarray(log_likelihood, dtype=float)
    if d.ndim != 2 or d.shape[1] != 3 or len(d) != len(f) or len(d) < 10:
        raise ValueError(f"need >= 10 (x, y, yaw) offsets and as many values, got {d.shape} and {f.shape}")
    pairs = [(a, b) for a in range(3) for b in range(a, 3)]
    A = np.column_stack([np.ones(len(d)), d, *(d[:, a] * d[:, b] * (0.5 if a == b else 1.0) for a, b in pairs)])
    coef, *_ = np.linalg.lstsq(A, f, rcond=None)
    H = np.zeros((3, 3))
    for k, (a, b) in enumerate(pairs):
        H[a, b] = H[b, a] = coef[4 + k]
    return -H


def local_covariance_m2(curvature: np.ndarray, *, temperature: float = LOCAL_TEMPERATURE,
                        footprint_sigma_m: float = 0.0) -> np.ndarray:
    """(2, 2) horizontal covariance of the basin: ``(temperature x curvature)^-1`` marginalised
    over yaw (its x-y block), eigenvalues clipped at :data:`_MIN_CURVATURE`, plus the footprint."""
    H = 0.5 * (np.asarray(curvature, dtype=float) + np.asarray(curvature, dtype=float).T)
    w, V = np.linalg.eigh(H)
    w = np.clip(w, _MIN_CURVATURE, None)
    C = (V / (float(temperature) * w)) @ V.T
    return C[:2, :2] + float(footprint_sigma_m) ** 2 * np.eye(2)


def disc_probability(cov_m2: np.ndarray, radius_m: np.ndarray) -> np.ndarray:
    """Mass of a centred 2-D Gaussian inside discs of ``radius_m`` around its mean.

    With ``l1 >= l2`` its variances along its axes, ``P(l1 z1² + l2 z2² <= r²)`` is the mean over
    ``z1`` of ``erf(sqrt((r² - l1 z1²) / (2 l2)))``: Gauss-Legendre over ``|z1| <= min(r / sqrt(l1),
    8.5)``, smooth at any elongation (a polar quadrature misses the spike of a Gaussian 10^5 x
    longer than wide: the basin of a street's along-street direction against its across one).
    Exact to ~3e-7 for a circular Gaussian."""
    from scipy.special import erf

    lam = np.sort(np.clip(np.linalg.eigvalsh(np.asarray(cov_m2, dtype=float)), 1e-12, None))[::-1]
    r = np.asarray(radius_m, dtype=float)
    x, w = _legendre()
    a = np.minimum(r / math.sqrt(lam[0]), 8.5)
    z = a[..., None] * x
    inner = np.clip(r[..., None] ** 2 - lam[0] * z ** 2, 0.0, None)
    f = np.exp(-0.5 * z ** 2) / math.sqrt(2.0 * math.pi) * erf(np.sqrt(inner / (2.0 * lam[1])))
    return np.clip(a * (f * w).sum(axis=-1), 0.0, 1.0)


@functools.lru_cache(maxsize=1)
def _legendre() -> tuple[np.ndarray, np.ndarray]:  # computed once, on first use
    return np.polynomial.legendre.leggauss(_N_NODES)


def mixture_radius(positions_m: np.ndarray, weights: np.ndarray, spacing_m: float, center_xy_m, cov_m2: np.ndarray, *,
                   basin_radius_m: float = BASIN_RADIUS_M, mass: float = 0.68) -> tuple[float, float]:
    """``(radius, basin share)``: the smallest radius around ``center_xy_m`` holding ``mass``
    of the mixture of a Gaussian (``cov_m2``, centred there) carrying the mass of the nodes
    within ``basin_radius_m``, and the other nodes' masses, each spread over its grid cell."""
    if not 0 < mass <= 1:
        raise ValueError(f"mass must be in (0, 1], got {mass}")
    c = np.asarray(center_xy_m, dtype=float)[:2]
    w = np.asarray(weights, dtype=float)
    total = float(w.sum())
    if not total > 0:
        raise ValueError("the posterior has no mass")
    keep = w > w.max() * 1e-12
    P, W = np.asarray(positions_m, dtype=float)[keep, :2], w[keep] / total
    inb = np.linalg.norm(P - c, axis=1) <= float(basin_radius_m)
    wb = float(W[inb].sum())
    n = _CELL_SUBSAMPLES
    off = ((np.arange(n) + 0.5) / n - 0.5) * float(spacing_m)
    ox, oy = np.meshgrid(off, off, indexing="ij")
    sub = np.column_stack([ox.ravel(), oy.ravel()])
    pts = (P[~inb, None, :] + sub[None]).reshape(-1, 2)
    d = np.sort(np.linalg.norm(pts - c, axis=1)) if len(pts) else np.zeros(0)
    ww = np.repeat(W[~inb] / (n * n), n * n)
    order = np.argsort(np.linalg.norm(pts - c, axis=1), kind="stable") if len(pts) else np.zeros(0, int)
    cum_far = np.cumsum(ww[order]) if len(pts) else np.zeros(0)

    def F(r: float) -> float:
        far = float(cum_far[np.searchsorted(d, r, side="right") - 1]) if len(d) and r >= d[0] else 0.0
        return wb * float(disc_probability(cov_m2, np.array(r))) + far

    target = mass * (wb + (float(cum_far[-1]) if len(cum_far) else 0.0)) - 1e-12
    lo, hi = 0.0, max(float(d[-1]) if len(d) else 0.0, 10.0 * math.sqrt(float(np.trace(cov_m2))) + 1e-9)
    for _ in range(64):  # the CDF reaches 1 (the Gaussian's tail, the farthest node): hi doubles a few times at most
        if F(hi) >= target:
            break
        hi *= 2.0
    for _ in range(60):  # bisection to ~1e-18 of the span: the mixture's CDF is monotone
        mid = 0.5 * (lo + hi)
        if F(mid) >= target:
            hi = mid
        else:
            lo = mid
    return float(hi), wb
