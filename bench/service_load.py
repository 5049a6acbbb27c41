"""Load test of the HTTP service on loopback: N client threads for T seconds (or until
``--max-requests``), requests/s, latency percentiles (p50/p95/p99), errors, and the server's
RSS before and after. Baseline in the same run: :meth:`semvps.Localizer.localize` called
directly on the same query and configuration (median of 5 for latency; ``workers`` threads
for throughput), so the HTTP + queueing overhead shows as ratios.

* ``--preset auto`` (the default) with ``--accuracy-m`` (10: the issue's goal) searches the
  region the prior's stated accuracy gives; ``--preset tiny`` / ``small`` fixed presets.
* ``--db DB`` serves panoramas from a DB built from the model (``--make-db DB`` first builds
  one around the query covering the region: slow, once).
* ``--sessions N``: N clients, each a tracking session walking a street of the synthetic
  city (``POST /v1/sessions``, then a frame a second of walk time), instead of single requests.
* ``--s3`` (with ``--db``): the same DB copied object by object to a local S3 server (moto,
  a subprocess on 127.0.0.1 that the bench starts and stops) and served from
  ``s3://semvps-bench/NAME`` with an empty ``--cache-dir``, the same load in the same run; then
  restarted on the cache folder that run filled.  It prints the p50 of S3 over disk (the
  memory cache warm after the warm-up) and the cold start of each (the first answer after the
  server process started), and writes them under ``s3`` in the JSON.

Besides the latencies it prints the median of the server's own ``timing_s`` keys (where a
request's time goes: queue, decode, the search levels, refinement), how many answers
escalated the region, the machine's load average at the start and the end, and the server's
RSS sampled every ``--rss-every-s``: the growth over the second half of the run, per 1000
requests (an extrapolation when the run is shorter), next to the growth since the warm-up.

The server is a separate process (``python -m semvps.service``) bound to 127.0.0.1 on a free
port; traffic never leaves loopback; the run is bounded in count and time and stops the
server at the end.

Run: ``.venv/bin/python bench/service_load.py [--clients 2] [--duration-s 60] [--preset auto]
[--db DB [--s3]] [--sessions N]`` (writes bench/results/service_load.json).
"""

from __future__ import annotations

import argparse
import collections
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import median_time, run_threads, server_env, stop_server, wait_healthy, write_json  # noqa: E402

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


def load_avg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    i = min(len(s) - 1, max(0, int(round(q / 100.0 * (len(s) - 1)))))
    return s[i]


def _render(city, rc, geo, xy, yaw_grid, k, offset=(0.6, -0.7)):
    import numpy as np

    from semvps.frames import Pose
    from semvps.search.candidates import ground_below

    zg, _ = ground_below(rc, np.asarray(xy, float)[None])
    conv = geo.grid_convergence_deg(np.array([xy[0], xy[1], 0.0]))
    truth = Pose((float(xy[0]), float(xy[1]), float(zg[0]) + 1.5), float(yaw_grid), 0.0, 0.0)
    labels = rc.perspective(truth, k).labels
    lat, lon, _ = geo.latlon_from_local(np.array([xy[0] + offset[0], xy[1] + offset[1], 0.0]))
    return labels, (lat, lon), float(yaw_grid - conv), truth


STORE_REQUESTS = ("get_requests", "range_requests", "head_requests", "list_requests")


def store_per_answer(before: dict | None, after: dict | None, n: int) -> dict | None:
    """The DB store counters (``/v1/info`` db_cache.store) gained between two readings, per answer."""
    if not before or not after or n <= 0:
        return None
    b, a = before.get("store") or {}, after.get("store") or {}
    return {"store": {k: (a[k] - b.get(k, 0)) / n for k in a if isinstance(a[k], (int, float)) and k != "disk_cache_bytes"},
            "answers": n}


def store_line(cache: dict | None) -> str:
    """Requests by kind, bytes and time in the store of a db_cache reading (or a per-answer one)."""
    st = (cache or {}).get("store")
    if not st:
        return "n/a"
    n = sum(st.get(k, 0) for k in STORE_REQUESTS)
    return (f"{n:.4g} requests (GET {st.get('get_requests', 0):.4g}, of them metadata {st.get('metadata_requests', 0):.4g}; "
            f"range {st.get('range_requests', 0):.4g}, HEAD {st.get('head_requests', 0):.4g}, LIST {st.get('list_requests', 0):.4g}), "
            f"{st.get('bytes_read', 0) / 1024:.4g} KiB, {st.get('store_s', 0) * 1e3:.4g} ms in the store; disk-cache hits "
            f"{st.get('disk_cache_hits', 0):.4g} ({st.get('disk_cache_bytes_read', 0) / 1024:.4g} KiB, "
            f"{st.get('disk_cache_s', 0) * 1e3:.4g} ms)")


def make_queries(n_walk: int = 0, seed: int = 1):
    """The service tests' query (a street point of the model, 200x150 camera) and, for
    sessions, ``n_walk`` frames along the first street (1.5 m apart)."""
    import numpy as np

    from semvps.api import scene_geo
    from semvps.camera import Intrinsics
    from semvps.citymodel import synthetic
    from semvps.render import RayCaster

    city = synthetic.make_city("street", 2)
    geo = scene_geo(city.model)
    k = Intrinsics.from_fov(120.0, 200, 150)
    rng = np.random.default_rng(seed)
    walk = []
    with RayCaster(city.model) as rc:
        xy = np.asarray(city.sample_street_position(rng, margin_m=3.0), dtype=float)
        yaw_true = float(rng.uniform(-180, 180))
        conv = geo.grid_convergence_deg(np.array([xy[0], xy[1], 0.0]))
        labels, latlon, heading, truth = _render(city, rc, geo, xy, yaw_true + conv, k)
        heading = yaw_true + 2.0
        st = city.street_axes[0]
        d = np.asarray(st.direction, float)
        for i in range(n_walk):
            p = np.asarray(st.start_xy, float) + (12.0 + 1.5 * i) * d
            lw, llw, hw, tw = _render(city, rc, geo, p, float(np.degrees(np.arctan2(d[0], d[1]))) + 20.0, k, (0.7, -0.5))
            walk.append((lw, llw, hw, tw))
    return city, labels, k, latlon, heading, truth, walk


def request_body(labels, k, latlon, heading, preset, accuracy_m):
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
            "geolocationReadings": [{"sensorId": "gnss", "latitude": latlon[0], "longitude": latlon[1], "accuracy": accuracy_m}],
            "orientationReadings": [{"yaw": heading}],
        },
        "preset": preset,
    }


def s3_runs(db: Path, env: dict, run_load) -> dict:
    """The same DB copied object by object to a local S3 server (moto, a subprocess on
    127.0.0.1, started and stopped here): served from it with an empty ``--cache-dir`` (the
    load run: warm memory cache after the warm-up), then restarted on the folder that run filled
    (the cold start only)."""
    import tempfile

    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"http://127.0.0.1:{port}"
    moto = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while True:
            try:
                httpx.get(endpoint, timeout=1)
                break
            except httpx.TransportError:
                if moto.poll() is not None or time.monotonic() - t0 > 60:
                    raise SystemExit("the local S3 server (python -m moto.server) did not start")
                time.sleep(0.2)
        s3env = {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                 "AWS_DEFAULT_REGION": "us-east-1"}
        os.environ.update(s3env)  # this process uploads through the same store layer
        os.environ.pop("AWS_ENDPOINT_URL_S3", None)
        for k_ in ("AWS_ENDPOINT_URL_S3", "AWS_PROFILE"):
            env.pop(k_, None)
        from semvps.db import store as S

        bucket, name = "semvps-bench", Path(db).name
        url = f"s3://{bucket}/{name}"
        fs = S.filesystem(S.location(url))
        fs.mkdir(bucket)
        t0 = time.perf_counter()
        files = [f for f in sorted(Path(db).rglob("*")) if f.is_file()]
        for f in files:
            fs.pipe_file(f"{bucket}/{name}/{f.relative_to(db).as_posix()}", f.read_bytes())
        upload_s = time.perf_counter() - t0
        n_bytes = sum(f.stat().st_size for f in files)
        print(f"copied {db} to {url} on {endpoint}: {len(files)} objects, {n_bytes / 2**20:.1f} MiB in {upload_s:.1f} s")
        with tempfile.TemporaryDirectory(prefix="semvps-bench-cache-") as cache:
            warm = run_load(url, {**env, **s3env}, "s3", ["--cache-dir", cache])
            restart = run_load(url, {**env, **s3env}, "s3 restarted", ["--cache-dir", cache], load=False)
        return {"url": url, "endpoint": endpoint, "objects": len(files), "bytes": n_bytes, "upload_s": upload_s,
                "warm": warm, "restart": restart}
    finally:
        moto.terminate()
        moto.wait(30)


def main() -> None:
    import httpx
    import numpy as np

    import semvps

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--max-requests", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--queue-size", type=int, default=None, help="default: clients (no 503 in a closed loop)")
    ap.add_argument("--preset", default="auto")
    ap.add_argument("--accuracy-m", type=float, default=10.0, help="the prior's stated accuracy (auto: the region)")
    ap.add_argument("--pano-res-deg", type=float, default=1.0)
    ap.add_argument("--db", type=Path, default=None, help="panorama DB built from the model")
    ap.add_argument("--make-db", type=Path, default=None, help="build a DB around the query first (then serve it)")
    ap.add_argument("--s3", action="store_true", help="also serve the same DB from a local S3 server (moto on 127.0.0.1, "
                    "started here) with --cache-dir, then restart it on the filled cache: p50 and cold start against the disk")
    ap.add_argument("--sessions", type=int, default=0, help="N session clients walking a street (replaces --clients)")
    ap.add_argument("--warmup", type=int, default=3, help="requests before the RSS 'before' figure")
    ap.add_argument("--rss-every-s", type=float, default=1.0, help="RSS sampling period of the server")
    ap.add_argument("--server-env", action="append", default=[], metavar="NAME=VALUE",
                    help="environment variable for the server process (repeatable; e.g. MALLOC_ARENA_MAX=8)")
    a = ap.parse_args()
    if not (1 <= a.clients <= 64 and 0 < a.duration_s <= 1800 and 1 <= a.max_requests <= 100_000 and 0 <= a.sessions <= 64):
        ap.error("clients 1..64, sessions 0..64, duration 0..1800 s, max-requests 1..100000")
    n_clients = a.sessions or a.clients
    load_start = load_avg()

    city, labels, k, latlon, heading, truth, walk = make_queries(20 if a.sessions else 0)
    acc = a.accuracy_m if a.accuracy_m > 0 else None
    body = request_body(labels, k, latlon, heading, a.preset, a.accuracy_m)
    db = a.db
    build_s = None
    if a.make_db is not None:
        from semvps.db.area import Area
        from semvps.db.build import build_database
        from semvps.search.region import radius_from_accuracy_m

        r = (radius_from_accuracy_m(acc)[0] if acc else 40.0) * 1.6 + 3.0  # the region and its escalation ring
        pts = [truth.position_m[:2]] + [w[3].position_m[:2] for w in walk]
        c = np.mean(pts, axis=0)
        r += float(max(np.hypot(*(np.asarray(p) - c)) for p in pts))
        t0 = time.perf_counter()
        build_database(city.model, Area.disc(c, r), out=a.make_db, spacing_m=1.0, pano_res_deg=a.pano_res_deg,
                       levels_deg=(2.0, 4.0), n_workers=2)
        build_s = time.perf_counter() - t0
        db = a.make_db
        print(f"built {db} (disc {r:.0f} m) in {build_s:.0f} s")

    # baseline: the public engine in this process on the same input and configuration
    cfg = semvps.CONFIGS[a.preset].with_(pano_res_deg=a.pano_res_deg, working_width_px=250)
    geo = semvps.api.scene_geo(city.model)
    p_local = geo.local_from_latlon(latlon[0], latlon[1], None)
    prior = semvps.Prior(latlon=latlon, yaw_deg=float((heading + geo.grid_convergence_deg(p_local) + 180) % 360 - 180),
                         accuracy_m=acc)
    with semvps.Localizer(city.model, db=db) as loc:
        t_direct, _ = median_time(lambda: loc.localize((labels, k), prior, cfg), repeat=5)
        n_tp = 3 * a.workers
        t0 = time.perf_counter()
        ths = [threading.Thread(target=lambda: [loc.localize((labels, k), prior, cfg) for _ in range(3)]) for _ in range(a.workers)]
        for th in ths:
            th.start()
        for th in ths:
            th.join()
        direct_rps = n_tp / (time.perf_counter() - t0)
    print(f"baseline: Localizer.localize direct {t_direct * 1e3:.0f} ms (median of 5), {direct_rps:.2f} req/s "
          f"with {a.workers} threads")

    def c_info(url: str, key: str) -> dict | None:
        """The server's DB cache counters (``/v1/info`` scene.db_cache)."""
        with httpx.Client(base_url=url, timeout=10, headers={"X-API-Key": key}) as c:
            return (c.get("/v1/info").json().get("scene") or {}).get("db_cache")

    def run_load(db, env: dict, label: str, extra_args: list[str], load: bool = True) -> dict:
        """Start a server on ``db``, warm it up and (``load``) run the clients; its figures."""
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        qsize = n_clients if a.queue_size is None else a.queue_size
        cmd = [sys.executable, "-m", "semvps.service", "--model", SCENE, "--host", "127.0.0.1", "--port", str(port),
               "--workers", str(a.workers), "--queue-size", str(qsize), "--allow-preset", a.preset, "--default-preset", a.preset,
               "--pano-res-deg", str(a.pano_res_deg), "--log-level", "warning", "--max-sessions", str(max(64, n_clients))]
        # one API key per client: the server allows 16 sessions per key (each phone its own key)
        keys = [f"bench-client-{i}" for i in range(n_clients)]
        cmd += ["--api-key", ",".join(keys)]
        if db is not None:
            cmd += ["--db", str(db)]
        cmd += extra_args
        t_popen = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
        url = f"http://127.0.0.1:{port}"
        errors_seen: list[str] = []
        try:
            startup_s = wait_healthy(url, proc)
            with httpx.Client(base_url=url, timeout=120, headers={"X-API-Key": keys[0]}) as c:
                for i in range(max(1, a.warmup)):  # warm-up; the first answer after the start is the cold start
                    r = c.post("/v1/localize", json=body)
                    r.raise_for_status()
                    if i == 0:
                        first_answer_s = time.monotonic() - t_popen
                        cold_latency_s = r.elapsed.total_seconds()
            before = rss_mb(proc.pid)
            cache_warm = c_info(url, keys[0])  # the store's counters after the start and the warm-up requests
            print(f"{label}: server up in {startup_s:.1f} s, first answer {first_answer_s:.1f} s after the start "
                  f"({cold_latency_s * 1e3:.0f} ms); RSS {before['rss_mb']:.0f} MB after warm-up")
            if not load:
                print(f"{label}: store through the warm-up: {store_line(cache_warm)}")
                return {"startup_s": startup_s, "first_answer_s": first_answer_s, "first_request_s": cold_latency_s,
                        "db_cache": cache_warm}

            lat: list[float] = []
            codes: dict[int, int] = {}
            server_t: dict[str, list[float]] = collections.defaultdict(list)
            escalated = [0]
            rss_samples: list[tuple[int, float]] = []  # (requests answered, RSS MB)
            transport_errors = [0]
            pos_err: list[float] = []
            lock = threading.Lock()
            issued = [0]
            stop_at = time.monotonic() + a.duration_s
            walk_bodies = [request_body(w[0], k, w[1], w[2], a.preset, a.accuracy_m) for w in walk]

            def take() -> bool:
                with lock:
                    if issued[0] >= a.max_requests or time.monotonic() >= stop_at:
                        return False
                    issued[0] += 1
                    return True

            def record(code, dt, err=None, text="", js=None):
                with lock:
                    codes[code] = codes.get(code, 0) + 1
                    if code == 200:
                        lat.append(dt)
                        if js is not None:
                            for key, v in (js["semvps"].get("timing_s") or {}).items():
                                if isinstance(v, (int, float)):
                                    server_t[key].append(float(v))
                            if (js["semvps"].get("search") or {}).get("escalations"):
                                escalated[0] += 1
                        if err is not None:
                            pos_err.append(err)
                    elif len(errors_seen) < 5:
                        errors_seen.append(f"{code}: {text[:200]}")

            def client(ci: int) -> None:
                with httpx.Client(base_url=url, timeout=120, headers={"X-API-Key": keys[ci]}) as c:
                    while take():
                        t = time.perf_counter()
                        try:
                            r = c.post("/v1/localize", json=body)
                        except httpx.TransportError:
                            with lock:
                                transport_errors[0] += 1
                            continue
                        dt = time.perf_counter() - t
                        record(r.status_code, dt, text=r.text, js=r.json() if r.status_code == 200 else None)

            def session_client(ci: int) -> None:
                with httpx.Client(base_url=url, timeout=120, headers={"X-API-Key": keys[ci]}) as c:
                    r = c.post("/v1/sessions", json={"preset": a.preset})
                    if r.status_code != 201:
                        record(r.status_code, 0.0, text=f"POST /v1/sessions: {r.text}")
                        return
                    sid = r.json()["id"]
                    i, step, t_s = ci % len(walk), 1, 0.0
                    while take():
                        b = dict(walk_bodies[i], t_s=t_s)
                        t = time.perf_counter()
                        try:
                            r = c.post(f"/v1/sessions/{sid}/frames", json=b)
                        except httpx.TransportError:
                            with lock:
                                transport_errors[0] += 1
                            continue
                        dt = time.perf_counter() - t
                        err = None
                        js = r.json() if r.status_code == 200 else None
                        if js is not None and js["semvps"].get("filtered"):
                            f = np.asarray(js["semvps"]["filtered"]["position_local"][:2])
                            err = float(np.hypot(*(f - np.asarray(walk[i][3].position_m[:2]))))
                        record(r.status_code, dt, err, r.text, js)
                        if not 0 <= i + step < len(walk):
                            step = -step
                        i += step
                        t_s += 1.0
                    c.get(f"/v1/sessions/{sid}")
                    c.delete(f"/v1/sessions/{sid}")

            done = threading.Event()

            def sample_rss() -> None:
                while not done.wait(a.rss_every_s):
                    with lock:
                        n_ok = codes.get(200, 0)
                    rss_samples.append((n_ok, rss_mb(proc.pid)["rss_mb"]))

            target = session_client if a.sessions else client
            threads = [threading.Thread(target=target, args=(i,), name=f"client-{i}") for i in range(n_clients)]
            wall = run_threads(threads, threading.Thread(target=sample_rss, name="rss", daemon=True), done)
            after = rss_mb(proc.pid)
            rss_samples.append((codes.get(200, 0), after["rss_mb"]))
            with httpx.Client(base_url=url, timeout=10, headers={"X-API-Key": keys[0]}) as c:
                health = c.get("/healthz").json()
            db_cache = c_info(url, keys[0])
        finally:
            stop_server(proc)

        n = sum(codes.values())
        ok = codes.get(200, 0)
        load_end = load_avg()
        # RSS growth over the second half of the run (past the caches' filling), per 1000 requests
        half = [(k_, v) for k_, v in rss_samples if k_ >= ok / 2]
        slope = None
        if len(half) >= 2 and half[-1][0] > half[0][0]:
            ks, vs = np.array(half, float).T
            slope = float(np.polyfit(ks, vs, 1)[0]) * 1000.0 if len(set(ks)) > 1 else None
        breakdown = {key: statistics.median(v) for key, v in sorted(server_t.items()) if v}
        res = {
            "config": {"scene": SCENE, "clients": a.clients, "sessions": a.sessions, "workers": a.workers, "queue_size": qsize,
                       "preset": a.preset, "accuracy_m": a.accuracy_m, "pano_res_deg": a.pano_res_deg,
                       "db": None if db is None else str(db), "db_build_s": build_s,
                       "server_args": extra_args,
                       "query_px": [int(labels.shape[1]), int(labels.shape[0])], "duration_limit_s": a.duration_s,
                       "max_requests": a.max_requests, "cpu_count": os.cpu_count()},
            "baseline_localize_direct_s": t_direct,
            "baseline_direct_requests_per_s": direct_rps,
            "startup_s": startup_s, "first_answer_s": first_answer_s, "first_request_s": cold_latency_s,
            "db_cache": db_cache,
            "db_cache_after_warm_up": cache_warm,
            "db_store_per_answer": store_per_answer(cache_warm, db_cache, ok),
            "requests": n, "ok": ok, "wall_s": wall,
            "requests_per_s": n / wall if wall > 0 else 0.0,
            "ok_per_s": ok / wall if wall > 0 else 0.0,
            "throughput_ratio_direct_over_service": direct_rps / (ok / wall) if ok else float("nan"),
            "latency_s": {"p50": percentile(lat, 50), "p95": percentile(lat, 95), "p99": percentile(lat, 99),
                          "mean": statistics.fmean(lat) if lat else float("nan"), "max": max(lat) if lat else float("nan")},
            "ratio_p50_over_direct": percentile(lat, 50) / t_direct if lat else float("nan"),
            "session_filtered_error_m": {"p50": percentile(pos_err, 50), "p95": percentile(pos_err, 95)} if pos_err else None,
            "status_codes": {str(k_): v for k_, v in sorted(codes.items())},
            "errors": n - ok + transport_errors[0],
            "error_samples": errors_seen,
            "transport_errors": transport_errors[0],
            "server_rss_before_mb": before["rss_mb"], "server_rss_after_mb": after["rss_mb"],
            "server_rss_growth_mb": after["rss_mb"] - before["rss_mb"], "server_peak_rss_mb": after["peak_rss_mb"],
            "server_in_flight_after": health["in_flight"],
            "server_rss_growth_second_half_mb_per_1000": slope,
            "server_rss_samples": rss_samples,
            "server_timing_median_s": breakdown,
            "escalated": escalated[0],
            "load_average_start": load_start, "load_average_end": load_end,
        }
        L = res["latency_s"]
        what = f"{a.sessions} sessions" if a.sessions else f"{a.clients} clients"
        print(f"{label}: {n} requests in {wall:.1f} s with {what} / {a.workers} workers, preset {a.preset}"
              f"{' + DB' if db else ''}: {res['requests_per_s']:.2f} req/s (direct {direct_rps:.2f}, ratio "
              f"{res['throughput_ratio_direct_over_service']:.2f}); latency p50 {L['p50'] * 1e3:.0f} ms, p95 {L['p95'] * 1e3:.0f} ms, "
              f"p99 {L['p99'] * 1e3:.0f} ms (p50 / direct = {res['ratio_p50_over_direct']:.2f}); errors {res['errors']} "
              f"{res['status_codes']}")
        if res["session_filtered_error_m"]:
            print(f"filtered position error p50 {res['session_filtered_error_m']['p50']:.2f} m, "
                  f"p95 {res['session_filtered_error_m']['p95']:.2f} m")
        print(f"server RSS {before['rss_mb']:.0f} -> {after['rss_mb']:.0f} MB ({res['server_rss_growth_mb']:+.1f} MB over {ok} "
              f"answers), peak {after['peak_rss_mb']:.0f} MB; second half: "
              + (f"{slope:+.1f} MB per 1000 answers" + (" (extrapolated)" if ok < 1000 else "") if slope is not None else "n/a"))
        keys = ["queue_s", "decode_s", "localize_s", "candidates_s", "query_s", "level0_s", "level1_s", "level2_s", "level3_s",
                "exact_s", "panoramas_s", "refine_s", "total_s"]
        print("server timing medians (ms): " + ", ".join(f"{key[:-2]} {breakdown[key] * 1e3:.0f}" for key in keys if key in breakdown)
              + f"; escalated {escalated[0]} of {ok}")
        if db_cache:
            print(f"{label}: store through the warm-up: {store_line(cache_warm)}; per answer under load: "
                  f"{store_line(res['db_store_per_answer'])}")
        print(f"load average (1/5/15 min): start {load_start}, end {load_end}")
        for e in errors_seen:
            print("  error:", e)
        return res

    env = server_env(a.server_env, ap.error)
    res = run_load(db, env, "disk" if db is not None else "no DB", [])
    if a.s3:
        if db is None:
            ap.error("--s3 needs --db DB (or --make-db DB): the DB on disk that is copied to the local S3 server")
        res["s3"] = s3_runs(db, env, run_load)
        r = res["s3"]["warm"]
        res["ratio_p50_s3_over_disk"] = r["latency_s"]["p50"] / res["latency_s"]["p50"]
        print(f"s3 / disk: p50 {r['latency_s']['p50'] * 1e3:.0f} / {res['latency_s']['p50'] * 1e3:.0f} ms = "
              f"{res['ratio_p50_s3_over_disk']:.2f}x (goal <= 1.2x); cold start (first answer after the start): disk "
              f"{res['first_answer_s']:.1f} s, s3 {r['first_answer_s']:.1f} s (empty --cache-dir), s3 restarted "
              f"{res['s3']['restart']['first_answer_s']:.1f} s (filled --cache-dir)")
    path = write_json("service_load", res)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
