"""Motion between two frames: odometry/VIO (unknown yaw offset, scale, drift) or a
pedestrian/vehicle random walk from the timestamps, as a Gaussian on the displacement and
on the yaw change.

Odometry: the world displacement is ``scale * R(theta) @ (odom_xy_t - odom_xy_s)`` with
``theta`` the odometry frame's yaw offset to grid north (see :mod:`semvps.track.frames`)
and ``R(theta)`` the clockwise rotation (yaw convention).  ``theta`` is estimated from the
per-frame yaws (``theta_t = yaw_t - odom_yaw_t``, a robust circular mean) and refined,
with the scale, by the filter's evidence (:func:`semvps.track.filter.fit_odometry`).
The yaw change is ``odom_yaw_t - odom_yaw_s`` (VIO yaw drifts slowly: a few tenths of a
degree per step).  Without odometry the displacement is 0 with a sigma from the speed
limit (pedestrian 2 m/s, vehicle 15 m/s) and the yaw change is the IMU yaw difference
(a constant compass bias cancels).  Given the recent estimates (:func:`velocity_from`), the
displacement is their constant velocity times dt (a walker keeps walking: with a zero mean
the estimate lags a 1.5 m/s walk by several metres when each frame's likelihood is broad);
the sigma stays the speed limit's, so a stop or a turn is still inside the prediction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frames import wrap_deg
from .frames import Frame

__all__ = ["MotionParams", "MAX_SPEED_M_S", "Step", "rotate_cw", "step_between", "velocity_from", "velocity_point",
           "yaw_offset_from_pairs"]

#: The constant-velocity model looks this far back (s) over at most this many estimates.
VELOCITY_WINDOW_S = 5.0
VELOCITY_MAX_ESTIMATES = 3

#: Speed limits of the motion models (m/s); the random walk's per-axis sigma is half of
#: ``max_speed * dt`` so that ~95 % of the steps stay below the limit.
MAX_SPEED_M_S = {"pedestrian": 2.0, "vehicle": 15.0}


@dataclass(frozen=True)
class MotionParams:
    """Noise of the motion model (per step, per axis)."""

    mode: str = "pedestrian"  # pedestrian | vehicle (used without odometry)
    odom_sigma_m: float = 0.3  # odometry position noise per step (+ the grid's own quantisation)
    odom_scale_sigma: float = 0.03  # relative scale error of the odometry
    odom_heading_sigma_deg: float = 2.0  # uncertainty of the yaw offset theta (drift)
    odom_yaw_sigma_deg: float = 1.5  # per-step yaw change noise with odometry
    imu_yaw_sigma_deg: float = 4.0  # per-step yaw change noise from IMU yaw differences
    free_yaw_sigma_deg: float = 45.0  # per-step yaw change without odometry nor IMU yaw
    min_sigma_m: float = 0.3
    kidnap: float = 1e-3  # share of the prediction spread uniformly (recovers from a lost track)

    def __post_init__(self) -> None:
        if self.mode not in MAX_SPEED_M_S:
            raise ValueError(f"motion mode must be one of {', '.join(MAX_SPEED_M_S)}, got {self.mode!r}")


@dataclass(frozen=True)
class Step:
    """The predicted motion from frame s to frame t (world frame, given theta and scale)."""

    displacement_m: np.ndarray  # (2,) east, north
    sigma_m: float  # per-axis
    yaw_change_deg: float
    yaw_sigma_deg: float
    source: str  # odometry | imu | random-walk


def rotate_cw(xy: np.ndarray, theta_deg: float) -> np.ndarray:
    """Rotate (x, y) clockwise by ``theta_deg`` (azimuth a -> a + theta)."""
    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    x, y = np.asarray(xy, dtype=float)[..., 0], np.asarray(xy, dtype=float)[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


#: A frame's own answer stands for it in the velocity fit when it says ``ok`` and lies within
#: this of the filter's estimate (it follows a stop or a turn at once; the filter's estimate,
#: fed back, would keep the old velocity going); else the filter's estimate does.
VELOCITY_ANSWER_GATE_M = 8.0


def velocity_point(filtered_xy, answer_xy=None, answer_status: str | None = None) -> np.ndarray:
    """The position a frame contributes to :func:`velocity_from` (see :data:`VELOCITY_ANSWER_GATE_M`)."""
    f = np.asarray(filtered_xy, float)[:2]
    if answer_xy is not None and answer_status == "ok":
        a = np.asarray(answer_xy, float)[:2]
        if float(np.hypot(*(a - f))) <= VELOCITY_ANSWER_GATE_M:
            return a
    return f


def velocity_from(history, t_s: float, mode: str = "pedestrian") -> np.ndarray | None:
    """Least-squares constant velocity (east, north m/s) of the recent estimates ``history`` =
    [(t_s, (x, y)), ...] (the last :data:`VELOCITY_MAX_ESTIMATES` within
    :data:`VELOCITY_WINDOW_S` before ``t_s``), its speed clamped to the mode's limit; None
    with fewer than two or a time span under 0.2 s."""
    h = [(float(t), np.asarray(xy, float)[:2]) for t, xy in history if t_s - VELOCITY_WINDOW_S <= float(t) <= t_s]
    h = h[-VELOCITY_MAX_ESTIMATES:]
    if len(h) < 2:
        return None
    t = np.array([x[0] for x in h])
    if t.max() - t.min() < 0.2:
        return None
    xy = np.stack([x[1] for x in h])
    tc = t - t.mean()
    v = (tc[:, None] * (xy - xy.mean(axis=0))).sum(axis=0) / float((tc**2).sum())
    speed = float(np.hypot(*v))
    vmax = MAX_SPEED_M_S[mode]
    return v * (vmax / speed) if speed > vmax else v


def step_between(a: Frame, b: Frame, params: MotionParams, theta_deg: float | None, scale: float = 1.0,
                 velocity_m_s=None) -> Step:
    """The motion model from frame ``a`` to frame ``b`` (``theta_deg`` None: odometry unusable;
    ``velocity_m_s``: the recent estimates' velocity, used without odometry)."""
    dt = max(0.0, b.t_s - a.t_s)
    if a.odom is not None and b.odom is not None and theta_deg is not None:
        d_odom = np.array([b.odom[0] - a.odom[0], b.odom[1] - a.odom[1]])
        d = scale * rotate_cw(d_odom, theta_deg)
        n = float(np.hypot(*d))
        sig = math.sqrt(params.odom_sigma_m**2 + (params.odom_scale_sigma * n) ** 2
                        + (math.radians(params.odom_heading_sigma_deg) * n) ** 2 + params.min_sigma_m**2)
        return Step(d, sig, float(wrap_deg(b.odom[3] - a.odom[3])), params.odom_yaw_sigma_deg, "odometry")
    vmax = MAX_SPEED_M_S[params.mode]
    sig = math.hypot(0.5 * vmax * dt, params.min_sigma_m)
    d = np.zeros(2) if velocity_m_s is None else np.asarray(velocity_m_s, float).reshape(2) * dt
    if a.yaw_deg is not None and b.yaw_deg is not None:
        return Step(d, sig, float(wrap_deg(b.yaw_deg - a.yaw_deg)), params.imu_yaw_sigma_deg, "imu")
    return Step(d, sig, 0.0, params.free_yaw_sigma_deg, "random-walk")


def yaw_offset_from_pairs(world_yaw_deg, odom_yaw_deg, weights=None, window_deg: float = 8.0) -> float | None:
    """Robust circular mean of ``world_yaw - odom_yaw``: the densest ``window_deg`` cluster's mean
    (a wrong single-frame yaw is an outlier, not a bias).  None without pairs."""
    d = np.asarray(wrap_deg(np.asarray(world_yaw_deg, float) - np.asarray(odom_yaw_deg, float)), dtype=float)
    if d.size == 0:
        return None
    w = np.ones_like(d) if weights is None else np.asarray(weights, float)
    near = np.abs(wrap_deg(d[:, None] - d[None, :])) <= window_deg
    k = int(np.argmax((near * w[None, :]).sum(axis=1)))
    m = near[k]
    z = np.sum(w[m] * np.exp(1j * np.radians(d[m])))
    return float(np.degrees(np.angle(z)))
