"""``track``: localize a sequence of frames (a walk, a drive, a photo burst) with one Localizer.

Per frame: the first ``n_init`` frames (and any frame whose prediction is too vague) are
searched in the ``auto`` region of their GNSS/IMU prior; later frames only in the
*predicted* region (a disc of 2.5 sigma of the predicted covariance, a yaw range of 3 sigma
of the predicted yaw, clamped), so a sequence costs less per frame than single photos.
The forward filter runs as frames arrive (``online``); the smoother then re-fits the
odometry's yaw offset and scale by the evidence and gives every frame the whole sequence.
Both then hand each frame's basin to the continuous fusion (:mod:`semvps.track.fuse`): the
reported pose is the Kalman filter's (online) / RTS smoother's fusion of the frames' own
sub-grid answers, the odometry and the GNSS, not the grid's quantised estimate.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..api import Config, Localizer, Prior, get_config
from ..camera import Intrinsics
from ..frames import Pose, wrap_deg
from ..localize import LocalizeError
from ..query import Query
from ..search.candidates import SearchPreset
from ..uncertainty import sigma_from_accuracy, status_rule
from .filter import FrameObservation, estimate_from, forward_backward, forward_step, predict_moments
from .frames import Frame, FramesError, read_frames
from .fuse import COVARIANCE_SCALE, FUSE_TEMPERATURE, GATE_CHI2, ROBUST_D2, WINDOW_M, Measurement, kalman_chain, motion_noise, \
    odometry_jacobians, radius68_m, vision_measurement
from .motion import MotionParams, Step, step_between, velocity_from, velocity_point, yaw_offset_from_pairs

__all__ = ["TrackOptions", "FrameOutput", "TrackResult", "track", "observe", "finish"]

#: Positions whose best observation log-weight is more than this below the frame's best are
#: dropped from the filter's state (e^-30: no motion model brings them back), at most
#: PRUNE_MAX_POSITIONS kept: the smoother's cost is ~P_s x P_t per step.
PRUNE_LOG = 30.0
PRUNE_MAX_POSITIONS = 500
#: The reported position/yaw is the frame's sub-grid refined pose when it lies this close to
#: the filter's estimate (the filter picks the mode, refinement its sub-grid optimum).
SNAP_M = 1.5
SNAP_DEG = 4.0


#: Per-frame likelihood tempering of the filter: 4, the value the sequence study was tuned with
#: (the single-photo posterior's temperature is semvps.uncertainty.DEFAULT_TEMPERATURE, 16 since
#: the posterior pick; the filter fuses many frames, whose likelihoods are correlated).
FRAME_TEMPERATURE = 4.0

@dataclass(frozen=True)
class TrackOptions:
    n_init: int = 2  # frames searched in their full GNSS region before the prediction takes over
    predicted_region: bool = True
    min_radius_m: float = 3.0
    max_radius_m: float = 25.0  # a vaguer prediction: search the GNSS region instead
    region_sigmas: float = 2.5
    min_yaw_range_deg: float = 6.0
    yaw_sigmas: float = 3.0
    temperature: float = FRAME_TEMPERATURE  # per-frame likelihood tempering (uncertainty.py)
    gnss_correlation_s: float = 30.0  # GNSS variance inflated by frames per this time
    motion: MotionParams = MotionParams()
    constant_velocity: bool = True  # without odometry: predict with the recent estimates' velocity (motion.velocity_from)
    refine_predicted: bool = True  # sub-grid refinement in predicted-region frames (see SNAP_M)
    snap_refined: bool = True
    fit_odometry: bool = True
    theta_grid_deg: tuple[float, ...] = tuple(np.arange(-6.0, 6.01, 1.5))
    scale_grid: tuple[float, ...] = (0.96, 0.98, 1.0, 1.02, 1.04)
    #: stated 68 % vertical accuracy of the frames' altitudes (their U / h cells; m): the cameras
    #: of a frame with an altitude stand at it (None: at the ground + the config's camera height)
    altitude_accuracy_m: float | None = None
    #: the continuous fusion of the frames' sub-grid answers on top of the grid filter (track.fuse)
    fuse: bool = True
    fused_scale_sigma: float = 0.005  # per-step scale jitter of the odometry (the scale itself is a state of the chain)
    fused_heading_sigma_deg: float = 1.0  # per-step drift of the odometry's yaw offset (a random-walk state of the chain)
    covariance_scale: float = COVARIANCE_SCALE  # the fused covariance's calibration (fuse.COVARIANCE_SCALE)
    fuse_temperature: float = FUSE_TEMPERATURE  # a frame's likelihood tempering in its vision measurement
    robust_d2: float | None = ROBUST_D2  # the smoother down-weights a frame beyond this chi² of the rest (None: off)


@dataclass
class FrameOutput:
    frame: Frame
    status: str  # ok | low_confidence | failed
    reason: str
    online: dict | None = None  # {"position_local_m", "yaw_deg", "horizontal_accuracy_m", "yaw_accuracy_deg", "status", "reason"}
    smoothed: dict | None = None
    search: dict = field(default_factory=dict)
    single: object | None = None  # the LocalizationResult of this frame's search


@dataclass
class TrackResult:
    frames: list[FrameOutput]
    mode: str  # smoothed | online
    filter: dict
    timing_s: dict
    scene: object
    geo: object

    def estimate(self, i: int, which: str | None = None) -> dict | None:
        f = self.frames[i]
        return getattr(f, which or self.mode)

    def to_json(self) -> dict:
        rows = []
        for f in self.frames:
            est = getattr(f, self.mode) if f.status != "failed" else None
            row = {"image": f.frame.image_text or str(f.frame.image), "t_s": f.frame.t_s, "status": f.status, "reason": f.reason}
            if est is None:
                row.update(pose=None, horizontal_accuracy_m=None, yaw_accuracy_deg=None)
            else:
                p = np.asarray(est["position_local_m"], float)
                pm = self.scene.to_model(p)
                lat = lon = None
                h = float(pm[2])
                if self.geo is not None:
                    lat, lon, h = self.geo.latlon_from_local(p)
                row["pose"] = {"lat": lat, "lon": lon, "h": h, "yaw_deg": est["yaw_deg"], "pitch_deg": f.frame.pitch_deg,
                               "roll_deg": f.frame.roll_deg, "position_model": [float(v) for v in pm], "crs": self.scene.crs}
                row["horizontal_accuracy_m"] = est["horizontal_accuracy_m"]
                row["yaw_accuracy_deg"] = est["yaw_accuracy_deg"]
                row["status"], row["reason"] = est["status"], est["reason"]
            row["search"] = f.search
            rows.append(row)
        return {"mode": self.mode, "frames": rows, "filter": self.filter, "timing_s": self.timing_s}


def _prior(f: Frame, altitude_accuracy_m: float | None = None) -> Prior:
    has_h = len(f.position_model or f.latlon or ()) == 3
    return Prior(position_model=f.position_model, latlon=f.latlon, yaw_deg=f.yaw_deg, pitch_deg=f.pitch_deg,
                 roll_deg=f.roll_deg, accuracy_m=f.accuracy_m, yaw_accuracy_deg=f.yaw_accuracy_deg,
                 altitude_accuracy_m=altitude_accuracy_m if has_h else None)


def _observation(f: Frame, res, gnss_xy, gnss_sigma_m: float | None, temperature: float) -> FrameObservation:
    c = res.search.candidates
    rots = c.rotations()
    lik = np.asarray(res.search.likelihood, dtype=np.float64)
    ll = temperature * np.log(np.clip(lik, 1e-300, None))
    ll = np.where(np.isfinite(ll), ll, -700.0)
    if gnss_sigma_m is not None:
        d2 = ((c.positions_m[:, :2] - gnss_xy) ** 2).sum(axis=1)
        ll = ll - 0.5 * d2[:, None] / gnss_sigma_m**2
    u = np.unique(np.round(rots[:, 0], 9))
    step = float(np.min(np.diff(u))) if len(u) > 1 else 1.0
    pos, gij = np.asarray(c.positions_m, float), c.grid_ij
    best = ll.max(axis=1)
    keep = best >= best.max() - PRUNE_LOG
    if keep.sum() > PRUNE_MAX_POSITIONS:
        keep = best >= np.sort(best)[-PRUNE_MAX_POSITIONS]
    lv = np.where(np.isfinite(ll), np.log(np.clip(lik, 1e-300, None)), -700.0 / max(temperature, 1e-9))
    return FrameObservation(f.index, pos[keep], rots[:, 0].astype(float), ll[keep], float(c.spacing_m), step,
                            None if gij is None else np.asarray(gij)[keep], {"loglik_vision": lv[keep]})


def _est_dict(w, o: FrameObservation, temperature: float, refined=None, ok_max_accuracy_m: float = 5.0) -> dict:
    dis = o.extras.get("disagreement")
    xyz, yaw, unc = estimate_from(w, o, temperature=temperature, disagreement=dis, ok_max_accuracy_m=ok_max_accuracy_m)
    snapped = False
    if refined is not None and refined.grid_pose is not None and refined.grid_pose != refined.pose:
        rp = np.asarray(refined.pose.position_m, float)
        if np.hypot(*(rp[:2] - xyz[:2])) <= SNAP_M and abs(float(wrap_deg(refined.pose.yaw_deg - yaw))) <= SNAP_DEG:
            xyz, yaw, snapped = rp, float(refined.pose.yaw_deg), True
    return {"position_local_m": [float(v) for v in xyz], "yaw_deg": float(yaw), "refined": snapped,
            "horizontal_accuracy_m": float(unc.horizontal_accuracy_m), "yaw_accuracy_deg": float(unc.yaw_accuracy_deg),
            "status": unc.status, "reason": unc.reason, "second_mode_share": float(unc.second_mode_share)}


def track(localizer: Localizer, frames: Sequence[Frame] | str | Path, camera: str | Intrinsics | None = None, *,
          palette: str = "auto", online: bool = False, config: Config | str | None = None,
          options: TrackOptions = TrackOptions(), queries: Sequence | None = None,
          progress: Callable[[int, int], None] | None = None) -> TrackResult:
    """Localize a sequence.  ``frames``: rows of :func:`~semvps.track.frames.read_frames` (or
    the CSV's path); ``queries`` (optional, tests/evaluation): per frame a ``(labels,
    intrinsics)`` pair, a Query, or None (= unreadable) instead of reading ``image``."""
    state = observe(localizer, frames, camera, palette=palette, config=config, options=options, queries=queries,
                    progress=progress)
    return finish(state, options, online=online)


def observe(localizer: Localizer, frames: Sequence[Frame] | str | Path, camera: str | Intrinsics | None = None, *,
            palette: str = "auto", config: Config | str | None = None, options: TrackOptions = TrackOptions(),
            queries: Sequence | None = None, progress: Callable[[int, int], None] | None = None) -> "_TrackState":
    """The per-frame loop of :func:`track`: each frame searched (its predicted region once the
    track has started) and the grid filter's online step; :func:`finish` smooths and fuses."""
    t_all = time.perf_counter()
    if not isinstance(frames, (list, tuple)):
        frames = read_frames(frames, bad_rows="report")
    frames = list(frames)
    if queries is not None and len(queries) != len(frames):
        raise FramesError(f"queries: need one per frame ({len(frames)}), got {len(queries)}")
    cfg = get_config(config)
    opt = options
    mp = opt.motion
    scene = localizer.scene
    outs = [FrameOutput(f, "failed", "") for f in frames]
    obs: list[FrameObservation] = []
    obs_frames: list[Frame] = []
    steps: list[Step | None] = []
    vels: list = []  # the velocity each step into obs[i] was predicted with (None: zero mean)
    history: list[tuple[float, np.ndarray]] = []  # (t_s, online xy) of the observed frames
    unobserved: list = []  # (frame index, prior position (3,), GNSS sigma) of frames whose search failed
    pairs_world, pairs_odom = [], []
    alpha = None
    theta = None
    dts = np.diff([f.t_s for f in frames if not f.error])
    dt_med = float(np.median(dts[dts > 0])) if np.any(dts > 0) else 1.0
    inflation = max(1.0, opt.gnss_correlation_s / max(dt_med, 1e-3))
    inflation = min(inflation, float(len(frames)))
    per_frame_s = []
    for fi, f in enumerate(frames):
        t0 = time.perf_counter()
        out = outs[fi]
        # -- the query -----------------------------------------------------------------------
        try:
            if f.error:  # a row whose cells could not be read (read_frames(bad_rows="report"))
                raise FramesError(f.error)
            if queries is not None:
                q = queries[fi]
                if q is None:
                    raise FramesError(f"image {f.image_text or f.image}: not available")
            else:
                if not f.image.is_file():
                    raise FramesError(f"image {str(f.image)!r} not found")
                from ..api import load_query

                q = load_query(f.image, palette=palette, camera=camera, class_set=scene.class_set)
            query = q if hasattr(q, "labels") else Query(*q)  # keeps what its palette can produce
            prior = _prior(f, opt.altitude_accuracy_m)
            prior_pose = localizer.prior_pose(prior)
        except (ValueError, OSError) as e:
            out.status, out.reason = "failed", str(e).splitlines()[0] if str(e) else type(e).__name__
            continue
        # -- the motion from the previous observed frame ----------------------------------
        step = None
        vel = velocity_from(history, f.t_s, mp.mode) if opt.constant_velocity else None
        if obs:
            theta = yaw_offset_from_pairs(pairs_world, pairs_odom) if pairs_odom else None
            step = step_between(obs_frames[-1], f, mp, theta, velocity_m_s=vel)
        # -- search: the predicted region, else the prior's own ------------------------------
        res, where = None, "prior"
        if step is not None and opt.predicted_region and len(obs) >= opt.n_init:
            mxy, cov, myaw, ystd = predict_moments(alpha, obs[-1], step)
            sd = math.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0))
            radius = max(opt.min_radius_m, opt.region_sigmas * sd + cfg.spacing_m)
            yr = min(180.0, max(opt.min_yaw_range_deg, opt.yaw_sigmas * ystd + cfg.yaw_step_deg))
            if radius <= opt.max_radius_m:
                pp = Pose((float(mxy[0]), float(mxy[1]), float(prior_pose.position_m[2])), float(myaw),
                          prior_pose.pitch_deg, prior_pose.roll_deg)
                # the prior's altitude when stated (pp carries it), else the ground + the camera height
                at_prior = prior.has_height and prior.altitude_accuracy_m is not None
                preset = SearchPreset("track", float(radius), cfg.spacing_m, float(yr), cfg.yaw_step_deg,
                                      altitude="prior" if at_prior else "ground",
                                      height_above_ground_m=float(cfg.camera_height_m))
                try:
                    res = localizer.localize(query, prior, cfg, search_region=(pp, preset), refine=opt.refine_predicted)
                    where = "predicted"
                    out.search = {"region": "predicted", "radius_m": float(radius), "yaw_range_deg": float(yr)}
                except LocalizeError:
                    res = None
        if res is None:
            try:
                res = localizer.localize(query, prior, cfg)
            except (ValueError, OSError) as e:
                out.status, out.reason = "failed", str(e).splitlines()[0]
                gs = None if f.accuracy_m is None else sigma_from_accuracy(f.accuracy_m) * math.sqrt(inflation)
                unobserved.append((fi, np.asarray(prior_pose.position_m, float), gs))  # the chain still places it
                continue
            out.search = {"region": "prior", "radius_m": res.region_radius_m}
        out.single = res
        out.search.update(candidates=int(res.candidates_evaluated), search_s=float(res.timing_s.get("total_s", 0.0)),
                          timing_s={k_: round(float(v), 4) for k_, v in res.timing_s.items()})
        # -- the observation and the filter update --------------------------------------------
        gxy = np.asarray(prior_pose.position_m[:2], float)
        gs = None if f.accuracy_m is None else sigma_from_accuracy(f.accuracy_m) * math.sqrt(inflation)
        o = _observation(f, res, gxy, gs, opt.temperature)
        o.extras.update(where=where, gnss_xy=gxy, gnss_sigma_m=gs, disagreement=float(res.disagreement))
        if step is None and obs:
            step = step_between(obs_frames[-1], f, mp, None, velocity_m_s=vel)
        alpha, _, _ = forward_step(alpha, obs[-1] if obs else None, o, step, mp.kidnap)
        obs.append(o)
        obs_frames.append(f)
        steps.append(step)
        vels.append(vel)
        out.online = _est_dict(alpha, o, opt.temperature, res if opt.snap_refined else None, float(cfg.ok_max_accuracy_m))
        o.extras["grid_online"] = out.online
        history.append((f.t_s, velocity_point(out.online["position_local_m"], res.pose.position_m, res.status)))
        out.status, out.reason = out.online["status"], out.online["reason"]
        if f.odom is not None:
            pairs_world.append(out.online["yaw_deg"])
            pairs_odom.append(f.odom[3])
        per_frame_s.append(time.perf_counter() - t0)
        if progress:
            progress(fi + 1, len(frames))
    state = _TrackState(outs, obs, obs_frames, steps, vels, pairs_world, pairs_odom, theta, inflation, per_frame_s,
                        t_all, scene, localizer.geo, float(cfg.ok_max_accuracy_m), unobserved, frames)
    return state


@dataclass
class _TrackState:
    """What the per-frame loop of :func:`track` leaves for the smoother and the fusion."""

    outs: list
    obs: list
    obs_frames: list
    steps: list
    vels: list
    pairs_world: list
    pairs_odom: list
    theta: float | None
    inflation: float
    per_frame_s: list
    t_all: float
    scene: object
    geo: object
    ok_max_accuracy_m: float = 5.0
    unobserved: list = field(default_factory=list)  # (frame index, prior xyz, GNSS sigma): searched, no answer
    frames: list = field(default_factory=list)  # every input frame


def finish(state: _TrackState, opt: TrackOptions, *, online: bool = False) -> TrackResult:
    """The grid smoother (odometry fit by its evidence), then the continuous fusion
    (:mod:`semvps.track.fuse`) of every observed frame: online and smoothed."""
    outs, obs, obs_frames, vels = state.outs, state.obs, state.obs_frames, state.vels
    pairs_world, pairs_odom, theta, mp = state.pairs_world, state.pairs_odom, state.theta, opt.motion
    t_filter = time.perf_counter()
    for o in obs:  # finish() may run again on the same state (the grid's online estimate is the run's)
        outs[o.frame_index].online = o.extras.get("grid_online", outs[o.frame_index].online)
    fit = {"used": bool(pairs_odom), "yaw_offset_deg": None, "scale": None}
    if pairs_odom:
        theta0 = yaw_offset_from_pairs(pairs_world, pairs_odom)
        fit["yaw_offset_deg_online"] = theta
        fit["yaw_offset_deg"], fit["scale"] = theta0, 1.0
    st = list(state.steps)
    if obs and not online:
        best_theta, best_scale = fit["yaw_offset_deg"], 1.0
        if pairs_odom and opt.fit_odometry and len(obs) > 1:
            best = -np.inf
            for dth in opt.theta_grid_deg:
                for sc in opt.scale_grid:
                    st = [None] + [step_between(obs_frames[i - 1], obs_frames[i], mp, theta0 + dth, sc, vels[i])
                                   for i in range(1, len(obs))]
                    ev = forward_backward(obs, st, kidnap=mp.kidnap, smooth=False).log_evidence
                    if ev > best:
                        best, best_theta, best_scale = ev, float(wrap_deg(theta0 + dth)), sc
            fit["yaw_offset_deg"], fit["scale"], fit["log_evidence"] = best_theta, best_scale, float(best)
            fit["grid"] = {"yaw_offset_deg": best_theta, "scale": best_scale}
        st = [None] + [step_between(obs_frames[i - 1], obs_frames[i], mp, best_theta, best_scale, vels[i])
                       for i in range(1, len(obs))]
        fb = forward_backward(obs, st, kidnap=mp.kidnap, smooth=True)
        for o, g in zip(obs, fb.smoothed):
            fo = outs[o.frame_index]
            fo.smoothed = _est_dict(g, o, opt.temperature, fo.single if opt.snap_refined else None,
                                    state.ok_max_accuracy_m)
            fo.status, fo.reason = fo.smoothed["status"], fo.smoothed["reason"]
    fusion = None
    if obs and opt.fuse:
        fusion = _fuse_track(state, opt, st, fit, online=online)
    filt = {"representation": "HMM over each frame's candidate grid (positions x yaws), separable Gaussian motion"
                              + ("; continuous Kalman fusion of the frames' sub-grid answers (track.fuse)" if fusion else ""),
            "smoother": None if online else "forward-backward" + (" + RTS" if fusion else ""), "odometry": fit,
            "motion_model": "odometry" if pairs_odom else mp.mode + (" constant velocity" if opt.constant_velocity else " random walk"),
            "gnss": {"model": "inflated variance", "correlation_s": opt.gnss_correlation_s, "variance_inflation": state.inflation},
            "temperature": opt.temperature, "kidnap": mp.kidnap, "fusion": fusion,
            "frames_predicted_region": int(sum(1 for o in obs if o.extras.get("where") == "predicted")),
            "frames_failed": int(sum(1 for fo in outs if fo.online is None))}
    pf = np.asarray(state.per_frame_s) if state.per_frame_s else np.zeros(1)
    timing = {"total_s": time.perf_counter() - state.t_all, "per_frame_median_s": float(np.median(pf)),
              "per_frame_max_s": float(pf.max()), "smoother_s": time.perf_counter() - t_filter}
    return TrackResult(outs, "online" if online else "smoothed", filt, timing, state.scene, state.geo)


def _grid_estimate(state: _TrackState, o: FrameObservation, which: str) -> dict:
    """The grid filter's estimate of a frame (``online``: as the run made it; ``smoothed``)."""
    return o.extras["grid_online"] if which == "online" else state.outs[o.frame_index].smoothed


def _measurements(state: _TrackState, which: str, temperature: float = FUSE_TEMPERATURE) -> list[Measurement]:
    """Each observed frame's vision measurement (around its grid estimate ``which``) and GNSS fix."""
    out = []
    for o in state.obs:
        fo = state.outs[o.frame_index]
        est = _grid_estimate(state, o, which)
        res = fo.single
        ok = res is not None and res.status == "ok"
        vm = vision_measurement(o, est["position_local_m"], refined_xy=None if res is None else res.pose.position_m,
                                refined_ok=ok, temperature=temperature)
        g, gs = o.extras.get("gnss_xy"), o.extras.get("gnss_sigma_m")
        m = Measurement(None if vm is None else vm[0], None if vm is None else vm[1],
                        None if gs is None else np.asarray(g, float), None if gs is None else float(gs) ** 2,
                        "none" if vm is None else vm[2])
        out.append(m)
    return out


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


def _fuse_track(state: _TrackState, opt: TrackOptions, steps: list, fit: dict, *, online: bool) -> dict:
    """The continuous fusion (:mod:`semvps.track.fuse`): the online estimates from the forward
    filter on the steps the run predicted with, the smoothed ones from the RTS smoother on the
    grid smoother's odometry fit, the odometry's scale and yaw offset states of the chain."""
    obs, outs = state.obs, state.outs
    info: dict = {"temperature": opt.fuse_temperature, "window_m": WINDOW_M, "gate_chi2": GATE_CHI2, "robust_d2": opt.robust_d2,
                  "covariance_scale": opt.covariance_scale, "unobserved_frames": len(state.unobserved)}
    run_steps = [None] + list(state.steps[1:])
    ents, ch_steps = _chain(state, run_steps, state.theta, 1.0, opt)
    m_on = _chain_measurements(state, ents, "online", opt.fuse_temperature)
    disp, Q = _chain_motion(ch_steps, opt)
    ch = kalman_chain(m_on, disp, Q, smooth=False, robust_d2=opt.robust_d2, **_odometry_states(ch_steps, opt))
    for t, (fi, e) in enumerate(ents):
        fo = outs[fi]
        grid = obs[e].extras["grid_online"] if isinstance(e, int) else None
        fo.online = _fused_dict(grid, fo.single, m_on[t], ch.filtered_xy[t], ch.filtered_cov[t], bool(ch.used[t]),
                                opt, state.ok_max_accuracy_m, _unobserved_yaw(state, ents, t, "online"), e)
        if online or not isinstance(e, int):
            fo.status, fo.reason = fo.online["status"], fo.online["reason"]
    info["online_dropped"] = int(sum(1 for m, u in zip(m_on, ch.used) if m.xy is not None and not u))
    if online:
        return info
    ents, ch_steps = _chain(state, steps, fit.get("yaw_offset_deg"), float(fit.get("scale") or 1.0), opt)
    m_sm = _chain_measurements(state, ents, "smoothed", opt.fuse_temperature)
    disp, Q = _chain_motion(ch_steps, opt)
    ch = kalman_chain(m_sm, disp, Q, smooth=True, robust_d2=opt.robust_d2, **_odometry_states(ch_steps, opt))
    if fit.get("used") and fit.get("scale") is not None:
        fit["grid"] = {"yaw_offset_deg": fit["yaw_offset_deg"], "scale": fit["scale"]}
        fit["scale"] = float(fit["scale"] * (1.0 + ch.scale_correction))
        fit["yaw_offset_deg"] = float(wrap_deg(fit["yaw_offset_deg"] + ch.yaw_offset_correction_deg))
        fit["scale_sd"], fit["yaw_offset_sd_deg"] = ch.scale_sd, ch.yaw_offset_sd_deg
    for t, (fi, e) in enumerate(ents):
        fo = outs[fi]
        fo.smoothed = _fused_dict(fo.smoothed if isinstance(e, int) else None, fo.single, m_sm[t], ch.smoothed_xy[t],
                                  ch.smoothed_cov[t], bool(ch.used[t]), opt, state.ok_max_accuracy_m,
                                  _unobserved_yaw(state, ents, t, "smoothed"), e)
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


def _fused_dict(grid: dict | None, single, m: Measurement, xy, cov, used: bool, opt: TrackOptions,
                ok_max_accuracy_m: float, yaw_deg: float | None = None, entry=None) -> dict | None:
    """A frame's reported estimate: the fused Gaussian's mean and 68 % radius, its status by
    :func:`semvps.uncertainty.status_rule`; the frame's own answer where the track disagreed with
    it (its vision measurement gated out) and that answer is ``ok``.  An unobserved frame
    (``grid`` None: its search failed) gets the chain's estimate, at best ``low_confidence``."""
    if grid is None:
        if yaw_deg is None or entry is None:
            return None
        c = np.asarray(cov, float) * opt.covariance_scale
        return {"position_local_m": [float(xy[0]), float(xy[1]), float(entry[1][2])], "yaw_deg": float(yaw_deg),
                "refined": False, "horizontal_accuracy_m": float(radius68_m(c)), "yaw_accuracy_deg": float("nan"),
                "status": "low_confidence", "second_mode_share": None, "fused": "kalman-unobserved",
                "reason": "no answer of its own: placed by the motion model, its neighbours and the GNSS",
                "covariance_m2": [[float(v) for v in row] for row in c]}
    out = dict(grid)
    out["grid"] = {"position_local_m": grid["position_local_m"], "horizontal_accuracy_m": grid["horizontal_accuracy_m"]}
    if m.xy is not None and not used and single is not None and single.status == "ok":
        p = single.pose
        out.update(position_local_m=[float(v) for v in p.position_m], yaw_deg=float(p.yaw_deg), fused="single",
                   horizontal_accuracy_m=float(single.uncertainty.horizontal_accuracy_m), status=single.status,
                   reason="the track disagrees with this frame beyond their accuracies: the frame's own answer",
                   covariance_m2=None)
        return out
    z = float(single.pose.position_m[2]) if (single is not None and m.source == "refined") else float(grid["position_local_m"][2])
    c = np.asarray(cov, float) * opt.covariance_scale
    r = radius68_m(c)
    status, reason = status_rule(has_candidates=True, valid_pixels=1,
                                 disagreement=None if single is None else float(single.disagreement),
                                 second_mode_share=grid.get("second_mode_share"), horizontal_accuracy_m=r,
                                 ok_max_accuracy_m=ok_max_accuracy_m)
    out.update(position_local_m=[float(xy[0]), float(xy[1]), z], fused="kalman" if used else "kalman-without-frame",
               horizontal_accuracy_m=float(r), status=status, reason=reason,
               covariance_m2=[[float(v) for v in row] for row in c])
    return out
