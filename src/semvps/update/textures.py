"""Sub-face changes as label textures on the input's own faces (issue 23, items 1-2).

The cell decision (:mod:`.split`) changes parts of faces; the written model must keep the
input's geometry and ids.  :func:`textured_scene` turns the changed cells into the
updated Scene on the input's vertices and faces, in the input's order:

* a face none of whose cells changed keeps its class (and label texture, if any);
* a face whose cells all changed to one class is re-assigned to that class (its label
  texture, if any, dropped: the class is the change);
* the other touched faces get a label texture (a ``Scene.label_textures`` class-id image,
  sampled nearest at the face UVs as :meth:`semvps.render.RayCaster.labels_from_hits` does:
  u right, v up), one per *surface*:

  - faces that carried an input label texture: a copy of that texture, their UVs kept,
    the texels under changed cells repainted ("copy"), unless their UVs wrap or overlap
    inside the copy (a change would then show twice), in which case they are treated as
  - a coplanar, corner-connected group of faces ("planar"): a planar parameterisation of
    the group's plane (u along the horizontal, v up the wall; ``texel_m`` a texel, default
    0.1 m, finer where an input texture baked into it is finer; a texel of margin), each texel coloured by the cell under its centre: the
    new class where the cell changed, else the cell's old label (its face class, or its
    input label texture sampled at the cell's interpolated UV).

A texel belongs to the one cell whose edges its centre lies deepest inside (cells tile a
face, so a texel on a shared edge is counted once).  ``min_change_m2`` applies to the
change as written: a connected region of changed cells (corner-sharing, one new class)
whose written area (whole re-assigned cells plus texel area) is under it is dropped
(``TexturedUpdate.dropped``), and the scene is made again without it.

:func:`class_areas_m2` measures a Scene's area per class counting texels, the inverse
check of what this module writes.  :func:`semvps.update.write.write_obj` writes the
textures as PNGs in the class set's palette.  :func:`planar_labels` (on :func:`planar_map`
and :func:`cell_labels`) is the "planar" texture of any given faces alone: what
:mod:`.cityjson_textures` gives a partly changed CityJSON surface (all its triangles).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..citymodel.scene import Scene
from ..classes import VOID
from .decide import Change
from .split import DEFAULT_MIN_CHANGE_M2, _corner_adjacency

__all__ = ["DEFAULT_TEXEL_M", "SurfaceTexture", "TexturedUpdate", "textured_scene", "class_areas_m2", "planar_frame", "PlanarMap",
           "PlanarLabels", "planar_map", "planar_labels", "cell_labels"]

#: a planar texture's texel edge: the staircase a texel grid draws along the cells' diagonal edges
#: costs ~te/4 of area per metre of boundary (0.25 m: ~2.5 % of the wall's pixels on the tests'
#: two-patch wall; 0.1 m: ~1 %)
DEFAULT_TEXEL_M = 0.1
#: a planar texture's longest side (the texel grows beyond it for very large surfaces)
MAX_TEXTURE_PX = 4096
_COPLANAR_COS = float(np.cos(np.radians(1.0)))
_PLANE_TOL_M = 0.02
_OVERLAP_DEPTH_PX = 0.05
_KEY_M = 1e-3


@dataclass
class SurfaceTexture:
    """One written label texture: the surface it covers and what changed on it."""

    texture: int  # index into the updated scene's label_textures
    faces: list[int]  # the input faces that carry it
    kind: str  # "planar" (a new parameterisation) or "copy" (of the input texture, UVs kept)
    source_texture: int  # the input texture copied (copy) or sampled (planar), -1: none
    texel_m: float  # texel edge (copy: the square root of a texel's mean area on its faces)
    shape_px: tuple[int, int]  # (height, width)
    changed_texels: int
    changed_area_m2: float

    def to_json(self) -> dict:
        return {"texture": self.texture, "faces": self.faces, "kind": self.kind, "source_texture": self.source_texture,
                "texel_m": round(self.texel_m, 4), "shape_px": list(self.shape_px), "changed_texels": self.changed_texels,
                "changed_area_m2": round(self.changed_area_m2, 3)}


@dataclass
class TexturedUpdate:
    """The updated scene on the input's geometry and how the changes were written."""

    scene: Scene
    changes: list[Change]  # the changes written
    reassigned: np.ndarray  # input faces re-assigned whole to a class
    surfaces: list[SurfaceTexture]
    dropped: list[Change] = field(default_factory=list)  # regions under min_change_m2 as written
    written_area_m2: np.ndarray | None = None  # (len(changes),) each changed cell's area as written

    def to_json(self) -> dict:
        return {"faces_reassigned": int(len(self.reassigned)), "label_textures": [s.to_json() for s in self.surfaces],
                "cells_dropped_as_written": len(self.dropped),
                "area_written_m2": round(float(0 if self.written_area_m2 is None else self.written_area_m2.sum()), 3)}


# -- rasterisation ------------------------------------------------------------------------------

def _texel_cover(tri_px: np.ndarray, shape: tuple[int, int], wrap: bool):
    """The texel centres each triangle of ``tri_px`` ((n, 3, 2) in texel units: x = column,
    y = row, centres at k + 0.5) covers: (flat texel index, triangle, depth in texels (the
    centre's distance inside the nearest edge, >= -1e-7), (m, 3) barycentric weights).
    ``wrap``: indices modulo the image (a repeating texture); else clipped to it."""
    h, w = shape
    ft, fi, fd, fb = [], [], [], []
    for i, t in enumerate(np.asarray(tri_px, np.float64)):
        a, b, c = t
        area2 = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if not np.isfinite(area2) or abs(area2) < 1e-12:
            continue
        lo = np.floor(t.min(0) - 0.5).astype(np.int64)
        hi = np.ceil(t.max(0) - 0.5).astype(np.int64)
        if not wrap:
            lo = np.maximum(lo, 0)
            hi = np.minimum(hi, [w - 1, h - 1])
            if (hi < lo).any():
                continue
        xs, ys = np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1)
        X, Y = np.meshgrid(xs, ys)
        P = np.stack([X.ravel() + 0.5, Y.ravel() + 0.5], 1)
        s = np.sign(area2)
        d = np.full(len(P), np.inf)
        lam = np.empty((len(P), 3))
        for k in range(3):  # edge k: opposite corner k
            p, q = t[(k + 1) % 3], t[(k + 2) % 3]
            e = q - p
            cr = s * (e[0] * (P[:, 1] - p[1]) - e[1] * (P[:, 0] - p[0]))
            d = np.minimum(d, cr / np.hypot(*e))
            lam[:, k] = cr / abs(area2)
        keep = d >= -1e-7
        if not keep.any():
            continue
        col, row = X.ravel()[keep], Y.ravel()[keep]
        if wrap:
            col, row = np.mod(col, w), np.mod(row, h)
        ft.append(row * w + col)
        fi.append(np.full(int(keep.sum()), i, np.int64))
        fd.append(d[keep])
        fb.append(lam[keep])
    if not ft:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3))
    return np.concatenate(ft), np.concatenate(fi), np.concatenate(fd), np.concatenate(fb)


def _winners(flat, tri, depth, bary):
    """Per covered texel the one triangle its centre lies deepest inside: (texels, triangle, barycentrics)."""
    if not len(flat):
        return flat, tri, bary
    order = np.lexsort((-depth, flat))
    f = flat[order]
    first = np.r_[True, f[1:] != f[:-1]]
    sel = order[first]
    return flat[sel], tri[sel], bary[sel]


def _overlaps(flat, depth) -> bool:
    """Whether some texel lies well inside two triangles (UVs that wrap or overlap)."""
    inside = flat[depth > _OVERLAP_DEPTH_PX]
    return len(inside) != len(np.unique(inside))


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest texel at ``uv`` ((n, 2), u right, v up, wrapping), as the renderer samples."""
    h, w = img.shape
    col = np.floor(np.mod(uv[:, 0], 1.0) * w).astype(np.int64).clip(0, w - 1)
    row = np.floor((1.0 - np.mod(uv[:, 1], 1.0)) * h).astype(np.int64).clip(0, h - 1)
    return img[row, col]


# -- surfaces -----------------------------------------------------------------------------------

def _areas(scene: Scene, faces: np.ndarray) -> np.ndarray:
    """The areas (m²) of some faces (``Scene.face_areas_m2`` of the whole scene is not needed)."""
    t = scene.vertices_m[scene.faces[faces]]
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _normals(tri: np.ndarray) -> np.ndarray:
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _coplanar_groups(scene: Scene, faces: np.ndarray) -> list[np.ndarray]:
    """``faces`` in connected (a shared corner, 1 mm) coplanar (1°, 2 cm) groups."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, np.int64)
    if len(faces) < 2:
        return [faces] if len(faces) else []
    tri = scene.vertices_m[scene.faces[faces]]
    n = _normals(tri)
    cen = tri.mean(1)
    key = np.round(tri / _KEY_M).astype(np.int64).reshape(-1, 3)
    _, vid = np.unique(key, axis=0, return_inverse=True)
    vid = np.asarray(vid).reshape(-1)
    k = len(faces)
    m = coo_matrix((np.ones(3 * k), (np.repeat(np.arange(k), 3), vid)), shape=(k, int(vid.max()) + 1)).tocsr()
    adj = (m @ m.T).tocoo()
    i, j = adj.row, adj.col
    ok = (i < j) & (np.einsum("ij,ij->i", n[i], n[j]) > _COPLANAR_COS) \
        & (np.abs(np.einsum("ij,ij->i", n[i], cen[j] - cen[i])) < _PLANE_TOL_M)
    g = coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(k, k))
    nc, lab = connected_components(g, directed=False)
    return [faces[lab == c] for c in range(nc)]


def planar_frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e_u, e_v) of a plane of unit ``normal``: u horizontal (to the right seen from the
    front), v up the plane; a horizontal plane: u east, v north (seen from above)."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    if abs(n[2]) < 0.9:
        eu = np.cross([0.0, 0.0, 1.0], n)
    else:
        eu = np.array([1.0, 0.0, 0.0]) - n[0] * n
    eu /= np.linalg.norm(eu)
    return eu, np.cross(n, eu)


@dataclass
class _State:
    cls: np.ndarray  # (F,) face class
    uv: np.ndarray  # (F, 3, 2)
    tex: np.ndarray  # (F,) texture index
    textures: list[np.ndarray]
    cell_texels: np.ndarray  # (cells,) texels each changed cell got
    cell_texel_m2: np.ndarray  # (cells,) a texel's area there
    surfaces: list[SurfaceTexture]


def _paint(cell_texels: np.ndarray, scene: Scene, cells: Scene, cell_ids: np.ndarray, tri_px: np.ndarray, shape, wrap: bool,
           img: np.ndarray, new_cls: np.ndarray, changed: np.ndarray, bake: bool) -> tuple[np.ndarray, int]:
    """Colour ``img`` by the cells (``tri_px`` their corners in texel units): changed cells their
    new class; with ``bake`` every other texel the cell's old label (and texels outside every
    cell the nearest cell's).  Adds each changed cell's texels to ``cell_texels``.  Returns (the
    image, changed texels)."""
    flat, ti, depth, bary = _texel_cover(tri_px, shape, wrap)
    flat, ti, bary = _winners(flat, ti, depth, bary)
    cid = cell_ids[ti]
    out = img.reshape(-1).copy()
    if bake:
        val = cells.face_class[cid].copy()
        if cells.face_uv is not None:
            t_in = cells.face_texture[cid]
            for k in np.unique(t_in[t_in >= 0]).tolist():
                s = t_in == k
                uvh = np.einsum("nk,nkc->nc", bary[s], cells.face_uv[cid[s]].astype(np.float64))
                lab = _sample(scene.label_textures[k], uvh)
                val[s] = np.where(lab == VOID, val[s], lab)
        out[flat] = val
        have = np.zeros(out.shape, bool)
        have[flat] = True
        if not have.all() and have.any():
            from scipy.ndimage import distance_transform_edt

            idx = distance_transform_edt(~have.reshape(shape), return_distances=False, return_indices=True)
            out = out.reshape(shape)[idx[0], idx[1]].reshape(-1)
    ch = changed[cid]
    out[flat[ch]] = new_cls[cid[ch]]
    np.add.at(cell_texels, cid[ch], 1)
    return out.reshape(shape), int(ch.sum())


@dataclass(frozen=True)
class PlanarMap:
    """The texel grid of a planar label texture: ``texel_m`` texels on the plane spanned by
    ``e_u`` (u right) and ``e_v`` (v up) (:func:`planar_frame`), texel column 0 at plane
    coordinate ``s0_m``, row ``shape_px[0]`` - 1 (the bottom row) at ``t0_m``.  Texel centres
    lie at k + 0.5 texels; u, v in [0, 1] over the image (v up: row 0 at v = 1)."""

    e_u: np.ndarray
    e_v: np.ndarray
    s0_m: float
    t0_m: float
    texel_m: float
    shape_px: tuple[int, int]  # (height, width)

    def to_px(self, p_m: np.ndarray) -> np.ndarray:
        """(..., 3) points (the scene's local metres) -> (..., 2) texel units, x right, y down."""
        h = self.shape_px[0]
        return np.stack([(p_m @ self.e_u - self.s0_m) / self.texel_m, h - (p_m @ self.e_v - self.t0_m) / self.texel_m], -1)

    def to_uv(self, p_m: np.ndarray) -> np.ndarray:
        """(..., 3) points (the scene's local metres) -> (..., 2) texture coordinates, u right, v up."""
        h, w = self.shape_px
        px = self.to_px(p_m)
        return np.stack([px[..., 0] / w, 1.0 - px[..., 1] / h], -1)


@dataclass
class PlanarLabels:
    """A planar label texture painted from cells (:func:`planar_labels`)."""

    image: np.ndarray  # (H, W) uint8 class ids
    map: PlanarMap
    cells: np.ndarray  # the cells (ids of ``cells``) it covers
    changed_texels: int


def planar_map(scene: Scene, faces: np.ndarray, texel_m: float = DEFAULT_TEXEL_M) -> PlanarMap:
    """The texel grid of a planar texture over ``faces`` of ``scene`` (one surface): the plane
    of their summed normal, ``texel_m`` a texel (finer where an input label texture on them is
    finer; coarser where the surface would exceed ``MAX_TEXTURE_PX``), the surface's extent
    on the plane plus a texel of margin on each side."""
    group = np.asarray(faces, np.int64)
    tri = scene.vertices_m[scene.faces[group]]
    nsum = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
    eu, ev = planar_frame(nsum if np.linalg.norm(nsum) > 0 else _normals(tri)[0])
    s, t = tri @ eu, tri @ ev
    ext = np.array([s.max() - s.min(), t.max() - t.min()])
    te = float(texel_m)
    if scene.face_uv is not None and (scene.face_texture[group] >= 0).any():  # baked: no coarser than the input's texels
        g = group[scene.face_texture[group] >= 0]
        hw = np.array([scene.label_textures[k].size for k in scene.face_texture[g]], np.float64)
        fuv = scene.face_uv[g].astype(np.float64)
        a_uv = 0.5 * np.abs(_cross2(fuv[:, 1] - fuv[:, 0], fuv[:, 2] - fuv[:, 0])) * hw
        te = min(te, float(np.sqrt(_areas(scene, g).sum() / max(a_uv.sum(), 1e-12))))
    te = max(te, float(ext.max()) / (MAX_TEXTURE_PX - 2))
    # a texel of margin on each side (no hit near an edge wraps to the far side), so that the texel
    # centres lie half a texel off the surface's corners and its round-number cell edges
    w, h = (np.ceil(ext / te - 1e-9).astype(np.int64) + 2).tolist()
    s0 = s.min() - 0.5 * (w * te - ext[0])
    t0 = t.min() - 0.5 * (h * te - ext[1])
    return PlanarMap(eu, ev, float(s0), float(t0), te, (int(h), int(w)))


def cell_labels(cells: Scene, changes: list[Change]) -> tuple[np.ndarray, np.ndarray]:
    """((cells,) the class each cell is written with: its new class where it changed, else its
    own; (cells,) bool: changed)."""
    new_cls = cells.face_class.copy()
    changed = np.zeros(cells.n_faces, bool)
    for c in changes:
        new_cls[c.face] = cells.class_set.id(c.new_class)
        changed[c.face] = True
    return new_cls, changed


def planar_labels(scene: Scene, cells: Scene, parent: np.ndarray, faces: np.ndarray, new_cls: np.ndarray, changed: np.ndarray,
                  texel_m: float = DEFAULT_TEXEL_M, cell_texels: np.ndarray | None = None) -> PlanarLabels:
    """A planar label texture over ``faces`` of ``scene`` (:func:`planar_map`), each texel the
    class of the cell (of ``cells``, ``parent`` their faces) under its centre: ``new_cls`` where
    the cell ``changed``, else the cell's old label (its class, or its input label texture at
    the cell's interpolated UV); texels outside every cell the nearest cell's.  ``new_cls``,
    ``changed``: :func:`cell_labels`; ``cell_texels`` (optional, (cells,)) gets each changed
    cell's texel count added."""
    group = np.asarray(faces, np.int64)
    pm = planar_map(scene, group, texel_m)
    cids = np.flatnonzero(np.isin(parent, group))
    counts = np.zeros(cells.n_faces, np.int64) if cell_texels is None else cell_texels
    img, n_ch = _paint(counts, scene, cells, cids, pm.to_px(cells.vertices_m[cells.faces[cids]]), pm.shape_px, False,
                       np.zeros(pm.shape_px, np.uint8), new_cls, changed, bake=True)
    return PlanarLabels(img, pm, cids, n_ch)


def _planar(st: _State, scene: Scene, cells: Scene, parent: np.ndarray, group: np.ndarray, new_cls, changed,
            texel_m: float) -> None:
    pl = planar_labels(scene, cells, parent, group, new_cls, changed, texel_m, st.cell_texels)
    img, n_ch, cids, te = pl.image, pl.changed_texels, pl.cells, pl.map.texel_m
    st.uv[group] = pl.map.to_uv(scene.vertices_m[scene.faces[group]])
    k = len(st.textures)
    st.textures.append(img)
    st.tex[group] = k
    st.cell_texel_m2[cids] = te * te
    # the face class: its cells' written classes, by area
    ca = _areas(cells, cids)
    wc = np.where(changed[cids], new_cls[cids], cells.face_class[cids])
    for f in group.tolist():
        m = parent[cids] == f
        st.cls[f] = np.bincount(wc[m], ca[m], minlength=256).argmax()
    src = {int(x) for x in (scene.face_texture[group] if scene.face_uv is not None else [])} - {-1}
    st.surfaces.append(SurfaceTexture(k, group.tolist(), "planar", min(src) if src else -1, te, pl.map.shape_px, n_ch,
                                      n_ch * te * te))


def _copy(st: _State, scene: Scene, cells: Scene, parent: np.ndarray, group: np.ndarray, ti: int, new_cls, changed) -> bool:
    """Repaint a copy of input texture ``ti`` under the changed cells of ``group``; False (nothing
    done) when the group's UVs wrap or overlap in it."""
    src = scene.label_textures[ti]
    h, w = src.shape
    cids = np.flatnonzero(np.isin(parent, group))
    uv = cells.face_uv[cids].astype(np.float64)
    tri_px = np.stack([uv[..., 0] * w, (1.0 - uv[..., 1]) * h], -1)
    flat, _, depth, _ = _texel_cover(tri_px, (h, w), True)
    if _overlaps(flat, depth):
        return False
    img, n_ch = _paint(st.cell_texels, scene, cells, cids, tri_px, (h, w), True, src, new_cls, changed, bake=False)
    # a texel's area on each face: the face's area over its UV triangle's area in texels
    fuv = scene.face_uv[group].astype(np.float64) * [w, h]
    a_px = 0.5 * np.abs(_cross2(fuv[:, 1] - fuv[:, 0], fuv[:, 2] - fuv[:, 0]))
    a_m2 = _areas(scene, group)
    per = np.where(a_px > 0, a_m2 / np.maximum(a_px, 1e-12), 0.0)
    lut = dict(zip(group.tolist(), per.tolist()))
    st.cell_texel_m2[cids] = [lut[int(p)] for p in parent[cids]]
    k = len(st.textures)
    st.textures.append(img)
    st.tex[group] = k
    texel_m = float(np.sqrt(a_m2.sum() / max(a_px.sum(), 1e-12)))
    ch_area = float((st.cell_texels[cids] * st.cell_texel_m2[cids]).sum())
    st.surfaces.append(SurfaceTexture(k, group.tolist(), "copy", ti, texel_m, (h, w), n_ch, ch_area))
    return True


def _build(scene: Scene, cells: Scene, parent: np.ndarray, changes: list[Change], texel_m: float):
    cs = scene.class_set
    F = scene.n_faces
    new_cls, changed = cell_labels(cells, changes)
    n_cells = np.bincount(parent, minlength=F)
    n_ch = np.bincount(parent[changed], minlength=F)
    lo = np.full(F, 255, np.int64)
    hi = np.full(F, -1, np.int64)
    np.minimum.at(lo, parent[changed], new_cls[changed])
    np.maximum.at(hi, parent[changed], new_cls[changed])
    full = (n_ch > 0) & (n_ch == n_cells) & (lo == hi)
    partial = (n_ch > 0) & ~full
    has_uv = scene.face_uv is not None
    st = _State(scene.face_class.copy(), scene.face_uv.copy() if has_uv else np.zeros((F, 3, 2), np.float32),
                scene.face_texture.copy() if has_uv else np.full(F, -1, np.int32), list(scene.label_textures),
                np.zeros(cells.n_faces, np.int64), np.zeros(cells.n_faces), [])
    st.cls[full] = lo[full]
    st.tex[full] = -1
    planar = np.flatnonzero(partial)
    if has_uv and cells.face_uv is not None:
        textured = partial & (scene.face_texture >= 0)
        for ti in np.unique(scene.face_texture[textured]).tolist():
            g = np.flatnonzero(textured & (scene.face_texture == ti))
            if _copy(st, scene, cells, parent, g, int(ti), new_cls, changed):
                planar = np.setdiff1d(planar, g)
    for g in _coplanar_groups(scene, planar):
        _planar(st, scene, cells, parent, g, new_cls, changed, texel_m)
    written = st.cell_texels * st.cell_texel_m2
    whole = np.flatnonzero(changed & full[parent])
    written[whole] = _areas(cells, whole)
    any_tex = bool(st.textures) and bool((st.tex >= 0).any())
    out = Scene(scene.vertices_m, scene.faces, st.cls, scene.origin_m, scene.crs, cs, scene.face_object,
                st.uv if any_tex else None, st.tex if any_tex else None, st.textures if any_tex else [],
                scene.name + "-updated")
    return out, np.flatnonzero(full), st.surfaces, written


def textured_scene(scene: Scene, cells: Scene, parent: np.ndarray, changes: list[Change], texel_m: float = DEFAULT_TEXEL_M,
                   min_change_m2: float = DEFAULT_MIN_CHANGE_M2) -> TexturedUpdate:
    """The updated model on ``scene``'s geometry from ``changes`` (faces of ``cells``, the split of
    ``scene`` with ``parent`` its faces; module docstring)."""
    if not (texel_m > 0):
        raise ValueError(f"texel_m must be > 0, got {texel_m}")
    if min_change_m2 < 0:
        raise ValueError(f"min_change_m2 must be >= 0, got {min_change_m2}")
    parent = np.asarray(parent, np.int64).reshape(-1)
    if len(parent) != cells.n_faces or (len(parent) and (parent.min() < 0 or parent.max() >= scene.n_faces)):
        raise ValueError(f"parent: expected {cells.n_faces} face ids of 0..{scene.n_faces - 1}")
    kept, dropped = list(changes), []
    for _ in range(8):
        out, full, surfaces, written = _build(scene, cells, parent, kept, texel_m)
        small: set[int] = set()
        for cls in sorted({c.new_class for c in kept}):
            faces = np.array(sorted(c.face for c in kept if c.new_class == cls), np.int64)
            for comp in _corner_adjacency(cells, faces):
                if written[comp].sum() + 1e-9 < min_change_m2:
                    small.update(comp.tolist())
        if not small:
            break
        dropped += [c for c in kept if c.face in small]
        kept = [c for c in kept if c.face not in small]
    return TexturedUpdate(out, kept, full, surfaces, dropped, written[[c.face for c in kept]])


def class_areas_m2(scene: Scene) -> dict[str, float]:
    """Area per class counting label textures per texel: an untextured face's area to its class;
    a textured face's area shared among the texels whose centres lie in its UV triangle (each
    texel the face's area over the texels it covers; void texels to the face's class)."""
    cs = scene.class_set
    acc = np.zeros(256)
    area = scene.face_areas_m2()
    tex = scene.face_texture if scene.face_uv is not None else np.full(scene.n_faces, -1)
    plain = tex < 0
    np.add.at(acc, scene.face_class[plain], area[plain])
    for k in np.unique(tex[~plain]).tolist():
        img = scene.label_textures[k]
        h, w = img.shape
        for f in np.flatnonzero(tex == k).tolist():
            uv = scene.face_uv[f].astype(np.float64)
            flat, _, _, _ = _texel_cover(np.stack([uv[:, 0] * w, (1.0 - uv[:, 1]) * h], -1)[None], (h, w), True)
            if not len(flat):
                acc[scene.face_class[f]] += area[f]
                continue
            lab = img.reshape(-1)[flat]
            lab = np.where(lab == VOID, scene.face_class[f], lab)
            np.add.at(acc, lab, area[f] / len(flat))
    names = list(cs.names)
    out = {n: float(acc[i]) for i, n in enumerate(names)}
    if acc[VOID]:
        out["void"] = float(acc[VOID])
    return out
