"""Run the service under uvicorn (used by ``semvps serve`` and ``python -m semvps.service``)."""

from __future__ import annotations

import logging

from .app import DEFAULT_MAX_BODY_BYTES, DEFAULT_TIMEOUT_S, check_bind, create_app


def serve(
    scene,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    api_key: str | None = None,
    workers: int = 2,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    log_level: str = "info",
    access_log: bool = True,
    **app_kwargs,
) -> int:
    """Serve until SIGINT / SIGTERM; returns 0, or 2 when the app could not start.

    Shutdown is graceful: uvicorn stops accepting connections, lets in-flight requests
    finish for up to ``timeout_s + 5`` s, then the app cancels what is left and joins its
    worker pool.
    """
    import uvicorn

    check_bind(host, api_key)
    if not 0 <= int(port) <= 65535:
        raise ValueError(f"port must be in 0..65535, got {port}")
    app = create_app(scene, api_key=api_key, host=host, workers=workers, timeout_s=timeout_s,
                     max_body_bytes=max_body_bytes, **app_kwargs)
    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO), format="%(levelname)s: %(name)s: %(message)s")
    config = uvicorn.Config(app, host=host, port=int(port), log_level=log_level, lifespan="on", access_log=access_log,
                            timeout_graceful_shutdown=int(timeout_s) + 5, limit_concurrency=None)
    server = uvicorn.Server(config)
    try:
        server.run()
    except SystemExit:  # uvicorn exits this way when the app's start-up (scene load) failed
        if server.started:
            raise
    return 0 if server.started else 2
