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
from ..uncertainty import OK_MAX_ACCURACY_M, OK_MAX_YAW_ACCURACY_DEG, sigma_from_accuracy
from .filter import FrameObservation, estimate_from, forward_backward, forward_step, predict_moments
from .frames import Frame, FramesError, read_frames
from .fuse import COVARIANCE_SCALE, FUSE_TEMPERATURE, ROBUST_D2
from .motion import MotionParams, Step, step_between, velocity_from, velocity_point, yaw_offset_from_pairs

__all__ = ["TrackOptions", "FrameOutput", "TrackResult", "track", "observe", "finish", "observation_from", "refined_pose",
           "grid_estimate"]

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


def observation_from(index: int, res, gnss_xy, gnss_sigma_m: float | None, temperature: float) -> FrameObservation:
    """A frame's observation for the grid filter: its search's tempered log-likelihood grid plus
    the GNSS term (``gnss_sigma_m`` None: none), pruned (:data:`PRUNE_LOG`, :data:`PRUNE_MAX_POSITIONS`),
    with its untempered vision log-likelihood in ``extras["loglik_vision"]`` (the fusion's).
    Shared by :func:`observe` and the service's tracking sessions, so both filter the same grid."""
    c = res.search.candidates
    rots = c.rotations()
    lik = np.asarray(res.search.likelihood, dtype=np.float64)
    ll = temperature * np.log(np.clip(lik, 1e-300, None))
    ll = np.where(np.isfinite(ll), ll, -700.0)
    if gnss_sigma_m is not None:
        d2 = ((c.positions_m[:, :2] - np.asarray(gnss_xy, float)) ** 2).sum(axis=1)
        ll = ll - 0.5 * d2[:, None] / gnss_sigma_m**2
    u = np.unique(np.round(rots[:, 0], 9))
    step = float(np.min(np.diff(u))) if len(u) > 1 else 1.0
    pos, gij = np.asarray(c.positions_m, float), c.grid_ij
    best = ll.max(axis=1)
    keep = best >= best.max() - PRUNE_LOG
    if keep.sum() > PRUNE_MAX_POSITIONS:
        keep = best >= np.sort(best)[-PRUNE_MAX_POSITIONS]
    lv = np.where(np.isfinite(ll), np.log(np.clip(lik, 1e-300, None)), -700.0 / max(temperature, 1e-9))
    return FrameObservation(int(index), pos[keep], rots[:, 0].astype(float), ll[keep], float(c.spacing_m), step,
                            None if gij is None else np.asarray(gij)[keep], {"loglik_vision": lv[keep]})


def refined_pose(res) -> Pose | None:
    """The frame's sub-grid refined pose, or None when its search did not refine (the grid's own
    best candidate is its answer): what :func:`grid_estimate` may snap to."""
    if res is None or res.grid_pose is None or res.grid_pose == res.pose:
        return None
    return res.pose


def grid_estimate(w, o: FrameObservation, temperature: float, refined: Pose | None = None,
                  ok_max_accuracy_m: float = OK_MAX_ACCURACY_M, ok_max_yaw_accuracy_deg: float = OK_MAX_YAW_ACCURACY_DEG) -> dict:
    """A frame's estimate from the grid filter's marginal ``w`` (:func:`~.filter.estimate_from`),
    snapped to the frame's own refined pose ``refined`` (:func:`refined_pose`) when that lies
    within :data:`SNAP_M` / :data:`SNAP_DEG` of it (the filter picks the mode, refinement its
    sub-grid optimum).  Shared by :func:`observe` / :func:`finish` and the service's sessions."""
    dis = o.extras.get("disagreement")
    xyz, yaw, unc = estimate_from(w, o, temperature=temperature, disagreement=dis, ok_max_accuracy_m=ok_max_accuracy_m,
                                  ok_max_yaw_accuracy_deg=ok_max_yaw_accuracy_deg)
    snapped = False
    if refined is not None:
        rp = np.asarray(refined.position_m, float)
        if np.hypot(*(rp[:2] - xyz[:2])) <= SNAP_M and abs(float(wrap_deg(refined.yaw_deg - yaw))) <= SNAP_DEG:
            xyz, yaw, snapped = rp, float(refined.yaw_deg), True
    return {"position_local_m": [float(v) for v in xyz], "yaw_deg": float(yaw), "refined": snapped,
            "horizontal_accuracy_m": float(unc.horizontal_accuracy_m), "yaw_accuracy_deg": float(unc.yaw_accuracy_deg),
            "status": unc.status, "reason": unc.reason, "second_mode_share": float(unc.second_mode_share),
            "second_mode_distance_m": unc.second_mode_distance_m, "second_mode_position_local_m": unc.second_mode_xy_m}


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
        o = observation_from(f.index, res, gxy, gs, opt.temperature)
        o.extras.update(where=where, gnss_xy=gxy, gnss_sigma_m=gs, disagreement=float(res.disagreement))
        if step is None and obs:
            step = step_between(obs_frames[-1], f, mp, None, velocity_m_s=vel)
        alpha, _, _ = forward_step(alpha, obs[-1] if obs else None, o, step, mp.kidnap)
        obs.append(o)
        obs_frames.append(f)
        steps.append(step)
        vels.append(vel)
        out.online = grid_estimate(alpha, o, opt.temperature, refined_pose(res) if opt.snap_refined else None,
                                   float(cfg.ok_max_accuracy_m), float(cfg.ok_max_yaw_accuracy_deg))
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
                        t_all, scene, localizer.geo, float(cfg.ok_max_accuracy_m), unobserved, frames,
                        float(cfg.ok_max_yaw_accuracy_deg))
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
    ok_max_accuracy_m: float = OK_MAX_ACCURACY_M
    unobserved: list = field(default_factory=list)  # (frame index, prior xyz, GNSS sigma): searched, no answer
    frames: list = field(default_factory=list)  # every input frame
    ok_max_yaw_accuracy_deg: float = OK_MAX_YAW_ACCURACY_DEG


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
            fo.smoothed = grid_estimate(g, o, opt.temperature, refined_pose(fo.single) if opt.snap_refined else None,
                                        state.ok_max_accuracy_m, state.ok_max_yaw_accuracy_deg)
            fo.status, fo.reason = fo.smoothed["status"], fo.smoothed["reason"]
    fusion = None
    if obs and opt.fuse:
        from .fused import fuse_track

        fusion = fuse_track(state, opt, st, fit, online=online)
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
