"""Evidence below the face: large faces split into cells, changes decided per cell (issue 23).

Real changes are parts of surfaces (a shop front, two floors re-clad) and real LoD2 files
are often one mesh with large faces (~17 m² quads): a vote per face either repaints a
whole quad or nothing.  Here the model's large faces are split into cells before the
evidence is cast, and the decision runs per cell:

* :func:`split_faces`: longest-edge bisection (a triangle into two at the midpoint of its
  longest edge, recursively) of every face (``update_model`` splits the walls,
  :func:`wall_faces`) whose longest edge exceeds ``max_edge_m`` (default 1.5 m: a 4 x 4 m
  quad becomes 32 cells of 0.5 m²; a slender band is cut across, not into slivers) until none
  does; each cell keeps its parent's class, object and (linearly interpolated) label-texture
  UVs; ``parent`` maps cells to the input's faces.  The geometry is the input's (the cells
  tile each face exactly).
* :func:`decide_regions` (what ``update_model(cell_edge_m=...)`` runs): the seed cells are
  those whose own (weighted) votes, pooled over the views, give another class more than half
  of their votes; a region is a connected set (cells sharing a corner, same old class) of
  seeds and of cells whose *unweighted* pixels give that class at least ``GROW_SHARE`` (0.75:
  cells along the change's edges, where the boundary weights leave few votes), and one with
  less than ``min_change_m2`` (default 1 m²) of seeds is dropped; each region is then decided
  as one surface by :func:`~.decide.decide`'s rule (each view's votes pooled over the region:
  posterior share of the new class >= ``min_share`` with the current label as the prior, and
  at least ``min_views`` views from positions ``min_separation_m`` apart agreeing).  A cell
  outside a region never changes, so a mixed surface keeps its label wherever its votes do
  not contradict it; :func:`keep_regions` is the area filter alone, on any list of changes;
* :func:`refined_scene`: the changes on the split geometry (a face none of whose cells
  changed kept as it was, a face with a changed cell replaced by its cells: the same area),
  the reference the written model is checked against.  ``update_model`` writes the changes
  on the input's own faces instead (:func:`.textures.textured_scene`: whole faces
  re-assigned, partly changed surfaces given label textures; the geometry untouched).
"""

from __future__ import annotations

import numpy as np

from ..citymodel.scene import Scene
from .decide import Change, DecisionRule, _view_shares, decide
from .evidence import Evidence

__all__ = ["DEFAULT_CELL_EDGE_M", "CELL_EVIDENCE_WIDTH_PX", "DEFAULT_MIN_CHANGE_M2", "wall_faces", "split_faces",
           "candidate_regions", "decide_regions", "keep_regions", "refined_scene"]

#: the cells' edge (m): on the partial study (evaluate.updates_partial, seeds 0 and 1) 1.0 m cells kept
#: precision >= 0.9 where 1.5 m cells, straddling the re-clads' outlines, gave 0.898 (seed 0)
DEFAULT_CELL_EDGE_M = 1.0
#: a region extends over the connected cells whose unweighted pixels give its class at least this share
GROW_SHARE = 0.75
#: the evidence image width per cell decision (a 1 m cell at 20 m is ~9 px wide there)
CELL_EVIDENCE_WIDTH_PX = 640
DEFAULT_MIN_CHANGE_M2 = 1.0
_KEY_M = 1e-4


def wall_faces(scene: Scene, max_abs_nz: float = 0.5) -> np.ndarray:
    """(F,) bool: faces steeper than ``asin(max_abs_nz)`` from vertical (walls; roofs and ground are not split)."""
    t = scene.triangles_m()
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.abs(n[:, 2]) < max_abs_nz


def split_faces(scene: Scene, max_edge_m: float = DEFAULT_CELL_EDGE_M, which: np.ndarray | None = None
                ) -> tuple[Scene, np.ndarray]:
    """(the scene with every face of ``which`` ((F,) bool; None = all) split until its longest
    edge is at most ``max_edge_m``, (F',) parent face per cell); other faces are kept whole."""
    if not (max_edge_m > 0):
        raise ValueError(f"split_faces: max_edge_m must be > 0, got {max_edge_m}")
    tri = scene.triangles_m()
    par = np.arange(scene.n_faces)
    sel = np.ones(scene.n_faces, bool) if which is None else np.asarray(which, bool).reshape(scene.n_faces)
    uv = None if scene.face_uv is None else scene.face_uv.astype(np.float64)
    done_t, done_p, done_uv = [], [], []
    for _ in range(64):
        el = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # edge j: corner j -> corner j + 1
        big = (el.max(1) > max_edge_m) & sel[par]
        done_t.append(tri[~big])
        done_p.append(par[~big])
        if uv is not None:
            done_uv.append(uv[~big])
        if not big.any():
            break
        tri, par, j = tri[big], par[big], el[big].argmax(1)
        r = np.arange(len(tri))
        a, b, c = tri[r, j], tri[r, (j + 1) % 3], tri[r, (j + 2) % 3]
        m = 0.5 * (a + b)  # longest-edge bisection: (a, m, c) and (m, b, c), the orientation kept
        tri = np.concatenate([np.stack([a, m, c], 1), np.stack([m, b, c], 1)])
        par = np.tile(par, 2)
        if uv is not None:
            u = uv[big]
            ua, ub, uc = u[r, j], u[r, (j + 1) % 3], u[r, (j + 2) % 3]
            um = 0.5 * (ua + ub)
            uv = np.concatenate([np.stack([ua, um, uc], 1), np.stack([um, ub, uc], 1)])
    tri = np.concatenate(done_t)
    par = np.concatenate(done_p)
    fuv = np.concatenate(done_uv).astype(np.float32) if uv is not None else None
    order = np.argsort(par, kind="stable")  # cells of one face together, faces in input order
    tri, par = tri[order], par[order]
    fuv = None if fuv is None else fuv[order]
    n = len(tri)
    out = Scene(tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), scene.face_class[par], scene.origin_m, scene.crs,
                scene.class_set, scene.face_object[par], fuv, None if fuv is None else scene.face_texture[par],
                scene.label_textures, scene.name + "-cells")
    return out, par


def _corner_adjacency(scene: Scene, faces: np.ndarray) -> list[np.ndarray]:
    """Connected components of ``faces`` (cells sharing a corner, on a 0.1 mm grid)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not len(faces):
        return []
    c = np.round(scene.vertices_m[scene.faces[faces]] / _KEY_M).astype(np.int64).reshape(-1, 3)
    _, vid = np.unique(c, axis=0, return_inverse=True)
    vid = np.asarray(vid).reshape(-1)
    k = len(faces)
    rows = np.repeat(np.arange(k), 3)
    m = coo_matrix((np.ones(3 * k), (rows, vid)), shape=(k, int(vid.max()) + 1)).tocsr()
    n, lab = connected_components(m @ m.T, directed=False)
    return [faces[lab == i] for i in range(n)]


def keep_regions(cells: Scene, changes: list[Change], min_change_m2: float = DEFAULT_MIN_CHANGE_M2) -> list[Change]:
    """The changes of the connected regions (cells sharing a corner, same new class) of at least
    ``min_change_m2``; each kept change's ``surface_group`` becomes its region's number."""
    if min_change_m2 < 0:
        raise ValueError(f"min_change_m2 must be >= 0, got {min_change_m2}")
    area = cells.face_areas_m2()
    by_face = {c.face: c for c in changes}
    out: list[Change] = []
    region = 0
    for cls in sorted({c.new_class for c in changes}):
        faces = np.array(sorted(c.face for c in changes if c.new_class == cls), np.int64)
        for comp in _corner_adjacency(cells, faces):
            if area[comp].sum() + 1e-9 < min_change_m2:
                continue
            for f in comp.tolist():
                ch = by_face[f]
                ch.surface_group = region
                out.append(ch)
            region += 1
    return sorted(out, key=lambda c: c.face)


def candidate_regions(ev: Evidence, rule: DecisionRule, min_change_m2: float = DEFAULT_MIN_CHANGE_M2, grow: bool = True
                      ) -> tuple[np.ndarray, int]:
    """(F,) region id per cell (-1: none) and the number of regions (module docstring): seeds
    (cells whose weighted votes give another class the majority) grown, with ``grow``, over
    the connected cells whose unweighted pixels give that class at least ``GROW_SHARE``; a
    region needs ``min_change_m2`` of seeds."""
    sc = ev.scene
    F, C = sc.n_faces, ev.n_classes
    allowed = ev.allowed()
    votes = np.zeros((F, C))
    for v in ev.views:
        if v.weight > 0 and len(v.faces):
            u, s, w, _, _ = _view_shares(v, allowed, np.arange(F), F, rule)
            votes[u] += w[:, None] * s
    tot = votes.sum(1)
    best = votes.argmax(1)
    cur = sc.face_class.astype(np.int64)
    cand = (tot > 0) & (best != cur) & (votes[np.arange(F), best] > 0.5 * tot) & (cur < C)
    # the extent: cells whose unweighted pixels (boundary weights aside) give that class the majority
    raw = np.zeros((F, C))
    for v in ev.views:
        if v.weight > 0 and len(v.faces) and v.raw is not None:
            raw[v.faces] += np.where(allowed[v.faces], v.raw, 0.0)
    rtot = raw.sum(1)
    region = np.full(F, -1, np.int64)
    area = sc.face_areas_m2()
    n = 0
    for k in np.unique(best[cand]).tolist():
        for o in np.unique(cur[cand & (best == k)]).tolist():
            seed = cand & (best == k) & (cur == o)
            extent = seed | ((cur == o) & (rtot > 0) & (raw[:, k] > GROW_SHARE * rtot)) if grow else seed
            for comp in _corner_adjacency(sc, np.flatnonzero(extent)):
                if area[comp[seed[comp]]].sum() + 1e-9 >= min_change_m2:
                    region[comp] = n
                    n += 1
    return region, n


def decide_regions(ev: Evidence, rule: DecisionRule = DecisionRule(), min_change_m2: float = DEFAULT_MIN_CHANGE_M2,
                   grow: bool = True) -> list[Change]:
    """The changed cells of ``ev`` (evidence on a split scene, the views kept): the decision rule
    (``rule``'s posterior share, ``min_views`` independent agreeing views) run on each candidate
    region of :func:`candidate_regions` as one surface (a view's votes pooled over the region),
    so that a region of small cells is decided on all its pixels; cells outside a region never change."""
    from dataclasses import replace

    region, n = candidate_regions(ev, rule, min_change_m2, grow)
    if not n:
        return []
    ids = region.copy()
    rest = region < 0
    ids[rest] = n + np.arange(int(rest.sum()))
    out = [c for c in decide(ev, replace(rule, pool_surfaces=False), ids=ids) if region[c.face] >= 0]
    return out


def refined_scene(scene: Scene, cells: Scene, parent: np.ndarray, changes: list[Change]) -> tuple[Scene, np.ndarray]:
    """(``scene`` with each face that has a changed cell replaced by its relabelled cells, (F_out,)
    the output face of each change in ``changes``' order): the split-geometry reference of
    what :func:`.textures.textured_scene` writes on the input's faces."""
    cls = cells.face_class.copy()
    for c in changes:
        cls[c.face] = scene.class_set.id(c.new_class)
    touched = np.zeros(scene.n_faces, bool)
    touched[parent[[c.face for c in changes]]] = True
    keep = np.flatnonzero(~touched)
    sub = np.flatnonzero(touched[parent])
    tri = np.concatenate([scene.triangles_m()[keep], cells.triangles_m()[sub]])
    n = len(tri)
    has_uv = scene.face_uv is not None
    uv = np.concatenate([scene.face_uv[keep], cells.face_uv[sub]]) if has_uv else None
    tex = np.concatenate([scene.face_texture[keep], cells.face_texture[sub]]) if has_uv else None
    if has_uv:  # a relabelled cell drops its label texture (its class is the change)
        ch_cells = np.zeros(cells.n_faces, bool)
        ch_cells[[c.face for c in changes]] = True
        tex[len(keep):][ch_cells[sub]] = -1
    out = Scene(tri.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), np.concatenate([scene.face_class[keep], cls[sub]]),
                scene.origin_m, scene.crs, scene.class_set,
                np.concatenate([scene.face_object[keep], cells.face_object[sub]]), uv, tex, scene.label_textures,
                scene.name + "-updated")
    pos = np.full(cells.n_faces, -1, np.int64)
    pos[sub] = len(keep) + np.arange(len(sub))
    return out, pos[[c.face for c in changes]]
