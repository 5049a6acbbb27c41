"""``update_model``: localize every frame, cast its labels onto the model, decide the changes.

    from semvps.update import update_model, read_frames
    loc = semvps.Localizer(semvps.load_scene("model.json"))
    res = update_model(loc, read_frames("FRAMES.csv"), camera="fov_deg=70")
    res.scene            # the updated Scene (same faces, new labels)
    res.to_json()        # the CHANGES.json content

A frame that cannot be read, whose prior is unusable, that fails to localize or that is
localized with low confidence is recorded with the reason and the rest runs; the result is
the same for the same inputs (no randomness).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator

import numpy as np

from ..camera import Intrinsics
from ..citymodel.scene import Scene
from ..errors import SemvpsError
from .accumulate import EvidenceAccumulator
from .decide import Change, DecisionRule
from .evidence import Evidence, EvidenceParams
from .frames import Frame
from .cells import CellSplit, cell_accumulator, cell_params, cell_rule, cell_split, cells_summary, changes_json, decide_cells
from .split import DEFAULT_MIN_CHANGE_M2
from .textures import DEFAULT_TEXEL_M, TexturedUpdate
from .write import updated_scene

__all__ = ["UpdateResult", "LocalizedFrame", "localize_frame", "update_model"]


@dataclass
class UpdateResult:
    scene: Scene  # the updated scene
    original: Scene
    changes: list[Change]
    frames: list[dict]  # one record per frame: used / skipped and why
    evidence: Evidence
    rule: DecisionRule
    params: EvidenceParams
    config: str
    timing_s: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    cells: Scene | None = None  # with cell_edge_m: the split scene the evidence and the changes' face ids refer to
    parent: np.ndarray | None = None  # (cells,) the original face of each cell
    textures: TexturedUpdate | None = None  # with cell_edge_m: how the cells' changes were written on the input's faces
    cell_edge_m: float | None = None

    @property
    def n_used(self) -> int:
        return sum(1 for f in self.frames if f["used"])

    @property
    def split(self) -> CellSplit | None:
        """With cell_edge_m: the split (:class:`.cells.CellSplit`) the changes' face ids refer to."""
        return None if self.cells is None else CellSplit(self.original, self.cells, self.parent, self.cell_edge_m)

    def _changes_json(self) -> list[dict]:
        """The changes' JSON, each with its face's corners (``triangle_model_m``, what ``semvps db update
        --changes`` finds the face by in the written model, whose face order is not the input's)."""
        return changes_json(self.original, self.changes, self.split)

    def to_json(self) -> dict:
        names = self.original.class_set.names
        seen = self.evidence.seen_faces()
        by_pair = {}
        for c in self.changes:
            k = f"{c.old_class}->{c.new_class}"
            by_pair[k] = by_pair.get(k, 0) + 1
        return {
            "model": self.original.name,
            "crs": self.original.crs,
            "classes": list(names),
            "decision_rule": self.rule.to_json(),
            "evidence_params": self.params.to_json(),
            "localization_config": self.config,
            "summary": {"frames": len(self.frames), "frames_used": self.n_used, "frames_skipped": len(self.frames) - self.n_used,
                        "faces": self.original.n_faces, "faces_seen": int(len(seen)), "faces_changed": len(self.changes),
                        "objects_changed": len({c.object for c in self.changes}), "changes_by_class": by_pair,
                        **({} if self.cells is None else cells_summary(self.split, self.changes, self.textures))},
            "changes": self._changes_json(),
            "frames": self.frames,
            "outputs": self.outputs,
            "timing_s": self.timing_s,
        }


def _prior(frame: Frame):
    from ..api import Prior

    return Prior(position_model=frame.position_model, latlon=frame.latlon, yaw_deg=frame.yaw_deg, pitch_deg=frame.pitch_deg,
                 roll_deg=frame.roll_deg, accuracy_m=frame.accuracy_m, yaw_accuracy_deg=frame.yaw_accuracy_deg)


def _query(frame: Frame, camera, palette: str, class_set):
    from ..api import load_query
    from ..query import Query, camera_from_spec

    if frame.labels is not None:
        lab = np.asarray(frame.labels)
        if lab.ndim != 2 or lab.dtype != np.uint8:
            raise SemvpsError(f"{frame.name}: labels must be (H, W) uint8, got {lab.dtype} {lab.shape}")
        h, w = lab.shape
        return Query(lab, camera_from_spec(camera, w, h))
    return load_query(frame.image, palette=palette, camera=camera, class_set=class_set)  # keeps what its palette can produce


@dataclass
class LocalizedFrame:
    """One frame's localization, what the evidence needs: its labels and camera (as read for the
    search) and the result (``pose``, ``status``, ``reason``, ``uncertainty``), or why it was skipped."""

    labels: np.ndarray | None
    intrinsics: Intrinsics | None
    result: object | None
    skip: str | None = None
    localize_s: float = 0.0


def localize_frame(localizer, fr: Frame, camera, palette: str, cfg, class_set) -> LocalizedFrame:
    """Read one frame's query and localize it on ``localizer`` (the serial step of :func:`update_model`,
    and what each Dask worker runs for ``semvps update-model --scheduler``: :mod:`.distributed`)."""
    if fr.error:
        return LocalizedFrame(None, None, None, f"unreadable row: {fr.error}")
    try:
        query = _query(fr, camera, palette, class_set)
    except (SemvpsError, ValueError, OSError) as e:
        return LocalizedFrame(None, None, None, f"unreadable image: {e}")
    try:
        prior = _prior(fr)
        ta = time.perf_counter()
        res = localizer.localize(query, prior, cfg)
        dt = time.perf_counter() - ta
    except (SemvpsError, ValueError) as e:
        return LocalizedFrame(None, None, None, f"failed to localize: {e}")
    return LocalizedFrame(query.labels, query.intrinsics, res, None, dt)


def update_model(localizer, frames: Iterable[Frame], camera: str | Intrinsics | None = None, *, palette: str = "auto",
                 config=None, params: EvidenceParams = EvidenceParams(), rule: DecisionRule = DecisionRule(),
                 progress: Callable[[int, int], None] | None = None, cell_edge_m: float | None = None,
                 min_change_m2: float = DEFAULT_MIN_CHANGE_M2, texel_m: float = DEFAULT_TEXEL_M,
                 localize_frames: Callable[..., Iterator[LocalizedFrame]] | None = None) -> UpdateResult:
    """Localize each frame on ``localizer``'s scene, accumulate its evidence, decide the changes.

    ``cell_edge_m`` (None: per face or surface, ``rule``'s pooling): split every wall into cells
    of at most that edge (:mod:`.split`), cast the evidence onto the cells and decide per
    cell; connected regions of changed cells under ``min_change_m2`` (as decided, and as
    written) are dropped; the updated scene has the input's vertices and faces: a face whose
    cells all changed to one class is re-assigned, one with some changed cells gets a label
    texture (:mod:`.textures`: ``texel_m`` a texel, ``result.textures``); the changes' ``face`` ids are cells of
    ``result.cells`` (``result.parent`` maps them to the written model's faces).
    The evidence image is then at least ``CELL_EVIDENCE_WIDTH_PX`` (640) wide: a cell needs pixels.

    ``config``: the localization configuration (a :class:`semvps.api.Config` or its name;
    None = the default ``auto``).  Raises :class:`SemvpsError` for an empty frame list.

    ``localize_frames(frames, cfg, class_set)``: where the frames are localized (None: here, one
    after the other); it yields one :class:`LocalizedFrame` a frame, in frame order
    (:func:`.distributed.dask_frames`: on Dask workers), so that the evidence is accumulated
    here in the same order and the result is the serial run's.
    """
    from ..api import get_config

    frames = list(frames)
    if not frames:
        raise SemvpsError("no frames to update the model from (the frame table is empty)")
    cfg = get_config(config)
    scene = localizer.scene
    split = cell_caster = None
    if cell_edge_m is not None:
        from ..render import RayCaster

        split = cell_split(scene, float(cell_edge_m))
        cell_caster = RayCaster(split.cells)
        rule, params = cell_rule(rule), cell_params(params)
    if split is None:
        acc = EvidenceAccumulator(localizer, params, rule, max_records=None, max_view_ids=None, keep_views=True)
    else:
        acc = cell_accumulator(cell_caster, params, rule, max_records=None, max_view_ids=None)
    t0 = time.perf_counter()
    t_loc = 0.0
    if localize_frames is None:
        views = (localize_frame(localizer, fr, camera, palette, cfg, scene.class_set) for fr in frames)
    else:
        views = iter(localize_frames(frames, cfg, scene.class_set))
    for i, fr in enumerate(frames):
        if progress:
            progress(i, len(frames))
        lf = next(views)
        t_loc += lf.localize_s
        if lf.skip is not None:
            acc.record_skip(lf.skip, name=fr.name, index=fr.index)
            continue
        acc.add(lf.labels, lf.intrinsics, lf.result, name=fr.name, index=fr.index)
    close = getattr(views, "close", None)
    if close is not None:
        close()  # a Dask generator's cluster
    if progress:
        progress(len(frames), len(frames))
    tc = time.perf_counter()
    if split is None:
        changes = acc.changes()
        updated = updated_scene(scene, changes)
        written = None
    else:
        cell_caster.close()
        written = decide_cells(split, acc.evidence, rule, min_change_m2, texel_m)
        updated, changes = written.scene, written.changes
    t_dec = time.perf_counter() - tc
    t_ev = acc.evidence_s
    return UpdateResult(updated, scene, changes, acc.records(), acc.evidence, rule, params, cfg.name,
                        {"localize_s": round(t_loc, 3), "evidence_s": round(t_ev, 3), "decide_s": round(t_dec, 3),
                         "total_s": round(time.perf_counter() - t0, 3)},
                        cells=None if split is None else split.cells, parent=None if split is None else split.parent,
                        textures=written, cell_edge_m=None if split is None else split.edge_m)
