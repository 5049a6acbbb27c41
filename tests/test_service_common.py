"""Shared helpers of the service tests (no tests here): a live uvicorn server on a free
loopback port, a synthetic query rendered from the model, and OSCP request builders."""

from __future__ import annotations

import atexit
import base64
import importlib
import io
import os
import socket
import threading
import time
from functools import lru_cache

import numpy as np
import pytest

IN_CI = os.environ.get("CI", "").lower() == "true"


def need(module: str, what: str):
    """Import ``module``; skip the tests without it, except in CI (which installs the extras)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        if IN_CI:
            raise
        pytest.skip(f"{module} is not installed ({what})", allow_module_level=True)


fastapi = need("fastapi", "pip install -e '.[service]'")
uvicorn = need("uvicorn", "pip install -e '.[service]'")
httpx = need("httpx", "pip install -e '.[test]'")

SCENE = "synthetic:street:2"
#: Settings of the shared server: tiny searches on 1° panoramas keep a request ~0.3 s.
FAST = dict(allowed_presets=("tiny", "small"), default_preset="tiny", pano_res_deg=1.0, workers=2, timeout_s=30.0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """uvicorn serving ``create_app(scene, **kw)`` in a thread on 127.0.0.1:<free port>."""

    def __init__(self, scene=SCENE, server: dict | None = None, **kw):
        from semvps.service.app import create_app
        from semvps.service.server import uvicorn_config

        self.app = create_app(scene, **kw)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        # the server's own configuration (header / keep-alive timeouts, h11 limits), as `semvps serve` runs it
        cfg = uvicorn_config(self.app, host="127.0.0.1", port=self.port, log_level="warning", **(server or {}))
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self._run, daemon=True, name=f"uvicorn-{self.port}")

    def _run(self) -> None:
        try:
            self.server.run()
        except SystemExit:  # uvicorn's answer to a failed start-up; start() reports it
            pass

    def start(self, timeout_s: float = 60.0) -> "LiveServer":
        self.thread.start()
        t0 = time.monotonic()
        while not self.server.started:
            if not self.thread.is_alive():
                raise RuntimeError("the test server failed to start")
            if time.monotonic() - t0 > timeout_s:
                raise RuntimeError("the test server did not start in time")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)

    def client(self, **kw) -> "httpx.Client":
        """An httpx client of this server; every 200 GeoPose answer it gets is checked against the
        protocol's schema (``geopose_protocol.check_answer``)."""
        from geopose_protocol import check_answer

        hooks = kw.pop("event_hooks", {})
        hooks = {**hooks, "response": [*hooks.get("response", []), check_answer]}
        return httpx.Client(base_url=self.url, timeout=kw.pop("timeout", 60.0), event_hooks=hooks, **kw)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


_shared: dict[str, LiveServer] = {}


def shared_server() -> LiveServer:
    """One server for all service tests (started on first use, stopped at exit)."""
    s = _shared.get("fast")
    if s is None:
        s = LiveServer(SCENE, **FAST).start()
        _shared["fast"] = s
        atexit.register(s.stop)
    return s


@lru_cache(maxsize=1)
def city():
    from semvps.citymodel import synthetic

    return synthetic.make_city("street", 2)


@lru_cache(maxsize=4)
def query_case(seed: int = 1, width: int = 200, height: int = 150):
    """(labels, intrinsics, truth, prior lat/lon, prior heading) for a street point of the model."""
    from semvps.camera import Intrinsics
    from semvps.api import scene_geo
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    c = city()
    rng = np.random.default_rng(seed)
    with RayCaster(c.model) as rc:
        xy = np.asarray(c.sample_street_position(rng, margin_m=3.0), dtype=float)
        zg, _ = ground_below(rc, xy[None])
        geo = scene_geo(c.model)
        conv = geo.grid_convergence_deg(np.array([xy[0], xy[1], 0.0]))
        yaw_true = float(rng.uniform(-180, 180))
        truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), yaw_true + conv, 0.0, 0.0)
        k = Intrinsics.from_fov(120.0, width, height)
        labels = rc.perspective(truth, k).labels
    lat, lon, _ = geo.latlon_from_local(np.array([xy[0] + 0.6, xy[1] - 0.7, 0.0]))
    return labels, k, truth, (lat, lon), yaw_true + 2.0


def png_bytes(arr: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="PNG")
    return buf.getvalue()


def geopose_request(labels=None, k=None, latlon=None, heading=None, *, image: bytes | None = None, fmt: str = "PNG",
                    preset: str = "tiny", **extra) -> dict:
    """An OSCP GeoPose request for the query case (fields overridable)."""
    if labels is None:
        labels, k, _, latlon, heading = query_case()
    data = image if image is not None else png_bytes(labels)
    body = {
        "id": "test-1",
        "timestamp": int(time.time() * 1000),
        "type": "geopose",
        "sensors": [{"id": "cam", "type": "camera"}, {"id": "gnss", "type": "geolocation"}, {"id": "imu", "type": "orientation"}],
        "sensorReadings": {
            "cameraReadings": [{
                "sensorId": "cam", "timestamp": 0, "sequenceNumber": 0, "imageFormat": fmt,
                "size": [int(labels.shape[1]), int(labels.shape[0])],
                "imageBytes": base64.b64encode(data).decode("ascii"),
                "imageOrientation": {"mirrored": False, "rotation": 0},
                "params": {"model": "PINHOLE", "modelParams": [k.fx, k.fy, k.cx, k.cy]},
            }],
            "geolocationReadings": [{"sensorId": "gnss", "timestamp": 0, "latitude": latlon[0], "longitude": latlon[1],
                                     "altitude": None, "accuracy": 1.5}],
            "orientationReadings": [{"sensorId": "imu", "yaw": heading, "pitch": 0.0, "roll": 0.0}],
        },
        "preset": preset,
    }
    body.update(extra)
    return body


@lru_cache(maxsize=2)
def walk_case(n: int = 4, step_m: float = 1.5, width: int = 200, height: int = 150):
    """A walk along the first street of the model: per frame (labels, intrinsics, truth, GNSS
    lat/lon 1 m off, true heading), 1 s apart."""
    from semvps.api import scene_geo
    from semvps.camera import Intrinsics
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    c = city()
    st = c.street_axes[0]
    d = np.asarray(st.direction, float)
    geo = scene_geo(c.model)
    k = Intrinsics.from_fov(120.0, width, height)
    out = []
    with RayCaster(c.model) as rc:
        for i in range(n):
            xy = np.asarray(st.start_xy, float) + (12.0 + step_m * i) * d
            zg, _ = ground_below(rc, xy[None])
            conv = geo.grid_convergence_deg(np.array([xy[0], xy[1], 0.0]))
            yaw_grid = float(np.degrees(np.arctan2(d[0], d[1]))) + 20.0
            truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), yaw_grid, 0.0, 0.0)
            labels = rc.perspective(truth, k).labels
            lat, lon, _ = geo.latlon_from_local(np.array([xy[0] + 0.7, xy[1] - 0.5, 0.0]))
            out.append((labels, k, truth, (lat, lon), yaw_grid - conv))
    return out
