"""``semvps localize-batch``: every row of a frame table localized on its own, on a Dask cluster.

The rows are those of ``semvps track --frames`` (:func:`semvps.track.frames.read_frames`);
each is one independent ``semvps localize``: the same :meth:`semvps.Localizer.localize`
call with the same :class:`~semvps.Config`, the query read the same way, the class set
chosen per frame as ``--class-set auto`` does, and the same JSON document
(:meth:`~semvps.localize.LocalizationResult.to_json`) plus ``image`` (the table's cell) and
``row`` (the row's line in the CSV, header = 1, as the frame table's errors number them).

* **The cluster.** ``scheduler="local"``: a :class:`dask.distributed.LocalCluster` of
  ``n_workers`` processes on 127.0.0.1, one thread each, whose ray casting and scoring use
  their share of the cores (``$SEMVPS_THREADS`` = cores // workers); else the address of a running
  scheduler, whose workers must reach the model, the frames' images and the DB by the same
  paths or URLs.  Each worker opens the scene (its ray caster) and the DB once and keeps
  them (:func:`worker_engine`, keyed by model, CRS, class set, DB and cache folder).
* **The output.** A JSON-lines file, one line a frame, in completion order (``row`` says
  where the frame is in the table).  Each line is written whole, flushed and fsync'ed as
  its answer arrives: a crash loses at most the line being written, and a torn last line is
  dropped when the batch is resumed.
* **Resume.** Rows whose ``(row, image)`` is in the output already are skipped (run the
  same command again); ``overwrite=True`` starts afresh.
* **Bad rows.** A row the table cannot give (an unreadable cell), a missing or unreadable
  image, or an input the engine refuses is a line ``{"image", "row", "status": "failed",
  "error"}`` and the rest runs.  What makes every row fail (the model or the DB cannot be
  opened, a DB of another model) stops the batch with one error (:class:`BatchSetupError`).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .api import Config, Localizer, Prior, choose_class_set, load_query, load_scene
from .cluster import dask_client as _dask_client
from .errors import SemvpsError
from .track.frames import Frame, read_frames

__all__ = ["BatchSpec", "BatchSummary", "BatchSetupError", "localize_frame", "run_batch", "done_rows", "frame_prior",
           "worker_engine", "worker_opens", "warm_worker"]

#: Futures in flight per worker: enough to keep each busy while the client writes lines,
#: few enough that a table of a million rows is not a million futures at once.
IN_FLIGHT_PER_WORKER = 4
#: Localizers a worker keeps (one per model x class set x DB); the oldest is closed past it.
MAX_WORKER_ENGINES = 4


class BatchSetupError(SemvpsError):
    """What fails every row of a batch (the model, the DB, the cluster): the batch stops."""


@dataclass(frozen=True)
class BatchSpec:
    """What every frame of a batch is localized with (sent to the workers with each frame)."""

    model: str  # a model file/folder or synthetic:PRESET[:SEED], as ``semvps localize --model``
    camera: str  # the camera spec of every frame (``--camera``)
    config: Config  # the configuration ``semvps localize`` builds from its flags
    db: str | None = None  # a panorama DB path or URL (``--db``)
    crs: str | None = None
    palette: str = "auto"
    class_set: str = "auto"  # auto (chosen per frame, as ``semvps localize``) | materials | coarse | fine
    cache_dir: str | None = None  # disk cache of the DB's objects on each worker (``PanoramaDB.open(cache_dir=)``)


@dataclass(frozen=True)
class BatchSummary:
    rows: int  # rows of the table
    skipped: int  # already in the output (resumed)
    localized: int  # lines written with an answer
    failed: int  # lines written with an error
    wall_s: float
    where: str  # the cluster
    out: Path
    setup_s: float = 0.0  # until every worker had the scene and the DB open (cluster start included)

    @property
    def frames_per_s(self) -> float:
        n = self.localized + self.failed
        return n / self.wall_s if self.wall_s > 0 else math.nan


# ----------------------------------------------------------------------------- on a worker

_LOCK = threading.Lock()
_SCENES: dict[tuple, object] = {}
_ENGINES: dict[tuple, Localizer] = {}
_OPENS = {"scene": 0, "engine": 0}


def worker_opens() -> dict[str, int]:
    """How many scenes and Localizers (scene + DB) this process opened (run on each worker)."""
    with _LOCK:
        return dict(_OPENS)


def _scene(spec: BatchSpec, class_set):
    key = (spec.model, spec.crs, None if class_set is None else class_set.name)
    with _LOCK:
        sc = _SCENES.get(key)
        if sc is None:
            try:
                sc = load_scene(spec.model, spec.crs, class_set=class_set)
            except (ValueError, OSError) as e:
                raise BatchSetupError(f"model {spec.model}: {_line(e)}") from None
            if len(_SCENES) >= MAX_WORKER_ENGINES:
                _SCENES.pop(next(iter(_SCENES)))
            _SCENES[key] = sc
            _OPENS["scene"] += 1
        return sc


def worker_engine(spec: BatchSpec, scene) -> Localizer:
    """This process's Localizer of ``scene`` (and the spec's DB), opened on first use."""
    key = (spec.model, spec.crs, scene.class_set.name, spec.db, spec.cache_dir)
    with _LOCK:
        loc = _ENGINES.get(key)
        if loc is None:
            db = None
            try:
                if spec.db is not None:
                    from .db import open_db
                    from .db.mapped import db_for_class_set

                    db = db_for_class_set(open_db(spec.db, cache_dir=spec.cache_dir), scene.class_set)
                loc = Localizer(scene, db=db, strict_db=False)  # as `semvps localize --db`
            except (ValueError, OSError) as e:
                raise BatchSetupError(f"panorama DB {spec.db}: {_line(e)}" if spec.db else _line(e)) from None
            if len(_ENGINES) >= MAX_WORKER_ENGINES:
                _ENGINES.pop(next(iter(_ENGINES))).close()
            _ENGINES[key] = loc
            _OPENS["engine"] += 1
        return loc


def warm_worker(spec: BatchSpec) -> dict[str, int]:
    """Open this worker's scene and Localizer before any row (a setup error surfaces once, here)."""
    from .classes import get_class_set

    worker_engine(spec, _scene(spec, None if spec.class_set == "auto" else get_class_set(spec.class_set)))
    return worker_opens()


def frame_prior(f: Frame) -> Prior:
    """The GNSS/IMU prior of a frame-table row (the columns of ``semvps track``)."""
    return Prior(position_model=f.position_model, latlon=f.latlon, yaw_deg=f.yaw_deg, pitch_deg=f.pitch_deg,
                 roll_deg=f.roll_deg, accuracy_m=f.accuracy_m, yaw_accuracy_deg=f.yaw_accuracy_deg)


def _line(e: BaseException) -> str:
    s = str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e)
    return s.splitlines()[0] if s.strip() else type(e).__name__


def _where(f: Frame) -> dict:
    return {"image": f.image_text or (str(f.image) if f.image is not None else None), "row": f.index + 2}


def failed_line(f: Frame, error: str) -> dict:
    return {**_where(f), "status": "failed", "error": error}


def localize_frame(spec: BatchSpec, f: Frame) -> dict:
    """One row, as ``semvps localize`` localizes one query: the output line (answer or error).
    Raises :class:`BatchSetupError` only for what would fail every row."""
    if f.error:
        return failed_line(f, f.error)
    from .classes import get_class_set

    want = None if spec.class_set == "auto" else get_class_set(spec.class_set)
    sc = _scene(spec, want)
    try:
        if f.image is None or not Path(f.image).is_file():
            raise FileNotFoundError(f"image {str(f.image)!r} not found")
        q = load_query(f.image, palette=spec.palette, camera=spec.camera, class_set=sc.class_set)
        if want is None:  # --class-set auto: per query, as `semvps localize` chooses
            choice = choose_class_set(sc, q)
            if choice.class_set != sc.class_set:
                sc = _scene(spec, choice.class_set)
                q = load_query(f.image, palette=spec.palette, camera=spec.camera, class_set=sc.class_set)
        loc = worker_engine(spec, sc)
        res = loc.localize(q, frame_prior(f), spec.config)
    except BatchSetupError:
        raise
    except (ValueError, OSError, KeyError) as e:
        return failed_line(f, f"image {f.image_text or f.image}: {_line(e)}")
    return {**_where(f), **res.to_json()}


# ----------------------------------------------------------------------------- the output file


def done_rows(out: str | Path) -> set[tuple[int, str | None]]:
    """``(row, image)`` of every line of an output file (empty when there is none).  A torn
    last line (a crash while it was written) is cut off the file; a broken line before the
    last one raises naming the file and line."""
    p = Path(out)
    if not p.exists():
        return set()
    data = p.read_bytes()
    done: set[tuple[int, str | None]] = set()
    pos = 0
    lines = data.split(b"\n")
    for k, raw in enumerate(lines):
        last = k == len(lines) - 1
        if raw.strip():
            try:
                d = json.loads(raw)
                key = (int(d["row"]), d["image"])
            except (ValueError, KeyError, TypeError):
                if last or (k == len(lines) - 2 and not lines[-1].strip()):
                    with open(p, "r+b") as fh:  # a torn last line: drop it and redo that row
                        fh.truncate(pos)
                    return done
                raise BatchSetupError(f"{p}: line {k + 1} is not a result line of semvps localize-batch "
                                      "(give another --out, or --overwrite)") from None
            done.add(key)
        pos += len(raw) + 1
    if data and not data.endswith(b"\n"):  # a whole JSON line without its newline
        with open(p, "ab") as fh:
            fh.write(b"\n")
    return done


class _Lines:
    """Appends one JSON line at a time: written whole, flushed and fsync'ed."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a", encoding="utf-8")

    def write(self, doc: dict) -> None:
        self._f.write(json.dumps(doc) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


# ----------------------------------------------------------------------------- the client


def dask_client(scheduler: str, n_workers: int, engine_threads: int | None = None):
    """(client, where): :func:`semvps.cluster.dask_client` for ``localize-batch``."""
    return _dask_client(scheduler, n_workers, engine_threads, what="localize-batch", error=BatchSetupError)


def check_spec(spec: BatchSpec) -> None:
    """What the client can check before any worker starts (each raises one line)."""
    from .camera import parse_camera
    from .geo import validate_crs

    if spec.crs is not None:
        validate_crs(spec.crs, "--crs")
    parse_camera(spec.camera)
    if spec.class_set != "auto":
        from .classes import get_class_set

        try:
            get_class_set(spec.class_set)
        except KeyError as e:
            raise BatchSetupError(f"--class-set {spec.class_set}: {e.args[0]} or auto") from None
    if not spec.model.startswith("synthetic:") and "://" not in spec.model:
        for m in spec.model.split(","):
            if not Path(m).exists():
                raise BatchSetupError(f"model {m!r} not found")
    if spec.db is not None:
        from .db import open_db

        open_db(spec.db).close()  # metadata only: a missing or unfinished DB (or catalog) fails here, not in every worker


def run_batch(spec: BatchSpec, frames: str | Path, out: str | Path, *, scheduler: str = "local", n_workers: int = 2,
              overwrite: bool = False, progress: Callable[[int, int, int], None] | None = None,
              engine_threads: int | None = None) -> BatchSummary:
    """Localize every row of ``frames`` not yet in ``out`` on a Dask cluster, appending a line
    a frame to ``out`` as the answers arrive; ``progress(done, total, failed)`` after each.
    ``engine_threads``: each LocalCluster worker's ray-casting and scoring threads (default:
    cores // workers)."""
    t0 = time.perf_counter()
    out = Path(out)
    rows = read_frames(frames, bad_rows="report", odometry=False)
    check_spec(spec)
    if overwrite and out.exists():
        out.unlink()
    done = done_rows(out)
    todo = [f for f in rows if (f.index + 2, _where(f)["image"]) not in done]
    skipped = len(rows) - len(todo)
    n_ok = n_failed = 0
    total = len(todo)
    lines = _Lines(out)

    def wrote(doc: dict) -> None:
        nonlocal n_ok, n_failed
        lines.write(doc)
        if "error" in doc:
            n_failed += 1
        else:
            n_ok += 1
        if progress:
            progress(n_ok + n_failed, total, n_failed)

    where, setup_s = "nothing to do", 0.0
    try:
        for f in todo:
            if f.error:  # the table cannot give this row: reported in its place, never sent
                wrote(failed_line(f, f.error))
        work = [f for f in todo if not f.error]
        if work:
            with dask_client(scheduler, n_workers, engine_threads) as (client, where):
                n_w = _warm(client, spec)
                setup_s = time.perf_counter() - t0
                _run_on(client, spec, work, wrote, n_w)
    finally:
        lines.close()
    return BatchSummary(len(rows), skipped, n_ok, n_failed, time.perf_counter() - t0, where, out, setup_s)


def _warm(client, spec: BatchSpec) -> int:
    """Every worker opens its engine (one task pinned to each, in parallel); the worker count."""
    workers = list(client.scheduler_info().get("workers", {}))
    if not workers:
        raise BatchSetupError("the Dask cluster has no workers")
    futs = [client.submit(warm_worker, spec, workers=[w], allow_other_workers=False, pure=False) for w in workers]
    client.gather(futs)  # raises the BatchSetupError of a worker that cannot open the model or the DB
    return len(workers)


def _run_on(client, spec: BatchSpec, work: list[Frame], wrote: Callable[[dict], None], n_w: int) -> None:
    from dask.distributed import as_completed

    tag = uuid.uuid4().hex[:8]
    pending = iter(work)
    frame_of: dict[str, Frame] = {}
    ac = as_completed()

    def submit_next() -> None:
        f = next(pending, None)
        if f is not None:
            fut = client.submit(localize_frame, spec, f, pure=False, key=f"semvps-localize-{tag}-{f.index}")
            frame_of[fut.key] = f
            ac.add(fut)

    for _ in range(IN_FLIGHT_PER_WORKER * n_w):
        submit_next()
    try:
        for fut in ac:
            f = frame_of.pop(fut.key)
            try:
                doc = fut.result()
            except BatchSetupError:
                raise
            except Exception as e:  # a worker that died on this frame (KilledWorker) or a bug: this row only
                doc = failed_line(f, f"{type(e).__name__}: {_line(e)}")
            wrote(doc)
            submit_next()
    except BaseException:
        client.cancel(list(ac.futures))
        raise
