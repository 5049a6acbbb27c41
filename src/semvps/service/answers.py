"""The service's answers: the GeoPose response of a localization, and the images and
likelihood grid the viewer fetches later (``GET /v1/results/{id}``), kept in a bounded
store.  Functions of the :class:`~semvps.service.engine.Engine` (its geo frame, scene,
caster and result store) so that the engine keeps the request side only."""

from __future__ import annotations

import base64
import io
import math
import threading
import time
import uuid
from collections import OrderedDict

import numpy as np

from ..frames import wrap_deg
from . import geopose as gp

__all__ = ["HEIGHT_DATUM", "SEMVPS_KEY", "ResultStore", "extras", "protocol_response", "response", "visualize"]

#: the one key of ours beside the protocol's objects in a GeoPose response
SEMVPS_KEY = "semvps"
HEIGHT_DATUM = "the model's vertical datum (heights pass through unchanged; usually orthometric, not the WGS84 ellipsoid)"


class ResultStore:
    """The last ``capacity`` visualised results (for GET /v1/results/{id}), thread-safe."""

    def __init__(self, capacity: int = 32):
        self.capacity = max(0, int(capacity))
        self._d: OrderedDict[str, dict] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, rid: str, data: dict) -> None:
        if self.capacity == 0:
            return
        with self._lock:
            self._d[rid] = data
            self._d.move_to_end(rid)
            while len(self._d) > self.capacity:
                self._d.popitem(last=False)

    def get(self, rid: str) -> dict | None:
        with self._lock:
            return self._d.get(rid)


def _png_bytes(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG")
    return buf.getvalue()


def _depth_json(depth_m: np.ndarray | None) -> dict | None:
    """The model's depth at the answer as a 16-bit PNG of millimetres (0 = sky or beyond 65.5 m)."""
    if depth_m is None:
        return None
    from PIL import Image

    from ..render import depth_mm_uint16

    d = np.asarray(depth_m, dtype=np.float64)
    fin = np.isfinite(d)
    mm = depth_mm_uint16(d)
    buf = io.BytesIO()
    Image.fromarray(mm).save(buf, format="PNG")
    return {"width": int(d.shape[1]), "height": int(d.shape[0]), "encoding": "png16", "unit": "mm along the pixel's ray",
            "png_base64": base64.b64encode(buf.getvalue()).decode("ascii"),
            "min_m": float(d[fin].min()) if fin.any() else None, "median_m": float(np.median(d[fin])) if fin.any() else None}


def response(engine, prep, res, timing: dict[str, float]) -> dict:
    """The GeoPose response (a dict shaped as schemas.GeoPoseResponse): :func:`protocol_response`."""
    pose = res.pose
    conv = engine.geo.grid_convergence_deg(pose.position_m) if engine.geo is not None else None
    q, q_gl = gp.geopose_quaternions(pose.world_from_camera, conv or 0.0)
    lat, lon, h = res.latlon_h if res.latlon_h else (None, None, float(res.position_model_m[2]))
    acc = gp.likelihood_spread(res.search)
    if getattr(res, "uncertainty", None) is not None:  # the posterior's (semvps.uncertainty), calibrated
        u = res.uncertainty
        acc.update(horizontal_m=u.horizontal_accuracy_m, yaw_deg=u.yaw_accuracy_deg,
                   spread_m=u.status_spread_m,
                   method=("the refined basin's measured precision mixed with the posterior (likelihood^beta x GNSS prior), "
                           "semvps.local_accuracy; the status reads spread_m" if u.basin else
                           "posterior (likelihood^beta x GNSS prior), semvps.uncertainty"))
    geopose = None
    if lat is not None and res.status != "failed":
        geopose = {"position": {"lat": lat, "lon": lon, "h": h},
                   "quaternion": dict(zip("xyzw", q))}
    t = {k: float(v) for k, v in res.timing_s.items() if isinstance(v, (int, float)) and math.isfinite(v)}
    t["localize_s"] = t.pop("total_s", 0.0)
    t.update(timing)
    t["decode_s"] = prep.decode_s
    s = res.scores
    pr = prep.prior_pose
    rep = res.search_report.to_json() if getattr(res, "search_report", None) is not None else None
    search = None if rep is None else {"region": rep["region"], "escalations": rep["escalations"], "levels": rep["levels"]}
    extras = {
        "status": res.status,
        "reason": res.reason,
        "accuracy": acc,
        "scores": {k: float(s[k]) for k in ("dice", "jaccard", "bf", "likelihood")},
        "disagreement": float(res.disagreement),
        "candidates_evaluated": int(res.candidates_evaluated),
        "positions_evaluated": int(len(res.search.candidates.positions_m)),
        "preset": str(res.preset or prep.config.name),
        "scorer": str(res.scorer),
        "method": str(getattr(res, "method", prep.config.method)),
        "search": search,
        "classes_used": None if res.classes_used is None else [str(c) for c in res.classes_used],
        "class_set": getattr(res, "class_set", None),
        "depth": _depth_json(res.depth_m),
        "working_size_px": [int(v) for v in res.working_size_px],
        "timing_s": t,
        "pose": {
            "lat": lat, "lon": lon, "h": h,
            "yaw_deg": float(pose.yaw_deg), "pitch_deg": float(pose.pitch_deg), "roll_deg": float(pose.roll_deg),
            "yaw_true_deg": float(wrap_deg(pose.yaw_deg - conv)) if conv is not None else None,
            "grid_convergence_deg": conv,
            "position_model": [float(v) for v in res.position_model_m],
            "position_local": [float(v) for v in pose.position_m],
            "crs": res.crs,
            "height_datum": HEIGHT_DATUM,
            "quaternion_frame": gp.QUATERNION_FRAME,
            "quaternion_opengl": dict(zip("xyzw", q_gl)),
        },
        "prior": {
            "lat": prep.prior_latlon[0] if prep.prior_latlon else None,
            "lon": prep.prior_latlon[1] if prep.prior_latlon else None,
            "position_local": [float(v) for v in pr.position_m],
            "yaw_deg": None if prep.prior.yaw_deg is None else float(pr.yaw_deg),
            "pitch_deg": float(pr.pitch_deg), "roll_deg": float(pr.roll_deg),
            "accuracy_m": prep.prior.accuracy_m, "yaw_accuracy_deg": prep.prior.yaw_accuracy_deg,
            "source": prep.prior_source,
            "position_source": "gnss" if prep.motion is None else prep.motion.source,
            "motion": None if prep.motion is None else prep.motion.to_json(),
        },
        "warnings": list(prep.warnings),
        "result_id": None,
        "result_url": None,
    }
    return protocol_response(prep.request_id, geopose, acc["horizontal_m"], acc["yaw_deg"], extras)


def protocol_response(request_id: str, geopose: dict | None, position_m: float, orientation_deg: float,
                      extras: dict) -> dict:
    """The OSCP ``GeoPoseResp``: exactly the protocol's keys (``id``, ``timestamp`` in ms, ``type``,
    ``geopose`` {position {lat, lon, h}, quaternion {x, y, z, w}}, ``accuracy`` {position, orientation})
    and one key of ours beside them, ``semvps``, holding everything else (status, the detailed
    accuracy, scores, search, timing, pose detail, prior, warnings). ``geopose`` is null when no pose
    was found (status ``failed``, or a scene without CRS)."""
    return {
        "id": request_id,
        "timestamp": int(time.time() * 1000),
        "type": "geopose",
        "geopose": geopose,
        "accuracy": {"position": float(position_m), "orientation": float(orientation_deg)},
        SEMVPS_KEY: extras,
    }


def extras(answer: dict) -> dict:
    """Our part of a GeoPose response (``answer["semvps"]``): status, scores, pose detail, ..."""
    return answer[SEMVPS_KEY]


def visualize(engine, prep, res, response: dict) -> str:
    """Keep the images and the likelihood grid of a result for GET /v1/results/{id}."""
    from ..query import resample_labels_nearest
    from ..viz import disagreement_rgb

    cs = engine.scene.class_set
    q = getattr(res, "query_labels", None)
    cand = getattr(res, "best_labels", None)
    if q is None or cand is None:
        kk = getattr(res, "intrinsics", None)
        if kk is None:
            k = prep.intrinsics
            kk = k.scaled(res.working_size_px[0] / k.width)
        q = resample_labels_nearest(prep.labels, kk.width, kk.height)
        cand = engine.caster.perspective(res.pose, kk).labels
    c = res.search.candidates
    vals = res.search.position_likelihood()
    rid = uuid.uuid4().hex
    pngs = {"query": _png_bytes(cs.colorize(q)), "candidate": _png_bytes(cs.colorize(cand)),
            "disagreement": _png_bytes(disagreement_rgb(q, cand))}
    radius = res.region_radius_m if getattr(res, "region_radius_m", None) else float(np.max(np.hypot(
        *(np.asarray(c.positions_m)[:, :2] - np.asarray(prep.prior_pose.position_m[:2])).T)) if len(c.positions_m) else 0.0)
    data = {
        "id": rid,
        "response": response,
        "png": pngs,
        "heatmap": {"grid_ij": np.asarray(c.grid_ij).astype(int).tolist(), "spacing_m": float(c.spacing_m),
                    "values": [float(v) for v in vals], "best_index": int(res.search.best_position_index),
                    "label": "likelihood (eq. 20), best over rotations"},
        "candidates": {"positions_local": np.round(np.asarray(c.positions_m)[:, :2], 3).tolist(),
                       "values": [float(v) for v in vals], "radius_m": float(radius)},
    }
    engine.results.put(rid, data)
    return rid
