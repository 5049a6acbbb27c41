"""The served DB follows the learnt model (``semvps serve --learn --learn-db``, issue 22).

After ``POST /v1/model/updates`` has written an updated model (:mod:`.learning`), the
:class:`DBFollower`'s own background thread (never a request thread) builds the DB's next
version and swaps it in while the service answers:

1. **copy**: the served DB folder is copied to a hidden ``.NAME.learn-NNNN.SUFFIX.partial-*``
   folder beside it (a local DB only: a URL DB is refused at start-up);
2. **follow**: :func:`semvps.db.follow.update_database` re-renders there only the positions
   whose panoramas see a changed face (the written model, loaded as ``semvps serve --model``
   would load it, against the served one); the rest is the served version's, so the result
   is bit-identical to a build from scratch on the written model;
3. **verify**: :func:`semvps.db.verify_database` (every checksum, the model files' hashes);
   then the folder is renamed to ``NAME.learn-NNNN.SUFFIX`` (NNNN counts up, never reused);
4. **swap**: the new scene's :class:`~semvps.api.Localizer` and DB are opened (and the DB's
   KD-tree and cache warmed as at start-up), then :meth:`.engine.Engine.swap` replaces the
   served version in one reference swap under a lock: requests in flight finish on the old
   version, the next request runs on the new one.

Versions: the newest ``keep`` (``--learn-keep``) learnt DB folders are kept on disk; an older
one is deleted once no request uses it (the swapped-out versions are closed as soon as their
last request ends).  The DB the server was started with is the operator's: never deleted.
A failed step leaves the served version as it was (``state: failed`` with the error; the
partial folder removed).  Partial folders of a server killed half-way are removed at the next
start.  One update at a time: a write while one runs is refused (409 ``db_update_running``).

The evidence stays relative to the model the server started with: each written model is that
model plus every change decided so far, and each DB version follows the served one to it.
"""

from __future__ import annotations

import logging
import re
import shutil
import threading
import time
import uuid
from pathlib import Path

import numpy as np

__all__ = ["DBFollower", "check_learn_db", "RUNNING_STATES", "RENDER_THREADS"]

log = logging.getLogger("semvps.service.learn_db")

#: States of an update still under way (a write is refused meanwhile).
RUNNING_STATES = ("queued", "copying", "rendering", "verifying", "swapping")
#: Render threads of an update: the service's workers keep the other cores.
RENDER_THREADS = 1
_JANITOR_S = 0.25


def check_learn_db(db) -> Path:
    """The local DB folder ``--learn-db`` follows, or ValueError naming the flag (no DB, a URL)."""
    from ..db import store as S

    if db is None:
        raise ValueError("--learn-db needs --db DB: it builds the served DB's next version beside it")
    loc = S.location(db)
    if not loc.is_local:
        raise ValueError(f"--learn-db: the DB {db} is a URL; the learnt DB versions are built beside a local DB folder only "
                         "(serve a local copy, or update the DB offline with semvps build --update)")
    return loc.local_path


def _name_parts(path: Path) -> tuple[str, str]:
    """(stem, suffix) of a DB folder name: ``db.zarr`` -> (``db``, ``.zarr``); a learnt version's stem is its origin's."""
    stem, suffix = (path.name[: -len(path.suffix)], path.suffix) if path.suffix else (path.name, "")
    return re.sub(r"\.learn-\d{4,}$", "", stem), suffix


class DBFollower:
    """Builds, verifies and swaps in the served DB's next version after each learnt model (module docstring)."""

    def __init__(self, db_path: str | Path, keep: int):
        self.origin = check_learn_db(db_path)
        self.keep = int(keep)
        self.stem, self.suffix = _name_parts(self.origin)
        self._engine = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._job: dict | None = None  # the latest update (its status, what GET /v1/model/updates/latest answers)
        self._pending: dict | None = None  # a queued job's inputs
        self._made: list[tuple[int, Path]] = []  # learnt versions this server made, oldest first
        self._open: set[Path] = set()  # learnt versions whose Localizer is still open
        self._doomed: set[Path] = set()  # beyond keep: deleted once closed
        self._held = []  # the start-up version once swapped out: the evidence casts onto its scene (closed at stop)

    # -- life cycle ------------------------------------------------------------------------
    def start(self, engine) -> None:
        self._engine = engine
        for p in self.origin.parent.glob(f".{self.stem}.learn-*{self.suffix}.partial-*"):  # a server killed half-way
            shutil.rmtree(p, ignore_errors=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="semvps-learn-db", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for v in self._held:
            v.localizer.close()
        self._held = []

    # -- the routes' side ------------------------------------------------------------------
    def busy(self) -> str | None:
        """The state of an update under way, else None."""
        with self._lock:
            j = self._job
            return j["state"] if j is not None and j["state"] in RUNNING_STATES else None

    def submit(self, model_path: Path, files: list[Path]) -> dict:
        """Queue the DB's update to the model written at ``model_path`` (``files``: it and its MTL); its status."""
        with self._lock:
            n = 1 + max([k for k, _ in self._made] + [self._highest_on_disk()])
            self._job = {"id": uuid.uuid4().hex[:12], "state": "queued", "model": model_path.name, "db_version": n,
                         "db": f"{self.stem}.learn-{n:04d}{self.suffix}", "requested_utc": _utc(), "poll": "/v1/model/updates/latest"}
            self._pending = {"model_path": model_path, "files": list(files), "n": n}
            out = dict(self._job)
        self._wake.set()
        return out

    def latest(self) -> dict | None:
        with self._lock:
            return None if self._job is None else dict(self._job)

    def versions(self) -> list[str]:
        """The learnt DB folders kept on disk (names), oldest first."""
        with self._lock:
            return [p.name for _, p in self._made if p not in self._doomed]

    # -- the thread ------------------------------------------------------------------------
    def _highest_on_disk(self) -> int:
        nums = [int(m.group(1)) for p in self.origin.parent.glob(f"{self.stem}.learn-*{self.suffix}")
                if (m := re.fullmatch(re.escape(self.stem) + r"\.learn-(\d{4,})" + re.escape(self.suffix), p.name))]
        return max(nums, default=0)

    def _set(self, **kw) -> None:
        with self._lock:
            self._job.update(kw)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(_JANITOR_S)
            self._wake.clear()
            self._collect()
            with self._lock:
                todo, self._pending = self._pending, None
            if todo is not None and not self._stop.is_set():
                self._update(**todo)
        self._collect()

    def _collect(self) -> None:
        """Close the swapped-out versions no request uses any more; delete those beyond ``keep``."""
        for v in self._engine.idle_retired():
            if v.version == 0:
                self._held.append(v)  # the evidence accumulator casts onto the start-up scene
                continue
            v.localizer.close()
            p = Path(v.db_path)
            with self._lock:
                self._open.discard(p)
                doomed = p in self._doomed
            if doomed:
                self._delete(p)

    def _delete(self, p: Path) -> None:
        from ..db import store as S

        try:
            S.discard(S.location(p))
        except OSError as e:
            log.warning("learn-db: could not delete the old DB version %s: %s", p.name, e)
            return
        with self._lock:
            self._made = [(k, q) for k, q in self._made if q != p]
            self._doomed.discard(p)

    def _prune(self) -> None:
        with self._lock:
            live = [(k, p) for k, p in self._made if p not in self._doomed]
            old = [p for _, p in live[: max(0, len(live) - self.keep)]]
            self._doomed.update(old)
            now = [p for p in old if p not in self._open]
        for p in now:
            self._delete(p)

    def _update(self, model_path: Path, files: list[Path], n: int) -> None:
        from ..api import Localizer, load_scene
        from ..db import PanoramaDB, verify_database
        from ..db.follow import update_database
        from .engine import ServedVersion

        eng = self._engine
        served = eng.served
        target = self.origin.parent / f"{self.stem}.learn-{n:04d}{self.suffix}"
        tmp = self.origin.parent / f".{target.name}.partial-{uuid.uuid4().hex[:8]}"
        t0 = time.perf_counter()
        old = served.localizer.scene
        try:
            self._set(state="copying")
            shutil.copytree(served.db_path, tmp)
            new = load_scene(str(model_path), eng.crs or old.crs, class_set=old.class_set.name)
            self._set(state="rendering")
            rep = update_database(tmp, new, old_scene=old, model_files=files, n_workers=RENDER_THREADS)
            self._set(state="verifying", faces_changed=rep.faces_changed, positions=rep.n_positions,
                      positions_affected=rep.n_affected, positions_rerendered=rep.n_rerendered,
                      seconds_search=round(rep.seconds_search, 3), seconds_render=round(rep.seconds_render, 3))
            tv = time.perf_counter()
            vr = verify_database(tmp, model_files=files)
            if not vr.ok:
                raise RuntimeError(f"the new DB version failed its verification: {'; '.join(vr.problems[:3])}")
            verify_s = time.perf_counter() - tv
            tmp.rename(target)
            self._set(state="swapping", seconds_verify=round(verify_s, 3))
            db = PanoramaDB.open(target, cache_dir=eng.db_cache_dir)
            try:
                loc = Localizer(new, db=db, strict_db=True)
            except BaseException:
                db.close()
                raise
            _warm(loc, served.localizer.db, eng.warm_up)
            info = {"version": n, "model": model_path.name, "model_sha256": rep.new_scene_sha256,
                    "db_build_id": rep.build_id, "positions_rerendered": rep.n_rerendered}
            with self._lock:
                self._made.append((n, target))
                self._open.add(target)
            eng.swap(ServedVersion(loc, target, n, info))
            self._set(state="serving", model_sha256=rep.new_scene_sha256, previous_model_sha256=rep.old_scene_sha256,
                      db_build_id=rep.build_id, finished_utc=_utc(), seconds=round(time.perf_counter() - t0, 3))
            log.info("learn-db: serving %s (model sha256 %s…, %d of %d positions re-rendered, %.1f s)", target.name,
                     rep.new_scene_sha256[:12], rep.n_rerendered, rep.n_positions, time.perf_counter() - t0)
            self._prune()
        except Exception as e:  # the served version stays; the error is the status
            log.exception("learn-db: the DB update to %s failed", model_path.name)
            shutil.rmtree(tmp, ignore_errors=True)
            with self._lock:
                orphan = target.exists() and target not in {q for _, q in self._made}
            if orphan:  # renamed but never served
                self._delete(target)
            self._set(state="failed", error=f"{type(e).__name__}: {e}".splitlines()[0], finished_utc=_utc(),
                      seconds=round(time.perf_counter() - t0, 3))


def _warm(loc, previous_db, warm_up: bool) -> None:
    """What the start-up warm-up loads, for the new version: its positions and KD-tree and, with
    ``warm_up``, the DB cache of the levels the served version had cached, nearest the centre first."""
    db = loc.db
    pos = db.positions_local
    if not len(pos):
        return
    c = pos[:, :2].mean(axis=0)
    db.within(c, 1.0)
    levels = previous_db.cached_levels() if warm_up and hasattr(previous_db, "cached_levels") else []
    if levels:
        db.prefetch(np.asarray(c), levels)


def _utc() -> str:
    from datetime import datetime, timezone

    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
