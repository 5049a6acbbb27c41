"""The service learns from its own traffic (issue 15): evidence of model changes, written on request.

Off by default.  ``semvps serve --learn --learn-out DIR`` (``create_app(..., learn_out=DIR)``)
turns it on: after each localization the service has answered (``POST /v1/localize``,
``/geopose``, ``/v1/localize/upload``, session frames) the query's labels (at the working
resolution) and the answer's pose go to one background thread through a bounded queue
(``queue_size``, default 64); casting them onto the model never adds to an answer's latency,
and when the queue is full the view is dropped and counted.  The thread folds each view into
a :class:`semvps.update.accumulate.EvidenceAccumulator` (the rules of ``semvps
update-model``: a view that is not ``ok`` contributes nothing).  Nothing is written until a
client asks; the service keeps serving the model it started with.

Routes (the API key is needed, as for every other route):

* ``GET /v1/model/evidence``: views received / used / skipped (and why) / dropped / queued,
  faces seen, the changes a write would make now and the top few changed surfaces;
* ``POST /v1/model/updates``: decide now and write ``DIR/updated-<UTC time>.obj`` (+ ``.mtl``),
  or ``.json`` when the model is a CityJSON file, with ``DIR/updated-<UTC time>.CHANGES.json``
  beside it; answers the paths and the summary.  The output folder is the server's own,
  never a path from the client.  The evidence is kept (a later write includes it).

Errors: 409 ``learning_off`` (the server was started without ``--learn``), 409
``no_evidence`` (no view has been used yet: nothing is written), 500 ``write_failed`` (the
files could not be written; nothing partial is left, writes are atomic).

Memory: the accumulator's (per-face and per-surface vote arrays, O(faces x classes); the
last ``max_records`` view records) plus at most ``queue_size`` label images in the queue.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace

from .engine import ServiceError

__all__ = ["Learner", "register", "DEFAULT_QUEUE_SIZE"]

log = logging.getLogger("semvps.service.learning")

DEFAULT_QUEUE_SIZE = 64
TOP_CHANGES = 5


class Learner:
    """The service's learning option: a bounded queue, one thread, an accumulator, explicit writes."""

    def __init__(self, out_dir: str | Path | None = None, *, queue_size: int = DEFAULT_QUEUE_SIZE, max_records: int = 1000):
        self.enabled = out_dir is not None
        self.out_dir = None if out_dir is None else Path(out_dir)
        if int(queue_size) < 1:
            raise ValueError(f"learning queue size must be >= 1, got {queue_size}")
        self.queue_size, self.max_records = int(queue_size), int(max_records)
        if self.out_dir is not None:
            if self.out_dir.exists() and not self.out_dir.is_dir():
                raise ValueError(f"--learn-out {self.out_dir}: exists and is not a folder")
            try:
                self.out_dir.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ValueError(f"--learn-out {self.out_dir}: cannot create the folder ({e.strerror or e})") from None
            if not os.access(self.out_dir, os.W_OK):
                raise ValueError(f"--learn-out {self.out_dir}: the folder is not writable")
        self._q: queue.Queue = queue.Queue(maxsize=self.queue_size)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._count_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self.received = self.dropped = self.processed = self.failed = 0
        self.acc = None
        self.model_format = "obj"

    # -- life cycle (the app's lifespan) -------------------------------------------------------
    def start(self, engine) -> None:
        """Build the accumulator on the engine's scene (after ``engine.start``) and start the thread."""
        if not self.enabled:
            return
        from ..update.accumulate import EvidenceAccumulator, is_cityjson

        spec = engine.scene_spec
        path = Path(spec) if isinstance(spec, (str, Path)) and not str(spec).startswith("synthetic:") else None
        self.model_format = "cityjson" if is_cityjson(path) else "obj"
        self.acc = EvidenceAccumulator(engine.localizer, model_path=path if self.model_format == "cityjson" else None,
                                       max_records=self.max_records)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="semvps-learn", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    # -- the hook: after an answer -----------------------------------------------------------
    def submit(self, prep, res) -> None:
        """Hand one answered query (its prepared labels and camera, the result) to the thread;
        never blocks (a full queue drops the view, counted)."""
        if self.acc is None or self._stop.is_set():
            return
        # only what the evidence needs: the result's search arrays are not kept alive in the queue
        light = SimpleNamespace(pose=res.pose, status=res.status, reason=res.reason, uncertainty=res.uncertainty)
        try:
            self._q.put_nowait((prep.labels, prep.intrinsics, light, str(prep.request_id)))
        except queue.Full:
            with self._count_lock:
                self.dropped += 1
            return
        with self._count_lock:
            self.received += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                labels, k, res, name = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.acc.add(labels, k, res, name=name)
            except Exception:  # a view that cannot be cast must not stop learning
                log.exception("learning: the evidence of view %s could not be cast", name)
                with self._count_lock:
                    self.failed += 1
            finally:
                with self._count_lock:
                    self.processed += 1

    # -- the routes' work ----------------------------------------------------------------------
    def _require(self):
        if not self.enabled:
            raise ServiceError(409, "learning_off", "learning is off: start the server with --learn --learn-out DIR to "
                               "accumulate evidence from its traffic and write updated models")
        if self.acc is None:
            raise ServiceError(503, "starting", "the service is still starting")
        return self.acc

    def _counts(self) -> dict:
        with self._count_lock:
            return {"views_received": self.received, "views_dropped": self.dropped, "views_failed": self.failed,
                    "views_queued": self.received - self.processed}

    def evidence(self) -> dict:
        acc = self._require()
        summary, changes = acc.snapshot()
        return {"learning": True, **self._counts(), **summary, "top_changes": acc.top_changes(changes, TOP_CHANGES)}

    def write(self) -> dict:
        from ..errors import SemvpsError

        acc = self._require()
        with self._write_lock:
            now = datetime.now(timezone.utc)
            stem = "updated-" + now.strftime("%Y%m%dT%H%M%S.%fZ")
            out = self.out_dir / (stem + (".json" if self.model_format == "cityjson" else ".obj"))
            report = self.out_dir / (stem + ".CHANGES.json")
            t0 = time.perf_counter()
            try:
                doc = acc.write(out, report)
            except SemvpsError as e:
                raise ServiceError(409, "no_evidence", str(e)) from None
            except OSError as e:
                log.error("learning: writing %s failed: %s", out, e)
                raise ServiceError(500, "write_failed", f"the updated model could not be written ({e.strerror or e})") from None
        return {"written_at": now.isoformat().replace("+00:00", "Z"), "format": self.model_format,
                "model": doc["outputs"]["model"], "mtl": doc["outputs"].get("mtl"), "changes": str(report),
                "summary": doc["summary"], "top_changes": acc.top_changes(doc["changes"], TOP_CHANGES),
                "write_s": time.perf_counter() - t0}

    def info(self) -> dict:
        """What GET /v1/info says about learning."""
        return {"enabled": self.enabled, "output_format": self.model_format if self.enabled else None,
                "queue_size": self.queue_size if self.enabled else None,
                "routes": ["GET /v1/model/evidence", "POST /v1/model/updates"]}


def register(app, learner: Learner, auth: list, errors: dict) -> None:
    """Add the learning routes to ``app`` (``auth``: the app's API-key dependencies; ``errors``:
    the OpenAPI error responses to list)."""
    import asyncio

    from . import schemas as S

    @app.get("/v1/model/evidence", response_model=S.LearnEvidence, responses={**errors, 409: errors[422]},
             dependencies=auth, tags=["learning"])
    async def model_evidence():
        """What the service has learnt from its traffic so far, and what a write would change now (409 when learning is off)."""
        return await asyncio.get_running_loop().run_in_executor(None, learner.evidence)

    @app.post("/v1/model/updates", response_model=S.LearnWrite, status_code=201, responses={**errors, 409: errors[422]},
              dependencies=auth, tags=["learning"])
    async def model_updates():
        """Decide now and write the updated model and its CHANGES.json into the server's --learn-out folder."""
        return await asyncio.get_running_loop().run_in_executor(None, learner.write)
