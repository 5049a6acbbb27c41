"""Peak memory of the HTTP service under a stream of the largest images it accepts: N client
threads post ``--requests`` images each to ``/v1/localize``; the server's RSS (VmRSS) is
sampled every ``--sample-s`` and its peak (VmHWM, the kernel's high-water mark) read at the end.

Images (``--kinds``), all the query of bench/service_load.py (a street point of the synthetic
city) scaled nearest-neighbour to the pixel limit (``--max-pixels``, the service's default
16 MP, 4:3), the camera scaled with it:

* ``png_rgb``: the label image in the palette's colours, RGB PNG (3 B/px decoded).
* ``png_rgb_noisy``: the same with a share of pixels set to random classes (a PNG that
  compresses badly: the largest body under the body limit).
* ``png_rgba``: RGBA PNG (4 B/px decoded).
* ``png_gray``: class ids as an 8-bit grey PNG (1 B/px).
* ``jpg_labels``: the colour label image as a JPEG (lossy: the service warns; it decodes at a
  DCT scale near the working size), with ``unknown: void`` for the colours JPEG blends.
* ``jpg_photo``: the JPEG with ``image_kind: photo`` (needs a server with a segmenter: without
  one the answer is 422 ``no_segmenter``, reported as such).

Run: ``.venv/bin/python bench/service_memory.py [--clients 2] [--requests 6] [--kinds ...]``
(writes bench/results/service_memory.json). The goal of issue 16: peak RSS <= 1 GB with 2 workers.
"""

from __future__ import annotations

import argparse
import base64
import io
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import run_threads, server_env, stop_server, wait_healthy, write_json  # noqa: E402
from service_load import REPO, SCENE, load_avg, make_queries, rss_mb  # noqa: E402

KINDS = ("png_rgb", "png_rgb_noisy", "png_rgba", "png_gray", "jpg_labels", "jpg_photo")


def big_size(max_pixels: int, aspect: float = 4 / 3) -> tuple[int, int]:
    """(w, h) of the largest image of this aspect within ``max_pixels``."""
    h = int((max_pixels / aspect) ** 0.5)
    w = int(max_pixels // h)
    while w * h > max_pixels:
        w -= 1
    return w, h


def encode(kind: str, labels, class_set, size: tuple[int, int], seed: int = 0) -> tuple[bytes, str]:
    """(image bytes, imageFormat) of the query labels scaled to ``size`` as ``kind``."""
    import numpy as np
    from PIL import Image

    w, h = size
    rows = np.minimum(((np.arange(h) + 0.5) * labels.shape[0] / h).astype(np.int64), labels.shape[0] - 1)
    cols = np.minimum(((np.arange(w) + 0.5) * labels.shape[1] / w).astype(np.int64), labels.shape[1] - 1)
    big = labels[rows[:, None], cols[None, :]]
    if kind == "png_rgb_noisy":
        rng = np.random.default_rng(seed)
        big = big.copy()
        m = rng.random(big.shape) < 0.02
        big[m] = rng.integers(0, class_set.n, int(m.sum()), dtype=np.uint8)
    buf = io.BytesIO()
    if kind == "png_gray":
        Image.fromarray(big).save(buf, format="PNG")
        return buf.getvalue(), "PNG"
    rgb = class_set.colorize(big)
    if kind == "png_rgba":
        rgba = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
        Image.fromarray(rgba, "RGBA").save(buf, format="PNG")
        return buf.getvalue(), "PNG"
    if kind.startswith("jpg"):
        Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
        return buf.getvalue(), "JPG"
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue(), "PNG"


def body_for(kind: str, data: bytes, fmt: str, k, size, latlon, heading, accuracy_m: float, palette: str) -> dict:
    s = size[0] / k.width
    return {
        "id": f"mem-{kind}", "type": "geopose",
        "sensors": [{"id": "cam", "type": "camera"}, {"id": "gnss", "type": "geolocation"}],
        "sensorReadings": {
            "cameraReadings": [{"sensorId": "cam", "imageFormat": fmt, "imageBytes": base64.b64encode(data).decode(),
                                "params": {"model": "PINHOLE", "modelParams": [k.fx * s, k.fy * s, k.cx * s, k.cy * s]}}],
            "geolocationReadings": [{"sensorId": "gnss", "latitude": latlon[0], "longitude": latlon[1], "accuracy": accuracy_m}],
            "orientationReadings": [{"yaw": heading}],
        },
        "palette": palette,
        "unknown": "void" if kind == "jpg_labels" else "error",  # JPEG's blended colours at label borders: void
        "image_kind": "photo" if kind == "jpg_photo" else "labels",
    }


def main() -> None:
    import httpx

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--requests", type=int, default=6, help="requests per client and kind")
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    ap.add_argument("--max-pixels", type=int, default=16_000_000, help="the service's pixel limit (its default)")
    ap.add_argument("--preset", default="auto")
    ap.add_argument("--accuracy-m", type=float, default=10.0)
    ap.add_argument("--pano-res-deg", type=float, default=1.0)
    ap.add_argument("--db", type=Path, default=None)
    ap.add_argument("--sample-s", type=float, default=0.05)
    ap.add_argument("--server-env", action="append", default=[], metavar="NAME=VALUE")
    a = ap.parse_args()
    if not (1 <= a.clients <= 16 and 1 <= a.requests <= 100 and 1 <= a.workers <= 16):
        ap.error("clients 1..16, requests 1..100, workers 1..16")

    city, labels, k, latlon, heading, truth, _ = make_queries(0)
    cs = city.model.class_set
    size = big_size(a.max_pixels)
    bodies = {}
    for kind in a.kinds:
        data, fmt = encode(kind, labels, cs, size)
        bodies[kind] = body_for(kind, data, fmt, k, size, latlon, heading, a.accuracy_m, "auto")
        print(f"{kind}: {size[0]}x{size[1]} ({size[0] * size[1] / 1e6:.2f} MP), {len(data) / 1e6:.2f} MB {fmt}")

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "semvps.service", "--model", SCENE, "--host", "127.0.0.1", "--port", str(port),
           "--workers", str(a.workers), "--queue-size", str(a.clients), "--allow-preset", a.preset, "--default-preset", a.preset,
           "--pano-res-deg", str(a.pano_res_deg), "--log-level", "warning"]
    if a.db is not None:
        cmd += ["--db", str(a.db)]
    env = server_env(a.server_env, ap.error)
    load_start = load_avg()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    url = f"http://127.0.0.1:{port}"
    per_kind: dict[str, dict] = {}
    try:
        wait_healthy(url, proc)
        base = rss_mb(proc.pid)
        print(f"server up; RSS {base['rss_mb']:.0f} MB before any request")
        for kind in a.kinds:
            body = bodies[kind]
            codes: dict[int, int] = {}
            samples: list[str] = []
            lat: list[float] = []
            peak = [0.0]
            lock = threading.Lock()
            done = threading.Event()

            def sample() -> None:
                while not done.wait(a.sample_s):
                    peak[0] = max(peak[0], rss_mb(proc.pid)["rss_mb"])

            def client() -> None:
                with httpx.Client(base_url=url, timeout=300) as c:
                    for _ in range(a.requests):
                        t = time.perf_counter()
                        try:
                            r = c.post("/v1/localize", json=body)
                        except httpx.TransportError as e:
                            with lock:
                                codes[-1] = codes.get(-1, 0) + 1
                                samples.append(f"transport: {e}")
                            continue
                        with lock:
                            codes[r.status_code] = codes.get(r.status_code, 0) + 1
                            if r.status_code == 200:
                                lat.append(time.perf_counter() - t)
                            elif len(samples) < 3:
                                samples.append(f"{r.status_code}: {r.text[:200]}")

            before = rss_mb(proc.pid)
            wall = run_threads([threading.Thread(target=client) for _ in range(a.clients)],
                               threading.Thread(target=sample, daemon=True), done)
            after = rss_mb(proc.pid)
            lat.sort()
            per_kind[kind] = {"status_codes": {str(c_): v for c_, v in sorted(codes.items())}, "error_samples": samples,
                              "rss_before_mb": before["rss_mb"], "rss_after_mb": after["rss_mb"],
                              "rss_peak_sampled_mb": max(peak[0], after["rss_mb"]), "server_hwm_mb": after["peak_rss_mb"],
                              "wall_s": wall, "latency_p50_s": lat[len(lat) // 2] if lat else None,
                              "body_mb": len(body["sensorReadings"]["cameraReadings"][0]["imageBytes"]) / 1e6}
            d = per_kind[kind]
            print(f"{kind}: {a.clients} clients x {a.requests}: codes {d['status_codes']}, RSS {before['rss_mb']:.0f} -> "
                  f"{after['rss_mb']:.0f} MB, sampled peak {d['rss_peak_sampled_mb']:.0f} MB, server high-water "
                  f"{after['peak_rss_mb']:.0f} MB" + (f", p50 {d['latency_p50_s'] * 1e3:.0f} ms" if lat else ""))
            for e in samples:
                print("   ", e)
    finally:
        stop_server(proc)
    hwm = max((d["server_hwm_mb"] for d in per_kind.values()), default=float("nan"))
    res = {"config": {"scene": SCENE, "clients": a.clients, "workers": a.workers, "requests_per_client": a.requests,
                      "image_px": list(size), "max_pixels": a.max_pixels, "preset": a.preset, "db": None if a.db is None else str(a.db),
                      "server_env": a.server_env},
           "server_rss_start_mb": base["rss_mb"], "kinds": per_kind, "server_peak_rss_mb": hwm,
           "goal_peak_rss_mb": 1024, "load_average_start": load_start, "load_average_end": load_avg()}
    path = write_json("service_memory", res)
    print(f"server peak RSS (VmHWM) {hwm:.0f} MB over all kinds (goal <= 1024 MB); load average {load_start} -> {load_avg()}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
