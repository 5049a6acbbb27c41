"""The readers' shared back end: packed polygons -> labelled triangles -> Scene.

:func:`build_part` triangulates one file's polygons (:mod:`.triangulate`), types untyped
surfaces from their normals (:mod:`.surfaces`), labels them with the rules (:mod:`.labels`:
label textures, names, semantics, objects, default) and returns arrays in the scene's
local frame (the ground a model without terrain gets is :mod:`.ground`'s);
:func:`assemble` concatenates the parts into a :class:`~.scene.Scene`.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from ..errors import ModelError
from .labels import RULE_DEFAULT, RULE_LABEL_TEXTURE, SKIP, Surface, read_label_texture
from .report import ModelReport
from .scene import Scene
from .soup import PackedSoup, PolygonSoup, Warnings
from .surfaces import (BUILDING_TYPES, INFERRED_TYPES, MESH_TYPES, NOT_INFERRED, TERRAIN, TERRAIN_SEMANTICS, TERRAIN_TYPES,
                       find_mesh_terrain, types_from_normals)
from .triangulate import triangulate_packed

__all__ = ["choose_origin", "LabelCache", "build_part", "ground_class", "assemble", "has_terrain", "is_mesh_soup",
           "class_source"]


def choose_origin(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The scene's local origin for a model bbox: ``floor(centre / 100 m) * 100 m`` in x and y,
    0 in z unless the model lies more than 1 km from height 0."""
    c = 0.5 * (lo + hi)
    o = np.floor(c / 100.0) * 100.0
    o[2] = 0.0 if abs(lo[2]) <= 1000.0 else math.floor(lo[2] / 100.0) * 100.0
    return o


class LabelCache:
    """Label-texture twins read once per load (shared by the files of a folder)."""

    def __init__(self, rules):
        self.rules = rules
        self.twins: dict[str, tuple[int, np.ndarray] | None] = {}
        self.textures: list[np.ndarray] = []
        self.paths: list[str] = []

    def twin(self, texture_path: str, warnings: Warnings, where: str) -> tuple[int, np.ndarray] | None:
        if texture_path in self.twins:
            return self.twins[texture_path]
        res = None
        p = self.rules.label_texture_for(texture_path)
        if p is not None:
            try:
                lab, unknown = read_label_texture(p, self.rules.class_set)
            except ModelError as e:
                warnings.add("bad-label-texture", f"{where}: {e}")
            else:
                if unknown:
                    n = sum(unknown.values())
                    warnings.add("label-texture-colours",
                                 f"{where}: label texture {p}: {n} pixels of {len(unknown)} colours not in the palette (read as void)")
                res = (len(self.textures), lab)
                self.textures.append(lab)
                self.paths.append(str(p))
        self.twins[texture_path] = res
        return res


def per_object_warnings(soup: PolygonSoup, objs: np.ndarray, kind: str, what: str, first: int = 5) -> None:
    if not len(objs):
        return
    cnt = Counter(objs.tolist())
    items = list(cnt.items())
    for o, c in items[:first]:
        soup.warnings.add(kind, f"{soup.path}: object {soup.objects[o]!r}: {c} {what}", c)
    rest = sum(c for _, c in items[first:])
    if rest:
        soup.warnings.add(kind, f"{soup.path}: {rest} more {what} in {len(items) - first} more objects", rest)


#: How a surface's class was decided, by the key of the rule that gave it (report ``surface_types``).
_SOURCE_PREFIXES = (("names[", "material"), ("semantic:", "semantic"), ("inferred:", "normal-inferred"), ("object:", "object"))


def class_source(rule_key: str) -> str:
    """A rule key (``ModelReport.surfaces_per_rule``) -> where the class came from:
    "label-texture", "material" (a name rule on the material, texture or node names),
    "semantic" (the file's semantic type), "normal-inferred" (the type from the normal),
    "object" (the city object's type) or "default"."""
    if rule_key == RULE_LABEL_TEXTURE:
        return "label-texture"
    for prefix, name in _SOURCE_PREFIXES:
        if rule_key.startswith(prefix):
            return name
    return RULE_DEFAULT


def ground_class(rules) -> int:
    """The class of an added ground: ``others`` (or ``ground``) of the class set, else the default."""
    names = rules.class_set.names
    for n in ("others", "ground"):
        if n in names:
            return names.index(n)
    return rules.default if rules.default >= 0 else 255


def has_terrain(pk: PackedSoup) -> bool:
    """Whether a file's polygons include terrain-like objects or surfaces (relief, land use, roads, water)."""
    s = pk.soup
    tt = {s.types[t].lstrip("+") for t in np.unique(pk.pt).tolist() if t >= 0}
    ss = {s.semantics[x] for x in np.unique(pk.ps).tolist() if x >= 0}
    return bool(tt & TERRAIN_TYPES) or bool(ss & TERRAIN_SEMANTICS)


def is_mesh_soup(soup: PolygonSoup) -> bool:
    """Whether a file's polygons all come from a mesh reader (OBJ / glTF / PLY / VRML): its
    objects are meshes, not buildings."""
    return bool(soup.types) and all(t.lstrip("+") in MESH_TYPES for t in soup.types)


def build_part(pk: PackedSoup, rules, origin: np.ndarray, cache: LabelCache, report: ModelReport, obj_offset: int) -> dict | None:
    """Triangulate and label one file's polygons: arrays of its part of the Scene (local frame),
    or None when nothing is left. ``out["terrain"]``: the file is a mesh with its own terrain."""
    soup = pk.soup
    vstart, vcount = pk.poly_vstart()
    P = pk.V[pk.rv]
    tr = triangulate_packed(P, pk.rl, pk.pn, rules.planarity_tol_m)
    report.degenerate_polygons += int(tr.degenerate.sum())
    report.nonplanar_polygons += int(tr.nonplanar.sum())
    per_object_warnings(soup, pk.po[tr.degenerate], "degenerate", "degenerate polygon(s) (zero area or < 3 distinct points); skipped")
    per_object_warnings(soup, pk.po[tr.nonplanar], "nonplanar",
                         f"non-planar polygon(s) (> {rules.planarity_tol_m} m from their plane); triangulated on their best-fit plane")

    # surface types from the normal: untyped building surfaces and every mesh surface
    inferred = np.zeros(pk.n_polygons, np.int64)
    own_terrain = False
    if rules.infer_semantics_from_normal and pk.n_polygons:
        types = [t.lstrip("+") for t in soup.types]
        btype = np.array([t in BUILDING_TYPES for t in types] + [False], bool)  # index -1 (no type) -> False
        mtype = np.array([t in MESH_TYPES and rules.mesh_surfaces_from_normal for t in types] + [False], bool)
        untyped = pk.ps < 0
        mesh = untyped & mtype[pk.pt] & ~tr.degenerate
        cand = (untyped & btype[pk.pt]) | mesh
        inferred = np.where(cand, types_from_normals(tr.normal, rules.roof_min_cos), NOT_INFERRED)
        if mesh.any():
            terrain, own_terrain = find_mesh_terrain(P, vstart, vcount, tr.normal, mesh, up_min_cos=rules.roof_min_cos)
            inferred[terrain] = TERRAIN

    # classify each distinct combination of attributes
    keys = np.stack([pk.pt, pk.ps, pk.pm, pk.px, pk.pg, inferred], axis=1) if pk.n_polygons else np.zeros((0, 6), np.int64)
    dims = tuple(int(x) for x in (keys.max(0) + 2)) if len(keys) else (1,) * 6
    if len(keys) and math.prod(dims) < 2**62:
        code = np.ravel_multi_index(tuple((keys + 1).T), dims)
        ucode, inv = np.unique(code, return_inverse=True)
        uniq = np.stack(np.unravel_index(ucode, dims), axis=1) - 1
    else:
        uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = np.asarray(inv).reshape(-1)
    ucls = np.empty(len(uniq), np.int64)
    ukey: list[str] = []
    for i, (t, s, m, x, g, inf) in enumerate(uniq.tolist()):
        surf = Surface(
            texture=soup.textures[x] if x >= 0 else None,
            material=soup.materials[m] if m >= 0 else None,
            names=soup.name_sets[g] if g >= 0 else (),
            semantic=soup.semantics[s] if s >= 0 else None,
            inferred=INFERRED_TYPES[inf],
            object_type=soup.types[t] if t >= 0 else None,
        )
        c, k = rules.classify(surf)
        ucls[i] = c
        ukey.append(k)
    pcls = ucls[inv] if len(uniq) else np.zeros(0, np.int64)
    prule = np.asarray(ukey, dtype=object)[inv] if len(uniq) else np.zeros(0, object)

    # label textures: polygons whose texture has a twin and whose corners all have UVs
    ptex = np.full(pk.n_polygons, -1, np.int64)
    if soup.textures:
        where = str(soup.path)
        twin_of = np.full(len(soup.textures), -1, np.int64)
        for ti, tp in enumerate(soup.textures):
            if not np.any(pk.px == ti):
                continue
            tw = cache.twin(tp, soup.warnings, where)
            if tw is not None:
                twin_of[ti] = tw[0]
        has_uv = np.logical_and.reduceat(pk.ruv >= 0, vstart) if len(pk.rv) else np.zeros(0, bool)
        ptex = np.where((pk.px >= 0) & has_uv, twin_of[np.clip(pk.px, 0, None)], -1)
        ptex[pk.px < 0] = -1
    textured_poly = ptex >= 0
    prule = np.where(textured_poly, RULE_LABEL_TEXTURE, prule)

    # report counts per surface
    for k, c in Counter(prule.tolist()).items():
        report.surfaces_per_rule[k] = report.surfaces_per_rule.get(k, 0) + c
    if pk.n_polygons:
        # (source of the class, surface type) per polygon, counted without a Python loop over polygons
        keys_src = [class_source(k) for k in ukey] + ["label-texture"]
        rcode = np.where(textured_poly, len(ukey), inv)
        type_names = [*soup.semantics, *(t or "untyped" for t in INFERRED_TYPES)]
        tcode = np.where(pk.ps >= 0, pk.ps, len(soup.semantics) + inferred)
        pair, cnt = np.unique(rcode * len(type_names) + tcode, return_counts=True)
        for code, c in zip(pair.tolist(), cnt.tolist()):
            d = report.surface_types.setdefault(keys_src[code // len(type_names)], {})
            t = type_names[code % len(type_names)]
            d[t] = d.get(t, 0) + c
    report.unlabelled_surfaces += int(np.sum(prule == "default"))
    skipped = (pcls == SKIP) & ~textured_poly
    report.skipped_surfaces += int(skipped.sum())
    report.polygons += pk.n_polygons
    ent = pk.pe >= 0
    if ent.any():
        pairs = np.unique(np.stack([pk.pe[ent], pk.ps[ent]], 1), axis=0)
        for s, c in Counter(pairs[:, 1].tolist()).items():
            if s >= 0:
                name = soup.semantics[s]
                report.semantic_surfaces[name] = report.semantic_surfaces.get(name, 0) + c

    # triangles of kept polygons
    tkeep = ~skipped[tr.poly]
    T = tr.corners[tkeep]
    TP = tr.poly[tkeep]
    if not len(T):
        return None
    faces_g = pk.rv[T]
    used = np.zeros(len(pk.V), bool)
    used[faces_g] = True
    remap = np.cumsum(used) - 1
    out = {"verts": pk.V[used] - origin, "faces": remap[faces_g], "obj": (pk.po[TP] + obj_offset).astype(np.int32)}
    fcls = np.where(pcls[TP] == SKIP, 255, pcls[TP]).astype(np.int64)
    ftex = ptex[TP]
    out["tex"] = ftex.astype(np.int32)
    out["uv"] = None
    if (ftex >= 0).any():
        m = ftex >= 0
        face_uv = np.zeros((len(T), 3, 2), np.float64)
        face_uv[m] = pk.UV[pk.ruv[T][m]]
        # face class = the twin's class at the triangle's UV centroid (void keeps the rules' class)
        for ti in np.unique(ftex[m]).tolist():
            sel = ftex == ti
            img = cache.textures[ti]
            h, w = img.shape
            c = face_uv[sel].mean(axis=1)
            col = np.floor(np.mod(c[:, 0], 1.0) * w).astype(np.int64).clip(0, w - 1)
            row = np.floor((1.0 - np.mod(c[:, 1], 1.0)) * h).astype(np.int64).clip(0, h - 1)
            lab = img[row, col].astype(np.int64)
            fcls[sel] = np.where(lab == 255, fcls[sel], lab)
        out["uv"] = face_uv
    out["cls"] = fcls.astype(np.uint8)
    out["terrain"] = own_terrain
    out["mesh"] = is_mesh_soup(soup)
    return out


def assemble(parts: list[dict], origin, crs, rules, textures: list[np.ndarray], name: str) -> Scene:
    off = 0
    faces = []
    for p in parts:
        faces.append(p["faces"] + off)
        off += len(p["verts"])
    any_uv = any(p["uv"] is not None for p in parts)
    uv = tex = None
    if any_uv:
        uv = np.concatenate([p["uv"] if p["uv"] is not None else np.zeros((len(p["faces"]), 3, 2)) for p in parts])
        tex = np.concatenate([p["tex"] for p in parts])
    return Scene(np.concatenate([p["verts"] for p in parts]), np.concatenate(faces), np.concatenate([p["cls"] for p in parts]),
                 origin, crs, rules.class_set, np.concatenate([p["obj"] for p in parts]), uv, tex,
                 list(textures) if any_uv else [], name)
