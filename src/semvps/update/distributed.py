"""``semvps update-model --scheduler local|ADDRESS``: the frames localized on a Dask cluster.

The way ``semvps localize-batch`` (:mod:`semvps.batch`) runs its rows, here for the update's
localization step: ``"local"`` starts a :class:`dask.distributed.LocalCluster` of
``n_workers`` processes on 127.0.0.1 (one thread each, ray casting and scoring on cores //
workers threads: ``$SEMVPS_THREADS``), anything else is the address of a
running scheduler whose workers reach the model and the frames' images by the same paths.
Each worker opens the scene and its Localizer once (:func:`worker_localizer`, before any
frame) and runs :func:`.run.localize_frame` on the frames sent to it, at most
``IN_FLIGHT_PER_WORKER`` at a time each.  Only what the evidence needs comes back (the labels,
the camera, the pose, status and accuracy); :func:`dask_frames` yields the frames in frame
order, so the client folds the evidence in the serial run's order and the decisions and the
written model are the serial run's.

(:mod:`semvps.batch` is a front end, above this engine package: its small Dask client is
repeated here rather than imported.)
"""

from __future__ import annotations

import threading
import uuid
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Iterator

from ..cluster import dask_client
from ..errors import SemvpsError
from .frames import Frame
from .run import LocalizedFrame, localize_frame

__all__ = ["UpdateSpec", "dask_frames", "worker_localizer", "worker_opens", "IN_FLIGHT_PER_WORKER"]

IN_FLIGHT_PER_WORKER = 4

_LOCK = threading.Lock()
_LOCALIZERS: dict[tuple, object] = {}
_OPENS = {"localizer": 0}


@dataclass(frozen=True)
class UpdateSpec:
    """What every worker localizes the frames with (sent with each frame)."""

    model: str  # a model file/folder or synthetic:PRESET[:SEED], as ``update-model --model``
    camera: str  # the frames' camera spec
    palette: str = "auto"
    crs: str | None = None
    terrain: str | None = None


# ----------------------------------------------------------------------------- on a worker

def worker_localizer(spec: UpdateSpec):
    """This process's Localizer of the spec's model, opened on first use and kept."""
    from ..api import Localizer, load_scene

    key = (spec.model, spec.crs, spec.terrain)
    with _LOCK:
        loc = _LOCALIZERS.get(key)
        if loc is None:
            try:
                loc = Localizer(load_scene(spec.model, spec.crs, terrain=spec.terrain))
            except (ValueError, OSError) as e:
                raise SemvpsError(f"model {spec.model}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
            _LOCALIZERS[key] = loc
            _OPENS["localizer"] += 1
        return loc


def worker_opens() -> dict[str, int]:
    """How many Localizers this process opened (run on each worker)."""
    with _LOCK:
        return dict(_OPENS)


def _warm(spec: UpdateSpec) -> dict[str, int]:
    worker_localizer(spec)
    return worker_opens()


def _light(res) -> SimpleNamespace:
    """What the evidence reads of a result (the search's arrays stay on the worker)."""
    unc = getattr(res, "uncertainty", None)
    return SimpleNamespace(pose=res.pose, status=res.status, reason=res.reason,
                           uncertainty=None if unc is None else SimpleNamespace(horizontal_accuracy_m=unc.horizontal_accuracy_m,
                                                                                spread_m=getattr(unc, "spread_m", None)))


def _localize(spec: UpdateSpec, fr: Frame, cfg) -> LocalizedFrame:
    loc = worker_localizer(spec)
    lf = localize_frame(loc, fr, spec.camera, spec.palette, cfg, loc.scene.class_set)
    if lf.result is not None:
        lf.result = _light(lf.result)
    return lf


# ----------------------------------------------------------------------------- the client

def dask_frames(spec: UpdateSpec, scheduler: str = "local", n_workers: int = 2):
    """A ``localize_frames`` for :func:`.run.update_model`: the frames localized on Dask, yielded in frame order."""

    def run(frames: list[Frame], cfg, class_set) -> Iterator[LocalizedFrame]:
        from dask.distributed import as_completed

        with dask_client(scheduler, n_workers, what="update-model --scheduler") as (client, _where):
            workers = list(client.scheduler_info().get("workers", {}))
            if not workers:
                raise SemvpsError("the Dask cluster has no workers")
            client.gather([client.submit(_warm, spec, workers=[w], allow_other_workers=False, pure=False) for w in workers])
            tag = uuid.uuid4().hex[:8]
            ac = as_completed()
            slot: dict[str, int] = {}
            done: dict[int, LocalizedFrame] = {}
            nxt = 0  # the next frame to submit
            try:
                for _ in range(min(len(frames), IN_FLIGHT_PER_WORKER * len(workers))):
                    fut = client.submit(_localize, spec, frames[nxt], cfg, pure=False, key=f"semvps-update-{tag}-{nxt}")
                    slot[fut.key] = nxt
                    ac.add(fut)
                    nxt += 1
                want = 0  # the next frame to yield
                for fut in ac:
                    i = slot.pop(fut.key)
                    try:
                        done[i] = fut.result()
                    except SemvpsError:
                        raise
                    except Exception as e:  # a worker that died on this frame: this frame only
                        done[i] = LocalizedFrame(None, None, None, f"failed to localize: {type(e).__name__}: {e}")
                    if nxt < len(frames):
                        f2 = client.submit(_localize, spec, frames[nxt], cfg, pure=False, key=f"semvps-update-{tag}-{nxt}")
                        slot[f2.key] = nxt
                        ac.add(f2)
                        nxt += 1
                    while want in done:
                        yield done.pop(want)
                        want += 1
            finally:
                client.cancel(list(ac.futures))

    return run
