"""A tracking session's filter, one frame at a time (:class:`OnlineTrack`), and the measured memory of
what it holds (:func:`measured_bytes`); the sessions around it are :mod:`semvps.service.sessions`.

``OnlineTrack.update(result, t_s, odometry, ...)`` takes a frame's
:class:`~semvps.localize.LocalizationResult` and returns the filtered pose; ``prediction(t_s)`` is the
motion prior for the next frame's search; ``track()`` the smoothed poses so far. It is built from
:mod:`semvps.track`'s pieces, by ``semvps track --online``'s rule (the grid filter's estimate snapped
to the frame's refined answer, then the continuous fusion's forward filter over the window). Memory is
bounded: only the last ``window`` frames keep their (pruned, float32) likelihood grids for the
smoother; older frames keep their estimate only. A time gap over ``max_gap_s`` (default 30 s) restarts
the filter from that frame's own answer (the answer's ``restart`` says so), so no kernel, prediction or
smoother step spans it; the motion kernel's normaliser is closed-form
(:func:`semvps.track.filter._norm_1d`), so no allocation grows with ``t_s``. ``memory_bytes`` is
measured: the kept objects' sizes (``sys.getsizeof`` over the frame records, their arrays' ``nbytes``),
the filter's state, and the smoothers' working memory (what ``GET`` reserves first).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

#: Frames whose likelihood grids a session keeps for the smoother (older: estimates only).
DEFAULT_WINDOW = 20
#: Frames a session takes in all (a frame beyond it is a 409 ``session_full``).
DEFAULT_MAX_FRAMES = 10_000
#: Positions of a frame's grid a session keeps (the best by observation weight).
SESSION_MAX_POSITIONS = 200
#: The motion prior replaces the GNSS prior once the prediction's 68 % radius is below this.
PREDICTION_MAX_ACCURACY_M = 12.0
#: The odometry's yaw offset is fitted on the last this many (grid yaw, odometry yaw) pairs.
PAIRS_KEPT = 50
#: A frame more than this after the previous one restarts the filter from its own answer.
DEFAULT_MAX_GAP_S = 30.0


def measured_bytes(obj, _seen: set | None = None) -> int:
    """The memory ``obj`` holds: ``sys.getsizeof`` of it and of what it refers to (dicts, lists,
    tuples, objects' attributes), numpy arrays with their buffers (a view: its base's), each object once."""
    seen = set() if _seen is None else _seen
    stack, n = [obj], 0
    while stack:
        o = stack.pop()
        if o is None or id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            n += sys.getsizeof(o)  # an array that owns its buffer counts it (numpy's __sizeof__)
            if o.base is not None:
                stack.append(o.base)
            continue
        n += sys.getsizeof(o)
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            stack.extend(o)
        elif hasattr(o, "__dict__") and not isinstance(o, type):
            stack.append(vars(o))
    return n


def _track_pieces():
    """semvps.track's filter pieces (the sequence filter of ``semvps track``)."""
    from ..track.filter import FrameObservation, estimate_from, forward_backward, forward_step, predict_moments
    from ..track.frames import Frame
    from ..track.motion import MotionParams, step_between, velocity_from, velocity_point, yaw_offset_from_pairs

    return FrameObservation, estimate_from, forward_backward, forward_step, predict_moments, Frame, MotionParams, \
        step_between, yaw_offset_from_pairs, velocity_from, velocity_point


@dataclass
class _Kept:
    t_s: float
    measured: dict
    filtered: dict | None
    smoothed: dict | None = None
    obs: object | None = None  # FrameObservation while inside the window
    frame: object | None = None  # the track.frames.Frame of the motion model
    step: object | None = None
    velocity: object | None = None  # the velocity the step into this frame was predicted with
    restart: str | None = None  # why the filter restarted at this frame (a time gap), else None
    nbytes: int = 0  # measured_bytes of this record (updated when it changes)
    answer: dict | None = None  # the frame's own answer as the fusion reads it (track.fused.frame_answer)
    refined: tuple | None = None  # its sub-grid refined (x, y, z, yaw_deg), the grid estimate's snap target, else None


class OnlineTrack:
    """The per-session filter (see the module docstring). Not thread-safe: the store locks it."""

    def __init__(self, *, window: int = DEFAULT_WINDOW, temperature: float | None = None, motion: str = "pedestrian",
                 gnss_correlation_s: float = 30.0, max_frames: int = DEFAULT_MAX_FRAMES,
                 max_gap_s: float = DEFAULT_MAX_GAP_S):
        from ..track.run import FRAME_TEMPERATURE

        pieces = _track_pieces()
        (self._FO, self._estimate, self._fb, self._forward, self._predict, self._Frame, MP, self._step, self._theta,
         self._velocity, self._velocity_point) = pieces
        self.params = MP(mode=motion)
        self.window = max(2, int(window))
        self.temperature = float(temperature or FRAME_TEMPERATURE)
        self.gnss_correlation_s = float(gnss_correlation_s)
        self.max_frames = int(max_frames)
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s must be > 0, got {max_gap_s}")
        self.max_gap_s = float(max_gap_s)
        self.smoother_bytes = 0  # the largest working memory a smoother run allocated (measured)
        self.frames: list[_Kept] = []
        self._alpha = None
        self._last_obs_full = None  # the last observed frame's grid as the filter holds it (alpha's states)
        #: the fused chain of the current stretch (its last ``window`` observed frames): per frame its measurement
        #: (plain arrays), the step into it, whether the forward filter used its vision measurement, its number
        self._chain: list[dict] = []
        self._chain_trimmed = False  # the chain's first frame is not its stretch's first (older ones were dropped)
        self._pairs: list[tuple[float, float]] = []
        self.state_bytes = 0  # measured_bytes of the filter's state (alpha, the last grid, the chain, the pairs)
        self.ok_max_accuracy_m: float | None = None  # the status rule's bound (None: semvps.uncertainty's default)
        self.ok_max_yaw_accuracy_deg: float | None = None  # ... and its yaw bound (None: the default)
        self.n_frames = 0

    @property
    def options(self):
        """The :class:`~semvps.track.run.TrackOptions` of ``semvps track`` this session filters with
        (a property, not state: the Redis store keeps plain values only)."""
        from ..track.run import TrackOptions

        return TrackOptions(temperature=self.temperature, gnss_correlation_s=self.gnss_correlation_s, motion=self.params)

    # -- the interface ---------------------------------------------------------------------------
    def prediction(self, t_s: float, odometry=None, yaw_deg: float | None = None):
        """(xy, 68 % radius m, yaw, yaw std deg) predicted for a frame at ``t_s``, or None."""
        last = self._last_obs()
        if last is None or self._alpha is None or self._last_obs_full is None or len(self.frames) < 2 \
                or self._gap(t_s) is not None:
            return None
        f = self._frame(t_s, odometry, yaw_deg, len(self.frames))
        step = self._step(last.frame, f, self.params, self._theta_now(), velocity_m_s=self._velocity_now(t_s))
        xy, cov, yaw, ystd = self._predict(self._alpha, self._last_obs_full, step)
        sd = math.sqrt(max(float(np.linalg.eigvalsh(cov).max()), 0.0))
        return np.asarray(xy, float), 1.51 * sd, float(yaw), float(ystd)

    def update(self, result, t_s: float, *, odometry=None, yaw_deg: float | None = None,
               gnss_xy=None, gnss_accuracy_m: float | None = None, ok_max_accuracy_m: float | None = None,
               ok_max_yaw_accuracy_deg: float | None = None) -> dict:
        """Add one frame's search result; returns its filtered estimate (local frame), by the rule of
        ``semvps track --online``: the grid filter's estimate snapped to the frame's refined answer
        (:func:`semvps.track.run.grid_estimate`), then the continuous fusion's forward filter over the
        session's window (:func:`semvps.track.fused.fuse_chain`, :func:`~semvps.track.fused.fused_estimate`).
        ``ok_max_accuracy_m`` / ``ok_max_yaw_accuracy_deg``: the status rule's bounds (the search
        config's; None: the session's, else the defaults)."""
        from ..track.fused import frame_answer, frame_measurement, fuse_chain, fused_estimate
        from ..track.run import grid_estimate, observation_from, refined_pose
        from ..uncertainty import sigma_from_accuracy

        if self.frames and t_s < self.frames[-1].t_s:
            raise ValueError(f"t_s {t_s:g} goes back in time (the last frame was at {self.frames[-1].t_s:g} s)")
        if self.n_frames >= self.max_frames:
            raise OverflowError(f"the session holds its maximum of {self.max_frames} frames: start a new one")
        if ok_max_accuracy_m is not None:
            self.ok_max_accuracy_m = float(ok_max_accuracy_m)
        if ok_max_yaw_accuracy_deg is not None:
            self.ok_max_yaw_accuracy_deg = float(ok_max_yaw_accuracy_deg)
        ok_max, ok_yaw = self._ok_bounds()
        opt = self.options
        measured = {"position_local_m": [float(v) for v in result.pose.position_m], "yaw_deg": float(result.pose.yaw_deg),
                    "status": result.status}
        f = self._frame(t_s, odometry, yaw_deg, len(self.frames))
        restart = self._gap(t_s)
        if restart is not None:  # nothing spans the gap: the filter starts again from this frame
            self._alpha = self._last_obs_full = None
            self._pairs.clear()
            self._chain.clear()
            self._chain_trimmed = False
        last = None if restart is not None else self._last_obs()
        vel = None if restart is not None else self._velocity_now(t_s)
        step = None if last is None else self._step(last.frame, f, self.params, self._theta_now(), velocity_m_s=vel)
        seg = self.frames[self._segment_start():] if restart is None else []
        dts = [k.t_s for k in seg[-10:]] + [t_s]
        dt = float(np.median(np.diff(dts))) if len(dts) > 1 else 1.0
        infl = min(max(1.0, self.gnss_correlation_s / max(dt, 1e-3)), float(len(seg) + 1))
        gs = None if gnss_accuracy_m is None or gnss_xy is None else sigma_from_accuracy(gnss_accuracy_m) * math.sqrt(infl)
        full = self._observation_full(observation_from, len(self.frames), result, gnss_xy, gs)
        rp = refined_pose(result)
        kept = _Kept(t_s, measured, None, obs=None, frame=f, step=step, velocity=vel, restart=restart,
                     answer=frame_answer(result),
                     refined=None if rp is None else (*(float(v) for v in rp.position_m), float(rp.yaw_deg)))
        if result.status == "failed" or full is None:
            self._append(kept)
            return {"status": "failed", "reason": result.reason or "the frame did not match", "from": "none",
                    "restart": restart}
        # the grid filter (semvps track's forward step on the same grid), its estimate snapped to the refined answer
        self._alpha, _, _ = self._forward(self._alpha, self._last_obs_full, full, step, self.params.kidnap)
        grid = grid_estimate(self._alpha, full, self.temperature, rp, ok_max, ok_yaw)
        # the continuous fusion: the forward Kalman filter over the window's measurements (track.fused)
        m = frame_measurement(full, grid, kept.answer, opt.fuse_temperature)
        self._chain.append({"xy": m.xy, "cov": m.cov, "gnss_xy": m.gnss_xy, "gnss_var_m2": m.gnss_var_m2,
                            "source": m.source, "step": step if self._chain else None, "used": None, "n": self.n_frames,
                            "post_xy": None, "post_cov": None})
        if len(self._chain) > self.window:
            del self._chain[:-self.window]
            self._chain_trimmed = True
        ch = fuse_chain(self._chain_measurements(), [e["step"] for e in self._chain], opt, smooth=False)
        used = bool(ch.used[-1])
        # the forward filter's decision, kept (a later window does not revisit it), and its posterior (a later
        # window starts from it when this frame is the window's first)
        self._chain[-1].update(used=used, post_xy=np.asarray(ch.filtered_xy[-1], float).copy(),
                               post_cov=np.asarray(ch.filtered_cov[-1], float).copy())
        est = fused_estimate(grid, kept.answer, m, ch.filtered_xy[-1], ch.filtered_cov[-1], used, opt, ok_max,
                             ok_max_yaw_accuracy_deg=ok_yaw)
        est["from"] = "filter"
        kept.filtered = est
        kept.obs = self._stored(full)
        self._last_obs_full = self._positions_only(full)
        if odometry is not None:  # the odometry's yaw offset is fitted on the grid estimates' yaws (as semvps track)
            self._pairs.append((grid["yaw_deg"], float(odometry[3])))
            del self._pairs[:-PAIRS_KEPT]
        self._append(kept)
        return {**est, "restart": restart}

    def track(self) -> list[dict]:
        """Every frame so far: its measurement, its filtered and its smoothed estimate.  The grid
        smoother runs over the frames still in the window (older ones keep their last), its
        estimates snapped to the frames' refined answers; the current stretch's frames then get the
        continuous fusion's RTS smoother over the window's measurements (as ``semvps track``; the
        measurements are those of the online filter, the odometry is not re-fitted)."""
        from ..frames import Pose
        from ..track.fused import fuse_chain, fused_estimate
        from ..track.run import grid_estimate

        theta = self._theta_now()
        ok_max, ok_yaw = self._ok_bounds()
        grids: dict[int, dict] = {}
        base = self.n_frames - len(self.frames)  # frame number of self.frames[0]
        grid_work = 0  # the grid smoothers' arrays, summed over the stretches (what smoother_work_bytes reserves)
        for idx in self._chains():  # one smoother run per stretch without a restart
            if len(idx) == 1:
                self.frames[idx[0]].smoothed = self.frames[idx[0]].filtered
                self._measure(self.frames[idx[0]])
                continue
            obs = [self.frames[i].obs for i in idx]
            steps = [None]
            for a, b in zip(idx, idx[1:]):
                steps.append(self._step(self.frames[a].frame, self.frames[b].frame, self.params, theta,
                                        velocity_m_s=self.frames[b].velocity))
            fb = self._fb(obs, steps, kidnap=self.params.kidnap, smooth=True)
            # measured: the run's marginals as allocated (filtered; smoothed and the scaled observations have
            # their shapes) and its largest transition (_work_bytes)
            work = 3 * sum(a.nbytes for a in fb.filtered) + self._work_bytes(obs) - 3 * 8 * sum(o.loglik.size for o in obs)
            self.smoother_bytes = max(self.smoother_bytes, int(work))
            grid_work += int(work)
            for i, g in zip(idx, fb.smoothed):
                k = self.frames[i]
                rp = None if k.refined is None else Pose(tuple(k.refined[:3]), float(k.refined[3]))
                grids[base + i] = grid_estimate(g, k.obs, self.temperature, rp, ok_max, ok_yaw)
                k.smoothed = {**grids[base + i], "from": "smoother"}
                self._measure(k)
        live = [e for e in self._chain if e["n"] in grids]
        if len(live) == len(self._chain) > 1:  # the fused chain's RTS smoother over the window
            meas = self._chain_measurements(keep_drops=False)  # the smoother gates by the whole window itself
            ch = fuse_chain(meas, [e["step"] for e in self._chain], self.options, smooth=True)
            # the chain's arrays (its states, covariances, transitions: _fuse_work_bytes) while the last grid
            # smoother's are still held: at most the grid runs' sum and the chain's, as reserved
            self.smoother_bytes = max(self.smoother_bytes, grid_work + self._fuse_work_bytes(len(self._chain)))
            for t, e in enumerate(self._chain):
                k = self.frames[e["n"] - base]
                est = fused_estimate(grids[e["n"]], k.answer, meas[t], ch.smoothed_xy[t], ch.smoothed_cov[t],
                                     bool(ch.used[t]), self.options, ok_max, ok_max_yaw_accuracy_deg=ok_yaw)
                k.smoothed = {**est, "from": "smoother"}
                self._measure(k)
        return [{"t_s": k.t_s, "measured": k.measured, "filtered": k.filtered,
                 "smoothed": k.smoothed if k.smoothed is not None else k.filtered} for k in self.frames]

    # -- internals -------------------------------------------------------------------------------
    @staticmethod
    def _work_bytes(obs: list) -> int:
        """A smoother run's arrays over ``obs``: the marginals (filtered, smoothed and the scaled
        observations, float64 of each frame's grid) and its largest transition (the (P_a, P_b, 2)
        displacements, Tp, and Ty twice)."""
        if len(obs) < 2:
            return 0
        marg = 3 * 8 * sum(int(o.loglik.size) for o in obs)
        trans = max(3 * obs[t - 1].positions_m.shape[0] * obs[t].positions_m.shape[0] * 8
                    + 2 * obs[t - 1].yaw_deg.size * obs[t].yaw_deg.size * 8 for t in range(1, len(obs)))
        return int(marg + trans)

    @staticmethod
    def _fuse_work_bytes(n: int) -> int:
        """The fused chain's RTS run over ``n`` frames: its filtered and smoothed 4-D states and
        covariances (float64) and its transitions and Jacobians (kalman_chain's arrays)."""
        return int(n * 8 * (2 * (4 + 16) + 2 * 16 + 4 + 16 + 2 + 8)) if n > 1 else 0

    def smoother_work_bytes(self) -> int:
        """What :meth:`track` will allocate (reserve it from the server's budget before calling it)."""
        return int(sum(self._work_bytes([self.frames[i].obs for i in idx]) for idx in self._chains())
                   + self._fuse_work_bytes(len(self._chain)))

    def _gap(self, t_s: float) -> str | None:
        """Why a frame at ``t_s`` restarts the filter (a gap over ``max_gap_s``), else None."""
        if not self.frames:
            return None
        gap = float(t_s) - self.frames[-1].t_s
        if gap > self.max_gap_s:
            return (f"{gap:g} s since the previous frame (more than {self.max_gap_s:g} s): the filter restarted from "
                    "this frame's own answer")
        return None

    def _segment_start(self) -> int:
        """Index of the first frame of the current stretch (since the last restart)."""
        for i in range(len(self.frames) - 1, -1, -1):
            if self.frames[i].restart is not None:
                return i
        return 0

    def _chains(self) -> list[list[int]]:
        """The observed frames' indices, split at restarts."""
        out: list[list[int]] = []
        cur: list[int] = []
        for i, k in enumerate(self.frames):
            if k.restart is not None and cur:
                out.append(cur)
                cur = []
            if k.obs is not None:
                cur.append(i)
        if cur:
            out.append(cur)
        return out

    def _append(self, kept: _Kept) -> None:
        self.frames.append(kept)
        self.n_frames += 1
        self._trim()
        self._measure(kept)
        self.state_bytes = measured_bytes([self._alpha, self._last_obs_full, self._chain, self._pairs])

    def _ok_bounds(self) -> tuple[float, float]:
        """The status rule's bounds: (68 % radius m, yaw accuracy °), the session's or the defaults."""
        from ..uncertainty import OK_MAX_ACCURACY_M, OK_MAX_YAW_ACCURACY_DEG

        m, deg = self.ok_max_accuracy_m, getattr(self, "ok_max_yaw_accuracy_deg", None)  # a session stored before the field had none
        return float(OK_MAX_ACCURACY_M if m is None else m), float(OK_MAX_YAW_ACCURACY_DEG if deg is None else deg)

    def _chain_measurements(self, keep_drops: bool = True) -> list:
        """The fused chain's measurements; with ``keep_drops`` a frame the forward filter dropped (its
        vision measurement gated out when it was the newest) stays dropped in a later window's run
        (as in the whole track's run, whose filter never revisits it).  Once older frames have left
        the window, its first frame's measurement is the forward filter's posterior there, so a
        window continues the whole stretch's filter (exactly while the stretch fits the window)."""
        from ..track.fuse import Measurement

        drop = [keep_drops and e["used"] is False for e in self._chain]
        out = [Measurement(None if d else e["xy"], None if d else e["cov"], e["gnss_xy"], e["gnss_var_m2"], e["source"])
               for d, e in zip(drop, self._chain)]
        first = self._chain[0] if self._chain else None
        if self._chain_trimmed and first is not None and first["post_xy"] is not None:
            # the window's first frame stands for the frames before it: the forward filter's posterior there
            # (its position marginal; the odometry states restart from their prior)
            out[0] = Measurement(first["post_xy"], first["post_cov"], None, None, first["source"])
        return out

    @staticmethod
    def _measure(k: _Kept) -> None:
        k.nbytes = measured_bytes(k)

    def _theta_now(self):
        if not self._pairs:
            return None
        w, o = zip(*self._pairs[-PAIRS_KEPT:])
        return self._theta(list(w), list(o))

    def _velocity_now(self, t_s: float):
        """The constant-velocity model's velocity from the recent filtered estimates (or None)."""
        # the grid estimates (snapped), as semvps track's velocity history: the fused one is reported, not fed back
        hist = [(k.t_s, self._velocity_point(k.filtered.get("grid", k.filtered)["position_local_m"],
                                             k.measured["position_local_m"], k.measured["status"]))
                for k in self.frames[-8:] if k.filtered is not None]
        return self._velocity(hist, t_s, self.params.mode)

    def _last_obs(self) -> _Kept | None:
        for k in reversed(self.frames):
            if k.obs is not None:
                return k
        return None

    def _frame(self, t_s, odometry, yaw_deg, index):
        odom = None if odometry is None else tuple(float(v) for v in odometry)
        return self._Frame(index, None, float(t_s), (0.0, 0.0), None, None, yaw_deg, 0.0, 0.0, None, odom)

    def _observation_full(self, observation_from, index: int, res, gnss_xy, gnss_sigma_m):
        """The frame's observation as ``semvps track`` makes it (:func:`semvps.track.run.observation_from`:
        the same grid, pruning and GNSS term), or None when its search scored nothing."""
        if np.asarray(res.search.likelihood).size == 0:
            return None
        o = observation_from(index, res, gnss_xy, gnss_sigma_m, self.temperature)
        d = getattr(res, "disagreement", None)  # a result without one (a search alone): the status rule skips it
        o.extras.update(gnss_xy=None if gnss_xy is None else np.asarray(gnss_xy, float), gnss_sigma_m=gnss_sigma_m,
                        disagreement=None if d is None else float(d))
        return o

    def _stored(self, o):
        """The window's copy of a frame's grid for the smoother: its best :data:`SESSION_MAX_POSITIONS`
        positions, float32 log-weights, no vision log-likelihood (bounded memory)."""
        best = o.loglik.max(axis=1)
        keep = np.ones(best.shape, bool)
        if keep.sum() > SESSION_MAX_POSITIONS:
            keep = best >= np.sort(best)[-SESSION_MAX_POSITIONS]
        return self._FO(o.frame_index, o.positions_m[keep], o.yaw_deg, o.loglik[keep].astype(np.float32), o.spacing_m,
                        o.yaw_step_deg, None if o.grid_ij is None else o.grid_ij[keep],
                        {"disagreement": o.extras.get("disagreement")})

    def _positions_only(self, o):
        """What the next forward step and prediction read of the last frame's grid (its positions and
        yaws; alpha holds its weights): its log-weights are not kept."""
        return self._FO(o.frame_index, o.positions_m, o.yaw_deg, np.zeros((0, o.yaw_deg.size), np.float32), o.spacing_m,
                        o.yaw_step_deg, None)

    def _trim(self) -> None:
        """Keep likelihood grids for the last ``window`` observed frames only (bounded memory)."""
        seen = 0
        for k in reversed(self.frames):
            if k.obs is None:
                continue
            seen += 1
            if seen > self.window:
                if k.smoothed is None:
                    k.smoothed = k.filtered
                k.obs = None
                self._measure(k)
        # the motion model needs the frame of the last observation only: drop older Frame objects' odometry refs
        while len(self.frames) > self.max_frames:
            self.frames.pop(0)

    def nbytes(self) -> int:
        """Measured memory (see the module docstring): the frame records, the filter's state (alpha,
        the last grid, the fused chain) plus the smoothers' peak."""
        return int(sum(k.nbytes for k in self.frames)) + int(self.smoother_bytes) + int(self.state_bytes)
