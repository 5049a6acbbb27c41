"""Partly changed CityJSON surfaces written as label textures (issue 23, item 2).

:func:`semvps.update.write.write_cityjson` relabels a surface whole (material and semantics)
when at least half of its cells changed: per surface, a partly changed one would lose
either its changed or its unchanged part.  Here a surface only partly changed (some of its
cells, or its cells to more than one class) gets a label texture besides, as the OBJ writer
gives a partly changed group of faces one (:func:`.textures.planar_labels` paints both):

* a PNG beside the output file, ``<stem>.<class>_tex_<k>.labels.png`` (``<stem>``: the output's
  name without ``.json``; ``<class>``: the class of most of its texels), in the class set's
  palette (white: void), each texel the class of the cell under its centre: the new class
  where the cell changed, else its old label.  Texels are to be sampled nearest; the name ends
  in ``.labels.png``, which is how semvps' readers (OBJ ``map_Kd`` and CityJSON alike) tell a
  label texture from a photo: a texture so named is its own labelled twin
  (:meth:`semvps.citymodel.labels.MaterialRules.label_texture_for`);
* an entry ``{"type": "PNG", "image": <name>, "wrapMode": "none", "textureType": "specific"}``
  appended to ``appearance.textures`` and one UV per ring vertex appended to
  ``appearance["vertices-texture"]``: the planar map of the surface's plane (u along the
  horizontal, v up the wall; a texel of margin, so every UV lies inside (0, 1));
* the surface's entry in the geometry's texture theme ``semvps-labels`` (the material theme's
  name), put first in its ``texture`` object (semvps' reader takes the first theme), in the
  CityJSON 1.1 / 2.0 layout: per surface one ``[texture index, uv index per ring vertex...]``
  per ring, nested like the boundaries.  The other surfaces of that geometry keep the value
  they had in its previously first texture theme (``[null]`` per ring where none; a photo
  stays a photo), except the surfaces whose cells all changed to one class, which get
  ``[null]`` (their class is the change: an input label texture no longer applies, as the
  OBJ writer drops it; a geometry gets the theme for this only when its first texture
  theme textured such a surface).  The other themes are kept.

The geometry, vertices, ids, semantics and the other themes are not touched; the relative
``image`` paths of the input's own textures are rewritten relative to the output's folder
when it is not the input's (:func:`rebase_images`), so that they still name their files.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..citymodel.scene import Scene
from ..errors import ModelError
from .textures import DEFAULT_TEXEL_M, planar_labels
from .write import _DEPTH, THEME, _flatten, _reshape, _write_png

__all__ = ["SurfaceLabelTexture", "add_label_textures", "rebase_images"]

_UV_DECIMALS = 7  # 1e-7 of a texture of at most 4096 texels: < 0.001 texel


@dataclass
class SurfaceLabelTexture:
    """One CityJSON surface given a label texture (CHANGES.json ``outputs.cityjson.surfaces_textured``)."""

    object: str
    geometry: int
    surface: int  # index among the geometry's surfaces (boundaries flattened to the surface level)
    texture: int  # index into appearance.textures
    image: str  # the PNG, relative to the CityJSON file
    shape_px: tuple[int, int]  # (height, width)
    texel_m: float
    changed_texels: int
    classes: list[str]  # the classes its texels hold

    @property
    def changed_area_m2(self) -> float:
        return self.changed_texels * self.texel_m * self.texel_m

    def to_json(self) -> dict:
        return {"object": self.object, "geometry": self.geometry, "surface": self.surface, "texture": self.texture,
                "image": self.image, "shape_px": list(self.shape_px), "texel_m": round(self.texel_m, 4),
                "changed_texels": self.changed_texels, "changed_area_m2": round(self.changed_area_m2, 3),
                "classes": self.classes}


def _list_field(app: dict, key: str, where: str) -> list:
    v = app.setdefault(key, [])
    if not isinstance(v, list):
        raise ModelError(f"{where}: appearance.{key}: expected a list, got {type(v).__name__}; cannot add label textures")
    return v


def _first_theme(g: dict) -> list:
    """A geometry's values (one per surface, boundaries flattened) in its first texture theme;
    None for each surface where it has none (or values that do not match its surfaces)."""
    depth = _DEPTH[g["type"]]
    n = len(_flatten(g["boundaries"], depth))
    tex = g.get("texture")
    first = tex[next(iter(tex))] if isinstance(tex, dict) and tex else None
    fl = _flatten(first.get("values"), depth) if isinstance(first, dict) else []
    return fl if len(fl) == n else [None] * n


def _is_textured(v) -> bool:
    """Whether a surface's texture value names a texture (its first ring's index is not null)."""
    return isinstance(v, list) and bool(v) and isinstance(v[0], list) and bool(v[0]) and v[0][0] is not None


def _free_name(out: Path, cls: str, k: int, taken: set[Path]) -> tuple[Path, int]:
    """The first ``<stem>.<cls>_tex_<j>.labels.png`` (j >= k) beside ``out`` that no texture of the document names."""
    stem = out.name[: -len(".json")] if out.name.lower().endswith(".json") else out.stem
    j = k
    while True:
        p = out.with_name(f"{stem}.{cls}_tex_{j}.labels.png")
        if p.resolve() not in taken:
            return p, j
        j += 1


def rebase_images(doc: dict, source: Path, out: Path) -> int:
    """Rewrite the relative ``image`` paths of ``doc``'s textures (relative to ``source``'s folder)
    relative to ``out``'s folder, so that a document written elsewhere still finds its images
    (absolute paths and URLs are left alone).  Returns the number rewritten."""
    app = doc.get("appearance")
    texs = app.get("textures") if isinstance(app, dict) else None
    src_dir, out_dir = source.parent.resolve(), out.parent.resolve()
    if not isinstance(texs, list) or src_dir == out_dir:
        return 0
    n = 0
    for t in texs:
        img = t.get("image") if isinstance(t, dict) else None
        if not isinstance(img, str) or not img or "://" in img or Path(img).is_absolute():
            continue
        target = src_dir / img
        try:
            t["image"] = Path(os.path.relpath(target, out_dir)).as_posix()
        except ValueError:  # another drive (Windows): no relative path
            t["image"] = target.as_posix()
        n += 1
    return n


def add_label_textures(doc: dict, source: Path, out: Path, scene: Scene, cells: Scene, parent: np.ndarray, face_surf: np.ndarray,
                       surfaces: list[tuple[str, int, int]], textured: list[int], cleared: list[int], new_cls: np.ndarray,
                       changed: np.ndarray, texel_m: float = DEFAULT_TEXEL_M) -> list[SurfaceLabelTexture]:
    """Give the surfaces ``textured`` (numbers into ``surfaces``, the list of
    :func:`.write.match_faces`; ``face_surf`` its surface per face of ``scene``) label textures
    in ``doc`` (the CityJSON read from ``source``, to be written to ``out``, its images already
    :func:`rebase_images`; module docstring), their PNGs written now (atomically); the
    surfaces ``cleared`` (all their cells changed to one class) a null texture where the first
    texture theme gave them one.  ``cells`` / ``parent``: the cells the changes are on and
    their faces of ``scene`` (``scene`` itself and ``arange`` for face changes); ``new_cls``,
    ``changed``: per cell (:func:`.textures.cell_labels`).  Returns the surfaces textured."""
    where = str(source)
    if not textured and not cleared:
        return []
    app = doc.setdefault("appearance", {})
    if not isinstance(app, dict):
        raise ModelError(f"{where}: appearance: expected an object, got {type(app).__name__}; cannot add label textures")
    texs = _list_field(app, "textures", where) if textured else []
    vts = _list_field(app, "vertices-texture", where) if textured else []
    tf = doc.get("transform") or {}
    scale = np.asarray(tf.get("scale", [1, 1, 1]), dtype=np.float64)
    trans = np.asarray(tf.get("translate", [0, 0, 0]), dtype=np.float64)
    verts_m = np.asarray(doc.get("vertices") or [], dtype=np.float64).reshape(-1, 3) * scale + trans - scene.origin_m
    taken = {(out.parent / t["image"]).resolve() for t in texs if isinstance(t, dict) and isinstance(t.get("image"), str)}
    lut = scene.class_set.palette()
    names = list(scene.class_set.names) + ["void"]
    per_geom: dict[tuple[str, int], dict[int, list | None]] = {}
    written: list[SurfaceLabelTexture] = []
    k = 0
    for s in textured:
        oid, gi, si = surfaces[s]
        g = doc["CityObjects"][oid]["geometry"][gi]
        rings = _flatten(g["boundaries"], _DEPTH[g["type"]])[si]
        idx = [i for r in rings for i in r]
        if not all(type(i) is int and 0 <= i < len(verts_m) for i in idx):
            raise ModelError(f"{where}: object {oid!r}: geometry {gi} surface {si}: a ring index is not a vertex; cannot texture it")
        pl = planar_labels(scene, cells, parent, np.flatnonzero(face_surf == s), new_cls, changed, texel_m)
        counts = np.bincount(pl.image.reshape(-1), minlength=256)
        top = names[min(int(counts.argmax()), len(names) - 1)]
        png, j = _free_name(out, top, k, taken)
        k = j + 1
        _write_png(png, lut[pl.image])
        ti = len(texs)
        texs.append({"type": "PNG", "image": png.name, "wrapMode": "none", "textureType": "specific"})
        value = []
        for r in rings:
            uv = pl.map.to_uv(verts_m[r])
            value.append([ti, *range(len(vts), len(vts) + len(r))])
            vts.extend([round(float(u), _UV_DECIMALS), round(float(v), _UV_DECIMALS)] for u, v in uv)
        per_geom.setdefault((oid, gi), {})[si] = value
        present = [names[min(c, len(names) - 1)] for c in np.flatnonzero(counts).tolist()]
        written.append(SurfaceLabelTexture(oid, gi, si, ti, png.name, pl.map.shape_px, pl.map.texel_m, pl.changed_texels, present))
    for s in cleared:  # only where the texture semvps reads (the first theme's) has one
        oid, gi, si = surfaces[s]
        if _is_textured(_first_theme(doc["CityObjects"][oid]["geometry"][gi])[si]):
            per_geom.setdefault((oid, gi), {})[si] = None
    for (oid, gi), vals in per_geom.items():
        g = doc["CityObjects"][oid]["geometry"][gi]
        depth = _DEPTH[g["type"]]
        surf = _flatten(g["boundaries"], depth)
        old = g.get("texture") if isinstance(g.get("texture"), dict) else {}
        base = copy.deepcopy(_first_theme(g))
        for si, v in vals.items():
            base[si] = v
        base = [v if isinstance(v, list) and v else [[None] for _ in rings] for v, rings in zip(base, surf)]
        g["texture"] = {THEME: {"values": _reshape(base, g["boundaries"], depth)}, **{t: v for t, v in old.items() if t != THEME}}
    return written
