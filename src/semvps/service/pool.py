"""The service's worker pool: fair between clients, bounded per client, heavy requests limited.

``workers`` threads run requests; at most ``workers + queue_size`` are admitted at once (503
``busy`` beyond).  Fairness (issue 25):

* **a queue per client** (the hashed API key on a keyed server, else the client's address):
  a free worker takes the oldest request of the client with the fewest running requests,
  the least recently served first, so a light request waits behind at most one request of
  each other client, not behind another client's whole backlog;
* **a per-client cap** on admitted requests (``max_client_requests``, default half the
  admitted total, at least 1): one client cannot fill the queue (429 ``too_many_requests``);
* **heavy requests** (the exhaustive scorer, a working width above the server's, a
  compass-free search over a region wider than ``HEAVY_ACCURACY_M``: see :func:`heavy_reason`)
  run at most one per client and at most ``max(1, workers - 1)`` at once (429 / 503
  ``heavy_busy``), so with two or more workers one worker always stays free for light ones.

Each request has ``timeout_s``: past it the answer is 504 and the search stops at its next
position (cooperative cancellation); on shutdown queued requests are cancelled, running
ones told to stop, the threads joined.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
from collections import OrderedDict, deque

from .errors import Cancelled, ServiceError

__all__ = ["Pool", "heavy_reason", "HEAVY_ACCURACY_M"]

#: A compass-free request over a region wider than this (68 % accuracy, metres) is heavy.
HEAVY_ACCURACY_M = 100.0


def heavy_reason(req, working_width_px: int | None) -> str | None:
    """Why a GeoPose request is heavy (see the module docstring), else None."""
    if getattr(req, "scorer", None) == "exact":
        return "scorer exact"
    ww = getattr(req, "working_width_px", None)
    if ww and working_width_px and int(ww) > int(working_width_px):
        return f"working_width_px {ww} above the server's {working_width_px}"
    sr = getattr(req, "sensorReadings", None)
    if sr is not None:
        oriented = any(getattr(sr, name, None) for name in ("orientationReadings", "headingReadings", "magnetometerReadings"))
        oriented = oriented or bool(getattr(req, "priorPoses", None))
        geo = getattr(sr, "geolocationReadings", None) or []
        acc = getattr(geo[0], "accuracy", None) if geo else None
        if not oriented and acc is not None and acc > HEAVY_ACCURACY_M:
            return f"a compass-free search over {acc:g} m (more than {HEAVY_ACCURACY_M:g} m)"
    return None


class Pool:
    """See the module docstring.  ``run`` is awaited on the event loop; the work runs in threads."""

    def __init__(self, workers: int, queue_size: int, max_client_requests: int | None = None):
        self.workers = int(workers)
        self.queue_size = int(queue_size)
        total = self.workers + self.queue_size
        self.max_client_requests = int(max_client_requests) if max_client_requests else max(1, total // 2)
        self.max_heavy = max(1, self.workers - 1)
        self.executor = concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix="semvps-localize")
        self._lock = threading.Lock()
        self._cancels: set[threading.Event] = set()
        self._pending: OrderedDict[str, deque] = OrderedDict()  # client -> its waiting requests, in turn
        self._per_client: dict[str, int] = {}
        self._heavy: dict[str, int] = {}
        self._running = 0
        self._running_by: dict[str, int] = {}
        self._served: dict[str, int] = {}  # client -> sequence number of its last dispatch (while it has requests)
        self._seq = 0
        self.admitted = 0
        self.closing = False

    def _admit(self, client: str, heavy: str | None) -> None:  # under the lock
        if self.admitted >= self.workers + self.queue_size:
            raise ServiceError(503, "busy", f"all {self.workers} workers are busy and {self.queue_size} requests are "
                               "queued: retry later")
        if self._per_client.get(client, 0) >= self.max_client_requests:
            raise ServiceError(429, "too_many_requests", f"this client has {self.max_client_requests} requests in "
                               "progress, the most allowed: wait for one to finish")
        if heavy is not None:
            if self._heavy.get(client, 0) >= 1:
                raise ServiceError(429, "heavy_busy", f"a heavy request ({heavy}) runs one at a time per client")
            if sum(self._heavy.values()) >= self.max_heavy:
                raise ServiceError(503, "heavy_busy", f"{self.max_heavy} heavy requests are running ({heavy}): retry later")
            self._heavy[client] = self._heavy.get(client, 0) + 1
        self.admitted += 1
        self._per_client[client] = self._per_client.get(client, 0) + 1

    async def run(self, fn, timeout_s: float, client: str = "", heavy: str | None = None):
        """Run ``fn(cancel_event, deadline)`` in the pool; 503 / 429 when full (see above), 504 past the timeout."""
        if self.closing:
            raise ServiceError(503, "shutting_down", "the server is shutting down")
        cancel = threading.Event()
        deadline = time.monotonic() + timeout_s
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            self._admit(client, heavy)
            self._cancels.add(cancel)
            self._pending.setdefault(client, deque()).append((fn, cancel, deadline, fut))

        def done(_f) -> None:
            with self._lock:
                self.admitted -= 1
                self._cancels.discard(cancel)
                n = self._per_client.get(client, 1) - 1
                if n > 0:
                    self._per_client[client] = n
                else:
                    self._per_client.pop(client, None)
                    self._served.pop(client, None)
                if heavy is not None:
                    h = self._heavy.get(client, 1) - 1
                    if h > 0:
                        self._heavy[client] = h
                    else:
                        self._heavy.pop(client, None)

        fut.add_done_callback(done)
        self._dispatch()
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), timeout=max(0.001, deadline - time.monotonic()))
        except asyncio.TimeoutError:
            cancel.set()
            fut.cancel()  # still waiting: never runs
            raise ServiceError(504, "timeout", f"localization took longer than {timeout_s:g} s and was stopped") from None
        except Cancelled:
            if self.closing:
                raise ServiceError(503, "shutting_down", "the server is shutting down") from None
            raise ServiceError(504, "timeout", f"localization took longer than {timeout_s:g} s and was stopped") from None
        except concurrent.futures.CancelledError:
            raise ServiceError(503, "shutting_down", "the server is shutting down") from None
        except asyncio.CancelledError:  # client went away or server stopping
            cancel.set()
            fut.cancel()
            raise

    def _dispatch(self) -> None:
        """Hand waiting requests to free workers, one client after the other."""
        while True:
            with self._lock:
                if self._running >= self.workers or not self._pending or self.closing:
                    return
                client = min(self._pending, key=lambda c: (self._running_by.get(c, 0), self._served.get(c, -1)))
                q = self._pending[client]
                item = q.popleft()
                if not q:
                    del self._pending[client]
                self._running += 1
                self._running_by[client] = self._running_by.get(client, 0) + 1
                self._served[client] = self._seq
                self._seq += 1
            try:
                self.executor.submit(self._work, client, item)
            except RuntimeError:  # shut down
                self._finished(client)
                item[3].cancel()
                return

    def _finished(self, client: str) -> None:
        with self._lock:
            self._running -= 1
            n = self._running_by.get(client, 1) - 1
            if n > 0:
                self._running_by[client] = n
            else:
                self._running_by.pop(client, None)

    def _work(self, client: str, item) -> None:
        fn, cancel, deadline, fut = item
        try:
            if fut.set_running_or_notify_cancel():
                try:
                    r = fn(cancel, deadline)
                except BaseException as e:  # the awaiting side raises it
                    fut.set_exception(e)
                else:
                    fut.set_result(r)
        finally:
            self._finished(client)
            self._dispatch()

    def shutdown(self) -> None:
        with self._lock:
            self.closing = True
            for c in self._cancels:
                c.set()
            waiting = [it for q in self._pending.values() for it in q]
            self._pending.clear()
        for it in waiting:
            it[3].cancel()
        self.executor.shutdown(wait=True, cancel_futures=True)
