"""Writing the updated model: OBJ + MTL (any input) and CityJSON (when the input is CityJSON).

OBJ + MTL (:func:`write_obj`): the scene's vertices and faces in its own order (model-CRS
coordinates, 1 µm; a ``g object_<id>`` line where the object changes), material names =
class names, so ``semvps`` reads the classes back from ``usemtl`` (an OBJ has no CRS: pass
it when reading).  Each label texture the faces use (:mod:`.textures`: sub-face changes) is
a PNG beside the OBJ, ``<stem>.<class>_tex_<k>.labels.png``, in the class set's palette
(white: void), referenced by ``map_Kd`` of a material ``<class>_tex_<k>`` (``<class>``: the
class of most of its faces' area) and by ``vt`` lines of its faces: an ordinary RGB texture
for other tools, sampled nearest; semvps' reader takes such a ``.labels.png`` as its own
label texture.  Every file is written atomically (PNGs, then the MTL, then the OBJ).

CityJSON: the input document with its geometry, vertices, transform and object ids
untouched (the relative image paths of its textures rewritten relative to the output's
folder when that is another).  Each scene face is matched back to the CityJSON surface it
was triangulated from (its three corners are vertices of that surface); the changes are on
cells of those faces (the faces themselves, or the cells of :mod:`.split` with ``cells`` /
``parent``).  A surface is relabelled when at least half of its cells (face changes: its
triangles) changed, to their majority class.  A relabelled surface gets

* an appearance material named by its class (``"glass"``, ...; appended to
  ``appearance.materials`` when absent) in a theme ``semvps-labels`` that is put first in
  the geometry's ``material`` object, so that semvps' reader (which takes the first theme)
  labels it; the other surfaces of that geometry keep the material value they had in the
  previously first theme;
* when the geometry has semantics, a copy of its semantic surface object with the
  attributes ``semvps_class`` and ``semvps_previous_class`` (the type is kept).

A surface only partly changed (some of its cells changed, or its cells changed to more than
one class) gets a label texture as well (:mod:`.cityjson_textures`: a ``.labels.png`` beside
the file, UVs in ``vertices-texture``, the surface's entry in a texture theme
``semvps-labels``), so that the changed part reads back as changed and the rest as it was,
whether or not the surface was relabelled.  Faces that match no surface (the ground semvps
adds to models without terrain) are reported as not written.  CityJSON Lines input is not
rewritten (OBJ only).
"""

from __future__ import annotations

import copy
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from ..citymodel.scene import Scene
from ..errors import ModelError
from ..io import atomic_write, atomic_write_text
from .decide import Change
from .textures import DEFAULT_TEXEL_M, cell_labels

__all__ = ["updated_scene", "annotate_triangles", "write_obj", "write_cityjson", "THEME"]

THEME = "semvps-labels"
_DEPTH = {"MultiSurface": 1, "CompositeSurface": 1, "Solid": 2, "MultiSolid": 3, "CompositeSolid": 3}
_KEY_M = 1e-3  # vertices are matched on a millimetre grid


def updated_scene(scene: Scene, changes: list[Change]) -> Scene:
    """A copy of ``scene`` with the changed faces relabelled (a changed face drops its label texture)."""
    cls = scene.face_class.copy()
    tex = None if scene.face_texture is None else scene.face_texture.copy()
    for c in changes:
        cls[c.face] = scene.class_set.id(c.new_class)
        if tex is not None:
            tex[c.face] = -1
    return Scene(scene.vertices_m, scene.faces, cls, scene.origin_m, scene.crs, scene.class_set, scene.face_object,
                 scene.face_uv, tex, scene.label_textures, scene.name + "-updated")


def annotate_triangles(scene: Scene, changes: list[Change]) -> list[Change]:
    """Fill each change's ``triangle_model_m`` (its face's corners in the model CRS, 0.1 mm) from
    ``scene`` (the scene the changes were decided on), so that CHANGES.json names each changed
    face by geometry too: ``semvps db update --changes`` finds it in the written model, whose
    face order is not the input's (OBJ faces are grouped by class)."""
    if changes:
        tri = scene.to_model(scene.triangles_m()[[c.face for c in changes]])
        for c, t in zip(changes, tri):
            c.triangle_model_m = [[round(float(v), 4) for v in p] for p in t]
    return changes


def _write_png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    atomic_write(path, lambda tmp: Image.fromarray(rgb, "RGB").save(tmp, format="PNG"))


def write_obj(scene: Scene, path: str | Path) -> Path:
    """``path`` (.obj) + sibling .mtl (+ a PNG per label texture in use; module docstring)."""
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise ValueError(f"write_obj writes .obj files, got {path}")
    mtl = path.with_suffix(".mtl")
    cs = scene.class_set
    names = list(cs.names) + ["void"]
    fmat = [names[min(int(c), cs.n)] for c in scene.face_class]
    tex = scene.face_texture if scene.face_uv is not None else np.full(scene.n_faces, -1)
    area = scene.face_areas_m2()
    lut = cs.palette()
    tex_mtl = []
    for j, k in enumerate(np.unique(tex[tex >= 0]).tolist()):
        on = tex == k
        cls = np.bincount(scene.face_class[on], area[on], minlength=256).argmax()
        name = f"{names[min(int(cls), cs.n)]}_tex_{j}"
        png = path.with_name(f"{path.stem}.{name}.labels.png")
        _write_png(png, lut[scene.label_textures[k]])
        tex_mtl.append((name, png.name))
        for f in np.flatnonzero(on).tolist():
            fmat[f] = name
    lines = [f"# semvps scene {scene.name}; CRS {scene.crs or 'none'}; x east, y north, z up (m)", f"mtllib {mtl.name}"]
    lines.extend(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in scene.to_model(scene.vertices_m))
    textured = np.flatnonzero(tex >= 0)
    vt_of = np.full(scene.n_faces, -1, np.int64)
    vt_of[textured] = 3 * np.arange(len(textured)) + 1
    if len(textured):
        lines.extend(f"vt {u:.7f} {v:.7f}" for u, v in scene.face_uv[textured].reshape(-1, 2).astype(np.float64))
    obj, mat = None, None
    for f, (a, b, c) in enumerate((scene.faces + 1).tolist()):
        o = int(scene.face_object[f])
        if o != obj:
            lines.append(f"g object_{o}" if o >= 0 else "g none")
            obj = o
        if fmat[f] != mat:
            lines.append(f"usemtl {fmat[f]}")
            mat = fmat[f]
        t = vt_of[f]
        lines.append(f"f {a} {b} {c}" if t < 0 else f"f {a}/{t} {b}/{t + 1} {c}/{t + 2}")
    mlines = []
    for i, name in enumerate(cs.names):
        r, g, b = (x / 255.0 for x in cs.colors_rgb[i])
        mlines += [f"newmtl {name}", f"Kd {r:.4f} {g:.4f} {b:.4f}", ""]
    mlines += ["newmtl void", "Kd 1 1 1", ""]
    if tex_mtl:
        mlines += [f"# label textures: texel colours are classes of the class set {cs.name!r} (white: void, the face's own",
                   "# class); sample them nearest (no filtering, no mipmaps); u right, v up", ""]
    for name, png in tex_mtl:
        mlines += [f"newmtl {name}", "Kd 1 1 1", f"map_Kd {png}", ""]
    atomic_write_text(mtl, "\n".join(mlines))
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def _flatten(b, depth: int) -> list:
    if depth == 1:
        return list(b) if isinstance(b, list) else []
    out = []
    for x in b if isinstance(b, list) else []:
        out.extend(_flatten(x, depth - 1))
    return out


def _reshape(flat: list, like, depth: int):
    """``flat`` (one value per surface) in the nesting of boundaries ``like``."""
    it = iter(flat)

    def rec(b, d):
        if d == 1:
            return [next(it) for _ in b]
        return [rec(x, d - 1) for x in b]

    return rec(like, depth)


def _lod_num(g) -> float:
    try:
        return float(g.get("lod"))
    except (TypeError, ValueError):
        return -1.0


def _surface_index(doc: dict, scale: np.ndarray, trans: np.ndarray) -> tuple[dict, list]:
    """vertex key -> surface numbers, and the surfaces as (object id, geometry index, surface index)."""
    verts = np.asarray(doc.get("vertices") or [], dtype=np.float64).reshape(-1, 3) * scale + trans
    keys = np.round(verts / _KEY_M).astype(np.int64)
    by_vertex: dict[tuple, list[int]] = defaultdict(list)
    surfaces: list[tuple[str, int, int]] = []
    for oid, o in (doc.get("CityObjects") or {}).items():
        geoms = o.get("geometry") if isinstance(o, dict) else None
        if not isinstance(geoms, list) or not geoms:
            continue
        best = max(_lod_num(g) for g in geoms if isinstance(g, dict))
        for gi, g in enumerate(geoms):
            if not isinstance(g, dict) or g.get("type") not in _DEPTH or _lod_num(g) != best:
                continue
            for si, surf in enumerate(_flatten(g.get("boundaries"), _DEPTH[g["type"]])):
                sid = len(surfaces)
                surfaces.append((oid, gi, si))
                idx = {int(i) for ring in surf if isinstance(ring, list) for i in ring if isinstance(i, int) and 0 <= i < len(keys)}
                for i in idx:
                    by_vertex[tuple(keys[i])].append(sid)
    return by_vertex, surfaces


def match_faces(doc: dict, scene: Scene) -> tuple[np.ndarray, list]:
    """(F,) surface number per scene face (-1: none) and the surface list (see :func:`_surface_index`)."""
    tf = doc.get("transform") or {}
    scale = np.asarray(tf.get("scale", [1, 1, 1]), dtype=np.float64)
    trans = np.asarray(tf.get("translate", [0, 0, 0]), dtype=np.float64)
    by_vertex, surfaces = _surface_index(doc, scale, trans)
    corners = np.round(scene.to_model(scene.vertices_m[scene.faces]) / _KEY_M).astype(np.int64)
    out = np.full(scene.n_faces, -1, np.int64)
    for f in range(scene.n_faces):
        s = None
        for c in corners[f]:
            ids = by_vertex.get(tuple(c))
            if not ids:
                s = None
                break
            s = set(ids) if s is None else s & set(ids)
            if not s:
                break
        if s:
            out[f] = min(s)
    return out, surfaces


def write_cityjson(source: str | Path, scene: Scene, changes: list[Change], path: str | Path, *, cells: Scene | None = None,
                   parent: np.ndarray | None = None, texel_m: float = DEFAULT_TEXEL_M) -> dict:
    """Write ``source`` (CityJSON) with the changed surfaces relabelled to ``path`` (atomically;
    label-texture PNGs beside it first).

    ``scene`` is the scene loaded from ``source`` (before the update; its faces are matched to
    the file's surfaces).  The changes' ``face`` ids are faces of ``scene``, or with ``cells``
    (the split scene, :func:`.split.split_faces`) and ``parent`` ((cells,) their faces of
    ``scene``) cells; ``texel_m``: the label textures' texel edge.  Returns
    ``{"surfaces_changed": n, "faces_not_written": [...]}`` (the changes' ids that match no
    surface), plus ``"surfaces_textured": [...]`` (:class:`.cityjson_textures.SurfaceLabelTexture`
    JSON) when some surface got a label texture, and fills each change's ``surface`` with
    ``{"object": id, "geometry": i, "surface": j}``.
    """
    from .cityjson_textures import add_label_textures, rebase_images

    source, path = Path(source), Path(path)
    if not (texel_m > 0):
        raise ValueError(f"texel_m must be > 0 (metres), got {texel_m}")
    if (cells is None) != (parent is None):
        raise ValueError("write_cityjson: give cells and parent together (or neither, for face changes)")
    if cells is None:
        cells, parent = scene, np.arange(scene.n_faces)
    parent = np.asarray(parent, np.int64).reshape(-1)
    if len(parent) != cells.n_faces or (len(parent) and (parent.min() < 0 or parent.max() >= scene.n_faces)):
        raise ValueError(f"parent: expected {cells.n_faces} face ids of 0..{scene.n_faces - 1}")
    bad = [c.face for c in changes if not 0 <= c.face < cells.n_faces]
    if bad:
        raise ValueError(f"changes: face {bad[0]} is not one of the {cells.n_faces} " + ("faces" if cells is scene else "cells"))
    try:
        doc = json.loads(source.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"{source}: cannot re-read the CityJSON input to write the update ({e})") from None
    if not isinstance(doc, dict) or doc.get("type") != "CityJSON" or not isinstance(doc.get("CityObjects"), dict):
        raise ModelError(f"{source}: not a CityJSON document (CityJSON Lines are written as OBJ only)")
    rebase_images(doc, source, path)
    face_surf, surfaces = match_faces(doc, scene)
    cell_surf = face_surf[parent]
    n_cells = Counter(cell_surf[cell_surf >= 0].tolist())
    per_surface: dict[int, list[Change]] = defaultdict(list)
    not_written = []
    for c in changes:
        s = int(cell_surf[c.face])
        if s < 0:
            not_written.append(c.face)
            continue
        oid, gi, si = surfaces[s]
        c.surface = {"object": oid, "geometry": gi, "surface": si}
        per_surface[s].append(c)
    app = doc.setdefault("appearance", {})
    mats = app.setdefault("materials", [])
    mat_index = {m.get("name"): i for i, m in enumerate(mats) if isinstance(m, dict)}
    cs = scene.class_set

    def material_for(name: str) -> int:
        if name not in mat_index:
            r, g, b = (v / 255.0 for v in cs.colors_rgb[cs.id(name)])
            mats.append({"name": name, "diffuseColor": [round(r, 4), round(g, 4), round(b, 4)]})
            mat_index[name] = len(mats) - 1
        return mat_index[name]

    by_geom: dict[tuple[str, int], dict[int, tuple[str, str]]] = defaultdict(dict)
    textured, cleared = [], []
    for s, cl in per_surface.items():
        n_changed = len({c.face for c in cl})
        whole = n_changed == n_cells[s] and len({c.new_class for c in cl}) == 1
        (cleared if whole else textured).append(s)
        if 2 * n_changed < n_cells[s]:
            continue
        new = Counter(c.new_class for c in cl).most_common(1)[0][0]
        oid, gi, si = surfaces[s]
        by_geom[(oid, gi)][si] = (new, cl[0].old_class)
    for (oid, gi), surf_new in by_geom.items():
        g = doc["CityObjects"][oid]["geometry"][gi]
        depth = _DEPTH[g["type"]]
        n_s = len(_flatten(g["boundaries"], depth))
        old = g.get("material") if isinstance(g.get("material"), dict) else {}
        base = [None] * n_s
        if old:
            first = old[next(iter(old))]
            if isinstance(first, dict) and "value" in first:
                base = [first["value"]] * n_s
            elif isinstance(first, dict) and "values" in first:
                fl = _flatten(first["values"], depth)
                if len(fl) == n_s:
                    base = fl
        vals = list(base)
        for si, (new, _) in surf_new.items():
            vals[si] = material_for(new)
        g["material"] = {THEME: {"values": _reshape(vals, g["boundaries"], depth)},
                         **{k: v for k, v in old.items() if k != THEME}}
        sem = g.get("semantics")
        if isinstance(sem, dict) and isinstance(sem.get("surfaces"), list) and sem.get("values") is not None:
            sv = _flatten(sem["values"], depth)
            if len(sv) == n_s:
                for si, (new, prev) in surf_new.items():
                    so = copy.deepcopy(sem["surfaces"][sv[si]]) if isinstance(sv[si], int) else {"type": "WallSurface"}
                    so["semvps_class"], so["semvps_previous_class"] = new, prev
                    sem["surfaces"].append(so)
                    sv[si] = len(sem["surfaces"]) - 1
                sem["values"] = _reshape(sv, g["boundaries"], depth)
    new_cls, changed = cell_labels(cells, [c for cl in per_surface.values() for c in cl])
    tex = add_label_textures(doc, source, path, scene, cells, parent, face_surf, surfaces, sorted(textured), sorted(cleared),
                             new_cls, changed, texel_m)
    atomic_write_text(path, json.dumps(doc, separators=(",", ":")))
    info = {"surfaces_changed": sum(len(v) for v in by_geom.values()), "faces_not_written": sorted(not_written)}
    if tex:
        info["surfaces_textured"] = [t.to_json() for t in tex]
    return info
