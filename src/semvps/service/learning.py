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
  beside it (201); answers the file names (in the server's folder, never its absolute path)
  and the summary.  The output folder is the server's own, never a path from the client.
  The evidence is kept (a later write includes it).  Nothing is written when the decision
  changes no face, or the same faces to the same classes as the last write (200, ``written:
  false``, the summary); at most ``keep`` versions are kept (the oldest deleted); a write
  comes at most every ``min_interval_s`` (429 ``too_many_writes`` with Retry-After).

Who may: on a server with API keys, both routes need a key named in ``admin_keys`` (``semvps
serve --learn-admin-keys``; none by default: 403 ``forbidden``); on an unkeyed (loopback)
server anyone local may read and write.  Every view carries its client (the hashed key, else
the hashed address) and its labels' content hash; copies count once, and on a keyed server
a change needs views from ``min_keys`` (default 2) clients
(:class:`semvps.update.accumulate.EvidenceAccumulator`).

Errors: 409 ``learning_off`` (the server was started without ``--learn``), 409
``no_evidence`` (no view has been used yet: nothing is written), 500 ``write_failed`` (the
files could not be written; nothing partial is left, writes are atomic).

The served DB follows (``--learn-db``, :mod:`.learn_db`): with a local ``--db``, each write is
answered 202 with ``db_update`` (queued) instead of 201, and a background thread builds the
DB's next version for the written model beside the served one (only the positions that see a
change re-rendered), verifies it and swaps the service's scene and DB to it atomically
(requests in flight finish on the old version).  ``GET /v1/model/updates/latest`` answers the
update's state (``serving`` when done, with the new model hash and the positions
re-rendered; ``failed`` with the error, the old version still serving); ``/v1/info`` says the
served version (``scene.version``).  A write while an update runs: 409 ``db_update_running``.

Partial changes (``--learn-cell-edge-m E``, ``create_app(learn_cell_edge_m=E)``; off by
default): the model's walls are split into cells and the evidence cast onto them, decided per
connected region of cells and written on the input's own faces exactly as ``semvps
update-model --cell-edge-m E`` does (:mod:`semvps.update.cells`: the same split, caster,
decision and label textures, ``--learn-texel-m`` a texel; the output is OBJ + MTL + label PNGs,
also for a CityJSON model): a re-clad shop front on a one-mesh model is learnt.  Its
CHANGES.json is update-model's document (per change the cell, the written model's face
``model_face`` and its ``triangle_model_m``, the evidence), with the view records; the same
views at the same poses give the same changes.  On a keyed server a region changes only when
its agreeing views come from ``min_keys`` clients.  With ``--learn-db`` the written model's
faces are the input's, so the DB follows as for per-face changes (a label texture's content
makes a face changed).

Memory: the accumulator's (per-face and per-surface vote arrays, O(faces x classes); the
last ``max_records`` view records) plus at most ``queue_size`` label images in the queue.
With cells, a region is decided on each view's votes pooled over it (which running sums
cannot give), so the views' cell evidence (cells seen x classes each, ~0.5 MB a view at 320 px)
is kept: the last ``max_cell_views`` (default 500) views, older ones forgotten; the running
sums are the views per cell only (O(cells)); a decision (each ``GET /v1/model/evidence`` after
new views, each write) allocates O(cells x classes) for its duration (~5 x 8 bytes a cell and
class; the split scene and its ray caster stay, ~150 bytes a cell).  ``GET /v1/model/evidence``
reports ``cells`` (cells, views kept / forgotten, bytes).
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

import numpy as np
from fastapi import Request

from .engine import ServiceError

__all__ = ["Learner", "register", "DEFAULT_QUEUE_SIZE"]

log = logging.getLogger("semvps.service.learning")

DEFAULT_QUEUE_SIZE = 64
TOP_CHANGES = 5
DEFAULT_KEEP = 5
DEFAULT_MIN_INTERVAL_S = 10.0
#: with cells: the views whose cell evidence is kept (the newest; ~64 bytes a cell seen: ~0.3-0.5 MB a
#: street view at 250-320 px, so ~150-250 MB in all)
DEFAULT_MAX_CELL_VIEWS = 500


class Learner:
    """The service's learning option: a bounded queue, one thread, an accumulator, explicit writes."""

    def __init__(self, out_dir: str | Path | None = None, *, queue_size: int = DEFAULT_QUEUE_SIZE, max_records: int = 1000,
                 keep: int = DEFAULT_KEEP, min_interval_s: float = DEFAULT_MIN_INTERVAL_S, admin_keys=(),
                 keyed: bool = False, min_keys: int | None = None, learn_db: str | Path | None = None,
                 cell_edge_m: float | None = None, texel_m: float | None = None, min_change_m2: float | None = None,
                 max_cell_views: int = DEFAULT_MAX_CELL_VIEWS):
        from ..update.split import DEFAULT_MIN_CHANGE_M2
        from ..update.textures import DEFAULT_TEXEL_M

        self.enabled = out_dir is not None
        if learn_db is not None and not self.enabled:
            raise ValueError("--learn-db needs --learn (and --learn-out DIR): the DB follows the models learning writes")
        if cell_edge_m is not None and not self.enabled:
            raise ValueError("--learn-cell-edge-m needs --learn (and --learn-out DIR)")
        if cell_edge_m is not None and not (cell_edge_m > 0):
            raise ValueError(f"--learn-cell-edge-m must be > 0 (metres), got {cell_edge_m}")
        if cell_edge_m is None and (texel_m is not None or min_change_m2 is not None):
            raise ValueError("--learn-texel-m is used only with --learn-cell-edge-m (label textures of partly changed faces)")
        if texel_m is not None and not (texel_m > 0):
            raise ValueError(f"--learn-texel-m must be > 0 (metres), got {texel_m}")
        if min_change_m2 is not None and not (min_change_m2 >= 0):
            raise ValueError(f"the smallest learnt change must be >= 0 m², got {min_change_m2}")
        if int(max_cell_views) < 1:
            raise ValueError(f"the cell evidence's kept views must be >= 1, got {max_cell_views}")
        self.cell_edge_m = None if cell_edge_m is None else float(cell_edge_m)
        self.texel_m = DEFAULT_TEXEL_M if texel_m is None else float(texel_m)
        self.min_change_m2 = DEFAULT_MIN_CHANGE_M2 if min_change_m2 is None else float(min_change_m2)
        self.max_cell_views = int(max_cell_views)
        self.split = None  # with cells: the CellSplit of the served model
        self._cell_caster = None
        self._cell_lock = threading.Lock()
        self._cell_cache: tuple | None = None  # (kept views' state, the region decision on them)
        if int(keep) < 1:
            raise ValueError(f"--learn-keep must be >= 1, got {keep}")
        if not min_interval_s >= 0:
            raise ValueError(f"the learning write interval must be >= 0 s, got {min_interval_s}")
        self.keep, self.min_interval_s = int(keep), float(min_interval_s)
        self.keyed = bool(keyed)
        self._admin = tuple(k.encode() for k in admin_keys)
        self.min_keys = int(min_keys) if min_keys is not None else (2 if self.keyed else 1)
        self._last_write = -float("inf")
        self._last_signature: str | None = None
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
        self.follower = None
        if learn_db is not None:
            from .learn_db import DBFollower

            self.follower = DBFollower(learn_db, self.keep)

    # -- life cycle (the app's lifespan) -------------------------------------------------------
    def start(self, engine) -> None:
        """Build the accumulator on the engine's scene (after ``engine.start``) and start the thread."""
        if not self.enabled:
            return
        from ..update.accumulate import EvidenceAccumulator, is_cityjson

        spec = engine.scene_spec
        path = Path(spec) if isinstance(spec, (str, Path)) and not str(spec).startswith("synthetic:") else None
        self.model_format = "cityjson" if is_cityjson(path) and self.cell_edge_m is None else "obj"
        if self.cell_edge_m is None:
            self.acc = EvidenceAccumulator(engine.localizer, model_path=path if self.model_format == "cityjson" else None,
                                           max_records=self.max_records, min_keys=self.min_keys)
        else:  # update-model --cell-edge-m's split, caster and rules (semvps.update.cells)
            from ..render import RayCaster
            from ..update.cells import cell_accumulator, cell_split

            self.split = cell_split(engine.localizer.scene, self.cell_edge_m)
            self._cell_caster = RayCaster(self.split.cells)
            self.acc = cell_accumulator(self._cell_caster, max_records=self.max_records, min_keys=self.min_keys,
                                        max_views=self.max_cell_views)
            n_split = int((np.bincount(self.split.parent, minlength=self.split.scene.n_faces) > 1).sum())
            log.info("learning on cells: %d wall faces split, %d cells of at most %g m", n_split, self.split.n_cells,
                     self.cell_edge_m)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="semvps-learn", daemon=True)
        self._thread.start()
        if self.follower is not None:
            self.follower.start(engine)

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        alive = False
        if self._thread is not None:
            self._thread.join(timeout_s)
            alive = self._thread.is_alive()
            self._thread = None
        if self.follower is not None:
            self.follower.stop()
        if self._cell_caster is not None and not alive:  # never under a view still being cast
            self._cell_caster.close()
            self._cell_caster = None

    # -- the hook: after an answer -----------------------------------------------------------
    def submit(self, prep, res, client: str | None = None) -> None:
        """Hand one answered query (its prepared labels and camera, the result, its client's
        hashed id) to the thread; never blocks (a full queue drops the view, counted)."""
        if self.acc is None or self._stop.is_set():
            return
        # only what the evidence needs: the result's search arrays are not kept alive in the queue
        light = SimpleNamespace(pose=res.pose, status=res.status, reason=res.reason, uncertainty=res.uncertainty)
        try:
            self._q.put_nowait((prep.labels, prep.intrinsics, light, str(prep.request_id), client))
        except queue.Full:
            with self._count_lock:
                self.dropped += 1
            return
        with self._count_lock:
            self.received += 1

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                labels, k, res, name, client = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                from ..update.accumulate import content_hash

                self.acc.add(labels, k, res, name=name, key=client, content_hash=content_hash(labels))
            except Exception:  # a view that cannot be cast must not stop learning
                log.exception("learning: the evidence of view %s could not be cast", name)
                with self._count_lock:
                    self.failed += 1
            finally:
                with self._count_lock:
                    self.processed += 1

    # -- the routes' work ----------------------------------------------------------------------
    def allowed(self, got: str | None) -> bool:
        """Whether a request with API key ``got`` may read the evidence and write (module docstring)."""
        if not self.keyed:
            return True
        from .app import key_matches

        return bool(self._admin) and key_matches(None if got is None else got.encode(), self._admin)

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

    def _decide(self, acc) -> tuple[dict, list]:
        """(the summary, the changes a write would make now): per face / surface, or with cells per
        region of cells (:func:`semvps.update.split.decide_regions` on the kept views, a region needing
        ``min_keys`` clients; the decision is cached until a view is kept or forgotten)."""
        if self.split is None:
            return acc.snapshot()
        from ..update.cells import regions_with_keys
        from ..update.split import decide_regions

        ev, keys, summary = acc.kept()
        state = (len(ev.views), ev.views[0].index if ev.views else -1, ev.views[-1].index if ev.views else -1)
        with self._cell_lock:
            hit = self._cell_cache is not None and self._cell_cache[0] == state
            changes = self._cell_cache[1] if hit else None
        if changes is None:
            changes = regions_with_keys(decide_regions(ev, acc.rule, self.min_change_m2), keys, self.min_keys)
            with self._cell_lock:
                self._cell_cache = (state, changes)
        return self._cell_summary(acc, summary, changes, len(ev.views)), changes

    def _cell_summary(self, acc, base: dict, changes: list, views_kept: int, written=None) -> dict:
        """``base`` (the accumulator's summary) with ``changes`` (cells) and the ``cells`` block (schemas.LearnCells)."""
        from ..update.cells import cells_summary

        sp = self.split
        s = {**base, **acc.change_counts(changes)}
        cs = cells_summary(sp, changes, written)
        mem = acc.memory_bytes()
        s["faces"] = sp.scene.n_faces
        s["cells"] = {"cell_edge_m": sp.edge_m, "cells": sp.n_cells, "model_faces": sp.scene.n_faces, "cells_seen": s["faces_seen"],
                      "cells_changed": cs["cells_changed"], "faces_with_changed_cells": cs["faces_with_changed_cells"],
                      "area_changed_m2": cs["area_changed_m2"], "min_change_m2": self.min_change_m2, "texel_m": self.texel_m,
                      "views_kept": int(views_kept), "views_forgotten": int(acc.views_forgotten), "max_views": self.max_cell_views,
                      "running_sums_bytes": mem["running_sums"], "kept_views_bytes": mem["kept_views"]}
        if written is not None:
            s["cells"].update(faces_reassigned=cs["faces_reassigned"], label_textures=len(cs["label_textures"]),
                              area_written_m2=cs["area_written_m2"])
        return s

    def evidence(self) -> dict:
        acc = self._require()
        counts = self._counts()  # before the decision: a view counted as processed is in it
        summary, changes = self._decide(acc)
        return {"learning": True, **counts, **summary, "top_changes": acc.top_changes(changes, TOP_CHANGES)}

    def _write_cells(self, acc, base: dict, views_kept: int, changes: list, out: Path, report: Path
                     ) -> tuple[dict | None, dict | None]:
        """Write ``changes`` (cells) on the model's faces as update-model does (label textures, OBJ) and
        its CHANGES.json (update-model's document); (the document, the answer's summary), or (None, None)
        when no change is left as written (regions under ``min_change_m2``)."""
        from ..io import atomic_write_json
        from ..update.cells import cells_summary, changes_json
        from ..update.textures import textured_scene
        from ..update.write import write_obj

        sp = self.split
        written = textured_scene(sp.scene, sp.cells, sp.parent, changes, texel_m=self.texel_m, min_change_m2=self.min_change_m2)
        if not written.changes:
            return None, None
        write_obj(written.scene, out)
        pngs = sorted(out.parent.glob(f"{out.stem}.*.labels.png"))
        outputs = {"model": str(out), "mtl": str(out.with_suffix(".mtl")), "label_textures": [str(q) for q in pngs],
                   "report": str(report)}
        doc = acc.report(written.changes, outputs)
        doc["model"] = sp.scene.name
        doc["summary"] = {**base, **acc.change_counts(written.changes), "faces": sp.scene.n_faces,  # the decision's state
                          **cells_summary(sp, written.changes, written)}
        doc["changes"] = changes_json(sp.scene, written.changes, sp)
        doc["min_change_m2"], doc["texel_m"] = self.min_change_m2, self.texel_m
        atomic_write_json(report, doc)
        return doc, self._cell_summary(acc, base, written.changes, views_kept, written)

    def write(self) -> tuple[int, dict]:
        """(HTTP status, answer): 201 and the files written, or 200 and the summary when nothing
        changed (module docstring)."""
        import hashlib

        from ..errors import SemvpsError

        acc = self._require()
        with self._write_lock:
            busy = self.follower.busy() if self.follower is not None else None
            if busy:
                raise ServiceError(409, "db_update_running", f"the DB's update to the last written model is still running "
                                   f"(state {busy}): poll GET /v1/model/updates/latest and write again when it is done")
            summary, changes = self._decide(acc)
            if not summary["views_used"]:
                raise ServiceError(409, "no_evidence", f"no view has been used yet ({summary['views']} received, all "
                                   "skipped): nothing to write")
            sig = hashlib.sha256(repr(sorted((c.face, c.new_class) for c in changes)).encode()).hexdigest()
            if not changes or sig == self._last_signature:
                why = "no face would change" if not changes else "the same changes as the last written version"
                return 200, {"written": False, "reason": why, "summary": summary,
                             "top_changes": acc.top_changes(changes, TOP_CHANGES)}
            wait = self._last_write + self.min_interval_s - time.monotonic()
            if wait > 0:
                raise ServiceError(429, "too_many_writes", f"a model was written less than {self.min_interval_s:g} s ago: "
                                   f"retry in {wait:.1f} s")
            now = datetime.now(timezone.utc)
            stem = "updated-" + now.strftime("%Y%m%dT%H%M%S.%fZ")
            out = self.out_dir / (stem + (".json" if self.model_format == "cityjson" else ".obj"))
            report = self.out_dir / (stem + ".CHANGES.json")
            t0 = time.perf_counter()
            try:
                if self.split is None:
                    doc = acc.write(out, report)
                    written_summary = doc["summary"]
                else:
                    base = {k: v for k, v in summary.items() if k != "cells"}
                    doc, written_summary = self._write_cells(acc, base, summary["cells"]["views_kept"], changes, out, report)
            except SemvpsError as e:
                raise ServiceError(409, "no_evidence", str(e)) from None
            except OSError as e:
                log.error("learning: writing %s failed: %s", out, e)
                self._remove_version(stem)
                raise ServiceError(500, "write_failed", f"the updated model could not be written ({e.strerror or e})") from None
            if doc is None:  # every region of cells was under min_change_m2 as written (label texels)
                return 200, {"written": False, "reason": f"no change of {self.min_change_m2:g} m² or more as written",
                             "summary": summary, "top_changes": acc.top_changes(changes, TOP_CHANGES)}
            self._last_write, self._last_signature = time.monotonic(), sig
            removed = self._prune()
            mtl = doc["outputs"].get("mtl")
            pngs = [Path(q) for q in doc["outputs"].get("label_textures", [])]
            db_update = None
            if self.follower is not None:
                files = [out] + ([Path(mtl)] if mtl is not None and Path(mtl).is_file() else []) + pngs
                db_update = self.follower.submit(out, files)
        return 201 if db_update is None else 202, {
            "written": True, "written_at": now.isoformat().replace("+00:00", "Z"), "format": self.model_format,
            "model": Path(doc["outputs"]["model"]).name, "mtl": None if mtl is None else Path(mtl).name,
            "label_textures": [q.name for q in pngs], "changes": report.name, "removed": removed, "summary": written_summary,
            "top_changes": acc.top_changes(doc["changes"], TOP_CHANGES), "write_s": time.perf_counter() - t0,
            "db_update": db_update}

    def _prune(self) -> list[str]:
        """Delete the versions beyond the newest ``keep`` (their model, MTL and CHANGES.json); the names removed."""
        stems = sorted({p.name.split(".")[0] + "." + p.name.split(".")[1] for p in self.out_dir.glob("updated-*.CHANGES.json")})
        removed = []
        for stem in stems[: max(0, len(stems) - self.keep)]:
            removed += self._remove_version(stem)
        return removed

    def _remove_version(self, stem: str) -> list[str]:
        """Delete one version's files (model, MTL, label PNGs, CHANGES.json); the names removed."""
        removed = []
        for p in [self.out_dir / (stem + s) for s in (".obj", ".mtl", ".json", ".CHANGES.json")] + \
                sorted(self.out_dir.glob(f"{stem}.*.labels.png")):
            try:
                p.unlink()
                removed.append(p.name)
            except FileNotFoundError:
                pass
        return removed

    def info(self) -> dict:
        """What GET /v1/info says about learning."""
        return {"enabled": self.enabled, "output_format": self.model_format if self.enabled else None,
                "queue_size": self.queue_size if self.enabled else None, "keep": self.keep if self.enabled else None,
                "min_write_interval_s": self.min_interval_s if self.enabled else None,
                "admin_only": self.keyed, "min_keys": self.min_keys if self.enabled else None,
                "learn_db": self.follower is not None,
                "cell_edge_m": self.cell_edge_m if self.enabled else None,
                "texel_m": self.texel_m if self.enabled and self.cell_edge_m is not None else None,
                "db_update": None if self.follower is None else self.follower.latest(),
                "db_versions": None if self.follower is None else self.follower.versions(),
                "routes": ["GET /v1/model/evidence", "POST /v1/model/updates"]
                + (["GET /v1/model/updates/latest"] if self.follower is not None else [])}

    def latest_update(self) -> dict:
        """The latest DB update's status (``--learn-db``), or ServiceError (409 learning / learn-db off, 404 none yet)."""
        self._require()
        if self.follower is None:
            raise ServiceError(409, "learn_db_off", "the served DB does not follow the learnt models: start the server with "
                               "--learn-db (and a local --db)")
        j = self.follower.latest()
        if j is None:
            raise ServiceError(404, "no_update", "no model has been written since the server started: nothing to follow yet")
        return j


def register(app, learner: Learner, auth: list, errors: dict) -> None:
    """Add the learning routes to ``app`` (``auth``: the app's API-key dependencies; ``errors``:
    the OpenAPI error responses to list)."""
    import asyncio

    from . import schemas as S

    from fastapi.responses import JSONResponse

    def _admin(request: Request) -> None:
        if not learner.allowed(request.headers.get("x-api-key")):
            raise ServiceError(403, "forbidden", "learning is for the keys named by --learn-admin-keys (this key is not one)")

    @app.get("/v1/model/evidence", response_model=S.LearnEvidence, responses={**errors, 403: errors[422], 409: errors[422]},
             dependencies=auth, tags=["learning"])
    async def model_evidence(request: Request):
        """What the service has learnt from its traffic so far, and what a write would change now (409 when learning is off)."""
        _admin(request)
        return await asyncio.get_running_loop().run_in_executor(None, learner.evidence)

    @app.post("/v1/model/updates", response_model=S.LearnWrite, status_code=201,
              responses={**errors, 200: {"model": S.LearnWrite}, 202: {"model": S.LearnWrite}, 403: errors[422],
                         409: errors[422], 429: errors[422]},
              dependencies=auth, tags=["learning"])
    async def model_updates(request: Request):
        """Decide now and write the updated model and its CHANGES.json into the server's --learn-out folder
        (201; with --learn-db 202: the served DB's update to it is queued, poll GET /v1/model/updates/latest);
        200 and nothing written when no face would change, or the same faces as the last write."""
        _admin(request)
        status, out = await asyncio.get_running_loop().run_in_executor(None, learner.write)
        return JSONResponse(S.LearnWrite.model_validate(out).model_dump(mode="json"), status_code=status)

    @app.get("/v1/model/updates/latest", response_model=S.LearnDBUpdate,
             responses={**errors, 403: errors[422], 404: errors[422], 409: errors[422]}, dependencies=auth, tags=["learning"])
    async def model_updates_latest(request: Request):
        """With --learn-db: the state of the served DB's update to the latest written model (serving = done)."""
        _admin(request)
        return learner.latest_update()
