"""``python -m semvps.service --model synthetic:street:2 [--host 127.0.0.1] [--port 8000] ...``

The same options as ``semvps serve``; the API key may come from SEMVPS_API_KEY.
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> int:
    from .engine import DEFAULT_ALLOWED_PRESETS

    ap = argparse.ArgumentParser(prog="python -m semvps.service", description="semvps HTTP localization service")
    ap.add_argument("--model", help="model file/folder or synthetic:PRESET[:SEED]")
    ap.add_argument("--db", help="panorama DB (Zarr) built from the model")
    ap.add_argument("--crs", help="CRS of the model where the file has none")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--queue-size", type=int, default=None)
    ap.add_argument("--timeout-s", type=float, default=60.0)
    ap.add_argument("--max-body-bytes", type=int, default=10_000_000)
    ap.add_argument("--segmenter", help="ONNX segmentation model (with its sidecar config)")
    ap.add_argument("--allow-preset", action="append", default=None,
                    help=f"allowed search presets (default {', '.join(DEFAULT_ALLOWED_PRESETS)})")
    ap.add_argument("--default-preset", default=None)
    ap.add_argument("--pano-res-deg", type=float, default=0.25)
    ap.add_argument("--header-timeout-s", type=float, default=10.0, help="a request head must arrive within this")
    ap.add_argument("--body-timeout-s", type=float, default=20.0, help="a request body must arrive within this (408)")
    ap.add_argument("--keep-alive-s", type=float, default=5.0, help="idle keep-alive connections close after this")
    ap.add_argument("--limit-concurrency", type=int, default=None,
                    help="connections beyond this get 503 (default 8 x (workers + queue) + 16)")
    ap.add_argument("--request-memory-mb", type=float, default=None, help="per-request memory budget (default: from the working size)")
    ap.add_argument("--server-memory-mb", type=float, default=None, help="server-wide memory budget (default 768)")
    ap.add_argument("--working-width-px", type=int, default=250)
    ap.add_argument("--max-sessions", type=int, default=64)
    ap.add_argument("--session-ttl-s", type=float, default=300.0)
    ap.add_argument("--session-store", default=None, help="redis://HOST:PORT/DB: sessions in Redis, shared by replicas")
    ap.add_argument("--api-key", default=os.environ.get("SEMVPS_API_KEY"))
    ap.add_argument("--log-level", default="info")
    ap.add_argument("--learn", action="store_true", help="learn surface changes from the traffic (needs --learn-out)")
    ap.add_argument("--learn-out", default=None, help="with --learn: folder where POST /v1/model/updates writes updated models")
    ap.add_argument("--learn-keep", type=int, default=5, help="with --learn: updated model versions kept")
    ap.add_argument("--learn-admin-keys", default=None, help="with --learn on a keyed server: keys that may read and write")
    ap.add_argument("--learn-db", action="store_true",
                    help="with --learn and a local --db: each written model's DB version is built beside it and swapped in")
    ap.add_argument("--learn-write-interval-s", type=float, default=10.0, help="with --learn: a write at most this often")
    ap.add_argument("--learn-cell-edge-m", type=float, default=None,
                    help="with --learn: learn partial facade changes on wall cells of at most this edge (1.0 is a good value), "
                    "written as update-model --cell-edge-m writes them (OBJ, label textures)")
    ap.add_argument("--learn-texel-m", type=float, default=None,
                    help="with --learn-cell-edge-m: texel edge of the label textures of partly changed faces (default 0.1 m)")
    ap.add_argument("--max-client-connections", type=int, default=16, help="open connections per client address")
    ap.add_argument("--max-client-requests", type=int, default=None, help="admitted requests per client (default half)")
    ap.add_argument("--no-warm-up", action="store_true", help="skip the start-up self-localization and DB cache fill")
    ap.add_argument("--cache-dir", default=None, help="with --db: a disk copy of the DB objects read (kept across restarts)")
    a = ap.parse_args(argv)
    if a.model is None:
        ap.error("--model is required (a --db is read beside its model)")
    if a.learn != (a.learn_out is not None):
        ap.error("--learn needs --learn-out DIR (where updated models are written), and --learn-out is used only with --learn")
    if a.learn_db and not (a.learn and a.db):
        ap.error("--learn-db needs --learn (with --learn-out DIR) and --db DB: the served DB follows the learnt models")
    if a.learn_cell_edge_m is not None and not a.learn:
        ap.error("--learn-cell-edge-m needs --learn (with --learn-out DIR)")
    if a.learn_texel_m is not None and a.learn_cell_edge_m is None:
        ap.error("--learn-texel-m is used only with --learn-cell-edge-m")
    from .server import serve

    try:
        return serve(a.model, host=a.host, port=a.port, api_key=a.api_key, workers=a.workers, queue_size=a.queue_size,
                     timeout_s=a.timeout_s, max_body_bytes=a.max_body_bytes, crs=a.crs, db=a.db, segmenter=a.segmenter,
                     db_cache_dir=a.cache_dir,
                     allowed_presets=a.allow_preset, default_preset=a.default_preset, pano_res_deg=a.pano_res_deg,
                     log_level=a.log_level, header_timeout_s=a.header_timeout_s, body_timeout_s=a.body_timeout_s,
                     keep_alive_s=a.keep_alive_s, limit_concurrency=a.limit_concurrency,
                     request_memory_bytes=None if a.request_memory_mb is None else int(a.request_memory_mb * 2**20),
                     server_memory_bytes=None if a.server_memory_mb is None else int(a.server_memory_mb * 2**20),
                     working_width_px=a.working_width_px, max_sessions=a.max_sessions, session_ttl_s=a.session_ttl_s,
                     session_store=a.session_store,
                     learn_out=a.learn_out if a.learn else None, warm_up=not a.no_warm_up, learn_keep=a.learn_keep,
                     learn_admin_keys=a.learn_admin_keys, learn_write_interval_s=a.learn_write_interval_s,
                     learn_db=a.learn_db, learn_cell_edge_m=a.learn_cell_edge_m, learn_texel_m=a.learn_texel_m,
                     max_client_connections=a.max_client_connections, max_client_requests=a.max_client_requests)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
