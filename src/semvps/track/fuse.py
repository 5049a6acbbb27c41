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
* the **motion** between frames is the odometry's displacement (the grid filter's fitted scale
  and yaw offset), whose scale and yaw offset are *states* of the chain (a prior of the motion
  model's scale and heading sigmas around the fit; the yaw offset drifts as a random walk), so
  their uncertainty is carried, not frozen; without odometry the grid filter's random walk /
  constant velocity;
* **gating**: a frame whose vision measurement disagrees with the rest of the track (its
  leave-one-out prediction) by more than :data:`GATE_CHI2` (chi², 2 dof) is dropped from the
  chain; its estimate falls back to its own answer when that answer is ``ok``: a track is never
  pulled off a good frame by a motion model that disagrees with it beyond their accuracies;
  below the gate the smoother down-weights a frame by its chi² (:data:`ROBUST_D2`).

The 68 % radius is that of the fused Gaussian (:func:`radius68_m`), its covariance scaled by
:data:`COVARIANCE_SCALE` (the sequence study's calibration, see ``docs/evaluation.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .filter import FrameObservation
from .motion import MotionParams, Step

__all__ = ["FUSE_TEMPERATURE", "WINDOW_M", "GATE_CHI2", "ROBUST_D2", "COVARIANCE_SCALE", "Measurement", "ChainOutput",
           "vision_measurement", "motion_noise", "kalman_chain", "odometry_jacobians", "radius68_m"]

#: Temperature of a frame's own likelihood in its vision measurement.  It was the single-photo
#: posterior's (semvps.uncertainty.DEFAULT_TEMPERATURE, 16 then 24 since 2026-12-23); kept at 16:
#: on the street walk, seed 0, 24 gave a smoothed mean of 0.78 m against 0.53 m at 16
#: (seed 1: 0.49 against 0.50), see the issue 23 note.
FUSE_TEMPERATURE = 16.0
#: A frame's measurement is taken from its candidates within this of the grid filter's estimate.
WINDOW_M = 6.0
#: A direction whose weighted variance is at least this share of the candidates' own spread
#: along it is uninformative (the likelihood is flat up to the searched region's rim).
FLAT_SHARE = 0.5
UNINFORMATIVE_VAR_M2 = 1.0e4
#: chi² (2 dof) beyond which a frame and the rest of its track disagree (99.7 %).
GATE_CHI2 = 11.6
#: The smoother down-weights a frame whose chi² against the rest of the track is above this by
#: ``chi² / ROBUST_D2`` (its errors have heavier tails than a Gaussian: a model is not the reality).
ROBUST_D2 = 2.0
#: The fused covariance is scaled by this before its 68 % radius is reported: fitted on the
#: sequence study (seeds 0, 1; pooled over its frames) so that the radius holds the truth 68 %
#: of the time.  Refit 2026-12-23 (both grids in canyons; street, alley, burst and both drives on
#: seeds 0 and 1, 128 frames; the radius scales exactly with the square root): 0.5 gave 86 %
#: online / 87 % smoothed, 0.3 74 / 77 %, 0.25 73 / 72 % (seed 0: 67 / 70 %, seed 1: 80 / 73 %),
#: 0.2 70 / 70 %.  Per case it still spreads: street walk 53 %, alley walk 90 % at 0.25.
COVARIANCE_SCALE = 0.25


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
    #: the odometry's scale and yaw-offset corrections (relative, rad) and their sds, from the
    #: smoother (all frames; the yaw offset's at the first frame) or the filter's last frame
    scale_correction: float = 0.0
    scale_sd: float = 0.0
    yaw_offset_correction_deg: float = 0.0
    yaw_offset_sd_deg: float = 0.0


_H = np.hstack([np.eye(2), np.zeros((2, 2))])


def _update(x, P, z, R):
    """Kalman update of the 4-D state by a position measurement ``(z, R)``."""
    S = P[:2, :2] + R
    Si = np.linalg.inv(S)
    r = z - x[:2]
    K = P[:, :2] @ Si
    d2 = float(r @ Si @ r)
    ll = -0.5 * (d2 + math.log(max(np.linalg.det(S), 1e-300)) + 2.0 * math.log(2.0 * math.pi))
    return x + K @ r, P - K @ P[:2, :], ll, d2


def _transition(J: np.ndarray) -> np.ndarray:
    F = np.eye(4)
    F[:2, 2:] = J
    return F


def _run(meas: list[Measurement], disp: np.ndarray, Q: np.ndarray, use: np.ndarray, smooth: bool, J: np.ndarray,
         P0: np.ndarray, online_gate: bool = False, robust_d2: float | None = None):
    """Forward filter (and RTS smoother) of the state ``(x, y, d_scale, d_yaw_offset_rad)``."""
    T = len(meas)
    xf, Pf = np.zeros((T, 4)), np.zeros((T, 4, 4))
    d2 = np.full(T, np.nan)
    used = use.copy()
    ev = 0.0
    x, P = np.zeros(4), P0.copy()
    for t, m in enumerate(meas):
        if t:
            F = _transition(J[t])
            x, P = F @ x + np.concatenate([disp[t], [0.0, 0.0]]), F @ P @ F.T + Q[t]
        if m.gnss_xy is not None:
            x, P, ll, _ = _update(x, P, m.gnss_xy, np.eye(2) * m.gnss_var_m2)
            ev += ll if t else 0.0  # the first fix against the diffuse start: the same for every motion
        if m.xy is not None and used[t]:
            xn, Pn, ll, dd = _update(x, P, m.xy, m.cov)
            if online_gate:
                d2[t] = dd
            if online_gate and t and dd > GATE_CHI2:
                used[t] = False
            else:
                if online_gate and robust_d2 is not None and t and dd > robust_d2:  # down-weighted (ROBUST_D2)
                    xn, Pn, ll, _ = _update(x, P, m.xy, m.cov * (dd / robust_d2))
                x, P = xn, Pn
                ev += ll
        xf[t], Pf[t] = x, 0.5 * (P + P.T)
    xs = Ps = None
    if smooth:
        xs, Ps = xf.copy(), Pf.copy()
        for t in range(T - 2, -1, -1):
            F = _transition(J[t + 1])
            Pn = F @ Pf[t] @ F.T + Q[t + 1]
            C = Pf[t] @ F.T @ np.linalg.inv(Pn)
            xs[t] = xf[t] + C @ (xs[t + 1] - (F @ xf[t] + np.concatenate([disp[t + 1], [0.0, 0.0]])))
            Ps[t] = Pf[t] + C @ (Ps[t + 1] - Pn) @ C.T
            Ps[t] = 0.5 * (Ps[t] + Ps[t].T)
    return xf, Pf, xs, Ps, ev, used, d2


def _leave_one_out_d2(x, P, z, R) -> float:
    """chi² of a used measurement ``(z, R)`` against the posterior without it (``x, P``: the
    position marginal, which includes it)."""
    Pi = np.linalg.inv(P) - np.linalg.inv(R)
    ev = np.linalg.eigvalsh(Pi)
    if ev.min() <= 1e-12:  # the measurement is (nearly) all the frame has: no rest to disagree with
        return 0.0
    Pc = np.linalg.inv(Pi)
    xc = Pc @ (np.linalg.inv(P) @ x - np.linalg.inv(R) @ z)
    r = z - xc
    return float(r @ np.linalg.inv(Pc + R) @ r)


def kalman_chain(meas: list[Measurement], disp: np.ndarray, Q: np.ndarray, *, smooth: bool = True,
                 gate: bool = True, max_drops: int | None = None, scale_jacobian: np.ndarray | None = None,
                 yaw_jacobian: np.ndarray | None = None, scale_sd: float = 0.0, yaw_offset_sd_deg: float = 0.0,
                 yaw_drift_deg: float = 0.0, robust_d2: float | None = None) -> ChainOutput:
    """Forward Kalman filter (online, gated causally against its prediction) and RTS smoother
    (gated by each frame's leave-one-out chi², dropping the worst until none is beyond
    :data:`GATE_CHI2`).  ``disp[t]``, ``Q[t]`` (2x2): the motion into frame t (row 0 ignored).

    The odometry's scale and yaw offset are states too (constant; the yaw offset a random walk
    of ``yaw_drift_deg`` per step): the step into frame t is ``disp[t] + scale_jacobian[t] * ds
    + yaw_jacobian[t] * dtheta_rad`` (:func:`odometry_jacobians`) with priors of ``scale_sd``
    and ``yaw_offset_sd_deg`` -- so the smoother's covariance carries their uncertainty, and a
    straight drive's along-street position is not bent by a scale fitted on noisy frames."""
    T = len(meas)
    J = np.zeros((T, 2, 2))
    if scale_jacobian is not None:
        J[:, :, 0] = scale_jacobian
    if yaw_jacobian is not None:
        J[:, :, 1] = yaw_jacobian
    Q4 = np.zeros((T, 4, 4))
    Q4[:, :2, :2] = Q
    Q4[1:, 3, 3] = math.radians(yaw_drift_deg) ** 2
    P0 = np.diag([1e8, 1e8, max(scale_sd, 1e-9) ** 2, max(math.radians(yaw_offset_sd_deg), 1e-9) ** 2])
    use = np.array([m.xy is not None for m in meas])
    xf, Pf, _, _, ev_f, used_f, d2_f = _run(meas, disp, Q4, use, False, J, P0, online_gate=gate, robust_d2=robust_d2)
    if not smooth:
        return ChainOutput(xf[:, :2], Pf[:, :2, :2], None, None, ev_f, used_f, d2_f, float(xf[-1, 2]),
                           math.sqrt(Pf[-1, 2, 2]), math.degrees(xf[-1, 3]), math.degrees(math.sqrt(Pf[-1, 3, 3])))
    drops = 0
    limit = T if max_drops is None else max_drops
    while True:
        _, _, xs, Ps, ev, _, _ = _run(meas, disp, Q4, use, True, J, P0)
        d2 = np.full(T, np.nan)
        for t, m in enumerate(meas):
            if m.xy is None:
                continue
            if use[t]:
                d2[t] = _leave_one_out_d2(xs[t, :2], Ps[t, :2, :2], m.xy, m.cov)
            else:  # dropped: the smoothed estimate is already the rest of the track's
                r = m.xy - xs[t, :2]
                d2[t] = float(r @ np.linalg.inv(Ps[t, :2, :2] + m.cov) @ r)
        if not gate or drops >= limit or not np.any(d2[use] > GATE_CHI2):
            break
        worst = int(np.nanargmax(np.where(use, d2, -np.inf)))
        use[worst] = False
        drops += 1
    if robust_d2 is not None and gate:
        # heavy tails (a model is not the reality): a frame beyond robust_d2 of the rest is
        # down-weighted by d2 / robust_d2 (Huber-like reweighting, a few passes)
        meas = list(meas)
        for _ in range(3):
            w = np.where(use & (d2 > robust_d2), d2 / robust_d2, 1.0)
            if not np.any(w > 1.0):
                break
            meas = [Measurement(m.xy, None if m.cov is None else m.cov * w[t], m.gnss_xy, m.gnss_var_m2, m.source)
                    for t, m in enumerate(meas)]
            _, _, xs, Ps, ev, _, _ = _run(meas, disp, Q4, use, True, J, P0)
            for t in np.flatnonzero(use):
                d2[t] = _leave_one_out_d2(xs[t, :2], Ps[t, :2, :2], meas[t].xy, meas[t].cov)
    return ChainOutput(xf[:, :2], Pf[:, :2, :2], xs[:, :2], Ps[:, :2, :2], ev, use, d2, float(xs[0, 2]),
                       math.sqrt(Ps[0, 2, 2]), math.degrees(xs[0, 3]), math.degrees(math.sqrt(Ps[0, 3, 3])))


def odometry_jacobians(disp: np.ndarray, is_odometry: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d disp / d scale_rel, d disp / d theta_rad)`` per step: the step ``s R(theta) o`` grows by
    ``disp * ds`` (a relative scale change) and turns clockwise by ``(disp_y, -disp_x) * dtheta``;
    zero where the step is not the odometry's."""
    d = np.asarray(disp, float) * np.asarray(is_odometry, bool)[:, None]
    return d.copy(), np.column_stack([d[:, 1], -d[:, 0]])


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
