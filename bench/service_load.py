"""Load test of the HTTP service on loopback: N client threads for T seconds (or until
``--max-requests``), requests/s, latency percentiles, errors, and the server's RSS before
and after. Baseline in the same run: ``semvps.localize.localize`` called directly on the
same query (median of 5), so the HTTP + queueing overhead shows as a ratio.

The server is a separate process (``python -m semvps.service``) bound to 127.0.0.1 on a
free port; traffic never leaves loopback; the run is bounded in count and time and stops
the server at the end.

Run: ``.venv/bin/python bench/service_load.py [--clients 4] [--duration-s 120] [--max-requests 1000]``
(writes bench/results/service_load.json).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import median_time, write_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENE = "synthetic:street:2"


def rss_mb(pid: int) -> dict:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":", 1)
                out[k] = int(v.split()[0]) / 1024.0
    return {"rss_mb": out.get("VmRSS"), "peak_rss_mb": out.get("VmHWM")}


def percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    i = min(len(s) - 1, max(0, int(round(q / 100.0 * (len(s) - 1)))))
    return s[i]


def make_query(seed: int = 1):
    """The service tests' query: rendered from the model at a street point, a 200x150 camera."""
    import numpy as np

    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.demo import scene_geo
    from semvps.frames import Pose
    from semvps.render import RayCaster
    from semvps.search.candidates import ground_below

    city = synthetic.make_city("street", 2)
    rng = np.random.default_rng(seed)
    with RayCaster(city.model) as rc:
        xy = np.asarray(city.sample_street_position(rng, margin_m=3.0), dtype=float)
        zg, _ = ground_below(rc, xy[None])
        geo = scene_geo(city.model)
        conv = geo.grid_convergence_deg(np.array([xy[0], xy[1], 0.0]))
        yaw_true = float(rng.uniform(-180, 180))
        truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), yaw_true + conv, 0.0, 0.0)
        k = Intrinsics.from_fov(120.0, 200, 150)
        labels = rc.perspective(truth, k).labels
    p = np.array([xy[0] + 0.6, xy[1] - 0.7, 0.0])
    lat, lon, _ = geo.latlon_from_local(p)
    return city, labels, k, (lat, lon), yaw_true + 2.0, p


def request_body(labels, k, latlon, heading, preset):
    import base64
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(labels).save(buf, format="PNG")
    return {
        "id": "load", "type": "geopose",
        "sensors": [{"id": "cam", "type": "camera"}, {"id": "gnss", "type": "geolocation"}],
        "sensorReadings": {
            "cameraReadings": [{"sensorId": "cam", "imageFormat": "PNG", "imageBytes": base64.b64encode(buf.getvalue()).decode(),
                                "params": {"model": "PINHOLE", "modelParams": [k.fx, k.fy, k.cx, k.cy]}}],
            "geolocationReadings": [{"sensorId": "gnss", "latitude": latlon[0], "longitude": latlon[1], "accuracy": 1.5}],
            "orientationReadings": [{"yaw": heading}],
        },
        "preset": preset,
    }


def main() -> None:
    import httpx

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--duration-s", type=float, default=150.0)
    ap.add_argument("--max-requests", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--queue-size", type=int, default=None, help="default: clients (no 503 in a closed loop)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--pano-res-deg", type=float, default=1.0)
    a = ap.parse_args()
    if not (1 <= a.clients <= 64 and 0 < a.duration_s <= 1800 and 1 <= a.max_requests <= 100_000):
        ap.error("clients 1..64, duration 0..1800 s, max-requests 1..100000")

    city, labels, k, latlon, heading, p_local = make_query()
    body = request_body(labels, k, latlon, heading, a.preset)

    # baseline: localize() in this process on the same input
    from semvps.demo import scene_geo
    from semvps.frames import Pose
    from semvps.localize import localize
    from semvps.render import RayCaster
    from semvps.search.candidates import get_preset

    geo = scene_geo(city.model)
    prior = Pose(tuple(float(v) for v in geo.local_from_latlon(latlon[0], latlon[1], None)),
                 float((heading + geo.grid_convergence_deg(p_local) + 180) % 360 - 180))
    with RayCaster(city.model) as rc:
        t_direct, _ = median_time(lambda: localize(rc, labels, k, prior, get_preset(a.preset), geo=geo,
                                                   pano_res_deg=a.pano_res_deg), repeat=5)
    print(f"baseline: localize() direct {t_direct * 1e3:.0f} ms (median of 5)")

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    qsize = a.clients if a.queue_size is None else a.queue_size
    cmd = [sys.executable, "-m", "semvps.service", "--model", SCENE, "--host", "127.0.0.1", "--port", str(port),
           "--workers", str(a.workers), "--queue-size", str(qsize), "--allow-preset", a.preset, "--default-preset", a.preset,
           "--pano-res-deg", str(a.pano_res_deg), "--log-level", "warning"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() - t0 > 120:
                raise SystemExit(f"server did not start: {proc.stderr.read().decode(errors='replace')[-2000:]}")
            time.sleep(0.1)
        startup_s = time.monotonic() - t0
        with httpx.Client(base_url=url, timeout=60) as c:
            for _ in range(3):  # warm-up
                r = c.post("/v1/localize", json=body)
                r.raise_for_status()
        before = rss_mb(proc.pid)
        print(f"server up in {startup_s:.1f} s; RSS {before['rss_mb']:.0f} MB after warm-up")

        lat: list[float] = []
        codes: dict[int, int] = {}
        transport_errors = [0]
        lock = threading.Lock()
        issued = [0]
        stop_at = time.monotonic() + a.duration_s

        def client() -> None:
            with httpx.Client(base_url=url, timeout=60) as c:
                while time.monotonic() < stop_at:
                    with lock:
                        if issued[0] >= a.max_requests:
                            return
                        issued[0] += 1
                    t = time.perf_counter()
                    try:
                        r = c.post("/v1/localize", json=body)
                        code = r.status_code
                    except httpx.TransportError:
                        with lock:
                            transport_errors[0] += 1
                        continue
                    dt = time.perf_counter() - t
                    with lock:
                        codes[code] = codes.get(code, 0) + 1
                        if code == 200:
                            lat.append(dt)

        t_start = time.perf_counter()
        threads = [threading.Thread(target=client, name=f"client-{i}") for i in range(a.clients)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        wall = time.perf_counter() - t_start
        after = rss_mb(proc.pid)
        with httpx.Client(base_url=url, timeout=10) as c:
            health = c.get("/healthz").json()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)

    n = sum(codes.values())
    ok = codes.get(200, 0)
    res = {
        "config": {"scene": SCENE, "clients": a.clients, "workers": a.workers, "queue_size": qsize, "preset": a.preset,
                   "pano_res_deg": a.pano_res_deg, "query_px": [int(labels.shape[1]), int(labels.shape[0])],
                   "duration_limit_s": a.duration_s, "max_requests": a.max_requests, "cpu_count": os.cpu_count()},
        "baseline_localize_direct_s": t_direct,
        "startup_s": startup_s,
        "requests": n, "ok": ok, "wall_s": wall,
        "requests_per_s": n / wall if wall > 0 else 0.0,
        "ok_per_s": ok / wall if wall > 0 else 0.0,
        "latency_s": {"p50": percentile(lat, 50), "p95": percentile(lat, 95), "p99": percentile(lat, 99),
                      "mean": statistics.fmean(lat) if lat else float("nan"), "max": max(lat) if lat else float("nan")},
        "ratio_p50_over_direct": percentile(lat, 50) / t_direct if lat else float("nan"),
        "status_codes": {str(k): v for k, v in sorted(codes.items())},
        "errors": n - ok + transport_errors[0],
        "transport_errors": transport_errors[0],
        "server_rss_before_mb": before["rss_mb"], "server_rss_after_mb": after["rss_mb"],
        "server_rss_growth_mb": after["rss_mb"] - before["rss_mb"], "server_peak_rss_mb": after["peak_rss_mb"],
        "server_in_flight_after": health["in_flight"],
    }
    path = write_json("service_load", res)
    L = res["latency_s"]
    print(f"{n} requests in {wall:.1f} s with {a.clients} clients / {a.workers} workers: {res['requests_per_s']:.2f} req/s; "
          f"latency p50 {L['p50'] * 1e3:.0f} ms, p95 {L['p95'] * 1e3:.0f} ms, p99 {L['p99'] * 1e3:.0f} ms "
          f"(p50 / direct localize() = {res['ratio_p50_over_direct']:.2f}); errors {res['errors']} {res['status_codes']}")
    print(f"server RSS {before['rss_mb']:.0f} -> {after['rss_mb']:.0f} MB ({res['server_rss_growth_mb']:+.1f} MB), peak {after['peak_rss_mb']:.0f} MB")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
