"""The continuous fusion of a track (:mod:`semvps.track.fuse`) applied to what
:func:`semvps.track.run.observe` and the grid smoother left: the chain of frames (observed
ones and those whose search failed), each frame's measurements, the Kalman filter (online)
and RTS smoother (smoothed), and each frame's reported estimate and status."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..frames import wrap_deg
from ..uncertainty import OK_MAX_YAW_ACCURACY_DEG, status_rule
from .filter import FrameObservation
from .fuse import FUSE_TEMPERATURE, GATE_CHI2, WINDOW_M, Measurement, kalman_chain, motion_noise, odometry_jacobians, \
    radius68_m, vision_measurement
from .motion import step_between

if TYPE_CHECKING:
    from .run import TrackOptions, _TrackState

__all__ = ["fuse_track", "fuse_chain", "frame_answer", "frame_measurement", "fused_estimate"]


def _grid_estimate(state: _TrackState, o: FrameObservation, which: str) -> dict:
    """The grid filter's estimate of a frame (``online``: as the run made it; ``smoothed``)."""
    return o.extras["grid_online"] if which == "online" else state.outs[o.frame_index].smoothed


def frame_answer(single) -> dict | None:
    """What the fusion reads of a frame's own answer (its LocalizationResult), as plain values:
    ``position_local_m``, ``yaw_deg``, ``status``, ``horizontal_accuracy_m``, ``disagreement``
    (None: no answer).  Plain, so the service's sessions can keep it (and store it in Redis)."""
    if single is None:
        return None
    unc = getattr(single, "uncertainty", None)
    return {"position_local_m": [float(v) for v in single.pose.position_m], "yaw_deg": float(single.pose.yaw_deg),
            "status": str(single.status), "disagreement": float(single.disagreement),
            "horizontal_accuracy_m": float("nan") if unc is None else float(unc.horizontal_accuracy_m)}


def frame_measurement(o: FrameObservation, grid: dict, answer: dict | None, temperature: float = FUSE_TEMPERATURE) -> Measurement:
    """A frame's vision measurement (its own likelihood around its grid estimate ``grid``,
    centred on its answer when that is ``ok``) and its GNSS fix (``o.extras``: gnss_xy, gnss_sigma_m)."""
    ok = answer is not None and answer["status"] == "ok"
    vm = vision_measurement(o, grid["position_local_m"], refined_xy=None if answer is None else answer["position_local_m"],
                            refined_ok=ok, temperature=temperature)
    g, gs = o.extras.get("gnss_xy"), o.extras.get("gnss_sigma_m")
    return Measurement(None if vm is None else vm[0], None if vm is None else vm[1],
                       None if gs is None else np.asarray(g, float), None if gs is None else float(gs) ** 2,
                       "none" if vm is None else vm[2])


def _measurements(state: _TrackState, which: str, temperature: float = FUSE_TEMPERATURE) -> list[Measurement]:
    """Each observed frame's vision measurement (around its grid estimate ``which``) and GNSS fix."""
    return [frame_measurement(o, _grid_estimate(state, o, which), frame_answer(state.outs[o.frame_index].single), temperature)
            for o in state.obs]


def _chain_motion(steps: list, opt: TrackOptions) -> tuple[np.ndarray, np.ndarray]:
    T = len(steps)
    disp, Q = np.zeros((T, 2)), np.zeros((T, 2, 2))
    for t in range(1, T):
        s = steps[t]
        disp[t] = np.asarray(s.displacement_m, float)
        Q[t] = motion_noise(s, opt.motion, opt.fused_scale_sigma, 0.0)  # the yaw offset's drift is a state
    return disp, Q


def _odometry_states(steps: list, opt: TrackOptions) -> dict:
    """The chain's odometry scale / yaw-offset states: their Jacobians and priors (kalman_chain)."""
    T = len(steps)
    disp = np.array([[0.0, 0.0] if s is None else np.asarray(s.displacement_m, float) for s in steps]).reshape(T, 2)
    is_odo = np.array([s is not None and s.source == "odometry" for s in steps])
    if not is_odo.any():
        return {}
    js, jy = odometry_jacobians(disp, is_odo)
    return {"scale_jacobian": js, "yaw_jacobian": jy, "scale_sd": opt.motion.odom_scale_sigma,
            "yaw_offset_sd_deg": opt.motion.odom_heading_sigma_deg, "yaw_drift_deg": opt.fused_heading_sigma_deg}


def fuse_chain(meas: list[Measurement], steps: list, opt: TrackOptions, *, smooth: bool):
    """:func:`~.fuse.kalman_chain` over a chain of frames' measurements and the motion steps into
    them (``steps[0]`` ignored): the motion noise, the odometry's scale / yaw-offset states and
    the robust weighting as ``opt`` says.  Shared by :func:`fuse_track` and the service's sessions."""
    steps = [None] + list(steps[1:])
    disp, Q = _chain_motion(steps, opt)
    return kalman_chain(meas, disp, Q, smooth=smooth, robust_d2=opt.robust_d2, **_odometry_states(steps, opt))


def _chain(state: _TrackState, obs_steps: list, theta: float | None, scale: float, opt: TrackOptions):
    """The fusion's chain: the observed frames and the unobserved ones (their search failed; the
    motion model and the GNSS still place them), in input order, with the step into each."""
    ents = [(o.frame_index, k) for k, o in enumerate(state.obs)] + [(u[0], u) for u in state.unobserved]
    ents.sort(key=lambda e: e[0])
    frame_of = {f.index: f for f in state.frames} if state.frames else {f.index: f for f in state.obs_frames}
    steps, prev = [], None
    for fi, e in ents:
        if prev is None:
            steps.append(None)
        elif isinstance(e, int) and isinstance(prev[1], int) and prev[1] == e - 1:
            steps.append(obs_steps[e])  # consecutive observed frames: the step the filter used
        else:
            steps.append(step_between(frame_of[prev[0]], frame_of[fi], opt.motion, theta, scale, None))
        prev = (fi, e)
    return ents, steps


def _chain_measurements(state: _TrackState, ents, which: str, temperature: float) -> list[Measurement]:
    obs_m = _measurements(state, which, temperature)
    return [obs_m[e] if isinstance(e, int) else Measurement(None, None, None if e[2] is None else e[1][:2],
                                                               None if e[2] is None else float(e[2]) ** 2)
            for _, e in ents]


def fuse_track(state: _TrackState, opt: TrackOptions, steps: list, fit: dict, *, online: bool) -> dict:
    """The continuous fusion (:mod:`semvps.track.fuse`): the online estimates from the forward
    filter on the steps the run predicted with, the smoothed ones from the RTS smoother on the
    grid smoother's odometry fit, the odometry's scale and yaw offset states of the chain."""
    obs, outs = state.obs, state.outs
    info: dict = {"temperature": opt.fuse_temperature, "window_m": WINDOW_M, "gate_chi2": GATE_CHI2, "robust_d2": opt.robust_d2,
                  "covariance_scale": opt.covariance_scale, "unobserved_frames": len(state.unobserved)}
    run_steps = [None] + list(state.steps[1:])
    ents, ch_steps = _chain(state, run_steps, state.theta, 1.0, opt)
    m_on = _chain_measurements(state, ents, "online", opt.fuse_temperature)
    ch = fuse_chain(m_on, ch_steps, opt, smooth=False)
    for t, (fi, e) in enumerate(ents):
        fo = outs[fi]
        grid = obs[e].extras["grid_online"] if isinstance(e, int) else None
        fo.online = fused_estimate(grid, frame_answer(fo.single), m_on[t], ch.filtered_xy[t], ch.filtered_cov[t], bool(ch.used[t]),
                                opt, state.ok_max_accuracy_m, _unobserved_yaw(state, ents, t, "online"), e,
                                ok_max_yaw_accuracy_deg=state.ok_max_yaw_accuracy_deg)
        if online or not isinstance(e, int):
            fo.status, fo.reason = fo.online["status"], fo.online["reason"]
    info["online_dropped"] = int(sum(1 for m, u in zip(m_on, ch.used) if m.xy is not None and not u))
    if online:
        return info
    ents, ch_steps = _chain(state, steps, fit.get("yaw_offset_deg"), float(fit.get("scale") or 1.0), opt)
    m_sm = _chain_measurements(state, ents, "smoothed", opt.fuse_temperature)
    ch = fuse_chain(m_sm, ch_steps, opt, smooth=True)
    if fit.get("used") and fit.get("scale") is not None:
        fit["grid"] = {"yaw_offset_deg": fit["yaw_offset_deg"], "scale": fit["scale"]}
        fit["scale"] = float(fit["scale"] * (1.0 + ch.scale_correction))
        fit["yaw_offset_deg"] = float(wrap_deg(fit["yaw_offset_deg"] + ch.yaw_offset_correction_deg))
        fit["scale_sd"], fit["yaw_offset_sd_deg"] = ch.scale_sd, ch.yaw_offset_sd_deg
    for t, (fi, e) in enumerate(ents):
        fo = outs[fi]
        fo.smoothed = fused_estimate(fo.smoothed if isinstance(e, int) else None, frame_answer(fo.single), m_sm[t], ch.smoothed_xy[t],
                                  ch.smoothed_cov[t], bool(ch.used[t]), opt, state.ok_max_accuracy_m,
                                  _unobserved_yaw(state, ents, t, "smoothed"), e, ok_max_yaw_accuracy_deg=state.ok_max_yaw_accuracy_deg)
        fo.status, fo.reason = fo.smoothed["status"], fo.smoothed["reason"]
    info["smoothed_dropped"] = int(sum(1 for m, u in zip(m_sm, ch.used) if m.xy is not None and not u))
    info["sources"] = {k: sum(1 for m in m_sm if m.source == k) for k in ("refined", "grid", "none")}
    return info


def _unobserved_yaw(state: _TrackState, ents, t: int, which: str) -> float | None:
    """An unobserved frame's yaw: the nearest observed frame's estimate moved by the odometry's
    yaw change, else the frame's own IMU yaw (None: neither)."""
    fi, e = ents[t]
    if isinstance(e, int):
        return None
    frame_of = {f.index: f for f in state.frames}
    f = frame_of[fi]
    order = sorted((abs(ents[k][0] - fi), k) for k in range(len(ents)) if isinstance(ents[k][1], int))
    for _, k in order:
        g = frame_of[ents[k][0]]
        est = getattr(state.outs[ents[k][0]], which)
        if est is not None and f.odom is not None and g.odom is not None:
            return float(wrap_deg(est["yaw_deg"] + f.odom[3] - g.odom[3]))
    return f.yaw_deg


def fused_estimate(grid: dict | None, answer: dict | None, m: Measurement, xy, cov, used: bool, opt: TrackOptions,
                   ok_max_accuracy_m: float, yaw_deg: float | None = None, entry=None, *,
                   ok_max_yaw_accuracy_deg: float | None = OK_MAX_YAW_ACCURACY_DEG) -> dict | None:
    """A frame's reported estimate (``answer``: :func:`frame_answer` of its own result): the fused
    Gaussian's mean and 68 % radius, its status by
    :func:`semvps.uncertainty.status_rule` (the fused 68 % radius against ``ok_max_accuracy_m``,
    the grid's yaw accuracy against ``ok_max_yaw_accuracy_deg``: the fusion moves the position
    only); the frame's own answer where the track disagreed with
    it (its vision measurement gated out) and that answer is ``ok``.  An unobserved frame
    (``grid`` None: its search failed) gets the chain's estimate, at best ``low_confidence``."""
    if grid is None:
        if yaw_deg is None or entry is None:
            return None
        c = np.asarray(cov, float) * opt.covariance_scale
        return {"position_local_m": [float(xy[0]), float(xy[1]), float(entry[1][2])], "yaw_deg": float(yaw_deg),
                "refined": False, "horizontal_accuracy_m": float(radius68_m(c)), "yaw_accuracy_deg": float("nan"),
                "status": "low_confidence", "second_mode_share": None, "second_mode_distance_m": None,
                "second_mode_position_local_m": None, "fused": "kalman-unobserved",
                "reason": "no answer of its own: placed by the motion model, its neighbours and the GNSS",
                "covariance_m2": [[float(v) for v in row] for row in c]}
    out = dict(grid)
    out["grid"] = {"position_local_m": grid["position_local_m"], "horizontal_accuracy_m": grid["horizontal_accuracy_m"]}
    if m.xy is not None and not used and answer is not None and answer["status"] == "ok":
        out.update(position_local_m=list(answer["position_local_m"]), yaw_deg=float(answer["yaw_deg"]), fused="single",
                   horizontal_accuracy_m=float(answer["horizontal_accuracy_m"]), status=answer["status"],
                   reason="the track disagrees with this frame beyond their accuracies: the frame's own answer",
                   covariance_m2=None)
        return out
    z = float(answer["position_local_m"][2]) if (answer is not None and m.source == "refined") else float(grid["position_local_m"][2])
    c = np.asarray(cov, float) * opt.covariance_scale
    r = radius68_m(c)
    # the grid's second mode counts as the single photo's does: only beyond the ok radius, here
    # from the fused position (a mode that near keeps the promise whichever is the truth)
    mode_xy = grid.get("second_mode_position_local_m")
    mode_d = None if mode_xy is None else float(np.hypot(float(mode_xy[0]) - float(xy[0]), float(mode_xy[1]) - float(xy[1])))
    status, reason = status_rule(has_candidates=True, valid_pixels=1,
                                 disagreement=None if answer is None else float(answer["disagreement"]),
                                 second_mode_share=grid.get("second_mode_share"), horizontal_accuracy_m=r,
                                 ok_max_accuracy_m=ok_max_accuracy_m, second_mode_distance_m=mode_d,
                                 yaw_accuracy_deg=grid.get("yaw_accuracy_deg"), ok_max_yaw_accuracy_deg=ok_max_yaw_accuracy_deg)
    out.update(position_local_m=[float(xy[0]), float(xy[1]), z], fused="kalman" if used else "kalman-without-frame",
               horizontal_accuracy_m=float(r), status=status, reason=reason, second_mode_distance_m=mode_d,
               covariance_m2=[[float(v) for v in row] for row in c])
    return out
