"""The session routes of the service: ``POST /v1/sessions``, ``POST /v1/sessions/{id}/frames``,
``GET /v1/sessions/{id}`` (the smoothed track) and ``DELETE /v1/sessions/{id}``, on the
per-session filter of :mod:`.sessions`.  Registered by :func:`semvps.service.app.create_app`."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from typing import Optional

import numpy as np
from fastapi import Request, Response

from . import schemas as S
from .errors import ServiceError
from .sessions import PREDICTION_MAX_ACCURACY_M, client_id

__all__ = ["register"]


def register(app, *, engine, sessions, learner, run, negotiate, auth: list, errors: dict, track_errors: dict,
             keyed: bool = False) -> None:
    """Add the session routes to ``app`` (``run``: the app's worker-pool runner; ``negotiate``:
    its media-type negotiation; ``auth``: the API-key dependencies; ``keyed``: whether the
    server has API keys: sessions belong to the key, else to the client's address)."""

    def _owner(request: Request) -> str:
        return client_id(request.headers.get("x-api-key"), request.client.host if request.client else None, keyed)

    def _track_pose(est: dict | None) -> dict | None:
        if not est or est.get("position_local_m") is None:
            return None
        p = np.asarray(est["position_local_m"], float)
        lat = lon = None
        if engine.geo is not None:
            lat, lon, _ = engine.geo.latlon_from_local(p)
        return {"lat": lat, "lon": lon, "position_local": [float(v) for v in p], "yaw_deg": float(est["yaw_deg"]),
                "horizontal_accuracy_m": est.get("horizontal_accuracy_m"), "yaw_accuracy_deg": est.get("yaw_accuracy_deg"),
                "status": str(est.get("status", "ok")), "source": str(est.get("from", "measurement"))}

    @app.post("/v1/sessions", response_model=S.SessionInfo, status_code=201, responses=errors,
              dependencies=auth, tags=["sessions"])
    async def session_create(request: Request, body: Optional[S.SessionCreate] = None):
        """Start a tracking session (an id and its expiry); frames then go to /v1/sessions/{id}/frames."""
        b = body or S.SessionCreate()
        if b.preset is not None:
            engine.config_for(b.preset)
        s = sessions.create(_owner(request), ttl_s=b.ttl_s, preset=b.preset, motion=b.motion)
        return s.info()

    @app.post("/v1/sessions/{session_id}/frames", response_model=S.SessionFrameResponse, responses=errors,
              dependencies=auth, tags=["sessions"])
    async def session_frame(request: Request, session_id: str, body: S.SessionFrameRequest):
        """One frame of a session: the /v1/localize body plus ``t_s`` (and optional ``odometry``);
        the answer is that frame's search result and the filtered pose."""
        owner = _owner(request)
        s = sessions.get(session_id, owner)
        sessions.check_memory()
        if body.preset is None and s.preset is not None:
            body = body.model_copy(update={"preset": s.preset})
        t_arrive = time.perf_counter()
        odom = None if body.odometry is None else (body.odometry.x, body.odometry.y, body.odometry.z, body.odometry.yaw_deg)

        def job(cancel: threading.Event, deadline: float) -> dict:
            from ..api import Prior

            t0 = time.perf_counter()
            if not s.lock.acquire(timeout=max(0.0, deadline - time.monotonic())):
                raise ServiceError(504, "timeout", "the session's previous frame is still running")
            try:
                prep = engine.prepare(body, None)
                try:
                    gnss_xy = np.asarray(prep.prior_pose.position_m[:2], float)
                    gnss_acc = prep.prior.accuracy_m
                    pred = s.tracker.prediction(body.t_s, odom, prep.prior.yaw_deg)
                    prior_from = "gnss"
                    if pred is not None:
                        xy, acc68, yaw, ystd = pred
                        if acc68 <= min(PREDICTION_MAX_ACCURACY_M, gnss_acc or math.inf):
                            pl = np.array([xy[0], xy[1], prep.prior_pose.position_m[2]])
                            prep.prior = Prior(position_model=tuple(float(v) for v in engine.scene.to_model(pl)),
                                               yaw_deg=float(yaw), pitch_deg=prep.prior.pitch_deg, roll_deg=prep.prior.roll_deg,
                                               accuracy_m=max(acc68, 1.0), yaw_accuracy_deg=max(ystd, 2.0),
                                               altitude_accuracy_m=prep.prior.altitude_accuracy_m)  # a stated altitude stays
                            prior_from = "prediction"
                    res = engine.localize(prep, cancel, deadline)
                    try:
                        est = s.tracker.update(res, body.t_s, odometry=odom, yaw_deg=prep.prior.yaw_deg, gnss_xy=gnss_xy,
                                               gnss_accuracy_m=gnss_acc, ok_max_accuracy_m=float(prep.config.ok_max_accuracy_m),
                                               ok_max_yaw_accuracy_deg=float(prep.config.ok_max_yaw_accuracy_deg))
                    except ValueError as e:
                        raise ServiceError(422, "invalid_t_s", str(e)) from None
                    except OverflowError as e:
                        raise ServiceError(409, "session_full", str(e)) from None
                    out = engine.response(prep, res, {"queue_s": t0 - t_arrive})
                    learner.submit(prep, res, client=owner)
                finally:
                    engine.release(prep)
            finally:
                s.lock.release()
            sessions.touch(s)
            out["semvps"].update(session=s.info(), t_s=float(body.t_s), filtered=_track_pose(est), prior_from=prior_from,
                                 restart=est.get("restart"))
            out["semvps"]["timing_s"]["total_s"] = time.perf_counter() - t_arrive
            return out

        return negotiate(request, await run(request, job, body))

    @app.get("/v1/sessions/{session_id}", response_model=S.SessionTrack, responses=track_errors,
             dependencies=auth, tags=["sessions"])
    async def session_track(request: Request, session_id: str):
        """The session's track so far: each frame's measurement, filtered and smoothed pose."""
        s = sessions.get(session_id, _owner(request))

        def work():
            with s.lock:
                need = s.tracker.smoother_work_bytes()  # the smoother's arrays, from the server-wide budget
                if not engine.budget.reserve(need):
                    raise ServiceError(503, "memory_busy", f"smoothing this track needs {need} bytes and the server's "
                                       f"memory budget ({engine.budget.total} bytes) is in use: retry later")
                try:
                    rows = s.tracker.track()
                finally:
                    engine.budget.release(need)
            return [{"t_s": r["t_s"], "measured": _track_pose({**r["measured"], "from": "measurement"}),
                     "filtered": _track_pose(r["filtered"]), "smoothed": _track_pose(r["smoothed"])} for r in rows]

        frames = await asyncio.get_running_loop().run_in_executor(None, work)
        return {"session": s.info(), "frames": frames}

    @app.delete("/v1/sessions/{session_id}", status_code=204, response_class=Response,
                responses=track_errors, dependencies=auth, tags=["sessions"])
    async def session_delete(request: Request, session_id: str):
        """End a session (its track is dropped)."""
        sessions.delete(session_id, _owner(request))
        return Response(status_code=204)
