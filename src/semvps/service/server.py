"""Run the service under uvicorn (used by ``semvps serve`` and ``python -m semvps.service``).

Connection limits (the server's part of the hardening; the app checks the API key before
reading a body and bounds the body's read time itself):

* ``header_timeout_s`` (default 10 s): a connection must deliver a complete request head
  within this after it opens or after its previous response, else it is closed (slow
  headers, "slowloris", and connections opened and left idle);
* ``keep_alive_s`` (uvicorn ``timeout_keep_alive``, default 5 s): an idle keep-alive
  connection is closed after this;
* ``max_header_bytes`` (h11 ``max_incomplete_event_size``, default 32 KiB): a request head
  larger than this is refused (400);
* ``limit_concurrency`` (default ``8 * (workers + queue) + 16``): connections and tasks
  beyond this get 503 at once from uvicorn, before the app;
* ``max_client_connections`` (default 16): open connections from one client address beyond
  this are closed at once, before their head is read: one client holding half-sent heads
  cannot fill ``limit_concurrency`` for the others (the app then caps each client's admitted
  requests and gives each client its turn: :mod:`semvps.service.pool`);
* the app's ``body_timeout_s`` (default 20 s): a body not complete within it gets 408.
"""

from __future__ import annotations

import asyncio
import logging

from .app import DEFAULT_MAX_BODY_BYTES, DEFAULT_TIMEOUT_S, check_bind, create_app

DEFAULT_HEADER_TIMEOUT_S = 10.0
DEFAULT_KEEP_ALIVE_S = 5.0
DEFAULT_MAX_HEADER_BYTES = 32 * 1024
DEFAULT_MAX_CLIENT_CONNECTIONS = 16


def guarded_protocol(header_timeout_s: float, max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS,
                     max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES):
    """uvicorn's h11 protocol with a deadline for each request head, a cap on each client
    address's open connections and on the size of a request head, complete or not (431; see
    the module docstring)."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    if int(max_client_connections) < 1:
        raise ValueError(f"max_client_connections must be >= 1, got {max_client_connections}")
    open_by_address: dict[str, int] = {}  # this server's accepted connections per client address (the loop's thread)
    refused: set[str] = set()  # addresses refused since their count last went down (logged once)

    class GuardedH11Protocol(H11Protocol):
        _head_timer: asyncio.TimerHandle | None = None
        _armed_for = None
        _address: str | None = None
        _head_buf: bytes | None = b""  # the current request head so far (None: the head is complete)

        def data_received(self, data: bytes) -> None:  # type: ignore[override]
            # h11 caps only an *incomplete* head; a complete one larger than the cap, arriving in
            # one read, would be served: measure the head itself and refuse it with 431
            if self._head_buf is not None:
                buf = self._head_buf + data
                end = buf.find(b"\r\n\r\n")
                if (end + 4 if end >= 0 else len(buf)) > max_header_bytes:
                    self._head_buf = None
                    if not self.transport.is_closing():
                        self.transport.write(b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-length: 0\r\n"
                                             b"connection: close\r\n\r\n")
                        self.transport.close()
                    return
                self._head_buf = None if end >= 0 else buf
            super().data_received(data)

        def _arm_head_timer(self) -> None:
            self._disarm_head_timer()
            self._armed_for = self.cycle
            self._head_timer = self.loop.call_later(header_timeout_s, self._head_timeout)

        def _disarm_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timeout(self) -> None:
            self._head_timer = None
            # no new request head since the timer was armed (cycle unchanged) -> close
            if self.cycle is self._armed_for and not self.transport.is_closing():
                if self.cycle is None or self.cycle.response_complete:
                    self.logger.info("closing a connection that sent no complete request head in %g s", header_timeout_s)
                    self.transport.close()

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            addr = self.client[0] if self.client else ""
            if open_by_address.get(addr, 0) >= max_client_connections:
                if addr not in refused:  # once per excess episode, not per connection (no log flood)
                    refused.add(addr)
                    self.logger.warning("closing connections from %s beyond its %d open ones", addr, max_client_connections)
                transport.close()
                return
            self._address = addr
            open_by_address[addr] = open_by_address.get(addr, 0) + 1
            self._arm_head_timer()

        def handle_events(self) -> None:
            before = self.cycle
            super().handle_events()
            if self.cycle is not before:  # a request head arrived
                self._disarm_head_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._head_buf = b""  # the next request's head starts
            if not self.transport.is_closing():
                self._arm_head_timer()

        def connection_lost(self, exc) -> None:
            self._disarm_head_timer()
            if self._address is not None:
                n = open_by_address.get(self._address, 1) - 1
                if n > 0:
                    open_by_address[self._address] = n
                else:
                    open_by_address.pop(self._address, None)
                refused.discard(self._address)
                self._address = None
            super().connection_lost(exc)

    GuardedH11Protocol.open_by_address = open_by_address  # read-only view for /v1/info-like checks and tests
    return GuardedH11Protocol


def uvicorn_config(app, *, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info", access_log: bool = True,
                   timeout_s: float = DEFAULT_TIMEOUT_S, header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
                   keep_alive_s: float = DEFAULT_KEEP_ALIVE_S, max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
                   limit_concurrency: int | None = None, max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS):
    import uvicorn

    return uvicorn.Config(app, host=host, port=int(port), log_level=log_level, lifespan="on", access_log=access_log,
                          timeout_graceful_shutdown=int(timeout_s) + 5, limit_concurrency=limit_concurrency,
                          http=guarded_protocol(header_timeout_s, max_client_connections, int(max_header_bytes)),
                          timeout_keep_alive=int(max(1, round(keep_alive_s))),
                          h11_max_incomplete_event_size=int(max_header_bytes))


def server_limits(workers: int, queue_size: int | None, *, header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
                  keep_alive_s: float = DEFAULT_KEEP_ALIVE_S, max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
                  limit_concurrency: int | None = None,
                  max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS) -> dict:
    q = 2 * workers if queue_size is None else queue_size
    lc = limit_concurrency or 8 * (workers + q) + 16
    return {"header_timeout_s": float(header_timeout_s), "keep_alive_s": float(keep_alive_s),
            "max_header_bytes": int(max_header_bytes), "limit_concurrency": int(lc),
            "max_client_connections": int(max_client_connections)}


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
    header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S,
    keep_alive_s: float = DEFAULT_KEEP_ALIVE_S,
    max_header_bytes: int = DEFAULT_MAX_HEADER_BYTES,
    limit_concurrency: int | None = None,
    max_client_connections: int = DEFAULT_MAX_CLIENT_CONNECTIONS,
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
    limits = server_limits(workers, app_kwargs.get("queue_size"), header_timeout_s=header_timeout_s,
                           keep_alive_s=keep_alive_s, max_header_bytes=max_header_bytes, limit_concurrency=limit_concurrency,
                           max_client_connections=max_client_connections)
    app = create_app(scene, api_key=api_key, host=host, workers=workers, timeout_s=timeout_s,
                     max_body_bytes=max_body_bytes, server_limits=limits, **app_kwargs)
    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO), format="%(levelname)s: %(name)s: %(message)s")
    config = uvicorn_config(app, host=host, port=port, log_level=log_level, access_log=access_log, timeout_s=timeout_s,
                            header_timeout_s=header_timeout_s, keep_alive_s=keep_alive_s, max_header_bytes=max_header_bytes,
                            limit_concurrency=limits["limit_concurrency"], max_client_connections=max_client_connections)
    server = uvicorn.Server(config)
    try:
        server.run()
    except SystemExit:  # uvicorn exits this way when the app's start-up (scene load) failed
        if server.started:
            raise
    return 0 if server.started else 2
