"""Continuous fusion of a track: a Kalman filter / RTS smoother on each frame's own sub-grid
answer, the odometry and the GNSS fix, on top of the grid filter (:mod:`semvps.track.filter`).

Why on top.  The grid filter (an HMM over each frame's 1 m candidate grid) is what keeps a
track on the right mode of a repetitive street; but its estimate lives on the grid: a frame
whose own refined answer is 0.3 m off the truth is moved to the grid's local mean, and a
straight street's along-street information, carried by the odometry, is quantised to 1 m per
frame.  The fusion keeps the grid filter's choice of *basin* (each frame's measurement is taken
within :data:`WINDOW_M` of the grid filter's estimate) and does the rest in continuous space:

* a frame's **vision measurement** is a Gaussian: the moments of its own likelihood, tempered
  at :data:`FUSE_TEMPERATURE` (no GNSS: the fix is a measurement of its own, inflated like the
  grid filter's), centred on the frame's refined (sub-grid) answer when that answer is ``ok``
  and inside the window.  A direction along which the likelihood is as wide as the searched
  region itself (a forward camera in a straight canyon: along the street) carries no
  information and gets :data:`UNINFORMATIVE_VAR_M2`, so the search region's rim never
  pretends to be a measurement;
* the **motion** between frames is the odometry's displacement with the fitted scale and yaw
  offset (:func:`fit_odometry`: the linear-Gaussian evidence over a fine grid), with a noise
  along the step (residual scale) and across it (heading drift); without odometry the
  grid filter's random walk / constant velocity;
* **gating**: a frame whose vision measurement disagrees with the rest of the track (its
  leave-one-out prediction) by more than :data:`GATE_CHI2` (chi², 2 dof) is dropped from the
  chain; its estimate falls back to its own answer when that answer is ``ok``: a track is never
  pulled off a good frame by a motion model that disagrees with it beyond their accuracies.

The 68 % radius is that of the fused Gaussian (:func:`radius68_m`), its covariance scaled by
:data:`COVARIANCE_SCALE` (the sequence study's calibration, see ``docs/evaluation.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .filter import FrameObservation
from .motion import MotionParams, Step

__all__ = ["FUSE_TEMPERATURE", "WINDOW_M", "GATE_CHI2", "COVARIANCE_SCALE", "Measurement", "ChainOutput",
           "vision_measurement", "motion_noise", "kalman_chain", "fit_odometry", "radius68_m"]

#: Temperature of a frame's own likelihood in its vision measurement (the single-photo
#: posterior's, semvps.uncertainty.DEFAULT_TEMPERATURE).
FUSE_TEMPERATURE = 16.0
#: A frame's measurement is taken from its candidates within this of the grid filter's estimate.
WINDOW_M = 6.0
#: A direction whose weighted variance is at least this share of the candidates' own spread
#: along it is uninformative (the likelihood is flat up to the searched region's rim).
FLAT_SHARE = 0.5
UNINFORMATIVE_VAR_M2 = 1.0e4
#: chi² (2 dof) beyond which a frame and the rest of its track disagree (99.7 %).
GATE_CHI2 = 11.6
#: The fused covariance is scaled by this before its 68 % radius is reported (calibration).
COVARIANCE_SCALE = 1.0


@dataclass
class Measurement:
    """A frame's Gaussian measurements (local frame, m): vision (None: none usable) and GNSS."""

    xy: np.ndarray | None
    cov: np.ndarray | None
    gnss_xy: np.ndarray | None = None
    gnss_var_m2: float | None = None
    source: str = "none"  # refined | grid | none
    extras: dict = field(default_factory=dict)


def _cov2(w: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = float(w.sum())
    m = (w @ xy) / s
    d = xy - m
    return m, (d * w[:, None]).T @ d / s


def vision_measurement(o: FrameObservation, center_xy, *, refined_xy=None, refined_ok: bool = False,
                       temperature: float = FUSE_TEMPERATURE, window_m: float = WINDOW_M) -> tuple[np.ndarray, np.ndarray, str] | None:
    """``(xy, cov, source)`` of a frame's own likelihood near ``center_xy`` (the grid filter's
    estimate), or None when the frame has no vision log-likelihood (``o.extras["loglik_vision"]``)."""
    lv = o.extras.get("loglik_vision")
    if lv is None:
        return None
    pos = np.asarray(o.positions_m, float)[:, :2]
    near = np.linalg.norm(pos - np.asarray(center_xy, float)[:2], axis=1) <= window_m
    if near.sum() < 3:
        return None
    ll = temperature * np.asarray(lv, float)[near]
    w = np.exp(ll - ll.max()).sum(axis=1)
    m, c = _cov2(w, pos[near])
    _, spread = _cov2(np.ones(int(near.sum())), pos[near])
    evals, evecs = np.linalg.eigh(c)
    out = np.zeros(2)
    for k in range(2):
        v = evecs[:, k]
        if evals[k] >= FLAT_SHARE * float(v @ spread @ v):
            out[k] = UNINFORMATIVE_VAR_M2
        else:
            out[k] = evals[k] + o.spacing_m**2 / 12.0
    cov = (evecs * out) @ evecs.T
    src = "grid"
    if refined_xy is not None and refined_ok:
        r = np.asarray(refined_xy, float)[:2]
        if np.linalg.norm(r - np.asarray(center_xy, float)[:2]) <= window_m:
            m, src = r, "refined"
    return m, cov, src


def motion_noise(step: Step, params: MotionParams, scale_sigma: float, heading_sigma_deg: float) -> np.ndarray:
    """Process noise (2x2) of one step: the grid filter's sigma without odometry; with it the
    odometry's own noise, a residual scale error along the step and heading noise across it."""
    if step.source != "odometry":
        return np.eye(2) * step.sigma_m**2
    d = np.asarray(step.displacement_m, float)
    n = float(np.hypot(*d))
    base = params.odom_sigma_m**2
    if n < 1e-9:
        return np.eye(2) * base
    u = d / n
    v = np.array([-u[1], u[0]])
    along = base + (scale_sigma * n) ** 2
    across = base + (math.radians(heading_sigma_deg) * n) ** 2
    return along * np.outer(u, u) + across * np.outer(v, v)


@dataclass
class ChainOutput:
    filtered_xy: np.ndarray  # (T, 2) the forward filter (online)
    filtered_cov: np.ndarray  # (T, 2, 2)
    smoothed_xy: np.ndarray | None
    smoothed_cov: np.ndarray | None
    log_evidence: float
    used: np.ndarray  # (T,) bool: the frame's vision measurement was used
    gate_d2: np.ndarray  # (T,) the vision measurement's chi² against the rest (nan: none)


def _update(x, P, z, R):
    S = P + R
    Si = np.linalg.inv(S)
    r = z - x
    K = P @ Si
    ll = -0.5 * (float(r @ Si @ r) + math.log(max(np.linalg.det(S), 1e-300)) + 2.0 * math.log(2.0 * math.pi))
    return x + K @ r, (np.eye(2) - K) @ P, ll, float(r @ Si @ r)


def _run(meas: list[Measurement], disp: np.ndarray, Q: np.ndarray, use: np.ndarray, smooth: bool,
         online_gate: bool = False):
    T = len(meas)
    xf, Pf, xp, Pp = np.zeros((T, 2)), np.zeros((T, 2, 2)), np.zeros((T, 2)), np.zeros((T, 2, 2))
    d2 = np.full(T, np.nan)
    used = use.copy()
    ev = 0.0
    x, P = np.zeros(2), np.eye(2) * 1e8
    for t, m in enumerate(meas):
        if t:
            x, P = x + disp[t], P + Q[t]
        if m.gnss_xy is not None:
            x, P, ll, _ = _update(x, P, m.gnss_xy, np.eye(2) * m.gnss_var_m2)
            ev += ll if t or m.xy is None else 0.0
        xp[t], Pp[t] = x, P
        if m.xy is not None and used[t]:
            xn, Pn, ll, dd = _update(x, P, m.xy, m.cov)
            if online_gate:
                d2[t] = dd
            if online_gate and t and dd > GATE_CHI2:
                used[t] = False
            else:
                x, P = xn, Pn
                ev += ll
        xf[t], Pf[t] = x, P
    xs = Ps = None
    if smooth:
        xs, Ps = xf.copy(), Pf.copy()
        for t in range(T - 2, -1, -1):
            Pn = Pf[t] + Q[t + 1]
            C = Pf[t] @ np.linalg.inv(Pn)
            xs[t] = xf[t] + C @ (xs[t + 1] - (xf[t] + disp[t + 1]))
            Ps[t] = Pf[t] + C @ (Ps[t + 1] - Pn) @ C.T
    return xf, Pf, xs, Ps, ev, used, d2


def _leave_one_out_d2(x, P, z, R) -> float:
    """chi² of a used measurement ``(z, R)`` against the posterior without it (``x, P`` include it)."""
    Pi = np.linalg.inv(P) - np.linalg.inv(R)
    ev = np.linalg.eigvalsh(Pi)
    if ev.min() <= 1e-12:  # the measurement is (nearly) all the frame has: no rest to disagree with
        return 0.0
    Pc = np.linalg.inv(Pi)
    xc = Pc @ (np.linalg.inv(P) @ x - np.linalg.inv(R) @ z)
    r = z - xc
    return float(r @ np.linalg.inv(Pc + R) @ r)


def kalman_chain(meas: list[Measurement], disp: np.ndarray, Q: np.ndarray, *, smooth: bool = True,
                 gate: bool = True, max_drops: int | None = None) -> ChainOutput:
    """Forward Kalman filter (online, gated causally against its prediction) and RTS smoother
    (gated by each frame's leave-one-out chi², dropping the worst until none is beyond
    :data:`GATE_CHI2`).  ``disp[t]``, ``Q[t]``: the motion into frame t (row 0 ignored)."""
    T = len(meas)
    use = np.array([m.xy is not None for m in meas])
    xf, Pf, _, _, ev_f, used_f, d2_f = _run(meas, disp, Q, use, smooth=False, online_gate=gate)
    if not smooth:
        return ChainOutput(xf, Pf, None, None, ev_f, used_f, d2_f)
    drops = 0
    limit = T if max_drops is None else max_drops
    while True:
        _, _, xs, Ps, ev, _, _ = _run(meas, disp, Q, use, smooth=True)
        d2 = np.full(T, np.nan)
        for t, m in enumerate(meas):
            if m.xy is None:
                continue
            if use[t]:
                d2[t] = _leave_one_out_d2(xs[t], Ps[t], m.xy, m.cov)
            else:  # dropped: the smoothed estimate is already the rest of the track's
                r = m.xy - xs[t]
                d2[t] = float(r @ np.linalg.inv(Ps[t] + m.cov) @ r)
        if not gate or drops >= limit or not np.any(d2[use] > GATE_CHI2):
            break
        worst = int(np.nanargmax(np.where(use, d2, -np.inf)))
        use[worst] = False
        drops += 1
    return ChainOutput(xf, Pf, xs, Ps, ev, use, d2)


def fit_odometry(meas: list[Measurement], odom_xy: np.ndarray, has_odom: np.ndarray, theta0_deg: float,
                 base_disp: np.ndarray, base_Q: np.ndarray, params: MotionParams, *, theta_range_deg: float = 4.0,
                 theta_step_deg: float = 0.25, scales: np.ndarray | None = None, scale_sigma: float = 0.01,
                 heading_sigma_deg: float = 1.0) -> tuple[float, float, float]:
    """``(theta_deg, scale, log evidence)``: the odometry's yaw offset and scale maximising the
    chain's evidence (the forward filter, no gating) over a fine grid around ``theta0_deg``.
    Steps without odometry on both ends keep ``base_disp``/``base_Q``."""
    from .motion import rotate_cw

    if scales is None:
        scales = np.round(np.arange(0.94, 1.0601, 0.005), 4)
    best = (theta0_deg, 1.0, -math.inf)
    T = len(meas)
    use = np.array([m.xy is not None for m in meas])
    dod = np.zeros((T, 2))
    both = np.zeros(T, bool)
    for t in range(1, T):
        if has_odom[t] and has_odom[t - 1]:
            dod[t], both[t] = odom_xy[t] - odom_xy[t - 1], True
    for dth in np.arange(-theta_range_deg, theta_range_deg + 1e-9, theta_step_deg):
        rot = rotate_cw(dod, theta0_deg + dth)
        for sc in scales:
            disp, Q = base_disp.copy(), base_Q.copy()
            for t in np.flatnonzero(both):
                disp[t] = sc * rot[t]
                st = Step(disp[t], 0.0, 0.0, 0.0, "odometry")
                Q[t] = motion_noise(st, params, scale_sigma, heading_sigma_deg)
            ev = _run(meas, disp, Q, use, smooth=False)[4]
            if ev > best[2]:
                best = (float(theta0_deg + dth), float(sc), float(ev))
    return best


def radius68_m(cov, mass: float = 0.68) -> float:
    """Radius of the circle about the mean holding ``mass`` of a 2-D Gaussian ``cov``: with
    ``x = sqrt(l1) rho cos(psi), y = sqrt(l2) rho sin(psi)`` (``psi`` uniform, ``rho`` Rayleigh)
    the mass is the mean over ``psi`` of ``1 - exp(-r² / 2 h(psi))``, ``h = l1 cos² + l2 sin²``
    (720 angles, bisection)."""
    lam = np.clip(np.linalg.eigvalsh(np.asarray(cov, float)), 0.0, None)
    psi = (np.arange(720) + 0.5) * (2 * math.pi / 720)
    h = np.maximum(lam[0] * np.cos(psi) ** 2 + lam[1] * np.sin(psi) ** 2, 1e-300)
    lo, hi = 0.0, 10.0 * math.sqrt(max(float(lam[1]), 1e-300))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        p = float(np.mean(1.0 - np.exp(-0.5 * mid * mid / h)))
        lo, hi = (mid, hi) if p < mass else (lo, mid)
    return 0.5 * (lo + hi)
