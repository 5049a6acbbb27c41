"""Forward filter and backward smoother over the per-frame likelihood maps.

Representation (chosen by measurement, see ``docs`` numbers in the report of issue 14):
an HMM whose state space at frame ``t`` is that frame's own candidate set (positions on
its 1 m grid x its yaws) -- the grid the search already scored, so no likelihood is
interpolated and nothing is re-rendered.  The transition between two frames is separable:
a Gaussian on the displacement (odometry rotated by the estimated yaw offset and scaled,
or a speed-limited random walk) times a Gaussian on the yaw change, so one prediction is
two small matrix products, ``Tp.T @ alpha @ Ty`` (``(P_s x P_t)`` and ``(NR_s x NR_t)``).
A share ``kidnap`` of the prediction is spread uniformly, so a frame whose search region
missed the truth, or a wrong early mode, cannot zero the rest of the track.

Each frame's observation is ``beta * log L`` (eq. 20, tempered as :mod:`semvps.uncertainty`
does) plus the GNSS fix as a Gaussian whose variance is *inflated* by the number of frames
per GNSS correlation time (an urban-canyon bias changes over tens of seconds; N frames
within one correlation time carry the information of ~one fix, not N).  Inflation, not a
bias state: a bias would add two dimensions to every frame's grid (a 4-D/5-D state), and
the vision likelihood, not GNSS, decides the position once a frame has matched; the
inflated variance is honest for that role (it keeps GNSS from pulling a good track by its
bias, and still anchors frames whose likelihood is flat).

Scaled forward-backward (Rabiner): ``alpha_t`` normalised, ``log Z_t`` the per-frame
evidence (its sum scores a yaw offset / odometry scale: :func:`fit_odometry`),
``gamma_t ∝ alpha_t * b_t`` the smoothed marginals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..frames import wrap_deg
from ..uncertainty import OK_MAX_ACCURACY_M, OK_MAX_YAW_ACCURACY_DEG, Posterior, estimate_uncertainty
from .motion import MotionParams, Step

__all__ = ["FrameObservation", "MotionParams", "FilterOutput", "forward_backward", "predict_moments", "estimate_from",
           "moments"]


@dataclass
class FrameObservation:
    """One frame's scored candidates: positions (P, 3) local frame, yaws (NR,), and the
    observation's log-weights (P, NR) (tempered log-likelihood + GNSS term)."""

    frame_index: int
    positions_m: np.ndarray
    yaw_deg: np.ndarray
    loglik: np.ndarray
    spacing_m: float
    yaw_step_deg: float
    grid_ij: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return int(self.loglik.size)


#: Above this ratio sigma / step the kernel's mass on the grid is its integral, sqrt(2 pi) sigma / step, to
#: better than 1e-30 (Poisson summation: the first correction is 2 exp(-2 pi^2 (sigma / step)^2)).
_CLOSED_FORM_RATIO = 3.0


def _norm_1d(sigma: float, step: float) -> float:
    """Sum of exp(-x²/2σ²) over a grid of ``step`` through 0: the kernel's mass on an
    unbounded grid (so that a transition row sums to ~1 away from the region's rim).

    Closed form for a wide kernel (its memory and time do not grow with σ, whatever the time
    gap that made it); a direct sum of at most ~2·(8·3 + 2) + 1 terms for a narrow one."""
    if step <= 0:
        return 1.0
    sigma = max(float(sigma), 1e-9)
    if not math.isfinite(sigma):
        return math.inf
    if sigma / step > _CLOSED_FORM_RATIO:
        return math.sqrt(2.0 * math.pi) * sigma / step
    n = int(8 * sigma / step) + 2
    k = np.arange(-n, n + 1)
    return float(np.exp(-0.5 * (k * step / sigma) ** 2).sum())


def transition(a: FrameObservation, b: FrameObservation, step: Step) -> tuple[np.ndarray, np.ndarray, float]:
    """(Tp (P_a, P_b), Ty (NR_a, NR_b), normaliser) of the Gaussian motion from ``a`` to ``b``."""
    d = b.positions_m[None, :, :2] - a.positions_m[:, None, :2] - np.asarray(step.displacement_m)[None, None, :]
    tp = np.exp(-0.5 * (d**2).sum(axis=2) / step.sigma_m**2)
    dy = wrap_deg(b.yaw_deg[None, :] - a.yaw_deg[:, None] - step.yaw_change_deg)
    ty = np.exp(-0.5 * (np.asarray(dy, float) / step.yaw_sigma_deg) ** 2)
    c = _norm_1d(step.sigma_m, b.spacing_m) ** 2 * _norm_1d(step.yaw_sigma_deg, b.yaw_step_deg or 1.0)
    return tp, ty, c


@dataclass
class FilterOutput:
    filtered: list[np.ndarray]  # alpha_t (P_t, NR_t), each sums to 1
    smoothed: list[np.ndarray] | None  # gamma_t
    log_evidence: float
    log_z: list[float]


def forward_step(alpha_prev: np.ndarray | None, prev: FrameObservation | None, obs: FrameObservation,
                 step: Step | None, kidnap: float) -> tuple[np.ndarray, float, np.ndarray]:
    """One filter update: (alpha_t, log Z_t, the scaled observation e_t = exp(l - max))."""
    n = obs.n_states
    m = float(np.max(obs.loglik))
    e = np.exp(obs.loglik - m) if np.isfinite(m) else np.ones_like(obs.loglik)
    if alpha_prev is None:
        pred = np.full(obs.loglik.shape, 1.0 / n)
    else:
        tp, ty, c = transition(prev, obs, step)
        pred = (1.0 - kidnap) * (tp.T @ alpha_prev @ ty) / c + kidnap / n
    a = pred * e
    z = float(a.sum())
    if not (z > 0 and np.isfinite(z)):
        a, z = np.full(obs.loglik.shape, 1.0 / n), 1e-300
    return a / a.sum(), math.log(z) + (m if np.isfinite(m) else 0.0), e / z


def forward_backward(obs: list[FrameObservation], steps: list[Step | None], *, kidnap: float = 1e-3,
                     smooth: bool = True) -> FilterOutput:
    """Filter (and smooth) a chain of observations; ``steps[t]`` is the motion from ``obs[t-1]``
    to ``obs[t]`` (``steps[0]`` ignored)."""
    if len(obs) != len(steps):
        raise ValueError(f"need one step per observation, got {len(steps)} for {len(obs)}")
    alphas, es, logz = [], [], []
    for t, o in enumerate(obs):
        a, lz, e = forward_step(alphas[-1] if t else None, obs[t - 1] if t else None, o, steps[t], kidnap)
        alphas.append(a)
        es.append(e)
        logz.append(lz)
    gammas = None
    if smooth:
        b = np.ones_like(alphas[-1])
        gammas = [None] * len(obs)
        g = alphas[-1] * b
        gammas[-1] = g / g.sum()
        for t in range(len(obs) - 1, 0, -1):
            tp, ty, c = transition(obs[t - 1], obs[t], steps[t])
            eb = es[t] * b
            b = (1.0 - kidnap) * (tp @ eb @ ty.T) / c + kidnap * eb.sum() / obs[t].n_states
            b = b / max(float(b.max()), 1e-300)  # rescale (the smoothed marginal is normalised anyway)
            g = alphas[t - 1] * b
            s = g.sum()
            gammas[t - 1] = g / s if s > 0 else alphas[t - 1]
    return FilterOutput(alphas, gammas, float(sum(logz)), logz)


def moments(w: np.ndarray, o: FrameObservation) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(mean xy, 2x2 covariance, circular-mean yaw, circular yaw std) of a marginal over ``o``."""
    pw = w.sum(axis=1)
    xy = pw @ o.positions_m[:, :2]
    d = o.positions_m[:, :2] - xy
    cov = (d * pw[:, None]).T @ d + np.eye(2) * o.spacing_m**2 / 12.0
    yw = w.sum(axis=0)
    z = np.sum(yw * np.exp(1j * np.radians(o.yaw_deg)))
    r = min(abs(z) / max(yw.sum(), 1e-300), 1.0)
    return xy, cov, float(np.degrees(np.angle(z))), float(np.degrees(math.sqrt(max(0.0, -2.0 * math.log(max(r, 1e-300))))))


def predict_moments(w: np.ndarray, o: FrameObservation, step: Step) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Gaussian summary of the prediction for the next frame (its search region)."""
    xy, cov, yaw, ystd = moments(w, o)
    return (xy + step.displacement_m, cov + np.eye(2) * step.sigma_m**2, float(wrap_deg(yaw + step.yaw_change_deg)),
            math.hypot(ystd, step.yaw_sigma_deg))


def estimate_from(w: np.ndarray, o: FrameObservation, *, local_radius_m: float = 2.5, local_yaw_deg: float = 6.0,
                  temperature: float = 1.0, disagreement: float | None = None, ok_max_accuracy_m: float = OK_MAX_ACCURACY_M,
                  ok_max_yaw_accuracy_deg: float = OK_MAX_YAW_ACCURACY_DEG):
    """A pose from a marginal: the MAP mode's local mean (sub-grid, not blurred across modes).
    ``disagreement``: the frame's best match's share of disagreeing pixels (the status rule's
    "agreeing"; None: not judged).  ``ok_max_accuracy_m`` / ``ok_max_yaw_accuracy_deg``: the
    status rule's bounds on the 68 % radius and the yaw accuracy (the single photo's).

    Returns ``(xyz (3,), yaw_deg, Uncertainty)``."""
    pw = w.sum(axis=1)
    i = int(np.argmax(pw))
    near = np.linalg.norm(o.positions_m[:, :2] - o.positions_m[i, :2], axis=1) <= local_radius_m
    wn = pw * near
    xyz = (wn @ o.positions_m) / wn.sum()
    yw = w[near].sum(axis=0)
    j = int(np.argmax(yw))
    yn = np.abs(np.asarray(wrap_deg(o.yaw_deg - o.yaw_deg[j]), float)) <= local_yaw_deg
    z = np.sum(yw[yn] * np.exp(1j * np.radians(o.yaw_deg[yn])))
    yaw = float(np.degrees(np.angle(z)))
    post = Posterior(w, o.positions_m, o.yaw_deg, o.grid_ij, o.spacing_m, o.yaw_step_deg, temperature)
    unc = estimate_uncertainty(post, xyz[:2], disagreement=disagreement, ok_max_accuracy_m=ok_max_accuracy_m,
                               ok_max_yaw_accuracy_deg=ok_max_yaw_accuracy_deg)
    return xyz, yaw, unc
