"""``semvps serve``: check the flags of the HTTP service (one-line errors before anything
loads), then run it (:func:`semvps.service.server.serve`, the ``service`` extra)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .common import _CACHE_DIR_HELP, _TERRAIN_HELP, UserError, _config, fail, user_errors


def serve(
    model: Optional[str] = typer.Option(None, help="model file/folder or synthetic:PRESET[:SEED] (loaded once, at start-up)"),
    db: Optional[str] = typer.Option(None, help="panorama DB (Zarr) built from --model, a folder or URL (s3://, gs://, az://, "
                                                "file://): candidates and panoramas from it"),
    cache_dir: Optional[Path] = typer.Option(None, help=_CACHE_DIR_HELP),
    host: str = typer.Option("127.0.0.1", help="bind address; anything but loopback needs --api-key"),
    port: int = typer.Option(8000, help="TCP port"),
    workers: int = typer.Option(2, help="localization worker threads"),
    queue_size: Optional[int] = typer.Option(None, help="requests that may wait for a worker before 503 (default 2 x workers)"),
    timeout_s: float = typer.Option(60.0, help="per-request time limit (504 past it)"),
    max_body_bytes: int = typer.Option(10_000_000, help="request body limit (413 past it)"),
    segmenter: Optional[Path] = typer.Option(None, help="ONNX segmentation model (+ sidecar config) for photos (image_kind=photo)"),
    allow_preset: Optional[list[str]] = typer.Option(
        None, "--allow-preset", help="configurations clients may ask for (repeat; default: auto, tiny, small)",
    ),
    default_preset: Optional[str] = typer.Option(None, help="configuration when a request names none (default: auto)"),
    pano_res_deg: float = typer.Option(0.25, help="candidate panorama resolution"),
    working_width_px: int = typer.Option(250, help="match at this width"),
    header_timeout_s: float = typer.Option(10.0, help="a request head must arrive within this (idle connections too)"),
    body_timeout_s: float = typer.Option(20.0, help="a request body must arrive within this (408)"),
    keep_alive_s: float = typer.Option(5.0, help="idle keep-alive connections close after this"),
    limit_concurrency: Optional[int] = typer.Option(None, help="connections beyond this get 503 (default 8 x (workers + queue) + 16)"),
    request_memory_mb: Optional[float] = typer.Option(None, help="per-request memory budget (default: from the working size)"),
    server_memory_mb: Optional[float] = typer.Option(None, help="server-wide memory budget (default 768)"),
    max_sessions: int = typer.Option(64, help="tracking sessions open at once"),
    session_ttl_s: float = typer.Option(300.0, help="a session expires this long after its last frame"),
    session_store: Optional[str] = typer.Option(
        None, help="redis://HOST:PORT/DB: keep the sessions in Redis, shared by every replica started on it (default: in this process)"),
    crs: Optional[str] = typer.Option(None, help="CRS where the model file has none, e.g. EPSG:2326"),
    terrain: Optional[Path] = typer.Option(None, help=_TERRAIN_HELP),
    api_key: Optional[str] = typer.Option(
        None, envvar="SEMVPS_API_KEY", help="clients must send it as X-API-Key (env SEMVPS_API_KEY; comma-separated: one per client)",
    ),
    log_level: str = typer.Option("info", help="uvicorn log level"),
    learn: bool = typer.Option(False, "--learn", help="learn surface changes from the traffic (off by default; needs --learn-out)"),
    learn_out: Optional[Path] = typer.Option(
        None, "--learn-out", help="with --learn: folder where POST /v1/model/updates writes updated models (never a client path)",
    ),
    learn_keep: int = typer.Option(5, "--learn-keep", help="with --learn: updated model versions kept (older ones deleted)"),
    learn_admin_keys: Optional[str] = typer.Option(
        None, "--learn-admin-keys", help="with --learn on a keyed server: the API keys (comma-separated) that may read the "
        "evidence and write (none by default)",
    ),
    learn_write_interval_s: float = typer.Option(10.0, "--learn-write-interval-s", help="with --learn: a write at most this often"),
    learn_db: bool = typer.Option(False, "--learn-db", help="with --learn and a local --db: build each written model's DB "
                                  "version beside it (only what sees a change re-rendered), verify it and swap it in while serving"),
    learn_cell_edge_m: Optional[float] = typer.Option(
        None, "--learn-cell-edge-m", help="with --learn: learn partial facade changes on wall cells of at most this edge "
        "(1.0 is a good value), written as update-model --cell-edge-m writes them (OBJ, label textures)"),
    learn_texel_m: Optional[float] = typer.Option(
        None, "--learn-texel-m", help="with --learn-cell-edge-m: texel edge of the label textures of partly changed faces "
        "(default 0.1 m)"),
    max_client_connections: int = typer.Option(16, help="open connections per client address (more are closed at once)"),
    max_client_requests: Optional[int] = typer.Option(
        None, help="requests one client (key, else address) may have admitted at once (default (workers + queue) / 2)"),
    warm_up: bool = typer.Option(True, "--warm-up/--no-warm-up",
                                 help="with --db: one self-localization at start-up, then fill the DB cache nearest its centre"),
):
    """Serve localization over HTTP (OSCP GeoPose): POST /v1/localize and /geopose, sessions, viewer at /, API docs at /docs."""
    with user_errors():
        try:
            from ..service.server import serve as run_server
        except ImportError as e:
            raise UserError(f"semvps serve needs the service extra: pip install 'semvps[service]' ({e.name} is missing)") from None
        if model is None:
            raise UserError("give --model MODEL (a model file/folder or synthetic:PRESET[:SEED]); --db DB reads panoramas built from it")
        if crs is not None:
            from ..geo import validate_crs

            crs = validate_crs(crs, "--crs")
        if not model.startswith("synthetic:") and not Path(model).exists():
            raise UserError(f"model {model!r} not found")
        if db is not None and "://" not in db and not Path(db).exists():  # a URL is opened (and checked) at start-up
            raise UserError(f"panorama DB {db} not found")
        if segmenter is not None and not segmenter.exists():
            raise UserError(f"segmenter {segmenter} not found")
        if cache_dir is not None and db is None:
            raise UserError("--cache-dir is used only with --db (it keeps a disk copy of the DB's objects)")
        if terrain is not None and model.startswith("synthetic:"):
            raise UserError(f"--terrain {terrain}: a synthetic city has its own ground; give a model file")
        if terrain is not None and not terrain.is_file():
            raise UserError(f"--terrain {terrain}: no such file")
        for name in allow_preset or ():
            _config(name, "--allow-preset")
        if default_preset is not None:
            _config(default_preset, "--default-preset")
        if learn and learn_out is None:
            raise UserError("--learn needs --learn-out DIR: the folder where POST /v1/model/updates writes the updated models")
        if learn_out is not None and not learn:
            raise UserError("--learn-out is used only with --learn (learning is off by default)")
        if learn_db and not (learn and db is not None):
            raise UserError("--learn-db needs --learn (with --learn-out DIR) and --db DB: the served DB follows the learnt models")
        if learn_cell_edge_m is not None and not learn:
            raise UserError("--learn-cell-edge-m needs --learn (with --learn-out DIR)")
        if learn_cell_edge_m is not None and not learn_cell_edge_m > 0:
            raise UserError(f"--learn-cell-edge-m {learn_cell_edge_m}: must be > 0 (metres)")
        if learn_texel_m is not None and learn_cell_edge_m is None:
            raise UserError("--learn-texel-m is used only with --learn-cell-edge-m (label textures of partly changed faces)")
        if learn_texel_m is not None and not learn_texel_m > 0:
            raise UserError(f"--learn-texel-m {learn_texel_m}: must be > 0 (metres)")
        mb = 2**20
        code = run_server(model, host=host, port=port, api_key=api_key, workers=workers, queue_size=queue_size,
                          timeout_s=timeout_s, max_body_bytes=max_body_bytes, crs=crs, terrain=terrain, db=db,
                          db_cache_dir=cache_dir, segmenter=segmenter, allowed_presets=allow_preset, default_preset=default_preset,
                          pano_res_deg=pano_res_deg,
                          log_level=log_level, header_timeout_s=header_timeout_s, body_timeout_s=body_timeout_s,
                          keep_alive_s=keep_alive_s, limit_concurrency=limit_concurrency,
                          request_memory_bytes=None if request_memory_mb is None else int(request_memory_mb * mb),
                          server_memory_bytes=None if server_memory_mb is None else int(server_memory_mb * mb),
                          working_width_px=working_width_px, max_sessions=max_sessions, session_ttl_s=session_ttl_s,
                          session_store=session_store,
                          learn_out=learn_out if learn else None, warm_up=warm_up, learn_keep=learn_keep,
                          learn_admin_keys=learn_admin_keys, learn_write_interval_s=learn_write_interval_s,
                          learn_db=learn_db, learn_cell_edge_m=learn_cell_edge_m, learn_texel_m=learn_texel_m,
                          max_client_connections=max_client_connections, max_client_requests=max_client_requests)
    if code:
        fail("the service did not start (the log above says why)")
