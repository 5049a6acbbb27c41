"""Sessions shared by service replicas through Redis (issue 22, item 3): ``--sessions`` clients,
each a tracking session walking a street of the synthetic city, ``--frames`` frames each, sent
to one server with in-process sessions, then alternating frame by frame between two replicas
on one Redis (``serve --session-store redis://``), in the same run.

    nice .venv/bin/python bench/redis_sessions.py [--sessions 2] [--frames 100] [--preset tiny] [--baseline-twice]

Everything on 127.0.0.1: a redis-server (Debian's, ``make redis``) and the servers
(``python -m semvps.service``) are subprocesses started and stopped here.  It prints the errors,
whether every filtered pose of the replicas equals the single server's (bit for bit, and to float precision:
1e-6 m / 1e-6 deg, the same status: concurrent requests may sum in another order), and the
p50 latency of a frame with each store and their ratio (goal: within 1.2x); the JSON (with
versions and machine) goes to bench/results/redis_sessions.json.  ``--baseline-twice`` runs the
in-process server a second time: with 2 concurrent sessions one server's own filtered poses
move ~1e-8 m between runs (measured; 1 session: bit-identical), and over 100 frames such a
difference can tip the filter into another mode, so compare the replicas' difference with that.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import stop_server, wait_healthy, write_json
from service_load import SCENE, make_queries, request_body

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(a, keys: list[str], store: str | None):
    port = free_port()
    cmd = [sys.executable, "-m", "semvps.service", "--model", SCENE, "--host", "127.0.0.1", "--port", str(port),
           "--workers", "2", "--allow-preset", a.preset, "--default-preset", a.preset, "--pano-res-deg", "1.0",
           "--log-level", "warning", "--api-key", ",".join(keys)]
    if store:
        cmd += ["--session-store", store]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    wait_healthy(url, proc)
    return proc, url


def run_sessions(a, urls: list[str], keys: list[str], bodies: list[dict]) -> dict:
    """Each session client sends its frames, frame i to urls[i % len(urls)]; latencies, errors, filtered poses."""
    import httpx

    lat: list[float] = []
    errors: list[str] = []
    poses: dict[int, list] = {}
    lock = threading.Lock()

    def client(ci: int) -> None:
        cs = [httpx.Client(base_url=u, timeout=120, headers={"X-API-Key": keys[ci]}) for u in urls]
        try:
            r = cs[0].post("/v1/sessions", json={"preset": a.preset})
            if r.status_code != 201:
                errors.append(f"create: {r.status_code} {r.text[:200]}")
                return
            sid, out = r.json()["id"], []
            i, step = ci % len(bodies), 1
            for n in range(a.frames):
                b = dict(bodies[i], t_s=float(n))
                t = time.perf_counter()
                r = cs[n % len(cs)].post(f"/v1/sessions/{sid}/frames", json=b)
                dt = time.perf_counter() - t
                with lock:
                    if r.status_code == 200:
                        lat.append(dt)
                        out.append(r.json()["semvps"]["filtered"])
                    else:
                        errors.append(f"frame {n}: {r.status_code} {r.text[:200]}")
                        out.append(None)
                if not 0 <= i + step < len(bodies):
                    step = -step
                i += step
            cs[-1].delete(f"/v1/sessions/{sid}")
            poses[ci] = out
        finally:
            for c in cs:
                c.close()

    ths = [threading.Thread(target=client, args=(i,)) for i in range(a.sessions)]
    t0 = time.perf_counter()
    for th in ths:
        th.start()
    for th in ths:
        th.join()
    wall = time.perf_counter() - t0
    return {"frames": len(lat), "errors": len(errors), "error_samples": errors[:5], "wall_s": wall,
            "p50_s": statistics.median(lat) if lat else float("nan"),
            "p95_s": sorted(lat)[int(0.95 * (len(lat) - 1))] if lat else float("nan"), "poses": poses}


def differences(p: dict, q: dict) -> tuple[float, float, bool]:
    """(max position difference m, max yaw difference deg, every status the same) of two runs' filtered poses."""
    dpos, dyaw, status_same = 0.0, 0.0, True
    for ci in p:
        for x, y in zip(p[ci], q.get(ci, [])):
            if x is None or y is None:
                status_same &= x is y
                continue
            dpos = max(dpos, max(abs(u - v) for u, v in zip(x["position_local"], y["position_local"])))
            dyaw = max(dyaw, abs(x["yaw_deg"] - y["yaw_deg"]))
            status_same &= x["status"] == y["status"]
    return dpos, dyaw, status_same


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--walk", type=int, default=20, help="distinct frames along the street (walked back and forth)")
    ap.add_argument("--baseline-twice", action="store_true",
                    help="run the in-process server twice too: how far one server's own answers move between runs")
    a = ap.parse_args()
    if shutil.which("redis-server") is None:
        raise SystemExit("redis-server is missing: make redis")
    load0 = os.getloadavg()
    city, labels, k, latlon, heading, truth, walk = make_queries(a.walk)
    bodies = []
    for w in walk:
        b = request_body(w[0], k, w[1], w[2], a.preset, 3.0)
        b["preset"] = a.preset
        bodies.append(b)
    keys = [f"bench-{i}" for i in range(a.sessions)]
    rport = free_port()
    rproc = subprocess.Popen(["redis-server", "--bind", "127.0.0.1", "--port", str(rport), "--save", "", "--appendonly", "no"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = []
    try:
        p, u = start_server(a, keys, None)
        procs.append(p)
        single = run_sessions(a, [u], keys, bodies)
        stop_server(p)
        again = None
        if a.baseline_twice:
            p, u = start_server(a, keys, None)
            procs.append(p)
            again = run_sessions(a, [u], keys, bodies)
            stop_server(p)
        store = f"redis://127.0.0.1:{rport}/0"
        pa, ua = start_server(a, keys, store)
        procs.append(pa)
        pb, ub = start_server(a, keys, store)
        procs.append(pb)
        pair = run_sessions(a, [ua, ub], keys, bodies)
    finally:
        for p in procs:
            if p.poll() is None:
                stop_server(p)
        rproc.terminate()
        rproc.wait(10)
    same = single["poses"] == pair["poses"]
    dpos, dyaw, status_same = differences(single["poses"], pair["poses"])
    close = status_same and dpos < 1e-6 and dyaw < 1e-6
    own = None
    if again is not None:
        d = differences(single["poses"], again["poses"])
        own = {"bit_identical": single["poses"] == again["poses"], "max_position_difference_m": d[0],
               "max_yaw_difference_deg": d[1], "same_status": d[2], "p50_s": again["p50_s"]}
        print(f"in-process server run twice: bit-identical {own['bit_identical']}, max difference {d[0]:.1e} m, {d[1]:.1e} deg")
    first_diff = None
    for ci in sorted(single["poses"]):
        for n, (x, y) in enumerate(zip(single["poses"][ci], pair["poses"].get(ci, []))):
            if x != y:
                first_diff = {"session": ci, "frame": n, "in_process": x, "redis": y}
                break
        if first_diff:
            break
    ratio = pair["p50_s"] / single["p50_s"]
    load1 = os.getloadavg()
    for name, r in (("in-process, 1 server", single), ("redis, 2 replicas alternating", pair)):
        print(f"{name}: {r['frames']} frames, {r['errors']} errors, p50 {r['p50_s'] * 1e3:.0f} ms, p95 {r['p95_s'] * 1e3:.0f} ms, "
              f"{r['wall_s']:.1f} s")
    print(f"filtered poses bit-identical: {same}; equal to float precision (< 1e-6 m, 1e-6 deg, same status): {close} "
          f"(max difference {dpos:.1e} m, {dyaw:.1e} deg); p50 redis / in-process = {ratio:.2f}x (goal <= 1.2x); "
          f"load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end ({os.cpu_count()} CPUs)")
    if first_diff:
        print(f"first difference: session {first_diff['session']}, frame {first_diff['frame']}: {first_diff['in_process']} "
              f"vs {first_diff['redis']}")
    for e in single["error_samples"] + pair["error_samples"]:
        print("  error:", e)
    res = {"sessions": a.sessions, "frames_per_session": a.frames, "preset": a.preset, "scene": SCENE,
           "in_process": {k_: v for k_, v in single.items() if k_ != "poses"},
           "redis_two_replicas": {k_: v for k_, v in pair.items() if k_ != "poses"},
           "poses_identical": same, "poses_equal_to_float_precision": close, "in_process_twice": own,
           "max_position_difference_m": dpos, "max_yaw_difference_deg": dyaw, "first_difference": first_diff, "ratio_p50": ratio,
           "loadavg_start": list(load0), "loadavg_end": list(load1)}
    print(f"wrote {write_json('redis_sessions', res)}")


if __name__ == "__main__":
    main()
