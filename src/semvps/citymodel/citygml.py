"""CityGML 1.0 / 2.0 -> PolygonSoup, streamed with ``lxml.etree.iterparse``.

Namespace-agnostic: elements are matched on their local names, so CityGML 1.0
(``.../citygml/1.0``), 2.0 (``.../citygml/2.0``) and the GML 3.1 geometry they use read
alike. What is read:

- city objects: every child of ``cityObjectMember`` is a root object (Building, a tree,
  a relief, ...); BuildingPart / BuildingInstallation and the other features inside it
  are its parts; faces carry the root's object id;
- semantics: the nearest enclosing thematic surface (``boundedBy`` WallSurface, RoofSurface,
  GroundSurface, ClosureSurface, ...) or opening (Window, Door);
- geometry: ``gml:Polygon`` / ``Triangle`` / ``Rectangle`` / ``PolygonPatch`` with
  exterior and interior ``LinearRing`` (``posList``, ``pos`` or GML2 ``coordinates``),
  under ``lodN...`` properties (LoD 0-4; interior rooms and furniture are skipped);
  ``lodNSolid`` shells that only point (xlink) at the thematic surfaces are not read twice;
  implicit geometries (``ImplicitGeometry``: template + ``transformationMatrix`` +
  ``referencePoint``, templates inline or by xlink, forward references too);
- appearance (one theme): ``X3DMaterial`` (targets: polygon or aggregate gml:id) and
  ``ParameterizedTexture`` with ``TexCoordList`` (target polygon -> ring -> UVs),
  ``GeoreferencedTexture`` (name only);
- CRS: ``srsName`` of the root ``boundedBy`` Envelope, else the first geometry's.

One LoD per part (building, building part, installation, tree, ...): the highest it has, or
the one asked for. Time is linear in the file size; memory holds the polygons read.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .soup import PolygonSoup

_THEMATIC = {
    "WallSurface", "RoofSurface", "GroundSurface", "ClosureSurface", "OuterCeilingSurface", "OuterFloorSurface",
    "InteriorWallSurface", "CeilingSurface", "FloorSurface", "TrafficArea", "AuxiliaryTrafficArea", "WaterSurface",
    "WaterGroundSurface", "WaterClosureSurface", "Window", "Door", "TransportationMarking", "Marking", "HoleSurface",
}
_FEATURES = {
    "Building", "BuildingPart", "BuildingInstallation", "BuildingConstructiveElement", "Bridge", "BridgePart",
    "BridgeInstallation", "BridgeConstructionElement", "BridgeConstructiveElement", "Tunnel", "TunnelPart",
    "TunnelInstallation", "SolitaryVegetationObject", "PlantCover", "CityFurniture", "GenericCityObject", "Road",
    "Railway", "Track", "Square", "TransportationComplex", "LandUse", "WaterBody", "ReliefFeature", "TINRelief",
    "MassPointRelief", "BreaklineRelief", "RasterRelief", "OtherConstruction", "Waterway", "Intersection", "Section",
}
_SKIP = {
    "interiorRoom", "Room", "interiorFurniture", "BuildingFurniture", "IntBuildingInstallation",
    "interiorBuildingInstallation", "interiorBridgeRoom", "BridgeRoom", "interiorBridgeInstallation",
    "IntBridgeInstallation", "interiorTunnelInstallation", "IntTunnelInstallation", "interiorHollowSpace", "HollowSpace",
    "groupMember", "parent",
}
_POLYGONS = {"Polygon", "Triangle", "Rectangle", "PolygonPatch"}
_AGGREGATES = {"MultiSurface", "CompositeSurface", "Solid", "Shell", "MultiSolid", "CompositeSolid", "TriangulatedSurface",
               "Tin", "PolyhedralSurface", "OrientableSurface", "Surface", "MultiGeometry", "GeometricComplex", "CompositeGeometry"}
_LOD_PROP = re.compile(r"^lod([0-4])([A-Za-z]+)$")
_LOD_SKIP_KINDS = ("MultiCurve", "TerrainIntersection", "TerrainIntersectionCurve", "MultiPoint", "Point", "Network")
_ROOT_CONTAINERS = {"cityObjectMember", "featureMember", "featureMembers"}
_VERSION = re.compile(r"citygml/(\d\.\d)")


def _local(tag) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _attr(el, name: str) -> str | None:
    """Attribute by local name (gml:id, xlink:href, ...)."""
    for k, v in el.attrib.items():
        if k == name or k.endswith("}" + name):
            return v
    return None


def _floats(text: str | None) -> np.ndarray:
    if not text:
        return np.zeros(0)
    return np.array(text.replace(",", " ").split(), dtype=np.float64) if "," in text else np.array(text.split(), dtype=np.float64)


class _Poly:
    __slots__ = ("root", "part", "otype", "lod", "sem", "ent", "solid", "pid", "gids", "rings", "ring_ids")

    def __init__(self, root, part, otype, lod, sem, ent, solid, pid, gids):
        self.root, self.part, self.otype, self.lod = root, part, otype, lod
        self.sem, self.ent, self.solid, self.pid, self.gids = sem, ent, solid, pid, gids
        self.rings: list[np.ndarray] = []
        self.ring_ids: list[str | None] = []


class _Surfdata:
    __slots__ = ("kind", "theme", "image", "name", "targets", "uvs", "cur_target")

    def __init__(self, kind, theme):
        self.kind, self.theme = kind, theme
        self.image = None
        self.name = None
        self.targets: list[str] = []
        self.uvs: dict[str, dict[str, np.ndarray]] = {}
        self.cur_target = None


def read(path: Path, rules, lod=None) -> PolygonSoup:
    from lxml import etree

    path = Path(path)
    soup = PolygonSoup(path, "CityGML")
    where = str(path)
    want_lod = None
    if lod is not None:
        try:
            want_lod = int(float(lod))
        except (TypeError, ValueError):
            raise ModelError(f"lod: expected a number, got {lod!r}") from None

    polys: list[_Poly] = []
    templates: dict[str, list[_Poly]] = defaultdict(list)
    instances: list[tuple] = []  # (root, part, otype, lod, sem, ent, matrix, ref, template id)
    surfdata: list[_Surfdata] = []
    themes: list[str] = []

    # parser state
    root_idx = -1
    root_name = ""
    parts: list[tuple[int, int]] = []  # (part index, otype id)
    part_lod: dict[int, int] = {}
    n_parts = 0
    sems: list[tuple[int, int]] = []  # (semantic id, entity)
    lods: list[tuple[int, bool]] = []  # (lod, is_solid)
    skip = 0
    gids: list[str] = []
    dims: list[int] = [3]
    poly: _Poly | None = None
    ring: list[np.ndarray] | None = None
    ring_id = None
    implicit = None  # [matrix, ref, template id, context]
    in_relgeom = 0
    tpl_id = None
    in_refpoint = 0
    appearance_theme: list[str] = []
    sd: _Surfdata | None = None
    srs = None
    srs_field = ""
    stack: list[str] = []
    first = True
    warned_2d = False
    n_tpl = 0
    root_type = -1

    try:
        ctx = etree.iterparse(str(path), events=("start", "end"), huge_tree=True, resolve_entities=False, no_network=True,
                              remove_comments=True, remove_pis=True, load_dtd=False)
        for ev, el in ctx:
            ln = _local(el.tag)
            if ev == "start":
                if first:
                    first = False
                    if ln != "CityModel":
                        raise ModelError(f"{where}: root element <{ln}> is not a CityGML CityModel")
                    m = _VERSION.search(el.tag) or next((_VERSION.search(v) for v in el.nsmap.values() if v and _VERSION.search(v)), None)
                    soup.version = m.group(1) if m else ""
                parent = stack[-1] if stack else ""
                stack.append(ln)
                s = el.get("srsName")
                if s and srs is None:
                    srs = s
                    srs_field = f"srsName of <{ln}>"
                d = el.get("srsDimension")
                dims.append(int(d) if d in ("2", "3", "4") else dims[-1])
                if skip:
                    if ln in _SKIP:
                        skip += 1
                    continue
                if ln in _SKIP:
                    skip += 1
                    continue
                if parent in _ROOT_CONTAINERS:
                    oid = _attr(el, "id") or f"{ln}#{len(soup.objects)}"
                    root_idx = soup.object(oid, ln)
                    root_name = oid
                    root_type = soup.type_id(ln)
                    parts = []
                if ln in _FEATURES and root_idx >= 0:
                    parts.append((n_parts, soup.type_id(ln)))
                    n_parts += 1
                elif ln in _THEMATIC:
                    sems.append((soup.semantic_id(ln), soup.new_entity()))
                m = _LOD_PROP.match(ln)
                if m:
                    kind = m.group(2)
                    if kind.startswith(_LOD_SKIP_KINDS):
                        skip += 1
                        stack[-1] = "\0skip"  # undo at end
                        continue
                    lods.append((int(m.group(1)), kind == "Solid"))
                if ln in _AGGREGATES:
                    gid = _attr(el, "id")
                    if in_relgeom == 1 and tpl_id is None:
                        tpl_id = gid or f"_template{n_tpl}"
                        n_tpl += 1
                    gids.append(gid or "")
                elif ln in _POLYGONS:
                    pid = _attr(el, "id")
                    if in_relgeom == 1 and tpl_id is None:
                        tpl_id = pid or f"_template{n_tpl}"
                        n_tpl += 1
                    part, otype = parts[-1] if parts else (-1, root_type)
                    sem, ent = sems[-1] if sems else (-1, -1)
                    lv = lods[-1][0] if lods else part_lod.get(part, -1)
                    solid = bool(lods and lods[-1][1]) and not sems
                    poly = _Poly(root_idx, part, otype, lv, sem, ent, solid, pid, tuple(reversed(gids)))
                elif ln == "LinearRing" and poly is not None:
                    ring = []
                    ring_id = _attr(el, "id")
                elif ln == "ImplicitGeometry":
                    part, otype = parts[-1] if parts else (-1, root_type)
                    sem, ent = sems[-1] if sems else (-1, -1)
                    lv = lods[-1][0] if lods else -1
                    implicit = [None, None, None, (root_idx, part, otype, lv, sem, ent)]
                elif ln == "relativeGMLGeometry" and implicit is not None:
                    href = _attr(el, "href")
                    if href:
                        implicit[2] = href.lstrip("#")
                    else:
                        in_relgeom = 1
                        tpl_id = None
                elif ln == "referencePoint":
                    in_refpoint += 1
                elif ln == "libraryObject":
                    soup.warnings.add("unsupported",
                                      f"{where}: object {root_name!r}: implicit geometry from a library object (external file) is not read")
                elif ln == "Appearance":
                    appearance_theme.append("")
                elif ln in ("X3DMaterial", "ParameterizedTexture", "GeoreferencedTexture"):
                    sd = _Surfdata(ln, appearance_theme[-1] if appearance_theme else "")
                elif ln == "target" and sd is not None and sd.kind == "ParameterizedTexture":
                    uri = el.get("uri")
                    sd.cur_target = uri.lstrip("#") if uri else None
                elif ln == "TexCoordGen" and sd is not None:
                    soup.warnings.add("unsupported", f"{where}: TexCoordGen texture mapping (image {sd.image!r}) is not read")
                continue

            # -- end --------------------------------------------------------------------
            top = stack.pop() if stack else ln
            dim = dims.pop()
            if top == "\0skip":
                skip -= 1
            elif skip:
                if ln in _SKIP:
                    skip -= 1
            else:
                if ln in ("pos", "posList", "coordinates"):
                    if ring is not None:
                        try:
                            a = _floats(el.text)
                        except ValueError:
                            a = None
                        if a is None or (ln == "pos" and a.size not in (2, 3)) or (ln != "pos" and a.size % dim):
                            ring.append(np.full((3, 3), np.nan))  # unreadable: reported as bad vertices
                        else:
                            dd = (a.size if ln == "pos" else dim) or 3
                            a = a.reshape(-1, dd)
                            if dd == 2:
                                if not warned_2d:
                                    soup.warnings.add("2d", f"{where}: object {root_name!r}: 2D coordinates; height 0 assumed")
                                    warned_2d = True
                                a = np.concatenate([a, np.zeros((len(a), 1))], axis=1)
                            elif dd > 3:
                                a = a[:, :3]
                            ring.append(a)
                    elif in_refpoint and implicit is not None and ln == "pos":
                        try:
                            implicit[1] = _floats(el.text)[:3]
                        except ValueError:
                            implicit[1] = None
                elif ln == "LinearRing" and poly is not None and ring is not None:
                    r = np.concatenate(ring) if ring else np.zeros((0, 3))
                    if len(r) > 3 and np.array_equal(r[0], r[-1]):
                        r = r[:-1]
                    poly.rings.append(r)
                    poly.ring_ids.append(ring_id)
                    ring = None
                elif ln in _POLYGONS and poly is not None:
                    if root_idx >= 0 or in_relgeom:
                        if in_relgeom and tpl_id is not None:
                            templates[tpl_id].append(poly)
                        elif root_idx >= 0:
                            polys.append(poly)
                    poly = None
                elif ln in _AGGREGATES:
                    if gids:
                        gids.pop()
                elif ln in _THEMATIC and sems:
                    sems.pop()
                elif ln in _FEATURES and parts and root_idx >= 0:
                    parts.pop()
                elif ln == "lod" and parts:
                    try:
                        part_lod[parts[-1][0]] = int(float((el.text or "").strip()))
                    except ValueError:
                        pass
                elif _LOD_PROP.match(ln) and lods:
                    lods.pop()
                elif ln == "transformationMatrix" and implicit is not None:
                    try:
                        mtx = _floats(el.text)
                        implicit[0] = mtx.reshape(4, 4) if mtx.size == 16 else (mtx.reshape(3, 4) if mtx.size == 12 else None)
                    except ValueError:
                        implicit[0] = None
                elif ln == "relativeGMLGeometry" and implicit is not None:
                    if in_relgeom:
                        implicit[2] = tpl_id
                    in_relgeom = 0
                elif ln == "referencePoint":
                    in_refpoint = max(0, in_refpoint - 1)
                elif ln == "ImplicitGeometry" and implicit is not None:
                    instances.append(tuple(implicit))
                    implicit = None
                elif sd is not None and ln == "imageURI":
                    sd.image = (el.text or "").strip()
                elif sd is not None and ln == "name" and stack and stack[-1] == sd.kind:
                    sd.name = (el.text or "").strip() or None
                elif sd is not None and ln == "textureCoordinates" and sd.cur_target:
                    rid = (el.get("ring") or "").lstrip("#")
                    try:
                        uv = _floats(el.text)
                        if uv.size % 2 == 0 and rid:
                            sd.uvs.setdefault(sd.cur_target, {})[rid] = uv.reshape(-1, 2)
                    except ValueError:
                        soup.warnings.add("bad-uv", f"{where}: texture coordinates of ring {rid!r} are not numbers; ignored")
                elif sd is not None and ln == "target":
                    if sd.kind == "ParameterizedTexture":
                        if sd.cur_target:
                            sd.targets.append(sd.cur_target)
                        sd.cur_target = None
                    else:
                        t = (el.text or "").strip().lstrip("#")
                        if t:
                            sd.targets.append(t)
                elif ln in ("X3DMaterial", "ParameterizedTexture", "GeoreferencedTexture") and sd is not None:
                    surfdata.append(sd)
                    if sd.theme not in themes:
                        themes.append(sd.theme)
                    sd = None
                elif ln == "theme" and appearance_theme:
                    appearance_theme[-1] = (el.text or "").strip()
                elif ln == "Appearance" and appearance_theme:
                    appearance_theme.pop()
                if parent_is_root_end(stack, ln):
                    root_idx = -1
                    root_name = ""
            # free memory: the element and the siblings before it
            el.clear(keep_tail=False)
            par = el.getparent()
            if par is not None:
                while el.getprevious() is not None:
                    del par[0]
        del ctx
    except etree.XMLSyntaxError as e:
        raise ModelError(f"{where}: not well-formed XML: {e.msg} (line {e.lineno})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ModelError(f"{where}: cannot be read: {e}") from None
    if first:
        raise ModelError(f"{where}: empty XML document")

    soup.crs_declared = srs
    soup.crs_field = srs_field or "srsName (absent)"

    # implicit geometries -> polygons
    for mtx, ref, tid, (root, part, otype, lv, sem, ent) in instances:
        tpl = templates.get(tid) if tid else None
        if not tpl:
            soup.warnings.add("missing-template", f"{where}: object {soup.objects[root] if root >= 0 else '?'!r}: "
                                                  f"implicit geometry template {tid!r} not found; skipped")
            continue
        M = np.eye(4)
        if mtx is not None:
            M[: mtx.shape[0]] = mtx
        refp = np.zeros(3) if ref is None or len(ref) < 2 else np.concatenate([ref, np.zeros(3 - len(ref))]) if len(ref) < 3 else ref
        for tp in tpl:
            p = _Poly(root, part, otype, lv, tp.sem if sem < 0 else sem, tp.ent if ent < 0 else ent, False, tp.pid, tp.gids)
            p.rings = [r @ M[:3, :3].T + M[:3, 3] + refp for r in tp.rings]
            p.ring_ids = tp.ring_ids
            polys.append(p)

    # LoD choice per part
    best: dict[tuple[int, int], int] = {}
    for p in polys:
        k = (p.root, p.part)
        if want_lod is None:
            if p.lod > best.get(k, -2):
                best[k] = p.lod
        elif p.lod == want_lod:
            best[k] = p.lod
    if want_lod is not None:
        missing = {(p.root, p.part) for p in polys} - set(best)
        if missing:
            ex = soup.objects[next(iter(missing))[0]]
            soup.warnings.add("lod-missing", f"{where}: {len(missing)} parts have no LoD {want_lod} (e.g. in {ex!r}); left out",
                              len(missing))
    sem_parts = {(p.root, p.part, p.lod) for p in polys if p.sem >= 0}
    lod_count: dict[int, set] = defaultdict(set)
    for (root, part), lv in best.items():
        lod_count[lv].add((root, part))
    for lv, s in lod_count.items():
        soup.lods[str(lv) if lv >= 0 else "?"] += len(s)

    # appearance: one theme
    theme = rules.theme if rules.theme in themes else (themes[0] if themes else "")
    mat_of: dict[str, int] = {}
    tex_of: dict[str, tuple[str, dict | None]] = {}
    base = path.parent
    for sdm in surfdata:
        if sdm.theme != theme:
            continue
        if sdm.kind == "X3DMaterial":
            mid = soup.material_id(sdm.name)
            for t in sdm.targets:
                mat_of.setdefault(t, mid)
        elif sdm.image:
            for t in sdm.targets:
                tex_of.setdefault(t, (sdm.image, sdm.uvs.get(t)))

    for p in polys:
        k = (p.root, p.part)
        if k not in best or p.lod != best[k]:
            continue
        if p.solid and (p.root, p.part, p.lod) in sem_parts:
            continue  # the solid repeats the thematic surfaces
        if not p.rings or len(p.rings[0]) < 3:
            soup.degenerate += 1
            continue
        mid = -1
        for g in (p.pid, *p.gids):
            if g and g in mat_of:
                mid = mat_of[g]
                break
        tid, uv_rings = -1, None
        for g in (p.pid, *p.gids):
            if g and g in tex_of:
                image, uvmap = tex_of[g]
                tid = soup.texture_id(image, base, soup.objects[p.root] if p.root >= 0 else "")
                if uvmap and g == p.pid:
                    uv_rings = []
                    for r, rid in zip(p.rings, p.ring_ids):
                        uv = uvmap.get(rid) if rid else None
                        if uv is not None and len(uv) == len(r) + 1 and np.array_equal(uv[0], uv[-1]):
                            uv = uv[:-1]
                        if uv is None or len(uv) != len(r):
                            uv_rings = None
                            break
                        b = soup.add_uvs(uv)
                        uv_rings.append(list(range(b, b + len(uv))))
                break
        vb = soup.add_vertices(np.concatenate(p.rings))
        rings = []
        for r in p.rings:
            rings.append(list(range(vb, vb + len(r))))
            vb += len(r)
        soup.add_polygon(rings, p.root, p.otype, p.sem, mid, tid, uv_rings, entity=p.ent)
    return soup


def parent_is_root_end(stack: list[str], ln: str) -> bool:
    """True at the end of a root object (the element directly inside cityObjectMember)."""
    return bool(stack) and stack[-1] in _ROOT_CONTAINERS
