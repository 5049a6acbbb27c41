"""The cell path of a model update (issue 23) as steps: what ``update_model(cell_edge_m=)`` runs
over a frame table and the service's learner (``semvps serve --learn-cell-edge-m``) over its
traffic, so that both decide and write the same changes from the same views:

    split = cell_split(scene, 1.5)                      # the walls split into cells (split.split_faces)
    acc = cell_accumulator(RayCaster(split.cells), params, rule)   # the views kept, no per-cell running sums
    ...                                                 # acc.add(view) per localized view
    written = decide_cells(split, acc.evidence, acc.rule, min_change_m2, texel_m)
    written.scene                                       # the input's faces, partly changed ones label-textured
    changes_json(scene, written.changes, split)         # CHANGES.json's "changes"
    cells_summary(split, written.changes, written)      # its summary's cell fields

A cell change's JSON names the cell (``face``: an id of ``split.cells``, ``cell_triangle_model_m``
its corners), the written model's face that carries it (``model_face``: the input's face, the
written geometry being the input's; ``triangle_model_m`` its corners in the model CRS, what
``semvps db update --changes`` / ``build --update`` find it by) and the decision's evidence
(:class:`.decide.Change`: shares, votes, views for and against, the region as ``surface_group``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..citymodel.scene import Scene
from .decide import Change, DecisionRule
from .evidence import Evidence, EvidenceParams
from .split import CELL_EVIDENCE_WIDTH_PX, DEFAULT_MIN_CHANGE_M2, decide_regions, split_faces, wall_faces
from .textures import DEFAULT_TEXEL_M, TexturedUpdate, textured_scene
from .write import annotate_triangles

__all__ = ["CellSplit", "cell_split", "cell_rule", "cell_params", "cell_accumulator", "decide_cells", "changes_json", "cells_summary",
           "regions_with_keys"]


@dataclass(frozen=True)
class CellSplit:
    """A scene's walls split into cells: ``cells`` (the split scene the evidence is cast on) and
    ``parent`` ((cells,) the input face of each cell)."""

    scene: Scene
    cells: Scene
    parent: np.ndarray
    edge_m: float

    @property
    def n_cells(self) -> int:
        return int(self.cells.n_faces)


def cell_split(scene: Scene, cell_edge_m: float) -> CellSplit:
    """Every wall (:func:`.split.wall_faces`) of ``scene`` split until no cell edge exceeds ``cell_edge_m``."""
    if not (cell_edge_m > 0):
        raise ValueError(f"cell_edge_m must be > 0 (metres), got {cell_edge_m}")
    cells, parent = split_faces(scene, float(cell_edge_m), wall_faces(scene))
    return CellSplit(scene, cells, parent, float(cell_edge_m))


def cell_rule(rule: DecisionRule = DecisionRule()) -> DecisionRule:
    """The rule per cell: no pooling by surface (the regions of :func:`.split.decide_regions` are the surfaces)."""
    return replace(rule, pool_surfaces=False)


def cell_params(params: EvidenceParams = EvidenceParams()) -> EvidenceParams:
    """The evidence image at least ``CELL_EVIDENCE_WIDTH_PX`` wide (a cell needs pixels)."""
    return replace(params, width_px=max(params.width_px, CELL_EVIDENCE_WIDTH_PX))


def cell_accumulator(caster, params: EvidenceParams = EvidenceParams(), rule: DecisionRule = DecisionRule(), **kw):
    """An :class:`.accumulate.EvidenceAccumulator` on ``caster`` (a RayCaster of ``split.cells``) under
    :func:`cell_params` and :func:`cell_rule`, keeping the views (the regions are decided on them) and
    no per-cell running sums (``running_votes=False``: they would be O(cells x classes) and unused);
    ``kw``: the accumulator's other options (``max_records``, ``max_views``, ``min_keys``, ...)."""
    from .accumulate import EvidenceAccumulator

    return EvidenceAccumulator(caster, cell_params(params), cell_rule(rule), keep_views=True, running_votes=False, **kw)


def decide_cells(split: CellSplit, evidence: Evidence, rule: DecisionRule, min_change_m2: float = DEFAULT_MIN_CHANGE_M2,
                 texel_m: float = DEFAULT_TEXEL_M, keep: Callable[[list[Change]], list[Change]] | None = None
                 ) -> TexturedUpdate:
    """Decide the changed cells of ``evidence`` (cast on ``split.cells``, its views kept) per region
    (:func:`.split.decide_regions`), filter them with ``keep`` (None: all), and write them on the
    input's faces (:func:`.textures.textured_scene`: ``min_change_m2`` as written, ``texel_m`` a texel)."""
    changes = decide_regions(evidence, rule, min_change_m2)
    if keep is not None:
        changes = keep(changes)
    return textured_scene(split.scene, split.cells, split.parent, changes, texel_m=texel_m, min_change_m2=min_change_m2)


def regions_with_keys(changes: list[Change], view_keys: dict[int, str | None], min_keys: int) -> list[Change]:
    """The changes of the regions (``surface_group``) whose agreeing views (``views``) come from at
    least ``min_keys`` distinct keys (``view_keys``: view index -> its client's key): one client's
    views alone do not change a region."""
    if min_keys <= 1:
        return list(changes)
    keys: dict[int, set] = {}
    for c in changes:
        keys.setdefault(c.surface_group, set()).update(view_keys.get(i) for i in c.views)
    return [c for c in changes if len(keys[c.surface_group]) >= min_keys]


def changes_json(original: Scene, changes: list[Change], split: CellSplit | None = None) -> list[dict]:
    """The changes' JSON (CHANGES.json's ``changes``), each with its face's corners in the model CRS
    (``triangle_model_m``); with ``split``, ``changes`` are cells (module docstring)."""
    if split is None:
        return [c.to_json() for c in annotate_triangles(original, [replace(c) for c in changes])]
    parent = split.parent
    faces = annotate_triangles(original, [replace(c, face=int(parent[c.face])) for c in changes])
    cells = annotate_triangles(split.cells, [replace(c) for c in changes])
    return [{**c.to_json(), "model_face": f.face, "triangle_model_m": f.triangle_model_m,
             "cell_triangle_model_m": c.triangle_model_m} for f, c in zip(faces, cells)]


def cells_summary(split: CellSplit, changes: list[Change], textures: TexturedUpdate | None = None) -> dict:
    """CHANGES.json's summary fields of a cell update: cells, cells changed, faces touched, area."""
    return {"cell_edge_m": split.edge_m, "cells": split.n_cells, "cells_changed": len(changes),
            "faces_with_changed_cells": int(len({int(split.parent[c.face]) for c in changes})),
            "area_changed_m2": round(float(split.cells.face_areas_m2()[[c.face for c in changes]].sum()), 3),
            **({} if textures is None else textures.to_json())}
