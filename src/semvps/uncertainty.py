"""Posterior over candidate poses and ARCore-style accuracies (68 % horizontal radius, yaw accuracy).

The search (:mod:`semvps.search`) gives each candidate pose ``x_j`` the likelihood of
eq. 20, ``L_j = prob_dice * prob_jaccard * prob_bf`` (a product of Gaussian CDFs).  This
module turns it into a posterior::

    post_j  ∝  L_j ** beta  *  N(xy_j | xy_prior, sigma_prior² I)

normalised over all candidates, where the Gaussian is the GNSS fix with the standard
deviation implied by the receiver's stated horizontal accuracy (a 68 % radius, as phones
and ARCore report it: for a circular Gaussian ``r68 = 1.5096 sigma``), and ``beta`` is a
*temperature*.

Why a temperature.  ``L`` is not a probability of the observation: it is a product of
three CDF values in (0, 1), so it changes only by a factor of a few between the best
candidate and a poor one (``log L`` spans a few units), while the search space holds
~10⁵ candidates.  Normalising ``L`` itself (beta = 1) therefore spreads the posterior
over the whole 40 m disc, and the 68 % radius would be ~25 m whatever the match.  The
scores are computed over ~50 000 strongly correlated pixels; an exponent ``beta`` > 1 is
the usual way to account for the unknown effective number of independent observations
(a "tempered" or "power" likelihood).  ``beta`` is fitted by
:func:`semvps.evaluate.calibrate.calibrate` on evaluation runs so that the 68 % radius
covers the truth in 68 % of the queries; :data:`DEFAULT_TEMPERATURE` is the value that
fit gave on the three synthetic scenes (``docs/evaluation.md``).

Accuracies (as ARCore Geospatial reports them):

* ``horizontal_accuracy_m``: the smallest radius around the reported position (the best
  candidate of eq. 21) that holds 68 % of the posterior mass.  Each candidate's mass is
  spread uniformly over its grid cell (``spacing x spacing``, sampled 4 x 4), because the
  truth lies anywhere between grid points; a posterior on a single grid point gives
  ``~0.47 spacing``, not 0.  This is the posterior's *spread* (``spread_m``), what the
  status reads.  Where the engine measured the refined answer's own precision (its single
  answers, :mod:`semvps.pipeline.precision`), the reported ``horizontal_accuracy_m`` is
  instead the 68 % radius of the basin's Laplace Gaussian mixed with the other candidates'
  mass (:mod:`semvps.local_accuracy`): the spread is 5-20x the typical error and held the
  truth in 85-100 % of the evaluation's queries; the mixture's radius holds it in 60-76 %.
* ``yaw_accuracy_deg``: the circular standard deviation ``sqrt(-2 ln R)`` of the yaw
  marginal, combined in quadrature with the yaw grid's quantisation ``step / sqrt(12)``.

Status rule (:func:`status_rule`):

* ``failed``: no candidate positions, or no valid (non-void) query pixels;
* ``low_confidence``: the best candidate disagrees with the query on more than
  :data:`DISAGREEMENT_THRESHOLD` of the common valid pixels (the paper, §4.4: positioning
  breaks down beyond 20-25 % segmentation error and the method should then be disabled),
  or the posterior is multi-modal: a second local maximum of the position marginal more
  than :data:`MODE_SEPARATION_STEPS` grid steps from the first and (where the caller says how
  far it is: the engine's single answers) more than :data:`OK_MAX_ACCURACY_M` from the answer
  holds more than :data:`MULTIMODAL_SHARE` of the mass (within one grid step around it), or another refined
  basin more than :data:`OK_MAX_ACCURACY_M` away holds more than that share of its
  and the answer's mass (:func:`second_basin`: the refined peaks, which the grid under-samples
  between close walls), or the spread
  (the posterior's 68 % radius) is above :data:`OK_MAX_ACCURACY_M` (``Config.ok_max_accuracy_m``), or (where the caller gives
  the bound: the engine's single answers) the yaw accuracy is above
  :data:`OK_MAX_YAW_ACCURACY_DEG` (``Config.ok_max_yaw_accuracy_deg``), or (where given) less
  than :data:`OK_MIN_REGION_PRIOR_MASS` of the stated prior lies within reach of the searched
  region (:func:`region_prior_mass`);
* ``ok`` otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "DEFAULT_TEMPERATURE",
    "DISAGREEMENT_THRESHOLD",
    "MODE_SEPARATION_STEPS",
    "MULTIMODAL_SHARE",
    "OK_MAX_ACCURACY_M",
    "OK_MAX_YAW_ACCURACY_DEG",
    "OK_MIN_REGION_PRIOR_MASS",
    "REGION_REASON",
    "region_prior_mass",
    "R68_PER_SIGMA",
    "Posterior",
    "Uncertainty",
    "posterior",
    "posterior_from_search",
    "radius_containing",
    "circular_std_deg",
    "second_mode",
    "multimodal_reason",
    "second_basin",
    "SECOND_BASIN_REASON",
    "status_rule",
    "estimate_uncertainty",
    "failed_uncertainty",
    "sigma_from_accuracy",
    "load_temperature",
]

#: Posterior temperature beta (see the module docs).  It was 4, fitted by ``semvps calibrate``
#: on grid answers (paper-imu; coverage 70 %).  With the engine's posterior pick over refined
#: basins the answers are sub-grid: on 54 evaluation queries (street, foliage; seeds 0 and 1)
#: beta = 4 gave median 68 % radii of 4.0 m (street) and 18.9 m (foliage) around answers with a
#: median error of 0.5 m (coverage 97-100 %, so half the good answers were not ``ok``); beta =
#: 16, the pick's own temperature, gave 2.2 / 4.3 m (95 / 79 %) with every ``ok`` answer still
#: within 5 m.  With the canyon grid (0.25 m between close walls) and every basin polished, on
#: the 120 evaluation queries (street, foliage, alley x 20; seeds 0 and 1; recomputed from the
#: runs' arrays by the judge's own rule) beta = 24 made the alley ``ok`` for 50 / 50 % of its
#: queries (16: 40 / 40 %) and added no wrong ``ok`` answer; beta = 32 made a 60 m error ``ok``.
#: This posterior's 68 % radius (the *spread*, what the status reads) holds the truth in 80-100 %
#: of the queries: too wide for an accuracy, so a refined answer reports its basin's instead
#: (:mod:`semvps.local_accuracy`).  Refit with ``semvps calibrate`` when the grid, the working
#: resolution or the likelihood parameters change.
DEFAULT_TEMPERATURE = 24.0
#: Share of disagreeing pixels above which the best match is not trusted (paper §4.4: 20-25 %).
DISAGREEMENT_THRESHOLD = 0.25
#: A second mode counts when it lies more than this many grid steps (Chebyshev) from the first.
MODE_SEPARATION_STEPS = 3
#: ... and holds more than this share of the posterior mass (within one grid step of it; at
#: beta = 4 a threshold of 0.2 flags about half the errors > 5 m and a third of the good matches).
MULTIMODAL_SHARE = 0.2
#: ``ok`` only when the posterior's spread (its 68 % radius at the status temperature) is at most
#: this (m): an app that trusts ``ok`` (as apps threshold ARCore's accuracy) must get an answer
#: within a few metres.
OK_MAX_ACCURACY_M = 5.0
#: ``ok`` only when the yaw accuracy is at most this (degrees; the engine's ``Config.ok_max_yaw_accuracy_deg``):
#: a heading no better than a compass's is no fix for an app, and a yaw posterior that wide holds
#: another street's look-alike.  In the update study (street, seed 0) an answer 28 m and 82° off came
#: back ``ok`` with a 1.4 m radius and a yaw accuracy of 60° (two refined basins 180° apart with equal
#: posteriors, the grid's second mode at 19 % of the mass); every ``ok`` answer of the evaluation
#: (163 of 240, ``auto`` and ``paper-likelihood``, seeds 0 and 1) had at most 7.4°.
OK_MAX_YAW_ACCURACY_DEG = 15.0
#: ``ok`` only when at least this share of the stated prior (its GNSS Gaussian x its compass von
#: Mises; :func:`region_prior_mass`) lies within reach of the searched region: its disc widened by
#: ``ok_max_accuracy_m`` and its yaw range by ``ok_max_yaw_accuracy_deg`` (a truth that near can still
#: be within the promise of an answer inside).  A fixed region (the paper's 40 m / ±30°, an app's own)
#: smaller than the prior cannot promise more, and a look-alike inside wins: on the evaluation the
#: paper's fixed region labelled answers 42-61 m off ``ok`` (docs/evaluation-trust.md).  The ``auto``
#: region (2.01x the stated accuracy, 3x the compass's) holds over 99 %.
OK_MIN_REGION_PRIOR_MASS = 0.95
#: The words of the status reason for a region that holds too little of the prior.
REGION_REASON = "search region"
#: 68 % radius of a circular 2-D Gaussian in units of its per-axis sigma: sqrt(-2 ln 0.32).
R68_PER_SIGMA = math.sqrt(-2.0 * math.log(1.0 - 0.68))
#: Sub-samples per grid-cell side used to spread a candidate's mass over its cell.
_CELL_SUBSAMPLES = 4


def sigma_from_accuracy(horizontal_accuracy_m: float) -> float:
    """Per-axis sigma of a circular Gaussian whose 68 % radius is ``horizontal_accuracy_m``."""
    a = float(horizontal_accuracy_m)
    if not (math.isfinite(a) and a > 0):
        raise ValueError(f"horizontal accuracy must be a positive number of metres, got {horizontal_accuracy_m!r}")
    return a / R68_PER_SIGMA


@dataclass
class Posterior:
    """Normalised posterior over candidates ``(P, NR)`` and its marginals."""

    weights: np.ndarray  # (P, NR), sums to 1
    positions_m: np.ndarray  # (P, 3)
    yaw_deg: np.ndarray  # (NR,) yaw of each rotation index
    grid_ij: np.ndarray | None  # (P, 2) integer grid indices, or None
    spacing_m: float
    yaw_step_deg: float
    temperature: float

    @property
    def position_weights(self) -> np.ndarray:
        return self.weights.sum(axis=1)

    @property
    def yaw_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """(distinct yaws, their marginal mass)."""
        y, inv = np.unique(np.round(self.yaw_deg, 9), return_inverse=True)
        return y, np.bincount(inv.ravel(), weights=self.weights.sum(axis=0), minlength=len(y))

    def mean_m(self) -> np.ndarray:
        """(3,) posterior mean position."""
        return self.position_weights @ self.positions_m

    def covariance_m2(self) -> np.ndarray:
        """(2, 2) horizontal covariance, including each cell's own spread (spacing² / 12 per axis)."""
        w = self.position_weights
        d = self.positions_m[:, :2] - w @ self.positions_m[:, :2]
        return (d * w[:, None]).T @ d + np.eye(2) * self.spacing_m**2 / 12.0

    def map_index(self) -> tuple[int, int]:
        flat = int(np.argmax(self.weights))
        return flat // self.weights.shape[1], flat % self.weights.shape[1]


def _log_likelihood(lik: np.ndarray) -> np.ndarray:
    return np.log(np.clip(np.asarray(lik, dtype=np.float64), 1e-300, None))


def posterior(
    likelihood: np.ndarray,
    positions_m: np.ndarray,
    yaw_deg: np.ndarray,
    *,
    temperature: float = DEFAULT_TEMPERATURE,
    prior_xy_m=None,
    prior_sigma_m: float | None = None,
    grid_ij: np.ndarray | None = None,
    spacing_m: float = 1.0,
    yaw_step_deg: float | None = None,
    log_likelihood: bool = False,
    log_prior_position: np.ndarray | None = None,
    log_prior_rotation: np.ndarray | None = None,
) -> Posterior:
    """``post ∝ likelihood**temperature × N(xy | prior_xy, prior_sigma²)`` over ``(P, NR)`` candidates.

    ``likelihood`` holds eq. 20 values (or their logarithms with ``log_likelihood=True``);
    ``yaw_deg`` the yaw of each of the NR rotation indices.  Without ``prior_sigma_m`` the
    position prior is flat.  ``log_prior_position`` (P,) and ``log_prior_rotation`` (NR,)
    add any other prior's log density (the engine's heavy-tailed GNSS and compass,
    :mod:`semvps.pipeline.prior_density`).
    """
    L = np.asarray(likelihood, dtype=np.float64)
    pos = np.asarray(positions_m, dtype=np.float64).reshape(-1, np.asarray(positions_m).shape[-1])
    if pos.shape[1] == 2:
        pos = np.column_stack([pos, np.zeros(len(pos))])
    if L.ndim == 1:
        L = L[:, None]
    yaw = np.atleast_1d(np.asarray(yaw_deg, dtype=np.float64))
    if L.ndim != 2 or L.shape[0] != len(pos) or L.shape[1] != len(yaw):
        raise ValueError(f"likelihood must be (P, NR) = ({len(pos)}, {len(yaw)}), got {L.shape}")
    if L.size == 0:
        raise ValueError("no candidates: the posterior is undefined")
    b = float(temperature)
    if not (math.isfinite(b) and b > 0):
        raise ValueError(f"temperature must be > 0, got {temperature!r}")
    logp = b * (L if log_likelihood else _log_likelihood(L))
    if prior_sigma_m is not None and prior_xy_m is not None:
        s = float(prior_sigma_m)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"prior_sigma_m must be > 0, got {prior_sigma_m!r}")
        d2 = ((pos[:, :2] - np.asarray(prior_xy_m, dtype=float)[:2]) ** 2).sum(axis=1)
        logp = logp - 0.5 * d2[:, None] / s**2
    if log_prior_position is not None:
        logp = logp + np.asarray(log_prior_position, dtype=np.float64).reshape(-1)[:, None]
    if log_prior_rotation is not None:
        logp = logp + np.asarray(log_prior_rotation, dtype=np.float64).reshape(-1)[None, :]
    logp = np.where(np.isfinite(logp), logp, -np.inf)
    m = logp.max()
    if not np.isfinite(m):
        w = np.full(L.shape, 1.0 / L.size)
    else:
        w = np.exp(logp - m)
        w /= w.sum()
    if yaw_step_deg is None:
        u = np.unique(np.round(yaw, 9))
        yaw_step_deg = float(np.min(np.abs(np.diff(u)))) if len(u) > 1 else 0.0
    return Posterior(w, pos, yaw, None if grid_ij is None else np.asarray(grid_ij), float(spacing_m), float(yaw_step_deg), b)


def posterior_from_search(search, *, temperature: float = DEFAULT_TEMPERATURE, prior=None,
                          prior_accuracy_m: float | None = None, log_prior=None) -> Posterior:
    """Posterior of a :class:`~semvps.search.exact.SearchResult`; ``prior`` a Pose (its xy is the
    GNSS fix, a Gaussian of ``prior_accuracy_m``), or ``log_prior`` any density with
    ``log_position(positions)`` and ``log_yaw(yaws)`` (the engine's, semvps.pipeline.prior_density)."""
    c = search.candidates
    rots = c.rotations()
    dy = np.unique(np.round(c.yaw_deg, 9))
    step = float(np.min(np.abs(np.diff(dy)))) if len(dy) > 1 else 0.0
    prior_xy = None if prior is None else np.asarray(prior.position_m[:2], dtype=float)
    sigma = None if (prior is None or prior_accuracy_m is None) else sigma_from_accuracy(prior_accuracy_m)
    lp_pos = None if log_prior is None else log_prior.log_position(c.positions_m)
    lp_rot = None if log_prior is None else log_prior.log_yaw(rots[:, 0])
    return posterior(search.likelihood, c.positions_m, rots[:, 0], temperature=temperature, prior_xy_m=prior_xy,
                     prior_sigma_m=sigma, grid_ij=c.grid_ij, spacing_m=c.spacing_m, yaw_step_deg=step,
                     log_prior_position=lp_pos, log_prior_rotation=lp_rot)


def radius_containing(post: Posterior, center_xy_m, mass: float = 0.68) -> float:
    """Smallest radius around ``center_xy_m`` holding ``mass`` of the posterior, each candidate's
    mass spread uniformly over its grid cell (``spacing`` square, 4 x 4 sub-samples)."""
    if not 0 < mass <= 1:
        raise ValueError(f"mass must be in (0, 1], got {mass}")
    n = _CELL_SUBSAMPLES
    off = ((np.arange(n) + 0.5) / n - 0.5) * post.spacing_m
    ox, oy = np.meshgrid(off, off, indexing="ij")
    sub = np.column_stack([ox.ravel(), oy.ravel()])  # (n², 2)
    w = post.position_weights
    keep = w > w.max() * 1e-12  # the rest holds < 1e-7 of the mass even over 10^5 positions
    pts = post.positions_m[keep, None, :2] + sub[None]  # (P', n², 2)
    d = np.linalg.norm(pts - np.asarray(center_xy_m, dtype=float)[:2], axis=2).ravel()
    ww = np.repeat(w[keep] / (n * n), n * n)
    order = np.argsort(d, kind="stable")
    cum = np.cumsum(ww[order])
    k = int(np.searchsorted(cum, mass * cum[-1] - 1e-12))
    return float(d[order][min(k, len(d) - 1)])


def circular_std_deg(angles_deg: np.ndarray, weights: np.ndarray) -> float:
    """Circular standard deviation ``sqrt(-2 ln R)`` (degrees) of weighted angles."""
    a = np.deg2rad(np.asarray(angles_deg, dtype=float))
    w = np.asarray(weights, dtype=float)
    s = w.sum()
    if s <= 0:
        return float("nan")
    R = abs(np.sum(w * np.exp(1j * a)) / s)
    return float(np.degrees(math.sqrt(max(0.0, -2.0 * math.log(max(R, 1e-300))))))


def _grid(post: Posterior) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices shifted to start at 0, and the grid's shape."""
    ij = post.grid_ij
    if ij is None:
        ij = np.round((post.positions_m[:, :2] - post.positions_m[0, :2]) / post.spacing_m).astype(int)
    ij = np.asarray(ij, dtype=int)
    lo = ij.min(axis=0)
    return ij - lo, ij.max(axis=0) - lo + 1


def second_mode(post: Posterior, separation_steps: int = MODE_SEPARATION_STEPS) -> dict:
    """The largest local maximum of the position marginal farther than ``separation_steps``
    (Chebyshev, grid steps) from the global one: its mass within one grid step, and offset.
    On a grid finer than 1 m (the canyon grid) the steps are metres' worth of its steps (a
    mode, its mass and the separation keep their size on the ground)."""
    from scipy.ndimage import maximum_filter, uniform_filter

    k = max(1, int(round(1.0 / float(post.spacing_m))))  # grid steps a metre
    size = 2 * k + 1
    w = post.position_weights
    ij, shape = _grid(post)
    img = np.zeros(tuple(int(s) for s in shape))
    img[ij[:, 0], ij[:, 1]] = w
    local = (img == maximum_filter(img, size=size, mode="constant", cval=0.0)) & (img > 0)
    nb_mass = uniform_filter(img, size=size, mode="constant", cval=0.0) * float(size * size)
    p1 = int(np.argmax(w))
    first = {"index": p1, "share": float(nb_mass[ij[p1, 0], ij[p1, 1]])}
    far = np.abs(ij - ij[p1]).max(axis=1) > int(separation_steps) * k
    cand = far & local[ij[:, 0], ij[:, 1]]
    if not cand.any():
        return {"first": first, "share": 0.0, "index": None, "offset_m": None}
    p2 = int(np.flatnonzero(cand)[np.argmax(w[cand])])
    off = post.positions_m[p2, :2] - post.positions_m[p1, :2]
    return {"first": first, "share": float(nb_mass[ij[p2, 0], ij[p2, 1]]), "index": p2,
            "offset_m": [float(off[0]), float(off[1])]}


#: The words of the status reason :func:`second_basin` gives (the search escalates on every other
#: match reason; both basins lie inside the region, so a bigger one cannot tell them apart).
SECOND_BASIN_REASON = "refined basin"


def second_basin(xy_m, log_weight, estimate_xy_m, answer_index: int,
                 separation_m: float = OK_MAX_ACCURACY_M) -> dict | None:
    """The best refined basin farther than ``separation_m`` (the ``ok`` promise's radius: a
    basin nearer than that keeps the promise whichever is the truth) from the answer: its share of the
    two basins' posterior mass ``w2 / (w1 + w2)`` (``log_weight``: each basin's ``beta log L +
    log prior`` at the status temperature; ``answer_index``: the answer's basin) and offset.

    Between close walls the grid's values sit far below the sharp peaks they sample (a 0.25 m /
    1° node at 0.53 where the peak is 0.70), so the grid's second mode can hold a few per cent
    while a refined look-alike elsewhere scores within 5 % of the answer (alley, seed 0, #16:
    an answer 41 m off labelled ``ok``); the refined basins are the peaks themselves."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    lw = np.asarray(log_weight, dtype=float).reshape(-1)
    d = np.hypot(*(xy - np.asarray(estimate_xy_m, dtype=float)[:2]).T)
    far = np.flatnonzero(d > float(separation_m))
    if far.size == 0:
        return None
    j = int(far[np.argmax(lw[far])])
    a = float(lw[int(answer_index)])
    share = float(1.0 / (1.0 + math.exp(min(700.0, a - float(lw[j])))))
    off = xy[j] - np.asarray(estimate_xy_m, dtype=float)[:2]
    return {"share": share, "offset_m": [float(off[0]), float(off[1])], "distance_m": float(d[j]), "index": j}


def region_prior_mass(prior_xy_m, sigma_m: float | None, centre_xy_m, radius_m: float, *,
                      prior_yaw_deg: float | None = None, yaw_sigma_deg: float | None = None,
                      centre_yaw_deg: float | None = None, yaw_range_deg: float = 180.0) -> float:
    """The share of a stated prior inside a search region: the GNSS Gaussian (``sigma_m`` per axis,
    around ``prior_xy_m``) in the disc of ``radius_m`` around ``centre_xy_m`` (a non-central
    chi-square with 2 degrees of freedom) times the compass's von Mises (``kappa = 1 / sigma²``, the
    prior density's) in ``centre_yaw_deg ± yaw_range_deg``.  An unstated part (None) counts as 1."""
    from scipy.stats import ncx2, vonmises

    p = 1.0
    if sigma_m is not None and sigma_m > 0:
        d = float(np.hypot(*(np.asarray(prior_xy_m, float)[:2] - np.asarray(centre_xy_m, float)[:2])))
        x = (float(radius_m) / float(sigma_m)) ** 2
        nc = (d / float(sigma_m)) ** 2
        p *= -math.expm1(-0.5 * x) if nc < 1e-12 else float(ncx2.cdf(x, 2, nc))  # centred: the Rayleigh CDF
    if (yaw_sigma_deg is not None and prior_yaw_deg is not None and yaw_range_deg < 180.0 and yaw_sigma_deg > 0):
        kappa = 1.0 / math.radians(float(yaw_sigma_deg)) ** 2
        c = 0.0 if centre_yaw_deg is None else float(centre_yaw_deg) - float(prior_yaw_deg)
        c = math.radians((c + 180.0) % 360.0 - 180.0)
        h = math.radians(float(yaw_range_deg))
        p *= float(vonmises.cdf(c + h, kappa) - vonmises.cdf(c - h, kappa))
    return float(min(1.0, max(0.0, p)))


def multimodal_reason(share: float, threshold: float = MULTIMODAL_SHARE) -> str:
    """The words of the grid's second mode as a reason (the status's and the escalation's)."""
    return f"multi-modal posterior: a second mode holds {share:.0%} of the mass (> {threshold:.0%})"


def status_rule(*, has_candidates: bool, valid_pixels: int, disagreement: float | None,
                second_mode_share: float | None, disagreement_threshold: float = DISAGREEMENT_THRESHOLD,
                multimodal_share: float = MULTIMODAL_SHARE, horizontal_accuracy_m: float | None = None,
                ok_max_accuracy_m: float | None = OK_MAX_ACCURACY_M, yaw_accuracy_deg: float | None = None,
                ok_max_yaw_accuracy_deg: float | None = None, second_basin: dict | None = None,
                second_mode_distance_m: float | None = None, region_prior_mass: float | None = None,
                ok_min_region_prior_mass: float = OK_MIN_REGION_PRIOR_MASS) -> tuple[str, str]:
    """``(status, reason)``: ``failed`` / ``low_confidence`` / ``ok`` (see the module docs).
    ``second_basin``: :func:`second_basin` of the refined basins (a share above
    ``multimodal_share`` is a second mode too).  ``second_mode_distance_m``: the grid's second
    mode's distance from the answer; one no farther than ``ok_max_accuracy_m`` keeps the
    promise whichever is the truth (None: it counts at any distance).  ``region_prior_mass``:
    the share of the stated prior that the searched region holds (:func:`region_prior_mass`)."""
    if not has_candidates:
        return "failed", "no candidate positions (inside buildings or off the model)"
    if valid_pixels <= 0:
        return "failed", "query has no labelled pixels"
    reasons = []
    if disagreement is not None and disagreement > disagreement_threshold:
        reasons.append(f"best candidate disagrees with the query on {disagreement:.0%} of pixels (> {disagreement_threshold:.0%})")
    mode_far = second_mode_distance_m is None or ok_max_accuracy_m is None or second_mode_distance_m > ok_max_accuracy_m
    if second_mode_share is not None and second_mode_share > multimodal_share and mode_far:
        reasons.append(multimodal_reason(second_mode_share, multimodal_share))
    if second_basin is not None and second_basin["share"] > multimodal_share:
        reasons.append(f"a {SECOND_BASIN_REASON} {second_basin['distance_m']:.0f} m away holds {second_basin['share']:.0%} of its "
                       f"and the answer's posterior mass (> {multimodal_share:.0%})")
    if ok_max_accuracy_m is not None and horizontal_accuracy_m is not None and not horizontal_accuracy_m <= ok_max_accuracy_m:
        reasons.append(f"posterior spread (its 68 % radius) {horizontal_accuracy_m:.1f} m is above {ok_max_accuracy_m:g} m")
    if ok_max_yaw_accuracy_deg is not None and yaw_accuracy_deg is not None and not yaw_accuracy_deg <= ok_max_yaw_accuracy_deg:
        reasons.append(f"yaw accuracy {yaw_accuracy_deg:.1f}° is above {ok_max_yaw_accuracy_deg:g}°")
    if region_prior_mass is not None and not region_prior_mass >= ok_min_region_prior_mass:
        reasons.append(f"the {REGION_REASON} holds only {region_prior_mass:.0%} of the stated prior "
                       f"(< {ok_min_region_prior_mass:.0%}): the truth may lie outside it")
    if reasons:
        return "low_confidence", "; ".join(reasons)
    return "ok", ""


@dataclass
class Uncertainty:
    """What a client needs to trust (or not) a pose, as ARCore Geospatial reports it."""

    horizontal_accuracy_m: float  # 68 % radius around the reported position (semvps.local_accuracy where measured)
    yaw_accuracy_deg: float  # circular std of yaw (with grid quantisation)
    mean_position_m: list[float]  # posterior mean (local frame)
    covariance_m2: list[list[float]]  # 2x2 horizontal
    map_share: float  # posterior mass within one grid step of the best position
    second_mode_share: float
    second_mode_offset_m: list[float] | None
    temperature: float
    status: str
    reason: str
    disagreement: float | None = None
    extras: dict = field(default_factory=dict)
    #: the status posterior's 68 % radius around the reported position (what ``status_rule`` reads;
    #: equal to ``horizontal_accuracy_m`` where the basin's precision was not measured)
    spread_m: float | None = None
    basin: dict | None = None  # semvps.pipeline.precision.BasinPrecision.to_json() and the basin's share
    second_basin: dict | None = None  # second_basin(): the best other refined basin (share, offset_m, distance_m)
    region_prior_mass: float | None = None  # region_prior_mass(): the share of the stated prior the region holds
    #: the grid's second mode's distance from the reported position (what the status compares with the ok radius)
    second_mode_distance_m: float | None = None
    #: the grid's second mode's position (local frame, x y): a later estimate at another position
    #: (the track's fused one) measures its own distance from it
    second_mode_xy_m: list[float] | None = None

    @property
    def status_spread_m(self) -> float:
        """The radius the status reads: ``spread_m``, or ``horizontal_accuracy_m`` where no basin was measured apart."""
        return self.horizontal_accuracy_m if self.spread_m is None else self.spread_m

    def to_json(self) -> dict:
        return {
            "horizontal_accuracy_m": self.horizontal_accuracy_m,
            "spread_m": self.status_spread_m,
            "yaw_accuracy_deg": self.yaw_accuracy_deg,
            "posterior": {
                "mean_position_local_m": self.mean_position_m,
                "covariance_m2": self.covariance_m2,
                "map_share": self.map_share,
                "second_mode_share": self.second_mode_share,
                "second_mode_offset_m": self.second_mode_offset_m,
                **({"second_mode_distance_m": self.second_mode_distance_m} if self.second_mode_distance_m is not None else {}),
                "temperature": self.temperature,
            },
            "status": self.status,
            "reason": self.reason,
            "disagreement": self.disagreement,
            **({"basin": self.basin} if self.basin is not None else {}),
            **({"second_basin": self.second_basin} if self.second_basin is not None else {}),
            **({"region_prior_mass": self.region_prior_mass} if self.region_prior_mass is not None else {}),
        }


def estimate_uncertainty(post: Posterior, estimate_xy_m, *, disagreement: float | None = None,
                         valid_pixels: int = 1, mass: float = 0.68,
                         disagreement_threshold: float = DISAGREEMENT_THRESHOLD,
                         multimodal_share: float = MULTIMODAL_SHARE,
                         ok_max_accuracy_m: float | None = OK_MAX_ACCURACY_M,
                         ok_max_yaw_accuracy_deg: float | None = None, basin_covariance_m2=None,
                         accuracy_post: Posterior | None = None, second_basin: dict | None = None,
                         region_prior_mass: float | None = None) -> Uncertainty:
    """Accuracies, posterior moments and status of a reported position ``estimate_xy_m``.

    The status reads the spread of ``post`` (its 68 % radius around the estimate).  With a
    ``basin_covariance_m2`` (the refined answer's, :mod:`semvps.pipeline.precision`) and an
    ``accuracy_post`` (the same candidates at :data:`semvps.local_accuracy.ACCURACY_TEMPERATURE`),
    the reported 68 % radius is the mixture's of :func:`semvps.local_accuracy.mixture_radius`;
    without, it is the spread itself.  ``second_basin``: see :func:`status_rule`."""
    spread = radius_containing(post, estimate_xy_m, mass)
    r, basin = spread, None
    if basin_covariance_m2 is not None and accuracy_post is not None:
        from .local_accuracy import BASIN_RADIUS_M, mixture_radius

        r, share = mixture_radius(accuracy_post.positions_m, accuracy_post.position_weights, accuracy_post.spacing_m,
                                  estimate_xy_m, np.asarray(basin_covariance_m2, dtype=float), basin_radius_m=BASIN_RADIUS_M,
                                  mass=mass)
        basin = {"share": share, "temperature": accuracy_post.temperature}
    yaws, yw = post.yaw_weights
    ystd = circular_std_deg(yaws, yw)
    yacc = float(math.hypot(ystd, post.yaw_step_deg / math.sqrt(12.0)))
    sm = second_mode(post)
    mode_xy = None if sm["index"] is None else [float(v) for v in post.positions_m[sm["index"], :2]]
    mode_d = None if mode_xy is None else float(np.hypot(*(np.asarray(mode_xy) - np.asarray(estimate_xy_m, float)[:2])))
    status, reason = status_rule(has_candidates=True, valid_pixels=valid_pixels, disagreement=disagreement,
                                 second_mode_share=sm["share"], disagreement_threshold=disagreement_threshold,
                                 multimodal_share=multimodal_share, horizontal_accuracy_m=spread, ok_max_accuracy_m=ok_max_accuracy_m,
                                 yaw_accuracy_deg=yacc, ok_max_yaw_accuracy_deg=ok_max_yaw_accuracy_deg,
                                 second_basin=second_basin, second_mode_distance_m=mode_d,
                                 region_prior_mass=region_prior_mass)
    return Uncertainty(
        horizontal_accuracy_m=r, yaw_accuracy_deg=yacc,
        mean_position_m=[float(v) for v in post.mean_m()],
        covariance_m2=[[float(v) for v in row] for row in post.covariance_m2()],
        map_share=sm["first"]["share"], second_mode_share=sm["share"], second_mode_offset_m=sm["offset_m"],
        temperature=post.temperature, status=status, reason=reason, disagreement=disagreement, spread_m=spread, basin=basin,
        second_basin=second_basin, region_prior_mass=region_prior_mass, second_mode_distance_m=mode_d,
        second_mode_xy_m=mode_xy,
    )


def failed_uncertainty(reason: str, temperature: float = DEFAULT_TEMPERATURE) -> Uncertainty:
    """The uncertainty of a localization that produced no pose."""
    nan = float("nan")
    return Uncertainty(nan, nan, [nan, nan, nan], [[nan, nan], [nan, nan]], 0.0, 0.0, None, temperature, "failed", reason)


def load_temperature(path: str | Path) -> float | None:
    """``posterior_temperature`` from a params JSON written by ``semvps calibrate`` (None if absent)."""
    import json

    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read {p}: {e}") from None
    t = d.get("posterior_temperature")
    if t is None:
        return None
    t = float(t)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"{p}: posterior_temperature must be > 0, got {t}")
    return t
